"""The stack on two hosts: two network namespaces joined by a veth pair, Zenoh over TCP.

Host B (namespace ``b``, 10.x.y.2) runs launch.py's role -- the Zenoh router with the
shipped access control -- and the controller service; host A (namespace ``a``,
10.x.y.1) runs the sim service. Both services are clients of the router across the
veth (``--allow-remote --zenoh-mode client --zenoh-auth ...``, as docs/deployment.md
describes). The lockstep sim only advances fast when the controller's torque for each
step crosses back, so its ``torque_accepted`` counter proves the loop runs across the
link both ways; a session in namespace ``a`` without credentials is refused.

Skipped, with the reason, where network namespaces cannot be created (not root,
no ``ip``, or a container without CAP_SYS_ADMIN).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from common.bus import Credentials, Deployment
from tests.processes import stop_process

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable

pytestmark = pytest.mark.timeout(120)

# launch.py's role on host B: the router; reports what it saw as one JSON line
ROUTER = r"""
import json, sys, threading, time
from common.bus import Bus, BusConfig, Credentials, Deployment
from schemas import topics
endpoint, run_id, cred_dir = sys.argv[1:4]
dep = Deployment(Credentials(__import__("pathlib").Path(cred_dir),
                             ("launch", "sim", "controller", "vision", "estimator", "planner")))
statuses, states = {}, []
with Bus(BusConfig(run_id=run_id, source="launch", listen=(endpoint,), allow_remote=True,
                   **dep.router_options())) as bus:
    bus.subscribe(topics.STATUS, lambda e, s: statuses.__setitem__(s.service, dict(s.counters)))
    bus.subscribe(topics.JOINT_STATE, lambda e, m: states.append(e.stamp))
    print("ready", flush=True)
    deadline = time.monotonic() + float(sys.argv[4])
    def done():
        return statuses.get("sim", {}).get("torque_accepted", 0) > 200 and "controller" in statuses
    while time.monotonic() < deadline and not done():
        time.sleep(0.05)
    print(json.dumps({"statuses": statuses, "n_states": len(states),
                      "last_stamp": states[-1] if states else None}), flush=True)
"""

# a session on host A without credentials: can it reach the router?
STRAY = r"""
import sys
from common.bus import Bus, BusConfig, BusError
try:
    Bus(BusConfig(run_id=sys.argv[2], source="stray", connect=(sys.argv[1],), mode="client",
                  allow_remote=True)).close()
    print("connected")
except BusError as exc:
    print("refused", exc)
"""


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)


def _netns_exec(ns: str, *cmd: str) -> list[str]:
    return ["ip", "netns", "exec", ns, *cmd]


@pytest.fixture
def two_hosts():
    """Namespaces a (10.x.y.1) and b (10.x.y.2) joined by a veth pair; removed after."""
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command (iproute2): cannot create network namespaces")
    tag = uuid.uuid4().hex[:6]
    ns_a, ns_b = f"dg{tag}a", f"dg{tag}b"
    veth_a, veth_b = f"vdg{tag}a", f"vdg{tag}b"  # <= 15 characters
    octets = bytes.fromhex(tag)
    subnet = f"10.{200 + octets[0] % 50}.{octets[1]}"
    made: list[str] = []
    try:
        res = _ip("netns", "add", ns_a)
        if res.returncode != 0:
            msg = res.stderr.strip()
            if "ermission" in msg or "not permitted" in msg:
                pytest.skip(f"creating network namespaces is not permitted here: {msg}")
            pytest.fail(f"ip netns add failed: {msg}")
        made.append(ns_a)
        steps = [
            ("netns", "add", ns_b),
            ("link", "add", veth_a, "type", "veth", "peer", "name", veth_b),
            ("link", "set", veth_a, "netns", ns_a),
            ("link", "set", veth_b, "netns", ns_b),
            ("-n", ns_a, "addr", "add", f"{subnet}.1/30", "dev", veth_a),
            ("-n", ns_b, "addr", "add", f"{subnet}.2/30", "dev", veth_b),
            ("-n", ns_a, "link", "set", veth_a, "up"),
            ("-n", ns_b, "link", "set", veth_b, "up"),
            ("-n", ns_a, "link", "set", "lo", "up"),
            ("-n", ns_b, "link", "set", "lo", "up"),
        ]
        for step in steps:
            res = _ip(*step)
            assert res.returncode == 0, f"ip {' '.join(step)}: {res.stderr}"
            if step[:2] == ("netns", "add"):
                made.append(step[2])
        yield ns_a, ns_b, f"{subnet}.1", f"{subnet}.2"
    finally:
        for ns in made:
            _ip("netns", "del", ns)  # takes its end of the veth pair with it
        _ip("link", "del", veth_a)  # in case it never moved into its namespace


def test_stack_split_over_two_namespaces(two_hosts, tmp_path: Path) -> None:
    ns_a, ns_b, addr_a, addr_b = two_hosts
    run_id = f"netns-{uuid.uuid4().hex[:8]}"
    port = 17447
    router_ep = f"tcp/{addr_b}:{port}"
    dep = Deployment(Credentials.generate(tmp_path / "zenoh"))
    procs: list[subprocess.Popen[str]] = []
    logs = {name: (tmp_path / f"{name}.log").open("w") for name in ("sim", "controller")}
    try:
        router = subprocess.Popen(
            _netns_exec(ns_b, PY, "-c", ROUTER, router_ep, run_id,
                        str(dep.credentials.directory), "60"),
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(router)
        assert router.stdout is not None and router.stdout.readline().strip() == "ready", (
            router.stderr.read() if router.stderr else "")
        common = ("--run-id", run_id, "--connect", router_ep, "--allow-remote")
        procs.append(subprocess.Popen(
            _netns_exec(ns_a, PY, "-m", "services.sim", *common, *dep.cli_args("sim"),
                        "--camera-rate", "0", "--camera-scale", "0.25", "--renderer", "tiny"),
            cwd=ROOT, stdout=logs["sim"], stderr=subprocess.STDOUT, text=True))
        procs.append(subprocess.Popen(
            _netns_exec(ns_b, PY, "-m", "services.controller", *common,
                        *dep.cli_args("controller")),
            cwd=ROOT, stdout=logs["controller"], stderr=subprocess.STDOUT, text=True))
        stray = subprocess.run(_netns_exec(ns_a, PY, "-c", STRAY, router_ep, run_id),
                               cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert stray.stdout.startswith("refused"), stray.stdout + stray.stderr
        out, err = router.communicate(timeout=90)
        report = json.loads(out.strip().splitlines()[-1])
        sim = report["statuses"].get("sim", {})
        detail = (f"{report}\n{err[-1500:]}\nsim log:\n{(tmp_path / 'sim.log').read_text()[-1500:]}"
                  f"\ncontroller log:\n{(tmp_path / 'controller.log').read_text()[-1500:]}")
        assert "controller" in report["statuses"], detail
        assert sim.get("torque_accepted", 0) > 200, detail  # B -> A: torques
        assert report["n_states"] > 200 and report["last_stamp"] > 0.2, detail  # A -> B
    finally:
        for proc in reversed(procs):
            stop_process(proc)
        for f in logs.values():
            f.close()
