"""The control link (issue 15, item 2; ``common.bus.control_link``): the sim and the
controller on a direct, access-controlled Unix-socket link.

Files and configs (private, only the controller's link password), the rules against the
topic registry, real Zenoh sessions (the link carries the joint state and the torque and
nothing else; a session without the link's password gets nothing through), the sim and
the controller nodes with a link (in-memory buses), and the launcher's process table.
"""

from __future__ import annotations

import argparse
import json
import os
import stat
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common.bus import (
    Bus,
    BusConfig,
    ControlLink,
    Credentials,
    MemoryNetwork,
    control_link_config,
    stack_deployment,
)
from common.bus.control_link import LINK_ACCESS_CONTROL
from common.errors import BusConfigError
from models.params import HAND, TIME_STEP
from models.robot import Robot
from schemas import topics
from schemas.robot import FingerVelocityCommand, JointState, JointTorqueCommand
from services.controller.core import ControllerCore
from services.controller.node import ControllerNode
from services.sim.core import SimConfig, SimCore
from services.sim.node import NodeConfig, SimNode
from tests.waiting import LOADED_S, wait_until


@pytest.fixture
def link(tmp_path_factory) -> ControlLink:
    # a short directory: a Unix socket's path is limited to 107 characters
    return ControlLink.generate(Path(f"/tmp/dg-link-{os.getpid()}-{time.monotonic_ns()}"))


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_the_link_files_are_private_and_hold_only_the_controller(link: ControlLink) -> None:
    assert _mode(link.directory) == 0o700
    assert _mode(link.dictionary_file) == 0o600 and _mode(link.controller_file) == 0o600
    lines = link.dictionary_file.read_text().splitlines()
    user, password = lines[0].split(":")
    assert len(lines) == 1 and user == "controller"
    assert Credentials.load(link.controller_file) == {"user": "controller",
                                                      "password": password}
    # a fresh password each time
    again = ControlLink.generate(link.directory.with_name(link.directory.name + "b"))
    assert again.dictionary_file.read_text() != link.dictionary_file.read_text()


def test_the_link_password_is_not_the_stack_password() -> None:
    dep = stack_deployment(f"link-pw-{os.getpid()}")
    link = ControlLink.of_deployment(dep.credentials)
    assert link.directory.parent == dep.credentials.directory
    assert ControlLink.of_deployment(dep.credentials) == link  # generated once per run
    stack_pw = Credentials.load(dep.credentials.auth_file("controller"))["password"]
    link_pw = Credentials.load(link.controller_file)["password"]
    assert link_pw != stack_pw
    assert link_pw not in dep.credentials.dictionary_file.read_text()


def test_the_two_ends_configs(link: ControlLink) -> None:
    sim = link.bus_config("run", "sim")
    assert sim.listen == (link.endpoint,) and sim.connect == ()
    assert (sim.mode, sim.gossip, sim.multicast_scouting) == ("peer", False, False)
    assert sim.access_control_file == str(LINK_ACCESS_CONTROL)
    assert sim.dictionary_file == str(link.dictionary_file) and sim.user is None
    ctl = link.bus_config("run", "controller")
    assert ctl.connect == (link.endpoint,) and ctl.listen == ()
    assert (ctl.mode, ctl.gossip, ctl.user) == ("peer", False, "controller")
    assert ctl.dictionary_file is None and ctl.access_control_file is None
    with pytest.raises(BusConfigError, match="joins"):
        link.bus_config("run", "vision")
    args = argparse.Namespace(run_id="run", control_link=None)
    assert control_link_config(args, "sim") is None
    args.control_link = str(link.directory)
    assert control_link_config(args, "controller") == ctl
    args.control_link = str(link.directory / "missing")
    with pytest.raises(BusConfigError, match="not a directory"):
        control_link_config(args, "sim")
    long = ControlLink(Path("/tmp/" + "x" * 120))
    with pytest.raises(BusConfigError, match="longer than"):
        long.bus_config("run", "sim")


def test_a_unix_socket_endpoint_is_local_without_allow_remote() -> None:
    BusConfig(run_id="r", source="sim", listen=("unixsock-stream//tmp/x.sock",))
    with pytest.raises(BusConfigError, match="not loopback"):
        BusConfig(run_id="r", source="sim", listen=("tcp/10.0.0.2:7447",))


