"""Tests of the Zenoh bus with real peers on loopback (multicast scouting off)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
import zenoh

from common.bus import Bus, BusConfig, BusError, Publisher, QueryError, TopicCounters
from common.errors import BusConfigError
from schemas import (
    CameraImage,
    Clock,
    EpisodeResetReply,
    EpisodeResetRequest,
    JointState,
    Plan,
    PlanRequest,
    Status,
    encode,
    topics,
)
from schemas.examples import examples
from tests.waiting import LOADED_S

pytestmark = pytest.mark.timeout(60)


def wait_until(predicate: Callable[[], bool], timeout: float = 5.0) -> bool:
    """Poll ``predicate`` until it holds or ``timeout`` [s] passes."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


class Inbox:
    """Thread-safe list of (envelope, msg) delivered by a subscription."""

    def __init__(self) -> None:
        self.items: list = []
        self._lock = threading.Lock()

    def __call__(self, env: object, msg: object) -> None:
        with self._lock:
            self.items.append((env, msg))

    def __len__(self) -> int:
        with self._lock:
            return len(self.items)


@pytest.fixture
def pair(free_port: int, namespace: str) -> Iterator[tuple[Bus, Bus]]:
    """Two peers of one namespace: ``a`` listens, ``b`` connects to it."""
    a = Bus(BusConfig.loopback(namespace, "peer-a", listen_port=free_port))
    b = Bus(BusConfig.loopback(namespace, "peer-b", listen_port=0, connect_ports=(free_port,)))
    with a, b:
        yield a, b


def connected_publisher(bus: Bus, topic: topics.TopicSpec) -> Publisher[Any]:
    pub = bus.publisher(topic)
    assert pub.wait_for_subscribers(LOADED_S), f"no subscriber matched {pub.key}"
    return pub


def test_config_validation() -> None:
    """Non-loopback endpoints need allow_remote; namespaces must be single key chunks."""
    with pytest.raises(BusConfigError, match="allow_remote"):
        BusConfig(run_id="r", source="s", connect=("tcp/10.0.0.2:7447",))
    BusConfig(run_id="r", source="s", connect=("tcp/10.0.0.2:7447",), allow_remote=True)
    for run_id in ("a/b", "a*", "", "x y"):
        with pytest.raises(BusConfigError):
            BusConfig(run_id=run_id, source="s")
    with pytest.raises(BusConfigError, match="endpoint"):
        BusConfig(run_id="r", source="s", listen=("127.0.0.1:7447",))
    with pytest.raises(BusConfigError, match="mode"):
        BusConfig(run_id="r", source="s", mode="router")
    conf = BusConfig.loopback("r", "s", listen_port=1234, connect_ports=(5678,))
    assert conf.listen == ("tcp/127.0.0.1:1234",) and conf.connect == ("tcp/127.0.0.1:5678",)
    assert issubclass(BusConfigError, BusError) and issubclass(QueryError, BusError)


def test_every_message_type_crosses_the_bus(pair: tuple[Bus, Bus]) -> None:
    """Each topic's message published by one peer arrives decoded and equal at the other."""
    a, b = pair
    samples = examples()
    inboxes = {}
    for spec in topics.TOPICS.values():
        inboxes[spec.key] = Inbox()
        b.subscribe(spec, inboxes[spec.key])
    for spec in topics.TOPICS.values():
        concrete = spec.resolve(service="peer-a") if spec.is_template else spec
        pub = connected_publisher(a, concrete)
        assert pub.put(samples[spec.msg_type], stamp=0.25, valid=False) == 0
    assert wait_until(lambda: all(len(box) == 1 for box in inboxes.values()))
    for spec in topics.TOPICS.values():
        env, msg = inboxes[spec.key].items[0]
        assert msg == samples[spec.msg_type], spec.key
        assert (env.stamp, env.seq, env.source, env.valid) == (0.25, 0, "peer-a", False)
    for counters in b.counters().values():
        assert counters.received == 1 and counters.decode_errors == 0 and counters.gaps == 0


