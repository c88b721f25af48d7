"""``python -m services.planner``: run the planner node.

On top of the options of ``services.planner.node.main`` (``--run-id``, ``--listen``,
``--connect``, ...) the online loop takes:

- ``--fault SPEC`` (repeated; grammar of ``common.faults``): the planner's kinds
  (``update_fail``, ``update_stale``, ``update_reorder``, ``update_duplicate``) are
  applied by ``services.planner.online_node``; other kinds are ignored here;
- ``--rrd-dir DIR --recording-id ID [--viewer URL]``: log each plan's funnel and each
  online update's joint curves into ``DIR/planner.rrd`` of the run's Rerun recording
  (as the sim does).
"""

from __future__ import annotations

import argparse

from common.faults import add_fault_argument, for_service
from common.recording import Recorder
from services.planner import online_node
from services.planner.node import main as node_main


def main(argv: list[str] | None = None) -> int:
    """Parse the online-loop options, hand the rest to the planner node's ``main``."""
    ap = argparse.ArgumentParser(add_help=False)
    add_fault_argument(ap)
    ap.add_argument("--rrd-dir", default=None, help="directory of the run's .rrd files")
    ap.add_argument("--recording-id", default=None, help="the run's Rerun recording id")
    ap.add_argument("--viewer", default=None, help="Rerun viewer gRPC address to stream to")
    args, rest = ap.parse_known_args(argv)
    online_node.DEFAULTS["faults"] = for_service(args.fault, "planner")
    recorder = None
    if args.rrd_dir is not None:
        recorder = Recorder("planner", args.rrd_dir, args.recording_id or "dyngrasp",
                            args.viewer)
    online_node.DEFAULTS["recorder"] = recorder
    try:
        return node_main(rest)
    finally:
        if recorder is not None:
            recorder.close()


if __name__ == "__main__":
    raise SystemExit(main())
