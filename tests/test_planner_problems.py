"""The trajectory problems (4.19), (4.30), (4.44), (4.46) on fixed poses, the spline
junctions and the verifier. One planner (solvers built once) for the whole module."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from models.camera import project
from models.grasp_object import GRASP_POINT_OBJECT, transform_object_to_base
from models.hand import finger_points, joints_to_grasp
from models.params import CAMERA, LIMITS, SCENARIO
from services.planner.config import PlannerConfig
from services.planner.planner import PROBLEMS, OfflinePlanner, PlanOutcome
from services.planner.solver import NlpProblem
from services.planner.verify import verify_plan

SEEDS = (0, 1, 2)
TOL = 1e-6


@pytest.fixture
def planner(offline_planner: OfflinePlanner) -> OfflinePlanner:
    """The session's default planner (``PlannerConfig()``, tests/conftest.py)."""
    assert offline_planner.config == PlannerConfig()
    return offline_planner


@pytest.fixture(scope="module")
def outcomes(planned) -> dict[int, PlanOutcome]:
    """The default plans of the poses ``SEEDS`` (copies of the session's)."""
    return {s: planned(s) for s in SEEDS}


def _g_block(nlp: NlpProblem, name: str) -> tuple[int, int]:
    for n, a, b in nlp.g_names:
        if n == name:
            return a, b
    raise KeyError(name)


@pytest.mark.parametrize("seed", SEEDS)
def test_every_problem_solved_and_verified(outcomes, seed: int) -> None:
    out = outcomes[seed]
    assert out.success, (out.failed_problem, out.reason)
    for p in PROBLEMS:
        assert out.records[p].success, (p, out.records[p].status)
    assert out.verification is not None and out.verification.ok


def test_builders_are_pure(planner: OfflinePlanner) -> None:
    """An NLP is data: sizes and constraint blocks, no solver involved."""
    nlp = planner.approach.nlp
    N = planner.config.n_approach
    assert nlp.n_w == 21 * (N + 1) + 1
    names = [n for n, _, _ in nlp.g_names]
    assert names == ["collocation", "image", "image_step", "camera_depth", "funnel",
                     "funnel_midpoints", "torque"]
    assert planner.swing.nlp.layout["X"].shape == (14, planner.config.n_grasp + 1)


@pytest.mark.parametrize("seed", SEEDS)
def test_fingers(planner: OfflinePlanner, outcomes, seed: int) -> None:
    """(4.19): rest to rest from q_h,0 to q_h,T2*, y_G near-linear, bounds kept."""
    nd = outcomes[seed].nodes["fingers"]
    q, qd, u = nd["q"], nd["qd"], nd["u"]
    assert np.allclose(q[:, 0], planner.q_h0) and np.allclose(qd[:, [0, -1]], 0.0)
    assert joints_to_grasp(q[:, -1])[0] == pytest.approx(0.0, abs=1e-6)  # closed (4.17e)
    y = np.array([joints_to_grasp(q[:, k])[2] for k in range(q.shape[1])])
    lin = y[0] + np.linspace(0, 1, len(y)) * (y[-1] - y[0])
    assert np.max(np.abs(y - lin)) <= planner.config.finger_y_tol + TOL
    assert np.all(np.abs(qd) <= np.asarray(LIMITS.qd_h_max)[:, None] + TOL)
    assert np.all(np.abs(u) <= np.asarray(LIMITS.qdd_h_max)[:, None] + TOL)


@pytest.mark.parametrize("seed", SEEDS)
def test_swing(planner: OfflinePlanner, outcomes, seed: int) -> None:
    """(4.30): G on g within 0.5 mm at every node, lift-off at the end, torque bound."""
    out = outcomes[seed]
    nd, fingers = out.nodes["grasp"], out.nodes["fingers"]
    q, qd, u = nd["q"], nd["qd"], nd["u"]
    for k in range(q.shape[1]):
        H = planner.robot.fk(q[:, k], "hand")
        G = H[:3, 3] + H[:3, :3] @ finger_points(fingers["q"][:, k])["G"]
        assert np.all(np.abs(G - out.grasp_point) <= 0.0005 + TOL)
    v = planner.robot.jacobian(q[:, -1], "hand")[:3] @ qd[:, -1]
    assert v[2] >= -TOL  # (4.29)
    assert np.linalg.norm(qd[:, 0]) > 1e-3  # dynamic: the arm does not stop at the object
    c = np.asarray(LIMITS.coriolis_max)
    tau_max = np.asarray(LIMITS.tau_max)
    for k in range(q.shape[1]):
        tau = np.asarray(planner.models.torque.static(q[:, k], u[:, k])).ravel()
        assert np.all(np.abs(tau) <= tau_max - c + TOL)  # (4.33)


