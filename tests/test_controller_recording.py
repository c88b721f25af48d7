"""Rerun logging of the controller (torques vs limits, 50 Hz) and of the online loop
(each update's joint curves): the files they write pass ``rerun rrd verify``."""

from __future__ import annotations

import time

import numpy as np

from common.bus import Bus, BusConfig
from common.recording import Recorder, verify_recording
from models.grasp_object import random_object_pose
from models.params import HAND, SCENARIO
from models.robot import Robot
from schemas import topics
from schemas.robot import JointState
from schemas.topics import reliable
from services.controller.core import ControllerCore
from services.controller.node import ControllerNode
from services.planner.messages import outcome_to_plan
from services.planner.online import OnlineUpdater
from services.planner.online_log import log_update_curves
from tests.controller_plans import joint_move_plan
from tests.waiting import LOADED_S, HandledCounter, wait_until

Q0 = np.asarray(SCENARIO.q0_a)


def test_controller_records_torques_at_50_hz(tmp_path, free_port, namespace) -> None:
    rec = Recorder("controller", tmp_path, "rec-test")
    ctl_bus = Bus(BusConfig.loopback(namespace, "controller", listen_port=free_port))
    peer = Bus(BusConfig.loopback(namespace, "sim", connect_ports=(free_port,)))
    node = ControllerNode(ctl_bus, ControllerCore(Robot()), status_period=0.05, recorder=rec)
    try:
        # blocking under congestion, as the synchronised sim publishes: a dropped last
        # state would be no gap (nothing after it shows its sequence number missing)
        pub = peer.publisher(reliable(topics.JOINT_STATE))
        assert pub.wait_for_subscribers(LOADED_S)
        plan_pub = peer.publisher(topics.PLAN)
        assert plan_pub.wait_for_subscribers(LOADED_S)
        plan_pub.put(joint_move_plan(Q0, Q0 + 0.05, 0.0, 0.5), stamp=0.0)
        wait_until(lambda: node.core.has_plan, LOADED_S, "the plan at the controller")
        sub = next(s for s in ctl_bus._subscriptions if s.topic is topics.JOINT_STATE)
        handled = HandledCounter(sub)
        for k in range(200):  # 0.2 s of sim time
            pub.put(JointState(q=Q0, qd=np.zeros(7), tau_measured=np.zeros(7), q_h=HAND.q_h0,
                               qd_h=np.zeros(7)), stamp=k * 1e-3)
            time.sleep(0.001)  # a 1 kHz stream, not a burst
        # every state handled, then close() flushes
        wait_until(lambda: handled.n == 200, 10.0,
                   "the 200 joint states at the controller",
                   observe=lambda: (handled.n, sub.counters))
    finally:
        node.close()
        peer.close()
        ctl_bus.close()
    rec.close()
    assert node.recorded_samples == 10  # 0.2 s of states at 50 Hz
    assert verify_recording(tmp_path / "controller.rrd")


def test_online_update_curves_are_recorded(tmp_path, offline_planner, planned) -> None:
    H = random_object_pose(0)
    out = planned(0)
    assert out.success
    up = OnlineUpdater(robot=offline_planner.robot)
    up.reset(outcome_to_plan(out, "rec", 1, 0.0), H)
    H2 = H.copy()
    H2[:3, 3] += [0.01, 0.0, 0.0]
    upd = up.update_approach(H2, 0.5, verify=False)
    assert upd.ok
    rec = Recorder("planner", tmp_path, "rec-test")
    log_update_curves(rec, upd, 2, 0.5)
    rec.close()
    assert verify_recording(tmp_path / "planner.rrd")
