"""The secured deployment: a stray Zenoh session cannot command the robot.

launch.py's session is the Zenoh router that enforces ``deploy/access_control.json5``;
every service is a client authenticated with its own per-run credentials (usrpwd). A
stray session (a) without credentials gets no link at all, (b) with another service's
valid credentials is connected but the router drops its torque and finger commands.
The last test runs the real sim service and shows that its joints do not move while
only a stray publisher sends large torques, and do move when the controller sends them.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.bus import (
    DEFAULT_ACCESS_CONTROL,
    STACK_USERS,
    Bus,
    BusConfig,
    BusError,
    Credentials,
    Deployment,
    QueryError,
    stack_deployment,
)
from common.errors import BusConfigError
from models.params import LIMITS, TIME_STEP
from schemas import topics
from schemas.examples import examples
from schemas.robot import FingerVelocityCommand, JointTorqueCommand
from schemas.system import EpisodeResetReply, EpisodeResetRequest
from tests.processes import stop_process

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.timeout(90)


def wait_until(predicate: Callable[[], bool], timeout: float = 10.0) -> bool:
    """Poll ``predicate`` until it holds or ``timeout`` [s] passes."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


class Inbox:
    """Thread-safe (source, stamp, msg) list filled by a subscription."""

    def __init__(self) -> None:
        self.items: list[tuple[str, float, object]] = []
        self._lock = threading.Lock()

    def __call__(self, env, msg) -> None:
        with self._lock:
            self.items.append((env.source, env.stamp, msg))

    def sources(self) -> list[str]:
        with self._lock:
            return [s for s, _, _ in self.items]

    def stamps(self) -> list[float]:
        with self._lock:
            return [t for _, t, _ in self.items]

    def clear(self) -> None:
        with self._lock:
            self.items.clear()


def drain(pairs: list[tuple[object, Inbox, object]], stamp: float = 99.0) -> None:
    """Each (publisher, inbox, msg): put msg stamped ``stamp`` and wait until the inbox
    has it (one publisher delivers in order: all it sent before is in), then empty every
    inbox, so that counting starts from zero with nothing in flight."""
    for pub, inbox, msg in pairs:
        pub.put(msg, stamp=stamp)
        assert wait_until(lambda inbox=inbox: stamp in inbox.stamps())
    for _, inbox, _ in pairs:
        inbox.clear()


def acl_rules() -> dict:
    """The shipped access_control section, as Zenoh parses it."""
    conf = zenoh.Config.from_file(str(DEFAULT_ACCESS_CONTROL))
    return json.loads(conf.get_json("access_control"))


@pytest.fixture
def deployment(tmp_path: Path) -> Deployment:
    return Deployment(Credentials.generate(tmp_path / "zenoh"))


def client(deployment: Deployment, run_id: str, user: str, port: int, *,
           source: str | None = None) -> Bus:
    """A client session of ``user`` connected to the router."""
    return Bus(BusConfig.loopback(run_id, source or user, connect_ports=(port,),
                                  **deployment.bus_options(user)))


# ---------------------------------------------------------------- configuration

def test_shipped_rules_match_the_topic_registry() -> None:
    """Deny by default, one subject per stack user, and each topic's key lies under the
    prefix of the one service allowed to publish it (torque: only the controller)."""
    acl = acl_rules()
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert sorted(u for s in acl["subjects"] for u in s["usernames"]) == sorted(STACK_USERS)
    rules = {r["id"]: r for r in acl["rules"]}
    puts: dict[str, set[str]] = {}
    for policy in acl["policies"]:
        for rule_id in policy["rules"]:
            rule = rules[rule_id]
            if (rule["permission"] == "allow" and "put" in rule["messages"]
                    and "ingress" in rule["flows"]):
                for subject in policy["subjects"]:
                    puts.setdefault(subject, set()).update(rule["key_exprs"])
    for topic in topics.TOPICS.values():
        owner = topic.key.split("/")[0]
        if owner == "status":
            continue
        allowed = [u for u, keys in puts.items() if f"dyngrasp/*/{owner}/**" in keys]
        assert allowed == [owner], (topic.key, allowed)
    assert [u for u, k in puts.items() if "dyngrasp/*/controller/**" in k] == ["controller"]


def test_access_control_is_opt_in() -> None:
    """A plain BusConfig (every unit test) has neither authentication nor ACL."""
    conf = BusConfig.loopback("r", "s", listen_port=0)
    assert not conf.secured
    z = conf.to_zenoh()
    assert json.loads(z.get_json("access_control/enabled")) is False
    assert json.loads(z.get_json("transport/auth/usrpwd/user")) is None
    with pytest.raises(BusConfigError, match="together"):
        BusConfig(run_id="r", source="s", user="sim")
    with pytest.raises(BusConfigError, match="not a file"):
        BusConfig(run_id="r", source="s", access_control_file="/nonexistent.json5")


