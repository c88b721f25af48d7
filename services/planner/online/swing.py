"""Updates of segment 2 while it runs, for a moving object (issue 17; beyond Sec. 4.5,
which updates segments 2 and 3 once, before the grasp starts).

While the fingers close (segment 2, T2), the hand moves with the object. A newer
estimate predicts the object at the grasp time T1 somewhere else, or moving at another
velocity: H_new and v_new against the pose and velocity segments 2, 3 were made for
(``pose_grasp``, ``velocity_grasp``). The rest of the swing, from valid-from
t_v = t_act + dt' to its planned end T1 + T2 (the fingers keep their timing), is
re-sampled at the grasp QP's nodes and solved again with its hand poses moved rigidly
by Delta H = H_new H_grasp^-1 and carried by (v_new - v_grasp)(t_k - T1) (the same
linearised tracking as the update before the grasp), the correction ramped in over the
first half of the rest (``RAMP_FRACTION``: the hand cannot jump); it starts on the current
reference at t_v (x_S unchanged: no jump) and ends at the IK of the moved end pose,
moving with the object; the retreat is solved again from there. Only while segment 1
ended where segments 2, 3 begin (no update of segment 1 left unanswered), and while
at least ``MIN_SWING_HORIZON_S`` of the swing is left.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.spatial.transform import Rotation

from models.trajectory import Segment
from services.planner.errors import IKError
from services.planner.interpolate import segment_spline
from services.planner.online.outcome import UpdateOutcome
from services.planner.online.snapshot import pose_change

__all__ = ["MIN_SWING_HORIZON_S", "swing_open", "swing_over", "swing_update_for",
           "update_swing"]

#: [s] no update over a shorter rest of the swing (its QP needs room to move the nodes)
MIN_SWING_HORIZON_S = 0.15
#: the correction is ramped in over this fraction of the rest of the swing. CHOSEN: the
#: hand cannot jump at valid-from, where the swing starts on the current reference (in
#: the stack, vary 5 -> 3 cm/s seed 100, every swing QP with the whole correction at the
#: first node after it was primal infeasible), and should be done before the fingers
#: close on the object, in the second half of T2
RAMP_FRACTION = 0.5


def swing_open(up, t_act: float) -> bool:
    """Whether a swing update from ``t_act`` [s sim] may run (module docstring): the
    swing has started or starts within dt', enough of it is left, and segments 2, 3
    were made for segment 1's final pose (``grasp_pending`` false)."""
    g = up.segments.get("grasp")
    if g is None or up.pose_grasp is None or up.grasp_pending:
        return False
    vf = t_act + up.config.dt_prime
    return g.t_start < vf <= g.t_end - MIN_SWING_HORIZON_S


def _ramp(x: float) -> float:
    """The share of the correction at the fraction x of the rest of the swing: 0 at
    valid-from (the hand is where the reference is), all of it from
    :data:`RAMP_FRACTION` on, smooth (C1) in between."""
    s = min(1.0, max(0.0, x / RAMP_FRACTION))
    return s * s * (3.0 - 2.0 * s)


def _partial(dH: np.ndarray, w: float) -> np.ndarray:
    """A share ``w`` of the rigid motion dH: its rotation vector and translation scaled
    by w (identity at 0, dH at 1)."""
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(w * Rotation.from_matrix(dH[:3, :3]).as_rotvec()
                                       ).as_matrix()
    out[:3, 3] = w * dH[:3, 3]
    return out


def swing_over(up, t_act: float) -> bool:
    """No swing update from ``t_act`` [s sim] or later can run: too little is left."""
    g = up.segments.get("grasp")
    return g is None or t_act + up.config.dt_prime > g.t_end - MIN_SWING_HORIZON_S


def swing_update_for(up, transform_object_to_base: np.ndarray, velocity: np.ndarray | None,
                     t_act: float, min_change: tuple[float, float]) -> UpdateOutcome | None:
    """The swing update for an aim (H_0^o at T1, v [m/s]), or None when it is not needed:
    a still object, or the aim within ``min_change`` (position [m] over the rest of the
    swing, rotation [rad]) of what segments 2, 3 were made for."""
    if velocity is None:
        return None
    H, g = np.asarray(transform_object_to_base, dtype=float), up.segments["grasp"]
    dp, dr = pose_change(H, up.pose_grasp)
    dp += float(np.linalg.norm(np.asarray(velocity) - up.velocity_grasp)) * (g.t_end - t_act)
    if dp < min_change[0] and dr < min_change[1]:
        return None
    return update_swing(up, H, t_act, velocity)


def update_swing(up, transform_object_to_base: np.ndarray, t_act: float,
                 velocity: np.ndarray, verify: bool = True) -> UpdateOutcome:
    """The rest of segment 2 and segment 3 for the object H_0^o at T1 and its
    ``velocity`` [m/s] (module docstring), on the ``OnlineUpdater`` ``up``."""
    t0, c0 = time.perf_counter(), time.thread_time()
    H_new = np.asarray(transform_object_to_base, dtype=float)
    v_new = np.asarray(velocity, dtype=float).copy()
    out = UpdateOutcome(False, "swing", pose=H_new.copy(), velocity=v_new)
    g = up.segments["grasp"]
    vf = out.valid_from = t_act + up.config.dt_prime
    if not g.t_start < vf <= g.t_end - MIN_SWING_HORIZON_S:
        out.failure, out.reason = "horizon", "too little of the swing left"
        return out
    n = up.n["grasp"]
    q, qd, u, dt = up._nodes(g, vf, n)  # the rest of the swing, re-sampled
    out.phi_g = up.phi_grasp
    dH = H_new @ np.linalg.inv(up.pose_grasp)
    dv = v_new - up.velocity_grasp
    since_t1 = vf - g.t_start + dt * np.arange(n + 1)  # [s] node times after T1

    def moved(k: int) -> np.ndarray:  # ramped in: the hand cannot jump at t_v
        w = _ramp(k / n)
        H = _partial(dH, w) @ up.robot.fk(q[:, k], "hand")
        H[:3, 3] += w * dv * since_t1[k]
        return H

    targets = [moved(k) for k in range(n + 1)]
    t1 = time.perf_counter()
    try:
        q_end = up._ik(targets[-1], q[:, -1])
    except IKError as exc:
        out.failure, out.reason = "ik", str(exc)
        return out
    t2 = time.perf_counter()
    dqd_end = up._joint_rate_for(q_end, dv)  # the swing ends moving with the object
    dx_end = np.concatenate([q_end - q[:, -1], dqd_end])
    res, nodes = up._swing_qp(q, qd, u, dt, np.zeros(14), dx_end, targets)
    if nodes is None:
        out.failure, out.reason = "qp", f"OSQP (swing): {res.status}"
        return out
    duration = g.t_end - vf
    g_new = Segment("grasp", vf, duration, segment_spline(*nodes, duration))
    return up._with_retreat(out, res, g_new, q_end, dqd_end, (t0, c0, t1, t2), verify)
