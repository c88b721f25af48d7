"""Grasp kinematics of the Schunk SDH2 hand used as a two-finger gripper (thesis Sec. 2.3).

Only fingers 1 and 3 grasp. Their rotation about the vertical is held at
``q_h1 = q_h1,0 = 90 deg`` (the grasp surfaces face each other) and finger 2 is parked at
``(q_h4, q_h5) = (q_h4,0, q_h5,0) = (90, 60) deg``. Under these conditions both grasping
fingers move in the plane ``x_h = l1`` of the hand frame ``(0_h x_h y_h z_h)``, and the
kinematics reduce to planar two-link chains:

* finger 1: proximal joint ``q_h2`` at ``(y, z) = (-b1, h1)``, distal joint ``q_h3``;
* finger 3: proximal joint ``q_h6`` at ``(y, z) = (+b1, h1)``, distal joint ``q_h7``.

Increasing ``q_h2`` (``q_h6``) turns finger 1 (3) towards the other finger, i.e. closes.
The grasp surface of each fingertip is a convex arc of radius ``r_T2`` about the centre
``C1`` (``C3``) fixed in the distal link (2.20); its top end is ``T1`` (``T3``) (2.39).

Grasp state (2.26)-(2.29), all in the hand frame ``h``::

    q_G = [d_G, phi_G, y_G, z_G]   [m, rad, m, m]

``G`` is the midpoint of ``C1`` and ``C3`` (2.25), ``phi_G`` the angle of the line
``C1 -> C3`` against ``+y_h`` (positive towards ``+z_h``), and ``d_G`` the gap between the
two arcs along that line, ``|C3 - C1| = 2 r_T2 + d_G``.

Public API (numpy, one configuration at a time):

* :func:`joints_to_grasp` - forward kinematics (2.20)-(2.25) and the grasp state,
* :func:`grasp_to_joints` - closed-form inverse kinematics (2.30)-(2.37),
* :func:`feasibility` - the feasible region ``h_G(q_h, q_G) <= 0`` (2.38)-(2.46),
* :func:`feasibility_of_grasp` - ``h_G`` evaluated at ``q_h = q_h(q_G)``,
* :func:`finger_points` - ``C1, C3, T1, T3, G`` in the hand frame,
* :func:`fingertip_geometry` - the grasp surface in the distal link frame.

CasADi versions of the same expressions (SX / MX in, SX / MX out), built from the same
code: :func:`joints_to_grasp_casadi`, :func:`grasp_to_joints_casadi`,
:func:`feasibility_casadi`, :func:`feasibility_of_grasp_casadi`.

Readings where the thesis is ambiguous ((2.35) larger root, (2.36) with ``atan2``,
(2.44) as the signed ``x_h`` component, (2.45)-(2.46) as printed, planar forward
kinematics ignoring ``q_h1``, ``q_h4``, ``q_h5``) are listed with their reasons in
``docs/models.md`` ("Readings of the hand model").
"""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from models.errors import ModelError
from models.params import HAND

__all__ = [
    "FingertipGeometry",
    "HandError",
    "InfeasibleGraspError",
    "feasibility",
    "feasibility_casadi",
    "feasibility_of_grasp",
    "feasibility_of_grasp_casadi",
    "finger_points",
    "fingertip_geometry",
    "grasp_to_joints",
    "grasp_to_joints_casadi",
    "joints_to_grasp",
    "joints_to_grasp_casadi",
]

#: Number of finger joints q_h1..q_h7 and grasp states [d_G, phi_G, y_G, z_G].
N_Q_H = 7
N_Q_G = 4

#: Constant joints of the two-finger use (Sec. 2.3.1): q_h1,0, q_h4,0, q_h5,0 [rad].
Q_H1_0_RAD = float(HAND.q_h0[0])
Q_H4_0_RAD = float(HAND.q_h0[3])
Q_H5_0_RAD = float(HAND.q_h0[4])


class HandError(ModelError):
    """Base class of every error raised by the SDH2 grasp kinematics."""


class InfeasibleGraspError(HandError):
    """The inverse kinematics (2.34) has no real solution (a discriminant (2.38) < 0)."""


# --------------------------------------------------------------------------------------
# Backends: the core below is written once against a tiny math namespace.
# --------------------------------------------------------------------------------------
def _np_stack(items: list[Any]) -> np.ndarray:
    return np.stack([np.asarray(item, dtype=float) for item in items])


