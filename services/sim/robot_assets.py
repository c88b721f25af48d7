"""The robot's URDF with an episode's centres of mass (realism ``robot.inertia_mismatch``).

PyBullet's ``changeDynamics`` sets a link's mass and principal inertia but cannot move
its inertial frame, so a centre of mass (COM) that differs from the nominal one needs
a URDF whose ``<inertial><origin>`` says so, loaded as a new body
(``services.sim.world.World.set_com_offsets``). ``com_urdf_path`` writes that URDF:
the nominal description of ``models.robot_description`` with each perturbed body's COM
moved by its offset (a vector [m] in the body's inertial frame, whose axes are those of
its link frame: the URDF writes ``rpy="0 0 0"``), and nothing else changed (masses and
inertias stay nominal; the sim scales them with ``changeDynamics`` as before).

All-zero offsets give the nominal URDF of ``models.urdf.urdf_path()`` (the file the
controller's pinocchio model reads). Other offsets give a file in ``ASSET_DIR`` named by
the digest of its content (``models.urdf.urdf_path``), written once per distinct set of
offsets and never rewritten under a loaded name.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from models.robot_description import RobotDescription, build_description
from models.urdf import urdf_path

#: URDF links whose COM the realism profile moves (those of ``World.INERTIAL_LINKS``)
COM_LINKS = (*(f"iiwa_link_{i}" for i in range(1, 8)), "hand", "camera")
ASSET_DIR = Path(__file__).resolve().parent / "generated" / "robot"
ZERO = (0.0, 0.0, 0.0)
ComOffsets = tuple[tuple[float, float, float], ...]


def com_offsets_key(offsets_m: Mapping[str, Sequence[float]] | None) -> ComOffsets:
    """The offsets [m] per link of ``COM_LINKS`` in that order (missing: zero), as floats:
    the content key of a robot body. Unknown links or non-finite values raise."""
    given = dict(offsets_m or {})
    unknown = set(given) - set(COM_LINKS)
    if unknown:
        raise ValueError(f"no COM offset for {sorted(unknown)}; valid: {', '.join(COM_LINKS)}")
    key = tuple(tuple(float(x) for x in given.get(name, ZERO)) for name in COM_LINKS)
    if any(len(v) != 3 for v in key) or not np.all(np.isfinite(key)):
        raise ValueError(f"COM offsets need 3 finite values per link, got {given}")
    return key  # type: ignore[return-value]


def is_nominal(key: ComOffsets) -> bool:
    """True when every offset of ``key`` (``com_offsets_key``) is zero."""
    return not np.any(np.asarray(key, dtype=float))


def com_description(key: ComOffsets,
                    description: RobotDescription | None = None) -> RobotDescription:
    """``description`` (default: ``build_description()``) with the COM of each link of
    ``COM_LINKS`` moved by its offset of ``key`` [m, link frame axes]."""
    desc = description or build_description()
    shift = dict(zip(COM_LINKS, key, strict=True))
    links = []
    for link in desc.links:
        offset = shift.get(link.name, ZERO)
        if link.body is not None and any(offset):
            com = tuple(float(c + d) for c, d in zip(link.body.com, offset, strict=True))
            link = dataclasses.replace(link, body=dataclasses.replace(link.body, com=com))
        links.append(link)
    return dataclasses.replace(desc, links=tuple(links))


def com_urdf_path(offsets_m: Mapping[str, Sequence[float]] | None,
                  directory: Path | None = None) -> Path:
    """The URDF of the robot with the COMs moved by ``offsets_m`` [m] per link (module
    docstring); zero or no offsets: the nominal ``models.urdf.urdf_path()``."""
    key = com_offsets_key(offsets_m)
    if is_nominal(key):
        return urdf_path()
    return urdf_path(directory or ASSET_DIR, com_description(key))


def episode_description(key: ComOffsets, scales: Mapping[str, Sequence[float]],
                        description: RobotDescription | None = None) -> RobotDescription:
    """The description of the body the sim simulates in an episode: ``com_description``
    of ``key``, and per link of ``COM_LINKS`` its mass and principal inertia multiplied
    by ``scales[name]`` = (mass, inertia) (missing: 1, 1), the values the sim gives
    PyBullet with ``changeDynamics`` (``World.set_inertial_scales``)."""
    unknown = set(scales) - set(COM_LINKS)
    if unknown:
        raise ValueError(f"no inertial scaling for {sorted(unknown)}; "
                         f"valid: {', '.join(COM_LINKS)}")
    desc = com_description(key, description)
    links = []
    for link in desc.links:
        s_mass, s_inertia = (float(x) for x in scales.get(link.name, (1.0, 1.0)))
        if link.body is not None and (s_mass, s_inertia) != (1.0, 1.0):
            body = dataclasses.replace(
                link.body, mass=link.body.mass * s_mass,
                inertia=tuple(i * s_inertia for i in link.body.inertia))
            link = dataclasses.replace(link, body=body)
        links.append(link)
    return dataclasses.replace(desc, links=tuple(links))
