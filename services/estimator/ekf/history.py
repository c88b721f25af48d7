"""The measurement-replay history of the object-pose EKF and its closed-form replay.

Every joint state appends an :class:`Entry` (stamp, q, qd, input u (3.15), state x, P).
A delayed measurement restores the entry at or before its exposure stamp, is applied
there, and the later inputs are replayed up to now: step by step (the filter's predict
(3.22f-g)) or all at once by :func:`compose_replay`, which is exact because f is linear
in x for a given input (see docs/estimator.md). Entries a composed replay passes are
filled in only when a later measurement needs one (:meth:`Entry.materialise`).
"""

from __future__ import annotations

import bisect
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from services.estimator.ekf.model import XI_LEFT_BASIS, transition

__all__ = ["Entry", "History", "Segment", "compose_replay"]

FloatArray = NDArray[np.float64]
#: cached (Phi, B, held input, T_a [s]) of the step from the previous entry to an entry
Step = tuple[FloatArray, FloatArray, FloatArray, float]


@dataclass
class Entry:
    """One point of the history: the filter state right after the joint state at t."""

    t: float  # [s]
    q: FloatArray  # [rad]
    qd: FloatArray  # [rad/s]
    #: [omega_c (camera) [rad/s], v_c (base) [m/s]] at t; the constant-velocity model
    #: appends vec(R_c^0) (9, :func:`~.moving.moving_input`)
    u: FloatArray
    x: FloatArray | None  # state (None: not initialised yet)
    P: FloatArray | None
    #: cached (Phi, B, held input, dt) of the step from the previous entry to this one
    step: Step | None = None
    #: the same step for the composed replay: [A (16, row-major), held v_c (3), dt]
    packed: FloatArray | None = None
    #: (segment, index) when a composed replay left x, P to be filled in on demand;
    #: x and P are then out of date (:meth:`materialise`)
    lazy: tuple[Segment, int] | None = None

    def step_from(self, prev: Entry, input_hold: Literal["average", "zoh"]) -> Step:
        """The Euler step (3.17a) from ``prev`` to this entry, computed once and cached.

        The held input over [t_prev, t): the mean of both ends (``"average"``) or the
        zero-order hold ``prev.u`` (``"zoh"``, the thesis).
        """
        if self.step is None:
            dt = self.t - prev.t
            u = 0.5 * (prev.u + self.u) if input_hold == "average" else prev.u
            Phi, B = transition(u, dt)
            self.step = (Phi, B, u, dt)
            self.packed = None
        if self.packed is None:
            Phi, _, u, dt = self.step
            self.packed = np.concatenate((Phi[:4, :4].ravel(), u[3:], (dt,)))
        return self.step

    def materialise(self) -> None:
        """Fill in the state of an entry left behind by a composed replay."""
        if self.lazy is not None:
            seg, k = self.lazy
            self.x, self.P = seg.state(k)
            self.lazy = None


@dataclass
class Segment:
    """The closed-form replay of :func:`compose_replay` from one entry.

    Step k (0-based) after the start entry: ``C[k]`` = A_k ... A_0, ``U[k]`` = sum of
    C_j^-1 Q_rr,j C_j^-T, ``r[k]`` the unit quaternion, ``d[k]`` the position [m],
    ``P_dd[k]`` the summed position noise; ``P0`` the covariance at the start entry.
    """

    C: FloatArray
    U: FloatArray
    r: FloatArray
    d: FloatArray
    P_dd: FloatArray
    P0: FloatArray

    def state(self, k: int) -> tuple[FloatArray, FloatArray]:
        """(x, P) after step k."""
        C = self.C[k]
        P = np.empty((7, 7))
        P[:4, :4] = C @ (self.P0[:4, :4] + self.U[k]) @ C.T
        P[:4, 4:] = C @ self.P0[:4, 4:]
        P[4:, :4] = P[:4, 4:].T
        P[4:, 4:] = self.P0[4:, 4:] + np.diag(self.P_dd[k])
        return np.concatenate((self.r[k], self.d[k])), P


class History:
    """The entries in stamp order, with their stamps [s] kept apart for bisection."""

    def __init__(self) -> None:
        self.entries: list[Entry] = []
        self.stamps: list[float] = []

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, i: int) -> Entry:
        return self.entries[i]

    def __iter__(self) -> Iterator[Entry]:
        return iter(self.entries)

    def append(self, entry: Entry) -> None:
        self.entries.append(entry)
        self.stamps.append(entry.t)

    def insert(self, i: int, entry: Entry) -> None:
        self.entries.insert(i, entry)
        self.stamps.insert(i, entry.t)

    def index_at(self, stamp: float) -> int:
        """Index of the newest entry at or before ``stamp`` [s]."""
        return bisect.bisect_right(self.stamps, stamp) - 1

    def trim(self, horizon: float) -> None:
        """Forget entries older than ``horizon`` [s] before the newest (in batches)."""
        limit = self.stamps[-1] - horizon
        if len(self.stamps) > 64 and self.stamps[32] < limit:
            k = bisect.bisect_left(self.stamps, limit) - 1
            if k > 0:
                del self.entries[:k]
                del self.stamps[:k]

    def clear(self) -> None:
        self.entries.clear()
        self.stamps.clear()