_NUMPY = SimpleNamespace(
    sin=np.sin,
    cos=np.cos,
    atan=np.arctan,
    atan2=np.arctan2,
    sqrt=np.sqrt,
    fmax=np.fmax,
    stack=_np_stack,
)


def _casadi_ops() -> SimpleNamespace:
    import casadi as ca  # imported lazily: the numpy path does not need CasADi

    return SimpleNamespace(
        sin=ca.sin,
        cos=ca.cos,
        atan=ca.atan,
        atan2=ca.atan2,
        sqrt=ca.sqrt,
        fmax=ca.fmax,
        stack=lambda items: ca.vertcat(*items),
    )


# --------------------------------------------------------------------------------------
# Core expressions (backend-generic, scalar per joint)
# --------------------------------------------------------------------------------------
def _centres_from_joints(
    q_h2: Any, q_h3: Any, q_h6: Any, q_h7: Any, ops: SimpleNamespace
) -> tuple[Any, Any, Any, Any]:
    """(y_C1, z_C1, y_C3, z_C3) in frame h [m], closed forms (2.23b), (2.24b)."""
    h = HAND
    y_C1 = -h.b1 + h.h2 * ops.sin(q_h2) + h.s_C * ops.sin(q_h2 + q_h3 - h.theta)
    z_C1 = h.h1 + h.h2 * ops.cos(q_h2) + h.s_C * ops.cos(q_h2 + q_h3 - h.theta)
    y_C3 = h.b1 - h.h2 * ops.sin(q_h6) - h.s_C * ops.sin(q_h6 + q_h7 - h.theta)
    z_C3 = h.h1 + h.h2 * ops.cos(q_h6) + h.s_C * ops.cos(q_h6 + q_h7 - h.theta)
    return y_C1, z_C1, y_C3, z_C3


def _tops_from_joints(
    q_h2: Any, q_h3: Any, q_h6: Any, q_h7: Any, ops: SimpleNamespace
) -> tuple[Any, Any, Any, Any]:
    """(y_T1, z_T1, y_T3, z_T3) in frame h [m], top ends of the grasp surfaces (2.39)."""
    h = HAND
    y_T1 = -h.b1 + h.h2 * ops.sin(q_h2) + h.s_T * ops.sin(q_h2 + q_h3 + h.eta)
    z_T1 = h.h1 + h.h2 * ops.cos(q_h2) + h.s_T * ops.cos(q_h2 + q_h3 + h.eta)
    y_T3 = h.b1 - h.h2 * ops.sin(q_h6) - h.s_T * ops.sin(q_h6 + q_h7 + h.eta)
    z_T3 = h.h1 + h.h2 * ops.cos(q_h6) + h.s_T * ops.cos(q_h6 + q_h7 + h.eta)
    return y_T1, z_T1, y_T3, z_T3


def _grasp_from_centres(
    y_C1: Any, z_C1: Any, y_C3: Any, z_C3: Any, ops: SimpleNamespace
) -> tuple[Any, Any, Any, Any]:
    """(d_G [m], phi_G [rad], y_G [m], z_G [m]): (2.25) and (2.26)-(2.29) solved for q_G."""
    dy = y_C3 - y_C1
    dz = z_C3 - z_C1
    d_G = ops.sqrt(dy * dy + dz * dz) - 2.0 * HAND.r_T2
    phi_G = ops.atan2(dz, dy)
    y_G = 0.5 * (y_C1 + y_C3)
    z_G = 0.5 * (z_C1 + z_C3)
    return d_G, phi_G, y_G, z_G


def _centres_from_grasp(
    d_G: Any, phi_G: Any, y_G: Any, z_G: Any, ops: SimpleNamespace
) -> tuple[Any, Any, Any, Any]:
    """(y_C1, z_C1, y_C3, z_C3) in frame h [m] from the grasp state, (2.26)-(2.29)."""
    half_m = HAND.r_T2 + 0.5 * d_G
    c = ops.cos(phi_G)
    s = ops.sin(phi_G)
    return y_G - half_m * c, z_G - half_m * s, y_G + half_m * c, z_G + half_m * s


