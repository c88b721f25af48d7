"""The simulation node with a mocked controller peer: over real Zenoh on loopback
(``stack``) and on the in-memory bus (``memory_stack``: synchronous delivery, the same
wire format, so malformed input is counted the same way)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from common.bus import Bus, BusConfig, MemoryBus, MemoryNetwork
from models.params import SCENARIO, TIME_STEP
from models.robot import Robot
from schemas import topics
from schemas.robot import JointTorqueCommand
from schemas.system import EpisodeResetRequest
from services.sim.core import SimConfig, SimCore
from services.sim.node import NodeConfig, SimNode
from tests.waiting import LOADED_S, wait_until


class MockController:
    """Answers every joint state with the model's gravity torque for that step."""

    def __init__(self, bus: Bus) -> None:
        self.robot = Robot()
        self.pub = bus.publisher(topics.TORQUE)
        self.enabled = threading.Event()
        self.enabled.set()
        self.states = 0
        self.images = []
        self.statuses = []
        bus.subscribe(topics.JOINT_STATE, self._on_state)
        bus.subscribe(topics.IMAGE, lambda env, img: self.images.append((env, img)))
        bus.subscribe(topics.STATUS, lambda env, st: self.statuses.append(st))

    def _on_state(self, env, msg) -> None:
        self.states += 1
        if not self.enabled.is_set():
            return
        step = int(round(env.stamp / TIME_STEP))
        tau = self.robot.gravity(np.asarray(msg.q))
        self.pub.put(JointTorqueCommand(tau=tau, step=step), stamp=env.stamp)


@pytest.fixture
def stack(free_port: int, namespace: str):
    sim_bus = Bus(BusConfig.loopback(namespace, "sim", listen_port=free_port))
    ctl_bus = Bus(BusConfig.loopback(namespace, "controller", connect_ports=(free_port,)))
    core = SimCore(SimConfig(camera_scale=0.25))
    node = SimNode(sim_bus, core, NodeConfig(lockstep_deadline=0.02, camera_rate=20.0))
    ctl = MockController(ctl_bus)
    assert node._pub_state.wait_for_subscribers(LOADED_S)
    assert ctl.pub.wait_for_subscribers(LOADED_S)
    assert node._pub_image.wait_for_subscribers(LOADED_S)
    assert node.heartbeat._pub.wait_for_subscribers(LOADED_S)
    yield node, core, ctl, ctl_bus, sim_bus
    node.close()
    ctl_bus.close()
    sim_bus.close()
    core.close()


@pytest.fixture
def memory_stack():
    net = MemoryNetwork()
    sim_bus, ctl_bus = net.bus("sim"), net.bus("controller")
    core = SimCore(SimConfig(camera_scale=0.25))
    node = SimNode(sim_bus, core, NodeConfig(lockstep_deadline=0.02, camera_rate=20.0))
    ctl = MockController(ctl_bus)
    yield node, core, ctl, ctl_bus, sim_bus
    node.close()
    core.close()


def _run(node: SimNode, steps: int) -> None:
    node.run(max_steps=steps)


def test_lockstep_with_mock_controller(stack) -> None:
    """Every step waits for its torque: no misses, the arm holds still, images arrive."""
    node, core, ctl, _, _ = stack
    q0 = core.arm_state().q.copy()
    # a generous deadline: lockstep waits for every torque, however loaded the machine
    node.config.lockstep_deadline = 0.25
    _run(node, 600)
    assert node.counters["deadline_misses"] == 0
    assert core.counters["torque_accepted"] == 600
    assert np.abs(core.arm_state().q - q0).max() < 1e-3
    # the run is over, no frame comes after the last one: exact once all have arrived
    wait_until(lambda: len(ctl.images) >= 600 // 50, 10.0, "the run's 12 camera frames",
               observe=lambda: len(ctl.images))
    assert len(ctl.images) == 600 // 50
    env, img = ctl.images[1]
    assert img.pixels.shape == (256, 256, 3)
    assert env.stamp == pytest.approx(0.05)
    assert img.header.exposure_stamp == pytest.approx(0.05)


