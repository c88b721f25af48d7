"""Why the printed pass differs from Table 6.1 (issue 16): its failures in classes.

Table 6.1 counts, per problem, the poses where IPOPT reported success; the thesis
attempted (4.44) and (4.46) "from whatever (4.30) returned" (Sec. 6.3). Our printed
pass (``bench.offline_planning``'s first column) cannot attempt (4.30) where no robot
configuration reaches its grasp pose (4.10) or a swing pose (4.24), and then (4.44) and
(4.46) have nothing to start from. So its rates split into:

* ``no_ik``: the poses whose printed grasp has no IK (the grasp pose, or a later swing
  pose), and ``not_in_view``: the object outside the image at the start pose ((4.44)
  infeasible at k = 0, the plan stops first): (4.30), (4.44) and (4.46) never ran there;
* ``where_4_30_ran``: the three robot problems' rates over the other poses;
* ``after_4_30_failed``: (4.44) and (4.46) over the poses where (4.30) ran and IPOPT
  failed (attempted from its last iterate, as the thesis did);
* ``by_half``: the (4.30) failure share in the lower and the upper half of each pose
  parameter's (6.3) range, to set beside Fig. 6.14 ("failures cluster at negative beta
  and gamma and at larger x").

Pure: rows in (``services.planner.study.plan_pose``'s), a dict out.
"""

from __future__ import annotations

__all__ = ["HALVES", "describe", "printed_difference"]

#: the middle of each pose parameter's (6.3) range: the split of ``by_half``
HALVES = {"x": 0.675, "y": 0.0, "z": 0.2, "alpha_deg": 0.0, "beta_deg": 0.0, "gamma_deg": 0.0}
ROBOT_PROBLEMS = ("4.30", "4.44", "4.46")


def _no_ik(printed: dict) -> str | None:
    """Why the printed pass did not run (4.30): 'grasp_pose' or 'swing_pose' (no IK),
    'not_in_view' (the object outside the image at the start, (4.44) infeasible at
    k = 0, so the plan stops before (4.30)); None when it ran."""
    cause = printed.get("cause")
    if cause == "4.44: object not in the image at k = 0":
        return "not_in_view"
    if cause != "4.30: IK":
        return None
    return "grasp_pose" if "grasp pose" in (printed.get("reason") or "") else "swing_pose"


def _rates(rows: list[dict]) -> dict:
    n = len(rows)
    return {"n": n, **{p: (sum(r["solved"][p] for r in rows) / n if n else None)
                       for p in ROBOT_PROBLEMS}}


def printed_difference(rows: list[dict]) -> dict | None:
    """The printed pass's classes (module docstring) over ``rows``; None without a
    printed pass."""
    if not rows or "printed" not in rows[0]:
        return None
    printed = [r["printed"] for r in rows]
    n = len(printed)
    kinds = [_no_ik(p) for p in printed]
    ran = [p for p, k in zip(printed, kinds, strict=True) if k is None]
    failed = [p for p in ran if not p["solved"]["4.30"]]
    by_half = {}
    for name, middle in HALVES.items():
        halves = {"lower": [], "upper": []}
        for row in rows:
            if "pose" in row:  # (a row without its pose draw counts in no half)
                side = "lower" if row["pose"][name] < middle else "upper"
                halves[side].append(row["printed"])
        by_half[name] = {side: {"n": len(ps), "failed_4_30": (
            sum(not p["solved"]["4.30"] for p in ps) / len(ps) if ps else None)}
            for side, ps in halves.items()}
    return {
        "n": n,
        "no_ik": {"grasp_pose": kinds.count("grasp_pose"),
                  "swing_pose": kinds.count("swing_pose"),
                  "share": (kinds.count("grasp_pose") + kinds.count("swing_pose")) / n},
        "not_in_view": kinds.count("not_in_view"),
        "where_4_30_ran": _rates(ran),
        "after_4_30_failed": {"n": len(failed),
                              "4.44": sum(p["solved"]["4.44"] for p in failed),
                              "4.46": sum(p["solved"]["4.46"] for p in failed)},
        "by_half": by_half,
    }


def describe(d: dict) -> list[str]:
    """The report's lines of :func:`printed_difference`."""
    ran, no_ik, after = d["where_4_30_ran"], d["no_ik"], d["after_4_30_failed"]
    out = [f"printed pass, no IK for its grasp: {100 * no_ik['share']:.1f} % "
           f"({no_ik['grasp_pose']} grasp pose, {no_ik['swing_pose']} swing pose), object "
           f"not in the image at k = 0: {d['not_in_view']}: (4.30), (4.44), (4.46) not "
           "attempted there",
           "printed pass where (4.30) ran (n = {}): (4.30) {}, (4.44) {}, (4.46) {}".format(
               ran["n"], *(f"{100 * ran[p]:.1f} %" if ran[p] is not None else "-"
                           for p in ROBOT_PROBLEMS)),
           f"after a (4.30) IPOPT failure (n = {after['n']}): (4.44) solved {after['4.44']}, "
           f"(4.46) {after['4.46']}"]
    halves = ", ".join(
        f"{name} {100 * h['lower']['failed_4_30']:.1f} / {100 * h['upper']['failed_4_30']:.1f} %"
        for name, h in d["by_half"].items()
        if h["lower"]["n"] and h["upper"]["n"])
    out.append(f"(4.30) failed, lower / upper half of the (6.3) range: {halves}")
    return out
