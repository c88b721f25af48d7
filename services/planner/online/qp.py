"""Online trajectory update (Sec. 4.5): the QP (4.68) on the linearised collocation.

Write x = x* + dx, u = u* + du, dt = dt* + d(dt) (4.64). The double integrator (4.1) is
linear, f = [qd; u], so Gamma^x = [[0, I], [0, 0]], Gamma^u = [0; I] (4.67b,c), and the
trapezoidal collocation (4.2) becomes, dropping d(dt) dx and d(dt) du (4.66):

    dx_{k+1} - dx_k - dt*/2 (Gx (dx_k + dx_{k+1}) + Gu (du_k + du_{k+1}))
        - d(dt)/2 (f*_k + f*_{k+1}) = 0.

The nominal (x*, u*) is the current reference re-sampled at N + 1 equidistant nodes
(Sec. 4.5), so it is taken as consistent (its own collocation residual is not fed
back: with zero perturbation the QP returns exactly zero deviation).

QP (4.68): min 1/2 dxi' Q dxi, dxi = [dX, dU, d(dt)], Q diagonal (4.68a), s.t. (4.66)
(4.68b); the boundary states (4.68c) dx_0 = x_S - x*_0, dx_N = x_T - x*_N (plus, beyond
the thesis, du_0 = 0 and optionally du_N = 0 so that the acceleration is continuous at
valid-from and at the junctions); state bounds shifted by the nominal (4.68d);
d(dt) in [0, d(dt)_max] (4.68e); torque bounds (4.68f) with D(q)u + g(q) linearised
about the nominal: tau* + dtau/dq dq + D(q*) du in [-(tau_max - C_bar), tau_max - C_bar]
(Coriolis by its bound C_bar of Table A.8, as in (4.33)). Beyond the thesis, optional:
the object origin's pixel (4.34)-(4.36) linearised, p* + J_p dq in the image, and
linearised hand-pose tracking J_h dq = twist (the swing (4.24)-(4.26)).

Solved in two steps (the approach and retreat QPs; the swing's tracking cost couples
the joints and goes to OSQP directly):

1. ``EqualityKKT``: the exact optimum of (4.68a) under the equalities (4.68b,c) alone,
   condensed per joint (the double integrator makes every joint's states affine in
   its own du and the common d(dt)), with d(dt) clipped to (4.68e) in closed form.
   If it meets every inequality row (state bounds (4.68d), linearised torque (4.68f),
   linearised image (4.36)) it is the optimum of the full QP; measured on 235 bench
   QPs that holds for 98 % and agrees with OSQP's answer to OSQP's tolerance.
2. Otherwise OSQP, warm-started from step 1: the sparse P and A are built once per
   segment shape; every cycle only their values and the bounds are updated in place
   (``update(Px, Ax, q, l, u)``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import osqp
import pinocchio as pin
import scipy.sparse as sp

from models.bspline import CubicBSpline
from models.params import CAMERA, LIMITS
from models.robot import Robot
from schemas.planning import Plan, TrajectoryUpdate
from services.planner.errors import IKError
from services.planner.ik import solve_hand_ik
from services.planner.interpolate import segment_message, segment_spline, spline_of

__all__ = [
    "EqualityKKT", "OnlineConfig", "OnlineUpdater", "QPResult", "QPWeights", "SegState",
    "SegmentQP", "UpdateOutcome", "linearise_torque", "pixel_jacobian", "pixel_jacobians",
    "verify_segments",
]

N_ARM = 7
_ZERO7 = np.zeros(N_ARM)
_IL = np.tril_indices(N_ARM, -1)  # strictly lower triangle of a 7 x 7 matrix
FEAS_TOL = 1e-9  # [rad, rad/s, rad/s^2, s, N m, px] slack of the KKT feasibility check


@dataclass(frozen=True)
class QPWeights:
    """Diagonal of Q (4.68a) per node quantity; d(dt) has its own weight [1/s^2]."""

    q: float = 1.0
    qd: float = 0.1
    u: float = 0.01
    dt: float = 1e4
    track: float = 1e6  # soft hand-pose tracking of the swing [1/m^2] (rotation x 0.01)


@dataclass
class QPResult:
    """Deviations (7, n) of one QP and its status."""

    ok: bool
    status: str
    dq: np.ndarray
    dqd: np.ndarray
    du: np.ndarray
    ddt: float
    solve_ms: float
    iterations: int = 0
    method: str = "osqp"  # "kkt": the equality-constrained optimum met every inequality


def linearise_torque(model: pin.Model, data: pin.Data, q: np.ndarray, u: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """tau* = D(q*)u* + g(q*), d tau / d q and D(q*) (the linearised (4.68f)).

    Pinocchio's RNEA derivatives at qd = 0 (no velocity terms: the Coriolis part is
    replaced by its bound C_bar, (4.33)).
    """
    dtau_dq, _, M = pin.computeRNEADerivatives(model, data, q, _ZERO7, u)
    tau = np.array(data.tau)  # the RNEA value computed on the way (== pin.rnea)
    M = np.array(M)
    M[_IL] = M.T[_IL]  # pinocchio fills the upper triangle only
    return tau, np.array(dtau_dq), M


def pixel_jacobian(H_c: np.ndarray, J_c: np.ndarray, d_o: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, float]:
    """Pixel (4.34) of the object origin d_o and its Jacobian w.r.t. q (2 x 7).

    p_c = R_c' (d_o - d_c) (4.35); with the camera twist [v; w] = J_c qd in the base
    frame, d p_c / dt = R_c' ([d_o - d_c]_x w - v).
    """
    R, d = H_c[:3, :3], H_c[:3, 3]
    r = d_o - d
    p_c = R.T @ r
    skew = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
    dp_dq = R.T @ (skew @ J_c[3:] - J_c[:3])
    x, y, z = p_c
    pix = np.array([CAMERA.fx * x / z + CAMERA.cx, CAMERA.fy * y / z + CAMERA.cy])
    dpix = np.array([[CAMERA.fx / z, 0.0, -CAMERA.fx * x / z**2],
                     [0.0, CAMERA.fy / z, -CAMERA.fy * y / z**2]])
    return pix, dpix @ dp_dq, float(z)


def _trapezoid_operator(n: int) -> np.ndarray:
    """T0 (n x n) with (T0 x)_0 = 0, (T0 x)_{k+1} = (T0 x)_k + (x_k + x_{k+1}) / 2.

    The trapezoidal collocation (4.2) of the double integrator, summed from node 0:
    x_k = x_0 + dt (T0 xdot)_k.
    """
    T0 = np.zeros((n, n))
    for k in range(1, n):
        T0[k] = T0[k - 1]
        T0[k, k - 1] += 0.5
        T0[k, k] += 0.5
    return T0


class EqualityKKT:
    """Exact optimum of (4.68) with its inequalities dropped, condensed per joint.

    With the double integrator (4.1) the linearised collocation (4.66) is solved
    forward from the fixed start deviation dx_0 (4.68c) by the trapezoid operator
    T = dt* T0 (``_trapezoid_operator``):

        dqd = dqd_0 + T du + d(dt) T0 u*,    dq = dq_0 + T dqd + d(dt) T0 qd*.

    So every joint's (dq, dqd) is affine in its own du and in the common d(dt), and
    (4.68a) (diagonal Q) is a sum over joints of one quadratic with the same Hessian
    H = w_q B_q'B_q + w_qd B_v'B_v + w_u I. The end conditions dx_N = x_T - x*_N (4.68c)
    are two rows E per joint; du_0 = 0 (and du_N = 0) remove columns. One (m+2)
    KKT matrix serves all seven joints; for fixed d(dt) the optimum is affine in d(dt),
    so the reduced cost is a 1-D convex quadratic in d(dt), minimised in closed form
    and clipped to [0, d(dt)_max] (4.68e) (exact: a convex 1-D function's minimiser on
    an interval is the clipped unconstrained one).

    If the result also meets every inequality row of (4.68d,f) and the linearised
    (4.36), it is the optimum of the full QP (KKT conditions hold with zero
    inequality multipliers); ``SegmentQP`` checks that and otherwise hands it to
    OSQP as the warm start.
    """

    def __init__(self, n: int, fix_u_end: bool) -> None:
        self.n = n
        self.T0 = _trapezoid_operator(n)
        self.free = np.arange(1, n - 1 if fix_u_end else n)  # du_0 (and du_N) = 0
        self.T0f = self.T0[:, self.free]
        self.TT0f = self.T0 @ self.T0f
        self.Gq = self.TT0f.T @ self.TT0f  # B_q'B_q / dt^4
        self.Gv = self.T0f.T @ self.T0f  # B_v'B_v / dt^2
        self.k_steps = self.T0 @ np.ones(n)  # (T0 1)_k = k

    def solve(self, w: QPWeights, qd: np.ndarray, u: np.ndarray, dt: float,
              dx_start: np.ndarray, dx_end: np.ndarray, ddt_max: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """(dq, dqd, du) (7, n) and d(dt) [s] of the equality-constrained (4.68)."""
        n, m = self.n, len(self.free)
        T0 = self.T0
        Bv, Bq = dt * self.T0f, dt * dt * self.TT0f  # d(dqd)/d(du_F), d(dq)/d(du_F)
        q0, v0 = dx_start[:7], dx_start[7:]
        # the parts not set by du: constant (a, b) and per unit d(dt) (g, c); (7, n)
        b = np.repeat(v0[:, None], n, axis=1)
        a = q0[:, None] + dt * v0[:, None] * self.k_steps[None, :]
        c = u @ T0.T
        g = dt * (c @ T0.T) + qd @ T0.T
        H = (w.q * dt**4) * self.Gq + (w.qd * dt**2) * self.Gv + w.u * np.eye(m)
        E = np.vstack([Bq[-1], Bv[-1]])
        K = np.zeros((m + 2, m + 2))
        K[:m, :m], K[:m, m:], K[m:, :m] = H, E.T, E
        rhs = np.zeros((m + 2, 14))
        rhs[:m, :7] = -(w.q * Bq.T @ a.T + w.qd * Bv.T @ b.T)
        rhs[:m, 7:] = -(w.q * Bq.T @ g.T + w.qd * Bv.T @ c.T)
        rhs[m, :7], rhs[m + 1, :7] = dx_end[:7] - a[:, -1], dx_end[7:] - b[:, -1]
        rhs[m, 7:], rhs[m + 1, 7:] = -g[:, -1], -c[:, -1]
        S = np.linalg.solve(K, rhs)
        du0, du1 = np.zeros((7, n)), np.zeros((7, n))
        du0[:, self.free], du1[:, self.free] = S[:m, :7].T, S[:m, 7:].T
        dqd0 = b + dt * (du0 @ T0.T)
        dqd1 = c + dt * (du1 @ T0.T)
        dq0 = q0[:, None] + dt * (dqd0 @ T0.T)
        dq1 = dt * (dqd1 @ T0.T) + qd @ T0.T
        num = w.q * np.vdot(dq0, dq1) + w.qd * np.vdot(dqd0, dqd1) + w.u * np.vdot(du0, du1)
        den = (w.q * np.vdot(dq1, dq1) + w.qd * np.vdot(dqd1, dqd1) + w.u * np.vdot(du1, du1)
               + w.dt)
        t = min(max(-num / den, 0.0), ddt_max)
        return dq0 + t * dq1, dqd0 + t * dqd1, du0 + t * du1, float(t)


def pixel_jacobians(R_c: np.ndarray, d_c: np.ndarray, J_c: np.ndarray, d_o: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """``pixel_jacobian`` for n camera poses at once: pixels (n, 2), Jacobians (n, 2, 7).

    R_c (n, 3, 3), d_c (n, 3) the camera poses H_0^c, J_c (n, 6, 7) their Jacobians in
    the base frame; (4.34), (4.35) as in ``pixel_jacobian``.
    """
    r = d_o[None, :] - d_c  # (n, 3)
    p_c = np.einsum("nji,nj->ni", R_c, r)  # R_c' r
    skew = np.zeros((len(r), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2] = -r[:, 2], r[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = r[:, 2], -r[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = -r[:, 1], r[:, 0]
    dp_dq = np.einsum("nji,njk->nik", R_c, skew @ J_c[:, 3:] - J_c[:, :3])
    x, y, z = p_c[:, 0], p_c[:, 1], p_c[:, 2]
    pix = np.stack([CAMERA.fx * x / z + CAMERA.cx, CAMERA.fy * y / z + CAMERA.cy], axis=1)
    dpix = np.zeros((len(r), 2, 3))
    dpix[:, 0, 0], dpix[:, 0, 2] = CAMERA.fx / z, -CAMERA.fx * x / z**2
    dpix[:, 1, 1], dpix[:, 1, 2] = CAMERA.fy / z, -CAMERA.fy * y / z**2
    return pix, dpix @ dp_dq


class _Pattern:
    """COO pattern collected once; values are later given in the same order."""

    def __init__(self) -> None:
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.n = 0

    def block(self, r0: int, c0: int, nr: int, nc: int) -> slice:
        rr, cc = np.meshgrid(np.arange(nr) + r0, np.arange(nc) + c0, indexing="ij")
        self.rows.append(rr.ravel())
        self.cols.append(cc.ravel())
        s = slice(self.n, self.n + nr * nc)
        self.n += nr * nc
        return s

    def node_blocks(self, r0: int, rows_per_node: int, n: int) -> list[slice]:
        """One (rows_per_node x 7) block per node k on the joint columns 14 k..14 k + 6,
        the rows stacked from r0."""
        return [self.block(r0 + rows_per_node * k, 14 * k, rows_per_node, 7)
                for k in range(n)]

    def diag(self, r0: int, c0: int, m: int) -> slice:
        self.rows.append(np.arange(m) + r0)
        self.cols.append(np.arange(m) + c0)
        s = slice(self.n, self.n + m)
        self.n += m
        return s

    def csc(self, shape: tuple[int, int]) -> tuple[sp.csc_matrix, np.ndarray]:
        """The CSC matrix with placeholder values and the permutation COO -> CSC data."""
        rows, cols = np.concatenate(self.rows), np.concatenate(self.cols)
        A = sp.csc_matrix((np.arange(1, self.n + 1, dtype=float), (rows, cols)), shape=shape)
        if A.nnz != self.n:
            raise ValueError("duplicate entries in the QP pattern")
        A.sort_indices()
        return A, A.data.astype(np.int64) - 1


@dataclass
class _Rows:
    coll: slice = field(default_factory=lambda: slice(0, 0))
    bounds: slice = field(default_factory=lambda: slice(0, 0))
    torque: slice = field(default_factory=lambda: slice(0, 0))
    image: slice = field(default_factory=lambda: slice(0, 0))
    track: slice = field(default_factory=lambda: slice(0, 0))


class SegmentQP:
    """The QP (4.68) of one segment shape (n nodes), set up once, updated per cycle.

    Variables z = [dX (node-major [dq_k, dqd_k]), dU (node-major du_k), d(dt)].

    Args:
        n_nodes: N + 1.
        image: add the linearised image bounds (4.36) of the object origin.
        track: add linearised 6-D hand-pose tracking at the interior nodes (swing).
        weights: the diagonal of Q (4.68a).
        margins: relative shrink (q, qd, tau) of the Table A.8 limits, as offline.
        image_margin: [px] kept from the image border.
    """

    def __init__(self, n_nodes: int, image: bool = False, track: bool = False,
                 weights: QPWeights | None = None,
                 margins: tuple[float, float, float] = (0.005, 0.02, 0.02),
                 image_margin: float = 20.0, eps: float = 1e-5, fast: bool = True,
                 max_iter: int = 5000) -> None:
        n = self.n = n_nodes
        self.fast = fast and not track  # the condensed KKT needs the diagonal (4.68a)
        self._kkt: dict[bool, EqualityKKT] = {}
        self.image, self.track = image, track
        self.weights = w = weights or QPWeights()
        self.q_max = np.asarray(LIMITS.q_max) * (1.0 - margins[0])
        self.qd_max = np.asarray(LIMITS.qd_max) * (1.0 - margins[1])
        self.tau_lim = (np.asarray(LIMITS.tau_max) * (1.0 - margins[2])
                        - np.asarray(LIMITS.coriolis_max))
        self.img_lo = np.asarray(LIMITS.image_min) + image_margin
        self.img_hi = np.asarray(LIMITS.image_max) - image_margin
        self.nx, self.nu = 14 * n, 7 * n
        self.nz = nz = self.nx + self.nu + 1
        self.it = nz - 1
        pat = _Pattern()
        rows = _Rows()
        r = 0
        # (4.66): rows 14 k .. 14 k + 13
        self._c_id0 = pat.diag(r, 0, 14 * (n - 1))  # -I on dx_k
        self._c_id1 = pat.diag(r, 14, 14 * (n - 1))  # +I on dx_{k+1}
        q_rows = (np.arange(n - 1)[:, None] * 14 + np.arange(7)[None, :]).ravel()
        qd_rows = q_rows + 7
        k_of = np.repeat(np.arange(n - 1), 7)
        j_of = np.tile(np.arange(7), n - 1)
        pat.rows += [q_rows, q_rows, qd_rows, qd_rows, np.arange(14 * (n - 1))]
        pat.cols += [14 * k_of + 7 + j_of, 14 * (k_of + 1) + 7 + j_of,
                     self.nx + 7 * k_of + j_of, self.nx + 7 * (k_of + 1) + j_of,
                     np.full(14 * (n - 1), self.it)]
        m = 7 * (n - 1)
        self._c_qd0 = slice(pat.n, pat.n + m)
        self._c_qd1 = slice(pat.n + m, pat.n + 2 * m)
        self._c_u0 = slice(pat.n + 2 * m, pat.n + 3 * m)
        self._c_u1 = slice(pat.n + 3 * m, pat.n + 4 * m)
        self._c_dt = slice(pat.n + 4 * m, pat.n + 4 * m + 14 * (n - 1))
        pat.n += 4 * m + 14 * (n - 1)
        rows.coll = slice(r, r + 14 * (n - 1))
        r += 14 * (n - 1)
        self._bnd = pat.diag(r, 0, nz)  # (4.68c)-(4.68e) as bound rows
        rows.bounds = slice(r, r + nz)
        r += nz
        self._tq, self._tu = [], []
        for k in range(n):  # (4.68f)
            self._tq.append(pat.block(r + 7 * k, 14 * k, 7, 7))
            self._tu.append(pat.block(r + 7 * k, self.nx + 7 * k, 7, 7))
        self._tq_idx = np.concatenate([np.arange(b.start, b.stop) for b in self._tq])
        self._tu_idx = np.concatenate([np.arange(b.start, b.stop) for b in self._tu])
        rows.torque = slice(r, r + 7 * n)
        r += 7 * n
        self._img = []
        if image:
            self._img = pat.node_blocks(r, 2, n)  # (4.36) linearised: d(u, v)/dq per node
            self._img_idx = np.concatenate([np.arange(b.start, b.stop) for b in self._img])
            rows.image = slice(r, r + 2 * n)
            r += 2 * n
        self._trk = []
        if track:
            self._trk = pat.node_blocks(r, 6, n)  # hand-pose tracking rows per node
            rows.track = slice(r, r + 6 * n)
            r += 6 * n
        self.m = r
        self.rows = rows
        A, self._perm = pat.csc((r, nz))
        self._vals = np.zeros(pat.n)
        self._vals[self._c_id0] = -1.0
        self._vals[self._c_id1] = 1.0
        self._vals[self._bnd] = 1.0
        diag = np.concatenate([np.tile(np.r_[np.full(7, w.q), np.full(7, w.qd)], n),
                               np.full(self.nu, w.u), [w.dt]])
        self._diag = diag
        ppat = _Pattern()
        self._p_diag = ppat.diag(0, 0, nz)
        self._p_trk: list[tuple[slice, np.ndarray, np.ndarray]] = []
        if track:
            iu, ju = np.triu_indices(7, 1)
            for k in range(n):  # strictly upper 7x7 block of dq_k (J'J, soft tracking)
                ppat.rows.append(14 * k + iu)
                ppat.cols.append(14 * k + ju)
                self._p_trk.append((slice(ppat.n, ppat.n + len(iu)), iu, ju))
                ppat.n += len(iu)
        P, self._pperm = ppat.csc((nz, nz))
        self._pvals = np.zeros(ppat.n)
        self._pvals[self._p_diag] = diag
        P.data = self._pvals[self._pperm].copy()
        self._q = np.zeros(nz)
        self._l = np.zeros(r)
        self._u = np.zeros(r)
        self._l[rows.bounds] = -np.inf
        self._u[rows.bounds] = np.inf
        self._l[rows.torque] = -1e3
        self._u[rows.torque] = 1e3
        self._A = A.copy()  # the pattern; values set per cycle for the feasibility check
        # OSQP is the fallback when an inequality is active (a few % of the updates);
        # iterations capped (deterministic, unlike a wall-time limit) so that a hard
        # case fails (the previous plan is kept) instead of stalling the loop: measured
        # on 274 bench QPs, solved ones need <= 4150 iterations, one ran to 20000 (0.8 s)
        self._solver = osqp.OSQP()
        self._solver.setup(P, self._q, A, self._l, self._u, verbose=False,
                           eps_abs=eps, eps_rel=eps, max_iter=max_iter, polishing=True,
                           warm_starting=True, adaptive_rho=True)
        self._x_prev: np.ndarray | None = None
        self._y_prev: np.ndarray | None = None

    # ------------------------------------------------------------------------------
    def solve(self, model: pin.Model, data: pin.Data, q: np.ndarray, qd: np.ndarray,
              u: np.ndarray, dt: float, dx_start: np.ndarray, dx_end: np.ndarray,
              fix_u_end: bool = True, ddt_max: float = 0.01,
              object_position: np.ndarray | None = None,
              twists: np.ndarray | None = None, track_tol: np.ndarray | None = None,
              ) -> QPResult:
        """Solve (4.68) about the nominal nodes (q, qd, u) (7, n) with step dt.

        Args:
            dx_start, dx_end: (14,) the boundary deviations of (4.68c).
            fix_u_end: also du_N = 0 (the acceleration at the junction stays).
            ddt_max: upper bound of (4.68e) (lower bound 0: only lengthening).
            object_position: d_0^o for the image rows (needs ``image``).
            twists: (6, n) target hand twists [dp; dtheta] per node (needs ``track``);
                rows at nodes 0 and N are left free (their states are fixed).
            track_tol: (6,) half-width of the tracking band.
        """
        t0 = time.perf_counter()
        n, v, rows = self.n, self._vals, self.rows
        # (4.66)
        h = -0.5 * dt
        v[self._c_qd0] = h
        v[self._c_qd1] = h
        v[self._c_u0] = h
        v[self._c_u1] = h
        f = np.vstack([qd, u])  # f*_k = [qd*_k; u*_k] (4.67a)
        v[self._c_dt] = (-0.5 * (f[:, :-1] + f[:, 1:])).T.ravel()
        lo, hi = self._l, self._u
        # (4.68d) state bounds shifted by the nominal; (4.68c) fixed ends; (4.68e)
        b = rows.bounds.start
        xl = np.vstack([-self.q_max[:, None] - q, -self.qd_max[:, None] - qd])
        xh = np.vstack([self.q_max[:, None] - q, self.qd_max[:, None] - qd])
        xl[:, 0] = xh[:, 0] = dx_start
        xl[:, -1] = xh[:, -1] = dx_end
        lo[b:b + self.nx] = xl.T.ravel()
        hi[b:b + self.nx] = xh.T.ravel()
        ul = np.full((7, n), -np.inf)
        uh = np.full((7, n), np.inf)
        ul[:, 0] = uh[:, 0] = 0.0
        if fix_u_end:
            ul[:, -1] = uh[:, -1] = 0.0
        lo[b + self.nx:b + self.nx + self.nu] = ul.T.ravel()
        hi[b + self.nx:b + self.nx + self.nu] = uh.T.ravel()
        lo[b + self.it], hi[b + self.it] = 0.0, ddt_max
        # (4.68f) linearised torque: one RNEA-derivative pass per node, written in bulk
        tau = np.empty((n, 7))
        dtau = np.empty((n, 7, 7))
        Mk = np.empty((n, 7, 7))
        for k in range(n):
            dtau_dq, _, M = pin.computeRNEADerivatives(model, data, q[:, k], _ZERO7, u[:, k])
            tau[k], dtau[k], Mk[k] = data.tau, dtau_dq, M
        Mk[:, _IL[0], _IL[1]] = Mk[:, _IL[1], _IL[0]]  # pinocchio fills the upper triangle
        v[self._tq_idx] = dtau.ravel()
        v[self._tu_idx] = Mk.ravel()
        tr = rows.torque
        lo[tr] = (-self.tau_lim - tau).ravel()
        hi[tr] = (self.tau_lim - tau).ravel()
        if self.image and object_position is None:
            raise ValueError("image rows need object_position")
        if self.track and twists is None:
            raise ValueError("track rows need twists")
        lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        if self.image:  # camera poses and Jacobians per node, the pixel rows in bulk
            fc = self._frame("camera", model)
            R_c, d_c, J_c = np.empty((n, 3, 3)), np.empty((n, 3)), np.empty((n, 6, 7))
            for k in range(n):
                J_c[k] = pin.computeFrameJacobian(model, data, q[:, k], fc, lwa)
                H = data.oMf[fc]
                R_c[k], d_c[k] = H.rotation, H.translation
            pix, J_p = pixel_jacobians(R_c, d_c, J_c, np.asarray(object_position, dtype=float))
            v[self._img_idx] = J_p.ravel()
            # nominal already outside (should not be): only ask to not get worse
            lo[rows.image] = np.minimum(self.img_lo[None, :] - pix, 0.0).ravel()
            hi[rows.image] = np.maximum(self.img_hi[None, :] - pix, 0.0).ravel()
        if self.track:
            fh = self._frame("hand", model)
            W = np.diag(np.r_[np.ones(3), np.full(3, 0.01)]) * self.weights.track
            tol = np.full(6, np.inf) if track_tol is None else track_tol
            for k in range(n):
                J_h = pin.computeFrameJacobian(model, data, q[:, k], fh, lwa)
                v[self._trk[k]] = J_h.ravel()
                tk = rows.track.start + 6 * k
                lo[tk:tk + 6] = twists[:, k] - tol
                hi[tk:tk + 6] = twists[:, k] + tol
                # soft part: w_track |J_h dq_k - twist_k|^2 / 2 (Q of (4.68a) + track)
                JWJ = J_h.T @ W @ J_h
                sl, iu, ju = self._p_trk[k]
                self._pvals[sl] = JWJ[iu, ju]
                pd = self._diag[14 * k:14 * k + 7] + np.diag(JWJ)
                self._pvals[self._p_diag.start + 14 * k:self._p_diag.start + 14 * k + 7] = pd
                self._q[14 * k:14 * k + 7] = -J_h.T @ W @ twists[:, k]
        z_warm = None
        if self.fast:
            kkt = self._kkt.get(fix_u_end)
            if kkt is None:
                kkt = self._kkt[fix_u_end] = EqualityKKT(n, fix_u_end)
            dq, dqd, du, ddt = kkt.solve(self.weights, qd, u, dt, dx_start, dx_end, ddt_max)
            z = np.concatenate([np.vstack([dq, dqd]).T.ravel(), du.T.ravel(), [ddt]])
            self._A.data = v[self._perm]
            Az = self._A @ z
            if (np.all(np.isfinite(Az)) and np.all(Az >= lo - FEAS_TOL)
                    and np.all(Az <= hi + FEAS_TOL)):
                dq[:, 0], dqd[:, 0] = dx_start[:7], dx_start[7:]
                dq[:, -1], dqd[:, -1] = dx_end[:7], dx_end[7:]
                du[:, 0] = 0.0
                if fix_u_end:
                    du[:, -1] = 0.0
                return QPResult(True, "solved", dq, dqd, du, ddt,
                                (time.perf_counter() - t0) * 1e3, 0, "kkt")
            z_warm = z
        s = self._solver
        if self.track:
            s.update(Px=self._pvals[self._pperm], q=self._q, Ax=v[self._perm], l=lo, u=hi)
        else:
            s.update(Ax=v[self._perm], l=lo, u=hi)
        if z_warm is not None:  # the equality optimum: only the active bounds are missing
            s.warm_start(x=z_warm, y=self._y_prev if self._y_prev is not None
                         else np.zeros(self.m))
        elif self._x_prev is not None:
            s.warm_start(x=self._x_prev, y=self._y_prev)
        res = s.solve()
        status = str(res.info.status)
        ok = status in ("solved",) and res.x is not None and bool(np.all(np.isfinite(res.x)))
        ms = (time.perf_counter() - t0) * 1e3
        if not ok:
            self._x_prev = self._y_prev = None
            z = np.zeros((7, n))
            return QPResult(False, status, z, z.copy(), z.copy(), 0.0, ms,
                            int(res.info.iter))
        self._x_prev, self._y_prev = res.x.copy(), res.y.copy()
        X = res.x[:self.nx].reshape(n, 14).T.copy()
        U = res.x[self.nx:self.nx + self.nu].reshape(n, 7).T.copy()
        # the fixed quantities exactly (OSQP meets equalities to its tolerance only)
        X[:, 0], X[:, -1] = dx_start, dx_end
        U[:, 0] = 0.0
        if fix_u_end:
            U[:, -1] = 0.0
        ddt = float(np.clip(res.x[self.it], 0.0, ddt_max))
        return QPResult(True, status, X[:7], X[7:], U, ddt, ms, int(res.info.iter))

    _frame_cache: dict[tuple[int, str], int] = {}

    @classmethod
    def _frame(cls, name: str, model: pin.Model) -> int:
        from models.robot import FRAMES

        key = (id(model), name)
        if key not in cls._frame_cache:
            cls._frame_cache[key] = model.getFrameId(FRAMES[name])
        return cls._frame_cache[key]


# ======================================================================================
# The schedule of Sec. 4.5 on a plan: segment 1 in a loop, segments 2 and 3 once.
# ======================================================================================
@dataclass
class SegState:
    """One segment of the current reference: absolute start [s], duration [s], spline."""

    name: str
    t_start: float
    duration: float
    spline: CubicBSpline

    @property
    def t_end(self) -> float:
        return self.t_start + self.duration

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, qd, u), each (7, len(t)), at absolute times t (4.63a)."""
        s = np.clip((np.asarray(t, dtype=float) - self.t_start) / self.duration, 0.0, 1.0)
        vals = self.spline.evaluate(s)
        return vals[:, 0:7].T, vals[:, 7:14].T, vals[:, 14:21].T