def _ik_coefficients(
    y_C1: Any, z_C1: Any, y_C3: Any, z_C3: Any
) -> tuple[Any, Any, Any, Any, Any, Any]:
    """e1..e6 of (2.32): finger 1 obeys e1 sin q_h2 + e2 cos q_h2 + e3 = 0 (2.30a), finger 3
    e4 sin q_h6 + e5 cos q_h6 + e6 = 0 (2.30b). Units m^2."""
    h = HAND
    e1 = -2.0 * (y_C1 + h.b1) * h.h2
    e2 = 2.0 * (h.h1 - z_C1) * h.h2
    e3 = (
        h.b1**2
        + 2.0 * h.b1 * y_C1
        + h.h1**2
        - 2.0 * h.h1 * z_C1
        + h.h2**2
        - h.s_C**2
        + y_C1**2
        + z_C1**2
    )
    e4 = -2.0 * (h.b1 - y_C3) * h.h2
    e5 = 2.0 * (h.h1 - z_C3) * h.h2
    e6 = (
        h.b1**2
        - 2.0 * h.b1 * y_C3
        + h.h1**2
        - 2.0 * h.h1 * z_C3
        + h.h2**2
        - h.s_C**2
        + y_C3**2
        + z_C3**2
    )
    return e1, e2, e3, e4, e5, e6


def _discriminants(e: tuple[Any, ...]) -> tuple[Any, Any]:
    """Terms under the roots of (2.34): D1 = e1^2 + e2^2 - e3^2, D3 = e4^2 + e5^2 - e6^2."""
    e1, e2, e3, e4, e5, e6 = e
    return e1**2 + e2**2 - e3**2, e4**2 + e5**2 - e6**2


def _joints_from_grasp(
    q_G: Any, ops: SimpleNamespace, clip_discriminant: bool
) -> tuple[Any, Any, Any, Any, tuple[Any, ...]]:
    """(q_h2, q_h3, q_h6, q_h7) [rad] and e1..e6 from q_G, (2.26)-(2.37).

    q_h2, q_h6: larger root of the half-angle quadratic (2.33), as printed in (2.35).
    q_h3, q_h7: (2.36) in atan2 form, q_h3 = -q_h2 + theta + atan2(s_C sin(.), s_C cos(.))
    with both components of (2.23b) (resp. (2.24b)).
    """
    h = HAND
    y_C1, z_C1, y_C3, z_C3 = _centres_from_grasp(q_G[0], q_G[1], q_G[2], q_G[3], ops)
    e = _ik_coefficients(y_C1, z_C1, y_C3, z_C3)
    e1, e2, e3, e4, e5, e6 = e
    D1, D3 = _discriminants(e)
    if clip_discriminant:
        D1 = ops.fmax(D1, 0.0)
        D3 = ops.fmax(D3, 0.0)
    q_h2 = -2.0 * ops.atan((-e1 + ops.sqrt(D1)) / (e2 - e3))  # (2.35a)
    q_h6 = -2.0 * ops.atan((-e4 + ops.sqrt(D3)) / (e5 - e6))  # (2.35b)
    # (2.23b) y, z:  s_C sin(q_h2 + q_h3 - theta) = y_C1 + b1 - h2 sin q_h2,
    #                s_C cos(q_h2 + q_h3 - theta) = z_C1 - h1 - h2 cos q_h2.
    q_h3 = (
        -q_h2
        + h.theta
        + ops.atan2(y_C1 + h.b1 - h.h2 * ops.sin(q_h2), z_C1 - h.h1 - h.h2 * ops.cos(q_h2))
    )  # (2.36a)
    # (2.24b) y, z:  s_C sin(q_h6 + q_h7 - theta) = b1 - y_C3 - h2 sin q_h6,
    #                s_C cos(q_h6 + q_h7 - theta) = z_C3 - h1 - h2 cos q_h6.
    q_h7 = (
        -q_h6
        + h.theta
        + ops.atan2(h.b1 - y_C3 - h.h2 * ops.sin(q_h6), z_C3 - h.h1 - h.h2 * ops.cos(q_h6))
    )  # (2.36b)
    return q_h2, q_h3, q_h6, q_h7, e


def _feasibility(q_h: Any, q_G: Any, ops: SimpleNamespace) -> Any:
    """The five entries of h_G (2.46); see :func:`feasibility`."""
    q_h2, q_h3, q_h6, q_h7 = q_h[1], q_h[2], q_h[5], q_h[6]
    y_C1, z_C1, y_C3, z_C3 = _centres_from_grasp(q_G[0], q_G[1], q_G[2], q_G[3], ops)
    D1, D3 = _discriminants(_ik_coefficients(y_C1, z_C1, y_C3, z_C3))
    _, z_T1, _, z_T3 = _tops_from_joints(q_h2, q_h3, q_h6, q_h7, ops)
    z_G = q_G[3]
    return ops.stack(
        [
            -D1,  # (2.38) left
            -D3,  # (2.38) right
            z_G - z_T1,  # (2.40)
            z_G - z_T3,  # (2.41)
            -ops.sin(q_h2 + q_h3 + q_h6 + q_h7),  # (2.45)
        ]
    )


