"""Independent verification of a plan on its interpolated splines, sampled at 1 kHz.

Uses only the splines (not the NLP nodes) and the pinocchio model (not the CasADi one):

- joint, velocity and torque limits of Table A.8, the torque by the FULL inverse
  dynamics D qdd + C qd + g (RNEA, Coriolis included);
- finger joint, rate and acceleration limits;
- approach: object origin inside the image (4.36) and in front of the camera, and G
  above the funnel (4.43);
- continuity of position, velocity and acceleration at the junctions of the robot
  segments (4.63a) and of the fingers at the ends of the grasp window (4.63b).

Each check reports its worst margin (positive = inside the limit, in the unit named in
``UNITS``); ``VerificationReport.ok`` is False when a hard check is violated.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from models.camera import image_margin, project
from models.hand import finger_points
from models.params import CAMERA, LIMITS, Limits
from services.planner.grasp import rot_x

__all__ = ["VerificationReport", "sample_segment", "verify_plan", "UNITS"]

RATE_HZ = 1000.0
UNITS = {
    "joint": "rad", "velocity": "rad/s", "torque": "N m", "finger_joint": "rad",
    "finger_velocity": "rad/s", "finger_acceleration": "rad/s^2", "image": "px",
    "camera_depth": "m", "funnel": "m", "continuity_q": "rad", "continuity_qd": "rad/s",
    "continuity_qdd": "rad/s^2", "grasp_point": "m", "channel_consistency": "rad/s",
}
#: tolerances of the hard checks (a margin below -tol fails)
TOLERANCES = {
    "joint": 0.0, "velocity": 0.0, "torque": 0.0, "finger_joint": 1e-6,
    "finger_velocity": 1e-6, "finger_acceleration": 1e-6, "image": 0.0,
    "camera_depth": 0.0, "funnel": 0.001, "continuity_q": 1e-6, "continuity_qd": 1e-6,
    "continuity_qdd": 1e-4,
}


@dataclass
class VerificationReport:
    """Worst margins of every check; ``violations`` lists the failed hard checks."""

    margins: dict[str, float] = field(default_factory=dict)
    violations: list[str] = field(default_factory=list)
    samples: int = 0

    @property
    def ok(self) -> bool:
        return not self.violations

    def summary(self) -> str:
        if self.ok:
            return "verified"
        return "verification failed: " + ", ".join(
            f"{v} margin {self.margins[v]:.4g} {UNITS.get(v, '')}" for v in self.violations)


def sample_segment(spline: object, duration: float, rate_hz: float = RATE_HZ
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t, q, qd, qdd) of a 21-channel segment at ``rate_hz`` incl. both ends (4.62)."""
    n = int(np.floor(duration * rate_hz)) + 1
    t = np.linspace(0.0, duration, max(n, 2))
    vals = spline.evaluate(np.clip(t / duration, 0.0, 1.0))  # type: ignore[attr-defined]
    return t, vals[:, 0:7], vals[:, 7:14], vals[:, 14:21]


