"""Re-check of an online update's limits on its splines (Sec. 4.5)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from models.camera import image_margin, project
from models.params import CAMERA, LIMITS
from models.robot import Robot
from models.trajectory import Segment
from services.planner.online.linearise import frame_id

__all__ = ["offset_within_bounds", "verify_segments"]


def verify_segments(robot: Robot, segments: dict[str, Segment], names: tuple[str, ...],
                    t_from: float, rate_hz: float = 250.0,
                    object_position: np.ndarray | None = None,
                    object_velocity: np.ndarray | None = None,
                    t_object: float = 0.0) -> dict[str, float]:
    """Worst margins (positive = inside Table A.8) of ``names`` on a grid from t_from.

    Torques by the full inverse dynamics D qdd + C qd + g (RNEA), as the offline
    verifier (``services.planner.verify``); image bounds (4.36) of the object origin
    when ``object_position`` is given (approach only): d_0^o at ``t_object`` [s], a
    moving object at ``object_velocity`` [m/s] elsewhere at the other times.
    """
    q_max, qd_max = np.asarray(LIMITS.q_max), np.asarray(LIMITS.qd_max)
    tau_max = np.asarray(LIMITS.tau_max)
    model, data = robot.model, robot.data
    m = {"joint": np.inf, "velocity": np.inf, "torque": np.inf, "finite": 0.0}
    for name in names:
        s = segments[name]
        a = max(t_from, s.t_start)
        n = max(int(np.ceil((s.t_end - a) * rate_hz)) + 1, 2)
        t = np.linspace(a, s.t_end, n)
        q, qd, qdd = s.sample(t)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(qdd))):
            m["finite"] = -1.0
            return m
        m["joint"] = min(m["joint"], float(np.min(q_max[:, None] - np.abs(q))))
        m["velocity"] = min(m["velocity"], float(np.min(qd_max[:, None] - np.abs(qd))))
        tau = np.empty((n, 7))
        for i in range(n):
            tau[i] = pin.rnea(model, data, q[:, i], qd[:, i], qdd[:, i])
        m["torque"] = min(m["torque"], float(np.min(tau_max[None, :] - np.abs(tau))))
        if name == "approach" and object_position is not None:
            fid = frame_id(model, "camera")
            R = np.empty((n, 3, 3))
            d = np.empty((n, 3))
            for i in range(n):
                pin.forwardKinematics(model, data, q[:, i])
                H = pin.updateFramePlacement(model, data, fid)
                R[i], d[i] = H.rotation, H.translation
            d_o = object_position[None, :]
            if object_velocity is not None:
                d_o = d_o + np.outer(t - t_object, object_velocity)
            p_c = np.einsum("nji,nj->ni", R, d_o - d)  # R' (d_o - d_c)
            margin = image_margin(project(p_c, CAMERA), LIMITS.image_min, LIMITS.image_max)
            # a sample behind the camera (NaN pixel) fails the check
            m["image"] = -np.inf if np.any(np.isnan(margin)) else float(np.min(margin))
    return m


def offset_within_bounds(moved: Segment, planned: Segment, ik_margin: float,
                         q6_max: float | None) -> bool:
    """Whether a wire copy ``moved`` of ``planned`` (``OnlineUpdater.continuous``) keeps,
    every 10 ms: q within q_max (1 - ``ik_margin``); |qd| within the joint-speed limits
    of Table A.8 or, where the plan itself is faster between its nodes, the plan's own
    |qd| (a constant offset changes no speed, so only a fade's added speed counts); and
    |q6| within ``q6_max`` [rad] or ``planned``'s largest |q6| (2e-4 rad for a fade's
    rounding; None: no wrist bound)."""
    t = np.linspace(moved.t_start, moved.t_end, max(2, int(moved.duration / 0.01) + 1))
    q, qd, _ = moved.sample(t)
    q_plan, qd_plan, _ = planned.sample(t)
    q_bound = np.asarray(LIMITS.q_max) * (1.0 - ik_margin)
    if np.any(np.abs(q) > q_bound[:, None]):
        return False
    qd_bound = np.maximum(np.asarray(LIMITS.qd_max)[:, None], np.abs(qd_plan))
    if np.any(np.abs(qd) > qd_bound + 1e-12):
        return False
    if q6_max is None:
        return True
    q6_cap = max(q6_max, float(np.abs(q_plan[5]).max()))
    return bool(np.all(np.abs(q[5]) <= q6_cap + 2e-4))  # [rad] a fade's rounding
