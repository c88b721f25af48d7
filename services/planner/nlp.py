"""Pure builders of the trajectory NLPs (4.19), (4.30), (4.44), (4.46).

Each builder returns an ``NlpProblem`` (no solver is run) on the double integrator
(4.1) / (4.18) / (4.20) with trapezoidal collocation (4.2), decision vector
w = [vec(X), vec(U), (T)], X = [q; qd] per node (column k = node k), U = qdd.
Endpoint states are fixed at solve time through the variable bounds (lbx = ubx),
so one built solver serves every pose; the pose enters as the parameter p.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from models.hand import joints_to_grasp_casadi
from models.params import CAMERA, LIMITS
from models.robot_casadi import CasadiRobot
from services.planner.config import PlannerConfig
from services.planner.dynamics import TorqueModel
from services.planner.solver import NlpProblem

__all__ = [
    "RobotModels",
    "build_approach_nlp",
    "build_fingers_nlp",
    "build_retreat_nlp",
    "build_swing_nlp",
    "hermite_guess",
]

N_ARM = 7
N_HAND = 7
PIXEL_SCALE = 1e-3  # image constraints in kilo-pixels (conditioning)


@dataclass
class RobotModels:
    """The symbolic models the builders inline (built once, shared)."""

    kin: CasadiRobot
    torque: TorqueModel

    @classmethod
    def create(cls) -> RobotModels:
        return cls(CasadiRobot(), TorqueModel())


class _Layout:
    """Symbols and index arrays of w = [vec(X), vec(U), (T)]."""

    def __init__(self, n_x: int, n_u: int, n_nodes: int, free_time: bool) -> None:
        self.X = ca.SX.sym("X", n_x, n_nodes)
        self.U = ca.SX.sym("U", n_u, n_nodes)
        parts = [ca.vec(self.X), ca.vec(self.U)]
        self.T = ca.SX.sym("T") if free_time else None
        if free_time:
            parts.append(self.T)
        self.w = ca.vertcat(*parts)
        nX, nU = n_x * n_nodes, n_u * n_nodes
        self.layout = {
            "X": np.arange(nX).reshape(n_nodes, n_x).T,
            "U": (nX + np.arange(nU)).reshape(n_nodes, n_u).T,
        }
        if free_time:
            self.layout["T"] = np.array([nX + nU])
        self.n = nX + nU + (1 if free_time else 0)
        self.lbx = np.full(self.n, -np.inf)
        self.ubx = np.full(self.n, np.inf)

    def bound(self, name: str, rows: slice | list[int], lo: np.ndarray, hi: np.ndarray) -> None:
        idx = self.layout[name][rows]
        self.lbx[idx] = np.broadcast_to(np.asarray(lo, dtype=float).reshape(-1, 1), idx.shape)
        self.ubx[idx] = np.broadcast_to(np.asarray(hi, dtype=float).reshape(-1, 1), idx.shape)


class _Constraints:
    """Accumulates g, lbg, ubg with named blocks."""

    def __init__(self) -> None:
        self.g: list[ca.SX] = []
        self.lb: list[np.ndarray] = []
        self.ub: list[np.ndarray] = []
        self.names: list[tuple[str, int, int]] = []
        self.n = 0

    def add(self, name: str, expr: ca.SX, lo: float | np.ndarray, hi: float | np.ndarray) -> None:
        expr = ca.vec(expr)
        m = int(expr.numel())
        self.g.append(expr)
        self.lb.append(np.broadcast_to(np.asarray(lo, dtype=float).ravel(), (m,)).copy()
                       if np.ndim(lo) == 0 or np.size(lo) == m else np.tile(lo, m // np.size(lo)))
        self.ub.append(np.broadcast_to(np.asarray(hi, dtype=float).ravel(), (m,)).copy()
                       if np.ndim(hi) == 0 or np.size(hi) == m else np.tile(hi, m // np.size(hi)))
        self.names.append((name, self.n, self.n + m))
        self.n += m

    def problem(self, name: str, lay: _Layout, p: ca.SX, f: ca.SX) -> NlpProblem:
        return NlpProblem(
            name=name, w=lay.w, p=p, f=f, g=ca.vertcat(*self.g),
            lbg=np.concatenate(self.lb), ubg=np.concatenate(self.ub),
            lbx=lay.lbx, ubx=lay.ubx, layout=lay.layout, g_names=self.names,
        )


def _trapezoid(cons: _Constraints, X: ca.SX, U: ca.SX, dt: ca.SX | float, n: int) -> None:
    """x_{k+1} - x_k = dt/2 (f_k + f_{k+1}) (4.2) with f = [qd; u] (4.1)."""
    F = ca.vertcat(X[n:, :], U)
    cons.add("collocation", X[:, 1:] - X[:, :-1] - 0.5 * dt * (F[:, :-1] + F[:, 1:]), 0.0, 0.0)


def _effort(U: ca.SX, dt: ca.SX | float, from_zero: bool = True) -> ca.SX:
    """dt * sum_k u_k' u_k (4.3a).

    As printed the sum starts at k = 1, which leaves u_0 unpenalised; with free start
    velocities (4.30) IPOPT then puts tens of rad/s^2 into u_0 (seen here: 46 rad/s^2),
    which the approach must match at the junction. ``from_zero`` (default) sums from
    k = 0; False is the printed cost.
    """
    return dt * ca.sumsqr(U if from_zero else U[:, 1:])


def _arm_bounds(lay: _Layout, cfg: PlannerConfig) -> None:
    q_max = np.asarray(LIMITS.q_max) * (1.0 - cfg.margin_q)
    qd_max = np.asarray(LIMITS.qd_max) * (1.0 - cfg.margin_qd)
    lay.bound("X", slice(0, 7), -q_max, q_max)
    lay.bound("X", slice(7, 14), -qd_max, qd_max)


def _torque(cons: _Constraints, models: RobotModels, X: ca.SX, U: ca.SX,
            cfg: PlannerConfig) -> None:
    """(4.33) tau_min - C_min <= D u + g <= tau_max - C_max, or (4.31) with C qd exact."""
    tau_max = np.asarray(LIMITS.tau_max) * (1.0 - cfg.margin_tau)
    n_nodes = X.shape[1]
    if cfg.torque_model == "bound":
        c_max = np.asarray(LIMITS.coriolis_max)
        tau = ca.horzcat(*[models.torque.static(X[:7, k], U[:, k]) for k in range(n_nodes)])
        cons.add("torque", tau, -(tau_max - c_max), tau_max - c_max)
    elif cfg.torque_model == "exact":
        tau = ca.horzcat(*[models.torque.full(X[:7, k], X[7:, k], U[:, k])
                           for k in range(n_nodes)])
        cons.add("torque", tau, -tau_max, tau_max)
    else:
        raise ValueError(f"torque_model must be 'bound' or 'exact', got {cfg.torque_model!r}")


def _hand_pose(models: RobotModels, q: ca.SX) -> tuple[ca.SX, ca.SX]:
    H = models.kin.fk["hand"](q)
    return H[:3, :3], H[:3, 3]


def _hand_vz(models: RobotModels, q: ca.SX, qd: ca.SX) -> ca.SX:
    """e_z' v_0^h = e_z' J_v^h(q) qd (4.27)."""
    return ca.jtimes(models.kin.fk["hand"](q)[2, 3], q, qd)


# --------------------------------------------------------------------------------------
def build_fingers_nlp(n_grasp: int, t2: float, y_tol: float = 0.0,
                      cfg: PlannerConfig | None = None) -> NlpProblem:
    """(4.19): finger trajectory over T2 in joint space, effort cost, y_G linear (4.19c).

    p = [y_G,T1, y_G,T2*]. (4.19c) is imposed as y_G,k = y_G,T1 + k/N_G (y_G,T2* -
    y_G,T1) for k = 1..N_G-1: the same set as the printed differences, without the one
    difference that is implied by the fixed end states (a redundant equality breaks
    LICQ). The constant joints q_h1, q_h4, q_h5 (Sec. 2.3.1) are fixed by their bounds.

    ``y_tol`` > 0 (not in the thesis) relaxes (4.19c) to |y_G,k - linear_k| <= y_tol.
    Exactly, (4.19c) cannot hold with rest at both ends (4.19d): equal node steps from
    rest force nodal accelerations of alternating sign growing to 2 N_G^2 |dy_G| / T2^2
    (``services.planner.finger_reach.linear_travel_bound``: ~2.2 mm of travel at the
    Table A.8 bounds and N_G = 10, to first order), while (4.17) asks for 30 mm. On 20
    poses of (6.3) the exact problem has no solution at N_G = 2, 3, 4, 10 or 20, and at
    N_G = 10 it needs y_tol >= 1.24 mm and, for 7 of them, (4.17) ending within the grid
    reach (``services.planner.finger_reach``) (``python -m bench.finger_feasibility``,
    bench/results/finger_feasibility_6db11fb.json; docs/models.md).
    """
    n = n_grasp + 1
    lay = _Layout(2 * N_HAND, N_HAND, n, free_time=False)
    X, U = lay.X, lay.U
    dt = t2 / n_grasp
    p = ca.SX.sym("y_G", 2)
    cons = _Constraints()
    _trapezoid(cons, X, U, dt, N_HAND)
    y = ca.horzcat(*[joints_to_grasp_casadi(X[:7, k])[2] for k in range(1, n - 1)])
    frac = np.arange(1, n - 1) / n_grasp
    cons.add("y_G_linear", y - (p[0] + ca.DM(frac).T * (p[1] - p[0])), -y_tol, y_tol)
    cfg = cfg or PlannerConfig()
    qd_h = np.asarray(LIMITS.qd_h_max) * (1.0 - cfg.margin_qd)
    qdd_h = np.asarray(LIMITS.qdd_h_max) * (1.0 - cfg.margin_finger_acc)
    lay.bound("X", slice(0, 7), LIMITS.q_h_min, LIMITS.q_h_max)
    lay.bound("X", slice(7, 14), -qd_h, qd_h)
    lay.bound("U", slice(0, 7), -qdd_h, qdd_h)
    return cons.problem("4.19", lay, p, _effort(U, dt, cfg.effort_from_zero))


def build_swing_nlp(models: RobotModels, cfg: PlannerConfig, t2: float) -> NlpProblem:
    """(4.30): robot swing while the fingers close, T2 fixed, free end velocities.

    p = [d_0^g (3), p_h^G(q_h,k*) for k = 0..N_G (3 (N_G+1)), d~_0,k^h (4.24b) (3 (N_G+1))];
    with ``cfg.moving_target`` the grasp point per node, d_0,k^g (3 (N_G+1)), first.
    Constraints: (4.30b) trapezoid; (4.30e) G within +-0.5 mm of g (4.21)-(4.23);
    (4.30f) hand origin within +-0.5 mm of (4.24b); (4.30d) e_z' v^h_N >= 0 (4.29);
    (4.30g) state bounds; (4.33) torque. q_0, q_N (4.30c) are fixed through the bounds
    at solve time.
    """
    n_g = cfg.n_grasp
    n = n_g + 1
    lay = _Layout(2 * N_ARM, N_ARM, n, free_time=False)
    X, U = lay.X, lay.U
    dt = t2 / n_g
    n_g_points = n if cfg.moving_target else 1  # a moving grasp point: one per node
    p = ca.SX.sym("p", 3 * n_g_points + 6 * n)
    D_g = ca.reshape(p[:3 * n_g_points], 3, n_g_points)
    P_G = ca.reshape(p[3 * n_g_points:3 * n_g_points + 3 * n], 3, n)
    D_h = ca.reshape(p[3 * n_g_points + 3 * n:], 3, n)
    cons = _Constraints()
    _trapezoid(cons, X, U, dt, N_ARM)
    dev_G, dev_h = [], []
    for k in range(n):
        R, d = _hand_pose(models, X[:7, k])
        dev_G.append(d + R @ P_G[:, k] - D_g[:, k if cfg.moving_target else 0])  # (4.21)-(4.23)
        dev_h.append(D_h[:, k] - d)  # (4.26)
    tol_G = np.asarray(LIMITS.grasp_point_tol)
    tol_h = np.asarray(LIMITS.hand_origin_tol)
    cons.add("grasp_point", ca.horzcat(*dev_G), -tol_G, tol_G)
    cons.add("hand_origin", ca.horzcat(*dev_h), -tol_h, tol_h)
    cons.add("lift_off", _hand_vz(models, X[:7, -1], X[7:, -1]), 0.0, np.inf)  # (4.30d)
    _torque(cons, models, X, U, cfg)
    _arm_bounds(lay, cfg)
    return cons.problem("4.30", lay, p, _effort(U, dt, cfg.effort_from_zero))


def build_approach_nlp(models: RobotModels, cfg: PlannerConfig) -> NlpProblem:
    """(4.44): from [q_0, 0] to x_2,0* in free time T1 in [4, 7] s (Table A.8; the lower
    bound ``cfg.t1_lower()``: shorter for a moving target), cost T1 + effort.

    p = [R_0^o (9, column-major), d_0^o (3), d_0^g (3), R_0^GG (9), p_h^G(q_h,0) (3)]
    (the object at the grasp time T1); with ``cfg.moving_target`` also v_o (3) [m/s]
    (the object origin and the funnel at node k moved by v_o (t_k - T1)).
    Constraints per node: (4.34)-(4.36) object origin inside the image (plus a minimum
    depth, so that (4.34b) stays defined); (4.37) pixel step between nodes; (4.38)-(4.43)
    G above the Gaussian funnel; (4.44h) torque; (4.44g) state bounds; (4.44i) T1.
    """
    N = cfg.n_approach
    n = N + 1
    lay = _Layout(2 * N_ARM, N_ARM, n, free_time=True)
    X, U, T = lay.X, lay.U, lay.T
    dt = T / N
    p = ca.SX.sym("p", 30 if cfg.moving_target else 27)
    R_o = ca.reshape(p[0:9], 3, 3)
    d_o_end = p[9:12]
    d_g_end = p[12:15]
    R_gg = ca.reshape(p[15:24], 3, 3)
    p_G = p[24:27]
    cons = _Constraints()
    _trapezoid(cons, X, U, dt, N_ARM)
    del R_o  # the object origin alone is projected (4.34)
    pix, depth, funnel = [], [], []
    sx2, sy2 = cfg.funnel_sigma2
    z_top = cfg.funnel_height

    def moved(point_end, k: float):
        """A point of the object at node k (fractional: a midpoint): at the grasp time
        T1 it is ``point_end``; a moving object was v_o (T1 - t_k) behind it."""
        if not cfg.moving_target:
            return point_end
        return point_end + p[27:30] * (T * (k / N - 1.0))

    for k in range(n):
        d_o, d_g = moved(d_o_end, k), moved(d_g_end, k)
        H_c = models.kin.fk["camera"](X[:7, k])
        p_c = H_c[:3, :3].T @ (d_o - H_c[:3, 3])  # (4.35): object origin in frame c
        depth.append(p_c[2])
        u_px = CAMERA.fx * p_c[0] / p_c[2] + CAMERA.cx  # (4.34)
        v_px = CAMERA.fy * p_c[1] / p_c[2] + CAMERA.cy
        pix.append(ca.vertcat(u_px, v_px) * PIXEL_SCALE)
        R_h, d_h = _hand_pose(models, X[:7, k])
        p_gg = R_gg.T @ (d_h + R_h @ p_G - d_g)  # (4.41)
        f_g = z_top - z_top * ca.exp(-0.5 * (p_gg[0] ** 2 / sx2 + p_gg[1] ** 2 / sy2))  # (4.38)
        funnel.append(p_gg[2] - f_g)  # (4.42)
    PIX = ca.horzcat(*pix)
    img_lo = np.asarray(LIMITS.image_min) * PIXEL_SCALE
    img_hi = np.asarray(LIMITS.image_max) * PIXEL_SCALE
    step = np.asarray(LIMITS.image_step_max) * PIXEL_SCALE
    cons.add("image", PIX, img_lo, img_hi)  # (4.36)
    cons.add("image_step", PIX[:, 1:] - PIX[:, :-1], -step, step)  # (4.37)
    cons.add("camera_depth", ca.horzcat(*depth), cfg.camera_min_depth, np.inf)
    # (4.43); s >= funnel_margin before the last node (the spline between nodes may cut
    # the funnel by a few tenths of a mm), s >= 0 at the grasp point itself
    f_lo = np.full(n, cfg.funnel_margin)
    f_lo[-1] = 0.0
    cons.add("funnel", ca.horzcat(*funnel), f_lo, np.inf)
    if cfg.funnel_midpoints:
        # (4.43) also at the midpoint of every interval, on the cubic Hermite through the
        # node states, q_m = (q_k + q_k+1) / 2 + dt / 8 (qd_k - qd_k+1): the verifier found
        # the spline cutting the funnel by up to 2.5 mm between nodes otherwise
        mids = []
        for k in range(N):
            q_m = 0.5 * (X[:7, k] + X[:7, k + 1]) + dt / 8.0 * (X[7:, k] - X[7:, k + 1])
            R_h, d_h = _hand_pose(models, q_m)
            d_g = moved(d_g_end, k + 0.5)
            p_gg = R_gg.T @ (d_h + R_h @ p_G - d_g)
            f_g = z_top - z_top * ca.exp(-0.5 * (p_gg[0] ** 2 / sx2 + p_gg[1] ** 2 / sy2))
            mids.append(p_gg[2] - f_g)
        m_lo = np.full(N, cfg.funnel_margin)
        m_lo[-1] = 0.0
        cons.add("funnel_midpoints", ca.horzcat(*mids), m_lo, np.inf)
    _torque(cons, models, X, U, cfg)
    _arm_bounds(lay, cfg)
    lay.lbx[lay.layout["T"]] = cfg.t1_lower()  # Table A.8, or a moving target's
    lay.ubx[lay.layout["T"]] = LIMITS.t1_range[1]
    return cons.problem("4.44", lay, p, T + _effort(U, dt, cfg.effort_from_zero))


def build_retreat_nlp(models: RobotModels, cfg: PlannerConfig) -> NlpProblem:
    """(4.46): from x_2,N_G* to [q_T, 0] in free T3 in [4, 7] s, cost T3 + effort, with
    the hand's vertical velocity >= 0 at every node (4.45), torque (4.46f), bounds."""
    N = cfg.n_retreat
    n = N + 1
    lay = _Layout(2 * N_ARM, N_ARM, n, free_time=True)
    X, U, T = lay.X, lay.U, lay.T
    dt = T / N
    p = ca.SX.sym("p", 0)
    cons = _Constraints()
    _trapezoid(cons, X, U, dt, N_ARM)
    vz = ca.horzcat(*[_hand_vz(models, X[:7, k], X[7:, k]) for k in range(n)])
    cons.add("vertical_velocity", vz, 0.0, np.inf)  # (4.45)
    _torque(cons, models, X, U, cfg)
    _arm_bounds(lay, cfg)
    lay.lbx[lay.layout["T"]] = LIMITS.t3_range[0]
    lay.ubx[lay.layout["T"]] = LIMITS.t3_range[1]
    return cons.problem("4.46", lay, p, T + _effort(U, dt, cfg.effort_from_zero))


def hermite_guess(q_a: np.ndarray, v_a: np.ndarray, q_b: np.ndarray, v_b: np.ndarray,
                  duration: float, n_nodes: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cubic Hermite q(t) from (q_a, v_a) to (q_b, v_b): (q, qd, qdd) at n_nodes, (7, n)."""
    s = np.linspace(0.0, 1.0, n_nodes)
    T = duration
    h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
    h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
    d00, d10, d01, d11 = 6 * s**2 - 6 * s, 3 * s**2 - 4 * s + 1, -6 * s**2 + 6 * s, 3 * s**2 - 2 * s
    a00, a10, a01, a11 = 12 * s - 6, 6 * s - 4, -12 * s + 6, 6 * s - 2
    qa, va, qb, vb = (np.asarray(x, dtype=float)[:, None] for x in (q_a, v_a, q_b, v_b))
    q = h00 * qa + h10 * T * va + h01 * qb + h11 * T * vb
    qd = (d00 * qa + d10 * T * va + d01 * qb + d11 * T * vb) / T
    qdd = (a00 * qa + a10 * T * va + a01 * qb + a11 * T * vb) / T**2
    return q, qd, qdd