@pytest.mark.timeout(60)
def test_hundred_megapixel_images_arrive_complete_in_order(pair: tuple[Bus, Bus]) -> None:
    """100 frames of 1024x1024x3 published back to back all arrive, intact and in order."""
    a, b = pair
    n, shape = 100, (1024, 1024, 3)
    seen: list[tuple[int, int, bool]] = []
    lock = threading.Lock()

    def check(env: object, img: CameraImage) -> None:
        i = int(img.pixels[0, 0, 0])
        expected = np.full(shape, i, dtype=np.uint8)
        expected[-1, -1] = (i * 7) % 256, 1, 2
        ok = img.pixels.shape == shape and np.array_equal(img.pixels, expected)
        with lock:
            seen.append((env.seq, i, ok))  # type: ignore[attr-defined]

    sub = b.subscribe(topics.IMAGE, check)
    pub = connected_publisher(a, topics.IMAGE)
    for i in range(n):
        pixels = np.full(shape, i, dtype=np.uint8)
        pixels[-1, -1] = (i * 7) % 256, 1, 2
        img = CameraImage.from_array(pixels, encoding="bgr8", exposure_stamp=i / 30,
                                     fx=800.0, fy=800.0, cx=512.0, cy=512.0)
        pub.put(img, stamp=i / 30)
    assert wait_until(lambda: len(seen) == n, timeout=30.0), f"got {len(seen)} of {n}"
    assert [s[0] for s in seen] == list(range(n))
    assert [s[1] for s in seen] == list(range(n))
    assert all(s[2] for s in seen)
    c = sub.counters
    assert (c.received, c.gaps, c.out_of_order, c.decode_errors) == (n, 0, 0, 0)


def test_sequence_gaps_and_reorders_are_counted(pair: tuple[Bus, Bus]) -> None:
    """Missing seq numbers add to gaps; a seq not above the last one (a restarted
    publisher) adds to out_of_order and resynchronises."""
    a, b = pair
    box = Inbox()
    sub = b.subscribe(topics.JOINT_STATE, box)
    pub = connected_publisher(a, topics.JOINT_STATE)  # declares interest, used for matching only
    key = pub.key
    js = examples()[JointState]
    for seq in (0, 1, 5, 6, 0, 1, 4):  # 2..4 missing (3), restart at 0 (1), 2..3 missing (2)
        a.session.put(key, encode(js, stamp=0.0, seq=seq, source="sim"))
    assert wait_until(lambda: len(box) == 7)
    c = sub.counters
    assert (c.received, c.gaps, c.out_of_order) == (7, 5, 1)


def test_gaps_are_tracked_per_source(pair: tuple[Bus, Bus]) -> None:
    """Two publishers with their own seq numbers on one wildcard are not gaps or reorders."""
    a, b = pair
    box = Inbox()
    sub = b.subscribe(topics.STATUS, box)
    pubs = [connected_publisher(a, topics.STATUS.resolve(service=s)) for s in ("vision", "sim")]
    for _ in range(3):
        for pub, service in zip(pubs, ("vision", "sim"), strict=True):
            pub.put(Status(service=service, state="ok"), stamp=0.0)
    assert wait_until(lambda: len(box) == 6)
    c = sub.counters
    assert (c.gaps, c.out_of_order) == (0, 0)
    assert {msg.service for _, msg in box.items} == {"vision", "sim"}


def test_bad_messages_are_counted_and_never_raise(pair: tuple[Bus, Bus]) -> None:
    """Garbage, wrong types and raising callbacks are counted; the subscription survives."""
    a, b = pair
    box = Inbox()
    calls = []

    def flaky(env: object, msg: JointState) -> None:
        calls.append(msg)
        if len(calls) == 1:
            raise RuntimeError("callback bug")
        box(env, msg)

    sub = b.subscribe(topics.JOINT_STATE, flaky)
    key = connected_publisher(a, topics.JOINT_STATE).key
    a.session.put(key, b"\x00garbage")
    a.session.put(key, b"DGRP" + bytes(200))
    a.session.put(key, encode(examples()[Clock], stamp=0.0, seq=0, source="x"))
    js = examples()[JointState]
    a.session.put(key, encode(js, stamp=0.0, seq=0, source="sim"))
    a.session.put(key, encode(js, stamp=0.0, seq=1, source="sim"))
    assert wait_until(lambda: len(box) == 1 and sub.counters.decode_errors == 3)
    c = sub.counters
    assert c.decode_errors_by_reason == {"truncated": 1, "frame_version": 1, "wrong_type": 1}
    assert (c.received, c.callback_errors) == (2, 1)
    assert box.items[0][1] == js
    assert b.counters()[sub.key].decode_errors == 3


def test_publisher_checks_type_and_template(pair: tuple[Bus, Bus]) -> None:
    """Publishing the wrong type or on an unresolved template key is a BusError."""
    a, _ = pair
    pub = a.publisher(topics.JOINT_STATE)
    with pytest.raises(BusError, match="carries JointState"):
        pub.put(examples()[Clock], stamp=0.0)
    with pytest.raises(BusError, match="resolve"):
        a.publisher(topics.STATUS)
    with pytest.raises(BusError, match="encode"):
        pub.put(examples()[JointState], stamp=float("nan"))


