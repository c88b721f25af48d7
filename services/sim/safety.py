"""The safety monitor: what a robot's safety layer would call unsafe, from the sim's truth.

Independent of the controller: it reads only what the physics did in each 1 ms step
(the joint state, the torque the motors were driven with, contacts, the object's pose)
and never feeds anything back into the loop. Each kind of event is counted at its onset
(a condition that becomes true) and re-armed when the condition clears, so a sustained
violation is one event, with the sim time it began:

``torque_saturation``
    a joint's motor torque at its rated torque (Table A.8 / 0.4, the hardware's limit and
    the controller's clip) for at least ``saturation_min_s`` without a break;
``joint_position_limit``
    |q_i| within ``position_margin`` of the joint limit q_max of Table A.8 (the joint
    stop; PyBullet's limit constraint holds the joint there);
``joint_velocity_limit``
    |qd_i| above the velocity bound qd_max of Table A.8 (the thesis' 0.4 x the iiwa's
    rated speeds, which every plan keeps) by more than ``velocity_tolerance``;
``torque_rate``
    a motor torque change within one step above ``torque_jump_fraction`` x the rated
    torque (a torque step the drives and the gearboxes should never see);
``self_collision``
    two robot links that are neither neighbours nor parts of the hand in contact;
``support_collision``
    any robot link touching the support the object stands on;
``object_force``
    the robot's total contact normal force on the object above ``object_force_max``
    (more than the SDH2 squeezes statically: only an impact or the arm pushing gives it)
    for at least ``object_force_min_s``;
``object_knocked``
    before the grasp (the hand's motors have not yet been driven faster than
    ``closing_speed``: the fingers are still open), the object moved more than
    ``knock_translation`` or turned more than ``knock_rotation`` from where it was placed
    (latched: at most once per episode). The arm or the open hand hitting the object
    knocks it; the push of the closing fingers is the grasp (its size at lift-off is
    kept as a peak). On a moving support (issue 17) the pose is the object's in the
    support's frame, against the one it was placed at: the carried object is not knocked.

Besides the counts, ``peaks`` keeps per episode how close the run came to each bound
(ratios to the limit, the largest object force, the object's shift when it was taken).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from models.params import LIMITS, TAU_RATED, TIME_STEP
from models.robot_description import FINGERTIP_LINKS
from models.rotations import rotation_angle_between
from schemas.perception import UNSAFE_KINDS

KINDS = UNSAFE_KINDS
#: the kinds judged joint by joint, and the joints' names in the events
JOINT_KINDS = ("torque_saturation", "joint_position_limit", "joint_velocity_limit",
               "torque_rate")
JOINT_NAMES = tuple(f"joint {i + 1}" for i in range(7))


@dataclass(frozen=True)
class SafetyLimits:
    """The monitor's thresholds (SI units); the defaults are argued in docs/models.md."""

    q_max: tuple[float, ...] = LIMITS.q_max  # [rad] Table A.8
    qd_max: tuple[float, ...] = LIMITS.qd_max  # [rad/s] Table A.8
    tau_rated: tuple[float, ...] = tuple(float(v) for v in TAU_RATED)  # [N m]
    position_margin: float = float(np.deg2rad(0.5))  # [rad] "at the stop"
    velocity_tolerance: float = 0.05  # [-] relative excess over qd_max that counts
    saturation_fraction: float = 0.999  # [-] of the rated torque: saturated
    saturation_min_s: float = 0.010  # [s] sustained saturation that counts
    torque_jump_fraction: float = 0.10  # [-] of the rated torque within one 1 ms step
    object_force_max: float = 60.0  # [N] total normal force of the robot on the object
    object_force_min_s: float = 0.005  # [s] sustained force that counts (not one impulse)
    knock_translation: float = 0.005  # [m]
    knock_rotation: float = float(np.deg2rad(3.0))  # [rad]
    closing_speed: float = 0.05  # [rad/s] finger motor speed that begins a grasp


@dataclass(frozen=True)
class SafetyEvent:
    """One unsafe event: its kind, the sim time it began, where, its value and limit."""

    kind: str
    t: float  # [s sim]
    where: str  # joint "joint 4", link pair "link_a|link_b", link name, or "object"
    value: float  # SI unit of the kind (N m, rad, rad/s, N, m), or 1.0 for a contact
    limit: float


@dataclass(frozen=True)
class StepTruth:
    """What the physics did in one step, as the monitor reads it."""

    t: float  # [s sim]
    q: np.ndarray  # [rad]
    qd: np.ndarray  # [rad/s]
    finger_motor_speed: float  # [rad/s] the fastest finger motor's driven speed
    tau_motor: np.ndarray  # [N m] the torque the motors were driven with
    object_contacts: tuple[tuple[str, float], ...]  # (robot link, normal force [N])
    object_on_support: bool
    support_links: tuple[str, ...]  # robot links touching the support
    self_collisions: tuple[tuple[str, str], ...] | None  # None: not checked this step
    transform_object_to_base: np.ndarray
    #: H_0^s of a moving support (None: a still one, the object judged in the base frame)
    transform_support_to_base: np.ndarray | None = None