@dataclass(frozen=True)
class OnlineConfig:
    """Knobs of the online update (Sec. 4.5).

    Attributes:
        dt_prime: Delta t' [s sim] between t_act and valid-from (thesis: 0.5 s).
        stop_fraction: the approach loop runs while t_act < stop_fraction T1 (0.9).
        min_horizon: no approach update over a horizon shorter than this [s].
        ddt_max: upper bound of d(dt) in (4.68e) [s] (thesis 0.01 s).
        image_margin: [px] kept from the image border by the linearised (4.36).
        track_tol: half-width of the hard band around the linearised hand-pose
            tracking of the swing [m, m, m, rad, rad, rad]; inside it the tracking is
            a penalty (``QPWeights.track``): the kept velocities at the swing's ends
            (thesis) make exact rigid tracking infeasible for a rotated pose.
        verify_rate_hz: grid of the re-check of an update's limits.
        ik_max_iter: iterations of the DLS IK (one seed: the old end state).
    """

    dt_prime: float = 0.1
    stop_fraction: float = 0.9
    min_horizon: float = 0.2
    ddt_max: float = 0.01
    image_margin: float = 20.0
    track_tol: tuple[float, ...] = (0.005, 0.005, 0.005, 0.05, 0.05, 0.05)
    verify_rate_hz: float = 250.0
    ik_max_iter: int = 60
    weights: QPWeights = field(default_factory=QPWeights)


