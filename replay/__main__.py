"""``python -m replay runs/<id> --service sim|vision|estimator|planner|controller``
(``--atol A --rtol R --no-pixels``): run one service against the run's recorded inputs
and compare its outputs with the recorded ones (:mod:`replay.core`); prints the first
differences, exit 0 when all agree."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from replay.core import REPLAYABLE, ReplayError, Tolerance, replay


def main(argv: list[str] | None = None) -> int:
    """Parse, replay, print; 0 reproduced, 1 not, 2 cannot replay."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path, help="a run folder of launch.py")
    p.add_argument("--service", required=True, choices=sorted(REPLAYABLE))
    p.add_argument("--atol", type=float, default=0.0,
                   help="absolute tolerance of float fields (0 with --rtol 0: bit for bit)")
    p.add_argument("--rtol", type=float, default=0.0,
                   help="relative tolerance of float fields")
    p.add_argument("--no-pixels", action="store_true",
                   help="compare the sim's images by their headers only")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    try:
        result = replay(args.run_dir, args.service,
                        Tolerance(args.atol, args.rtol, pixels=not args.no_pixels))
    except ReplayError as exc:
        print(f"cannot replay: {exc}", file=sys.stderr)
        return 2
    counts = ", ".join(f"{n} {k}" for k, n in result.compared.items())
    if result.not_recorded:
        print(f"not compared (not recorded): {', '.join(result.not_recorded)}")
    if result.ok:
        print(f"{args.service}: reproduced ({counts} messages compared)")
        return 0
    print(f"{args.service}: NOT reproduced ({counts} messages compared); first differences:")
    for d in result.differences:
        print(f"  {d}")
    return 1


if __name__ == "__main__":
    sys.exit(main())