def test_credentials_are_random_and_private(tmp_path: Path) -> None:
    a = Credentials.generate(tmp_path / "a")
    b = Credentials.generate(tmp_path / "b")
    assert stat.S_IMODE(os.stat(a.directory).st_mode) == 0o700
    for path in (a.dictionary_file, *(a.auth_file(u) for u in STACK_USERS)):
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600, path
    pa = {u: Credentials.load(a.auth_file(u))["password"] for u in STACK_USERS}
    pb = {u: Credentials.load(b.auth_file(u))["password"] for u in STACK_USERS}
    assert len(set(pa.values())) == len(STACK_USERS) and not set(pa.values()) & set(pb.values())
    lines = a.dictionary_file.read_text().split()
    assert lines == [f"{u}:{pa[u]}" for u in STACK_USERS]
    assert pa["sim"] not in repr(BusConfig(run_id="r", source="s", user="sim",
                                           password=pa["sim"]))
    # the services only get their own password, never the dictionary
    assert "dictionary_file" not in Deployment(a).bus_options("controller")
    assert all(pa["sim"] not in arg for arg in Deployment(a).cli_args("sim"))


def test_launch_process_table_is_secured_by_default() -> None:
    import argparse

    from launcher.processes import process_table

    args = argparse.Namespace(mode="lockstep", camera_scale=0.5, camera_rate=10.0,
                              rrd_dir=None, inject=[])
    run_id = f"acl-table-{os.getpid()}"
    table = {s.name: s.args for s in process_table(run_id, 7447, args)}
    dep = stack_deployment(run_id)
    for name, argv in table.items():
        assert argv[argv.index("--zenoh-mode") + 1] == "client"
        assert argv[argv.index("--zenoh-auth") + 1] == str(dep.credentials.auth_file(name))
        assert "--listen" not in argv
    plain = process_table("r", 7447, argparse.Namespace(**vars(args),
                                                               access_control=False))
    assert all("--zenoh-auth" not in s.args and "--listen" in s.args for s in plain)


# ---------------------------------------------------------------- bus level

@pytest.fixture
def router(deployment: Deployment, free_port: int, namespace: str) -> Iterator[Bus]:
    """launch.py's session: the router that enforces the shipped access control."""
    with Bus(BusConfig.loopback(namespace, "launch", listen_port=free_port,
                                **deployment.router_options())) as bus:
        yield bus