def test_watchdog_through_the_node(stack) -> None:
    """The controller goes silent: misses are counted, the sim holds and says so."""
    node, core, ctl, _, _ = stack
    _run(node, 50)
    ctl.enabled.clear()
    node.config.lockstep_deadline = 0.002
    node.heartbeat.period = 0.0
    _run(node, 100)
    assert node.counters["deadline_misses"] >= 90
    assert core.holding
    wait_until(lambda: any(s.state == "degraded" and "holding" in s.message
                           for s in list(ctl.statuses)), 10.0, "a 'degraded: holding' status",
               observe=lambda: [(s.state, s.message) for s in ctl.statuses[-3:]])
    ctl.enabled.set()
    node.config.lockstep_deadline = 0.05
    _run(node, 20)
    assert not core.holding


def test_episode_reset_by_query(stack) -> None:
    node, core, _, ctl_bus, _ = stack
    worker = threading.Thread(target=_run, args=(node, 3000))
    worker.start()
    try:
        wait_until(lambda: core.time > 0.0, 10.0, "the sim stepping",
                   observe=lambda: core.time)
        _, reply = ctl_bus.query(topics.RESET, EpisodeResetRequest(start_state="b", seed=4))
        assert reply.ok
        _, bad = ctl_bus.query(topics.RESET, EpisodeResetRequest(q0=[4.0] * 7))
        assert not bad.ok and "limits" in bad.message
    finally:
        node.stop()
        worker.join(10)
    assert core.counters["resets"] == 2  # construction + the query
    assert np.abs(core.arm_state().q - SCENARIO.q0_b).max() < 1e-2


def test_malformed_commands_are_counted_not_fatal(memory_stack) -> None:
    """Garbage bytes and out-of-limit torques on the command keys: counted, sim goes on."""
    node, core, ctl, ctl_bus, sim_bus = memory_stack
    ctl.enabled.clear()
    ctl_bus.put_raw(topics.TORQUE.key, b"\x00garbage")
    ctl.pub.put(JointTorqueCommand(tau=[1000.0] * 7, step=0), stamp=0.0)
    node.config.lockstep_deadline = 0.002
    _run(node, 5)
    counters = sim_bus.counters()[sim_bus.key(topics.TORQUE.key)]
    assert counters.decode_errors == 1 and counters.decode_errors_by_reason == {"truncated": 1}
    assert node.status().counters["torque_decode_errors_truncated"] == 1
    assert core.counters["torque_rejected"] == 1
    ctl.enabled.set()
    node.config.lockstep_deadline = 0.05
    _run(node, 20)
    assert core.counters["torque_accepted"] >= 19


def test_realtime_mode_is_paced_to_the_wall_clock(stack) -> None:
    """realtime: 300 steps take ~0.3 s of wall time and use the newest commands."""
    node, core, ctl, _, _ = stack
    node.config.mode = "realtime"
    node.config.camera_rate = 0.0
    node._cam_every = 0
    accepted0 = core.counters["torque_accepted"]
    ticks0 = sum(node.lateness.counters().values())
    t0 = time.monotonic()
    _run(node, 300)
    wall = time.monotonic() - t0
    # every paced tick lands in the lateness histogram (the heartbeat carries it)
    assert sum(node.lateness.counters().values()) - ticks0 == 300
    assert "lateness_le_1000_us" in node.status().counters
    # the same 300 physics steps unpaced: on a machine where a step costs more than its
    # 1 ms (measured 1.1-1.6 ms on a slow day), realtime runs as fast as it can and the
    # bound follows the machine; on a quick one it stays 1 s (slack for a loaded CI)
    t1 = time.monotonic()
    for _ in range(300):
        core.step()
    unpaced = time.monotonic() - t1
    assert wall > 0.28  # never faster than the wall clock
    assert wall < max(1.0, 4.0 * unpaced), (wall, unpaced)  # no pacing beyond the clock
    # fresh commands are used: the mock controller answers each state, but on a loaded
    # machine (2 cores, other processes) it misses most of the 1 ms slots (18 of 300 in
    # one loaded run, 6 in a full suite on 2026-12-22), so the floor is "some": a
    # realtime loop that ignored the commands takes none (counted within this test: the
    # counters are the episode's since issue 18)
    assert core.counters["torque_accepted"] - accepted0 >= 1


