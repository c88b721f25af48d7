"""The schedule of Sec. 4.5 on a plan: segment 1 in a loop, segments 2 and 3 once."""

from __future__ import annotations

import time

import numpy as np

from models.robot import Robot
from models.trajectory import Segment
from schemas.planning import Plan, TrajectoryUpdate
from services.planner.errors import IKError
from services.planner.ik import hand_ik
from services.planner.interpolate import segment_spline, spline_of
from services.planner.online.config import OnlineConfig
from services.planner.online.linearise import twist
from services.planner.online.outcome import UpdateOutcome
from services.planner.online.qp import QPResult, SegmentQP
from services.planner.online.regrasp import hand_motion, plan_grasp, reselect
from services.planner.online.verify import offset_within_bounds, verify_segments

__all__ = ["OnlineUpdater", "UpdateOutcome"]


#: the first pass of a re-linearised grasp QP tracks within this many bands
RELINEARISE_BAND = 10.0


def joint_offset(segment: Segment, dq: np.ndarray) -> np.ndarray:
    """The control-point offset that moves a segment's joint positions by dq [rad]: on
    the q channels only of a 21-channel (q, qd, u) segment (4.47)-(4.61)."""
    dim = segment.spline.dim
    return dq if dim == len(dq) else np.concatenate([dq, np.zeros(dim - len(dq))])


def _dev(res: QPResult) -> float:
    return float(max(np.abs(res.dq).max(), np.abs(res.dqd).max(), np.abs(res.du).max(),
                     abs(res.ddt)))