def test_stray_torque_publishers_are_refused(router: Bus, deployment: Deployment,
                                             free_port: int, namespace: str) -> None:
    """Only the controller's torque and finger commands reach the sim."""
    sim = client(deployment, namespace, "sim", free_port)
    torques, fingers = Inbox(), Inbox()
    sim.subscribe(topics.TORQUE, torques)
    sim.subscribe(topics.FINGER_VELOCITY, fingers)
    controller = client(deployment, namespace, "controller", free_port)
    # (b) a stray session with another service's valid credentials
    stray_vision = client(deployment, namespace, "vision", free_port, source="stray-vision")
    # (a) a stray session without credentials, as a peer (the connection is refused, so
    # it stays alone) and as a client (it cannot open a session at all)
    stray_peer = Bus(BusConfig.loopback(namespace, "stray-peer", listen_port=0,
                                        connect_ports=(free_port,)))
    with pytest.raises(BusError, match="connect"):
        Bus(BusConfig.loopback(namespace, "stray-client", connect_ports=(free_port,),
                               mode="client"))
    # a stray session that knows the controller's user name but not its password
    wrong = dict(deployment.bus_options("controller"), password="not-the-password")
    with pytest.raises(BusError, match="connect"):
        Bus(BusConfig.loopback(namespace, "stray-guess", connect_ports=(free_port,), **wrong))
    stray_guess = Bus(BusConfig.loopback(namespace, "stray-guess", listen_port=0,
                                         connect_ports=(free_port,), **{**wrong,
                                                                        "mode": "peer"}))
    with sim, controller, stray_vision, stray_peer, stray_guess:
        tau = examples()[JointTorqueCommand]
        finger = examples()[FingerVelocityCommand]
        pubs = {}
        for bus in (controller, stray_vision, stray_peer, stray_guess):
            pubs[bus.config.source] = (bus.publisher(topics.TORQUE),
                                       bus.publisher(topics.FINGER_VELOCITY))
        assert pubs["controller"][0].wait_for_subscribers(10.0)
        assert wait_until(lambda: len(list(stray_vision.session.info.routers_zid())) == 1)
        # the paths are up: the controller's commands and a measurement of stray-vision
        # (a key vision may publish) reach the sim; so a refused command is refused by
        # the rules, not lost on a route still being declared
        markers = Inbox()
        sim.subscribe(topics.CAMERA_POSE, markers)
        marker_pub = stray_vision.publisher(topics.CAMERA_POSE)
        marker = examples()[topics.CAMERA_POSE.msg_type]

        def probe() -> bool:
            pubs["controller"][0].put(tau, stamp=0.0)
            pubs["controller"][1].put(finger, stamp=0.0)
            marker_pub.put(marker, stamp=0.0)
            return bool(torques.sources() and fingers.sources() and markers.sources())

        assert wait_until(probe)
        drain([(pubs["controller"][0], torques, tau), (pubs["controller"][1], fingers, finger),
               (marker_pub, markers, marker)])
        for _ in range(5):
            for tau_pub, finger_pub in pubs.values():
                tau_pub.put(tau, stamp=0.0)
                finger_pub.put(finger, stamp=0.0)
        # stray-vision's marker after its commands (a lower priority than the commands:
        # they would have been routed first): once it is in, so would they be
        marker_pub.put(marker, stamp=2.0)
        assert wait_until(lambda: len(torques.sources()) >= 5 and len(fingers.sources()) >= 5
                          and len(markers.sources()) >= 1)
        assert torques.sources() == ["controller"] * 5
        assert fingers.sources() == ["controller"] * 5
        # refused: the credential-less and the wrong-password sessions have no link
        assert stray_peer.peers() == [] and not list(stray_peer.session.info.routers_zid())
        assert stray_guess.peers() == [] and not list(stray_guess.session.info.routers_zid())
        # the router counts exactly the authenticated clients: sim, controller, vision
        assert len(list(router.session.info.peers_zid())) == 0
        assert stray_vision.session.info.routers_zid()


def test_queries_and_truth_follow_the_rules(router: Bus, deployment: Deployment,
                                            free_port: int, namespace: str) -> None:
    """launch may reset the episode, another service may not; truth reaches launch only."""
    sim = client(deployment, namespace, "sim", free_port)
    vision = client(deployment, namespace, "vision", free_port)
    controller = client(deployment, namespace, "controller", free_port)
    with sim, vision, controller:
        sim.queryable(topics.RESET, lambda env, req: EpisodeResetReply(ok=True,
                                                                       message=env.source))
        launch_truth, controller_truth = Inbox(), Inbox()
        launch_unsafe, controller_unsafe = Inbox(), Inbox()
        router.subscribe(topics.TRUTH, launch_truth)
        controller.subscribe(topics.TRUTH, controller_truth)
        router.subscribe(topics.UNSAFE, launch_unsafe)
        controller.subscribe(topics.UNSAFE, controller_unsafe)
        controller_status = Inbox()
        controller.subscribe(topics.STATUS, controller_status)
        req = EpisodeResetRequest(start_state="a", seed=0)
        reply = None
        deadline = time.monotonic() + 10.0
        while reply is None and time.monotonic() < deadline:
            try:
                _, reply = router.query(topics.RESET, req, timeout=1.0)
            except QueryError:
                time.sleep(0.05)
        assert reply is not None and reply.ok and reply.message == "launch"
        with pytest.raises(QueryError):
            vision.query(topics.RESET, req, timeout=1.0)
        truth_pub = sim.publisher(topics.TRUTH)
        unsafe_pub = sim.publisher(topics.UNSAFE)
        status_pub = sim.publisher(topics.STATUS.resolve(service="sim"))
        status = examples()[topics.STATUS.msg_type].model_copy(update={"service": "sim"})
        assert truth_pub.wait_for_subscribers(10.0)
        # the routes are up: launch gets the truth, the controller gets the sim's status

        def probe() -> bool:
            truth_pub.put(examples()[topics.TRUTH.msg_type], stamp=0.0)
            unsafe_pub.put(examples()[topics.UNSAFE.msg_type], stamp=0.0)
            status_pub.put(status, stamp=0.0)
            return bool(launch_truth.sources() and launch_unsafe.sources()
                        and controller_status.sources())

        assert wait_until(probe)
        drain([(truth_pub, launch_truth, examples()[topics.TRUTH.msg_type]),
               (unsafe_pub, launch_unsafe, examples()[topics.UNSAFE.msg_type]),
               (status_pub, controller_status, status)])
        assert controller_truth.sources() == [] and controller_unsafe.sources() == []
        for i in range(3):
            truth_pub.put(examples()[topics.TRUTH.msg_type], stamp=i * 1e-2)
            unsafe_pub.put(examples()[topics.UNSAFE.msg_type], stamp=i * 1e-2)
        # a heartbeat after them (the lowest priority: truth and unsafe events would be
        # routed first): once the controller has it, it would have had them too
        status_pub.put(status, stamp=1.0)
        assert wait_until(lambda: len(launch_truth.sources()) == 3
                          and len(launch_unsafe.sources()) == 3
                          and len(controller_status.sources()) >= 1)
        assert controller_truth.sources() == [] and controller_unsafe.sources() == []