def test_namespaces_do_not_cross_talk(free_port: int, namespace: str) -> None:
    """A subscriber in one run never sees the same topic published in another run."""
    hub = Bus(BusConfig.loopback(namespace, "hub", listen_port=free_port))
    other = f"{namespace}-other"
    connect = {"listen_port": 0, "connect_ports": (free_port,)}
    with (hub, Bus(BusConfig.loopback(namespace, "mine", **connect)) as mine,
          Bus(BusConfig.loopback(other, "theirs", **connect)) as theirs,
          Bus(BusConfig.loopback(other, "their-sub", **connect)) as their_sub):
        my_box, their_box = Inbox(), Inbox()
        mine.subscribe(topics.JOINT_STATE, my_box)
        their_sub.subscribe(topics.JOINT_STATE, their_box)
        assert theirs.key("sim/joint_state") != mine.key("sim/joint_state")
        pub = connected_publisher(theirs, topics.JOINT_STATE)
        for _ in range(5):
            pub.put(examples()[JointState], stamp=0.0)
        # then a marker on my key from the same session, on the same path after them
        marker = Publisher(theirs.session, mine.key(topics.JOINT_STATE.key),
                           topics.JOINT_STATE, "marker")
        assert marker.wait_for_subscribers(LOADED_S)
        marker.put(examples()[JointState], stamp=1.0)
        assert wait_until(lambda: len(their_box) == 5 and len(my_box) >= 1)
        assert [env.source for env, _ in my_box.items] == ["marker"]


def test_peers_find_each_other_through_one_listener(free_port: int, namespace: str) -> None:
    """Two peers that only connect to a third one still exchange messages (gossip)."""
    hub = Bus(BusConfig.loopback(namespace, "hub", listen_port=free_port))
    connect = {"listen_port": 0, "connect_ports": (free_port,)}
    with (hub, Bus(BusConfig.loopback(namespace, "left", **connect)) as left,
          Bus(BusConfig.loopback(namespace, "right", **connect)) as right):
        box = Inbox()
        right.subscribe(topics.CLOCK, box)
        pub = connected_publisher(left, topics.CLOCK)
        pub.put(examples()[Clock], stamp=0.0)
        assert wait_until(lambda: len(box) == 1)
        assert box.items[0][0].source == "left"


def test_query_round_trip(pair: tuple[Bus, Bus]) -> None:
    """A request reaches the queryable's handler and its typed reply comes back."""
    a, b = pair
    seen = []

    def plan(env: object, req: PlanRequest) -> Plan:
        seen.append((env, req))
        return examples()[Plan].model_copy(update={"request_id": req.request_id})

    a.queryable(topics.PLAN_REQUEST, plan)
    a.queryable(topics.RESET, lambda env, req: EpisodeResetReply(ok=True, message=req.start_state))
    req = examples()[PlanRequest].model_copy(update={"request_id": "r-42"})
    assert wait_until(lambda: _answers(b, req))
    env, reply = b.query(topics.PLAN_REQUEST, req, stamp=1.5, timeout=5.0)
    assert isinstance(reply, Plan) and reply.request_id == "r-42"
    assert env.source == "peer-a" and env.stamp == 1.5
    assert seen[-1][1] == req and seen[-1][0].source == "peer-b"
    _, reset = b.query(topics.RESET, EpisodeResetRequest(start_state="b"), timeout=5.0)
    assert reset == EpisodeResetReply(ok=True, message="b")


def _answers(bus: Bus, req: PlanRequest) -> bool:
    try:
        bus.query(topics.PLAN_REQUEST, req, timeout=1.0)
        return True
    except QueryError:
        return False


def test_query_failures_raise_query_error(pair: tuple[Bus, Bus]) -> None:
    """No queryable, a raising handler or a bad request give QueryError / reply errors."""
    a, b = pair
    reset = EpisodeResetRequest(start_state="a")
    with pytest.raises(QueryError, match="no reply"):
        b.query(topics.RESET, reset, timeout=0.5)

    def broken(env: object, req: EpisodeResetRequest) -> EpisodeResetReply:
        raise RuntimeError("sim exploded")

    qbl = a.queryable(topics.RESET, broken)
    assert wait_until(lambda: _fails_with(b, reset, "sim exploded"))
    replies = list(b.session.get(b.key(topics.RESET.key), payload=b"junk", timeout=5.0))
    assert len(replies) == 1 and replies[0].ok is None
    assert "bad request" in replies[0].err.payload.to_string()
    assert qbl.errors >= 2
    with pytest.raises(BusError, match="takes EpisodeResetRequest"):
        b.query(topics.RESET, examples()[PlanRequest])


def _fails_with(bus: Bus, req: EpisodeResetRequest, text: str) -> bool:
    try:
        bus.query(topics.RESET, req, timeout=1.0)
    except QueryError as exc:
        return text in str(exc)
    return False