class OnlineUpdater:
    """Updates of a plan for a changed object pose (Sec. 4.5); pure computation.

    Mapping of a pose change onto the segments (documented choice): the grasp frame is
    rigid on the object, so a change Delta H = H_new H_ref^-1 moves every hand pose of
    the plan rigidly: H_h,new = Delta H H_h(q*). The grasp angle, the grasp state and
    the finger trajectory (4.19) are kept (the thesis does not re-plan them online).

    The IK is the closed form (``services.planner.ik.hand_ik``, exact, within the QP's
    joint bounds). When the moved grasp pose is out of reach, the grasp angle phi_g is
    re-selected (``regrasp.reselect``: the nearest angle whose poses at T1 and at the
    swing's end are reachable) and every hand pose moves with Delta of
    ``regrasp.hand_motion`` instead of the object motion alone (``regrasped``).

    - approach (4.68) over [t_act + dt', T1]: x_S from the current reference (4.69),
      x_T = [IK(Delta H H_h(q*_N)), qd*_N] (velocities kept; a moving object's velocity
      change dv adds J_h^+ [dv; 0]), du_0 = du_N = 0;
    - grasp (once): x_S = the new approach end, x_T = [IK(Delta H H_h(q*_NG)), qd*_NG],
      plus linearised tracking J_h dq_k = twist(Delta H H_h(q*_k), H_h(q*_k)) at the
      interior nodes ((4.24)-(4.26) linearised; beyond the thesis' (4.68)), T2 fixed
      (d(dt) = 0: the fingers keep their timing);
    - retreat (once): x_S = the new grasp end, x_T unchanged (the thesis).

    A moving object (issue 17): the poses are those at the grasp time T1 (the end of
    segment 1) and ``velocity`` v_o [m/s, base] is the object's: the image rows and the
    image check of segment 1 see the object origin at d_0^o + v_o (t_k - T1), and the
    swing, made for the velocity of the pose it was made for, moves each hand pose of
    node k by the change of that velocity times t_k - T1 as well as by Delta H.
    """

    SEGMENTS = ("approach", "grasp", "retreat", "fingers")
    FADE_FRACTIONS = (1.0, 0.5, 0.25)  # of the retreat: ``continuous``'s fades

    def __init__(self, robot: Robot | None = None, config: OnlineConfig | None = None,
                 n_approach: int = 20, n_grasp: int = 10, n_retreat: int = 20) -> None:
        self.robot = robot or Robot()
        self.config = cfg = config or OnlineConfig()
        self.model = self.robot.model
        self.data = self.model.createData()
        self.n = {"approach": n_approach, "grasp": n_grasp, "retreat": n_retreat}
        deg = cfg.wrist_fold_max_deg
        self.q6_cap = q6 = None if deg is None else float(np.radians(deg))  # [rad] or off
        self.qp = {
            # the joint bound of every QP is the one the IK keeps (cfg.ik_margin)
            "approach": SegmentQP(n_approach + 1, image=True, weights=cfg.weights,
                                  image_margin=cfg.image_margin,
                                  margins=(cfg.ik_margin, 0.02, 0.02), q6_max=q6),
            # the swing's velocity peaks sit between nodes: a wider qd margin (6 %)
            "grasp": SegmentQP(n_grasp + 1, track=True, weights=cfg.weights,
                               margins=(cfg.ik_margin, 0.06, 0.02), q6_max=q6),
            "retreat": SegmentQP(n_retreat + 1, weights=cfg.weights,
                                 margins=(cfg.ik_margin, 0.02, 0.02), q6_max=q6),
        }
        self.segments: dict[str, Segment] = {}
        self.pose_approach: np.ndarray | None = None  # pose segment 1 was made for
        self.pose_grasp: np.ndarray | None = None  # pose segments 2, 3 were made for
        self.phi_approach = self.phi_grasp = float("nan")  # [rad] their grasp angles
        self.flipped = False  # g or g~ (4.8) of the plan
        self.wire_offsets_refused = 0  # segments 2, 3 sent unmoved (``continuous``)
        self._swing_end_cache: tuple[object, tuple, tuple[np.ndarray, np.ndarray]] | None = None
        self.t1_start = 0.0  # [s] start of the offline approach
        # [m/s] the object's velocity of pose_approach and of pose_grasp (issue 17)
        self.velocity_approach = np.zeros(3)
        self.velocity_grasp = np.zeros(3)

    # ------------------------------------------------------------------ state
    def reset(self, plan: Plan, transform_object_to_base: np.ndarray,
              velocity: np.ndarray | None = None) -> None:
        """Start from an offline plan made for H_0^o (at the grasp time, moving at
        ``velocity`` [m/s] for a moving object)."""
        self.segments = {s.name: Segment(s.name, s.t_start, s.duration, spline_of(s))
                         for s in plan.segments}
        H = np.asarray(transform_object_to_base, dtype=float).copy()
        self.pose_approach, self.pose_grasp = H, H.copy()
        v = np.zeros(3) if velocity is None else np.asarray(velocity, dtype=float).copy()
        self.velocity_approach, self.velocity_grasp = v, v.copy()
        self.t1_start = self.segments["approach"].t_start
        a = self.segments["approach"]
        q_end = a.sample(np.array([a.t_end]))[0][:, 0]
        grasp = plan_grasp(H, self.robot.fk(q_end, "hand"))  # None: no re-selection
        self.phi_approach = self.phi_grasp = float("nan") if grasp is None else grasp.phi_g
        self.flipped = False if grasp is None else grasp.flipped

    def commit(self, out: UpdateOutcome) -> None:
        """Adopt an update (after it was published)."""
        if not out.ok:
            raise ValueError("cannot commit a failed update")
        self.segments = dict(out.segments)
        if out.kind == "approach":
            self.pose_approach = out.pose
            self.phi_approach = out.phi_g
            if out.velocity is not None:
                self.velocity_approach = out.velocity.copy()
        else:
            if out.kind == "swing":  # segment 1 is over: the new aim is both segments'
                self.pose_approach, self.velocity_approach = out.pose, out.velocity.copy()
            self.pose_grasp = self.pose_approach.copy()
            self.phi_grasp = self.phi_approach
            self.velocity_grasp = self.velocity_approach.copy()

    @property
    def grasp_pending(self) -> bool:
        """Segments 2, 3 were made for another pose than segment 1's end."""
        return (self.pose_approach is not None
                and (not np.array_equal(self.pose_approach, self.pose_grasp)
                     or not np.array_equal(self.velocity_approach, self.velocity_grasp)
                     or not np.array_equal(self.phi_approach, self.phi_grasp,
                                           equal_nan=True)))

    def approach_open(self, t_act: float) -> bool:
        """The loop condition of Sec. 4.5: t_act < 0.9 T1 (from the plan's start)."""
        a = self.segments["approach"]
        return t_act < self.t1_start + self.config.stop_fraction * (a.t_end - self.t1_start)

    def message(self, out: UpdateOutcome, base_revision: int, revision: int
                ) -> TrajectoryUpdate:
        """The wire update: every segment of the new reference (shifted times included)
        and the wall time of its IK + QP + re-interpolation (``compute_wall_ms``).

        An approach update moves only the end position of segment 1 (its end velocity
        and torque stay), so until segments 2, 3 are updated for it (Sec. 4.5) they would
        start where segment 1 no longer ends: a step of the reference at T1 that the
        controller meets whenever that later update is lost or refused (a planner
        restart, a fault). The wire copy of segments 2, 3 is therefore moved by that
        constant joint offset (``Segment.offset``: the step closes in q, qd and qdd; to
        first order the swing follows the object); the updater keeps its own segments 2,
        3 as planned, the base of their update."""
        segs = [s.to_message() for s in self.continuous(out.segments)]
        wall = out.timings_ms.get("update")  # IK + QP + re-interpolation [ms]
        return TrajectoryUpdate(base_revision=base_revision, revision=revision,
                                valid_from=float(out.valid_from), segments=segs,
                                compute_wall_ms=None if wall is None else float(wall))

    def continuous(self, segments: dict[str, Segment]) -> list[Segment]:
        """The robot segments (and the fingers) in ``SEGMENTS`` order with segments 2, 3
        moved to start where segment 1 ends (``message``): the swing by the junction's
        gap, which changes no velocity or acceleration, the retreat by the gap fading to
        zero (``Segment.faded_offset``, so it still ends at rest at q_T) over the whole
        retreat or, if that leaves the bounds, over the first of ``FADE_FRACTIONS`` of it
        that keeps them (a fast fade leaves less of the gap where the planned retreat
        bends the wrist most). Beyond the bounds the updates keep (``_inside_bounds``)
        both go as planned (counted as ``wire_offsets_refused``)."""
        out = dict(segments)
        # (a swing updated while it runs starts after segment 1's end: nothing to close)
        if "approach" in out and "grasp" in out and (
                out["grasp"].t_start <= out["approach"].t_end + 1e-9):
            a, g = out["approach"], out["grasp"]
            gap = a.evaluate(a.t_end)[0] - g.evaluate(g.t_start)[0]  # [rad]
            moved = {"grasp": g.offset(joint_offset(g, gap))}
            r = out.get("retreat")
            if r is not None:
                moved["retreat"] = next((m for m in (r.faded_offset(gap, f) for f in
                                                     self.FADE_FRACTIONS)
                                         if self._inside_bounds(m, r)), None)
            if (r is None or moved["retreat"] is not None) and self._inside_bounds(
                    moved["grasp"], g):
                out.update(moved)
            else:
                self.wire_offsets_refused += 1
        return [out[n] for n in self.SEGMENTS if n in out]

    def _inside_bounds(self, moved: Segment, planned: Segment) -> bool:
        """``verify.offset_within_bounds`` with this updater's margins."""
        return offset_within_bounds(moved, planned, self.config.ik_margin, self.q6_cap)

    # ------------------------------------------------------------------ helpers
    def _ik(self, target: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
        """Closed-form IK nearest q_ref within the QP's joint bounds (``ik_margin``) and
        the wrist bound (or q_ref's own |q6| beyond it)."""
        return hand_ik(target, q_ref, self.config.ik_margin, q6_max=self._q6_limit(q_ref))

    def _q6_limit(self, q_ref: np.ndarray) -> float | None:
        """[rad] max(wrist bound, |q6| of q_ref), None without the bound."""
        return None if self.q6_cap is None else max(self.q6_cap, abs(float(q_ref[5])))

    def _motion(self, H_new: np.ndarray, phi_new: float, H_old: np.ndarray,
                phi_old: float) -> np.ndarray:
        """Delta of the plan's hand poses (``regrasp.hand_motion``; the object motion
        H_new H_old^-1 when phi_g is unchanged or unknown)."""
        if not np.isfinite(phi_old) or phi_new == phi_old:
            return H_new @ np.linalg.inv(H_old)
        return hand_motion(H_new, phi_new, H_old, phi_old, self.flipped)

    def _swing_end(self) -> tuple[np.ndarray, np.ndarray]:
        """q at the swing's end (T1 + T2) of segments 2, 3 and its hand pose moved to the
        pose and grasp angle of segment 1 (what the grasp update will aim at); cached
        on the state it depends on (the node may restore any earlier state)."""
        g = self.segments["grasp"]
        key = (g.t_start, self.pose_approach.tobytes(), self.phi_approach,
               self.pose_grasp.tobytes(), self.phi_grasp, self.velocity_approach.tobytes(),
               self.velocity_grasp.tobytes())
        c = self._swing_end_cache
        if c is not None and c[0] is g.spline and c[1] == key:
            return c[2]
        q_t2 = g.sample(np.array([g.t_end]))[0][:, 0]
        dH = self._motion(self.pose_approach, self.phi_approach, self.pose_grasp,
                          self.phi_grasp)
        value = (q_t2, self._carried(g.duration, dH @ self.robot.fk(q_t2, "hand")))
        self._swing_end_cache = (g.spline, key, value)
        return value

    def _carried(self, t_since_grasp: float, H: np.ndarray) -> np.ndarray:
        """Hand pose H of the swing ``t_since_grasp`` [s] after T1 moved by the change of
        the object's velocity (segment 1's against segments 2, 3's) over that time (H
        itself, the same array, when the velocity did not change: a still object)."""
        dv = self.velocity_approach - self.velocity_grasp
        if not np.any(dv):
            return H
        out = H.copy()
        out[:3, 3] += dv * t_since_grasp
        return out

    def _joint_rate_for(self, q: np.ndarray, dv: np.ndarray | None) -> np.ndarray:
        """dqd [rad/s] that adds the hand velocity dv [m/s] (base) at q, no turn: the
        minimum-norm solution of J_hand dqd = [dv; 0] (zeros without a change)."""
        if dv is None or not np.any(dv):
            return np.zeros(7)
        J = self.robot.jacobian(q, "hand")
        return np.linalg.pinv(J) @ np.concatenate([dv, np.zeros(3)])

    def _regrasp(self, out: UpdateOutcome, H_new: np.ndarray, q_end: np.ndarray
                 ) -> np.ndarray | None:
        """Re-select phi_g for the moved object (``regrasp.reselect``); fills ``out``;
        the new approach end, or None when no grasp angle qualifies."""
        cfg, phi = self.config, self.phi_approach
        if not (cfg.regrasp and np.isfinite(phi)):
            return None
        q_t2, hand_t2 = self._swing_end()
        sel = reselect(H_new, phi, self.flipped, self.pose_approach,
                       self.robot.fk(q_end, "hand"), q_end, hand_t2, q_t2, cfg.ik_margin,
                       np.deg2rad(cfg.regrasp_step_deg), np.deg2rad(cfg.regrasp_max_deg),
                       (self._q6_limit(q_end), self._q6_limit(q_t2)))
        if sel is None:
            return None
        out.phi_g, out.regrasped = sel.phi_g, True
        return sel.q_end

    @staticmethod
    def _nodes(seg: Segment, t0: float, n: int) -> tuple[np.ndarray, ...]:
        t = np.linspace(t0, seg.t_end, n + 1)
        q, qd, u = seg.sample(t)
        return q, qd, u, (seg.t_end - t0) / n

    @staticmethod
    def _shifted(segs: dict[str, Segment], shift: float) -> dict[str, Segment]:
        """The segments with those after the approach started ``shift`` [s] later."""
        out = dict(segs)
        if shift == 0.0:
            return out
        for name in ("grasp", "retreat", "fingers"):
            if name in out:
                s = out[name]
                out[name] = Segment(name, s.t_start + shift, s.duration, s.spline)
        return out

    # ------------------------------------------------------------------ updates
    def update_approach(self, transform_object_to_base: np.ndarray, t_act: float,
                        verify: bool = True, velocity: np.ndarray | None = None
                        ) -> UpdateOutcome:
        """Segment 1 over [t_act + dt', T1] for the new pose (4.68), (4.69); a moving
        object: H_0^o at T1 (the segment's end) and its ``velocity`` [m/s]."""
        t0, c0 = time.perf_counter(), time.thread_time()
        cfg = self.config
        H_new = np.asarray(transform_object_to_base, dtype=float)
        v_new = None if velocity is None else np.asarray(velocity, dtype=float).copy()
        out = UpdateOutcome(False, "approach", pose=H_new.copy(), velocity=v_new)
        a = self.segments["approach"]
        # before the plan has started, the whole approach is updated from its start
        vf = out.valid_from = max(t_act + cfg.dt_prime, a.t_start)
        if vf > a.t_end - cfg.min_horizon:
            out.failure, out.reason = "horizon", "approach horizon too short"
            return out
        N = self.n["approach"]
        q, qd, u, dt = self._nodes(a, vf, N)  # x*, u* re-sampled (Sec. 4.5)
        out.phi_g = self.phi_approach
        dH = H_new @ np.linalg.inv(self.pose_approach)
        target = dH @ self.robot.fk(q[:, -1], "hand")
        t1 = time.perf_counter()
        try:
            q_end = self._ik(target, q[:, -1])
            if self.config.regrasp:  # the swing's end at this grasp must be reachable too
                q_t2, hand_t2 = self._swing_end()
                self._ik(dH @ hand_t2, q_t2)
        except IKError as exc:
            out.ik_reason = str(exc)
            q_end = self._regrasp(out, H_new, q[:, -1])
            if q_end is None:
                out.failure, out.reason = "ik", f"{exc}; no grasp angle re-selected"
                out.timings_ms["ik"] = (time.perf_counter() - t1) * 1e3
                return out
        t2 = time.perf_counter()
        # a moving object: the hand meets it at its new velocity (that of the swing's start)
        dv = None if v_new is None else v_new - self.velocity_approach
        dx_end = np.concatenate([q_end - q[:, -1], self._joint_rate_for(q_end, dv)])
        d_o = H_new[:3, 3]
        if v_new is not None:  # the moving origin at the nodes' times
            d_o = d_o + np.outer(np.linspace(vf, a.t_end, N + 1) - a.t_end, v_new)
        res = self.qp["approach"].solve(self.model, self.data, q, qd, u, dt, np.zeros(14),
                                        dx_end, fix_u_end=True, ddt_max=cfg.ddt_max,
                                        object_position=d_o)
        t3 = time.perf_counter()
        out.timings_ms.update(ik=(t2 - t1) * 1e3, qp=(t3 - t2) * 1e3)
        if not res.ok:
            out.failure, out.reason = "qp", f"OSQP: {res.status}"
            return out
        duration = (a.t_end - vf) + N * res.ddt
        spline = segment_spline(q + res.dq, qd + res.dqd, u + res.du, duration)  # Sec. 4.4
        segs = self._shifted(self.segments, N * res.ddt)
        segs["approach"] = Segment("approach", vf, duration, spline)
        out.segments, out.changed, out.ddt = segs, ("approach",), res.ddt
        out.deviation, out.qp_method = _dev(res), res.method
        t4 = time.perf_counter()
        out.timings_ms["interp"] = (t4 - t3) * 1e3
        out.timings_ms["update"] = (t4 - t0) * 1e3
        out.timings_ms["update_cpu"] = (time.thread_time() - c0) * 1e3  # this thread's CPU
        out.ok = True
        if verify:
            # the moving object at T1 of the new segment 1 (ddt lengthens it)
            self._verify(out, H_new[:3, 3], v_new, vf + duration)
        return out

    def update_grasp_retreat(self, t_act: float, verify: bool = True) -> UpdateOutcome:
        """Segments 2 and 3 once, for the pose of the current segment 1 (Sec. 4.5)."""
        t0, c0 = time.perf_counter(), time.thread_time()
        cfg = self.config
        out = UpdateOutcome(False, "grasp_retreat", pose=self.pose_approach.copy())
        g, a = self.segments["grasp"], self.segments["approach"]
        vf = out.valid_from = t_act + cfg.dt_prime
        if vf > g.t_start:
            out.failure, out.reason = "horizon", "the grasp has started"
            return out
        Ng = self.n["grasp"]
        q, qd, u, dt = self._nodes(g, g.t_start, Ng)
        qa, qda, _ = a.sample(np.array([a.t_end]))
        dx_start = np.concatenate([qa[:, 0] - q[:, 0], qda[:, 0] - qd[:, 0]])
        dH = self._motion(self.pose_approach, self.phi_approach, self.pose_grasp,
                          self.phi_grasp)
        out.phi_g = self.phi_approach
        targets = [self._carried(k * dt, dH @ self.robot.fk(q[:, k], "hand"))
                   for k in range(Ng + 1)]  # the hand poses (4.24) moved with the object
        t1 = time.perf_counter()
        try:
            q_end = self._ik(self._carried(g.duration, dH @ self.robot.fk(q[:, -1], "hand")),
                             q[:, -1])
        except IKError as exc:
            out.failure, out.reason = "ik", str(exc)
            return out
        t2 = time.perf_counter()
        # a changed velocity of a moving object: the swing ends moving with it
        dqd_end = self._joint_rate_for(q_end, self.velocity_approach - self.velocity_grasp)
        dx_end = np.concatenate([q_end - q[:, -1], dqd_end])
        res, nodes = self._swing_qp(q, qd, u, dt, dx_start, dx_end, targets)
        if nodes is None:
            out.failure, out.reason = "qp", f"OSQP (grasp): {res.status}"
            return out
        g_new = Segment("grasp", g.t_start, g.duration, segment_spline(*nodes, g.duration))
        return self._with_retreat(out, res, g_new, q_end, dqd_end, (t0, c0, t1, t2), verify)

    def _with_retreat(self, out: UpdateOutcome, res: QPResult, g_new: Segment,
                      q_end: np.ndarray, dqd_end: np.ndarray, clocks: tuple[float, ...],
                      verify: bool) -> UpdateOutcome:
        """Finish a swing update: the retreat (once, (4.68)) from the new swing's end
        (q_end [rad], dqd_end [rad/s] added to its planned velocity), timings, checks.
        ``clocks``: (start, its thread CPU, IK start, QP start)."""
        t0, c0, t1, t2 = clocks
        r, Nr = self.segments["retreat"], self.n["retreat"]
        q3, qd3, u3, dt3 = self._nodes(r, r.t_start, Nr)
        dx3 = np.concatenate([q_end - q3[:, 0], dqd_end])
        res3 = self.qp["retreat"].solve(self.model, self.data, q3, qd3, u3, dt3, dx3,
                                        np.zeros(14), fix_u_end=False,
                                        ddt_max=self.config.ddt_max)
        t3 = time.perf_counter()
        out.timings_ms.update(ik=(t2 - t1) * 1e3, qp=(t3 - t2) * 1e3)
        if not res3.ok:
            out.failure, out.reason = "qp", f"OSQP (retreat): {res3.status}"
            return out
        d3 = r.duration + Nr * res3.ddt
        r_new = Segment("retreat", r.t_start, d3,
                         segment_spline(q3 + res3.dq, qd3 + res3.dqd, u3 + res3.du, d3))
        segs = dict(self.segments)
        segs["grasp"], segs["retreat"] = g_new, r_new
        out.segments, out.changed, out.ddt = segs, ("grasp", "retreat"), res3.ddt
        out.deviation = max(_dev(res), _dev(res3))
        out.qp_method = f"{res.method}+{res3.method}"
        t4 = time.perf_counter()
        out.timings_ms["interp"] = (t4 - t3) * 1e3
        out.timings_ms["update"] = (t4 - t0) * 1e3
        out.timings_ms["update_cpu"] = (time.thread_time() - c0) * 1e3
        out.ok = True
        if verify:
            self._verify(out, None)
        return out

    def _swing_qp(self, q: np.ndarray, qd: np.ndarray, u: np.ndarray, dt: float,
                  dx_start: np.ndarray, dx_end: np.ndarray, targets: list[np.ndarray]
                  ) -> tuple[QPResult, tuple[np.ndarray, ...] | None]:
        """The grasp QP (4.68) with the linearised tracking of the hand poses
        ``targets``; the new nodes (q, qd, u), None when infeasible.

        One pass about the planned swing (the thesis' linearisation). When the move is
        too large for it (the linearisation error beyond the tracking band: a moving
        object's swing after centimetres of approach updates, measured: circular 3 cm/s,
        junction moved by up to 8.8 deg, every grasp update infeasible), the QP is
        re-linearised: a pass with the band ``RELINEARISE_BAND`` times wider, then one
        about its result with the band as set (the ends fixed where the wide pass put
        them), twice at most."""
        tol = np.asarray(self.config.track_tol)
        qp = self.qp["grasp"]

        def solve(q, qd, u, dx_s, dx_e, band):
            tw = np.column_stack([twist(T, self.robot.fk(q[:, k], "hand"))
                                  for k, T in enumerate(targets)])
            return qp.solve(self.model, self.data, q, qd, u, dt, dx_s, dx_e, fix_u_end=True,
                            ddt_max=0.0, twists=tw, track_tol=band)

        res = solve(q, qd, u, dx_start, dx_end, tol)
        if res.ok:
            return res, (q + res.dq, qd + res.dqd, u + res.du)
        zero = np.zeros(14)
        for _ in range(2):  # re-linearise: a wide pass, then the band as set about it
            wide = solve(q, qd, u, dx_start, dx_end, RELINEARISE_BAND * tol)
            if not wide.ok:
                return res, None
            q, qd, u = q + wide.dq, qd + wide.dqd, u + wide.du
            dx_start = dx_end = zero  # the wide pass put the ends where they must be
            tight = solve(q, qd, u, zero, zero, tol)
            if tight.ok:
                return tight, (q + tight.dq, qd + tight.dqd, u + tight.du)
        return res, None

    # ------------------------------------------------------------------ verification
    def _verify(self, out: UpdateOutcome, object_position: np.ndarray | None,
                object_velocity: np.ndarray | None = None, t_object: float = 0.0) -> None:
        """Re-check joint, velocity and full-RNEA torque limits (and the image for the
        approach) of the changed segments from valid-from on, at ``verify_rate_hz``."""
        t0 = time.perf_counter()
        m = verify_segments(self.robot, out.segments, out.changed, out.valid_from,
                            self.config.verify_rate_hz, object_position, object_velocity,
                            t_object)
        out.margins = m
        out.timings_ms["verify"] = (time.perf_counter() - t0) * 1e3
        bad = [k for k, v in m.items() if not (np.isfinite(v) and v >= 0.0)]
        if bad:
            out.ok, out.failure = False, "verify"
            out.reason = "verification failed: " + ", ".join(f"{k} {m[k]:.3g}" for k in bad)
