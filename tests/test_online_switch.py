"""The online-update switch of the realism profile (issue 13, object.online_updates):
off, the planner node makes its offline plan and publishes no trajectory update, and its
heartbeat says so. Over real Zenoh with a mocked estimator and controller."""

from __future__ import annotations

import numpy as np

from common.bus import Bus, BusConfig
from common.node.cli import service_parser
from models.realism import Realism
from schemas import topics
from schemas.perception import ObjectPoseEstimate
from schemas.planning import Plan, TrajectoryUpdate
from services.planner.__main__ import online_updates_on
from services.planner.node import PlannerNode
from tests.test_online_node import _offline_plan, _pose, _wait_for_planner
from tests.waiting import OnlineLoopProbe, wait_until


def test_with_online_updates_off_only_the_offline_plan_goes_out(
        offline_planner, free_port, namespace) -> None:
    node_bus = Bus(BusConfig.loopback(namespace, "planner", listen_port=free_port))
    peer = Bus(BusConfig.loopback(namespace, "peer", connect_ports=(free_port,)))
    node = PlannerNode(node_bus, offline_planner)
    node.online.set_enabled(False)
    updates: list[TrajectoryUpdate] = []
    plans: list[Plan] = []
    beats: list[dict] = []
    peer.subscribe(topics.UPDATE, lambda env, m: updates.append(m))
    peer.subscribe(topics.PLAN, lambda env, m: plans.append(m))
    peer.subscribe(topics.STATUS, lambda env, st: beats.append(dict(st.counters))
                   if st.service == "planner" else None)
    pub = peer.publisher(topics.OBJECT_POSE)
    probe = OnlineLoopProbe(node.online)
    try:
        _wait_for_planner(peer, pub)
        t0 = 1.0
        H, plan = _offline_plan(peer, "off", t0)
        wait_until(lambda: len(plans) == 1, 10.0, "the plan to the controller")
        cov = np.eye(6).ravel().tolist()
        # the object drifts 2 mm per 0.1 s: with updates on, each estimate is an update
        stamps = np.arange(t0 + 0.2, t0 + 1.2, 0.1)
        for i, t in enumerate(stamps):
            Hi = H.copy()
            Hi[:3, 3] += np.array([0.002, 0.0, 0.0]) * (i + 1)
            pub.put(ObjectPoseEstimate(pose_obj_in_base=_pose(Hi), covariance=cov,
                                       age_of_last_measurement=0.0), stamp=float(t))
            wait_until(lambda n=i + 1: probe.idle(n), 10.0, f"estimate {i + 1} handled",
                       observe=lambda: probe.handed)
        c = node.online.counters
        assert c["estimates_ignored_offline"] == len(stamps)
        assert c["updates_published"] == 0 and probe.emitted() == 0
        n_beats = len(beats)
        wait_until(lambda: len(beats) > n_beats, 10.0, "a heartbeat after the estimates")
        assert beats[-1]["online_updates_enabled"] == 0
        assert beats[-1]["estimates_ignored_offline"] == len(stamps)
        assert beats[-1]["updates_published"] == 0
        assert updates == [] and len(plans) == 1
        # switched on again, the next estimate streams an update (the loop is intact)
        node.online.set_enabled(True)
        Hi = H.copy()
        Hi[:3, 3] += [0.004, 0.0, 0.0]
        pub.put(ObjectPoseEstimate(pose_obj_in_base=_pose(Hi), covariance=cov,
                                   age_of_last_measurement=0.0), stamp=float(t0 + 1.3))
        wait_until(lambda: probe.idle(len(stamps) + 1), 10.0, "the estimate after")
        wait_until(lambda: len(updates) == probe.emitted() >= 1, 10.0, "an update",
                   observe=lambda: (len(updates), node.online.counters))
    finally:
        node.close()
        peer.close()
        node_bus.close()


def test_the_planner_service_reads_the_switch_from_its_profile() -> None:
    p = service_parser("x")
    off = Realism.default().without("object.online_updates")
    for profile, want in ((Realism.default(), True), (off, False),
                          (Realism.ideal(), True)):
        argv = ["--run-id", "r", "--realism", profile.to_json()]
        assert online_updates_on(p.parse_args(argv)) is want
    # no --realism: the services' default (ideal) world keeps the thesis' online updates
    assert online_updates_on(p.parse_args(["--run-id", "r"])) is True
