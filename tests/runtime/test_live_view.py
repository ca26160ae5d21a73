"""The live terminal view: frames from hand-built steps with the real handoff table, trigger,
tapped confidence and safety filter; the rich `Live` on a forced terminal; silence off a terminal;
failures counted, never raised into the loop; one real assisted lockstep episode (slow)."""

from __future__ import annotations

import io
import logging
import re
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest
from rich.console import Console

from vlaconf.drivers.description import load_robot
from vlaconf.policies.base import Observation
from vlaconf.runtime.episode import Command, EpisodeResult, EpisodeSpec, StepRecord
from vlaconf.runtime.live_view import LiveView
from vlaconf.runtime.sources import ScheduledConfidence, TappedConfidence
from vlaconf.supervisor.config import load_supervisor_config
from vlaconf.supervisor.handoff import Event, Handoff
from vlaconf.supervisor.safety import SafetyFilter
from vlaconf.supervisor.trigger import Trigger
from vlaconf.teleop.station_view import state_badge

Q = np.array([0.0, -0.4, 0.1, -2.0, 0.0, 1.6, 0.8])
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")
SPEC = EpisodeSpec(index=2, seed=9, task="cup_on_table", instruction="put the cup on the table",
                   start_pose=Q, time_limit_s=20.0)


@dataclass
class Supervisor:
    """The two parts of an `AssistHook` the view reads: the real handoff table and trigger."""

    handoff: Handoff
    trigger: Trigger


def supervisor(tau: float = 0.4) -> Supervisor:
    cfg = load_supervisor_config()
    return Supervisor(Handoff(cfg.handoff), Trigger(cfg.trigger, tau=tau))


def terminal(width: int = 100) -> tuple[Console, io.StringIO]:
    out = io.StringIO()
    return Console(file=out, force_terminal=True, color_system="standard", width=width), out


def shown(view: LiveView, width: int = 100) -> tuple[str, str]:
    """One frame as the refresh thread draws it: (plain text, raw with ANSI styles)."""
    console, out = terminal(width)
    console.print(view)
    return ANSI.sub("", out.getvalue()), out.getvalue()


def has(text: str, *parts: str) -> bool:
    """Whether every part shows in `text`, runs of spaces counting as one (column widths vary)."""
    squash = re.compile(r" +")
    flat = squash.sub(" ", text)
    return all(squash.sub(" ", p) in flat for p in parts)


def record(step: int, source: str = "policy", *, starved: bool = False) -> StepRecord:
    obs = Observation(q=Q, dq=np.full(7, 0.2), gripper_width=0.03, gripper_command=0.0,
                      instruction=SPEC.instruction, step=step, timestamp=step / 15)
    cmd = Command(q=None, gripper=None, source="hold") if source == "hold" else Command(
        q=Q, gripper=0.0, source=source)
    return StepRecord(step=step, t=step / 15, obs=obs, action=np.zeros(8), command=cmd, starved=starved,
                      cycle_ms=1.5, success=False)


def result(spec: EpisodeSpec = SPEC, **notes: object) -> EpisodeResult:
    return EpisodeResult(spec=spec, success=True, first_success_step=30, steps=30, sim_duration_s=2.0,
                         wall_duration_s=0.4, reason="success", notes=dict(notes))


def drive(view: LiveView, sup: Supervisor, conf: TappedConfidence, steps: int = 12) -> None:
    """Steps as the loop runs them: AssistHook reads confidence and fires events, then sinks run.
    Low confidence from step 4, an alert at 5, a claim at 7, aligned at 8 (teleop from 8)."""
    events = {5: Event.LOW_CONFIDENCE, 7: Event.CLAIM, 8: Event.ALIGNED}
    for step in range(steps):
        conf.reading(record(step).obs)
        if step in events:
            sup.handoff.fire(events[step])
        view.step(record(step, "teleop" if step >= 8 else "policy", starved=step == 2))


def test_frame_shows_task_state_confidence_and_counts() -> None:
    sup = supervisor()
    conf = TappedConfidence(ScheduledConfidence.parse("4-20", p_low=0.1))
    view = LiveView(terminal()[0], episodes=3, supervisor=sup, confidence=conf)
    view.start_episode(SPEC)
    try:
        drive(view, sup, conf)
        text, raw = shown(view)
    finally:
        view.close()
    assert has(text, "vlaconf-deploy cup_on_table", 'episode 2 (3 of 3) seed 9 "put the cup on the table"')
    assert has(text, "time step 11 t 0.7 / 20.0 s")
    assert has(text, "command teleop gripper 30.0 mm |dq| max 0.20 rad/s cycle 1.5 ms starved 1")
    assert has(text, "supervisor TELEOP handoffs 1 teleop steps 4")  # steps 8..11 in TELEOP
    assert has(text, "confidence p 0.10 tau 0.40 schedule, 8 readings", "▔▔ tau 0.40 ")  # the chart's mark
    assert has(text, "▃▃▃▃▃▃▃▃ ")  # the 8 readings, below tau
    assert has(text, "safety counted at episode end")
    badge_console, badge_out = terminal()
    badge_console.print(state_badge("teleop"), end="")
    assert badge_out.getvalue() in raw  # the station's colours, the same code
    assert view.errors == 0 and view.render_errors == 0