def test_the_rules_name_the_registered_topics() -> None:
    text = LINK_ACCESS_CONTROL.read_text()
    body = "\n".join(line for line in text.splitlines() if not line.strip().startswith("//"))
    keys = set()
    for chunk in body.split("key_exprs:")[1:]:
        keys |= set(json.loads(chunk[chunk.index("["):chunk.index("]") + 1]))
    assert keys == {f"dyngrasp/*/{topics.JOINT_STATE.key}", f"dyngrasp/*/{topics.TORQUE.key}"}


# ------------------------------------------------------------------ real Zenoh
def _joint_state() -> JointState:
    return JointState(q=np.zeros(7), qd=np.zeros(7), tau_measured=np.zeros(7),
                      q_h=HAND.q_h0, qd_h=np.zeros(7))


def test_over_zenoh_the_link_carries_the_state_and_the_torque_only(link: ControlLink) -> None:
    """Both directions arrive; the controller's finger command and a joint state it
    forges are dropped by the sim's rules; sessions without the link's password (none,
    or the stack's) get no state and their torques never arrive."""
    got: dict[str, list] = {"state": [], "tau": [], "finger": [], "forged": []}
    with Bus(link.bus_config("r", "sim")) as sim, \
            Bus(link.bus_config("r", "controller")) as ctl:
        sim.subscribe(topics.TORQUE, lambda env, m: got["tau"].append(m))
        sim.subscribe(topics.FINGER_VELOCITY, lambda env, m: got["finger"].append(m))
        # (the sim's own states reach its own subscriber in-session: only the forged count)
        sim.subscribe(topics.JOINT_STATE, lambda env, m: env.source == "controller"
                      and got["forged"].append(m))
        ctl.subscribe(topics.JOINT_STATE, lambda env, m: got["state"].append(m))
        pub_state = sim.publisher(topics.JOINT_STATE)
        pub_tau, pub_finger = ctl.publisher(topics.TORQUE), ctl.publisher(topics.FINGER_VELOCITY)
        pub_forged = ctl.publisher(topics.JOINT_STATE)

        def exchange() -> bool:
            pub_state.put(_joint_state(), stamp=0.0)
            pub_tau.put(JointTorqueCommand(tau=np.zeros(7), step=0), stamp=0.0)
            pub_finger.put(FingerVelocityCommand(qd_h=np.zeros(7)), stamp=0.0)
            pub_forged.put(_joint_state(), stamp=0.0)
            return bool(got["state"]) and bool(got["tau"])

        wait_until(exchange, LOADED_S, "the link's state and torque",
                   observe=lambda: {k: len(v) for k, v in got.items()}, poll=0.05)
        for _ in range(5):
            exchange()
        time.sleep(0.3)
        assert got["finger"] == [] and got["forged"] == []
        # strays: no password, or the controller's password on the router
        n_tau = len(got["tau"])
        stack_creds = Credentials.generate(link.directory.parent / (link.directory.name + "s"))
        strays = [BusConfig(run_id="r", source="stray", connect=(link.endpoint,),
                            gossip=False),
                  BusConfig(run_id="r", source="stray", connect=(link.endpoint,),
                            gossip=False, **Credentials.load(
                                stack_creds.auth_file("controller")))]
        for conf in strays:
            stray_got: list = []
            with Bus(conf) as stray:
                stray.subscribe(topics.JOINT_STATE, lambda env, m, out=stray_got: out.append(m))
                tau = stray.publisher(topics.TORQUE)
                for _ in range(10):
                    tau.put(JointTorqueCommand(tau=np.zeros(7), step=1), stamp=0.0)
                    pub_state.put(_joint_state(), stamp=0.0)
                    time.sleep(0.05)
            assert stray_got == []
        assert all(m.step == 0 for m in got["tau"][n_tau:])


