"""The QP (4.68) of one segment shape on the linearised collocation, set up once and
updated in place every cycle.

Write x = x* + dx, u = u* + du, dt = dt* + d(dt) (4.64). The double integrator (4.1) is
linear, f = [qd; u], so Gamma^x = [[0, I], [0, 0]], Gamma^u = [0; I] (4.67b,c), and the
trapezoidal collocation (4.2) becomes, dropping d(dt) dx and d(dt) du (4.66):

    dx_{k+1} - dx_k - dt*/2 (Gx (dx_k + dx_{k+1}) + Gu (du_k + du_{k+1}))
        - d(dt)/2 (f*_k + f*_{k+1}) = 0.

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

1. ``EqualityKKT``: the exact optimum of (4.68a) under the equalities (4.68b,c) alone.
   If it meets every inequality row (state bounds (4.68d), linearised torque (4.68f),
   linearised image (4.36)) it is the optimum of the full QP.
2. Otherwise OSQP, warm-started from step 1: the sparse P and A are built once per
   segment shape; every cycle only their values and the bounds are updated in place
   (``update(Px, Ax, q, l, u)``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import osqp
import pinocchio as pin
import scipy.sparse as sp

from models.params import LIMITS
from services.planner.online.config import QPWeights
from services.planner.online.kkt import EqualityKKT
from services.planner.online.linearise import (
    camera_poses,
    hand_jacobians,
    linearise_torques,
    pixel_jacobians,
)
from services.planner.online.pattern import SparsePattern

__all__ = ["QPResult", "SegmentQP"]

FEAS_TOL = 1e-9  # [rad, rad/s, rad/s^2, s, N m, px] slack of the KKT feasibility check


@dataclass
class QPResult:
    """Deviations (7, n) of one QP and its status."""

    ok: bool
    status: str
    dq: np.ndarray
    dqd: np.ndarray
    du: np.ndarray
    ddt: float
    method: str = "osqp"  # "kkt": the equality-constrained optimum met every inequality


@dataclass
class _Rows:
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
        q6_max: [rad] |q6| bound of the updated nodes (None: the joint limit only),
            widened to the |q6| of the fixed ends (4.68c), as offline, and at each node
            to the nominal's own |q6| (an update never folds the wrist further than
            the plan where the plan is beyond it).
    """

    def __init__(self, n_nodes: int, image: bool = False, track: bool = False,
                 weights: QPWeights | None = None,
                 margins: tuple[float, float, float] = (0.005, 0.02, 0.02),
                 image_margin: float = 20.0, eps: float = 1e-5, fast: bool = True,
                 max_iter: int = 5000, q6_max: float | None = None) -> None:
        n = self.n = n_nodes
        self.fast = fast and not track  # the condensed KKT needs the diagonal (4.68a)
        self._kkt: dict[bool, EqualityKKT] = {}
        self.image, self.track = image, track
        self.weights = weights or QPWeights()
        self.q_max = np.asarray(LIMITS.q_max) * (1.0 - margins[0])
        self.q6_max = q6_max
        self.qd_max = np.asarray(LIMITS.qd_max) * (1.0 - margins[1])
        self.tau_lim = (np.asarray(LIMITS.tau_max) * (1.0 - margins[2])
                        - np.asarray(LIMITS.coriolis_max))
        self.img_lo = np.asarray(LIMITS.image_min) + image_margin
        self.img_hi = np.asarray(LIMITS.image_max) - image_margin
        self.nx, self.nu = 14 * n, 7 * n
        self.nz = nz = self.nx + self.nu + 1
        self.it = nz - 1  # the column of d(dt)
        self.rows = _Rows()
        A = self._build_constraints()
        P = self._build_cost()
        r = self.m
        self._q = np.zeros(nz)
        self._l = np.zeros(r)
        self._u = np.zeros(r)
        self._l[self.rows.bounds] = -np.inf
        self._u[self.rows.bounds] = np.inf
        self._l[self.rows.torque] = -1e3
        self._u[self.rows.torque] = 1e3
        self._A = A.copy()  # the pattern; values set per cycle for the feasibility check
        # OSQP is the fallback when an inequality is active (a few % of the updates);
        # iterations capped (deterministic, unlike a wall-time limit) so that a hard
        # case fails (the previous plan is kept) instead of stalling the loop
        # (docs/online_update.md)
        self._solver = osqp.OSQP()
        self._solver.setup(P, self._q, A, self._l, self._u, verbose=False,
                           eps_abs=eps, eps_rel=eps, max_iter=max_iter, polishing=True,
                           warm_starting=True, adaptive_rho=True)
        self._x_prev: np.ndarray | None = None
        self._y_prev: np.ndarray | None = None

    def _build_constraints(self) -> sp.csc_matrix:
        """The pattern of A: the rows (4.66), the bound rows (4.68c)-(4.68e), (4.68f) and
        the optional image and tracking rows; the fixed values set."""
        n, nz = self.n, self.nz
        pat, rows = SparsePattern(), self.rows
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
        r += 14 * (n - 1)
        bnd = pat.diag(r, 0, nz)  # (4.68c)-(4.68e) as bound rows
        rows.bounds = slice(r, r + nz)
        r += nz
        tq, tu = [], []
        for k in range(n):  # (4.68f)
            tq.append(pat.block(r + 7 * k, 14 * k, 7, 7))
            tu.append(pat.block(r + 7 * k, self.nx + 7 * k, 7, 7))
        self._tq_idx = np.concatenate([np.arange(b.start, b.stop) for b in tq])
        self._tu_idx = np.concatenate([np.arange(b.start, b.stop) for b in tu])
        rows.torque = slice(r, r + 7 * n)
        r += 7 * n
        if self.image:
            img = pat.node_blocks(r, 2, n)  # (4.36) linearised: d(u, v)/dq per node
            self._img_idx = np.concatenate([np.arange(b.start, b.stop) for b in img])
            rows.image = slice(r, r + 2 * n)
            r += 2 * n
        self._trk = []
        if self.track:
            self._trk = pat.node_blocks(r, 6, n)  # hand-pose tracking rows per node
            rows.track = slice(r, r + 6 * n)
            r += 6 * n
        self.m = r
        A, self._perm = pat.csc((r, nz))
        self._vals = np.zeros(pat.n)
        self._vals[self._c_id0] = -1.0
        self._vals[self._c_id1] = 1.0
        self._vals[bnd] = 1.0
        return A

    def _build_cost(self) -> sp.csc_matrix:
        """The pattern of P: the diagonal Q (4.68a), plus the strictly upper 7 x 7 block
        of every dq_k for the soft tracking (J'J)."""
        n, nz, w = self.n, self.nz, self.weights
        diag = np.concatenate([np.tile(np.r_[np.full(7, w.q), np.full(7, w.qd)], n),
                               np.full(self.nu, w.u), [w.dt]])
        self._diag = diag
        ppat = SparsePattern()
        self._p_diag = ppat.diag(0, 0, nz)
        self._p_trk: list[tuple[slice, np.ndarray, np.ndarray]] = []
        if self.track:
            iu, ju = np.triu_indices(7, 1)
            for k in range(n):
                ppat.rows.append(14 * k + iu)
                ppat.cols.append(14 * k + ju)
                self._p_trk.append((slice(ppat.n, ppat.n + len(iu)), iu, ju))
                ppat.n += len(iu)
        P, self._pperm = ppat.csc((nz, nz))
        self._pvals = np.zeros(ppat.n)
        self._pvals[self._p_diag] = diag
        P.data = self._pvals[self._pperm].copy()
        return P

    # ------------------------------------------------------------------------------
    def solve(self, model: pin.Model, data: pin.Data, q: np.ndarray, qd: np.ndarray,
              u: np.ndarray, dt: float, dx_start: np.ndarray, dx_end: np.ndarray,
              fix_u_end: bool = True, ddt_max: float = 0.01,
              object_position: np.ndarray | None = None,
              twists: np.ndarray | None = None, track_tol: np.ndarray | None = None,
              ) -> QPResult:
        """Solve (4.68) about the nominal nodes (q, qd, u) (7, n) with step dt [s].

        Args:
            dx_start, dx_end: (14,) the boundary deviations of (4.68c).
            fix_u_end: also du_N = 0 (the acceleration at the junction stays).
            ddt_max: upper bound of (4.68e) [s] (lower bound 0: only lengthening).
            object_position: d_0^o [m] for the image rows (needs ``image``).
            twists: (6, n) target hand twists [dp; dtheta] per node (needs ``track``);
                rows at nodes 0 and N are left free (their states are fixed).
            track_tol: (6,) half-width of the tracking band.
        """
        if self.image and object_position is None:
            raise ValueError("image rows need object_position")
        if self.track and twists is None:
            raise ValueError("track rows need twists")
        self._set_collocation(qd, u, dt)
        self._set_bounds(q, qd, dx_start, dx_end, fix_u_end, ddt_max)
        self._set_torque(model, data, q, u)
        if self.image:
            self._set_image(model, data, q, np.asarray(object_position, dtype=float))
        if self.track:
            self._set_tracking(model, data, q, twists, track_tol)
        z_warm = None
        if self.fast:
            kkt = self._kkt.get(fix_u_end)
            if kkt is None:
                kkt = self._kkt[fix_u_end] = EqualityKKT(self.n, fix_u_end)
            dq, dqd, du, ddt = kkt.solve(self.weights, qd, u, dt, dx_start, dx_end, ddt_max)
            z = np.concatenate([np.vstack([dq, dqd]).T.ravel(), du.T.ravel(), [ddt]])
            if self._feasible(z):
                dq[:, 0], dqd[:, 0] = dx_start[:7], dx_start[7:]
                dq[:, -1], dqd[:, -1] = dx_end[:7], dx_end[7:]
                du[:, 0] = 0.0
                if fix_u_end:
                    du[:, -1] = 0.0
                return QPResult(True, "solved", dq, dqd, du, ddt, "kkt")
            z_warm = z
        return self._solve_osqp(z_warm, dx_start, dx_end, fix_u_end, ddt_max)

    def _set_collocation(self, qd: np.ndarray, u: np.ndarray, dt: float) -> None:
        """The values of the linearised collocation rows (4.66)."""
        v = self._vals
        h = -0.5 * dt
        v[self._c_qd0] = h
        v[self._c_qd1] = h
        v[self._c_u0] = h
        v[self._c_u1] = h
        f = np.vstack([qd, u])  # f*_k = [qd*_k; u*_k] (4.67a)
        v[self._c_dt] = (-0.5 * (f[:, :-1] + f[:, 1:])).T.ravel()

    def _set_bounds(self, q: np.ndarray, qd: np.ndarray, dx_start: np.ndarray,
                    dx_end: np.ndarray, fix_u_end: bool, ddt_max: float) -> None:
        """(4.68d) state bounds shifted by the nominal; (4.68c) fixed ends; (4.68e)."""
        n, lo, hi = self.n, self._l, self._u
        b = self.rows.bounds.start
        xl = np.vstack([-self.q_max[:, None] - q, -self.qd_max[:, None] - qd])
        xh = np.vstack([self.q_max[:, None] - q, self.qd_max[:, None] - qd])
        if self.q6_max is not None:  # widened to the fixed ends and the nominal's nodes
            ends = max(abs(q[5, 0] + dx_start[5]), abs(q[5, -1] + dx_end[5]))
            cap = np.maximum(max(self.q6_max, ends), np.abs(q[5]))  # [rad] per node
            xl[5] = np.maximum(xl[5], -cap - q[5])
            xh[5] = np.minimum(xh[5], cap - q[5])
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

    def _set_torque(self, model: pin.Model, data: pin.Data, q: np.ndarray,
                    u: np.ndarray) -> None:
        """(4.68f) linearised: one RNEA-derivative pass per node, written in bulk."""
        tau, dtau, M = linearise_torques(model, data, q, u)
        self._vals[self._tq_idx] = dtau.ravel()
        self._vals[self._tu_idx] = M.ravel()
        tr = self.rows.torque
        self._l[tr] = (-self.tau_lim - tau).ravel()
        self._u[tr] = (self.tau_lim - tau).ravel()

    def _set_image(self, model: pin.Model, data: pin.Data, q: np.ndarray,
                   object_position: np.ndarray) -> None:
        """(4.36) linearised: the object origin's pixel rows of all nodes in bulk."""
        pix, J_p = pixel_jacobians(*camera_poses(model, data, q), object_position)
        self._vals[self._img_idx] = J_p.ravel()
        # nominal already outside (should not be): only ask to not get worse
        self._l[self.rows.image] = np.minimum(self.img_lo[None, :] - pix, 0.0).ravel()
        self._u[self.rows.image] = np.maximum(self.img_hi[None, :] - pix, 0.0).ravel()

    def _set_tracking(self, model: pin.Model, data: pin.Data, q: np.ndarray,
                      twists: np.ndarray, track_tol: np.ndarray | None) -> None:
        """Linearised hand-pose tracking J_h dq_k = twist_k: a hard band of half-width
        ``track_tol`` and the soft part w_track |J_h dq_k - twist_k|^2 / 2 added to Q
        (4.68a)."""
        W = np.diag(np.r_[np.ones(3), np.full(3, 0.01)]) * self.weights.track
        tol = np.full(6, np.inf) if track_tol is None else track_tol
        for k, J_h in enumerate(hand_jacobians(model, data, q)):
            self._vals[self._trk[k]] = J_h.ravel()
            tk = self.rows.track.start + 6 * k
            self._l[tk:tk + 6] = twists[:, k] - tol
            self._u[tk:tk + 6] = twists[:, k] + tol
            JWJ = J_h.T @ W @ J_h
            sl, iu, ju = self._p_trk[k]
            self._pvals[sl] = JWJ[iu, ju]
            pd = self._diag[14 * k:14 * k + 7] + np.diag(JWJ)
            self._pvals[self._p_diag.start + 14 * k:self._p_diag.start + 14 * k + 7] = pd
            self._q[14 * k:14 * k + 7] = -J_h.T @ W @ twists[:, k]

    def _feasible(self, z: np.ndarray) -> bool:
        """z meets every row of the current A, l, u (to ``FEAS_TOL``)."""
        self._A.data = self._vals[self._perm]
        Az = self._A @ z
        return bool(np.all(np.isfinite(Az)) and np.all(Az >= self._l - FEAS_TOL)
                    and np.all(Az <= self._u + FEAS_TOL))

    def _solve_osqp(self, z_warm: np.ndarray | None, dx_start: np.ndarray,
                    dx_end: np.ndarray, fix_u_end: bool, ddt_max: float) -> QPResult:
        """OSQP on the updated values, warm-started from z_warm (the equality optimum:
        only the active bounds are missing) or else from the previous solution."""
        n, s, v = self.n, self._solver, self._vals
        if self.track:
            s.update(Px=self._pvals[self._pperm], q=self._q, Ax=v[self._perm], l=self._l,
                     u=self._u)
        else:
            s.update(Ax=v[self._perm], l=self._l, u=self._u)
        if z_warm is not None:
            s.warm_start(x=z_warm, y=self._y_prev if self._y_prev is not None
                         else np.zeros(self.m))
        elif self._x_prev is not None:
            s.warm_start(x=self._x_prev, y=self._y_prev)
        res = s.solve()
        status = str(res.info.status)
        ok = status in ("solved",) and res.x is not None and bool(np.all(np.isfinite(res.x)))
        if not ok:
            self._x_prev = self._y_prev = None
            z = np.zeros((7, n))
            return QPResult(False, status, z, z.copy(), z.copy(), 0.0)
        self._x_prev, self._y_prev = res.x.copy(), res.y.copy()
        X = res.x[:self.nx].reshape(n, 14).T.copy()
        U = res.x[self.nx:self.nx + self.nu].reshape(n, 7).T.copy()
        # the fixed quantities exactly (OSQP meets equalities to its tolerance only)
        X[:, 0], X[:, -1] = dx_start, dx_end
        U[:, 0] = 0.0
        if fix_u_end:
            U[:, -1] = 0.0
        ddt = float(np.clip(res.x[self.it], 0.0, ddt_max))
        return QPResult(True, status, X[:7], X[7:], U, ddt)
