"""``python -m services.planner``: run the planner node (offline plans and the online
update loop of Sec. 4.5).

Besides the shared service flags (``common.node.cli``):

- ``--fault SPEC`` (repeated; grammar of ``common.faults``): the planner's kinds
  (``update_fail``, ``update_stale``, ``update_reorder``, ``update_duplicate``) are
  applied by ``services.planner.online_node``; other kinds are ignored here;
- ``--rrd-dir DIR --recording-id ID [--viewer URL]``: log each plan's funnel and each
  online update's joint curves into ``DIR/planner.rrd`` of the run's Rerun recording;
- ``--realism JSON``: with ``object.online_updates`` off the online loop publishes no
  updates (the offline plan only; heartbeat ``online_updates_enabled`` 0). The
  services' default profile (``Realism.ideal()``) keeps them on, as the thesis does;
- ``--moving-target``: the problems built for a moving object (issue 17,
  ``PlannerConfig.moving()``): a request or an estimate with a velocity is
  planned and updated for the pose it predicts at the grasp time.
"""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import replace

from common.node import ServiceContext, run_service, service_parser, sync_config
from services.planner.config import PlannerConfig
from services.planner.node import PlannerNode
from services.planner.planner import OfflinePlanner

log = logging.getLogger(__name__)


def online_updates_on(args: argparse.Namespace) -> bool:
    """Whether the online loop streams updates: the profile's ``object.online_updates``."""
    return bool(args.realism.object.online_updates)


def build(ctx: ServiceContext) -> PlannerNode:
    """The planner node of the parsed command line (its solvers are built here, several
    seconds)."""
    planner = OfflinePlanner(PlannerConfig.moving() if ctx.args.moving_target
                             else PlannerConfig())
    node = PlannerNode(ctx.bus, planner=planner, recorder=ctx.recorder, faults=ctx.faults,
                       sync=sync_config(ctx.args))
    if node.online is not None:
        node.online.set_enabled(online_updates_on(ctx.args))
        if ctx.args.swing_updates:
            up = node.online.updater
            up.config = replace(up.config, swing_updates=True)
        if not node.online.enabled:
            log.info("online updates off (realism object.online_updates): "
                     "the offline plan only")
    log.info("planner ready (solver build %s s)", node.planner.build_time_s)
    return node


def parser() -> argparse.ArgumentParser:
    """The service's command line: the shared flags and ``--moving-target``."""
    p = service_parser("dyngrasp planner node")
    p.add_argument("--moving-target", action="store_true",
                   help="plan for a moving object (issue 17): aim at the predicted pose")
    p.add_argument("--swing-updates", action="store_true",
                   help="with --moving-target: also update segment 2 while it runs "
                        "(services.planner.online.swing; off: the thesis' schedule)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Parse the command line, open the bus, serve until SIGINT/SIGTERM."""
    return run_service("planner", parser(), build, list(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    sys.exit(main())