def test_episode_end_adds_the_outcome_line_and_the_safety_notes() -> None:
    view = LiveView(terminal()[0], episodes=4)
    view.start_episode(SPEC)
    view.step(record(0))
    view.end_episode(result(safety_counts={"jump": 2, "velocity": 1},
                            assist={"handoffs": 1, "teleop_steps": 4}))
    nxt = EpisodeSpec(index=3, seed=10, task=SPEC.task, instruction=SPEC.instruction, start_pose=Q,
                      time_limit_s=20.0)
    ended, _ = shown(view)
    view.start_episode(nxt)
    running, _ = shown(view)
    view.close()
    assert has(ended, "ended: success", "safety 3 events (jump=2,velocity=1) this episode")
    line = "  2 seed 9 success steps 30 sim 2.0s wall 0.4s handoffs 1 teleop steps 4 safety jump=2,velocity=1"
    assert "finished episodes\n" + line + "\n" in ended
    assert line in running and has(running, "episode 3 (4 of 4)")
    assert "ended" not in running.split("finished")[0]
    assert has(running, "command start guard")  # no step yet in the new episode


def test_without_assist_it_shows_the_episode_and_motion_only() -> None:
    view = LiveView(terminal()[0])
    view.start_episode(SPEC)
    view.step(record(5, "hold"))
    text, _ = shown(view)
    view.close()
    assert has(text, "episode 2 (3 of ?)", "command hold gripper 30.0 mm", "step 5 t 0.3")
    assert "supervisor" not in text and "confidence" not in text and "tau" not in text


def test_live_safety_counts_come_from_the_real_filter_during_the_episode() -> None:
    robot = load_robot("fr3")
    safety = SafetyFilter(robot, load_supervisor_config().safety, period_s=1 / 15)
    view = LiveView(terminal()[0], safety=safety)
    view.start_episode(SPEC)
    safety.reset()  # what SafetyFilterHook.on_episode_start does next
    assert has(shown(view)[0], "safety ok so far")
    safety.check(np.full(7, np.nan), 0.0, measured_q=robot.home, measured_dq=np.zeros(7), step=3)
    view.step(record(3, "hold"))
    text, _ = shown(view)
    view.close()
    assert has(text, "safety 1 events (non_finite=1) SAFE STOP so far")


def test_a_new_handoff_each_episode_restarts_the_counts() -> None:
    sup = supervisor()
    conf = TappedConfidence(ScheduledConfidence.parse("4-20", p_low=0.1))
    view = LiveView(terminal()[0], supervisor=sup, confidence=conf)
    view.start_episode(SPEC)
    drive(view, sup, conf)
    view.end_episode(result())
    view.start_episode(SPEC)
    sup.handoff = Handoff(load_supervisor_config().handoff)  # AssistHook.on_episode_start
    conf.reading(record(0).obs)
    view.step(record(0))
    text, _ = shown(view)
    view.close()
    assert has(text, "supervisor AUTONOMOUS handoffs 0 teleop steps 0")
    assert has(text, "confidence p - tau 0.40 schedule, 0 readings")


def test_the_live_display_redraws_from_its_thread_and_leaves_the_last_frame() -> None:
    console, out = terminal()
    stdout = sys.stdout
    sup = supervisor()
    conf = TappedConfidence(ScheduledConfidence.parse("4-20", p_low=0.1))
    view = LiveView(console, episodes=3, supervisor=sup, confidence=conf, refresh_per_second=20)
    view.start_episode(SPEC)
    try:
        assert view._live is not None and sys.stdout is stdout  # started, and nothing redirected
        drive(view, sup, conf)
        deadline = time.monotonic() + 5.0
        while view.frames < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert view.frames >= 2, "the refresh thread drew no frame"
        view.end_episode(result(assist={"handoffs": 1, "teleop_steps": 4}))
        console.print("episode   2 seed     9 success (the CLI's line)")
    finally:
        view.close()
    text = ANSI.sub("", out.getvalue())
    last = text[text.rindex("vlaconf-deploy cup_on_table"):]
    assert "ended: success" in last and "  2 seed 9 success steps 30" in last
    assert "(the CLI's line)\n╭─ vlaconf-deploy" in text  # printed above the view, which then redraws
    assert view.errors == 0 and view.render_errors == 0
    assert view._live is None
    view.close()  # twice is fine