def verify_plan(planner: object, outcome: object, limits: Limits = LIMITS,
                require_acceleration_continuity: bool | None = None) -> VerificationReport:
    """Check a solved ``PlanOutcome`` (see the module docstring). Never raises."""
    rep = VerificationReport()
    robot = planner.robot  # type: ignore[attr-defined]
    cfg = planner.config  # type: ignore[attr-defined]
    splines = outcome.splines  # type: ignore[attr-defined]
    T1, T2, T3 = outcome.durations  # type: ignore[attr-defined]
    durations = {"approach": T1, "grasp": T2, "retreat": T3, "fingers": T2}
    q_max, qd_max = np.asarray(limits.q_max), np.asarray(limits.qd_max)
    tau_max = np.asarray(limits.tau_max)
    m = {k: np.inf for k in ("joint", "velocity", "torque")}
    sampled = {}
    model, data = robot.model, robot.data
    for name in ("approach", "grasp", "retreat"):
        t, q, qd, qdd = sample_segment(splines[name], durations[name])
        sampled[name] = (t, q, qd, qdd)
        rep.samples += len(t)
        m["joint"] = min(m["joint"], float(np.min(q_max - np.abs(q))))
        m["velocity"] = min(m["velocity"], float(np.min(qd_max - np.abs(qd))))
        tau = np.array([pin.rnea(model, data, q[i], qd[i], qdd[i]) for i in range(len(t))])
        m["torque"] = min(m["torque"], float(np.min(tau_max - np.abs(tau))))
        # spline channels: d/dt of the position channel vs the velocity channel
        dq = np.gradient(q, t, axis=0)
        m["channel_consistency"] = min(m.get("channel_consistency", np.inf),
                                       -float(np.max(np.abs(dq - qd))))
    # approach: image bounds and funnel at every sample
    t, q, _, _ = sampled["approach"]
    d_o = outcome.object_pose[:3, 3]  # type: ignore[attr-defined]
    d_g = outcome.grasp_point  # type: ignore[attr-defined]
    R_gg = outcome.rotation_grasp @ rot_x(np.pi) @ np.diag([-1.0, -1.0, 1.0])  # type: ignore
    p_G0 = finger_points(planner.q_h0)["G"]  # type: ignore[attr-defined]
    sx2, sy2 = cfg.funnel_sigma2
    p_c = np.empty((len(t), 3))  # the object origin in the camera frame (4.35)
    fun = np.inf
    v_o = getattr(outcome, "object_velocity", None)
    v_o = np.zeros(3) if v_o is None else np.asarray(v_o, dtype=float)
    for i in range(len(t)):
        frames = robot.fk_all(q[i])
        H_c, H_h = frames["camera"], frames["hand"]
        shift = v_o * (t[i] - T1)  # a moving object: behind its grasp-time pose
        p_c[i] = H_c[:3, :3].T @ (d_o + shift - H_c[:3, 3])
        p = R_gg.T @ (H_h[:3, 3] + H_h[:3, :3] @ p_G0 - d_g - shift)
        f = cfg.funnel_height * (1 - np.exp(-0.5 * (p[0] ** 2 / sx2 + p[1] ** 2 / sy2)))
        fun = min(fun, float(p[2] - f))
    # (4.36) at the samples in front of the camera (behind it: NaN, counted by the depth)
    margin = image_margin(project(p_c, CAMERA), limits.image_min, limits.image_max)
    front = ~np.isnan(margin)
    img = float(np.min(margin[front])) if np.any(front) else np.inf
    m["image"], m["camera_depth"], m["funnel"] = img, float(np.min(p_c[:, 2])), fun
    # grasp: G against g (soft, reported)
    t, q, _, _ = sampled["grasp"]
    t_h, qh, qdh, qddh = sample_segment(splines["fingers"], T2)
    worst = 0.0
    for i in range(len(t)):
        H = robot.fk(q[i], "hand")
        worst = max(worst, float(np.linalg.norm(H[:3, 3] + H[:3, :3] @ finger_points(qh[i])["G"]
                                                - d_g - v_o * t[i])))
    m["grasp_point"] = -worst
    # fingers
    m["finger_joint"] = float(min(np.min(qh - np.asarray(limits.q_h_min)),
                                  np.min(np.asarray(limits.q_h_max) - qh)))
    m["finger_velocity"] = float(np.min(np.asarray(limits.qd_h_max) - np.abs(qdh)))
    m["finger_acceleration"] = float(np.min(np.asarray(limits.qdd_h_max) - np.abs(qddh)))
    # continuity at the junctions (4.63): robot 1->2, 2->3; fingers hold before / after
    jumps = {"continuity_q": 0.0, "continuity_qd": 0.0, "continuity_qdd": 0.0}
    ends = [(sampled["approach"], -1, sampled["grasp"], 0),
            (sampled["grasp"], -1, sampled["retreat"], 0)]
    for a, ia, b, ib in ends:
        for key, ch in (("continuity_q", 1), ("continuity_qd", 2), ("continuity_qdd", 3)):
            jumps[key] = max(jumps[key], float(np.max(np.abs(a[ch][ia] - b[ch][ib]))))
    # robot at rest at both ends of the whole plan, fingers at rest outside the window
    rest = [sampled["approach"][2][0], sampled["retreat"][2][-1], qdh[0], qdh[-1]]
    jumps["continuity_qd"] = max([jumps["continuity_qd"]]
                                 + [float(np.max(np.abs(v))) for v in rest])
    for key, val in jumps.items():
        m[key] = -val
    rep.margins = m
    need_acc = (cfg.match_junction_acceleration if require_acceleration_continuity is None
                else require_acceleration_continuity)
    for key, tol in TOLERANCES.items():
        if key == "continuity_qdd" and not need_acc:
            continue
        if m[key] < -tol:
            rep.violations.append(key)
    return rep
