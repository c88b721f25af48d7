"""Start and supervise the dyngrasp stack, run one grasp, write the results.

The services (sim, vision, estimator, planner, controller) are built issue by issue;
until the whole stack exists this entry point says so plainly and exits non-zero,
so that ``make run`` never pretends a grasp happened.
"""

from __future__ import annotations

import argparse
import sys

NOT_YET = (
    "dyngrasp: the full grasp is not implemented yet. The foundation (models, schemas, "
    "bus) is in place; the services land in later issues. See README.md."
)


def main(argv: list[str] | None = None) -> int:
    """Parse arguments and run the stack (not yet available)."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seed", type=int, default=0, help="object pose seed (Sec. 6.3)")
    parser.add_argument("--q0", choices=("a", "b"), default="a", help="start state (6.1a/b)")
    parser.add_argument("--out", default="runs/latest", help="result directory")
    parser.parse_args(argv)
    print(NOT_YET, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