@dataclass
class UpdateOutcome:
    """What one update computed; ``segments`` is the whole new reference when ok."""

    ok: bool
    kind: str  # "approach" or "grasp_retreat"
    reason: str = ""
    failure: str = ""  # "", "ik", "qp", "horizon", "verify"
    valid_from: float = float("nan")
    segments: dict[str, SegState] = field(default_factory=dict)
    changed: tuple[str, ...] = ()
    ddt: float = 0.0
    timings_ms: dict[str, float] = field(default_factory=dict)
    margins: dict[str, float] = field(default_factory=dict)
    pose: np.ndarray | None = None
    deviation: float = float("nan")  # max |dxi| of the (last) QP [rad, rad/s, rad/s^2, s]
    qp_method: str = ""  # "kkt" (condensed equality optimum) or "osqp" (an inequality active)


def _dev(res: QPResult) -> float:
    return float(max(np.abs(res.dq).max(), np.abs(res.dqd).max(), np.abs(res.du).max(),
                     abs(res.ddt)))


def _twist(H_target: np.ndarray, H: np.ndarray) -> np.ndarray:
    """[d_target - d; log3(R_target R')] in the base frame (matches LOCAL_WORLD_ALIGNED)."""
    return np.concatenate([H_target[:3, 3] - H[:3, 3],
                           pin.log3(H_target[:3, :3] @ H[:3, :3].T)])