def _joint_vector(q_h2: Any, q_h3: Any, q_h6: Any, q_h7: Any, ops: SimpleNamespace) -> Any:
    """q_h (2.37) with the constant q_h1,0, q_h4,0, q_h5,0 (Sec. 2.3.1)."""
    return ops.stack([Q_H1_0_RAD, q_h2, q_h3, Q_H4_0_RAD, Q_H5_0_RAD, q_h6, q_h7])


# --------------------------------------------------------------------------------------
# numpy API
# --------------------------------------------------------------------------------------
def _as_vector(value: Any, size: int, name: str) -> np.ndarray:
    vec = np.asarray(value, dtype=float).reshape(-1)
    if vec.shape != (size,):
        raise HandError(f"{name} must have {size} entries, got shape {np.shape(value)}")
    if not np.all(np.isfinite(vec)):
        raise HandError(f"{name} must be finite, got {vec}")
    return vec


def joints_to_grasp(q_h: Any) -> np.ndarray:
    """Grasp state q_G = [d_G, phi_G, y_G, z_G] [m, rad, m, m] of the joints q_h (7,) [rad].

    Forward kinematics (2.23b), (2.24b) of the arc centres C1, C3 in frame h, their
    midpoint G (2.25), and (2.26)-(2.29) solved for q_G:
    ``d_G = |C3 - C1| - 2 r_T2``, ``phi_G = atan2(z_C3 - z_C1, y_C3 - y_C1)``,
    ``(y_G, z_G) = (C1 + C3) / 2``. Only q_h2, q_h3, q_h6, q_h7 enter (q_h1, q_h4, q_h5
    are taken at their initial values, Sec. 2.3.1). d_G < 0 means the arcs overlap.
    """
    q = _as_vector(q_h, N_Q_H, "q_h")
    centres = _centres_from_joints(q[1], q[2], q[5], q[6], _NUMPY)
    return _NUMPY.stack(list(_grasp_from_centres(*centres, _NUMPY)))


def grasp_to_joints(q_G: Any) -> np.ndarray:
    """Joints q_h (7,) [rad] realising the grasp state q_G = [d_G, phi_G, y_G, z_G].

    Closed-form inverse kinematics (2.26)-(2.37): the centres C1, C3 from q_G (2.26)-
    (2.29), the proximal angles from the half-angle quadratic (2.31)-(2.35) taking the
    larger root (largest angle between the proximal links), the distal angles from
    (2.36) (atan2 form, see the module docstring). q_h1, q_h4, q_h5 are their initial
    values q_h1,0 = 90 deg, q_h4,0 = 90 deg, q_h5,0 = 60 deg.

    Raises:
        InfeasibleGraspError: a discriminant of (2.34) is negative (C1 or C3 out of reach,
            i.e. (2.38) violated).
        HandError: q_G malformed, or the printed root (2.35) would not be the larger one
            (e3 <= e2 or e6 <= e5; happens only far outside the grasp box).

    The other constraints of the feasible region (2.40), (2.41), (2.45) are *not*
    checked here; use :func:`feasibility` on the result.
    """
    g = _as_vector(q_G, N_Q_G, "q_G")
    y_C1, z_C1, y_C3, z_C3 = _centres_from_grasp(g[0], g[1], g[2], g[3], _NUMPY)
    e = _ik_coefficients(y_C1, z_C1, y_C3, z_C3)
    D1, D3 = _discriminants(e)
    if D1 < 0.0 or D3 < 0.0:
        raise InfeasibleGraspError(
            f"no real inverse kinematics for q_G={g.tolist()}: discriminants (2.38) "
            f"finger 1 {D1:.3e}, finger 3 {D3:.3e} m^4 (must be >= 0)"
        )
    if e[2] - e[1] <= 0.0 or e[5] - e[4] <= 0.0:
        raise HandError(
            f"q_G={g.tolist()}: e3 - e2 = {e[2] - e[1]:.3e}, e6 - e5 = {e[5] - e[4]:.3e}; "
            "(2.35) would not select the larger root"
        )
    q_h2, q_h3, q_h6, q_h7, _ = _joints_from_grasp(g, _NUMPY, clip_discriminant=False)
    return _joint_vector(q_h2, q_h3, q_h6, q_h7, _NUMPY)