@dataclass
class SafetyMonitor:
    """Counts onsets of unsafe conditions, step by step (pure: no physics, no bus)."""

    limits: SafetyLimits = field(default_factory=SafetyLimits)

    def __post_init__(self) -> None:
        lim = self.limits
        tau_rated = np.asarray(lim.tau_rated, dtype=float)
        qd_max = np.asarray(lim.qd_max, dtype=float)
        q_max = np.asarray(lim.q_max, dtype=float)
        # the per-joint bounds, computed once (the step runs at 1 kHz)
        self._const = {
            "tau_rated": tau_rated, "qd_max": qd_max, "q_max": q_max,
            "tau_saturated": lim.saturation_fraction * tau_rated,
            "q_stop": q_max - lim.position_margin,
            "qd_bound": qd_max * (1.0 + lim.velocity_tolerance),
            "jump_bound": lim.torque_jump_fraction * tau_rated,
        }
        self.reset(np.eye(4))

    def reset(self, transform_object_to_base: np.ndarray,
              transform_support_to_base: np.ndarray | None = None) -> None:
        """A new episode with the object placed at H_0^o (on a moving support at H_0^s:
        the placement is kept in the support's frame): counts and peaks start again."""
        self.counts = dict.fromkeys(KINDS, 0)
        self._H_placed = _on_support(transform_object_to_base, transform_support_to_base)
        self._active: set[tuple[str, str]] = set()  # conditions currently true
        self._saturated_since = np.full(7, np.nan)
        self._saturating = False  # some joint saturated at the last step
        self._force_since: float | None = None
        self._tau_prev: np.ndarray | None = None
        self._taken = False
        self._closing = False
        self._knocked = False
        self._joints_active: dict[str, set[int]] = {kind: set() for kind in JOINT_KINDS}
        self.peaks = {"qd_over_limit": 0.0, "tau_over_rated": 0.0,
                      "tau_jump_over_rated": 0.0, "object_force_n": 0.0,
                      "object_shift_at_take_m": None}

    # ------------------------------------------------------------ edge logic
    def _edge(self, kind: str, where: str, now: bool, t: float, value: float,
              limit: float, out: list[SafetyEvent]) -> None:
        """Emit an event when (kind, where) becomes true; re-arm when it clears."""
        key = (kind, where)
        if now and key not in self._active:
            self._active.add(key)
            self.counts[kind] += 1
            out.append(SafetyEvent(kind, t, where, float(value), float(limit)))
        elif not now:
            self._active.discard(key)

    def _joints(self, s: StepTruth, out: list[SafetyEvent]) -> None:
        lim, c = self.limits, self._const
        tau = np.asarray(s.tau_motor, dtype=float)
        q, qd = np.asarray(s.q, dtype=float), np.asarray(s.qd, dtype=float)
        saturated = np.abs(tau) >= c["tau_saturated"]
        any_saturated = bool(saturated.any())
        if any_saturated or self._saturating:
            self._saturated_since = np.where(
                saturated, np.where(np.isnan(self._saturated_since), s.t,
                                    self._saturated_since), np.nan)
            # an onset is reported at the step the saturation has lasted saturation_min_s
            sustained = saturated & (s.t - np.nan_to_num(self._saturated_since, nan=s.t)
                                     >= lim.saturation_min_s - 0.5 * TIME_STEP)
        else:  # nothing saturated now or before: every entry stays NaN (the 1 kHz path)
            sustained = saturated
        self._saturating = any_saturated  # some entry of _saturated_since is not NaN
        jump = (np.zeros(7) if self._tau_prev is None else np.abs(tau - self._tau_prev))
        self._tau_prev = tau.copy()
        pk = self.peaks
        pk["qd_over_limit"] = max(pk["qd_over_limit"], float((np.abs(qd) / c["qd_max"]).max()))
        pk["tau_over_rated"] = max(pk["tau_over_rated"],
                                   float((np.abs(tau) / c["tau_rated"]).max()))
        pk["tau_jump_over_rated"] = max(pk["tau_jump_over_rated"],
                                        float((jump / c["tau_rated"]).max()))
        conditions = (
            ("torque_saturation", sustained, tau, c["tau_rated"]),
            ("joint_position_limit", np.abs(q) >= c["q_stop"], q, c["q_max"]),
            ("joint_velocity_limit", np.abs(qd) > c["qd_bound"], qd, c["qd_max"]),
            ("torque_rate", jump > c["jump_bound"], jump, c["jump_bound"]),
        )
        # only joints whose condition holds or was holding can change an edge; visited
        # joint by joint, kinds in order, as the events of one step are listed
        todo = []
        for kind, now, value, limit in conditions:
            armed = self._joints_active[kind]
            if armed or now.any():
                todo += [(i, kind, now, value, limit)
                         for i in armed | {int(i) for i in np.flatnonzero(now)}]
        if not todo:
            return
        rank = {kind: n for n, kind in enumerate(JOINT_KINDS)}
        for i, kind, now, value, limit in sorted(todo, key=lambda x: (x[0], rank[x[1]])):
            t = float(self._saturated_since[i]) if kind == "torque_saturation" and now[i] else s.t
            self._edge(kind, JOINT_NAMES[i], bool(now[i]), t, value[i], limit[i], out)
            armed = self._joints_active[kind]
            if now[i]:
                armed.add(i)
            else:
                armed.discard(i)

    def _set_edges(self, kind: str, now: set[str], t: float, out: list[SafetyEvent]) -> None:
        """Edges of a kind whose condition is a set of places (links, link pairs)."""
        for where in {w for k, w in self._active if k == kind} - now:
            self._active.discard((kind, where))
        for where in sorted(now):
            self._edge(kind, where, True, t, 1.0, 0.0, out)

    def _contacts(self, s: StepTruth, out: list[SafetyEvent]) -> None:
        lim = self.limits
        if s.self_collisions is not None:  # checked at a lower rate: else keep the state
            self._set_edges("self_collision", {f"{a}|{b}" for a, b in s.self_collisions},
                            s.t, out)
        self._set_edges("support_collision", set(s.support_links), s.t, out)
        force = float(sum(max(0.0, f) for _, f in s.object_contacts))
        self.peaks["object_force_n"] = max(self.peaks["object_force_n"], force)
        if force > lim.object_force_max:
            if self._force_since is None:
                self._force_since = s.t
        else:
            self._force_since = None
        sustained = (self._force_since is not None
                     and s.t - self._force_since >= lim.object_force_min_s - 0.5 * TIME_STEP)
        self._edge("object_force", "object", sustained,
                   self._force_since if sustained else s.t, force, lim.object_force_max, out)

    def _object(self, s: StepTruth, out: list[SafetyEvent]) -> None:
        lim = self.limits
        if self._taken:
            return
        H = _on_support(s.transform_object_to_base, s.transform_support_to_base)
        H0 = self._H_placed
        moved = float(np.linalg.norm(H[:3, 3] - H0[:3, 3]))
        links = {link for link, _ in s.object_contacts}
        if set(FINGERTIP_LINKS) <= links and not s.object_on_support:
            self._taken = True
            self.peaks["object_shift_at_take_m"] = moved
            return
        self._closing = self._closing or s.finger_motor_speed > lim.closing_speed
        if self._knocked or self._closing:
            return
        turned = rotation_angle_between(H[:3, :3], H0[:3, :3])
        if moved > lim.knock_translation or turned > lim.knock_rotation:
            self._knocked = True
            self.counts["object_knocked"] += 1
            value, limit = ((moved, lim.knock_translation)
                            if moved / lim.knock_translation >= turned / lim.knock_rotation
                            else (turned, lim.knock_rotation))
            out.append(SafetyEvent("object_knocked", s.t, "object", value, limit))

    def step(self, s: StepTruth) -> list[SafetyEvent]:
        """The events whose onset is this step (usually none)."""
        out: list[SafetyEvent] = []
        self._joints(s, out)
        self._contacts(s, out)
        self._object(s, out)
        return out