# ------------------------------------------------------------------ the nodes
class _LinkController:
    """Answers every joint state on the link with the gravity torque of its step."""

    def __init__(self, bus) -> None:
        self.robot = Robot()
        self.pub = bus.publisher(topics.TORQUE)
        self.states = 0
        bus.subscribe(topics.JOINT_STATE, self._on_state)

    def _on_state(self, env, msg) -> None:
        self.states += 1
        step = int(round(env.stamp / TIME_STEP))
        self.pub.put(JointTorqueCommand(tau=self.robot.gravity(np.asarray(msg.q)), step=step),
                     stamp=env.stamp)


def test_the_sim_node_answers_on_the_link_and_thins_the_bus_state() -> None:
    """Lockstep over a link: every step's torque comes on the link (the bus has no
    controller), the link carries every state, the bus every 5th (200 Hz)."""
    bus_net, link_net = MemoryNetwork(), MemoryNetwork()
    core = SimCore(SimConfig(camera_scale=0.25))
    node = SimNode(bus_net.bus("sim"), core,
                   NodeConfig(lockstep_deadline=0.25, camera_rate=0.0, bus_state_rate=200.0),
                   link=link_net.bus("sim"))
    ctl = _LinkController(link_net.bus("controller"))
    on_bus: list[float] = []
    bus_net.bus("estimator").subscribe(topics.JOINT_STATE, lambda env, m: on_bus.append(env.stamp))
    try:
        node.run(max_steps=50)
        assert ctl.states == 50
        assert node.counters["deadline_misses"] == 0
        assert node.counters["ticks_fresh_torque"] == 50
        assert on_bus == pytest.approx([k * 0.005 for k in range(10)])
        status = node.status().counters
        assert status["torque_link_received"] == 50 and status["torque_received"] == 0
    finally:
        node.close()
        core.close()


def test_without_a_link_every_state_goes_on_the_bus() -> None:
    net = MemoryNetwork()
    core = SimCore(SimConfig(camera_scale=0.25))
    node = SimNode(net.bus("sim"), core, NodeConfig(lockstep_deadline=0.25, camera_rate=0.0,
                                                     bus_state_rate=200.0))
    ctl = _LinkController(net.bus("controller"))
    try:
        node.run(max_steps=20)
        assert ctl.states == 20 and node.counters["deadline_misses"] == 0
        assert "torque_link_received" not in node.status().counters
    finally:
        node.close()
        core.close()


def test_the_controller_node_answers_on_the_link_only() -> None:
    bus_net, link_net = MemoryNetwork(), MemoryNetwork()
    node = ControllerNode(bus_net.bus("controller"), ControllerCore(Robot()),
                          status_period=0.05, link=link_net.bus("controller"))
    got = {"bus": [], "link": []}
    cond = threading.Condition()

    def keep(where):
        def cb(env, msg):
            with cond:
                got[where].append(msg.step)
                cond.notify_all()
        return cb

    bus_peer, link_peer = bus_net.bus("sim"), link_net.bus("sim")
    bus_peer.subscribe(topics.TORQUE, keep("bus"))
    link_peer.subscribe(topics.TORQUE, keep("link"))
    try:
        state_on_link = link_peer.publisher(topics.JOINT_STATE)
        state_on_bus = bus_peer.publisher(topics.JOINT_STATE)
        for k in range(3):
            state_on_link.put(_joint_state(), stamp=k * TIME_STEP)
        state_on_bus.put(_joint_state(), stamp=0.01)  # the bus' copy is not the control path
        with cond:
            assert cond.wait_for(lambda: len(got["link"]) >= 3, timeout=5.0)
        assert got == {"bus": [], "link": [0, 1, 2]}
    finally:
        node.close()


# ------------------------------------------------------------------ launcher
def _args(**kw) -> argparse.Namespace:
    base = dict(mode="realtime", camera_scale=0.5, camera_rate=10.0, rrd_dir=None, inject=[])
    return argparse.Namespace(**{**base, **kw})