def feasibility(q_h: Any, q_G: Any) -> np.ndarray:
    """Feasible region h_G(q_h, q_G) (5,) of (2.46); the grasp is feasible iff all <= 0.

    Entries (the thesis' exact set):

    0. ``-e1^2 - e2^2 + e3^2`` [m^4] (2.38): the root of (2.34a) is real, C1 reachable;
    1. ``-e4^2 - e5^2 + e6^2`` [m^4] (2.38): the same for finger 3 / C3;
    2. ``z_G - z_T1`` [m] (2.40): G not above the top end T1 (2.39a) of finger 1's arc;
    3. ``z_G - z_T3`` [m] (2.41): G not above T3 (2.39b);
    4. ``-sin(q_h2 + q_h3 + q_h6 + q_h7) = -sin(alpha)`` [-] (2.44)-(2.45): the distal
       links (grasp surfaces) converge, alpha >= 0. As in the thesis only sin(alpha) >= 0
       is imposed, i.e. alpha in [0, 180 deg]; the stated 90 deg maximum is not in (2.46).

    Entries 0-1 depend on q_G only, 4 on q_h only, 2-3 on both. For a consistent pair use
    ``q_h = grasp_to_joints(q_G)`` or :func:`feasibility_of_grasp`.
    """
    q = _as_vector(q_h, N_Q_H, "q_h")
    g = _as_vector(q_G, N_Q_G, "q_G")
    return _feasibility(q, g, _NUMPY)


def feasibility_of_grasp(q_G: Any) -> np.ndarray:
    """h_G(q_h(q_G), q_G) (5,) of (2.46) for a grasp state alone.

    q_h(q_G) is (2.37) with the discriminants clipped at zero, so this never raises for
    an unreachable q_G: entries 0-1 are then positive and entries 2-4 refer to the
    joints of the nearest boundary root.
    """
    g = _as_vector(q_G, N_Q_G, "q_G")
    q_h2, q_h3, q_h6, q_h7, _ = _joints_from_grasp(g, _NUMPY, clip_discriminant=True)
    return _feasibility(_joint_vector(q_h2, q_h3, q_h6, q_h7, _NUMPY), g, _NUMPY)


def finger_points(q_h: Any) -> dict[str, np.ndarray]:
    """Points of the two grasping fingers in frame h [m], each a 3-vector with x = l1.

    Keys: ``"C1"``, ``"C3"`` arc centres (2.23b), (2.24b); ``"T1"``, ``"T3"`` top ends of
    the grasp surfaces (2.39); ``"G"`` grasp point (2.25).
    """
    q = _as_vector(q_h, N_Q_H, "q_h")
    y_C1, z_C1, y_C3, z_C3 = _centres_from_joints(q[1], q[2], q[5], q[6], _NUMPY)
    y_T1, z_T1, y_T3, z_T3 = _tops_from_joints(q[1], q[2], q[5], q[6], _NUMPY)
    x = HAND.l1
    return {
        "C1": np.array([x, y_C1, z_C1]),
        "C3": np.array([x, y_C3, z_C3]),
        "T1": np.array([x, y_T1, z_T1]),
        "T3": np.array([x, y_T3, z_T3]),
        "G": np.array([x, 0.5 * (y_C1 + y_C3), 0.5 * (z_C1 + z_C3)]),
    }


# --------------------------------------------------------------------------------------
# Fingertip geometry for collision models
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FingertipGeometry:
    """Grasp surface of a distal link in its tip frame t [m, rad].

    Frame t1 of finger 1: origin at the distal joint (origin of the thesis frame h2),
    z_t along the distal link (= z_h2), y_t towards the opposing finger when all joint
    angles are zero (= -y_h2), x_t = -x_h2 (= x_h at q_h1 = 90 deg). So t1 is h2 turned
    by 180 deg about z_h2 and, at q_h2 = q_h3 = 0, parallel to the hand frame h. The
    distal joint turns the link about +x_t by -q_h3 (q_h3 > 0 tilts the tip towards the
    other finger). Finger 3 has the identical geometry in its frame t3 (h6 turned by
    180 deg about z_h6, y_t3 towards finger 1), i.e. it is the mirror image y_h -> -y_h
    in the hand frame.

    The grasp surface is the arc of radius ``radius_m`` about ``centre_m`` for polar
    angles (about the centre, from +y_t towards +z_t) in
    ``[angle_bottom_rad, angle_top_rad]``. ``top_m`` is T of (2.39) (s_T, eta), which
    lies on the circle to 0.05 mm (|T - C| = 61.05 mm vs r_T2 = 61 mm); the top angle is
    the direction of T. CHOSEN: the lower end is the arc point at height z_t = h_T1 (the
    thesis gives only the top end; h_T1 is the lowest tip dimension of Table A.3, and on
    the feasible grasp box every contact lies above it, at polar angles >= -8.4 deg).
    """

    centre_m: tuple[float, float, float]
    radius_m: float
    top_m: tuple[float, float, float]
    bottom_m: tuple[float, float, float]
    angle_top_rad: float
    angle_bottom_rad: float

    def arc_points(self, n: int = 16) -> np.ndarray:
        """n >= 2 points (n, 3) [m] of the grasp arc in frame t, from bottom to top."""
        if n < 2:
            raise HandError(f"arc_points needs n >= 2, got {n}")
        angles = np.linspace(self.angle_bottom_rad, self.angle_top_rad, n)
        c = np.asarray(self.centre_m)
        return np.column_stack(
            [
                np.full(n, c[0]),
                c[1] + self.radius_m * np.cos(angles),
                c[2] + self.radius_m * np.sin(angles),
            ]
        )