def test_rerun_recording_of_the_sim_verifies(tmp_path) -> None:
    """The sim's Rerun file (URDF, joint transforms, images, truth) passes `rerun rrd verify`."""
    from common.recording import Recorder, verify_recording

    core = SimCore(SimConfig(camera_scale=0.25))
    rec = Recorder("sim", tmp_path, "test-recording")
    with MemoryBus(BusConfig(run_id="memory", source="sim")) as bus:
        node = SimNode(bus, core, NodeConfig(lockstep_deadline=0.001, camera_rate=20.0), rec)
        node.run(max_steps=120)
        node.close()
    rec.close()
    core.close()
    path = tmp_path / "sim.rrd"
    assert path.stat().st_size > 10_000
    assert verify_recording(path)


def test_drop_fault_over_the_bus(memory_stack) -> None:
    """drop:0.5@0-1 with the mock controller: every second frame is not published, and
    the heartbeat counts them."""
    from common.faults import parse_fault

    node, core, ctl, _, _ = memory_stack
    node.faults = [parse_fault("drop:0.5@0-1")]
    _run(node, 300)  # frames at 0, 0.05, ..., 0.25 s
    assert [round(env.stamp, 3) for env, _ in ctl.images] == [0.0, 0.1, 0.2]
    assert node.counters["frames_dropped_fault"] == 3
    beats = [s for s in ctl.statuses if s.service == "sim"]
    assert beats[-1].counters["frames_dropped_fault"] == 3
    assert beats[-1].counters["torque_received"] > 0


def test_fresh_torque_ticks_are_counted_and_a_miss_is_not_one(memory_stack) -> None:
    """Issue 15's accounting: a step driven by the torque for it is a fresh tick; a
    lockstep step past its deadline without one is not (synchronous in-memory bus)."""
    node, core, ctl, _, _ = memory_stack
    steps0, fresh0 = core.counters["steps"], node.counters["ticks_fresh_torque"]
    _run(node, 20)
    assert node.counters["ticks_fresh_torque"] - fresh0 == 20
    ctl.enabled.clear()
    node.config.lockstep_deadline = 0.001
    _run(node, 10)
    assert node.counters["ticks_fresh_torque"] - fresh0 == 20
    assert core.counters["steps"] - steps0 == 30
    assert node.counters["deadline_misses"] == 10
    assert node.counters["max_lateness_us"] == 0  # lockstep: no wall-clock lateness
    assert node.status().counters["ticks_fresh_torque"] == node.counters["ticks_fresh_torque"]


def test_realtime_lateness_follows_a_slow_controller(memory_stack) -> None:
    """realtime: a joint-state link that takes 4 ms per message puts the loop behind
    the clock: overruns and the worst lateness are counted."""
    node, core, ctl, _, _ = memory_stack
    node.config.mode = "realtime"
    node.config.camera_rate = 0.0
    node._cam_every = 0
    _run(node, 20)
    assert node.counters["max_lateness_us"] < 200_000
    node._pub_state, real = _Delayed(node._pub_state, 0.004), node._pub_state
    overruns0 = node.counters["realtime_overruns"]
    _run(node, 50)
    node._pub_state = real
    assert node.counters["realtime_overruns"] - overruns0 >= 40
    assert node.counters["max_lateness_us"] >= 50 * 3000  # ~3-4 ms behind per step


class _Delayed:
    """A publisher that takes ``delay`` [s] per message (a slow link in the loop)."""

    def __init__(self, pub, delay: float) -> None:
        self._pub, self._delay = pub, delay

    def put(self, msg, *, stamp: float, valid: bool = True) -> int:
        time.sleep(self._delay)
        return self._pub.put(msg, stamp=stamp, valid=valid)


def test_the_deterministic_lockstep_never_drops_a_state_clock_or_truth() -> None:
    """Under congestion the sim's 1 kHz topics drop (a robot's newest state counts); in
    the deterministic lockstep every message must arrive, so they block instead."""
    from schemas.topics import Congestion

    core = SimCore(SimConfig(camera_scale=0.25))
    try:
        for sync, want in ((True, Congestion.BLOCK), (False, Congestion.DROP)):
            node = SimNode(MemoryNetwork().bus("sim"), core, NodeConfig(sync=sync))
            try:
                for pub in (node._pub_state, node._pub_clock, node._pub_truth):
                    assert pub.topic.congestion is want, (sync, pub.topic.key)
                    assert pub.topic.key in (topics.JOINT_STATE.key, topics.CLOCK.key,
                                             topics.TRUTH.key)
            finally:
                node.close()
    finally:
        core.close()
