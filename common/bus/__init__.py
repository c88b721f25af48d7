"""The bus of the stack: Zenoh sessions from a small config, namespaced typed pub/sub
and queries, access control, and an in-memory twin for node tests.

- :mod:`common.bus.config`: :class:`BusConfig` (namespace, endpoints, mode);
- :mod:`common.bus.security`: credentials, the secured deployment, its CLI options;
- :mod:`common.bus.control_link`: the direct sim <-> controller link (issue 15);
- :mod:`common.bus.endpoints`: typed publisher, subscription, queryable, counters;
- :mod:`common.bus.session`: :class:`Bus`, the Zenoh session;
- :mod:`common.bus.protocol`: :class:`BusLike`, what nodes use of a bus;
- :mod:`common.bus.memory`: :class:`MemoryBus`, the same contract in-process.
"""

from common.bus.config import BusConfig
from common.bus.control_link import ControlLink, control_link_config, open_control_link
from common.bus.endpoints import Publisher, Queryable, Subscription, TopicCounters
from common.bus.memory import MemoryBus, MemoryNetwork
from common.bus.protocol import BusLike
from common.bus.security import (
    DEFAULT_ACCESS_CONTROL,
    STACK_USERS,
    Credentials,
    Deployment,
    add_deployment_arguments,
    deployment_options,
    stack_deployment,
)
from common.bus.session import Bus
from common.errors import BusConfigError, BusError, QueryError

__all__ = [
    "DEFAULT_ACCESS_CONTROL", "STACK_USERS", "Bus", "BusConfig", "BusConfigError",
    "BusError", "BusLike", "ControlLink", "Credentials", "Deployment", "MemoryBus", "MemoryNetwork",
    "Publisher", "QueryError", "Queryable", "Subscription", "TopicCounters",
    "add_deployment_arguments", "control_link_config", "deployment_options",
    "open_control_link", "stack_deployment",
]