# ---------------------------------------------------------------- the real sim

class StrayPilot:
    """Answers each joint state with a large torque for that step, as some user."""

    def __init__(self, bus: Bus, tau: np.ndarray) -> None:
        self.tau = tau
        self.enabled = threading.Event()
        self.pub = bus.publisher(topics.TORQUE)
        bus.subscribe(topics.JOINT_STATE, self._on_state)

    def _on_state(self, env, msg) -> None:
        if self.enabled.is_set():
            step = int(round(env.stamp / TIME_STEP))
            self.pub.put(JointTorqueCommand(tau=self.tau, step=step), stamp=env.stamp)


@pytest.mark.timeout(120)
def test_real_sim_does_not_move_for_a_stray_publisher(
        router: Bus, deployment: Deployment, free_port: int, namespace: str,
        tmp_path: Path) -> None:
    """services.sim (lockstep) as a client of the router: a stray session with vision's
    credentials sends large torques for every step -- the joints stay put and the sim
    accepts none; the same torques from the controller's credentials do move it."""
    states: list[tuple[float, np.ndarray]] = []
    statuses: dict[str, dict] = {}
    lock = threading.Lock()

    def on_state(env, msg) -> None:
        with lock:
            states.append((env.stamp, np.asarray(msg.q)))

    router.subscribe(topics.JOINT_STATE, on_state)
    router.subscribe(topics.STATUS, lambda env, st: statuses.__setitem__(st.service,
                                                                         dict(st.counters)))
    log = (tmp_path / "sim.log").open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.sim", "--run-id", namespace,
         "--connect", f"tcp/127.0.0.1:{free_port}", *deployment.cli_args("sim"),
         "--camera-rate", "0", "--camera-scale", "0.25", "--renderer", "tiny",
         "--deadline", "0.01"],
        cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    stray = client(deployment, namespace, "vision", free_port, source="stray")
    legit = client(deployment, namespace, "controller", free_port)
    try:
        tau = 0.8 * np.asarray(LIMITS.tau_max)
        tau[1::2] *= -1.0
        stray_pilot, legit_pilot = StrayPilot(stray, tau), StrayPilot(legit, tau)
        # past the watchdog (50 ms sim without torque): the sim holds the arm from here on
        assert wait_until(lambda: len(states) > 150, 60.0), (tmp_path / "sim.log").read_text()
        stray_pilot.enabled.set()
        with lock:
            n0 = len(states)
            t0, q0 = states[-1]
        assert wait_until(lambda: len(states) > n0 + 150, 30.0)  # ~0.15 s sim, misses only
        with lock:
            t1, q1 = states[-1]
        assert t1 > t0
        # the sim's PD hold lets the arm settle by < 1e-2 rad; 0.8 tau_max for 0.15 s
        # would swing it by tenths of a radian (the control below)
        assert np.abs(q1 - q0).max() < 3e-2, "a stray publisher moved the robot"
        assert wait_until(lambda: "sim" in statuses, 10.0)
        # a heartbeat made after the stray phase (its step count is past it)
        steps_then = int(round(t1 / TIME_STEP))
        assert wait_until(lambda: statuses["sim"].get("steps", 0) > steps_then, 10.0)
        assert statuses["sim"].get("torque_accepted", 0) == 0
        assert statuses["sim"].get("torque_received", 0) == 0  # the router dropped them all
        # control: the same torques with the controller's credentials move the arm
        stray_pilot.enabled.clear()
        legit_pilot.enabled.set()
        with lock:
            n1 = len(states)
        assert wait_until(lambda: len(states) > n1 + 150, 30.0)
        with lock:
            _, q2 = states[-1]
        assert np.abs(q2 - q1).max() > 0.1, "the legitimate controller's torques had no effect"
        assert wait_until(lambda: statuses["sim"].get("torque_accepted", 0) > 100, 10.0)
    finally:
        stray.close()
        legit.close()
        stop_process(proc)
        log.close()
