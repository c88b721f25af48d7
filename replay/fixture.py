"""``python -m replay.fixture``: regenerate the CI fixture of the replay tests.

One deterministic-lockstep episode (``launch.py --q0 a --seed 8101 --record-images``,
the default profile, no Rerun recording) is run; its recording is cut to the first
``--cut`` seconds of sim time of the episode (the offline plan and the first online
updates), the pixels of the camera images kept for the first ``--image-frames`` frames
only (a frame is 3 MB; the vision replay takes those), and written to
``tests/fixtures/replay/messages.dgrec.gz``, with the services' command lines (without
the run's bus and credentials) in ``services.json`` and the machine's CPU in
``machine.json`` (a replay is bit for bit on that machine only, :func:`machine`). The
replay compares the outputs kept there (``replay.core``, cut recordings). Run it when a
change of a service's behaviour is intended, and commit the three files.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

from launcher.message_log import RecordedMessage, read_messages, strip_pixels, write_messages
from replay.core import without_deployment
from schemas import topics

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "replay"
#: what the fixture keeps: the services' topics and the launcher's queries (heartbeats
#: left out)
KEPT = ("sim/joint_state", "sim/image", "sim/clock", "sim/truth", "sim/unsafe",
        "vision/camera_pose", "launch/halt", "controller/finger_velocity",
        "estimator/object_pose", "launch/progress", "planner/plan", "planner/update",
        "planner/progress", "controller/torque", "controller/revision_ack",
        *(q + topics.QUERY_REPLY_SUFFIX for q in topics.QUERIES), *topics.QUERIES)


def machine() -> dict[str, str]:
    """What decides the last digits of a replay: the CPU (its model and vector units,
    which pick the BLAS and renderer kernels) and the processor type."""
    model, flags = "", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            name, _, value = line.partition(":")
            if name.strip() == "model name" and not model:
                model = value.strip()
            elif name.strip() == "flags" and not flags:
                flags = set(value.split())
    except OSError:
        pass
    vector = [f for f in ("sse4_2", "avx", "avx2", "fma", "avx512f") if f in flags]
    return {"cpu": model, "vector_units": " ".join(vector), "arch": platform.machine(),
            "openblas_coretype": os.environ.get("OPENBLAS_CORETYPE", "")}


def _sent_at(m: RecordedMessage) -> float:
    """[s sim] when the message went out: an image's release, else its stamp (an image
    released after the cut comes from steps the cut recording does not hold)."""
    if m.key == topics.IMAGE.key:
        release = m.message.header.release_stamp if m.message is not None else None
        if release is not None:
            return release
    return m.envelope.stamp


def _images_cut(messages: list[RecordedMessage], n_frames: int) -> list[RecordedMessage]:
    """``messages`` with the pixels of every image after the first ``n_frames`` left out."""
    out, seen = [], 0
    for m in messages:
        if m.key == topics.IMAGE.key and not m.pixels_left_out:
            seen += 1
            if seen > n_frames:
                m = RecordedMessage(m.key, m.envelope, None, strip_pixels(m.frame), True)
        out.append(m)
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the episode, cut and write the fixture."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cut", type=float, default=0.6, help="[s sim] of the episode kept")
    ap.add_argument("--seed", type=int, default=8101)
    ap.add_argument("--image-frames", type=int, default=2,
                    help="the first frames whose pixels are kept")
    ap.add_argument("--out", type=Path, default=FIXTURE)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="dyngrasp-fixture-") as tmp:
        result = Path(tmp) / "run" / "result.json"
        subprocess.run([sys.executable, "launch.py", "--q0", "a", "--seed", str(args.seed),
                        "--no-rrd", "--record-images", "--result", str(result)], cwd=ROOT,
                       check=False)
        run_dir = result.parent
        kept = [m for m in read_messages(run_dir / "messages.dgrec")
                if m.key in KEPT and m.envelope is not None
                and _sent_at(m) <= args.cut + 1e-9]
        kept = _images_cut(kept, args.image_frames)
        table = json.loads((run_dir / "services.json").read_text())
    args.out.mkdir(parents=True, exist_ok=True)
    write_messages(args.out / "messages.dgrec.gz", kept)
    for row in table:
        row["args"] = without_deployment(row["args"])
    (args.out / "services.json").write_text(json.dumps(table, indent=1))
    (args.out / "machine.json").write_text(json.dumps(machine(), indent=1) + "\n")
    print(f"{len(kept)} messages up to {args.cut:g} s into {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
