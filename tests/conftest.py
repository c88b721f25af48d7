"""Generic fixtures: a free loopback TCP port, a unique namespace per test, and the
expensive planner parts built once per session.

Building an ``OfflinePlanner`` compiles four CasADi/IPOPT solvers (about 5 s on two
cores); its solves are stateless (IPOPT starts cold from the given guess, so a plan is
bitwise the same on a fresh and on a used planner). One default planner is therefore
shared by every test that needs one (``offline_planner``), a variant that differs
only in options read at plan time is a copy around the same solvers
(``planner_with``), and the plans of the (6.3) poses are computed once and
handed out as deep copies (``planned``).
"""

from __future__ import annotations

import copy
import dataclasses
import socket
import uuid
from collections.abc import Callable, Iterator

import pytest

from services.planner.config import PlannerConfig
from services.planner.outcome import PlanOutcome
from services.planner.planner import OfflinePlanner

#: ``PlannerConfig`` fields that only ``OfflinePlanner.plan`` reads (no solver is built
#: from them), so a planner that differs in them may share the solvers.
PLAN_TIME_OPTIONS = frozenset({"grasp_fallback", "sign_417", "grasp_choice", "reach_select",
                               "reach_margin", "reach_stretch_m", "reach_step_deg",
                               "max_attempts", "wrist_fold_max_deg"})


@pytest.fixture
def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def namespace() -> str:
    """A run id no other test uses, so that tests never cross-talk."""
    return f"test-{uuid.uuid4().hex[:12]}"


@pytest.fixture(scope="session")
def shared_offline_planner() -> OfflinePlanner:
    """The default ``OfflinePlanner``, built once per session (use ``offline_planner``)."""
    return OfflinePlanner()


@pytest.fixture
def offline_planner(shared_offline_planner: OfflinePlanner) -> Iterator[OfflinePlanner]:
    """The shared default planner; fails the test that changed its attributes (a test
    that needs other options uses ``planner_with`` or builds its own)."""
    planner = shared_offline_planner
    before = dict(planner.__dict__)
    yield planner
    changed = sorted(k for k in before.keys() | planner.__dict__.keys()
                     if planner.__dict__.get(k) is not before.get(k))
    assert not changed, f"a test changed the shared planner's {changed}"
    assert planner.config == PlannerConfig(), "a test changed the shared planner's config"


@pytest.fixture(scope="session")
def planner_with(shared_offline_planner: OfflinePlanner) -> Callable[..., OfflinePlanner]:
    """``planner_with(**options)``: a planner that shares the default planner's solvers
    but plans with other plan-time options (``PLAN_TIME_OPTIONS``); an option that a
    solver is built from raises ``ValueError`` (such a test builds its own planner)."""

    def variant(**options: object) -> OfflinePlanner:
        solver_options = sorted(set(options) - PLAN_TIME_OPTIONS)
        if solver_options:
            raise ValueError(f"{solver_options} change the solvers: build an OfflinePlanner")
        planner = copy.copy(shared_offline_planner)
        planner.config = dataclasses.replace(shared_offline_planner.config, **options)
        return planner

    return variant


@pytest.fixture(scope="session")
def planned(shared_offline_planner: OfflinePlanner) -> Callable[[int], PlanOutcome]:
    """``planned(seed)``: the default planner's outcome for ``random_object_pose(seed)``
    from the default start state, planned once per session, returned as a deep copy
    (a test may change it freely)."""
    from models.grasp_object import random_object_pose

    cache: dict[int, PlanOutcome] = {}

    def plan(seed: int) -> PlanOutcome:
        if seed not in cache:
            cache[seed] = shared_offline_planner.plan(random_object_pose(seed))
        return copy.deepcopy(cache[seed])

    return plan


#: modules of whole-stack process episodes (about a minute each, ~1.25 cores): run
#: first, so that with ``pytest -n 2`` (make test) both workers start on them and the
#: short tests fill the gaps at the end, instead of one episode running alone last
EPISODE_MODULES = ("test_e2e.py", "test_faults.py", "test_planner_pool.py")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The episode modules first (a stable sort: the rest keep their order)."""
    items.sort(key=lambda item: item.path.name not in EPISODE_MODULES)
