"""The realism profile (models.realism): switches, wire form, per-episode draws."""

from __future__ import annotations

import argparse

import pytest

from common.node.cli import parse_realism, service_parser
from models.realism import PIPELINE_SWITCHES, Realism, RealismError


def test_default_has_every_effect_on_and_ideal_none() -> None:
    assert Realism.default().enabled() == Realism.switches()
    # the ideal world keeps the pipeline's online updates (a switch of the pipeline)
    assert Realism.ideal().enabled() == PIPELINE_SWITCHES == ("object.online_updates",)
    assert len(set(Realism.switches())) == len(Realism.switches()) >= 10


def test_without_turns_off_only_the_named_effect() -> None:
    r = Realism.default().without("camera.noise", "robot.friction")
    assert set(Realism.switches()) - set(r.enabled()) == {"camera.noise", "robot.friction"}
    assert r.with_on("camera.noise").is_on("camera.noise")
    with pytest.raises(RealismError):
        r.without("camera.nosie")


def test_json_round_trip_and_malformed_profiles() -> None:
    for r in (Realism.default(), Realism.ideal(), Realism.default().without("object.mass")):
        assert Realism.from_json(r.to_json()) == r
        assert parse_realism(r.to_json()) == r
    for bad in ("{", "[]", '{"camera": {}}', Realism.default().to_json().replace(
            '"noise"', '"nois"')):
        with pytest.raises(RealismError):
            Realism.from_json(bad)
    with pytest.raises(argparse.ArgumentTypeError):
        parse_realism("{")


def test_services_default_to_the_ideal_world() -> None:
    args = service_parser("x").parse_args(["--run-id", "r"])
    assert args.realism == Realism.ideal()


def test_episode_draws_depend_on_the_seed_only_and_are_neutral_when_off() -> None:
    r = Realism.default()
    assert r.draw_episode(7) == r.draw_episode(7)
    assert r.draw_episode(7) != r.draw_episode(8)
    # turning one part's effects off leaves the other parts' draws unchanged
    r_no_camera = r.without(*(n for n in Realism.switches() if n.startswith("camera.")))
    assert r_no_camera.draw_episode(7).robot == r.draw_episode(7).robot
    assert r_no_camera.draw_episode(7).object == r.draw_episode(7).object
    ideal = Realism.ideal().draw_episode(7)
    assert ideal.camera.lighting_gain == 1.0
    assert ideal.robot.hand_mass_scale == ideal.robot.camera_mass_scale == 1.0
    assert ideal.object.mass_scale == ideal.object.friction_scale == 1.0
    assert r.draw_episode(7).to_dict()["seed"] == 7