@pytest.mark.parametrize("console", [
    Console(file=io.StringIO(), width=100),  # a pipe or a file: not a terminal
    Console(file=io.StringIO(), width=100, force_terminal=True, _environ={"TERM": "dumb"}),
], ids=["pipe", "dumb-terminal"])
def test_off_a_terminal_it_prints_nothing(console: Console) -> None:
    sup = supervisor()
    conf = TappedConfidence(ScheduledConfidence.parse("4-20", p_low=0.1))
    view = LiveView(console, episodes=3, supervisor=sup, confidence=conf, refresh_per_second=20)
    assert not LiveView.enabled_for(console) and not view.enabled
    view.start_episode(SPEC)
    drive(view, sup, conf)
    time.sleep(0.15)  # three refresh periods, had a Live started
    view.end_episode(result())
    view.close()
    assert isinstance(console.file, io.StringIO) and console.file.getvalue() == ""
    assert view.handoffs == 1 and view.teleop_steps == 4  # still counted, just not drawn


class BrokenLog:
    """A fake safety filter log whose counts cannot be read (a bug in a probe)."""

    @property
    def counts(self) -> dict[str, int]:
        raise RuntimeError("counts unavailable")


class BrokenSafety:
    log = BrokenLog()
    safe_stopped = False


def test_a_failing_frame_is_counted_shown_as_a_notice_and_never_raised(
        caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    thread_errors: list[object] = []
    monkeypatch.setattr(threading, "excepthook", thread_errors.append)
    console, out = terminal()
    view = LiveView(console, safety=BrokenSafety(), refresh_per_second=20)
    with caplog.at_level(logging.WARNING, logger="vlaconf.runtime.live_view"):
        view.start_episode(SPEC)
        try:
            view.step(record(0))
            text, _ = shown(view)
            deadline = time.monotonic() + 5.0
            while view.render_errors < 3 and time.monotonic() < deadline:  # the refresh thread too
                time.sleep(0.02)
        finally:
            view.close()
    assert "live view: frame failed" in text and view.render_errors >= 3 and view.frames == 0
    assert "frame failed" in ANSI.sub("", out.getvalue())
    assert thread_errors == [] and view.errors == 0
    assert len([r for r in caplog.records if "frame failed" in r.message]) == 1  # logged once


class BrokenSupervisor:
    @property
    def handoff(self) -> Handoff:
        raise RuntimeError("handoff unavailable")

    @property
    def trigger(self) -> Trigger:
        return supervisor().trigger


def test_a_failing_step_is_counted_logged_once_and_never_raised(caplog: pytest.LogCaptureFixture) -> None:
    view = LiveView(Console(file=io.StringIO()), supervisor=BrokenSupervisor())
    with caplog.at_level(logging.WARNING, logger="vlaconf.runtime.live_view"):
        view.start_episode(SPEC)
        for step in range(5):
            view.step(record(step))
        view.close()
    assert view.errors == 5
    assert [r.message for r in caplog.records if "failed" in r.message] == [
        "live view step 0 failed (counted; the loop goes on): RuntimeError: handoff unavailable"]


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"refresh_per_second": 0.0}, r"refresh_per_second must be in \[0.5, 20\] Hz, got 0.0"),
    ({"log_lines": 0}, "log_lines >= 1"),
    ({"chart_width": 4}, "chart_width >= 8"),
    ({"episodes": 0}, "episodes must be >= 1 or None, got 0"),
])
def test_bad_settings_are_refused(kwargs: dict[str, float], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        LiveView(Console(file=io.StringIO()), **kwargs)  # type: ignore[arg-type]


@pytest.mark.slow
def test_assisted_lockstep_episode_under_the_live_view() -> None:
    """The real loop, sim, AssistHook, simulated operator and safety filter, drawn live: the view's
    per-step counts agree with the hook's own episode report."""
    from tests.runtime.assisted_episode import run_assisted_episode

    console, out = terminal()
    views: list[LiveView] = []

    def sinks(parts):  # the view sees the hook, the tapped confidence and the filter
        views.append(LiveView(console, episodes=1, supervisor=parts.assist, confidence=parts.confidence,
                              safety=parts.safety, refresh_per_second=10))
        return views

    try:
        res = run_assisted_episode(sinks)
    finally:
        for v in views:
            v.close()
    view = views[0]
    notes = res.notes["assist"]
    assert isinstance(notes, dict) and res.success is True
    assert view.handoffs == notes["handoffs"] == 1 and view.teleop_steps == notes["teleop_steps"] > 0
    assert view.errors == 0 and view.render_errors == 0 and view.frames >= 2
    text = ANSI.sub("", out.getvalue())
    assert f"  0 seed 0 success steps {res.steps}" in text and "tau " in text
