"""Transport benchmark: message codec, image and ping-pong latency between two processes.

``python -m bench.transport --json PATH [--n N] [--images M] [--reps R] [--acl | --router]``

Default: two peer processes connected directly (the unsecured stack). ``--acl``: the
secured deployment (docs/deployment.md): a third process is the Zenoh router with the
shipped access control and usrpwd authentication, both ends are clients of it, user
"sim" (this process) and "controller" (the echo), on keys their rules allow; the router
also subscribes to the JointState keys from Python, as launch.py does. ``--router``: the
same topology without authentication or access control (attributes the cost).

Cross-process one-way latencies use CLOCK_MONOTONIC (``time.monotonic_ns``), which all
processes of one Linux machine share. The peer process is spawned by this program
(``--peer``); it echoes pings and acknowledges each image once decoded.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from common.bus import STACK_USERS, Bus, BusConfig, Credentials, Deployment
from schemas import CameraImage, JointState, decode, encode, topics
from schemas.examples import examples

PING, PONG, ACK = "bench/ping", "bench/pong", "bench/ack"
JS_PING = topics.TopicSpec("bench/js_ping", JointState, None, priority=topics.Priority.REAL_TIME,
                      express=True)
JS_PONG = topics.TopicSpec("bench/js_pong", JointState, None, priority=topics.Priority.REAL_TIME,
                      express=True)
IMAGE_SHAPE = (1024, 1024, 3)
ACK_FMT = struct.Struct("<qq")  # seq, receive time [ns] (CLOCK_MONOTONIC)


def summary(samples_s: list[list[float]]) -> dict[str, Any]:
    """Median, p95 over all samples and per-repetition medians, in microseconds."""
    flat = np.concatenate([np.asarray(s) for s in samples_s]) * 1e6
    return {
        "median_us": round(float(np.median(flat)), 1),
        "p95_us": round(float(np.percentile(flat, 95)), 1),
        "rep_medians_us": [round(float(np.median(np.asarray(s) * 1e6)), 1) for s in samples_s],
        "n": int(flat.size),
    }


def bench_codec(n: int, reps: int) -> dict[str, Any]:
    """encode + decode of one JointState, in process."""
    js = examples()[JointState]
    out = []
    for _ in range(reps):
        times = []
        for i in range(n):
            t0 = time.perf_counter()
            decode(encode(js, stamp=i * 1e-3, seq=i, source="sim"), JointState)
            times.append(time.perf_counter() - t0)
        out.append(times)
    return summary(out)


#: keys of the secured topology: each end publishes under its user's own prefix
SECURED_KEYS = {PING: "sim/bench_ping", PONG: "controller/bench_pong",
                ACK: "controller/bench_ack", JS_PING.key: "sim/bench_js_ping",
                JS_PONG.key: "controller/bench_js_pong"}


def _key(name: str, topology: str) -> str:
    return name if topology == "peer" else SECURED_KEYS[name]


def _topic(topic: topics.TopicSpec, topology: str) -> topics.TopicSpec:
    return replace(topic, key=_key(topic.key, topology))


def _client_config(run_id: str, user: str, port: int, topology: str,
                   cred_dir: str | None) -> BusConfig:
    if topology == "peer":
        return BusConfig.loopback(run_id, user, listen_port=0, connect_ports=(port,))
    options: dict[str, Any] = {"mode": "client"}
    if topology == "acl":
        options = Deployment(Credentials(Path(cred_dir or ""), STACK_USERS)).bus_options(user)
    return BusConfig.loopback(run_id, user, connect_ports=(port,), **options)


def run_router(port: int, run_id: str, topology: str, cred_dir: str | None) -> None:
    """The spawned router (as launch.py's session): forwards, and watches JointStates."""
    options: dict[str, Any] = {}
    if topology == "acl":
        options = Deployment(Credentials(Path(cred_dir or ""), STACK_USERS)).router_options()
        options.pop("mode")
    conf = BusConfig.loopback(run_id, "launch", listen_port=port, **options).to_zenoh()
    conf.insert_json5("mode", json.dumps("router"))  # BusConfig has no plain router
    seen = [0]

    def on_state(sample: zenoh.Sample) -> None:
        decode(sample.payload.to_bytes(), JointState)
        seen[0] += 1

    session = zenoh.open(conf)
    try:
        prefix = f"dyngrasp/{run_id}"
        subs = [session.declare_subscriber(f"{prefix}/{_key(t.key, topology)}", on_state)
                for t in (JS_PING, JS_PONG)]
        print("ready", flush=True)
        sys.stdin.read()
        for sub in subs:
            sub.undeclare()
    finally:
        session.close()


def run_peer(port: int, run_id: str, topology: str = "peer",
             cred_dir: str | None = None) -> None:
    """The spawned process: echo pings, acknowledge decoded images."""
    conf = _client_config(run_id, "controller", port, topology, cred_dir)
    with Bus(conf) as bus:
        s = bus.session
        pong = s.declare_publisher(bus.key(_key(PONG, topology)),
                                   priority=zenoh.Priority.REAL_TIME, express=True,
                                   congestion_control=zenoh.CongestionControl.BLOCK)
        ack = s.declare_publisher(bus.key(_key(ACK, topology)),
                                  priority=zenoh.Priority.REAL_TIME, express=True,
                                  congestion_control=zenoh.CongestionControl.BLOCK)
        js_pong = bus.publisher(_topic(JS_PONG, topology))
        s.declare_subscriber(bus.key(_key(PING, topology)),
                             lambda sample: pong.put(sample.payload))
        bus.subscribe(_topic(JS_PING, topology),
                      lambda env, msg: js_pong.put(msg, stamp=env.stamp))

        def on_image(env: Any, img: CameraImage) -> None:
            ack.put(ACK_FMT.pack(env.seq, time.monotonic_ns()))

        bus.subscribe(topics.IMAGE, on_image)
        print("ready", flush=True)
        sys.stdin.read()  # until the parent closes our stdin


class _Waiter:
    """One-slot mailbox set from a Zenoh callback."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.value: Any = None

    def set(self, value: Any) -> None:
        self.value = value
        self.event.set()

    def take(self, timeout: float) -> Any:
        if not self.event.wait(timeout):
            raise TimeoutError("no answer from the peer process")
        self.event.clear()
        return self.value


def _wait_match(pub: Any, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not pub.matching_status.matching:
        if time.monotonic() > deadline:
            raise TimeoutError("peer process did not subscribe")
        time.sleep(0.01)


def _spawn(role: str, port: int, run_id: str, topology: str,
           cred_dir: str | None) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "bench.transport", role, "--port", str(port),
           "--run-id", run_id, "--topology", topology]
    if cred_dir is not None:
        cmd += ["--cred-dir", cred_dir]
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            cwd=Path(__file__).resolve().parents[1])
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    return proc


def _stop(proc: subprocess.Popen[str]) -> None:
    assert proc.stdin is not None
    proc.stdin.close()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()


def bench_two_processes(n: int, n_images: int, reps: int,
                        topology: str = "peer") -> dict[str, Any]:
    """Image publish -> receive, raw 64 B and typed JointState round trips."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    run_id = f"bench-{uuid.uuid4().hex[:8]}"
    with tempfile.TemporaryDirectory(prefix="bench-zenoh-") as tmp:
        cred_dir = None
        procs = []
        if topology == "acl":
            cred_dir = str(Credentials.generate(tmp, STACK_USERS).directory)
        try:
            if topology == "peer":
                conf = BusConfig.loopback(run_id, "bench", listen_port=port)
            else:
                procs.append(_spawn("--serve-router", port, run_id, topology, cred_dir))
                conf = _client_config(run_id, "sim", port, topology, cred_dir)
            with Bus(conf) as bus:
                procs.append(_spawn("--peer", port, run_id, topology, cred_dir))
                return _measure(bus, n, n_images, reps, topology)
        finally:
            for proc in reversed(procs):
                _stop(proc)


def _measure(bus: Bus, n: int, n_images: int, reps: int,
             topology: str = "peer") -> dict[str, Any]:
    s = bus.session
    pong, ack, js_pong = _Waiter(), _Waiter(), _Waiter()
    s.declare_subscriber(bus.key(_key(PONG, topology)), lambda sample: pong.set(None))
    s.declare_subscriber(bus.key(_key(ACK, topology)), lambda sample: ack.set(
        ACK_FMT.unpack(sample.payload.to_bytes())))
    bus.subscribe(_topic(JS_PONG, topology), lambda env, msg: js_pong.set(None))
    ping = s.declare_publisher(bus.key(_key(PING, topology)),
                               priority=zenoh.Priority.REAL_TIME, express=True,
                               congestion_control=zenoh.CongestionControl.BLOCK)
    js_ping = bus.publisher(_topic(JS_PING, topology))
    image_pub = bus.publisher(topics.IMAGE)
    for pub in (ping, js_ping._pub, image_pub._pub):
        _wait_match(pub)
    time.sleep(0.5)  # let the peer's publishers be matched too

    payload = bytes(64)
    js = examples()[JointState]
    pixels = np.random.default_rng(0).integers(0, 256, IMAGE_SHAPE, dtype=np.uint8)
    image = CameraImage.from_array(pixels, encoding="bgr8", exposure_stamp=0.0,
                                   fx=800.0, fy=800.0, cx=512.0, cy=512.0)
    rtt, js_rtt, one_way, img_rtt = [], [], [], []
    for _ in range(reps):
        times: list[float] = []
        for i in range(n + 20):
            t0 = time.perf_counter()
            ping.put(payload)
            pong.take(5.0)
            if i >= 20:  # warm-up
                times.append(time.perf_counter() - t0)
        rtt.append(times)
        times = []
        for i in range(n + 20):
            t0 = time.perf_counter()
            js_ping.put(js, stamp=i * 1e-3)
            js_pong.take(5.0)
            if i >= 20:
                times.append(time.perf_counter() - t0)
        js_rtt.append(times)
        ow: list[float] = []
        rt: list[float] = []
        for i in range(n_images + 3):
            t_send = time.monotonic_ns()
            seq = image_pub.put(image, stamp=i / 30)
            got_seq, t_recv = ack.take(10.0)
            t_back = time.monotonic_ns()
            if got_seq != seq:
                raise RuntimeError(f"image ack for seq {got_seq}, expected {seq}")
            if i >= 3:
                ow.append((t_recv - t_send) * 1e-9)
                rt.append((t_back - t_send) * 1e-9)
        one_way.append(ow)
        img_rtt.append(rt)
    return {
        "ping_pong_64B_rtt": summary(rtt),
        "joint_state_typed_rtt": summary(js_rtt),
        "image_1024x1024x3_publish_to_decoded": summary(one_way),
        "image_1024x1024x3_with_ack_rtt": summary(img_rtt),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.transport", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", type=Path, help="write the summary JSON here")
    parser.add_argument("--n", type=int, default=1000,
                        help="ping-pongs per repetition (codec: 10x this)")
    parser.add_argument("--images", type=int, default=50, help="images per repetition")
    parser.add_argument("--reps", type=int, default=5, help="repetitions")
    secured = parser.add_mutually_exclusive_group()
    secured.add_argument("--acl", action="store_const", const="acl", dest="topology",
                         help="secured deployment: router with access control + auth")
    secured.add_argument("--router", action="store_const", const="router", dest="topology",
                         help="router topology without access control")
    parser.add_argument("--peer", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--serve-router", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--run-id", help=argparse.SUPPRESS)
    parser.set_defaults(topology="peer")
    parser.add_argument("--topology", help=argparse.SUPPRESS)
    parser.add_argument("--cred-dir", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.peer:
        run_peer(args.port, args.run_id, args.topology, args.cred_dir)
        return 0
    if args.serve_router:
        run_router(args.port, args.run_id, args.topology, args.cred_dir)
        return 0
    results = {"joint_state_encode_decode": bench_codec(10 * args.n, args.reps)}
    results |= bench_two_processes(args.n, args.images, args.reps, args.topology)
    report = {
        "benchmark": "transport",
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "command": " ".join(["python -m bench.transport", *(argv or sys.argv[1:])]),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                    "python": platform.python_version()},
        "targets_us": {"joint_state_encode_decode": 50.0,
                       "image_1024x1024x3_publish_to_decoded": 10000.0},
        "topology": args.topology,
        "results": results,
    }
    text = json.dumps(report, indent=2)
    print(text)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
