"""``python -m services.controller``: run the controller service."""

from __future__ import annotations

import argparse
import sys

from common.bus import open_control_link
from common.node import ServiceContext, run_service, service_parser, sync_config
from services.controller.core import ControllerCore
from services.controller.node import ControllerNode


def build(ctx: ServiceContext) -> ControllerNode:
    """The controller node of the parsed command line (the realism profile's robot part
    decides the inner-loop model and the friction compensation)."""
    core = ControllerCore.from_realism(ctx.args.realism.robot,
                                       flexible_joints=ctx.args.flexible_joints)
    # the direct sim <-> controller link (common.bus.control_link), None without
    link = open_control_link(ctx.args, "controller", ctx.cleanups)
    return ControllerNode(ctx.bus, core, recorder=ctx.recorder, sync=sync_config(ctx.args),
                          link=link)


def parser() -> argparse.ArgumentParser:
    """The service's command line (the shared flags and its own)."""
    p = service_parser("dyngrasp controller service")
    p.add_argument("--flexible-joints", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    """Parse the command line, open the bus, serve until SIGINT/SIGTERM."""
    return run_service("controller", parser(), build, argv)


if __name__ == "__main__":
    sys.exit(main())
