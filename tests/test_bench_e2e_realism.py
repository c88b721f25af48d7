"""bench.e2e's realism options (issue 13): the pass-through to launch.py, the
--compare-updates mode, partial reports and bench.e2e_merge (episodes mocked: no
processes)."""

from __future__ import annotations

import json

import pytest

from bench import e2e, e2e_merge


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
    # interleaved: each seed with, then without updates
    assert calls == [(s, off) for s in range(3) for off in (False, True)]
    report = json.loads(path.read_text())
    assert report["complete"] is True and "commit" in report["config"]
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


def _fake(seed, args, out_dir):
    off = args.no_online_updates
    return {"seed": seed, "episode_wall_s": 1.0, "success": True,
            "grasp_point_error_mm": (4.0 if off else 1.0) + seed}


def _part(tmp_path, monkeypatch, seed: int, n: int, name: str, commit: str = "c0",
          stop_after: int | None = None) -> dict:
    """A --compare-updates report of seeds seed..seed+n-1 (cut after ``stop_after``
    episodes: the partial report written so far)."""
    done = []

    def fake(seed_, args, out_dir):
        if stop_after is not None and len(done) == stop_after:
            raise KeyboardInterrupt
        done.append(seed_)
        return _fake(seed_, args, out_dir)

    monkeypatch.setattr(e2e, "episode", fake)
    monkeypatch.setattr(e2e, "source_revision", lambda: {"commit": commit, "dirty": False})
    path = tmp_path / name
    try:
        e2e.main(["--n", str(n), "--seed", str(seed), "--json", str(path), "--out",
                  str(tmp_path), "--compare-updates", "--realism"])
    except KeyboardInterrupt:
        pass
    return json.loads(path.read_text())


def test_a_run_cut_short_leaves_its_paired_episodes(tmp_path, monkeypatch) -> None:
    part = _part(tmp_path, monkeypatch, 0, 4, "cut.json", stop_after=3)
    assert part["complete"] is False
    assert [e["seed"] for e in part["online_updates"]["episodes"]] == [0, 1]
    assert [e["seed"] for e in part["offline_only"]["episodes"]] == [0]


def test_merge_joins_disjoint_parts_and_refuses_what_differs(tmp_path, monkeypatch) -> None:
    a = _part(tmp_path, monkeypatch, 0, 2, "a.json")
    b = _part(tmp_path, monkeypatch, 2, 3, "b.json")
    merged = e2e_merge.merge_reports([b, a])
    assert merged["config"]["seeds"] == [0, 1, 2, 3, 4] and merged["config"]["n"] == 5
    assert [e["seed"] for e in merged["offline_only"]["episodes"]] == [0, 1, 2, 3, 4]
    # re-aggregated over all five seeds: medians of 1+s and 4+s, s = 0..4
    assert merged["compare"]["grasp_point_error_mm_median"] == {
        "online_updates": 3.0, "offline_only": 6.0}
    with pytest.raises(e2e_merge.MergeError, match="repeats seeds"):
        e2e_merge.merge_reports([a, a])
    other = _part(tmp_path, monkeypatch, 5, 1, "c.json", commit="c1")
    with pytest.raises(e2e_merge.MergeError, match="commit"):
        e2e_merge.merge_reports([a, other])
    cut = _part(tmp_path, monkeypatch, 10, 3, "d.json", stop_after=3)
    with pytest.raises(e2e_merge.MergeError, match="incomplete"):
        e2e_merge.merge_reports([a, cut])
    # a part cut short is taken on request, its unpaired seed 11 left out
    merged = e2e_merge.merge_reports([a, cut], allow_incomplete=True)
    assert merged["config"]["seeds"] == [0, 1, 10]
    assert len(merged["online_updates"]["episodes"]) == 3
    assert e2e_merge.main(["--json", str(tmp_path / "m.json"), str(tmp_path / "a.json"),
                           str(tmp_path / "a.json")]) == 2


def test_the_wall_timeouts_scale_launch_py_defaults() -> None:
    from launcher import cli

    defaults = cli.build_parser().parse_args([])
    for flag, value in e2e.LAUNCH_WALL_TIMEOUTS.items():
        assert getattr(defaults, flag[2:].replace("-", "_")) == value, flag
    assert e2e.wall_timeout_args(1.0) == []
    args = e2e.wall_timeout_args(3.0)
    assert args[args.index("--execute-timeout") + 1] == "900"
    assert args[args.index("--observe-timeout") + 1] == "180"
    assert e2e.build_parser().parse_args(["--json", "x"]).wall_timeout_scale == 3.0


def test_aggregate_counts_the_episodes_that_did_not_hold_real_time() -> None:
    """bench.e2e --mode realtime: the realtime blocks of the episodes (issue 15)."""
    held = {"fresh_torque_ratio": 0.999, "max_lateness_ms": 2.0, "watchdog_holds": 0,
            "held": True}
    lost = {"fresh_torque_ratio": 0.25, "max_lateness_ms": 42.0, "watchdog_holds": 16,
            "held": False}
    agg = e2e.aggregate([{"seed": 1, "success": True, "realtime": held},
                         {"seed": 2, "success": True, "realtime": lost},
                         {"seed": 3, "success": False}])
    assert agg["episodes_not_holding_real_time"] == 1
    assert agg["watchdog_holds_total"] == 16
    assert agg["realtime_fresh_torque_ratio"]["min"] == 0.25
    assert agg["realtime_fresh_torque_ratio"]["n"] == 2
    assert agg["realtime_max_lateness_ms"]["max"] == 42.0
    assert "realtime" in e2e.SUMMARY_KEYS  # kept per episode in the JSON
