"""launcher.fault_injector's ``lost``: a sim that crashed by itself (and was restarted
by the supervisor) ends the episode at once with its exit named, as an injected sim kill
does; nothing else does. Measured before: a sim that aborted with heap corruption under
load (``exited -6``) left a deterministic lockstep episode waiting 900 s."""

from __future__ import annotations

from launcher.fault_injector import FaultInjector


class _Supervisor:
    def __init__(self, restarts: int, events: list[tuple[float, str, str]]) -> None:
        self._restarts, self.events = restarts, events

    def restarts(self) -> dict[str, int]:
        return {"sim": self._restarts, "vision": 0, "estimator": 0, "planner": 0,
                "controller": 0}


def _injector(sup: _Supervisor) -> FaultInjector:
    return FaultInjector([], sup, obs=None, t_wall0=0.0)


def test_a_crashed_and_restarted_sim_loses_the_episode_with_its_exit_named() -> None:
    events = [(1.0, "sim", "started"), (76.0, "sim", "exited -6"), (76.3, "sim", "restarted")]
    reason = _injector(_Supervisor(1, events)).lost()
    assert reason is not None and "exited -6" in reason and "restarted" in reason


def test_a_running_sim_or_another_restart_loses_nothing() -> None:
    assert _injector(_Supervisor(0, [(1.0, "sim", "started")])).lost() is None
    other = _Supervisor(0, [(5.0, "vision", "exited -9"), (5.2, "vision", "restarted")])
    assert _injector(other).lost() is None


def test_an_injected_sim_kill_keeps_its_own_reason() -> None:
    inj = _injector(_Supervisor(1, [(9.0, "sim", "exited -9"), (9.1, "sim", "restarted")]))
    inj._killing_sim = True  # _fire sets it before the kill; its reason follows the restart
    assert inj.lost() is None
    inj.episode_lost = "the sim was killed at sim time 3.00 s (sim:kill@3)"
    assert inj.lost() == "the sim was killed at sim time 3.00 s (sim:kill@3)"
