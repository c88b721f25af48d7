"""bench.offline_planning (issue 16): the causes of failure and the three rates per
problem, on outcomes built by hand (no solver runs)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from bench.offline_planning import summarise
from services.planner.outcome import PlanOutcome, ProblemRecord
from services.planner.planner import PROBLEMS
from services.planner.study import failure_cause


def _outcome(failed: str | None, reason: str = "", status: str = "Solve_Succeeded",
             violations: list[str] | None = None) -> PlanOutcome:
    recs = {p: ProblemRecord(p, True, "Solve_Succeeded") for p in PROBLEMS}
    if failed in recs:
        recs[failed] = ProblemRecord(failed, False, status, reason=reason)
    out = PlanOutcome(failed is None, recs, failed_problem=failed, reason=reason)
    if violations is not None:
        out.verification = SimpleNamespace(violations=violations)
    return out


@pytest.mark.parametrize(("out", "cause"), [
    (_outcome(None), None),
    (_outcome("4.19", "IPOPT: Infeasible_Problem_Detected", "Infeasible_Problem_Detected"),
     "4.19: IPOPT Infeasible_Problem_Detected"),
    (_outcome("4.30", "IK of the swing poses (4.24): hand pose out of reach", "ik_failed"),
     "4.30: IK"),
    (_outcome("verification", "verification failed: ...", violations=["finger_acceleration"]),
     "verification: finger_acceleration"),
    (_outcome("4.44", "object origin not in the image at the start pose (4.36), k = 0"),
     "4.44: object not in the image at k = 0"),
    (_outcome("4.17", "finger IK on the other branch (|dq_h| = 1e-3 rad)", "Solve_Succeeded"),
     "4.17: finger IK on the other branch (|dq_h| = 1e-3 rad)"),
])
def test_failure_cause_classes(out: PlanOutcome, cause: str | None) -> None:
    assert failure_cause(out) == cause


def _run(solved: dict[str, bool], cause: str | None) -> dict:
    return {"solved": solved, "all_solved": all(solved.values()), "verified": cause is None,
            "failed_problem": None if cause is None else cause.split(":")[0], "cause": cause}


def test_summary_keeps_rate_and_adds_single_pass_and_printed() -> None:
    """problems.<k>.rate / all_solved_rate are the variant after retries;
    single_pass_rate / all_solved_single_pass_rate its first pass; printed separately."""
    ok = dict.fromkeys(PROBLEMS, True)
    no30 = {**ok, "4.30": False, "4.44": False, "4.46": False}
    no19 = {**no30, "4.19": False}
    rows = []
    for single, final, printed in [((ok, None), (ok, None), (no19, "4.19: IPOPT X")),
                                   ((no30, "4.30: IK"), (ok, None), (ok, "verification: f")),
                                   ((no30, "4.30: IK"), (no30, "4.30: IK"), (ok, None)),
                                   ((ok, None), (ok, None), (ok, None))]:
        row = _run(*final)
        row.update(single_pass=_run(*single), printed=_run(*printed),
                   retried=single[1] is not None)
        rows.append(row)
    s = summarise(rows)
    assert s["problems"]["4.30"]["rate"] == 0.75
    assert s["problems"]["4.30"]["single_pass_rate"] == 0.5
    assert s["problems"]["4.19"] == {"solved": 4, "rate": 1.0, "single_pass_solved": 4,
                                     "single_pass_rate": 1.0}
    assert s["all_solved_rate"] == 0.75 and s["all_solved_single_pass_rate"] == 0.5
    assert s["verified_rate"] == 0.75 and s["verified_single_pass_rate"] == 0.5
    assert s["causes"]["single_pass"] == {"4.30: IK": 2}
    assert s["causes"]["after_retries"] == {"4.30: IK": 1}
    assert s["retried"] == 2
    pr = s["printed"]
    assert pr["problems"]["4.19"]["rate"] == 0.75 and pr["all_solved_rate"] == 0.75
    assert pr["verified_rate"] == 0.5
    assert pr["causes"] == {"4.19: IPOPT X": 1, "verification: f": 1}


def test_the_rows_file_resumes_only_its_own_study(tmp_path) -> None:
    from bench.planner_pool import PoolError, RowsFile

    path = tmp_path / "rows.jsonl"
    study = {"seed": 0, "q0": "a", "variant": "default", "printed": False}
    rows = RowsFile(path, study)
    rows.add({"seed": 3, "verified": True})
    rows.add({"seed": 1, "verified": False})
    with path.open("a") as f:
        f.write('{"seed": 2, "verif')  # a line cut by an interruption
    again = RowsFile(path, study)
    assert set(again.rows) == {1, 3} and again.rows[3]["verified"] is True
    assert again.missing(range(0, 5)) == [0, 2, 4]
    with pytest.raises(PoolError):
        RowsFile(path, {**study, "variant": "thesis"})


def test_the_pool_loses_no_seed_when_a_worker_stalls_or_a_pose_fails() -> None:
    """A worker that never answers stops after two timeouts and its seeds go to the
    other; a pose that raises in the planner fails; a pose no worker answers fails after
    three tries; every other seed gives its row once."""
    import json
    from types import SimpleNamespace

    from bench.planner_pool import PlannerPool
    from common.errors import QueryError
    from schemas.planning import StudyReply, StudyRequest

    class Bus:
        def __init__(self, name: str, answer) -> None:
            self.config = SimpleNamespace(run_id=name)
            self.answer = answer

        def query(self, spec, request: StudyRequest, timeout: float):
            return None, self.answer(request)

    def stalled(request):
        raise QueryError("no reply within 300 s")

    def healthy(request):
        if request.seed == 3:
            return StudyReply(request_id=request.request_id, error="ValueError: boom")
        if request.seed == 4:
            raise QueryError("no reply within 300 s")
        return StudyReply(request_id=request.request_id,
                          row_json=json.dumps({"seed": request.seed, "verified": True}))

    pool = object.__new__(PlannerPool)
    pool.pose_timeout, pool.attempts = 1.0, 3
    pool.buses = [Bus("w0", stalled), Bus("w1", healthy)]
    rows: list[dict] = []
    failed = pool.run(list(range(8)), lambda s: StudyRequest(request_id=f"p{s}", seed=s),
                      rows.append)
    assert failed == [3, 4]
    assert sorted(r["seed"] for r in rows) == [0, 1, 2, 5, 6, 7]  # each once
    assert {r["worker"] for r in rows} == {"w1"}


def test_a_study_may_lift_ipopts_wall_time_and_nothing_else() -> None:
    """--max-wall-time: the variant's configuration with only IPOPT's max_wall_time
    replaced (a loaded machine's clock must not decide Table 6.1's verdicts)."""
    from dataclasses import asdict

    from services.planner.config import PlannerConfig
    from services.planner.study import study_config

    assert study_config("default") == PlannerConfig()
    lifted = study_config("thesis", 60.0)
    assert lifted.max_wall_time == 60.0 and PlannerConfig.thesis().max_wall_time == 10.0
    changed = {k for k, v in asdict(lifted).items() if asdict(PlannerConfig.thesis())[k] != v}
    assert changed == {"max_wall_time"}


def test_an_unfinished_rows_file_is_reported_up_to_its_first_gap(tmp_path, capsys) -> None:
    """--report-rows: the seeds from the study's first up to the first one missing (a
    pool answers out of order), nothing planned, complete: false."""
    import json

    from bench.offline_planning import report_rows

    ok = dict.fromkeys(PROBLEMS, True)
    path = tmp_path / "rows.jsonl"
    lines = [json.dumps({"study": {"seed": 10, "q0": "a", "variant": "default",
                                   "printed": False, "commit": "abc"}})]
    for seed in (10, 11, 13):  # 12 still out
        row = {**_run(ok, None), "seed": seed, "single_pass": {**_run(ok, None), "wall_s": 1.0},
               "retried": False, "wall_s": 1.0, "margins": None, "attempts": 1,
               "pose": {"x": 0.7, "y": 0.0, "z": 0.2, "alpha_deg": 0.0, "beta_deg": 0.0,
                        "gamma_deg": 0.0}}
        lines.append(json.dumps(row))
    path.write_text("\n".join(lines) + "\n{\"seed\": 14, \"cut")  # a cut last line
    out = tmp_path / "r.json"
    assert report_rows(path, out) == 0
    result = json.loads(out.read_text())
    assert result["n"] == 2 and result["rows_in_file"] == 3 and result["complete"] is False
    assert [r["seed"] for r in result["rows"]] == [10, 11]
    assert result["study"]["commit"] == "abc"


def _printed_row(pose: dict, solved: dict, cause=None, reason="") -> dict:
    return {"pose": pose, "printed": {"solved": solved, "cause": cause, "reason": reason}}


def test_the_printed_difference_splits_the_failures_by_class() -> None:
    """bench.table61: poses without IK for the printed grasp (grasp or swing pose), the
    robot problems' rates where (4.30) ran, (4.44)/(4.46) after a (4.30) IPOPT failure,
    and the (4.30) failure share per half of the (6.3) range."""
    from bench.table61 import describe, printed_difference

    ok = {"4.7": True, "4.17": True, "4.19": True, "4.30": True, "4.44": True, "4.46": True}
    no_robot = {**ok, "4.30": False, "4.44": False, "4.46": False}
    mid = {"x": 0.7, "y": 0.1, "z": 0.16, "alpha_deg": 1.0, "beta_deg": -3.0, "gamma_deg": 1.0}
    rows = [
        _printed_row({**mid, "x": 0.74}, no_robot, "4.30: IK",
                     "grasp pose unreachable (4.24): hand pose out of reach"),
        _printed_row({**mid, "x": 0.73}, no_robot, "4.30: IK",
                     "IK of the swing poses (4.24): hand pose out of reach"),
        _printed_row({**mid, "x": 0.72}, {**ok, "4.30": False, "4.46": False},
                     "4.30: IPOPT Infeasible_Problem_Detected"),
        _printed_row({**mid, "x": 0.61}, ok, "verification: finger_acceleration"),
        _printed_row({**mid, "x": 0.62}, {**no_robot, "4.30": False},
                     "4.44: object not in the image at k = 0"),
    ]
    d = printed_difference(rows)
    assert d["n"] == 5 and d["not_in_view"] == 1
    assert d["no_ik"] == {"grasp_pose": 1, "swing_pose": 1, "share": 0.4}
    assert d["where_4_30_ran"] == {"n": 2, "4.30": 0.5, "4.44": 1.0, "4.46": 0.5}
    assert d["after_4_30_failed"] == {"n": 1, "4.44": 1, "4.46": 0}
    assert d["by_half"]["x"] == {"lower": {"n": 2, "failed_4_30": 0.5},
                                 "upper": {"n": 3, "failed_4_30": 1.0}}
    assert d["by_half"]["beta_deg"]["upper"]["n"] == 0
    lines = describe(d)
    assert "40.0 % (1 grasp pose, 1 swing pose), object not in the image at k = 0: 1" \
        in lines[0]
    assert "x 50.0 / 100.0 %" in lines[-1] and "beta_deg" not in lines[-1]
    assert printed_difference([{"pose": mid, "solved": ok}]) is None  # no printed pass
    no_pose = printed_difference([{"printed": r["printed"]} for r in rows])
    assert no_pose["by_half"]["x"]["lower"]["n"] == 0 and no_pose["no_ik"]["share"] == 0.4