@pytest.mark.parametrize("seed", SEEDS)
def test_approach(planner: OfflinePlanner, outcomes, seed: int) -> None:
    """(4.44): from rest at q0, T1 in [4, 7] s, object in the image, pixel step, funnel."""
    out = outcomes[seed]
    nd = out.nodes["approach"]
    q, qd = nd["q"], nd["qd"]
    T1 = out.durations[0]
    assert LIMITS.t1_range[0] - TOL <= T1 <= LIMITS.t1_range[1] + TOL
    assert np.allclose(q[:, 0], SCENARIO.q0_a) and np.allclose(qd[:, 0], 0.0)
    assert np.allclose(q[:, -1], out.nodes["grasp"]["q"][:, 0])
    d_o = out.object_pose[:3, 3]
    px = []
    for k in range(q.shape[1]):
        H = planner.robot.fk(q[:, k], "camera")
        p = H[:3, :3].T @ (d_o - H[:3, 3])
        assert p[2] > 0
        px.append(project(p, CAMERA))
    px = np.array(px)
    assert np.all(px >= -1e-3) and np.all(px <= 1024 + 1e-3)  # (4.36)
    assert np.all(np.abs(np.diff(px, axis=0)) <= 50 + 1e-3)  # (4.37)
    assert out.verification.margins["funnel"] >= -0.001  # (4.43), also between nodes


@pytest.mark.parametrize("seed", SEEDS)
def test_retreat(planner: OfflinePlanner, outcomes, seed: int) -> None:
    """(4.46): T3 in [4, 7] s, the hand never moves down (4.45), ends at rest at q_T."""
    out = outcomes[seed]
    nd = out.nodes["retreat"]
    q, qd = nd["q"], nd["qd"]
    assert LIMITS.t3_range[0] - TOL <= out.durations[2] <= LIMITS.t3_range[1] + TOL
    assert np.allclose(q[:, -1], SCENARIO.q_goal) and np.allclose(qd[:, -1], 0.0)
    for k in range(q.shape[1]):
        assert (planner.robot.jacobian(q[:, k], "hand")[:3] @ qd[:, k])[2] >= -TOL


@pytest.mark.parametrize("seed", SEEDS)
def test_segment_junctions_are_continuous(outcomes, seed: int) -> None:
    """Position, velocity and acceleration agree where the segments meet (4.63a)."""
    sp = outcomes[seed].splines
    for a, b in (("approach", "grasp"), ("grasp", "retreat")):
        end, start = sp[a].evaluate(1.0), sp[b].evaluate(0.0)
        assert np.allclose(end, start, atol=1e-8), (a, b)
    m = outcomes[seed].verification.margins
    assert m["continuity_q"] >= -1e-9 and m["continuity_qd"] >= -1e-6
    assert m["continuity_qdd"] >= -1e-6


def test_spline_passes_through_every_node(outcomes) -> None:
    out = outcomes[SEEDS[0]]
    for name, nd in out.nodes.items():
        n = nd["q"].shape[1]
        vals = out.splines[name].evaluate(np.linspace(0, 1, n))
        assert np.allclose(vals[:, :7], nd["q"].T, atol=1e-9)
        assert np.allclose(vals[:, 7:14], nd["qd"].T, atol=1e-9)


def test_verifier_catches_a_broken_torque_limit(planner: OfflinePlanner, outcomes) -> None:
    """The same plan against torque limits cut to 20 %: the RNEA check must fail."""
    out = outcomes[SEEDS[0]]
    broken = dataclasses.replace(LIMITS, tau_max=tuple(0.2 * t for t in LIMITS.tau_max))
    rep = verify_plan(planner, out, limits=broken)
    assert not rep.ok and "torque" in rep.violations
    assert rep.margins["torque"] < 0
    assert verify_plan(planner, out).ok


def test_unreachable_pose_is_a_typed_failure(planner: OfflinePlanner) -> None:
    """An object 1.6 m away: no exception, a failure that names the problem and why."""
    H = transform_object_to_base([1.6, 0.0, 0.2], 0.0, 0.0, 0.0)
    out = planner.plan(H)
    assert not out.success
    assert out.failed_problem in ("4.30", "4.44")
    assert out.reason


def test_object_out_of_view_is_a_typed_failure(planner: OfflinePlanner) -> None:
    """Object behind the robot: (4.44) fails at k = 0 before any solver runs."""
    out = planner.plan(transform_object_to_base([-0.6, 0.0, 0.2], 0.0, 0.0, 0.0))
    assert not out.success and out.failed_problem == "4.44" and "image" in out.reason


def test_grasp_point_is_the_object_one(outcomes) -> None:
    out = outcomes[SEEDS[0]]
    H = out.object_pose
    assert np.allclose(out.grasp_point, H[:3, 3] + H[:3, :3] @ GRASP_POINT_OBJECT)
