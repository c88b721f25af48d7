"""One skeleton for every service's node: shared flags, lifecycle, heartbeat.

- :mod:`common.node.cli`: the shared command line (:func:`service_parser`);
- :mod:`common.node.lifecycle`: :func:`run_service`, the common ``main``;
- :mod:`common.node.heartbeat`: :class:`Heartbeat`, the throttled status publisher.
"""

from common.node.cli import bus_config, service_parser, sync_config
from common.node.heartbeat import Heartbeat, subscription_counters
from common.node.lifecycle import ServiceContext, ServiceNode, WaitingNode, run_service

__all__ = ["Heartbeat", "ServiceContext", "ServiceNode", "WaitingNode", "bus_config",
           "run_service", "service_parser", "subscription_counters", "sync_config"]
