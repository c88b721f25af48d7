"""``python -m services.planner``: run the planner node (offline plans and the online
update loop of Sec. 4.5).

Besides the shared service flags (``common.node.cli``):

- ``--fault SPEC`` (repeated; grammar of ``common.faults``): the planner's kinds
  (``update_fail``, ``update_stale``, ``update_reorder``, ``update_duplicate``) are
  applied by ``services.planner.online_node``; other kinds are ignored here;
- ``--rrd-dir DIR --recording-id ID [--viewer URL]``: log each plan's funnel and each
  online update's joint curves into ``DIR/planner.rrd`` of the run's Rerun recording;
- ``--realism JSON``: with ``object.online_updates`` off the online loop publishes no
  updates (the offline plan only; heartbeat ``online_updates_enabled`` 0). Without
  ``--realism`` the online updates stay on: the services' default profile
  (``Realism.ideal()``) has every switch off, this one included, but the planner
  without a profile is the planner of the thesis, with its online updates.
"""

from __future__ import annotations

import argparse
import logging
import sys

from common.node import ServiceContext, run_service, service_parser
from services.planner.node import PlannerNode

log = logging.getLogger(__name__)


def online_updates_on(args: argparse.Namespace, argv: list[str]) -> bool:
    """Whether the online loop streams updates: the profile's ``object.online_updates``
    when ``--realism`` was given, else on (module docstring)."""
    given = any(a == "--realism" or a.startswith("--realism=") for a in argv)
    return bool(args.realism.object.online_updates) if given else True


def main(argv: list[str] | None = None) -> int:
    """Parse the command line, open the bus, serve until SIGINT/SIGTERM."""
    words = list(sys.argv[1:] if argv is None else argv)

    def build(ctx: ServiceContext) -> PlannerNode:
        """The planner node (its solvers are built here, several seconds)."""
        node = PlannerNode(ctx.bus, recorder=ctx.recorder, faults=ctx.faults)
        if node.online is not None:
            node.online.set_enabled(online_updates_on(ctx.args, words))
            if not node.online.enabled:
                log.info("online updates off (realism object.online_updates): "
                         "the offline plan only")
        log.info("planner ready (solver build %s s)", node.planner.build_time_s)
        return node

    return run_service("planner", service_parser("dyngrasp planner node"), build, words)


if __name__ == "__main__":
    sys.exit(main())
