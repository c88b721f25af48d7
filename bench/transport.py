"""Transport benchmark: message codec, image and ping-pong latency between two processes.

``python -m bench.transport --json PATH [--n N] [--images M] [--reps R]``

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
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from common.bus import Bus, BusConfig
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


def run_peer(port: int, run_id: str) -> None:
    """The spawned process: echo pings, acknowledge decoded images."""
    conf = BusConfig.loopback(run_id, "bench-peer", listen_port=0, connect_ports=(port,))
    with Bus(conf) as bus:
        s = bus.session
        pong = s.declare_publisher(bus.key(PONG), priority=zenoh.Priority.REAL_TIME,
                                   express=True,
                                   congestion_control=zenoh.CongestionControl.BLOCK)
        ack = s.declare_publisher(bus.key(ACK), priority=zenoh.Priority.REAL_TIME,
                                  express=True,
                                  congestion_control=zenoh.CongestionControl.BLOCK)
        js_pong = bus.publisher(JS_PONG)
        s.declare_subscriber(bus.key(PING), lambda sample: pong.put(sample.payload))
        bus.subscribe(JS_PING, lambda env, msg: js_pong.put(msg, stamp=env.stamp))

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


def bench_two_processes(n: int, n_images: int, reps: int) -> dict[str, Any]:
    """Image publish -> receive, raw 64 B and typed JointState round trips."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    run_id = f"bench-{uuid.uuid4().hex[:8]}"
    with Bus(BusConfig.loopback(run_id, "bench", listen_port=port)) as bus:
        peer = subprocess.Popen(
            [sys.executable, "-m", "bench.transport", "--peer", "--port", str(port),
             "--run-id", run_id],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
            cwd=Path(__file__).resolve().parents[1],
        )
        try:
            assert peer.stdout is not None and peer.stdout.readline().strip() == "ready"
            return _measure(bus, n, n_images, reps)
        finally:
            assert peer.stdin is not None
            peer.stdin.close()
            try:
                peer.wait(timeout=10)
            except subprocess.TimeoutExpired:
                peer.kill()


def _measure(bus: Bus, n: int, n_images: int, reps: int) -> dict[str, Any]:
    s = bus.session
    pong, ack, js_pong = _Waiter(), _Waiter(), _Waiter()
    s.declare_subscriber(bus.key(PONG), lambda sample: pong.set(None))
    s.declare_subscriber(bus.key(ACK), lambda sample: ack.set(
        ACK_FMT.unpack(sample.payload.to_bytes())))
    bus.subscribe(JS_PONG, lambda env, msg: js_pong.set(None))
    ping = s.declare_publisher(bus.key(PING), priority=zenoh.Priority.REAL_TIME, express=True,
                               congestion_control=zenoh.CongestionControl.BLOCK)
    js_ping = bus.publisher(JS_PING)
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
    parser.add_argument("--peer", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--run-id", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.peer:
        run_peer(args.port, args.run_id)
        return 0
    results = {"joint_state_encode_decode": bench_codec(10 * args.n, args.reps)}
    results |= bench_two_processes(args.n, args.images, args.reps)
    report = {
        "benchmark": "transport",
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "command": " ".join(["python -m bench.transport", *(argv or sys.argv[1:])]),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                    "python": platform.python_version()},
        "targets_us": {"joint_state_encode_decode": 50.0,
                       "image_1024x1024x3_publish_to_decoded": 10000.0},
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
