"""The Rerun viewer of ``--viewer``."""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from launcher.errors import LaunchError

log = logging.getLogger(__name__)


def has_display() -> bool:
    """Whether there is a display a native viewer window could open on."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def start_viewer(port: int) -> tuple[subprocess.Popen, str]:
    """The Rerun viewer for ``--viewer``: the native viewer when there is a display, else
    a headless gRPC server (connect a viewer later with ``rerun --connect URL``). Returns
    the process and the URL the recorders stream to."""
    rerun = Path(sys.executable).with_name("rerun")
    headless = not has_display()
    cmd = [str(rerun), "--port", str(port)] + (["--serve-grpc"] if headless else [])
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:  # wait until it listens
        if proc.poll() is not None:
            raise LaunchError(f"the Rerun viewer exited at once ({' '.join(cmd)})")
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                break
        time.sleep(0.1)
    else:
        proc.kill()
        raise LaunchError(f"the Rerun viewer did not listen on port {port} within 20 s")
    log.info("Rerun %s at %s%s", "server" if headless else "viewer", url,
             f" (no display: connect with `rerun --connect {url}`)" if headless else "")
    return proc, url


def stop_viewer(proc: subprocess.Popen, grace: float = 10.0) -> None:
    """End the viewer started by :func:`start_viewer` and everything it started: the
    ``rerun`` entry point is a Python wrapper that runs the viewer binary as its child,
    so terminating the wrapper alone left the binary running; the process group (its
    own session) is signalled, then killed after ``grace`` [s]."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            continue
        deadline = time.monotonic() + grace  # the wrapper is gone: wait for its child
        while time.monotonic() < deadline:
            try:
                os.killpg(proc.pid, 0)
            except ProcessLookupError:
                return
            time.sleep(0.05)
