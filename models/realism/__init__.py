"""The realism profile: every effect that makes the simulated cell as hard as the
thesis' lab (issue 13), each its own switch with its value and source.

``Realism`` composes one frozen profile per part of the cell:

* ``camera`` (:mod:`models.realism.camera`): sensor noise, exposure blur, delivery
  latency, lens distortion, the calibration the vision service works with, lighting;
* ``robot`` (:mod:`models.realism.robot`): flexible joints (2.15)-(2.19), joint
  friction and its compensation, perturbed link/hand/camera inertial parameters;
* ``object`` (:mod:`models.realism.object`): perturbed mass, friction and marker print
  positions; the estimator's noise model and the online-update switch.

``Realism.default()`` is the full profile; ``Realism.ideal()`` (``--ideal``) is the world
before issue 13: every effect of the world off, while the pipeline switches
(``PIPELINE_SWITCHES``: the planner's online updates) stay as they were, on.
Every effect has a name (``Realism.switches()``); ``without(*names)`` turns effects off
one by one. The profile travels to every service as JSON (``to_json``/``from_json``).

Per-episode values (lighting, inertial and object perturbations) are drawn by
``draw_episode(seed)`` from a generator seeded with the episode's seed only, so the
sim, the launcher and a test that draw for the same seed get the same numbers.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from models.realism.camera import CameraDraw, CameraRealism
from models.realism.object import ObjectDraw, ObjectRealism
from models.realism.robot import RobotDraw, RobotRealism

__all__ = ["CameraDraw", "CameraRealism", "EpisodeDraw", "ObjectDraw", "ObjectRealism",
           "Realism", "RealismError", "RobotDraw", "RobotRealism"]

#: switches of the pipeline rather than of the world: ``ideal()`` leaves them on
PIPELINE_SWITCHES = ("object.online_updates",)

#: salt of the per-episode generator, so its stream differs from the object-pose draw
EPISODE_SALT = 0x5EA1


class RealismError(ValueError):
    """An unknown effect name or a malformed profile."""


@dataclass(frozen=True)
class EpisodeDraw:
    """The per-episode random values of every part (what ``result.json`` reports)."""

    seed: int
    camera: CameraDraw
    robot: RobotDraw
    object: ObjectDraw

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values (arrays as lists)."""
        return _plain(dataclasses.asdict(self))


@dataclass(frozen=True)
class Realism:
    """The whole profile; see the module docstring."""

    camera: CameraRealism = field(default_factory=CameraRealism)
    robot: RobotRealism = field(default_factory=RobotRealism)
    object: ObjectRealism = field(default_factory=ObjectRealism)

    # ----------------------------------------------------------------- profiles
    @classmethod
    def default(cls) -> Realism:
        """Every effect on, with the documented values (docs/models.md)."""
        return cls()

    @classmethod
    def ideal(cls) -> Realism:
        """Every effect of the world off (the noise-free, rigid, frictionless, exact
        world); the pipeline switches (``PIPELINE_SWITCHES``) stay on."""
        return cls().without(*(s for s in cls.switches() if s not in PIPELINE_SWITCHES))

    @staticmethod
    def switches() -> tuple[str, ...]:
        """Every effect's name, ``part.switch`` (e.g. ``camera.noise``)."""
        out = []
        for part, cls_ in (("camera", CameraRealism), ("robot", RobotRealism),
                           ("object", ObjectRealism)):
            out += [f"{part}.{s}" for s in cls_.SWITCHES]
        return tuple(out)

    def enabled(self) -> tuple[str, ...]:
        """The names of the effects that are on."""
        return tuple(n for n in self.switches() if self.is_on(n))

    def is_on(self, name: str) -> bool:
        """Whether effect ``name`` (``part.switch``) is on."""
        part, switch = self._split(name)
        return bool(getattr(getattr(self, part), switch))

    def without(self, *names: str) -> Realism:
        """This profile with the named effects off."""
        return self._set(names, False)

    def with_on(self, *names: str) -> Realism:
        """This profile with the named effects on."""
        return self._set(names, True)

    def _set(self, names: tuple[str, ...], value: bool) -> Realism:
        parts: dict[str, Any] = {"camera": self.camera, "robot": self.robot,
                                 "object": self.object}
        for name in names:
            part, switch = self._split(name)
            parts[part] = dataclasses.replace(parts[part], **{switch: value})
        return Realism(**parts)

    def _split(self, name: str) -> tuple[str, str]:
        part, _, switch = name.partition(".")
        if f"{part}.{switch}" not in self.switches():
            raise RealismError(f"unknown effect {name!r}; valid: {', '.join(self.switches())}")
        return part, switch

    # ------------------------------------------------------------------ episodes
    def draw_episode(self, seed: int) -> EpisodeDraw:
        """The episode's random values (an effect that is off draws its neutral value,
        and the stream of every other part does not depend on it)."""
        base = np.random.SeedSequence([EPISODE_SALT, int(seed)])
        cam, rob, obj = (np.random.default_rng(s) for s in base.spawn(3))
        return EpisodeDraw(seed=int(seed), camera=self.camera.draw(cam),
                           robot=self.robot.draw(rob), object=self.object.draw(obj))

    # ---------------------------------------------------------------------- wire
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values of every part (what ``result.json`` reports)."""
        return _plain(dataclasses.asdict(self))

    def to_json(self) -> str:
        """The profile as one JSON string (for a service's ``--realism``)."""
        return json.dumps(self.to_dict(), separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str) -> Realism:
        """The profile of ``to_json``; unknown or missing fields raise RealismError."""
        try:
            data = json.loads(text)
            return cls(camera=_build(CameraRealism, data["camera"]),
                       robot=_build(RobotRealism, data["robot"]),
                       object=_build(ObjectRealism, data["object"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise RealismError(f"malformed realism profile: {exc}") from exc


def _build(cls_: type, data: dict[str, Any]) -> Any:
    names = {f.name for f in dataclasses.fields(cls_)}
    if set(data) != names:
        raise RealismError(f"{cls_.__name__}: fields {sorted(set(data) ^ names)} differ")
    kwargs = {k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items()}
    return cls_(**kwargs)


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value
