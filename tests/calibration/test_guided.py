"""The guided target and the session state machine, driven by an explicit clock."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_py.calibration.guided import GuidedPlan, GuidedProtocol, ProtocolEvent
from hal.errors import InputError


def test_target_is_the_papers_sine_with_per_cycle_amplitudes() -> None:
    plan = GuidedPlan()
    target = plan.trial(0)
    assert target.n_cycles == 18 and target.duration_s == 72.0
    assert set(np.unique(target.cycle_amplitudes_deg)) <= {20.0, 40.0, 60.0}
    assert len(np.unique(target.cycle_amplitudes_deg)) > 1  # drawn, not constant
    # The peak of cycle k is its amplitude, a quarter period in.
    peaks = target.target_deg(np.arange(18) * 4.0 + 1.0)
    np.testing.assert_allclose(peaks, target.cycle_amplitudes_deg, atol=1e-9)
    assert target.target_deg(-0.5) == 0.0 and target.target_deg(72.5) == 0.0
    assert target.kept_window_s == (8.0, 68.0)
    assert target.cycle_at(9.0) == 2 and target.cycle_at(1e9) == 17


def test_same_plan_same_targets_and_trials_differ() -> None:
    a, b = GuidedPlan(seed=3), GuidedPlan(seed=3, n_trials=2)
    np.testing.assert_array_equal(a.trial(1).cycle_amplitudes_deg, b.trial(1).cycle_amplitudes_deg)
    assert not np.array_equal(a.trial(0).cycle_amplitudes_deg, a.trial(1).cycle_amplitudes_deg)
    custom = GuidedPlan(amplitudes_deg=(10.0,), n_cycles=4, drop_first=1, drop_last=1)
    assert set(custom.trial(0).cycle_amplitudes_deg) == {10.0}
    assert GuidedPlan.from_dict(custom.as_dict()) == custom


@pytest.mark.parametrize(
    "kw",
    [
        {"n_trials": 0},
        {"n_cycles": 3},  # 2 + 1 dropped leave nothing
        {"period_s": 0.0},
        {"amplitudes_deg": ()},
        {"amplitudes_deg": (-20.0,)},
        {"rest_s": -1.0},
    ],
)
def test_bad_plans_are_refused_with_a_reason(kw: dict[str, object]) -> None:
    with pytest.raises(InputError):
        GuidedPlan(**kw)  # type: ignore[arg-type]


def short_plan(**kw: object) -> GuidedPlan:
    base: dict[str, object] = {
        "n_trials": 2, "n_cycles": 4, "period_s": 1.0, "drop_first": 1, "rest_s": 2.0,
        "countdown_s": 1.0,
    }  # fmt: skip
    base.update(kw)
    return GuidedPlan(**base)  # type: ignore[arg-type]


def run(protocol: GuidedProtocol, until_s: float, step_s: float = 0.1) -> list[str]:
    phases: list[str] = []
    for t in np.arange(0.0, until_s, step_s):
        phase = protocol.update(float(t))
        if not phases or phases[-1] != phase:
            phases.append(phase)
    return phases


def test_phases_follow_the_schedule_and_events_carry_scheduled_times() -> None:
    protocol = GuidedProtocol(short_plan())
    events: list[ProtocolEvent] = []
    protocol.add_listener(events.append)
    assert protocol.time_left_s == pytest.approx(2 * (1 + 4) + 2)
    phases = run(protocol, 13.0, step_s=0.3)  # coarse polling: events still at their times
    assert phases == ["countdown", "recording", "rest", "countdown", "recording", "done"]
    kinds = [(e.kind, e.trial_index, round(e.at_s, 6)) for e in events]
    assert kinds == [
        ("countdown", 0, 0.0),
        ("trial_started", 0, 1.0),
        ("trial_ended", 0, 5.0),
        ("rest", 0, 5.0),
        ("countdown", 1, 7.0),
        ("trial_started", 1, 8.0),
        ("trial_ended", 1, 12.0),
        ("done", 1, 12.0),
    ]
    assert all(e.status == "complete" for e in events if e.kind == "trial_ended")
    assert protocol.drain_events() == events and protocol.drain_events() == []
    assert protocol.time_left_s == 0.0


def test_progress_readouts_while_recording() -> None:
    protocol = GuidedProtocol(short_plan())
    protocol.update(0.0)
    protocol.update(0.25)
    assert protocol.trial_time_s == pytest.approx(-0.75)  # countdown: 0.75 s to go
    protocol.update(3.5)  # recording trial 0, 2.5 s in
    assert (protocol.phase, protocol.trial_index, protocol.cycle_index) == ("recording", 0, 2)
    assert protocol.trial_time_s == pytest.approx(2.5)
    # 1.5 s of this trial, the rest, then trial 1's countdown and recording.
    assert protocol.time_left_s == pytest.approx(1.5 + 2 + 1 + 4)
    assert protocol.target_now_deg() == pytest.approx(float(protocol.target.target_deg(2.5)))


def test_redo_while_recording_repeats_the_trial_after_a_countdown() -> None:
    protocol = GuidedProtocol(short_plan())
    events: list[ProtocolEvent] = []
    protocol.add_listener(events.append)
    protocol.update(0.0)
    protocol.update(2.0)  # recording trial 0
    protocol.redo()
    assert events[-2].kind == "trial_ended" and events[-2].status == "redone"
    assert protocol.phase == "countdown" and protocol.trial_index == 0
    protocol.update(3.0)
    assert events[-1].kind == "trial_started" and events[-1].at_s == pytest.approx(3.0)
    assert protocol.redos == 1


def test_redo_in_rest_discards_the_trial_that_just_ended() -> None:
    protocol = GuidedProtocol(short_plan())
    events: list[ProtocolEvent] = []
    protocol.add_listener(events.append)
    protocol.update(0.0)
    protocol.update(5.5)  # trial 0 complete, resting
    assert protocol.completed == [True, False]
    protocol.redo()
    assert events[-2].kind == "trial_discarded" and events[-2].trial_index == 0
    assert protocol.completed == [False, False] and protocol.trial_index == 0
    assert protocol.phase == "countdown"


def test_redo_after_done_repeats_the_last_trial_and_abort_ends_it() -> None:
    protocol = GuidedProtocol(short_plan())
    run(protocol, 13.0)
    assert protocol.phase == "done"
    protocol.redo()
    assert (protocol.phase, protocol.trial_index) == ("countdown", 1)
    protocol.update(13.0 + 1.5)  # recording the redo
    events: list[ProtocolEvent] = []
    protocol.add_listener(events.append)
    protocol.abort()
    assert [(e.kind, e.status) for e in events] == [("trial_ended", "aborted"), ("aborted", None)]
    assert protocol.update(100.0) == "aborted"
    with pytest.raises(InputError):
        protocol.redo()


def test_nothing_to_redo_before_the_first_trial_and_clock_never_runs_back() -> None:
    protocol = GuidedProtocol(short_plan())
    with pytest.raises(InputError):
        protocol.redo()  # not started
    protocol.update(0.5)
    protocol.redo()  # during the first countdown: the countdown starts again
    assert protocol.phase == "countdown" and protocol.phase_time_left_s == pytest.approx(1.0)
    assert protocol.update(0.1) == "countdown"  # an earlier time changes nothing
