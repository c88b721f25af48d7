"""Cost of recording the run's messages (issue 19, launcher/message_log.py).

``python -m bench.message_log [--recording runs/<id>/messages.dgrec] [--repeats 5]
--json PATH``

Feeds the frames of a recorded run (default: the replay fixture of the tests) through
:class:`launcher.message_log.MessageRecorder` as a Zenoh session would (its callback,
its writer thread, a file in a temporary folder) and reports the wall time per message
(median and p95 over the repeats of the whole batch), the bytes written, and what that
makes for a whole episode of a given message count (``--episode-messages``, default:
the count of the recording fed).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from launcher.message_log import MessageRecorder, read_messages

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "replay" / "messages.dgrec.gz"


class _Session:
    """Stands in for a Zenoh session: keeps the recorder's callback."""

    def __init__(self) -> None:
        self.callback = None

    def declare_subscriber(self, _key, callback):
        self.callback = callback
        return SimpleNamespace(undeclare=lambda: None)


def _sample(key: str, frame: bytes) -> SimpleNamespace:
    return SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda: frame))


def measure(frames: list[tuple[str, bytes]], repeats: int) -> dict:
    """Wall time [s] per batch of ``frames`` through a recorder, per repeat."""
    samples = [_sample("dyngrasp/bench/" + k, f) for k, f in frames]
    walls, written = [], 0
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            session = _Session()
            rec = MessageRecorder(session, "dyngrasp/bench/", Path(tmp) / "m.dgrec")
            t0 = time.perf_counter()
            for s in samples:
                session.callback(s)
            rec.close()  # waits until everything is written
            walls.append(time.perf_counter() - t0)
            written = (Path(tmp) / "m.dgrec").stat().st_size
    return {"walls_s": walls, "bytes_written": written}


def main(argv: list[str] | None = None) -> int:
    """Measure, print and write the report."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", type=Path, default=FIXTURE)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--episode-messages", type=int, default=None)
    ap.add_argument("--json", required=True)
    args = ap.parse_args(argv)
    frames = [(m.key, m.frame) for m in read_messages(args.recording, decode_messages=False)]
    out = measure(frames, args.repeats)
    per = np.asarray(out["walls_s"]) / len(frames) * 1e6
    n_episode = args.episode_messages or len(frames)
    report = {"recording": str(args.recording), "messages": len(frames),
              "repeats": args.repeats, "bytes_written": out["bytes_written"],
              "us_per_message": {"median": float(np.median(per)),
                                 "p95": float(np.percentile(per, 95))},
              "episode_messages": n_episode,
              "episode_recording_s": float(np.median(per)) * n_episode * 1e-6}
    print(f"{len(frames)} messages, {out['bytes_written'] / 1e6:.2f} MB: "
          f"{report['us_per_message']['median']:.1f} us per message (median, p95 "
          f"{report['us_per_message']['p95']:.1f}); an episode of {n_episode} messages: "
          f"{report['episode_recording_s']:.2f} s")
    Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