class OnlineUpdater:
    """Updates of a plan for a changed object pose (Sec. 4.5); pure computation.

    Mapping of a pose change onto the segments (documented choice): the grasp frame is
    rigid on the object, so a change Delta H = H_new H_ref^-1 moves every hand pose of
    the plan rigidly: H_h,new = Delta H H_h(q*). The grasp angle, the grasp state and
    the finger trajectory (4.19) are kept (the thesis does not re-plan them online).

    - approach (4.68) over [t_act + dt', T1]: x_S from the current reference (4.69),
      x_T = [IK(Delta H H_h(q*_N)), qd*_N] (velocities kept), du_0 = du_N = 0;
    - grasp (once): x_S = the new approach end, x_T = [IK(Delta H H_h(q*_NG)), qd*_NG],
      plus linearised tracking J_h dq_k = twist(Delta H H_h(q*_k), H_h(q*_k)) at the
      interior nodes ((4.24)-(4.26) linearised; beyond the thesis' (4.68)), T2 fixed
      (d(dt) = 0: the fingers keep their timing);
    - retreat (once): x_S = the new grasp end, x_T unchanged (the thesis).
    """

    SEGMENTS = ("approach", "grasp", "retreat", "fingers")

    def __init__(self, robot: Robot | None = None, config: OnlineConfig | None = None,
                 n_approach: int = 20, n_grasp: int = 10, n_retreat: int = 20) -> None:
        self.robot = robot or Robot()
        self.config = cfg = config or OnlineConfig()
        self.model = self.robot.model
        self.data = self.model.createData()
        self.n = {"approach": n_approach, "grasp": n_grasp, "retreat": n_retreat}
        self.qp = {
            "approach": SegmentQP(n_approach + 1, image=True, weights=cfg.weights,
                                  image_margin=cfg.image_margin),
            # the swing's velocity peaks sit between nodes: a wider qd margin (6 %)
            "grasp": SegmentQP(n_grasp + 1, track=True, weights=cfg.weights,
                               margins=(0.005, 0.06, 0.02)),
            "retreat": SegmentQP(n_retreat + 1, weights=cfg.weights),
        }
        self.segments: dict[str, SegState] = {}
        self.pose_approach: np.ndarray | None = None  # pose segment 1 was made for
        self.pose_grasp: np.ndarray | None = None  # pose segments 2, 3 were made for
        self.t1_start = 0.0  # [s] start of the offline approach

    # ------------------------------------------------------------------ state
    def reset(self, plan: Plan, transform_object_to_base: np.ndarray) -> None:
        """Start from an offline plan made for H_0^o."""
        self.segments = {s.name: SegState(s.name, s.t_start, s.duration, spline_of(s))
                         for s in plan.segments}
        H = np.asarray(transform_object_to_base, dtype=float).copy()
        self.pose_approach, self.pose_grasp = H, H.copy()
        self.t1_start = self.segments["approach"].t_start

    def commit(self, out: UpdateOutcome) -> None:
        """Adopt an update (after it was published)."""
        if not out.ok:
            raise ValueError("cannot commit a failed update")
        self.segments = dict(out.segments)
        if out.kind == "approach":
            self.pose_approach = out.pose
        else:
            self.pose_grasp = self.pose_approach.copy()

    @property
    def grasp_pending(self) -> bool:
        """Segments 2, 3 were made for another pose than segment 1's end."""
        return (self.pose_approach is not None
                and not np.array_equal(self.pose_approach, self.pose_grasp))

    def approach_open(self, t_act: float) -> bool:
        """The loop condition of Sec. 4.5: t_act < 0.9 T1 (from the plan's start)."""
        a = self.segments["approach"]
        return t_act < self.t1_start + self.config.stop_fraction * (a.t_end - self.t1_start)

    def message(self, out: UpdateOutcome, base_revision: int, revision: int
                ) -> TrajectoryUpdate:
        """The wire update: every segment of the new reference (shifted times included)
        and the wall time of its IK + QP + re-interpolation (``compute_wall_ms``)."""
        segs = [segment_message(n, out.segments[n].t_start, out.segments[n].duration,
                                out.segments[n].spline)
                for n in self.SEGMENTS if n in out.segments]
        wall = out.timings_ms.get("update")  # IK + QP + re-interpolation [ms]
        return TrajectoryUpdate(base_revision=base_revision, revision=revision,
                                valid_from=float(out.valid_from), segments=segs,
                                compute_wall_ms=None if wall is None else float(wall))

    # ------------------------------------------------------------------ helpers
    def _ik(self, target: np.ndarray, seed: np.ndarray) -> np.ndarray:
        return solve_hand_ik(self.robot, target, seed, seed, max_iter=self.config.ik_max_iter,
                             extra_seeds=0)

    @staticmethod
    def _nodes(seg: SegState, t0: float, n: int) -> tuple[np.ndarray, ...]:
        t = np.linspace(t0, seg.t_end, n + 1)
        q, qd, u = seg.sample(t)
        return q, qd, u, (seg.t_end - t0) / n

    def _shifted(self, segs: dict[str, SegState], after: str, shift: float
                 ) -> dict[str, SegState]:
        out = dict(segs)
        if shift == 0.0:
            return out
        order = {"approach": ("grasp", "retreat", "fingers"), "grasp": ("retreat",)}[after]
        for name in order:
            if name in out:
                s = out[name]
                out[name] = SegState(name, s.t_start + shift, s.duration, s.spline)
        return out

    # ------------------------------------------------------------------ updates
    def update_approach(self, transform_object_to_base: np.ndarray, t_act: float,
                        verify: bool = True) -> UpdateOutcome:
        """Segment 1 over [t_act + dt', T1] for the new pose (4.68), (4.69)."""
        t0, c0 = time.perf_counter(), time.thread_time()
        cfg = self.config
        H_new = np.asarray(transform_object_to_base, dtype=float)
        out = UpdateOutcome(False, "approach", pose=H_new.copy())
        a = self.segments["approach"]
        # before the plan has started, the whole approach is updated from its start
        vf = out.valid_from = max(t_act + cfg.dt_prime, a.t_start)
        if vf > a.t_end - cfg.min_horizon:
            out.failure, out.reason = "horizon", "approach horizon too short"
            return out
        N = self.n["approach"]
        q, qd, u, dt = self._nodes(a, vf, N)  # x*, u* re-sampled (Sec. 4.5)
        dH = H_new @ np.linalg.inv(self.pose_approach)
        target = dH @ self.robot.fk(q[:, -1], "hand")
        t1 = time.perf_counter()
        try:
            q_end = self._ik(target, q[:, -1])
        except IKError as exc:
            out.failure, out.reason = "ik", str(exc)
            out.timings_ms["ik"] = (time.perf_counter() - t1) * 1e3
            return out
        t2 = time.perf_counter()
        dx_end = np.concatenate([q_end - q[:, -1], np.zeros(7)])
        res = self.qp["approach"].solve(self.model, self.data, q, qd, u, dt, np.zeros(14),
                                        dx_end, fix_u_end=True, ddt_max=cfg.ddt_max,
                                        object_position=H_new[:3, 3])
        t3 = time.perf_counter()
        out.timings_ms.update(ik=(t2 - t1) * 1e3, qp=(t3 - t2) * 1e3)
        if not res.ok:
            out.failure, out.reason = "qp", f"OSQP: {res.status}"
            return out
        duration = (a.t_end - vf) + N * res.ddt
        spline = segment_spline(q + res.dq, qd + res.dqd, u + res.du, duration)  # Sec. 4.4
        segs = self._shifted(self.segments, "approach", N * res.ddt)
        segs["approach"] = SegState("approach", vf, duration, spline)
        out.segments, out.changed, out.ddt = segs, ("approach",), res.ddt
        out.deviation, out.qp_method = _dev(res), res.method
        t4 = time.perf_counter()
        out.timings_ms["interp"] = (t4 - t3) * 1e3
        out.timings_ms["update"] = (t4 - t0) * 1e3
        out.timings_ms["update_cpu"] = (time.thread_time() - c0) * 1e3  # this thread's CPU
        out.ok = True
        if verify:
            self._verify(out, H_new[:3, 3])
        return out

    def update_grasp_retreat(self, t_act: float, verify: bool = True) -> UpdateOutcome:
        """Segments 2 and 3 once, for the pose of the current segment 1 (Sec. 4.5)."""
        t0, c0 = time.perf_counter(), time.thread_time()
        cfg = self.config
        out = UpdateOutcome(False, "grasp_retreat", pose=self.pose_approach.copy())
        g, r, a = self.segments["grasp"], self.segments["retreat"], self.segments["approach"]
        vf = out.valid_from = t_act + cfg.dt_prime
        if vf > g.t_start:
            out.failure, out.reason = "horizon", "the grasp has started"
            return out
        Ng, Nr = self.n["grasp"], self.n["retreat"]
        q, qd, u, dt = self._nodes(g, g.t_start, Ng)
        qa, qda, _ = a.sample(np.array([a.t_end]))
        dx_start = np.concatenate([qa[:, 0] - q[:, 0], qda[:, 0] - qd[:, 0]])
        dH = self.pose_approach @ np.linalg.inv(self.pose_grasp)
        twists = np.zeros((6, Ng + 1))
        for k in range(Ng + 1):
            H = self.robot.fk(q[:, k], "hand")
            twists[:, k] = _twist(dH @ H, H)
        t1 = time.perf_counter()
        try:
            q_end = self._ik(dH @ self.robot.fk(q[:, -1], "hand"), q[:, -1])
        except IKError as exc:
            out.failure, out.reason = "ik", str(exc)
            return out
        t2 = time.perf_counter()
        dx_end = np.concatenate([q_end - q[:, -1], np.zeros(7)])
        res = self.qp["grasp"].solve(self.model, self.data, q, qd, u, dt, dx_start, dx_end,
                                     fix_u_end=True, ddt_max=0.0, twists=twists,
                                     track_tol=np.asarray(cfg.track_tol))
        if not res.ok:
            out.failure, out.reason = "qp", f"OSQP (grasp): {res.status}"
            return out
        g_new = SegState("grasp", g.t_start, g.duration,
                         segment_spline(q + res.dq, qd + res.dqd, u + res.du, g.duration))
        q3, qd3, u3, dt3 = self._nodes(r, r.t_start, Nr)
        dx3 = np.concatenate([q_end - q3[:, 0], np.zeros(7)])
        res3 = self.qp["retreat"].solve(self.model, self.data, q3, qd3, u3, dt3, dx3,
                                        np.zeros(14), fix_u_end=False, ddt_max=cfg.ddt_max)
        t3 = time.perf_counter()
        out.timings_ms.update(ik=(t2 - t1) * 1e3, qp=(t3 - t2) * 1e3)
        if not res3.ok:
            out.failure, out.reason = "qp", f"OSQP (retreat): {res3.status}"
            return out
        d3 = r.duration + Nr * res3.ddt
        r_new = SegState("retreat", r.t_start, d3,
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

    # ------------------------------------------------------------------ verification
    def _verify(self, out: UpdateOutcome, object_position: np.ndarray | None) -> None:
        """Re-check joint, velocity and full-RNEA torque limits (and the image for the
        approach) of the changed segments from valid-from on, at ``verify_rate_hz``."""
        t0 = time.perf_counter()
        m = verify_segments(self.robot, out.segments, out.changed, out.valid_from,
                            self.config.verify_rate_hz, object_position)
        out.margins = m
        out.timings_ms["verify"] = (time.perf_counter() - t0) * 1e3
        bad = [k for k, v in m.items() if not (np.isfinite(v) and v >= 0.0)]
        if bad:
            out.ok, out.failure = False, "verify"
            out.reason = "verification failed: " + ", ".join(f"{k} {m[k]:.3g}" for k in bad)


def verify_segments(robot: Robot, segments: dict[str, SegState], names: tuple[str, ...],
                    t_from: float, rate_hz: float = 250.0,
                    object_position: np.ndarray | None = None) -> dict[str, float]:
    """Worst margins (positive = inside Table A.8) of ``names`` on a grid from t_from.

    Torques by the full inverse dynamics D qdd + C qd + g (RNEA), as the offline
    verifier (``services.planner.verify``); image bounds (4.36) of the object origin
    when ``object_position`` is given (approach only).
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
            fid = SegmentQP._frame("camera", model)
            R = np.empty((n, 3, 3))
            d = np.empty((n, 3))
            for i in range(n):
                pin.forwardKinematics(model, data, q[:, i])
                H = pin.updateFramePlacement(model, data, fid)
                R[i], d[i] = H.rotation, H.translation
            p_c = np.einsum("nji,nj->ni", R, object_position[None, :] - d)  # R' (d_o - d_c)
            if np.any(p_c[:, 2] <= 0.0):
                img = -np.inf
            else:
                uv = np.stack([CAMERA.fx * p_c[:, 0] / p_c[:, 2] + CAMERA.cx,
                               CAMERA.fy * p_c[:, 1] / p_c[:, 2] + CAMERA.cy], axis=1)
                img = float(min(np.min(uv - np.asarray(LIMITS.image_min)),
                                np.min(np.asarray(LIMITS.image_max) - uv)))
            m["image"] = img
    return m