def _on_support(transform_object_to_base: np.ndarray,
                transform_support_to_base: np.ndarray | None) -> np.ndarray:
    """H_s^o, the object in a moving support's frame; H_0^o itself for a still one."""
    H = np.asarray(transform_object_to_base, dtype=float)
    if transform_support_to_base is None:
        return H.copy()
    Hs = np.asarray(transform_support_to_base, dtype=float)
    out = np.eye(4)
    out[:3, :3] = Hs[:3, :3].T @ H[:3, :3]
    out[:3, 3] = Hs[:3, :3].T @ (H[:3, 3] - Hs[:3, 3])
    return out


def safety_peak_counters(peaks: dict) -> dict[str, int]:
    """The episode's peaks as heartbeat counters (integers, the unit in the name):
    ratios to their limits in per mille, the object force in mN, the shift in um
    (-1 while the object has not been taken)."""
    shift = peaks["object_shift_at_take_m"]
    return {"peak_qd_over_limit_permille": round(1e3 * peaks["qd_over_limit"]),
            "peak_tau_over_rated_permille": round(1e3 * peaks["tau_over_rated"]),
            "peak_tau_jump_over_rated_permille": round(1e3 * peaks["tau_jump_over_rated"]),
            "peak_object_force_mn": round(1e3 * peaks["object_force_n"]),
            "object_shift_at_take_um": -1 if shift is None else round(1e6 * shift)}
