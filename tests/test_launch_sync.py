"""The launcher's side of the deterministic lockstep (issue 19): the result's ``sync``
block and the summary's first line, the evaluation logs on a sim-time grid, and the
run's message recording."""

from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.determinism import comparable, differences  # noqa: E402
from common.faults import parse_fault  # noqa: E402
from launcher.evaluation import SYNC_LOSSES, sync_block  # noqa: E402
from launcher.message_log import MAGIC_LINE, MessageRecorder, read_messages  # noqa: E402
from launcher.observer import LOG_PERIOD, on_new_log_tick  # noqa: E402
from launcher.processes import PLAN_LEAD_S, SYNC_PLAN_LEAD_S, plan_lead, sync_on  # noqa: E402
from launcher.summary import summary  # noqa: E402
from schemas.image import CameraImage  # noqa: E402
from schemas.robot import JointState  # noqa: E402
from schemas.wire import encode  # noqa: E402
from tests.test_launch_summary import recorded  # noqa: E402


def _counters(**losses: int) -> dict[str, dict]:
    out: dict[str, dict] = {}
    for service, name in SYNC_LOSSES:
        out.setdefault(service, {})[name] = losses.get(f"{service}.{name}", 0)
    return out


def test_sync_block_is_deterministic_only_without_any_loss() -> None:
    assert sync_block(True, _counters()) == {"enabled": True, "deterministic": True,
                                             "losses": {}}
    lost = sync_block(True, _counters(**{"estimator.sync_timeouts": 2}))
    assert lost["deterministic"] is False
    assert lost["losses"] == {"estimator.sync_timeouts": 2}
    missing = _counters()
    del missing["controller"]
    assert sync_block(True, missing)["deterministic"] is None  # cannot be told
    assert sync_block(False, _counters())["deterministic"] is False


def test_a_run_that_lost_its_determinism_says_so_first() -> None:
    r = recorded(sync=sync_block(True, _counters(**{"planner.sync_timeouts": 1})),
                 deadline_misses=0, unsafe_events=None)
    lines = summary(r, Path("r.json")).splitlines()
    assert lines[0].startswith("grasp SUCCEEDED (with NOT deterministic: 1 "
                               "planner.sync_timeouts")
    assert "(deterministic sync)" in lines[2]
    ok = recorded(sync=sync_block(True, _counters()), deadline_misses=0, unsafe_events=None)
    assert "deterministic" not in summary(ok, Path("r.json")).splitlines()[0]


def test_sync_is_on_in_lockstep_only_and_auto_not_with_a_restart() -> None:
    assert sync_on(SimpleNamespace(mode="lockstep", sync="auto"))
    assert not sync_on(SimpleNamespace(mode="lockstep", sync="off"))
    assert not sync_on(SimpleNamespace(mode="realtime", sync="on"))
    kill = [parse_fault("kill:vision@4")]
    assert not sync_on(SimpleNamespace(mode="lockstep", sync="auto", inject=kill))
    assert sync_on(SimpleNamespace(mode="lockstep", sync="on", inject=kill))
    drop = [parse_fault("drop:0.5@3-6")]
    assert sync_on(SimpleNamespace(mode="lockstep", sync="auto", inject=drop))


def test_the_plan_lead_is_short_only_where_the_sim_waits_for_the_solve() -> None:
    """The deterministic lockstep's sim waits while the plan is solved: its default lead
    need only cover the hand-off; where the sim runs on (realtime, lockstep without sync)
    the lead is the solve's room; a given lead is kept."""
    assert SYNC_PLAN_LEAD_S < PLAN_LEAD_S
    lockstep = SimpleNamespace(mode="lockstep", sync="auto", plan_lead=None)
    assert plan_lead(lockstep) == SYNC_PLAN_LEAD_S
    kill = [parse_fault("kill:vision@4")]
    for args in (SimpleNamespace(mode="realtime", sync="auto", plan_lead=None),
                 SimpleNamespace(mode="lockstep", sync="off", plan_lead=None),
                 SimpleNamespace(mode="lockstep", sync="auto", plan_lead=None, inject=kill)):
        assert plan_lead(args) == PLAN_LEAD_S
    assert plan_lead(SimpleNamespace(mode="lockstep", sync="auto", plan_lead=2.0)) == 2.0


def test_the_evaluation_logs_keep_a_sim_time_grid() -> None:
    """Wherever a run's first message falls, the logged samples are the same."""
    def logged(first_step: int) -> list[float]:
        log: list[tuple[float]] = []
        for k in range(first_step, 300):
            t = k * 1e-3
            if on_new_log_tick(log, t):
                log.append((t,))
        return [round(e[0], 6) for e in log]
    a, b = logged(3), logged(17)
    assert a[1:] == b[1:] == [round(LOG_PERIOD * i, 6) for i in range(1, 6)]


def _state(t: float) -> JointState:
    z = [0.0] * 7
    return JointState(q=[t] * 7, qd=z, tau_measured=z, q_h=z, qd_h=z, episode=2)


class _Sample:
    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr, self.payload = key, SimpleNamespace(to_bytes=lambda: payload)