def fingertip_geometry() -> FingertipGeometry:
    """Grasp surface of finger 1 in its tip frame t1 (see :class:`FingertipGeometry`).

    From (2.20a) p_h2^C1 = [0, s_C sin theta, s_C cos theta] and (2.39a) (T at distance
    s_T, angle eta on the other side of z_h2), re-expressed with y_t = -y_h2:
    C = (0, -s_C sin theta, s_C cos theta), T = (0, s_T sin eta, s_T cos eta).
    """
    h = HAND
    centre = (0.0, -h.s_C * np.sin(h.theta), h.s_C * np.cos(h.theta))
    top = (0.0, h.s_T * np.sin(h.eta), h.s_T * np.cos(h.eta))
    angle_top = float(np.arctan2(top[2] - centre[2], top[1] - centre[1]))
    angle_bottom = float(np.arcsin((h.h_T1 - centre[2]) / h.r_T2))
    bottom = (
        0.0,
        centre[1] + h.r_T2 * np.cos(angle_bottom),
        centre[2] + h.r_T2 * np.sin(angle_bottom),
    )
    return FingertipGeometry(
        centre_m=tuple(float(v) for v in centre),
        radius_m=float(h.r_T2),
        top_m=tuple(float(v) for v in top),
        bottom_m=tuple(float(v) for v in bottom),
        angle_top_rad=angle_top,
        angle_bottom_rad=angle_bottom,
    )


# --------------------------------------------------------------------------------------
# CasADi API (same expressions; inputs casadi SX / MX column vectors or DM)
# --------------------------------------------------------------------------------------
def joints_to_grasp_casadi(q_h: Any) -> Any:
    """Symbolic :func:`joints_to_grasp`: q_h (7x1 SX/MX) -> q_G (4x1)."""
    ops = _casadi_ops()
    centres = _centres_from_joints(q_h[1], q_h[2], q_h[5], q_h[6], ops)
    return ops.stack(list(_grasp_from_centres(*centres, ops)))


def grasp_to_joints_casadi(q_G: Any) -> Any:
    """Symbolic :func:`grasp_to_joints`: q_G (4x1) -> q_h (7x1), (2.37).

    No check is possible symbolically: outside (2.38) the result is NaN. Keep
    ``feasibility_casadi`` (entries 0-1) as constraints, or use
    :func:`feasibility_of_grasp_casadi`, whose joints use clipped discriminants.
    """
    ops = _casadi_ops()
    q_h2, q_h3, q_h6, q_h7, _ = _joints_from_grasp(q_G, ops, clip_discriminant=False)
    return _joint_vector(q_h2, q_h3, q_h6, q_h7, ops)


def feasibility_casadi(q_h: Any, q_G: Any) -> Any:
    """Symbolic :func:`feasibility`: h_G(q_h, q_G) (5x1) of (2.46)."""
    return _feasibility(q_h, q_G, _casadi_ops())


def feasibility_of_grasp_casadi(q_G: Any) -> Any:
    """Symbolic :func:`feasibility_of_grasp`: h_G(q_h(q_G), q_G) (5x1), q_h with clipped
    discriminants (fmax(D, 0))."""
    ops = _casadi_ops()
    q_h2, q_h3, q_h6, q_h7, _ = _joints_from_grasp(q_G, ops, clip_discriminant=True)
    return _feasibility(_joint_vector(q_h2, q_h3, q_h6, q_h7, ops), q_G, ops)
