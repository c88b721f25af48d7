"""The offline planner: optimal grasp and four trajectories (Sec. 4.1-4.4), verified.

Order of solution (Sec. 4): (4.7) -> (4.13) -> (4.17) -> (4.19) -> (4.30) -> (4.44),
(4.46), then B-spline interpolation (4.47)-(4.63) and an independent verification
(``services.planner.verify``). Every solver is built once in ``OfflinePlanner.__init__``
with the pose as a parameter and reused for every request.

Reliability additions (each switchable in ``PlannerConfig``; the thesis' path is the
first attempt of every request):

- reachable grasp angle (``reach_select``): (4.7) among the grasp angles whose hand
  pose (4.10) the closed-form IK (``services.planner.ik.hand_ik``) reaches with a joint
  margin, (4.13) deciding g / g~ at each angle; one pass, no retry needed;
- tilt search: when a downstream problem fails (or, without ``reach_select``, the hand
  pose of (4.7) is out of reach), the next larger grasp angles are tried
  (``phi_search_deg``);
- fallback: when a downstream problem fails, the other sign of (4.17) and the other
  grasp frame (g / g~, (4.13)) are tried.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from models.bspline import CubicBSpline
from models.camera import image_margin, project
from models.hand import finger_points, joints_to_grasp
from models.params import CAMERA, HAND, LIMITS, SCENARIO
from models.robot import Robot
from services.planner.config import PlannerConfig
from services.planner.errors import IKError
from services.planner.grasp import (
    GraspCandidate,
    GraspStateProblem,
    choose_grasp,
    finger_reach,
    grasp_angles_by_preference,
    grasp_candidates,
    optimal_grasp_angle,
    rot_x,
    transform_hand_to_camera,
)
from services.planner.ik import hand_ik
from services.planner.interpolate import segment_spline
from services.planner.nlp import (
    RobotModels,
    build_approach_nlp,
    build_fingers_nlp,
    build_retreat_nlp,
    build_swing_nlp,
    hermite_guess,
)
from services.planner.outcome import PlanOutcome, ProblemRecord, record_of
from services.planner.solver import NlpSolver, SolveResult

__all__ = ["OfflinePlanner", "PlanOutcome", "ProblemRecord", "PROBLEMS"]

PROBLEMS = ("4.7", "4.17", "4.19", "4.30", "4.44", "4.46")
#: [s] shortest rest-to-rest move (plan_move); the joint speed and torque bounds decide
#: within it. CHOSEN: 1 s, a quarter of the retreat's 4 s (Table A.8, T3), which is for a
#: lift with the object in the hand; an observation move only has to arrive.
MOVE_T_MIN = 1.0


class OfflinePlanner:
    """Builds all solvers once; ``plan(H_0^o, q0, q_goal)`` runs Sec. 4.1-4.4."""

    def __init__(self, config: PlannerConfig | None = None,
                 phi_search_deg: tuple[float, ...] = (10.0, 20.0, 30.0, 45.0, 60.0)) -> None:
        self.config = cfg = config or PlannerConfig()
        self.phi_search = tuple(np.deg2rad(phi_search_deg))
        self.robot = Robot()
        self.models = RobotModels.create()
        self.hand_to_camera = transform_hand_to_camera(self.robot)
        ipopt = {"max_iter": cfg.max_iter, "tol": cfg.tol, "max_wall_time": cfg.max_wall_time,
                 **cfg.ipopt_extra}
        t2 = SCENARIO.t2
        self.t2 = t2
        self.grasp_state = GraspStateProblem(reach=finger_reach(
            cfg.finger_reach_fraction, t2, cfg.n_grasp if cfg.finger_reach_grid else None,
            cfg.margin_finger_acc, cfg.margin_qd))
        self.fingers = NlpSolver(build_fingers_nlp(cfg.n_grasp, t2, cfg.finger_y_tol, cfg), ipopt)
        self.swing = NlpSolver(build_swing_nlp(self.models, cfg, t2), ipopt)
        self.approach = NlpSolver(build_approach_nlp(self.models, cfg), ipopt)
        self.retreat = NlpSolver(build_retreat_nlp(self.models, cfg), ipopt)
        self.build_time_s = {s.nlp.name: s.build_time_s for s in
                             (self.fingers, self.swing, self.approach, self.retreat)}
        self.q_h0 = np.asarray(HAND.q_h0, dtype=float)
        self.p_G0 = finger_points(self.q_h0)["G"]

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _fix(lbx: np.ndarray, ubx: np.ndarray, idx: np.ndarray, value: np.ndarray) -> None:
        lbx[idx.ravel()] = np.asarray(value, dtype=float).ravel()
        ubx[idx.ravel()] = np.asarray(value, dtype=float).ravel()

    def q6_cap(self) -> float | None:
        """[rad] the wrist bound of ``PlannerConfig.wrist_fold_max_deg`` (None: off)."""
        deg = self.config.wrist_fold_max_deg
        return None if deg is None else float(np.radians(deg))

    def _bound_wrist(self, lbx: np.ndarray, ubx: np.ndarray, X: np.ndarray,
                     *q_ends: np.ndarray) -> None:
        """|q6| <= ``wrist_fold_max_deg`` at every node of X, widened to the |q6| of the
        problem's fixed ends ``q_ends`` [rad] (``PlannerConfig.wrist_fold_max_deg``): the
        given start and goal, as the IK ends of the grasp are within the bound."""
        cap = self.q6_cap()
        if cap is None:
            return
        cap = max([cap, *(abs(float(q[5])) for q in q_ends)])
        idx = X[5, :]
        lbx[idx] = np.maximum(lbx[idx], -cap)
        ubx[idx] = np.minimum(ubx[idx], cap)

    def _pack(self, nlp, X: np.ndarray, U: np.ndarray, T: float | None = None) -> np.ndarray:
        w = np.zeros(nlp.n_w)
        w[nlp.layout["X"].ravel()] = X.ravel()
        w[nlp.layout["U"].ravel()] = U.ravel()
        if T is not None:
            w[nlp.layout["T"]] = T
        return w

    # ------------------------------------------------------------------ problems
    def solve_fingers(self, q_h_t2: np.ndarray) -> tuple[SolveResult, np.ndarray]:
        """(4.19) from [q_h,0, 0] to [q_h,T2*, 0]; returns the result and X_h (14, N_G+1)."""
        s = self.fingers
        nlp = s.nlp
        n = self.config.n_grasp + 1
        lbx, ubx = nlp.lbx.copy(), nlp.ubx.copy()
        X = nlp.layout["X"]
        self._fix(lbx, ubx, X[:7, 0], self.q_h0)
        self._fix(lbx, ubx, X[7:, 0], np.zeros(7))
        self._fix(lbx, ubx, X[:7, -1], q_h_t2)
        self._fix(lbx, ubx, X[7:, -1], np.zeros(7))
        # q_h1, q_h4, q_h5 (Sec. 2.3.1): same start and end, decoupled from y_G, so the
        # effort optimum keeps them constant (u = 0) without fixing them
        q, qd, u = hermite_guess(self.q_h0, np.zeros(7), q_h_t2, np.zeros(7), self.t2, n)
        y0 = joints_to_grasp(self.q_h0)[2]
        y1 = joints_to_grasp(q_h_t2)[2]
        res = s.solve(np.array([y0, y1]), self._pack(nlp, np.vstack([q, qd]), u), lbx, ubx)
        return res, nlp.block(res.w, "X")

    def swing_targets(
        self, cand: GraspCandidate, Xh: np.ndarray, object_velocity: np.ndarray | None = None
    ) -> tuple[list, np.ndarray, np.ndarray, np.ndarray]:
        """Hand poses (4.24) at every node and the parameters of (4.30): the finger
        points p_h^G, the hand origins d~_0,k^h and the grasp points d_0,k^g. A moving
        object (``object_velocity`` v_o [m/s, base]) carries the grasp point by
        v_o t_k from where it is at the start of the swing (the grasp time T1)."""
        poses, P_G, D_h, D_g = [], [], [], []
        v = np.zeros(3) if object_velocity is None else np.asarray(object_velocity, float)
        dt = self.t2 / (Xh.shape[1] - 1)
        for k in range(Xh.shape[1]):
            q_hk = Xh[:7, k]
            phi_Gk = joints_to_grasp(q_hk)[1]
            p_G = finger_points(q_hk)["G"]
            g_k = cand.grasp_point_base + v * (k * dt) if object_velocity is not None \
                else cand.grasp_point_base
            R = cand.rotation_grasp_to_base @ rot_x(-phi_Gk)  # (4.24a)
            d = g_k - R @ p_G  # (4.24b)
            H = np.eye(4)
            H[:3, :3], H[:3, 3] = R, d
            poses.append(H)
            P_G.append(p_G)
            D_h.append(d)
            D_g.append(g_k)
        return poses, np.array(P_G).T, np.array(D_h).T, np.array(D_g).T

    def solve_swing(self, cand: GraspCandidate, Xh: np.ndarray, q_s2: np.ndarray,
                    object_velocity: np.ndarray | None = None,
                    ) -> tuple[SolveResult | None, str, np.ndarray | None]:
        """IK of (4.24) at every node (guess; endpoints (4.30c)), then (4.30)."""
        poses, P_G, D_h, D_g = self.swing_targets(cand, Xh, self._velocity(object_velocity))
        qs = [q_s2]
        try:  # closed form, each node nearest the previous one (continuous branch); the
            # fixed end within the wrist bound (the NLP bounds the nodes between)
            for k, H in enumerate(poses[1:], start=2):
                qs.append(hand_ik(H, qs[-1], self.config.margin_q,
                                  q6_max=self.q6_cap() if k == len(poses) else None))
        except IKError as exc:
            return None, f"IK of the swing poses (4.24): {exc}", None
        q = np.array(qs).T
        qd = np.gradient(q, self.t2 / self.config.n_grasp, axis=1)
        u = np.gradient(qd, self.t2 / self.config.n_grasp, axis=1)
        nlp = self.swing.nlp
        lbx, ubx = nlp.lbx.copy(), nlp.ubx.copy()
        X = nlp.layout["X"]
        self._bound_wrist(lbx, ubx, X)  # its ends are IK solutions within the bound
        self._fix(lbx, ubx, X[:7, 0], q[:, 0])
        self._fix(lbx, ubx, X[:7, -1], q[:, -1])
        g = D_g.T.ravel() if self.config.moving_target else cand.grasp_point_base
        p = np.concatenate([g, P_G.T.ravel(), D_h.T.ravel()])
        res = self.swing.solve(p, self._pack(nlp, np.vstack([q, qd]), u), lbx, ubx)
        return res, "", nlp.block(res.w, "X")

    def _velocity(self, object_velocity: np.ndarray | None) -> np.ndarray | None:
        """v_o [m/s] for the problems built for a moving target (zero when not given),
        None for the still problems (which take none)."""
        if not self.config.moving_target:
            if object_velocity is not None and np.any(np.asarray(object_velocity) != 0.0):
                raise ValueError("an object velocity needs PlannerConfig.moving_target")
            return None
        v = np.zeros(3) if object_velocity is None else np.asarray(object_velocity, float)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise ValueError(f"object velocity must be 3 finite values [m/s], got {v}")
        return v

    def solve_approach(self, cand: GraspCandidate, H_o: np.ndarray, q0: np.ndarray,
                       x_end: np.ndarray, u_end: np.ndarray | None,
                       object_velocity: np.ndarray | None = None,
                       t1_min: float | None = None) -> SolveResult:
        """(4.44) from [q_0, 0] to x_2,0* (and u_2,0* when matching accelerations); the
        object at the grasp time is ``H_o``, moving at ``object_velocity`` [m/s];
        ``t1_min`` [s] replaces the lower bound of T1 (a moving target's grasp time)."""
        nlp = self.approach.nlp
        N = self.config.n_approach
        lbx, ubx = nlp.lbx.copy(), nlp.ubx.copy()
        X, U = nlp.layout["X"], nlp.layout["U"]
        self._bound_wrist(lbx, ubx, X, q0, x_end[:7])
        self._fix(lbx, ubx, X[:, 0], np.concatenate([q0, np.zeros(7)]))
        self._fix(lbx, ubx, X[:, -1], x_end)
        if u_end is not None:
            self._fix(lbx, ubx, U[:, -1], u_end)
        R_gg = cand.rotation_grasp_to_base @ rot_x(np.pi) @ np.diag([-1.0, -1.0, 1.0])  # (4.40)
        p = np.concatenate([H_o[:3, :3].ravel(order="F"), H_o[:3, 3], cand.grasp_point_base,
                            R_gg.ravel(order="F"), self.p_G0])
        v = self._velocity(object_velocity)
        if v is not None:
            p = np.concatenate([p, v])
        T0 = 4.5
        if t1_min is not None:
            lbx[nlp.layout["T"]] = t1_min
            T0 = max(T0, t1_min)
        q, qd, u = hermite_guess(q0, np.zeros(7), x_end[:7], x_end[7:], T0, N + 1)
        return self.approach.solve(p, self._pack(nlp, np.vstack([q, qd]), u, T0), lbx, ubx)

    def solve_retreat(self, x_start: np.ndarray, u_start: np.ndarray | None,
                      q_goal: np.ndarray, lift: bool = True,
                      t_min: float | None = None) -> SolveResult:
        """(4.46) from x_2,N_G* (and u_2,N_G*) to [q_T, 0]. ``lift`` False drops the
        hand's upward velocity (4.45) (its rows' lower bound -inf, no rebuild): a move
        without an object in the hand may go down (an observation view, issue 14).
        ``t_min`` [s] replaces the lower bound of T3 (Table A.8: 4 s), for a move."""
        nlp = self.retreat.nlp
        lbg = None
        if not lift:
            lbg = nlp.lbg.copy()
            for name, a, b in nlp.g_names:
                if name == "vertical_velocity":
                    lbg[a:b] = -np.inf
        N = self.config.n_retreat
        lbx, ubx = nlp.lbx.copy(), nlp.ubx.copy()
        X, U = nlp.layout["X"], nlp.layout["U"]
        self._bound_wrist(lbx, ubx, X, x_start[:7], q_goal)
        self._fix(lbx, ubx, X[:, 0], x_start)
        if u_start is not None:
            self._fix(lbx, ubx, U[:, 0], u_start)
        self._fix(lbx, ubx, X[:, -1], np.concatenate([q_goal, np.zeros(7)]))
        if t_min is not None:
            lbx[nlp.layout["T"]] = t_min
        T0 = 4.5
        q, qd, u = hermite_guess(x_start[:7], x_start[7:], q_goal, np.zeros(7), T0, N + 1)
        return self.retreat.solve(np.zeros(0), self._pack(nlp, np.vstack([q, qd]), u, T0),
                                  lbx, ubx, lbg=lbg)

    def plan_move(self, q0: np.ndarray, q_goal: np.ndarray
                  ) -> tuple[SolveResult, CubicBSpline | None, float]:
        """A time-optimal rest-to-rest joint move q0 -> q_goal with the retreat problem
        (4.46) (torque, velocity and joint bounds; no grasp, so without the lift (4.45):
        the hand may go down; and in T >= ``MOVE_T_MIN`` instead of the retreat's 4 s).
        Returns the solve, the 21-channel spline (4.47)-(4.61) (None on failure) and the
        duration T [s]."""
        x_start = np.concatenate([np.asarray(q0, dtype=float), np.zeros(7)])
        res = self.solve_retreat(x_start, None, np.asarray(q_goal, dtype=float), lift=False,
                                 t_min=MOVE_T_MIN)
        nlp = self.retreat.nlp
        X, U = nlp.block(res.w, "X"), nlp.block(res.w, "U")
        T = float(nlp.block(res.w, "T")[0])
        if not res.success:
            return res, None, T
        return res, segment_spline(X[:7], X[7:], U, T), T

    # ------------------------------------------------------------------ pipeline
    def plan(self, transform_object_to_base: np.ndarray, q0: np.ndarray | None = None,
             q_goal: np.ndarray | None = None, deadline: float | None = None,
             verify: bool = True, one_pass: bool = False,
             object_velocity: np.ndarray | None = None,
             t1_min: float | None = None) -> PlanOutcome:
        """Run Sec. 4.1-4.4 for the object pose H_0^o; never raises for an infeasible pose.

        A moving object (issue 17, ``PlannerConfig.moving_target``): H_0^o is its pose
        at the grasp time (the end of (4.44)), ``object_velocity`` its constant velocity
        v_o [m/s, base], with which (4.44) and (4.30) follow it, and ``t1_min`` [s]
        (optional) the lower bound of T1, when the grasp time was chosen for that pose
        (``services.planner.moving``); None = ``PlannerConfig.t1_lower``.

        ``deadline`` is an absolute ``time.perf_counter()`` value; past it no further
        problem is started and the outcome fails with reason "deadline". ``one_pass``:
        no retry loop for this request (``grasp_fallback`` off): one grasp, one attempt.
        """
        from services.planner.verify import verify_plan  # local: verify imports this module

        t_start = time.perf_counter()
        cfg = replace(self.config, grasp_fallback=False) if one_pass else self.config
        H_o = np.asarray(transform_object_to_base, dtype=float)
        q0 = np.asarray(SCENARIO.q0_a if q0 is None else q0, dtype=float)
        q_goal = np.asarray(SCENARIO.q_goal if q_goal is None else q_goal, dtype=float)
        records: dict[str, ProblemRecord] = {}
        v_o = self._velocity(object_velocity)
        t1_lo = cfg.t1_lower() if t1_min is None else max(float(t1_min), cfg.t1_lower())
        if not t1_lo < LIMITS.t1_range[1]:
            raise ValueError(f"t1_min {t1_lo} s must be below T1's upper bound "
                             f"{LIMITS.t1_range[1]} s")
        t1_bound = None if t1_min is None else t1_lo  # (4.44)'s T1 bound when changed
        out = PlanOutcome(False, records, object_pose=H_o, object_velocity=v_o)

        def fail(problem: str, reason: str) -> PlanOutcome:
            out.success, out.failed_problem, out.reason = False, problem, reason
            out.wall_time_s = time.perf_counter() - t_start
            return out

        phi_opt, _ = optimal_grasp_angle(H_o[:3, :3])  # (4.7)
        records["4.7"] = ProblemRecord("4.7", True, "closed_form")
        # (4.44e) at k = 0 needs the object in view from the start pose: check it first
        H_c0 = self.robot.fk(q0, "camera")
        # a moving object is T1 >= t1_min earlier behind its grasp-time pose
        d_o0 = H_o[:3, 3] - (0.0 if v_o is None else t1_lo * v_o)
        p_c0 = H_c0[:3, :3].T @ (d_o0 - H_c0[:3, 3])
        in_image = image_margin(project(p_c0, CAMERA), LIMITS.image_min, LIMITS.image_max) >= 0.0
        if p_c0[2] <= cfg.camera_min_depth or not in_image:
            return fail("4.44", "object origin not in the image at the start pose (4.36), "
                        "k = 0: (4.44) is infeasible for any grasp")
        tried: set[tuple[float, bool, str]] = set()
        variants = ["max", "min"] if cfg.sign_417 == "auto" else [cfg.sign_417]
        last = ["4.30", "no attempt"]  # problem, reason of the last failure

        def attempt(phi: float, cand: GraspCandidate, variant: str, stretch: float = 0.0
                    ) -> str | None:
            """One pass (4.17) -> (4.46) (+ verification): "ok", "no_ik" (the grasp pose
            (4.10) is out of reach), "unreachable" (a swing pose (4.24) is), "failed" or
            None (out of attempts)."""
            tried.add((phi, cand.flipped, variant))
            try:
                q_s2 = hand_ik(cand.transform_hand_to_base, q0, cfg.reach_margin,
                               stretch_margin=stretch, q6_max=self.q6_cap())
            except IKError as exc:
                last[:] = ["4.30", f"grasp pose unreachable (4.24): {exc}"]
                out.unreachable_grasps += 1
                return "no_ik"
            if out.attempts >= cfg.max_attempts:
                return None
            out.attempts += 1
            if not self._attempt(out, H_o, q0, q_goal, phi, cand, q_s2, variant, t1_bound):
                last[:] = [out.failed_problem or "?", out.reason]
                if out.failed_problem == "4.30" and out.records["4.30"].status == "ik_failed":
                    out.attempts -= 1  # a swing pose out of reach: no attempt, a skip
                    out.unreachable_grasps += 1
                    return "unreachable"
                return "failed"
            out.phi_g, out.flipped = phi, cand.flipped
            if verify:
                out.verification = verify_plan(self, out)
                if not out.verification.ok:
                    last[:] = ["verification", out.verification.summary()]
                    return "failed"
            return "ok"

        def done() -> PlanOutcome:
            out.success, out.failed_problem, out.reason = True, None, ""
            out.wall_time_s = time.perf_counter() - t_start
            return out

        phi_base = phi_opt
        if cfg.reach_select:
            # (4.7)-(4.13) among the reachable grasps: the first grasp angle (by s_zg^2)
            # and candidate (by (4.13)) whose hand poses (4.10), (4.24) have an IK
            # solution; an unreachable grasp is skipped, it is no attempt
            step = np.deg2rad(cfg.reach_step_deg)
            records["4.7"] = ProblemRecord("4.7", True, "closed_form_reachable")
            result: str | None = "unreachable"
            for phi in grasp_angles_by_preference(H_o[:3, :3], step):
                for cand in choose_grasp(grasp_candidates(H_o, phi, self.hand_to_camera),
                                         cfg.grasp_choice):
                    if deadline is not None and time.perf_counter() > deadline:
                        return fail(last[0], "deadline")
                    result = attempt(phi, cand, variants[0], cfg.reach_stretch_m)
                    if result not in ("unreachable", "no_ik"):
                        break
                if result not in ("unreachable", "no_ik"):
                    break
            if result == "ok":
                return done()
            if result in ("unreachable", "no_ik") and not cfg.grasp_fallback:
                records["4.7"] = ProblemRecord("4.7", False, "closed_form_reachable")
                return fail("4.7", "no grasp angle in [0, 110 deg] with reachable hand poses "
                            f"(4.10), (4.24), g or g~ (4.13); last: {last[1]}")
            # none with the stretch margin (the retries go on without it), or it failed
            if result in ("unreachable", "no_ik"):
                tried.clear()  # retried below without the stretch margin
            else:
                phi_base = phi
        if not cfg.grasp_fallback and tried:
            return fail(last[0], last[1])  # one pass: no retry
        phis = [phi_base] + [min(phi_base + d, np.deg2rad(110.0)) for d in self.phi_search]
        if not cfg.grasp_fallback:
            phis, variants = phis[:1], variants[:1]
        for phi in dict.fromkeys(phis):
            ordered = choose_grasp(grasp_candidates(H_o, phi, self.hand_to_camera),
                                   cfg.grasp_choice)  # (4.13)
            for cand in ordered if cfg.grasp_fallback else ordered[:1]:
                for variant in variants:
                    if (phi, cand.flipped, variant) in tried:
                        continue
                    if deadline is not None and time.perf_counter() > deadline:
                        return fail(last[0], "deadline")
                    result = attempt(phi, cand, variant)
                    if result is None:
                        return fail(last[0], f"{last[1]} (after {out.attempts} attempts)")
                    if result == "ok":
                        return done()
                    if result == "no_ik":
                        break  # the grasp pose itself: the other variant cannot help
        return fail(last[0], last[1])

    def _attempt(self, out: PlanOutcome, H_o: np.ndarray, q0: np.ndarray, q_goal: np.ndarray,
                 phi: float, cand: GraspCandidate, q_s2: np.ndarray, variant: str,
                 t1_min: float | None = None) -> bool:
        """One pass (4.17) -> (4.46) for one grasp (T1 >= ``t1_min`` [s] when given);
        fills ``out``; True when all solved."""
        cfg = self.config
        rec = out.records
        out.failed_problem, out.reason = None, ""
        gs = self.grasp_state.solve(cand.transform_hand_to_base[:3, :3], variant)  # (4.17)
        build = self.grasp_state.solvers[variant].build_time_s
        rec["4.17"] = record_of(gs.result, build, gs.reason)
        if not rec["4.17"].success or gs.q_h is None:
            out.failed_problem, out.reason = "4.17", rec["4.17"].reason
            return False
        out.q_G = gs.q_G
        res_h, Xh = self.solve_fingers(gs.q_h)  # (4.19)
        rec["4.19"] = record_of(res_h, self.build_time_s["4.19"])
        if not res_h.success:
            out.failed_problem, out.reason = "4.19", rec["4.19"].reason
            return False
        Uh = self.fingers.nlp.block(res_h.w, "U")
        res2, why, X2 = self.solve_swing(cand, Xh, q_s2, out.object_velocity)  # (4.30)
        if res2 is None:
            rec["4.30"] = ProblemRecord("4.30", False, "ik_failed", reason=why)
            out.failed_problem, out.reason = "4.30", why
            return False
        rec["4.30"] = record_of(res2, self.build_time_s["4.30"])
        U2 = self.swing.nlp.block(res2.w, "U")
        # (4.44), (4.46) are attempted from whatever (4.30) returned (as in Sec. 6.3)
        match = cfg.match_junction_acceleration
        res1 = self.solve_approach(cand, H_o, q0, X2[:, 0], U2[:, 0] if match else None,
                                   out.object_velocity, t1_min)
        rec["4.44"] = record_of(res1, self.build_time_s["4.44"])
        res3 = self.solve_retreat(X2[:, -1], U2[:, -1] if match else None, q_goal)
        rec["4.46"] = record_of(res3, self.build_time_s["4.46"])
        a, r = self.approach.nlp, self.retreat.nlp
        X1, U1, T1 = a.block(res1.w, "X"), a.block(res1.w, "U"), float(a.block(res1.w, "T")[0])
        X3, U3, T3 = r.block(res3.w, "X"), r.block(res3.w, "U"), float(r.block(res3.w, "T")[0])
        out.durations = (T1, self.t2, T3)
        out.nodes = {
            "approach": {"q": X1[:7], "qd": X1[7:], "u": U1},
            "grasp": {"q": X2[:7], "qd": X2[7:], "u": U2},
            "retreat": {"q": X3[:7], "qd": X3[7:], "u": U3},
            "fingers": {"q": Xh[:7], "qd": Xh[7:], "u": Uh},
        }
        out.grasp_point = cand.grasp_point_base
        out.rotation_grasp = cand.rotation_grasp_to_base
        for name in ("4.30", "4.44", "4.46"):
            if not rec[name].success:
                out.failed_problem, out.reason = name, rec[name].reason
                return False
        T = {"approach": T1, "grasp": self.t2, "retreat": T3, "fingers": self.t2}
        out.splines = {k: segment_spline(v["q"], v["qd"], v["u"], T[k])
                       for k, v in out.nodes.items()}
        return True