def compose_replay(entries: list[Entry], i: int, nominal_dt: float, q_diag: FloatArray,
                   input_hold: Literal["average", "zoh"]) -> None:
    """Re-predict ``entries[i+1:]`` from entry i in closed form, all steps at once (exact).

    Per step j (3.22f-g): ``r_j = A_j r_{j-1} / |.|`` with ``A_j = E_4 - T_a/2
    M(omega_j)``, ``d_j = d_{j-1} - T_a v_j``, ``P_j = Phi_j P_{j-1} Phi_j^T + Q_j``,
    ``Q_j = G_j Q G_j^T`` with G_j (3.19b) taken at r_{j-1} and Q (``q_diag``, per step
    of ``nominal_dt`` [s]) scaled by ``nominal_dt / T_a``. With the products
    ``C_k = A_k ... A_{i+1}`` (a parallel prefix scan: log2(n) batched 4x4 products)
    this is, exactly::

        r_k = C_k r_i / |C_k r_i|            (f is linear in r; the norm only scales)
        d_k = d_i + sum_{j<=k} (-T_a v_j)
        P_rr,k = C_k (P_rr,i + sum_{j<=k} C_j^-1 Q_rr,j C_j^-T) C_k^T
        P_rd,k = C_k P_rd,i,   P_dd,k = P_dd,i + sum_{j<=k} Q_dd,j

    (``Phi_j = blockdiag(A_j, E_3)`` and G_j is block diagonal, so the blocks
    separate; ``C_k C_j^-1 = A_k ... A_{j+1}``). Q_rr,j needs r_{j-1}, which the first
    line gives for all j at once, so nothing is approximated: the results equal the
    step-by-step replay to rounding (tests/test_ekf.py checks that). The newest entry
    gets its state at once; the ones in between are left lazy (:meth:`Entry.materialise`).
    """
    cur = entries[i]
    assert cur.x is not None and cur.P is not None
    packed = []
    for j in range(i + 1, len(entries)):
        e = entries[j]
        if e.packed is None:
            e.step_from(entries[j - 1], input_hold)
        packed.append(e.packed)
    n = len(packed)
    steps = np.array(packed)  # (n, 20): A_j (16), held v_c (3), T_a
    A = steps[:, :16].reshape(n, 4, 4)
    v = steps[:, 16:19]
    dt = steps[:, 19]
    # inclusive prefix products C[k] = A[k] ... A[0] (Hillis-Steele scan)
    C = A.copy()
    shift = 1
    while shift < n:
        C[shift:] = C[shift:] @ C[:-shift]
        shift *= 2
    r = C @ cur.x[:4]  # (n, 4)
    r /= np.linalg.norm(r, axis=1)[:, None]
    r_prev = np.vstack((cur.x[:4][None, :], r[:-1]))
    scale = nominal_dt / dt
    G = (0.5 * dt)[:, None, None] * (r_prev @ XI_LEFT_BASIS).reshape(n, 4, 3)
    G_T = G.transpose(0, 2, 1)
    Q_rr = (G * (q_diag[:3][None, :] * scale[:, None])[:, None, :]) @ G_T
    # A_j^T A_j = (1 + T_a^2 |omega|^2 / 4) E_4 (M(omega) is skew with M^2 =
    # -|omega|^2 E_4), so C_k^-1 = C_k^T / c_k with c_k the squared column norm
    C_T = C.transpose(0, 2, 1)
    C_inv = C_T / np.einsum("nij,nij->n", C[:, :, :1], C[:, :, :1])[:, None, None]
    U = np.cumsum(C_inv @ Q_rr @ C_inv.transpose(0, 2, 1), axis=0)
    P_dd = np.cumsum(q_diag[3:][None, :] * (scale * dt * dt)[:, None], axis=0)
    d = cur.x[4:] + np.cumsum(-dt[:, None] * v, axis=0)
    seg = Segment(C, U, r, d, P_dd, cur.P.copy())
    for k, e in enumerate(entries[i + 1:-1]):
        e.lazy = (seg, k)
    last = entries[-1]
    last.x, last.P = seg.state(n - 1)
    last.lazy = None
