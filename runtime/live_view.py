"""`LiveView`: a live terminal view of the running episode for `vlaconf-deploy` (rich).

A `StepSink`. During each episode it shows the task, episode index / total and seed, the
step and simulated time against the time limit, the command source, and, with `--assist`,
the supervisor state in the operator station's colours, this episode's confidence trace as
a chart with tau marked and the current p_t, handoffs and teleop steps so far; then the
safety filter's counts so far (given its `SafetyProbe`; else from `result.notes` at episode
end) and a short log of the finished episodes.

Timing: `step()` runs on the control loop's thread and only stores numbers and a reference
to the record (O(1), no rich call, no lock). `rich.live.Live` redraws from its own refresh
thread (`refresh_per_second`, 4 Hz by default) by rendering this object (`__rich_console__`),
which reads the stored numbers and the probes (tau, the handoff history, the safety counts).
Frames cost per refresh, not per step; `bench/live_view.py` measures both, and the loop's
overhead with and without a drawing view.

Not a terminal (CI, a pipe, a file, TERM=dumb): the view never starts and prints nothing, at
any time; the CLI's one line per episode is the whole output there. `LiveView.enabled_for`
is the test the CLI's default uses. Like `TelemetrySink`, it never raises into the loop: a
failure in a sink method or in a frame is caught, counted (`errors`, `render_errors`) and
logged once.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Protocol

import numpy as np
from rich.console import Console, ConsoleOptions, Group, RenderableType, RenderResult
from rich.live import Live
from rich.panel import Panel
from rich.progress_bar import ProgressBar
from rich.segment import Segment
from rich.table import Table
from rich.text import Text

from vlaconf.runtime.episode import EpisodeResult, EpisodeSpec, StepRecord
from vlaconf.supervisor.handoff import State
from vlaconf.teleop.station_view import confidence_chart, state_badge

if TYPE_CHECKING:
    from vlaconf.runtime.sources import TappedConfidence
    from vlaconf.runtime.telemetry import SupervisorProbe

log = logging.getLogger(__name__)
_TELEOP = State.TELEOP  # a module constant: no class attribute lookup per step
SOURCE_STYLE = {"policy": "green", "teleop": "bold magenta", "transition": "bold blue", "hold": "yellow"}
OUTCOME = {True: ("success", "green"), False: ("failure", "red"), None: ("unlabelled", "yellow")}


class SafetyLog(Protocol):
    @property
    def counts(self) -> Mapping[str, int]: ...


class SafetyProbe(Protocol):
    """What the view reads of the safety filter (a `SafetyFilter` is one): this episode's
    violation counts per rule, updated by `check` on the loop thread, read by the refresh thread."""

    @property
    def log(self) -> SafetyLog: ...

    @property
    def safe_stopped(self) -> bool: ...


class LiveView:
    """`StepSink` drawing the running episode under `rich.live.Live` on `console` (a terminal).

    episodes: the run's episode count (shown as index / total; None = unknown);
    supervisor, confidence: the `AssistHook` and the `TappedConfidence` around its source
    (both None without --assist: the view then shows the episode and motion only);
    safety: the safety filter, for counts during the episode (None: counts at episode end).
    """

    def __init__(self, console: Console, *, episodes: int | None = None,
                 supervisor: SupervisorProbe | None = None, confidence: TappedConfidence | None = None,
                 safety: SafetyProbe | None = None, refresh_per_second: float = 4.0, log_lines: int = 6,
                 chart_width: int = 60):
        """refresh_per_second: frames per second drawn by the refresh thread; 4 (rich's default)
        follows a 15 Hz loop closely enough for a person and keeps the thread's GIL time small.
        log_lines: finished episodes listed (the CLI's lines above the view keep them all).
        chart_width: most confidence readings drawn (4 s at 15 Hz); narrower on a narrow terminal."""
        if not 0.5 <= refresh_per_second <= 20.0:
            raise ValueError(f"LiveView refresh_per_second must be in [0.5, 20] Hz, got {refresh_per_second}")
        if log_lines < 1 or chart_width < 8:
            raise ValueError(f"LiveView needs log_lines >= 1 and chart_width >= 8, got {log_lines} and "
                             f"{chart_width}")
        if episodes is not None and episodes < 1:
            raise ValueError(f"LiveView episodes must be >= 1 or None, got {episodes}")
        self.console, self.episodes = console, episodes
        self.supervisor, self.confidence, self.safety = supervisor, confidence, safety
        self.refresh_per_second, self.chart_width = refresh_per_second, chart_width
        self.enabled = self.enabled_for(console)
        self.errors = 0  # sink calls that failed (caught; the loop went on)
        self.render_errors = 0  # frames that failed to build (the view shows a one-line notice)
        self.frames = 0  # frames built
        self.finished: deque[Text] = deque(maxlen=log_lines)  # outcome lines, newest last
        self._live: Live | None = None
        self._closed = False
        self._reset(None)

    @staticmethod
    def enabled_for(console: Console) -> bool:
        """Whether a live view belongs on `console`: a terminal that can move its cursor (not a
        pipe, a file, CI's log or TERM=dumb, where every redraw would be a new block of text)."""
        return console.is_terminal and not console.is_dumb_terminal

    def _reset(self, spec: EpisodeSpec | None) -> None:
        # Written by the loop thread, read by the refresh thread: plain attribute assignments and
        # list appends, each atomic under the GIL; a frame may mix two consecutive steps.
        self.spec = spec
        self.result: EpisodeResult | None = None
        self.record: StepRecord | None = None
        self.wall0 = time.perf_counter()
        self.trace: list[float] = []  # this episode's confidence readings, in step order
        self.p: float | None = None  # this step's reading (None: this step had none)
        self.state: str | None = None
        self.teleop_steps = self.starved = 0

    # --- StepSink -------------------------------------------------------------------------

    def start_episode(self, spec: EpisodeSpec) -> None:
        try:
            self._reset(spec)
            if self.enabled and self._live is None and not self._closed:
                # No stdout/stderr redirection: a stray print() on the loop thread then never waits
                # for the console's lock while a frame is written (at worst it tears one frame).
                # The CLI's own console.print lines go above the view.
                self._live = Live(self, console=self.console, refresh_per_second=self.refresh_per_second,
                                  transient=False, redirect_stdout=False, redirect_stderr=False)
                self._live.start()
        except Exception as exc:  # no view is better than no run
            self._failed("start", exc)
            self.enabled = False

    def step(self, record: StepRecord) -> None:
        """O(1): a few attribute writes; the refresh thread turns them into a frame."""
        try:
            self.record = record
            if record.starved:
                self.starved += 1
            conf = self.confidence
            if conf is not None:  # per step: the tap keeps only the current step's reading
                p = self.p = conf.reading_at(record.obs.step)
                if p is not None and p == p:  # NaN never charts
                    self.trace.append(p)
            sup = self.supervisor
            if sup is not None:
                state = self.state = sup.handoff.state  # a StrEnum is its str (`.value` costs more)
                if state is _TELEOP:
                    self.teleop_steps += 1
        except Exception as exc:  # the view must never stop the robot's loop
            self._failed(f"step {record.step}", exc)

    @property
    def handoffs(self) -> int:
        """Handoffs (entries into ENGAGING) this episode, from the supervisor's change history;
        read when a frame is drawn, not per step (AssistHook makes a new Handoff each episode)."""
        if self.supervisor is None:
            return 0
        return sum(1 for change in self.supervisor.handoff.history if change[2] is State.ENGAGING)

    def end_episode(self, result: EpisodeResult) -> None:
        try:
            self.result = result
            self.finished.append(outcome_line(result))
        except Exception as exc:
            self._failed("end", exc)

    def close(self) -> None:
        """Stop the refresh thread; the last frame stays on the terminal (transient=False)."""
        self._closed = True
        live, self._live = self._live, None
        if live is not None:
            try:
                live.stop()
            except Exception as exc:
                self._failed("close", exc)

    def _failed(self, where: str, exc: Exception) -> None:
        self.errors += 1
        if self.errors == 1:
            log.warning("live view %s failed (counted; the loop goes on): %s: %s", where,
                        type(exc).__name__, exc)

    # --- rendering (refresh thread) ---------------------------------------------------------

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        try:
            lines = console.render_lines(self.frame(options.max_width), options, pad=False)
            self.frames += 1
        except Exception as exc:  # a frame's failure must not kill the refresh thread
            self.render_errors += 1
            if self.render_errors == 1:
                log.warning("live view frame failed (counted; shown as a notice): %s: %s",
                            type(exc).__name__, exc)
            notice = Text(f"live view: frame failed ({self.render_errors}x), the run goes on", style="red")
            lines = console.render_lines(notice, options, pad=False)
        yield from _joined(lines)

    def frame(self, width: int = 100) -> RenderableType:
        """The whole view, from what the loop stored; `width`: the console's columns."""
        grid = Table.grid(padding=(0, 1))
        grid.add_column(style="dim", no_wrap=True)
        grid.add_column()
        spec, rec = self.spec, self.record
        grid.add_row("episode", self._episode_text(spec))
        if spec is not None:
            grid.add_row("time", self._time_row(spec, rec, width))
            grid.add_row("command", self._command_text(rec))
        if self.supervisor is not None:
            grid.add_row("supervisor", self._supervisor_text())
        if self.confidence is not None:
            tau = None if self.supervisor is None else float(self.supervisor.trigger.tau)
            grid.add_row("confidence", self._confidence_text(tau))
            trace = self.trace[-self.chart_width:]
            grid.add_row("", confidence_chart(trace, tau, width=max(8, min(self.chart_width, width - 30))))
        grid.add_row("safety", self._safety_text())
        title = Text("vlaconf-deploy " + (spec.task if spec is not None else ""), style="bold")
        parts: list[RenderableType] = [Panel(grid, title=title, title_align="left", border_style="cyan")]
        if self.finished:
            parts.append(Text("finished episodes", style="dim"))
            parts.extend(list(self.finished))
        return Group(*parts)

    def _episode_text(self, spec: EpisodeSpec | None) -> Text:
        if spec is None:
            return Text("starting", style="dim")
        total = "?" if self.episodes is None else str(self.episodes)
        # The index as the CLI's episode lines print it (from 0), then the run's progress.
        t = Text(f"{spec.index} ({spec.index + 1} of {total})  seed {spec.seed}  ")
        t.append(f'"{spec.instruction}"', style="italic")
        res = self.result
        if res is not None and res.spec is spec:
            word, style = OUTCOME[res.success]
            t.append("  ended: ")
            t.append(word, style=style)
        return t

    def _time_row(self, spec: EpisodeSpec, rec: StepRecord | None, width: int) -> Table:
        row = Table.grid(padding=(0, 1))
        t = 0.0 if rec is None else rec.t
        step = "-" if rec is None else str(rec.step)
        wall = time.perf_counter() - self.wall0
        rate = f"{t / wall:4.1f}x real time" if rec is not None and wall > 0.5 else ""
        row.add_row(Text(f"step {step:>4}  t {t:5.1f} / {spec.time_limit_s:.1f} s"),
                    ProgressBar(total=max(spec.time_limit_s, 1e-9), completed=min(t, spec.time_limit_s),
                                width=max(10, min(30, width - 60))),
                    Text(rate, style="dim"))
        return row

    def _command_text(self, rec: StepRecord | None) -> Text:
        if rec is None:
            return Text("start guard (moving to the start pose)", style="dim")
        src = rec.command.source
        t = Text()
        t.append(src, style=SOURCE_STYLE.get(src, "bold"))
        t.append(f"  gripper {rec.obs.gripper_width * 1e3:4.1f} mm  |dq| max "
                 f"{float(np.max(np.abs(rec.obs.dq))):.2f} rad/s  cycle {rec.cycle_ms:.1f} ms")
        t.append(f"  starved {self.starved}", style="yellow" if self.starved else "dim")
        return t

    def _supervisor_text(self) -> Text:
        t = Text()
        if self.state is None:
            t.append("-", style="dim")
        else:
            t.append_text(state_badge(self.state))
        t.append(f"  handoffs {self.handoffs}  teleop steps {self.teleop_steps}")
        return t

    def _confidence_text(self, tau: float | None) -> Text:
        assert self.confidence is not None
        p, trace = self.p, self.trace
        t = Text()
        if p is not None and p == p:
            t.append(f"p {p:.2f}", style="bold red" if tau is not None and p < tau else "bold green")
        else:
            t.append("p -", style="dim")
            if trace:
                t.append(f" (last {trace[-1]:.2f})", style="dim")
        t.append(f"  tau {'-' if tau is None else f'{tau:.2f}'}")
        t.append(f"  {self.confidence.name}, {len(trace)} readings, newest right", style="dim")
        return t

    def _safety_text(self) -> Text:
        if self.safety is not None and self.spec is not None and self.result is None:
            live = dict(self.safety.log.counts)  # one C-level copy: the loop thread may add a rule
            return _counts_text(live, self.safety.safe_stopped, "so far")
        res = self.result
        if res is not None and res.spec is self.spec:
            counts = res.notes.get("safety_counts")
            return _counts_text(counts if isinstance(counts, dict) else {},
                                bool(res.notes.get("safe_stopped", False)), "this episode")
        return Text("counted at episode end", style="dim")


def outcome_line(r: EpisodeResult) -> Text:
    """One finished episode: outcome, steps, simulated time, handoffs, teleop steps, safety."""
    word, style = OUTCOME[r.success]
    t = Text(f"{r.spec.index:3d} seed {r.spec.seed} ")
    t.append(word, style=style)
    t.append(f" steps {r.steps} sim {r.sim_duration_s:.1f}s wall {r.wall_duration_s:.1f}s")
    assist = r.notes.get("assist")
    if isinstance(assist, dict):
        t.append(f" handoffs {assist.get('handoffs', 0)} teleop steps {assist.get('teleop_steps', 0)}")
    counts = r.notes.get("safety_counts")
    t.append(" safety ")
    t.append_text(_counts_text(counts if isinstance(counts, dict) else {},
                               bool(r.notes.get("safe_stopped", False)), "", total=False))
    if r.reason not in ("success", "time_limit"):
        t.append(f" {r.reason}", style="dim")
    t.no_wrap, t.overflow = True, "ellipsis"  # one line per episode, whatever the width
    return t


def _counts_text(counts: Mapping[str, object], safe_stopped: bool, when: str, *, total: bool = True) -> Text:
    """Safety violation counts per rule ("ok" when none); `total` leads with their sum."""
    t = Text()
    per_rule = ",".join(f"{k}={v}" for k, v in sorted(counts.items()))
    if not counts:
        t.append("ok", style="green")
    elif total:
        n = sum(v for v in counts.values() if isinstance(v, int))
        t.append(f"{n} events", style="yellow")
        t.append(f" ({per_rule})")
    else:
        t.append(per_rule, style="yellow")
    if safe_stopped:
        t.append(" SAFE STOP", style="bold white on red")
    if when:
        t.append(f" {when}", style="dim")
    return t


def _joined(lines: Iterable[list[Segment]]) -> Iterable[Segment]:
    """Rendered lines as one segment stream, each ended by a newline (as rich's own renderables)."""
    for line in lines:
        yield from line
        yield Segment.line()
