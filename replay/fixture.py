"""``python -m replay.fixture``: regenerate the CI fixture of the replay tests.

One deterministic-lockstep episode (``launch.py --q0 a --seed 8101``, the default
profile, no recording) is run; its recording is cut to the first ``--cut`` seconds of
sim time of the episode (the offline plan and the first online updates) and written to
``tests/fixtures/replay/messages.dgrec.gz``, with the services' command lines (without
the run's bus and credentials) in ``services.json``. The replay compares the outputs
kept there (``replay.core``, cut recordings). Run it when a change of a service's
behaviour is intended, and commit the two files.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from launcher.message_log import read_messages, write_messages
from replay.core import without_deployment

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "replay"
#: what the fixture keeps: the services' topics (heartbeats and the truth left out)
KEPT = ("sim/joint_state", "sim/image", "sim/clock", "vision/camera_pose",
        "estimator/object_pose", "launch/progress", "planner/plan", "planner/update",
        "planner/progress", "controller/torque", "controller/revision_ack")


def main(argv: list[str] | None = None) -> int:
    """Run the episode, cut and write the fixture."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cut", type=float, default=0.6, help="[s sim] of the episode kept")
    ap.add_argument("--seed", type=int, default=8101)
    ap.add_argument("--out", type=Path, default=FIXTURE)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="dyngrasp-fixture-") as tmp:
        result = Path(tmp) / "run" / "result.json"
        subprocess.run([sys.executable, "launch.py", "--q0", "a", "--seed", str(args.seed),
                        "--no-rrd", "--result", str(result)], cwd=ROOT, check=False)
        run_dir = result.parent
        kept = [m for m in read_messages(run_dir / "messages.dgrec")
                if m.key in KEPT and m.envelope is not None
                and m.envelope.stamp <= args.cut + 1e-9]
        table = json.loads((run_dir / "services.json").read_text())
    args.out.mkdir(parents=True, exist_ok=True)
    write_messages(args.out / "messages.dgrec.gz", kept)
    for row in table:
        row["args"] = without_deployment(row["args"])
    (args.out / "services.json").write_text(json.dumps(table, indent=1))
    print(f"{len(kept)} messages up to {args.cut:g} s into {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
