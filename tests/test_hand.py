"""Tests of the SDH2 grasp kinematics, models/hand.py (thesis Sec. 2.3, (2.20)-(2.46))."""

from __future__ import annotations

import itertools

import casadi as ca
import numpy as np
import pytest

from models import hand
from models.hand import (
    HandError,
    InfeasibleGraspError,
    feasibility,
    feasibility_of_grasp,
    finger_points,
    fingertip_geometry,
    grasp_to_joints,
    joints_to_grasp,
)
from models.params import HAND, LIMITS

DEG = np.pi / 180.0
Q_G_MIN = np.array(LIMITS.q_g_min)
Q_G_MAX = np.array(LIMITS.q_g_max)
N_GRID = 11  # points per axis of the Table A.8 grasp box
# Feasible share of the 11^4 grid of the Table A.8 box (21^4 grid: 0.575).
FEASIBLE_FRACTION_11 = 0.5515


def _box_grid(n: int = N_GRID) -> np.ndarray:
    axes = [np.linspace(Q_G_MIN[k], Q_G_MAX[k], n) for k in range(4)]
    return np.array(list(itertools.product(*axes)))


def _joints(q_h2: float, q_h3: float, q_h6: float, q_h7: float) -> np.ndarray:
    q = np.array(HAND.q_h0, dtype=float)
    q[[1, 2, 5, 6]] = [q_h2, q_h3, q_h6, q_h7]
    return q


