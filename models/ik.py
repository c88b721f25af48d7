"""Closed-form inverse kinematics of the iiwa 14 (Table A.1), parameterised by the arm angle.

The chain of Table A.1 with the joint transforms (2.2), (2.4)-(2.5) is a spherical
shoulder / spherical wrist arm: axes 1, 2, 3 meet in S = [0, 0, l0 + l1] (the offset d1
lies along axis 2), axes 3, 4, 5 in the elbow E (d3 along axis 4) and axes 5, 6, 7 in
the wrist W (d5 along axis 6), so with R_0^3 = Rz(q1) Ry(q2) Rz(q3)

    W = p_7 - l6 z_7 = S + R_0^3 [0, 0, l2 + l3] + R_0^3 Rx(pi/2) Rz(q4) [0, l4 + l5, 0]

holds exactly and the solution below is exact (docs/ik.md). Method of Shimizu et al.
2008 ("Analytical inverse kinematic computation for 7-DOF redundant manipulators with
joint limits and its application to redundancy resolution"):

- |W - S| gives |q4| (law of cosines);
- the reference shoulder R^o (q3 = 0, q4 = -|q4|) puts the elbow in the vertical plane
  through S and W, above the S-W line; the arm angle psi turns it about
  u = (W - S) / |W - S|: R_0^3(psi) = Rot(u, psi) R^o = As sin psi + Bs cos psi + Cs,
  and M = R_4^7 Rx(pi/2) = (R_0^3(psi) R_3^4)' R_0^7 Rx(pi/2) likewise;
- R_0^3 = Rz(q1) Ry(q2) Rz(q3) and M = Ry(q5) Rz(-q6) Ry(q7) give the joints; the 8
  branches (sign q4, sign q2, sign q6) follow from one by q2, q6 -> -q2, -q6 with
  q1, q7 -> q1 +- pi, q7 +- pi, and q4 -> -q4 with q3, q5 -> q3 +- pi, q5 +- pi, all at
  the same elbow point, hence the same psi;
- joints 1, 3, 5, 7 are atan2 of two sinusoids in psi, joints 2, 6 arccos of one: the
  arm angles where a joint meets its limit are the roots of a sin psi + b cos psi + c
  = 0, so the limit-respecting psi intervals of every branch are exact.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from models.errors import ModelError
from models.params import ARM, LIMITS

__all__ = ["FRAMES", "IKError", "R_IN", "R_OUT", "Unreachable", "all_solutions", "arm_angle",
           "feasible_arm_angles", "solve", "wrist_distance"]

#: [m] shoulder point S = [0, 0, S_Z] in the base frame, upper arm |E - S|, forearm
#: |W - E|, |W - o_7|
S_Z = ARM.l0 + ARM.l1
L_SE = ARM.l2 + ARM.l3
L_EW = ARM.l4 + ARM.l5
L_W7 = ARM.l6
Q_MAX = np.asarray(LIMITS.q_max)
#: [m] reach of W about S with |q4| <= q_max[3]: the shell R_IN <= |W - S| <= R_OUT
R_OUT = L_SE + L_EW
R_IN = float(np.sqrt(L_SE**2 + L_EW**2 + 2.0 * L_SE * L_EW * np.cos(Q_MAX[3])))
#: largest |R'R - I| and |last row - [0, 0, 0, 1]| accepted in a target
ORTHONORMAL_TOL = 1e-6
#: [rad] a joint this little beyond its limit (rounding at an interval end) is put on it
LIMIT_TOL = 1e-12

_TWO_PI = 2.0 * np.pi
_ZERO7 = np.zeros(7)


def _rot(axis: int, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _pose(xyz: tuple[float, float, float], R: np.ndarray) -> np.ndarray:
    H = np.eye(4)
    H[:3, :3], H[:3, 3] = R, xyz
    return H


# Table A.1 rows 7->e, 7->h, 7->c: H_7^frame.
_H_7_FRAME: dict[str, np.ndarray] = {
    "link7": np.eye(4),
    "flange": _pose((0.0, 0.0, ARM.l7), np.eye(3)),
    "hand": _pose((0.0, 0.0, ARM.l7 + ARM.l_h), _rot(2, np.pi / 2)),
    "camera": _pose((0.0, ARM.d_c, ARM.l7 + ARM.l_c), _rot(2, np.pi) @ _rot(0, ARM.theta_c)),
}
_H_FRAME_7 = {name: np.linalg.inv(H) for name, H in _H_7_FRAME.items()}
#: the frames fixed to link 7 whose pose the IK accepts
FRAMES: tuple[str, ...] = tuple(_H_7_FRAME)

# The joints come from 10 entries e of R = R_0^3 and M = R_4^7 Rx(pi/2):
#   e = [R12, R21, M21, M12, R02, -R20, -M01, M10, R22, M11],
#   q1, q3, q5, q7 = atan2(e[0:4], e[4:8]) (base branch),
#   |q2| = atan2(hypot(e[0], e[4]), e[8]), |q6| = atan2(hypot(e[2], e[6]), e[9]).
# With Rot(u, psi) R^o = R^o Rot(u3, psi), u3 = R^o' u, and Rot(u3, psi) = K_s sin psi +
# K_c cos psi + K_1: R = R^o Rot(u3, psi) and M' = (R_0^7 Rx(pi/2))' R^o Rot(u3, psi) R_3^4,
# i.e. blocks of B = [R^o ; R_0^7' R^o] Rot(u3, psi) [I, R_3^4] (6 x 6): R[i, j] = B[i, j],
# M[i, j] = s_j B[3 + p_j, 3 + i] with (p, s) = ((0, +), (2, +), (1, -)) from Rx(pi/2):
_E_ROW = np.array([1, 2, 5, 4, 0, 2, 5, 3, 2, 5])
_E_COL = np.array([2, 1, 5, 4, 2, 0, 3, 4, 2, 4])
_E_SIGN = np.array([1.0, 1.0, 1.0, -1.0, 1.0, -1.0, -1.0, 1.0, 1.0, 1.0])
#: the 8 branches, in the order of ``all_solutions``' rows: (sign q4, sign q2, sign q6);
#: the entries above give the base branch (-1, +1, -1)
BRANCHES: tuple[tuple[int, int, int], ...] = tuple(
    (s4, s2, s6) for s4 in (-1, 1) for s2 in (-1, 1) for s6 in (-1, 1))
_B = np.array(BRANCHES)
# joints 1, 3, 5, 7 of each branch turned by pi against the base branch: (8, 4)
_FLIP = np.stack([_B[:, 1] < 0, (_B[:, 1] < 0) ^ (_B[:, 0] > 0),
                  (_B[:, 2] > 0) ^ (_B[:, 0] > 0), _B[:, 2] > 0], axis=1)
_FLIP_PI = np.pi * _FLIP.T  # (4, 8)
_SIGN_26 = _B[:, [1, 2]].T.astype(float)  # (2, 8)
_SIGN_4 = _B[:, 0].astype(float)
_CODE_WEIGHT = 2.0 ** np.arange(10)
# Feasibility code of a piece of arm angles, from the base branch's joints at its middle:
# bit j (0..3) |q_{2j+1}| <= q_max, bit 4 + j |q_{2j+1}| >= pi - q_max (the joint turned
# by pi within its limit), bits 8, 9 cos q2, cos q6 >= cos q_max. Branch b needs _NEED[b].
_NEED = ((~_FLIP) * 2 ** np.arange(4) + _FLIP * 2 ** np.arange(4, 8)).sum(axis=1)[:, None]
_NEED += 2**8 + 2**9
_J4 = np.arange(4)


class _Limits:
    """The tables of one set of joint limits q_max [rad] (Table A.8, optionally shrunk).

    ``r_in`` [m]: the inner radius of the reach shell set by the joint-4 limit;
    ``code_threshold``: the thresholds of the feasibility code (above);
    [a; b; k] = coef @ ``root_map`` + ``root_shift``: a sin psi + b cos psi + k = 0 where
    joint 2j+1 of the base branch is at theta = +q_max (column j) or -q_max (column
    4 + j), N cos(theta) - D sin(theta) = 0, and where cos q2, cos q6 = cos q_max
    (columns 8, 9).
    """

    def __init__(self, q_max: np.ndarray) -> None:
        self.q_max = q_max
        self.r_in = float(np.sqrt(L_SE**2 + L_EW**2 + 2.0 * L_SE * L_EW * np.cos(q_max[3])))
        tan_max, cos_min = q_max[0::2], np.cos(q_max[[1, 5]])
        self.code_threshold = np.concatenate([tan_max, tan_max - np.pi, -cos_min])[:, None]
        m = np.zeros((10, 10))
        m[_J4, _J4] = m[_J4, _J4 + 4] = np.cos(tan_max)
        m[_J4 + 4, _J4] = -np.sin(tan_max)
        m[_J4 + 4, _J4 + 4] = np.sin(tan_max)
        m[8, 8] = m[9, 9] = 1.0
        self.root_map = m
        self.root_shift = np.zeros((3, 10))
        self.root_shift[2, 8:] = -cos_min


_FULL = _Limits(Q_MAX)
_SHRUNK: dict[float, _Limits] = {0.0: _FULL}


def _limits(margin: object) -> _Limits:
    """The tables for the limits q_max (1 - margin), margin in [0, 0.5] (cached)."""
    try:
        m = float(margin)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise IKError(f"margin must be a number in [0, 0.5], got {margin!r}") from None
    if not 0.0 <= m <= 0.5:
        raise IKError(f"margin must be a number in [0, 0.5], got {margin!r}")
    lim = _SHRUNK.get(m)
    if lim is None:
        if len(_SHRUNK) > 64:  # a handful of margins in practice; bound the cache
            _SHRUNK.clear()
            _SHRUNK[0.0] = _FULL
        lim = _SHRUNK[m] = _Limits(Q_MAX * (1.0 - m))
    return lim


_ENDS = np.array([-np.pi, np.pi])
_EIGHT = np.arange(8)


class IKError(ModelError):
    """Bad input to the inverse kinematics (shape, NaN, not a rotation, unknown frame)."""


class Unreachable(IKError):  # noqa: N818 (the name the issue asks for)
    """No joint vector within the limits reaches the target.

    ``distance`` [m]: how far W = p_7 - l6 z_7 lies outside the reach shell
    R_IN <= |W - S| <= R_OUT (0 when W is inside it); ``limit_violation`` [rad]: when W
    is inside it, the least over branches and arm angles (sampled every 0.25 deg) of the
    largest joint-limit excess max_j(|q_j| - q_max_j), else 0. The sampling costs ~50 ms,
    so it runs only when ``limit_violation`` is read (a failure in a search loop stays
    as cheap as a solve).
    """

    def __init__(self, message: str, distance: float,
                 limit_violation: float | Callable[[], float] = 0.0) -> None:
        super().__init__(message)
        self.distance = float(distance)
        self._limit_violation = limit_violation

    @property
    def limit_violation(self) -> float:
        """[rad] see the class docstring (computed on first access)."""
        if callable(self._limit_violation):
            self._limit_violation = float(self._limit_violation())
        return float(self._limit_violation)


def _link7_target(target: object, frame: str) -> np.ndarray:
    """H_0^7 for a pose of ``frame``: target @ inv(H_7^frame), after the input checks."""
    try:
        H_frame_7 = _H_FRAME_7[frame]
    except (KeyError, TypeError):
        raise IKError(f"unknown frame {frame!r}; valid: {list(FRAMES)}") from None
    H = np.asarray(target, dtype=float)
    if H.shape != (4, 4):
        raise IKError(f"target must be a 4x4 homogeneous transform, got shape {H.shape}")
    (a, b, c, x), (d, e, f, y), (g, h, i, z), last = rows = H.tolist()
    # the sum is finite for finite entries (up to overflow, which the exact check clears)
    if not math.isfinite(a + b + c + x + d + e + f + y + g + h + i + z + sum(last)) and (
            not np.isfinite(H).all()):
        raise IKError(f"target must be finite, got {rows}")
    err = max(abs(a * a + d * d + g * g - 1.0), abs(b * b + e * e + h * h - 1.0),
              abs(c * c + f * f + i * i - 1.0), abs(a * b + d * e + g * h),
              abs(a * c + d * f + g * i), abs(b * c + e * f + h * i))  # |R'R - I|
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    if err > ORTHONORMAL_TOL or det < 0.0:
        raise IKError(f"target rotation is not orthonormal with det +1 "
                      f"(|R'R - I| = {err:.1e}, det = {det:.3f})")
    if max(abs(last[0]), abs(last[1]), abs(last[2]), abs(last[3] - 1.0)) > ORTHONORMAL_TOL:
        raise IKError(f"target's last row must be [0, 0, 0, 1], got {last}")
    return H @ H_frame_7


def wrist_distance(target: object, frame: str = "hand") -> float:
    """|W - S| [m] of a target: the wrist point W = p_7 - l6 z_7 from the shoulder S
    (reachable only within [R_IN, R_OUT]; R_OUT - |W - S| is the margin to full stretch).

    Raises:
        IKError: bad target or frame.
    """
    H7 = _link7_target(target, frame)
    return math.sqrt((H7[0, 3] - L_W7 * H7[0, 2]) ** 2 + (H7[1, 3] - L_W7 * H7[1, 2]) ** 2
                     + (H7[2, 3] - L_W7 * H7[2, 2] - S_Z) ** 2)


def _elbow(d: float) -> float:
    """|q4| [rad] for |W - S| = d (law of cosines), by the half-angle form (exact near 0)."""
    two_ll = 2.0 * L_SE * L_EW
    one_minus_c = (R_OUT - d) * (R_OUT + d) / two_ll
    one_plus_c = (d - abs(L_SE - L_EW)) * (d + abs(L_SE - L_EW)) / two_ll
    return 2.0 * math.atan2(math.sqrt(max(one_minus_c, 0.0)), math.sqrt(max(one_plus_c, 0.0)))


def _reference_shoulder(x_sw: tuple[float, float, float], q4_abs: float) -> np.ndarray:
    """R^o = Rz(q1) Ry(q2) with q3 = 0, q4 = -|q4| reaching W - S = x_sw (Table A.1)."""
    x, y, z = x_sw
    q1 = math.atan2(y, x)
    q2 = math.atan2(math.hypot(x, y), z) - math.atan2(L_EW * math.sin(q4_abs),
                                                      L_SE + L_EW * math.cos(q4_abs))
    c1, s1, c2, s2 = math.cos(q1), math.sin(q1), math.cos(q2), math.sin(q2)
    return np.array([[c1 * c2, -s1, c1 * s2], [s1 * c2, c1, s1 * s2], [-s2, 0.0, c2]])


def _shoulder_rotation(q: np.ndarray) -> np.ndarray:
    """R_0^3 = Rz(q1) Ry(q2) Rz(q3) (Table A.1 rows 0->1 .. 2->3)."""
    q1, q2, q3 = q[:3].tolist()
    c1, s1, c2, s2, c3, s3 = (math.cos(q1), math.sin(q1), math.cos(q2), math.sin(q2),
                              math.cos(q3), math.sin(q3))
    return np.array([
        [c1 * c2 * c3 - s1 * s3, -c1 * c2 * s3 - s1 * c3, c1 * s2],
        [s1 * c2 * c3 + c1 * s3, -s1 * c2 * s3 + c1 * c3, s1 * s2],
        [-s2 * c3, s2 * s3, c2]])


def _psi(r03: np.ndarray, q4: float, r_ref: np.ndarray, u: tuple[float, float, float]
         ) -> float:
    """Arm angle [rad] of shoulder r03 with elbow angle q4: the angle of the rotation about
    u nearest (Frobenius) to r03 R_ref', R_ref = R^o for q4 <= 0 and R^o Rz(pi) for q4 > 0
    (the same elbow point on both q4 branches)."""
    if q4 > 0.0:
        r_ref = r_ref * (-1.0, -1.0, 1.0)
    (a, b, c), (d, e, f), (g, h, i) = (r03 @ r_ref.T).tolist()
    x, y, z = u
    twice_sin = x * (h - f) + y * (c - g) + z * (d - b)
    u_rel_u = x * (a * x + b * y + c * z) + y * (d * x + e * y + f * z) + z * (
        g * x + h * y + i * z)
    return math.atan2(twice_sin, a + e + i - u_rel_u)


class _Arm:
    """What one target fixes: |q4|, the S-W axis u, R^o and the coefficients (3, 10) of
    the 10 entries e(psi) = coef' [sin psi, cos psi, 1] of the base branch."""

    def __init__(self, target: object, frame: str, limits: _Limits = _FULL) -> None:
        self.lim = limits
        H7 = _link7_target(target, frame)
        (_, _, zx, px), (_, _, zy, py), (_, _, zz, pz), _ = H7.tolist()
        x_sw = (px - L_W7 * zx, py - L_W7 * zy, pz - L_W7 * zz - S_Z)
        d = math.sqrt(x_sw[0] ** 2 + x_sw[1] ** 2 + x_sw[2] ** 2)
        r_in = limits.r_in
        if d > R_OUT or d < r_in:
            where = "beyond the reach" if d > R_OUT else "inside the joint-4-limited reach"
            dist = max(d - R_OUT, r_in - d)
            raise Unreachable(f"wrist point {where}: |W - S| = {d:.4f} m, shell "
                              f"[{r_in:.4f}, {R_OUT:.4f}] m, {dist:.4g} m outside", dist)
        self.q4_abs = q4_abs = _elbow(d)
        self.u = (x_sw[0] / d, x_sw[1] / d, x_sw[2] / d)
        self.r_ref = r_ref = _reference_shoulder(x_sw, q4_abs)
        c4, s4 = math.cos(q4_abs), math.sin(q4_abs)
        a, c = L_EW * s4 / d, (L_SE + L_EW * c4) / d  # u3 = [a, 0, c]
        ac = a * c
        k = np.array([0.0, -c, 0.0, c, 0.0, -a, 0.0, a, 0.0,  # K_s = [u3]x
                      1.0 - a * a, 0.0, -ac, 0.0, 1.0, 0.0, -ac, 0.0, 1.0 - c * c,  # I - u3 u3'
                      a * a, 0.0, ac, 0.0, 0.0, 0.0, ac, 0.0, c * c]).reshape(3, 3, 3)
        # [I, R_3^4] with R_3^4 = Rx(pi/2) Rz(-|q4|)
        right = np.array([1.0, 0.0, 0.0, c4, s4, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0,
                          0.0, 0.0, 1.0, -s4, c4, 0.0]).reshape(3, 6)
        blocks = np.concatenate([r_ref, H7[:3, :3].T @ r_ref]) @ k @ right  # (3, 6, 6)
        self.coef = blocks[:, _E_ROW, _E_COL] * _E_SIGN
        self._c_sin, self._c_cos, self._c_one = self.coef[:, :, None]

    def entries(self, psi: np.ndarray) -> np.ndarray:
        """The 10 entries (10, n) at arm angles psi (n,)."""
        return self._c_sin * np.sin(psi) + self._c_cos * np.cos(psi) + self._c_one

    def joints(self, psi: np.ndarray) -> np.ndarray:
        """Joint vectors (8, 7) of the 8 branches, branch b at arm angle psi[b]."""
        e = self.entries(psi)
        tan = np.arctan2(e[0:4], e[4:8])
        q = np.empty((7, 8))
        q[0::2] = tan - np.copysign(_FLIP_PI, tan)
        q[1::4] = _SIGN_26 * np.arctan2(np.hypot(e[0:4:2], e[4:8:2]), e[8:10])
        q[3] = _SIGN_4 * self.q4_abs
        return q.T

    def pieces(self, center: float) -> tuple[np.ndarray, np.ndarray]:
        """Arm angles relative to ``center`` (m+1,), sorted in [-pi, pi], where a joint of
        some branch may meet its limit, and the feasibility (8, m) of the m pieces between.

        Tangent type (joints 1, 3, 5, 7): q = atan2(N, D) = theta at the roots of
        N cos(theta) - D sin(theta) = 0, theta = +-q_max (the same equation as for the
        joint turned by pi); cosine type (joints 2, 6): cos q = cos(q_max). Both are
        a sin psi + b cos psi + k = 0; the shoulder / wrist singularities (N = D = 0) are
        roots of the same equations. Between two roots no joint crosses a limit, so the
        middle of a piece decides it.
        """
        a, b, k = self.coef @ self.lim.root_map + self.lim.root_shift
        s = -k / np.maximum(np.hypot(a, b), 1e-300)
        real = np.abs(s) <= 1.0
        base = np.arcsin(s[real])
        phi = np.arctan2(b[real], a[real]) + center
        roots = np.concatenate([base - phi, np.pi - base - phi])
        bounds = np.sort(np.concatenate([_ENDS, np.mod(roots + np.pi, _TWO_PI) - np.pi]))
        e = self.entries(0.5 * (bounds[1:] + bounds[:-1]) + center)
        big = np.abs(np.arctan2(e[0:4], e[4:8]))
        code = _CODE_WEIGHT @ (np.concatenate([big, -big, -e[8:10]]) <= self.lim.code_threshold)
        return bounds, (code.astype(np.int64) & _NEED) == _NEED