def test_publishers_apply_the_registry_qos(pair: tuple[Bus, Bus]) -> None:
    """Each Zenoh publisher gets the congestion control and priority of its topic."""
    a, _ = pair
    for spec in topics.TOPICS.values():
        concrete = spec.resolve(service="x") if spec.is_template else spec
        zpub = a.publisher(concrete)._pub
        block = spec.congestion is topics.Congestion.BLOCK
        assert (zpub.congestion_control == zenoh.CongestionControl.BLOCK) is block, spec.key
        assert zpub.priority == getattr(zenoh.Priority, spec.priority.name), spec.key


def _burst_to_slow_subscriber(
    pair: tuple[Bus, Bus], spec: topics.TopicSpec, n: int
) -> TopicCounters:
    a, b = pair
    got = []

    def slow(env: object, img: CameraImage) -> None:
        time.sleep(0.02)  # a consumer slower than the producer
        got.append(img)

    sub = b.subscribe(spec, slow)
    pub = connected_publisher(a, spec)
    pixels = np.zeros((1024, 1024, 3), dtype=np.uint8)
    img = CameraImage.from_array(pixels, encoding="bgr8", exposure_stamp=0.0,
                                 fx=800.0, fy=800.0, cx=512.0, cy=512.0)
    for i in range(n):
        pub.put(img, stamp=float(i))
    pub.put(img, stamp=float(n))  # a last one, to see the gap before it
    wait_until(lambda: sub.counters.received + sub.counters.gaps >= n + 1, timeout=LOADED_S)
    return sub.counters


@pytest.mark.timeout(60)
def test_blocking_images_survive_a_slow_subscriber(pair: tuple[Bus, Bus]) -> None:
    """With the registry's blocking QoS a slow consumer loses no image."""
    c = _burst_to_slow_subscriber(pair, topics.IMAGE, 40)
    assert (c.received, c.gaps) == (41, 0)


# ---------------------------------------------------------------------- in-memory bus
def test_memory_bus_satisfies_the_bus_protocol_and_counts_like_zenoh() -> None:
    """MemoryBus: the same wire format and counters as Bus, delivered synchronously;
    template topics subscribe to their wildcard; malformed bytes and gaps are counted."""
    from common.bus import BusLike, MemoryNetwork
    from common.bus.memory import key_matches

    net = MemoryNetwork()
    a, b = net.bus("sim"), net.bus("controller")
    assert isinstance(a, BusLike)
    assert all(callable(getattr(Bus, name)) for name in
               ("key", "publisher", "subscribe", "queryable", "query", "counters", "close"))
    assert key_matches("dyngrasp/r/status/*", "dyngrasp/r/status/sim")
    assert not key_matches("dyngrasp/r/status/*", "dyngrasp/r/status/sim/x")
    states, beats = Inbox(), Inbox()
    b.subscribe(topics.JOINT_STATE, states)
    b.subscribe(topics.STATUS, beats)
    pub = a.publisher(topics.JOINT_STATE)
    assert pub.has_subscribers() and pub.wait_for_subscribers(0.0)
    js = examples()[JointState]
    pub.put(js, stamp=0.001)
    assert len(states) == 1 and states.items[0][0].source == "sim"
    a.publisher(topics.STATUS.resolve(service="sim")).put(examples()[Status], stamp=0.0)
    assert len(beats) == 1
    b.put_raw(topics.JOINT_STATE.key, b"\x00garbage")
    a.put_raw(topics.JOINT_STATE.key, encode(js, stamp=0.0, seq=5, source="sim"))
    c = b.counters()[b.key(topics.JOINT_STATE.key)]
    assert (c.received, c.decode_errors, c.gaps) == (2, 1, 4)
    assert c.decode_errors_by_reason == {"truncated": 1}
    with pytest.raises(BusError):
        pub.put(examples()[Clock], stamp=0.0)
    b.close()
    pub.put(js, stamp=0.002)  # nobody listens any more
    assert len(states) == 2 and not pub.has_subscribers()


def test_memory_bus_queries_answer_errors_like_zenoh() -> None:
    from common.bus import MemoryNetwork

    net = MemoryNetwork()
    server, client = net.bus("sim"), net.bus("launch")
    with pytest.raises(QueryError, match="no queryable"):
        client.query(topics.RESET, EpisodeResetRequest(start_state="a"))
    seen = []

    def handler(env, req):
        seen.append(req)
        if req.seed == 13:
            raise RuntimeError("unlucky")
        return EpisodeResetReply(ok=True, message="new episode")

    qbl = server.queryable(topics.RESET, handler)
    _, reply = client.query(topics.RESET, EpisodeResetRequest(start_state="a", seed=1))
    assert reply.ok and len(seen) == 1
    with pytest.raises(QueryError, match="handler failed: RuntimeError: unlucky"):
        client.query(topics.RESET, EpisodeResetRequest(start_state="a", seed=13))
    with pytest.raises(QueryError, match="bad request"):
        client.query_raw(topics.RESET, b"junk")
    assert qbl.errors == 2
