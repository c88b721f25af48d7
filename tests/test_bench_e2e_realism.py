"""bench.e2e's realism options (issue 13): the pass-through to launch.py and the
--compare-updates mode (episodes mocked: no processes)."""

from __future__ import annotations

import json

import pytest

from bench import e2e


def test_the_realism_options_go_to_launch_py() -> None:
    args = e2e.build_parser().parse_args(["--json", "x", "--ideal", "--realism-off",
                                          "camera.noise", "robot.friction",
                                          "--no-online-updates"])
    assert e2e.realism_args(args) == ["--ideal", "--realism-off", "camera.noise",
                                      "robot.friction", "--no-online-updates"]
    assert e2e.realism_args(e2e.build_parser().parse_args(["--json", "x"])) == []
    with pytest.raises(SystemExit):
        e2e.build_parser().parse_args(["--json", "x", "--realism-off", "nope"])


def test_compare_updates_runs_the_same_seeds_both_ways(tmp_path, monkeypatch) -> None:
    calls: list[tuple[int, bool]] = []

    def fake_episode(seed, args, out_dir):
        off = args.no_online_updates
        calls.append((seed, off))
        assert "--no-online-updates" in e2e.realism_args(args) if off else True
        return {"seed": seed, "episode_wall_s": 1.0, "success": not (off and seed == 1),
                "grasp_point_error_mm": (5.0 if off else 1.0) + seed,
                "estimate_error_at_plan": {"translation_mm": 2.0, "rotation_deg": 0.5},
                "estimate_error_at_grasp": {"translation_mm": 1.0 if not off else 2.0,
                                            "rotation_deg": 0.2},
                "n_traj_updates": 0 if off else 40}

    monkeypatch.setattr(e2e, "episode", fake_episode)
    path = tmp_path / "cmp.json"
    assert e2e.main(["--n", "3", "--seed", "0", "--json", str(path), "--out",
                     str(tmp_path), "--compare-updates", "--realism"]) == 0
    assert sorted(calls) == [(s, off) for s in range(3) for off in (False, True)]
    report = json.loads(path.read_text())
    cmp = report["compare"]
    assert cmp["success_rate"] == {"online_updates": 1.0, "offline_only": 2 / 3}
    assert cmp["grasp_point_error_mm_median"] == {"online_updates": 2.0, "offline_only": 6.0}
    assert cmp["estimate_error_at_plan_translation_mm_median"]["offline_only"] == 2.0
    assert cmp["estimate_error_at_grasp_translation_mm_median"] == {
        "online_updates": 1.0, "offline_only": 2.0}
    assert cmp["n_traj_updates_mean"] == {"online_updates": 40.0, "offline_only": 0.0}
    assert len(report["online_updates"]["episodes"]) == len(
        report["offline_only"]["episodes"]) == 3
    assert report["config"]["launch_realism_args"] == {
        "online_updates": ["--realism"], "offline_only": ["--realism", "--no-online-updates"]}
