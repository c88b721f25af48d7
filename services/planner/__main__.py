"""``python -m services.planner``: run the planner node (offline plans and the online
update loop of Sec. 4.5).

Besides the shared service flags (``common.node.cli``):

- ``--fault SPEC`` (repeated; grammar of ``common.faults``): the planner's kinds
  (``update_fail``, ``update_stale``, ``update_reorder``, ``update_duplicate``) are
  applied by ``services.planner.online_node``; other kinds are ignored here;
- ``--rrd-dir DIR --recording-id ID [--viewer URL]``: log each plan's funnel and each
  online update's joint curves into ``DIR/planner.rrd`` of the run's Rerun recording.
"""

from __future__ import annotations

import logging
import sys

from common.node import ServiceContext, run_service, service_parser
from services.planner.node import PlannerNode

log = logging.getLogger(__name__)


def build(ctx: ServiceContext) -> PlannerNode:
    """The planner node (its solvers are built here, several seconds)."""
    node = PlannerNode(ctx.bus, recorder=ctx.recorder, faults=ctx.faults)
    log.info("planner ready (solver build %s s)", node.planner.build_time_s)
    return node


def main(argv: list[str] | None = None) -> int:
    """Parse the command line, open the bus, serve until SIGINT/SIGTERM."""
    return run_service("planner", service_parser("dyngrasp planner node"), build, argv)


if __name__ == "__main__":
    sys.exit(main())