# --------------------------------------------------------------------------------------
# Independent forward kinematics: 3-D homogeneous transforms of (2.20), (2.21)
# built from elementary rotations, not from the closed forms (2.22)-(2.24).
# --------------------------------------------------------------------------------------
def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _homog(rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = trans
    return out


def _chain(q_h: np.ndarray) -> dict[str, np.ndarray]:
    """H_h^h2 and H_h^h6 (4x4) of the two grasping fingers, with q_h1 taken from q_h."""
    h = HAND
    q_h1 = q_h[0]
    H_h_h1 = _homog(_rz(-np.pi / 2 - q_h1) @ _rx(q_h[1]), np.array([h.l1, -h.b1, h.h1]))
    H_h1_h2 = _homog(_rx(q_h[2]), np.array([0.0, 0.0, h.h2]))
    H_h_h5 = _homog(_rz(-np.pi / 2 + q_h1) @ _rx(q_h[5]), np.array([h.l1, h.b1, h.h1]))
    H_h5_h6 = _homog(_rx(q_h[6]), np.array([0.0, 0.0, h.h2]))
    return {"h2": H_h_h1 @ H_h1_h2, "h6": H_h_h5 @ H_h5_h6}


def _point(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    return (H @ np.append(p, 1.0))[:3]


def _points_by_chain(q_h: np.ndarray) -> dict[str, np.ndarray]:
    h = HAND
    frames = _chain(q_h)
    p_C = np.array([0.0, h.s_C * np.sin(h.theta), h.s_C * np.cos(h.theta)])  # (2.20a)
    p_T = np.array([0.0, -h.s_T * np.sin(h.eta), h.s_T * np.cos(h.eta)])  # from (2.39a)
    out = {
        "C1": _point(frames["h2"], p_C),
        "C3": _point(frames["h6"], p_C),
        "T1": _point(frames["h2"], p_T),
        "T3": _point(frames["h6"], p_T),
    }
    out["G"] = 0.5 * (out["C1"] + out["C3"])
    return out


def _joint_samples() -> list[np.ndarray]:
    """Feasible joint configurations on the larger-root branch (q_h3, q_h7 < theta)."""
    q_prox = np.linspace(-50.0, 50.0, 11) * DEG
    q_dist = np.linspace(-40.0, 50.0, 10) * DEG
    samples = []
    for q_h2, q_h3, q_h6, q_h7 in itertools.product(q_prox, q_dist, q_prox[::2], q_dist[::2]):
        q_h = _joints(q_h2, q_h3, q_h6, q_h7)
        if np.max(feasibility(q_h, joints_to_grasp(q_h))) <= 0.0:
            samples.append(q_h)
    return samples


# --------------------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------------------
def test_round_trip_grasp_box() -> None:
    """q_G -> q_h -> q_G to 1e-9 wherever the inverse kinematics exists on the box grid."""
    grid = _box_grid()
    n_feasible = 0
    n_real = 0
    for q_G in grid:
        h_G = feasibility_of_grasp(q_G)
        if h_G[0] > 0.0 or h_G[1] > 0.0:
            with pytest.raises(InfeasibleGraspError):
                grasp_to_joints(q_G)
            continue
        n_real += 1
        q_h = grasp_to_joints(q_G)
        np.testing.assert_allclose(joints_to_grasp(q_h), q_G, rtol=0.0, atol=1e-9)
        np.testing.assert_allclose(feasibility(q_h, q_G), h_G, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(q_h[[0, 3, 4]], np.deg2rad([90.0, 90.0, 60.0]), atol=0)
        if np.max(h_G) <= 0.0:
            n_feasible += 1
            assert np.all(q_h >= np.array(LIMITS.q_h_min))
            assert np.all(q_h <= np.array(LIMITS.q_h_max))
    fraction = n_feasible / len(grid)
    print(f"feasible fraction of the Table A.8 box ({N_GRID}^4 grid): {fraction:.4f}")
    assert fraction == pytest.approx(FEASIBLE_FRACTION_11, abs=5e-4)
    assert n_real > n_feasible  # the other constraints cut more than the discriminants


def test_round_trip_joints() -> None:
    """q_h -> q_G -> q_h to 1e-9 over feasible joint samples on the chosen branch."""
    samples = _joint_samples()
    assert len(samples) > 200
    for q_h in samples:
        np.testing.assert_allclose(grasp_to_joints(joints_to_grasp(q_h)), q_h, atol=1e-9)


def test_larger_root_is_selected() -> None:
    """The other IK branch (q_h3 > theta) maps onto its mirror with a larger q_h2, (2.35)."""
    theta = HAND.theta
    q_h = _joints(-30 * DEG, theta + 40 * DEG, -25 * DEG, theta + 35 * DEG)
    q_G = joints_to_grasp(q_h)
    q_back = grasp_to_joints(q_G)
    np.testing.assert_allclose(joints_to_grasp(q_back), q_G, atol=1e-12)
    assert q_back[1] > q_h[1] and q_back[5] > q_h[5]
    # the two roots are mirror images about the line from the proximal joint to C
    np.testing.assert_allclose(q_back[2], theta - 40 * DEG, atol=1e-9)
    np.testing.assert_allclose(q_back[6], theta - 35 * DEG, atol=1e-9)


def test_distal_angle_matches_printed_arcsin() -> None:
    """(2.36) as printed (arcsin of the y component) equals the atan2 form on the box."""
    h = HAND
    for q_G in _box_grid(6):
        try:
            q_h = grasp_to_joints(q_G)
        except InfeasibleGraspError:
            continue
        R = h.r_T2 + q_G[0] / 2
        y_C1 = q_G[2] - R * np.cos(q_G[1])
        y_C3 = q_G[2] + R * np.cos(q_G[1])
        q_h3 = -q_h[1] + h.theta - np.arcsin((np.sin(q_h[1]) * h.h2 - h.b1 - y_C1) / h.s_C)
        q_h7 = -q_h[5] + h.theta - np.arcsin((np.sin(q_h[5]) * h.h2 - h.b1 + y_C3) / h.s_C)
        np.testing.assert_allclose([q_h3, q_h7], q_h[[2, 6]], atol=1e-9)


# --------------------------------------------------------------------------------------
# Forward kinematics against the transform chain
# --------------------------------------------------------------------------------------
def test_rotation_matrices_as_printed() -> None:
    """R_h^h1 (2.21a) and R_h^h5 (2.21e) at q_h1 = 90 deg match the thesis' matrices."""
    q = 0.3
    c, s = np.cos(q), np.sin(q)
    R_h_h1 = _rz(-np.pi / 2 - 90 * DEG) @ _rx(q)
    R_h_h5 = _rz(-np.pi / 2 + 90 * DEG) @ _rx(q)
    np.testing.assert_allclose(R_h_h1, [[-1, 0, 0], [0, -c, s], [0, s, c]], atol=1e-15)
    np.testing.assert_allclose(R_h_h5, [[1, 0, 0], [0, c, -s], [0, s, c]], atol=1e-15)


def test_forward_kinematics_against_chain() -> None:
    rng = np.random.default_rng(7)
    for _ in range(200):
        q_h = _joints(*rng.uniform(-np.pi / 2, np.pi / 2, 4))
        expected = _points_by_chain(q_h)
        got = finger_points(q_h)
        for key in ("C1", "C3", "T1", "T3", "G"):
            np.testing.assert_allclose(got[key], expected[key], atol=1e-14, err_msg=key)
        C1, C3 = expected["C1"], expected["C3"]
        d_G = np.linalg.norm(C3 - C1) - 2 * HAND.r_T2
        phi_G = np.arctan2(C3[2] - C1[2], C3[1] - C1[1])
        np.testing.assert_allclose(
            joints_to_grasp(q_h), [d_G, phi_G, expected["G"][1], expected["G"][2]], atol=1e-14
        )


def test_alpha_is_signed_cross_product() -> None:
    """(2.44): e_x . (e_z,h2 x e_z,h6) = sin(q_h2 + q_h3 + q_h6 + q_h7) = -h_G[4]."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        q_h = _joints(*rng.uniform(-np.pi / 2, np.pi / 2, 4))
        frames = _chain(q_h)
        cross = np.cross(frames["h2"][:3, 2], frames["h6"][:3, 2])
        np.testing.assert_allclose(cross[1:], 0.0, atol=1e-15)
        h_G = feasibility(q_h, joints_to_grasp(q_h))
        np.testing.assert_allclose(-h_G[4], cross[0], atol=1e-14)


def test_fingertip_geometry_facts() -> None:
    tip = fingertip_geometry()
    C = np.array(tip.centre_m)
    T = np.array(tip.top_m)
    np.testing.assert_allclose(C[1:] * 1e3, [-46.155, 33.019], atol=1e-3)
    np.testing.assert_allclose(T[1:], [HAND.b_T2, HAND.h_T4], atol=2e-5)
    assert np.linalg.norm(T - C) == pytest.approx(HAND.r_T2, abs=1e-4)
    assert C[1] + tip.radius_m == pytest.approx(HAND.b_T1, abs=5e-5)  # innermost point
    assert C[2] == pytest.approx(HAND.h_T2, abs=3e-4)
    assert tip.bottom_m[2] == pytest.approx(HAND.h_T1, abs=1e-15)
    assert tip.angle_bottom_rad < 0.0 < tip.angle_top_rad
    arc = tip.arc_points(9)
    np.testing.assert_allclose(np.linalg.norm(arc - C, axis=1), tip.radius_m, atol=1e-15)
    np.testing.assert_allclose(arc[0], tip.bottom_m, atol=1e-15)
    assert np.linalg.norm(arc[-1] - T) < 1e-4
    # convex towards the opposing finger: the arc bulges to +y_t beyond its end chord
    assert np.max(arc[:, 1]) > max(arc[0, 1], arc[-1, 1])


def test_fingertip_geometry_placed_by_chain() -> None:
    """Tip frame t = thesis frame (h2 | h6) turned by pi about z; both fingers identical."""
    tip = fingertip_geometry()
    q_h = _joints(0.2, -0.1, -0.05, 0.3)
    frames = _chain(q_h)
    pts = finger_points(q_h)
    flip = _homog(_rz(np.pi), np.zeros(3))
    for frame, c_key, t_key in (("h2", "C1", "T1"), ("h6", "C3", "T3")):
        H_h_t = frames[frame] @ flip
        np.testing.assert_allclose(_point(H_h_t, np.array(tip.centre_m)), pts[c_key], atol=1e-15)
        np.testing.assert_allclose(_point(H_h_t, np.array(tip.top_m)), pts[t_key], atol=1e-15)
    # at zero joint angles frame t1 is parallel to h and y_t1 points at finger 3
    H0 = _chain(_joints(0.0, 0.0, 0.0, 0.0))
    np.testing.assert_allclose((H0["h2"] @ flip)[:3, :3], np.eye(3), atol=1e-15)
    np.testing.assert_allclose((H0["h6"] @ flip)[:3, 1], [0.0, -1.0, 0.0], atol=1e-15)


# --------------------------------------------------------------------------------------
# Feasible region (2.46)
# --------------------------------------------------------------------------------------
# (constraint index, base grasp state, axis of q_G moved, direction): along each line the
# named constraint is the first and only one to become active.
_BOUNDARY_CASES = [
    (0, [0.0, -10 * DEG, -0.03, 0.16], 0, +1.0),  # D1: opening, C1 out of reach
    (1, [0.0, 10 * DEG, 0.03, 0.16], 0, +1.0),  # D3 (mirror of the above)
    (2, [0.0, -10 * DEG, 0.006, 0.16], 3, +1.0),  # z_G above T1
    (3, [0.0, 10 * DEG, -0.006, 0.16], 3, +1.0),  # z_G above T3
    (4, [0.0, -10 * DEG, -0.03, 0.16], 3, -1.0),  # alpha < 0
]


@pytest.mark.parametrize(("index", "base", "axis", "sign"), _BOUNDARY_CASES)
def test_boundary_of_feasible_region(index: int, base: list[float], axis: int, sign: float) -> None:
    base_G = np.array(base)

    def at(s: float) -> np.ndarray:
        q_G = base_G.copy()
        q_G[axis] += sign * s
        return q_G

    assert np.max(feasibility_of_grasp(at(0.0))) < 0.0
    lo, hi = 0.0, 0.05
    assert feasibility_of_grasp(at(hi))[index] > 0.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if feasibility_of_grasp(at(mid))[index] > 0.0:
            hi = mid
        else:
            lo = mid
    eps = 1e-7
    inside = at(lo - eps)
    outside = at(hi + eps)
    h_in = feasibility_of_grasp(inside)
    h_out = feasibility_of_grasp(outside)
    assert np.max(h_in) <= 0.0
    assert h_out[index] > 0.0
    others = [k for k in range(5) if k != index]
    # only this constraint is violated, the others by a clear margin (entry scales:
    # discriminants ~1e-4 m^4, heights ~1e-2 m, sin(alpha) ~1)
    scale = np.array([1e-4, 1e-4, 1e-2, 1e-2, 1.0])
    assert np.all(h_out[others] / scale[others] < -1e-3), h_out
    # consistency with the numpy IK and the two-argument h_G
    q_h_in = grasp_to_joints(inside)
    assert np.max(feasibility(q_h_in, inside)) <= 0.0
    if index in (0, 1):
        with pytest.raises(InfeasibleGraspError):
            grasp_to_joints(outside)
    else:
        assert np.max(feasibility(grasp_to_joints(outside), outside)) > 0.0


def test_entries_of_feasibility() -> None:
    """Each entry of h_G has the meaning documented in feasibility()."""
    q_G = np.array([0.02, 3 * DEG, 0.005, 0.165])
    q_h = grasp_to_joints(q_G)
    h_G = feasibility(q_h, q_G)
    pts = finger_points(q_h)
    np.testing.assert_allclose(h_G[2], q_G[3] - pts["T1"][2], atol=1e-15)
    np.testing.assert_allclose(h_G[3], q_G[3] - pts["T3"][2], atol=1e-15)
    np.testing.assert_allclose(h_G[4], -np.sin(q_h[1] + q_h[2] + q_h[5] + q_h[6]), atol=1e-15)
    # discriminants: zero exactly when C is at the reach limits |h2 +- s_C| of the finger
    reach_max = HAND.h2 + HAND.s_C
    far_G = np.array([2 * (HAND.b1 + reach_max * np.sin(0.4)) - 2 * HAND.r_T2, 0.0, 0.0, 0.0])
    far_G[3] = HAND.h1 + reach_max * np.cos(0.4)
    np.testing.assert_allclose(feasibility_of_grasp(far_G)[:2], 0.0, atol=1e-15)
    # the 90 deg bound of alpha is not part of (2.46): alpha = 120 deg passes entry 4
    q_wide = _joints(0.0, 60 * DEG, 0.0, 60 * DEG)
    assert feasibility(q_wide, joints_to_grasp(q_wide))[4] < 0.0


def test_alpha_range_on_feasible_box() -> None:
    """On the feasible part of the box alpha stays in [0, 90 deg] (the unenforced bound)."""
    alphas = []
    for q_G in _box_grid(7):
        if np.max(feasibility_of_grasp(q_G)) <= 0.0:
            q_h = grasp_to_joints(q_G)
            alphas.append(q_h[1] + q_h[2] + q_h[5] + q_h[6])
    assert 0.0 <= min(alphas) and max(alphas) < 90 * DEG


# --------------------------------------------------------------------------------------
# Symmetry, initial state, errors
# --------------------------------------------------------------------------------------
def test_mirrored_fingers_give_centred_level_grasp() -> None:
    for q_prox, q_dist in itertools.product(np.linspace(-1.2, 1.2, 9), np.linspace(-1, 1, 9)):
        q_h = _joints(q_prox, q_dist, q_prox, q_dist)
        if finger_points(q_h)["C1"][1] >= 0.0:
            continue  # fingers crossed over: phi_G = pi, not a grasp
        q_G = joints_to_grasp(q_h)
        assert q_G[1] == pytest.approx(0.0, abs=1e-15)
        assert q_G[2] == pytest.approx(0.0, abs=1e-15)


def test_mirrored_grasp_swaps_fingers() -> None:
    q_G = np.array([0.03, 7 * DEG, 0.012, 0.163])
    q_h = grasp_to_joints(q_G)
    q_h_mirror = grasp_to_joints(q_G * np.array([1.0, -1.0, -1.0, 1.0]))
    np.testing.assert_allclose(q_h_mirror[[1, 2, 5, 6]], q_h[[5, 6, 1, 2]], atol=1e-12)
    assert not np.allclose(q_h[[1, 2]], q_h[[5, 6]])


def test_initial_configuration() -> None:
    """q_h0 = [90, -10, 0, 90, 60, -10, 0] deg: opening d_G = 76.42 mm, level, centred,
    G at z = 151.19 mm; its distal links diverge (alpha = -20 deg), so q_h0 itself lies
    outside the grasp region (2.45) - it is only the open start of the finger motion."""
    q_h0 = np.array(HAND.q_h0)
    q_G0 = joints_to_grasp(q_h0)
    np.testing.assert_allclose(q_G0 * [1e3, 1, 1e3, 1e3], [76.416, 0.0, 0.0, 151.189], atol=1e-3)
    assert Q_G_MIN[0] < q_G0[0] < Q_G_MAX[0]
    np.testing.assert_allclose(grasp_to_joints(q_G0), q_h0, atol=1e-12)
    h_G = feasibility(q_h0, q_G0)
    assert np.all(h_G[:4] < 0.0)
    assert h_G[4] == pytest.approx(np.sin(20 * DEG), abs=1e-15)


def test_errors() -> None:
    assert issubclass(InfeasibleGraspError, HandError)
    with pytest.raises(InfeasibleGraspError, match="discriminant"):
        grasp_to_joints([0.3, 0.0, 0.0, 0.16])
    with pytest.raises(InfeasibleGraspError):
        grasp_to_joints([0.0, 0.0, 0.0, 0.30])  # above the reach of the fingers
    with pytest.raises(HandError):
        grasp_to_joints([0.0, 0.0, 0.16])
    with pytest.raises(HandError):
        joints_to_grasp(np.zeros(6))
    with pytest.raises(HandError):
        feasibility(np.zeros(7), [np.nan, 0.0, 0.0, 0.16])


# --------------------------------------------------------------------------------------
# CasADi versions
# --------------------------------------------------------------------------------------
def test_casadi_matches_numpy() -> None:
    q_h_sym = ca.SX.sym("q_h", 7)
    q_G_sym = ca.SX.sym("q_G", 4)
    fk = ca.Function("fk", [q_h_sym], [hand.joints_to_grasp_casadi(q_h_sym)])
    ik = ca.Function("ik", [q_G_sym], [hand.grasp_to_joints_casadi(q_G_sym)])
    h2 = ca.Function("h", [q_h_sym, q_G_sym], [hand.feasibility_casadi(q_h_sym, q_G_sym)])
    hg = ca.Function("hg", [q_G_sym], [hand.feasibility_of_grasp_casadi(q_G_sym)])
    jac = ca.Function("jac_hg", [q_G_sym], [ca.jacobian(hg(q_G_sym), q_G_sym)])
    for q_G in _box_grid(4):
        if np.max(feasibility_of_grasp(q_G)[:2]) > 0.0:
            np.testing.assert_allclose(
                np.array(hg(q_G)).ravel(), feasibility_of_grasp(q_G), rtol=0, atol=1e-12
            )
            continue
        q_h = grasp_to_joints(q_G)
        np.testing.assert_allclose(np.array(ik(q_G)).ravel(), q_h, rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.array(fk(q_h)).ravel(), joints_to_grasp(q_h), atol=1e-12)
        np.testing.assert_allclose(
            np.array(h2(q_h, q_G)).ravel(), feasibility(q_h, q_G), rtol=0, atol=1e-12
        )
        np.testing.assert_allclose(
            np.array(hg(q_G)).ravel(), feasibility_of_grasp(q_G), rtol=0, atol=1e-12
        )
        assert np.all(np.isfinite(np.array(jac(q_G))))


def test_casadi_accepts_mx() -> None:
    q_h_mx = ca.MX.sym("q_h", 7)
    fk = ca.Function("fk", [q_h_mx], [hand.joints_to_grasp_casadi(q_h_mx)])
    q_h0 = np.array(HAND.q_h0)
    np.testing.assert_allclose(np.array(fk(q_h0)).ravel(), joints_to_grasp(q_h0), atol=1e-12)