def _merge(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Join touching pieces [lo_i, hi_i] (sorted) into intervals (k, 2) of positive width."""
    out: list[list[float]] = []
    for a, b in zip(lo.tolist(), hi.tolist(), strict=True):
        if out and a <= out[-1][1]:
            out[-1][1] = b
        else:
            out.append([a, b])
    return np.array([iv for iv in out if iv[1] > iv[0]]).reshape(-1, 2)


def feasible_arm_angles(target: object, frame: str = "hand", margin: float = 0.0
                        ) -> dict[tuple[int, int, int], np.ndarray]:
    """Arm-angle intervals [rad] in which each branch respects the joint limits
    q_max (1 - ``margin``).

    Keys: the 8 ``BRANCHES`` (sign q4, sign q2, sign q6); values: (k, 2) sorted [lo, hi]
    within [-pi, pi] (an interval across psi = +-pi comes as two pieces ending there).

    Raises:
        Unreachable: the wrist point is outside the reach shell.
        IKError: bad target or frame.
    """
    bounds, ok = _Arm(target, frame, _limits(margin)).pieces(0.0)
    return {branch: _merge(bounds[:-1][m], bounds[1:][m])
            for branch, m in zip(BRANCHES, ok, strict=True)}


def all_solutions(target: object, frame: str = "hand", arm_angle: float = 0.0,
                  margin: float = 0.0) -> np.ndarray:
    """Every joint vector (k, 7), k <= 8, within the limits q_max (1 - ``margin``) with
    H_0^frame = ``target`` at arm angle ``arm_angle`` [rad]; rows in the order of
    ``BRANCHES``.

    Raises:
        Unreachable: the wrist point is outside the reach shell.
        IKError: bad target, frame or arm angle.
    """
    psi = float(arm_angle)
    if not math.isfinite(psi):
        raise IKError(f"arm_angle must be finite, got {arm_angle}")
    lim = _limits(margin)
    q = _Arm(target, frame, lim).joints(np.full(8, psi))
    keep = (np.abs(q) <= lim.q_max + LIMIT_TOL).all(axis=1)
    return np.minimum(np.maximum(q[keep], -lim.q_max), lim.q_max)


def _joint_vector(q: object, name: str) -> np.ndarray:
    v = np.asarray(q, dtype=float)
    if v.shape != (7,) or not np.isfinite(v).all():
        raise IKError(f"{name} must be 7 finite joint angles, got {np.asarray(q).tolist()}")
    return v


def arm_angle(q: object) -> float:
    """Arm angle psi [rad] of joint vector ``q``: the turn of its elbow about the S-W axis
    from the reference plane (q3 = 0), the inverse of ``all_solutions``' parameter."""
    q = _joint_vector(q, "q")
    r03 = _shoulder_rotation(q)
    x_sw = tuple((r03 @ (-L_EW * math.sin(q[3]), 0.0, L_SE + L_EW * math.cos(q[3]))).tolist())
    d = math.sqrt(x_sw[0] ** 2 + x_sw[1] ** 2 + x_sw[2] ** 2)
    u = (x_sw[0] / d, x_sw[1] / d, x_sw[2] / d)
    return _psi(r03, float(q[3]), _reference_shoulder(x_sw, abs(float(q[3]))), u)


def _limit_violation(arm: _Arm) -> float:
    """Least over branches and arm angles (every 0.25 deg) of max_j(|q_j| - q_max_j)."""
    excess = [(np.abs(arm.joints(np.full(8, psi))) - arm.lim.q_max).max(axis=1).min()
              for psi in np.linspace(-np.pi, np.pi, 1441)]
    return float(min(excess))


def solve(target: object, frame: str = "hand", q_ref: object = None,
          margin: float = 0.0) -> np.ndarray:
    """The joint vector (7,) within the limits q_max (1 - ``margin``) with H_0^frame =
    ``target`` nearest ``q_ref``. ``margin`` (relative, in [0, 0.5]) keeps every joint
    that fraction of its range inside the limits of Table A.8 (a reach margin).

    For every branch the arm angle is the feasible one nearest to psi_ref, the arm angle
    of q_ref's shoulder about the target's S-W axis; of the 8 branches the solution
    nearest q_ref (Euclidean, joint space) wins. Without q_ref: psi_ref = 0 (elbow up in
    the vertical plane through S and W) and the branch nearest the zero vector.

    Raises:
        Unreachable: outside the reach (``distance`` > 0) or no arm angle respects the
            limits (``distance`` 0, ``limit_violation`` > 0).
        IKError: bad target, frame, q_ref or margin.
    """
    q_near = _ZERO7 if q_ref is None else _joint_vector(q_ref, "q_ref")
    arm = _Arm(target, frame, _limits(margin))
    psi_ref = 0.0 if q_ref is None else _psi(
        _shoulder_rotation(q_near), float(q_near[3]), arm.r_ref, arm.u)
    bounds, ok = arm.pieces(psi_ref)
    # the point of each piece nearest psi_ref (relative 0), then each branch's nearest
    nearest = np.minimum(np.maximum(bounds[:-1], 0.0), bounds[1:])
    pick = np.where(ok, np.abs(nearest), np.inf).argmin(axis=1)
    feasible = ok[_EIGHT, pick]
    if not feasible.any():
        raise Unreachable("wrist point reachable but no arm angle respects the joint limits",
                          0.0, lambda: _limit_violation(arm))
    q = arm.joints(nearest[pick] + psi_ref)
    dist = np.where(feasible, ((q - q_near) ** 2).sum(axis=1), np.inf)
    # a psi at a piece end puts its joint on the limit up to rounding
    q_max = arm.lim.q_max
    return np.minimum(np.maximum(q[int(dist.argmin())], -q_max), q_max)
