"""The planner pool across two hosts (issue 16, item 4): throughput of the offline study
with one worker on host A against one on A plus one on host B, the hosts being two
network namespaces joined by a veth pair (docs/deployment.md, "The two-namespace test").

``python -m bench.pool_netns --n 12 --seed 1000 --rounds 2 --json F`` (as root): each
round runs ``bench.offline_planning --n N --seed S --q0 a`` inside namespace A twice,
alternating: ``--workers 1`` (the local worker only), and ``--workers 1
--remote-workers 1 --listen tcp/<A>:<port> --pool-id P`` with a planner service started
in namespace B as another host would start it (``python -m services.planner --run-id
P-r0 --connect tcp/<A>:<port> --listen tcp/<B>:0 --allow-remote``, once the pool
listens). Printed and written: every run's ``throughput_poses_per_s`` (the pool's clock
starts after every worker built its planners), which worker answered each pose, and
the ratio two hosts / one host per round. Both namespaces share this machine's cores:
the figure shows what the network path costs, not what a second machine adds.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
import uuid
from collections import Counter
from pathlib import Path

from bench.report import emit

__all__ = ["main", "two_namespaces"]

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
PORT = 17461  # the pool's listening port in namespace A

# run in namespace B: wait until the pool listens, then become the planner service
WAIT_THEN_PLAN = r"""
import os, socket, sys, time
host, port = sys.argv[1], int(sys.argv[2])
deadline = time.monotonic() + 600.0
while time.monotonic() < deadline:
    with socket.socket() as s:
        s.settimeout(1.0)
        if s.connect_ex((host, port)) == 0:
            break
    time.sleep(0.5)
os.execv(sys.executable, [sys.executable, "-m", "services.planner", *sys.argv[3:]])
"""


class NetnsError(RuntimeError):
    """The namespaces could not be made (not root, no iproute2)."""


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)


class two_namespaces:  # noqa: N801 (a context manager used like a function)
    """Namespaces A (10.x.y.1) and B (10.x.y.2) joined by a veth pair, removed on exit;
    ``(ns_a, ns_b, addr_a, addr_b)`` on entry."""

    def __enter__(self) -> tuple[str, str, str, str]:
        if shutil.which("ip") is None:
            raise NetnsError("no `ip` command (iproute2)")
        tag = uuid.uuid4().hex[:6]
        self.ns = (f"dp{tag}a", f"dp{tag}b")
        self.veth = (f"vdp{tag}a", f"vdp{tag}b")
        octets = bytes.fromhex(tag)
        subnet = f"10.{200 + octets[0] % 50}.{octets[1]}"
        (a, b), (va, vb) = self.ns, self.veth
        steps = [("netns", "add", a), ("netns", "add", b),
                 ("link", "add", va, "type", "veth", "peer", "name", vb),
                 ("link", "set", va, "netns", a), ("link", "set", vb, "netns", b),
                 ("-n", a, "addr", "add", f"{subnet}.1/30", "dev", va),
                 ("-n", b, "addr", "add", f"{subnet}.2/30", "dev", vb),
                 ("-n", a, "link", "set", va, "up"), ("-n", b, "link", "set", vb, "up"),
                 ("-n", a, "link", "set", "lo", "up"), ("-n", b, "link", "set", "lo", "up")]
        for step in steps:
            res = _ip(*step)
            if res.returncode != 0:
                self.__exit__()
                raise NetnsError(f"ip {' '.join(step)}: {res.stderr.strip()}")
        return a, b, f"{subnet}.1", f"{subnet}.2"

    def __exit__(self, *exc: object) -> None:
        for ns in self.ns:
            _ip("netns", "del", ns)
        _ip("link", "del", self.veth[0])


def _study(ns: str, args: argparse.Namespace, out: Path, extra: list[str]) -> dict:
    """One bench.offline_planning run inside namespace ``ns``; its JSON."""
    cmd = ["ip", "netns", "exec", ns, PY, "-m", "bench.offline_planning", "--n", str(args.n),
           "--seed", str(args.seed), "--q0", "a", "--json", str(out), *extra]
    subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL, timeout=3600)
    return json.loads(out.read_text())


def _figures(result: dict) -> dict:
    return {"throughput_poses_per_s": result["throughput_poses_per_s"],
            "startup_s": result["startup_s"], "n": result["n"],
            "all_solved_rate": result.get("all_solved_rate"),
            "answered_by": dict(Counter(r.get("worker") for r in result["rows"]))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=12)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--work", type=Path, default=None, help="folder of the runs' files")
    args = ap.parse_args(argv)
    work = args.work or args.json.with_suffix("")
    work.mkdir(parents=True, exist_ok=True)
    rounds = []
    try:
        with two_namespaces() as (ns_a, ns_b, addr_a, addr_b):
            for k in range(args.rounds):
                one = _figures(_study(ns_a, args, work / f"one_host_r{k}.json", ["--workers", "1"]))
                pool_id = f"pn{uuid.uuid4().hex[:6]}"
                remote = subprocess.Popen(
                    ["ip", "netns", "exec", ns_b, PY, "-c", WAIT_THEN_PLAN, addr_a, str(PORT),
                     "--run-id", f"{pool_id}-r0", "--connect", f"tcp/{addr_a}:{PORT}",
                     "--listen", f"tcp/{addr_b}:0", "--allow-remote"], cwd=ROOT,
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                try:
                    two = _figures(_study(ns_a, args, work / f"two_hosts_r{k}.json", [
                        "--workers", "1", "--remote-workers", "1", "--listen",
                        f"tcp/{addr_a}:{PORT}", "--pool-id", pool_id]))
                finally:
                    remote.terminate()
                    try:
                        remote.wait(20)
                    except subprocess.TimeoutExpired:
                        remote.kill()
                ratio = two["throughput_poses_per_s"] / one["throughput_poses_per_s"]
                rounds.append({"round": k, "one_host": one, "two_hosts": two, "ratio": ratio})
                print(f"round {k}: one host {one['throughput_poses_per_s']:.3f} poses/s, "
                      f"two hosts {two['throughput_poses_per_s']:.3f} poses/s, ratio "
                      f"{ratio:.2f}", flush=True)
                time.sleep(1.0)
    except NetnsError as exc:
        print(f"bench.pool_netns: cannot make the namespaces: {exc}", file=sys.stderr)
        return 2
    emit({"n": args.n, "seed": args.seed, "rounds": rounds}, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