class _Session:
    def __init__(self) -> None:
        self.callback = None

    def declare_subscriber(self, key, callback):
        self.callback = callback
        return SimpleNamespace(undeclare=lambda: None)


def test_the_message_log_keeps_every_frame_in_order_and_images_without_pixels(
        tmp_path: Path) -> None:
    session = _Session()
    rec = MessageRecorder(session, "dyngrasp/run/", tmp_path / "m.dgrec")
    image = CameraImage.from_array(np.full((8, 8, 3), 7, np.uint8), encoding="bgr8",
                                   exposure_stamp=0.1, fx=5.0, fy=5.0, cx=4.0, cy=4.0,
                                   episode=2, frame_index=1, release_stamp=0.12)
    frames = [("sim/joint_state", encode(_state(0.001 * i), stamp=0.001 * i, seq=i,
                                         source="sim")) for i in range(3)]
    frames.append(("sim/image", encode(image, stamp=0.1, seq=0, source="sim")))
    for key, frame in frames:
        session.callback(_Sample("dyngrasp/run/" + key, frame))
    rec.close()
    assert (tmp_path / "m.dgrec").read_bytes().startswith(MAGIC_LINE)
    got = list(read_messages(tmp_path / "m.dgrec"))
    assert [m.key for m in got] == [k for k, _ in frames]
    assert [m.frame for m in got[:3]] == [f for _, f in frames[:3]]
    assert got[1].message.q[0] == 0.001 and got[1].envelope.stamp == 0.001
    assert got[3].pixels_left_out and got[3].message is None
    assert got[3].envelope.stamp == 0.1 and len(got[3].frame) < len(frames[3][1])
    assert rec.counters["messages"] == 4 and rec.counters["images_without_pixels"] == 1


def test_the_message_log_keeps_a_query_and_its_reply_where_they_happened(
        tmp_path: Path) -> None:
    """The bus's query tap puts the request into the log when it is sent (after the
    messages before it) and the reply when it comes, both decodable."""
    from common.bus import MemoryNetwork
    from schemas import topics
    from schemas.system import EpisodeResetReply, EpisodeResetRequest

    session = _Session()
    rec = MessageRecorder(session, "dyngrasp/run/", tmp_path / "m.dgrec")
    net = MemoryNetwork()
    server, client = net.bus("sim", "run"), net.bus("launch", "run")
    server.queryable(topics.RESET, lambda env, req: EpisodeResetReply(
        ok=True, episode=req.seed + 1))
    client.query_tap = rec.record
    before = encode(_state(0.0), stamp=0.0, seq=0, source="sim")
    session.callback(_Sample("dyngrasp/run/sim/joint_state", before))
    _, reply = client.query(topics.RESET, EpisodeResetRequest(start_state="a", seed=4),
                             stamp=0.5)
    rec.close()
    got = list(read_messages(tmp_path / "m.dgrec"))
    assert [m.key for m in got] == ["sim/joint_state", "sim/reset",
                                    "sim/reset" + topics.QUERY_REPLY_SUFFIX]
    assert got[1].message.seed == 4 and got[1].envelope.stamp == 0.5
    assert got[2].message == reply and reply.episode == 5


def test_the_determinism_comparison_leaves_out_only_wall_clock_figures() -> None:
    a = {"run_id": "x", "wall_s": 1.0, "grasp_point_error_mm": 0.5,
         "service_counters": {"sim": {"steps": 10, "render_wait_us": 5},
                              "vision": {"processing_us_p50": 4, "images": 3}}}
    b = {"run_id": "y", "wall_s": 2.0, "grasp_point_error_mm": 0.5,
         "service_counters": {"sim": {"steps": 10, "render_wait_us": 9},
                              "vision": {"processing_us_p50": 8, "images": 3}}}
    assert differences(comparable(a), comparable(b)) == []
    b["service_counters"]["sim"]["steps"] = 11
    b["grasp_point_error_mm"] = 0.5000001
    assert differences(comparable(a), comparable(b)) == [
        "/grasp_point_error_mm: 0.5 vs 0.5000001", "/service_counters/sim/steps: 10 vs 11"]
    assert differences(comparable(a), comparable(b), rtol=1e-3) == [
        "/service_counters/sim/steps: 10 vs 11"]



def test_the_ordered_observer_drops_older_episodes_and_waits_for_the_state_of_a_stamp(
) -> None:
    from launcher.observer import Observer

    obs = Observer(ordered=True)
    env = SimpleNamespace
    obs.clear_episode(3)
    obs._on_state(env(stamp=0.5, valid=True), _state(0.5).model_copy(update={"episode": 2}))
    assert obs.state is None  # of the episode before: dropped
    for k in (1, 2):
        obs._on_state(env(stamp=0.001 * k, valid=True),
                      _state(0.001 * k).model_copy(update={"episode": 3}))
    got = obs.state_at(0.001, timeout=1.0)
    assert got is not None and got.q[0] == 0.001
    assert obs.state_at(0.003, timeout=0.05) is None  # no state at or after it came