def test_the_process_table_links_sim_and_controller_in_realtime_only() -> None:
    from launcher.processes import LINK_BUS_STATE_RATE, process_table

    run_id = f"link-table-{os.getpid()}"
    table = {s.name: s.args for s in process_table(run_id, 7447, _args())}
    link = ControlLink.of_deployment(stack_deployment(run_id).credentials)
    for name, argv in table.items():
        linked = "--control-link" in argv
        assert linked == (name in ("sim", "controller")), name
        if linked:
            assert argv[argv.index("--control-link") + 1] == str(link.directory)
    sim = table["sim"]
    assert float(sim[sim.index("--bus-state-rate") + 1]) == LINK_BUS_STATE_RATE
    for args in (_args(mode="lockstep"), _args(control_link="off"),
                 _args(access_control=False)):
        assert all("--control-link" not in s.args and "--bus-state-rate" not in s.args
                   for s in process_table(run_id, 7447, args))
    on = process_table(run_id, 7447, _args(mode="lockstep", control_link="on"))
    assert sum("--control-link" in s.args for s in on) == 2
    assert all("--bus-state-rate" not in s.args for s in on)  # lockstep: every state


# ------------------------------------------------------------------ the services
def test_the_real_services_close_the_loop_over_the_link(free_port: int, namespace: str,
                                                        link: ControlLink,
                                                        tmp_path: Path) -> None:
    """services.sim (realtime) and services.controller as clients of a secured router,
    both with ``--control-link``: every torque the sim takes comes over the link (none
    through the router), and the router sees the joint state at the thinned rate."""
    import subprocess
    import sys

    from common.bus import Deployment
    from tests.processes import stop_process

    root = Path(__file__).resolve().parents[1]
    deployment = Deployment(Credentials.generate(tmp_path / "zenoh"))
    stamps: list[float] = []
    statuses: dict[str, dict] = {}
    with Bus(BusConfig.loopback(namespace, "launch", listen_port=free_port,
                                **deployment.router_options())) as router:
        router.subscribe(topics.JOINT_STATE, lambda env, m: stamps.append(env.stamp))
        router.subscribe(topics.STATUS, lambda env, st: statuses.__setitem__(
            st.service, dict(st.counters)))
        head = ["--run-id", namespace, "--connect", f"tcp/127.0.0.1:{free_port}",
                *link.cli_args()]
        logs = [(tmp_path / f"{name}.log").open("w") for name in ("sim", "controller")]
        procs = [subprocess.Popen(
            [sys.executable, "-m", "services.sim", *head, *deployment.cli_args("sim"),
             "--mode", "realtime", "--camera-rate", "0", "--camera-scale", "0.25",
             "--renderer", "tiny", "--bus-state-rate", "200"],
            cwd=root, stdout=logs[0], stderr=subprocess.STDOUT, start_new_session=True),
            subprocess.Popen(
            [sys.executable, "-m", "services.controller", *head,
             *deployment.cli_args("controller")],
            cwd=root, stdout=logs[1], stderr=subprocess.STDOUT, start_new_session=True)]
        try:
            def linked() -> bool:
                sim = statuses.get("sim", {})
                return sim.get("torque_link_received", 0) > 500
            wait_until(linked, 60.0, "500 torques over the link",
                       observe=lambda: (statuses.get("sim"), (tmp_path / "sim.log").read_text()
                                        [-2000:], (tmp_path / "controller.log").read_text()
                                        [-2000:]))
            sim = statuses["sim"]
            assert sim["torque_received"] == 0  # the router carried no torque
            # (several torques may come for one tick of a late loop: the newest is
            # taken; under a full suite's load 208 of 500 were)
            assert sim["torque_accepted"] > 100 and sim["torque_link_decode_errors"] == 0
            window = [s for s in stamps if s > 0.2]
            steps = np.diff(window)
            assert len(window) > 20 and np.median(steps) == pytest.approx(0.005, abs=1e-6)
        finally:
            for proc in procs:
                stop_process(proc)
            for f in logs:
                f.close()


def test_a_restarted_sim_listens_again_over_a_stale_socket(link: ControlLink) -> None:
    """A sim that died leaves its socket file; the next one removes it and listens."""
    from common.bus import open_control_link

    link.socket_path.write_text("stale")
    cleanups: list = []
    args = argparse.Namespace(run_id="r", control_link=str(link.directory))
    bus = open_control_link(args, "sim", cleanups)
    try:
        assert bus is not None and link.socket_path.exists()
        assert not link.socket_path.is_file()  # a socket now, not the stale file
    finally:
        for cleanup in cleanups:
            cleanup()
    assert open_control_link(argparse.Namespace(run_id="r", control_link=None), "sim",
                             cleanups) is None
