"""The station's terminal view (rich): one panel per robot, the station's state, keys and events.

`render(views, status)` builds the whole screen from `RobotView`s (runtime/station.py)
and the app's `StationStatus`; the CLI redraws it under `rich.live.Live` about 10
times a second, and line mode prints it once on `s`. Per robot: whether it is on the
network (or how long it has been silent), episode and step, the supervisor state in
its colour, an e-stop latch, who holds the robot, the open alert and how long it has
been open (on this station's clock, so robot and station clocks need not agree), the
confidence trace as a small chart with tau marked, and the last episode's outcome.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from rich.console import Group, RenderableType
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from vlaconf.runtime.station import RobotView

STATE_STYLE = {
    "autonomous": "bold green",
    "alert": "bold black on yellow",
    "engaging": "bold cyan",
    "teleop": "bold white on magenta",
    "returning": "bold blue",
    "safe_stop": "bold white on red",
}
BLOCKS = " ▁▂▃▄▅▆▇█"  # eighths of a cell, bottom up
SILENT_S = 1.0  # [s] no telemetry for longer than this is shown (a robot at 15 Hz sends every 67 ms)
HELP = ("c claim  space pedal (claim/release)  r release  e E-STOP  u resume  C take unasked  "
        "n/tab next robot  q quit")
SIM_HELP = "sim device: 1-7 joint  +/- nudge  0 nudges to zero  g gripper"


@dataclass
class Counters:
    sent: int = 0  # leader readings published
    stale: int = 0  # streamer ticks with a stale device
    faults: int = 0  # streamer ticks with a faulted device
    send_errors: int = 0  # publishes zenoh refused
    granted: int = 0
    denied: int = 0
    no_answer: int = 0  # verbs that got no usable answer


@dataclass
class StationStatus:
    """What the view shows besides the robot views (copied out under the app's lock)."""

    station: str
    device: str
    simulated: bool
    focus: str | None
    holding: str | None
    streaming: str | None
    device_note: str | None  # the device's last complaint (stale, fault), None when fine
    joint: int  # sim jog: selected joint (1-based)
    offsets: list[float] | None  # sim jog offsets [rad] while holding
    gap_rad: float | None  # largest |leader - follower| over the joints, focused robot
    counters: Counters
    malformed: int
    alive: dict[str, bool]
    alert_age_s: dict[str, float]
    silent_s: dict[str, float]
    log: list[str] = field(default_factory=list)


def confidence_chart(values: Sequence[float], tau: float | None, *, width: int = 48,
                     height: int = 4) -> Text:
    """The newest `width` readings p in [0, 1] as columns `height` rows tall, red below tau and
    green at or above it, the tau level drawn as a dotted edge where no column covers it."""
    vals = list(values)[-width:]
    cols: list[float | None] = [None] * (width - len(vals)) + [float(v) for v in vals]
    tau_row = None if tau is None else min(height - 1, max(0, math.ceil(tau * height) - 1))
    out = Text()
    for row in range(height - 1, -1, -1):  # the top row first
        out.append("1.0 " if row == height - 1 else ("0.0 " if row == 0 else "    "), style="dim")
        for p in cols:
            out.append(*_cell(p, row, height, tau, tau_row))
        if row == tau_row:
            out.append(f" tau {tau:.2f}", style="yellow")
        if row:
            out.append("\n")
    return out


def _cell(p: float | None, row: int, height: int, tau: float | None, tau_row: int | None) -> tuple[str, str]:
    fill = 0.0 if p is None else min(1.0, max(0.0, p * height - row))
    char = BLOCKS[round(fill * 8)]
    if p is not None and row == 0 and char == " ":
        char = BLOCKS[1]  # a reading always shows, even p = 0
    if char == " ":
        return ("▔", "yellow dim") if row == tau_row else (" ", "")
    return char, ("red" if tau is not None and p is not None and p < tau else "green")


def render(views: dict[str, RobotView], status: StationStatus, *, width: int = 48) -> RenderableType:
    """The whole station screen; `width` is the confidence chart's columns (readings shown)."""
    names = sorted(views.keys() | status.alive.keys())
    panels = [robot_panel(views.get(r) or RobotView(r), status, width=width) for r in names]
    if not panels:
        panels = [Panel(Text("no robot heard yet (is the robot running with --telemetry, and is "
                             "--connect its endpoint?)", style="yellow"), title="robots")]
    log = Text("\n".join(status.log[-8:]) or "-", style="dim")
    keys = Text(HELP + ("\n" + SIM_HELP if status.simulated else ""), style="bold")
    return Group(_header(status), *panels, Panel(log, title="events"), _counters(status), keys)


def _header(s: StationStatus) -> Text:
    t = Text()
    t.append("VLAConf operator station ", style="bold")
    t.append(s.station, style="bold cyan")
    t.append("   device ")
    t.append(s.device, style="bold")
    if s.simulated:
        t.append("  SIMULATED DEVICE (no leader arm, no person)", style="bold black on yellow")
    t.append("   holding ")
    t.append(s.holding or "nothing", style="bold magenta" if s.holding else "dim")
    if s.streaming and s.streaming != s.holding:
        t.append(f" (claim of {s.streaming} pending, streaming)", style="cyan")
    if s.device_note:
        t.append(f"\ndevice: {s.device_note}", style="bold red")
    if s.offsets is not None:
        t.append(f"\nsim nudges [rad] {s.offsets} (joint {s.joint} selected)", style="yellow")
    return t


def _counters(s: StationStatus) -> Text:
    c = s.counters
    return Text(f"leader readings sent {c.sent}  stale {c.stale}  faults {c.faults}  send errors "
                f"{c.send_errors}  claims granted {c.granted} refused {c.denied}  no answer {c.no_answer}  "
                f"malformed telemetry {s.malformed}", style="dim")


def robot_panel(v: RobotView, s: StationStatus, *, width: int = 48) -> Panel:
    grid = Table.grid(padding=(0, 1))
    grid.add_column(style="dim", no_wrap=True)
    grid.add_column()
    grid.add_row("network", _presence(v.robot, s))
    grid.add_row("episode", _episode(v))
    grid.add_row("supervisor", _supervisor(v))
    grid.add_row("holder", _holder(v, s.station))
    grid.add_row("alert", _alert(v, s.alert_age_s.get(v.robot)))
    trace = list(v.confidence)
    tau = _tau(v)
    last = f"p {trace[-1].p:.2f}" if trace else "no reading yet"
    grid.add_row("confidence", Text(f"{last}  ({len(trace)} readings, newest right)"))
    grid.add_row("", confidence_chart([m.p for m in trace], tau, width=width))
    if s.focus == v.robot and s.gap_rad is not None:
        grid.add_row("leader", Text(f"largest joint gap to the follower {s.gap_rad:.2f} rad "
                                    "(the robot engages only within its limit, 0.8 rad by default)"))
    focused = s.focus == v.robot
    return Panel(grid, title=Text(("▶ " if focused else "") + v.robot, style="bold"),
                 border_style="bold cyan" if focused else "dim", title_align="left")


def _presence(robot: str, s: StationStatus) -> Text:
    alive, silent = s.alive.get(robot), s.silent_s.get(robot)
    if alive is False:
        return Text("gone (left the network)", style="bold red")
    if silent is not None and silent > SILENT_S:
        return Text(f"silent for {silent:.1f} s", style="yellow")
    return Text("online", style="green")


def _episode(v: RobotView) -> Text:
    e, st = v.episode, v.state
    t = Text()
    if e is not None and e.kind == "end":
        mark = {True: ("success", "green"), False: ("failure", "red"), None: ("unlabelled", "yellow")}
        word, style = mark[e.success]
        t.append(f"{e.episode} {e.task} ended: ")
        t.append(word, style=style)
        t.append(f", {e.steps} steps, handoffs {e.summary.get('handoffs', '-')}, teleop steps "
                 f"{e.summary.get('teleop_steps', '-')} ({e.reason})")
        return t
    if e is not None:
        t.append(f"{e.episode} {e.task} (seed {e.seed}) ")
    if st is not None:
        t.append(f"step {st.step}  t {st.t:.1f} s  source ")
        t.append(st.source, style="magenta" if st.source == "teleop" else "")
        if st.starved:
            t.append("  starved", style="yellow")
    return t if t.plain else Text("-", style="dim")


def _supervisor(v: RobotView) -> Text:
    sup, status = v.supervisor, v.status
    state = sup.state if sup is not None else (status.state if status is not None else None)
    estopped = sup.estopped if sup is not None else (status.estopped if status is not None else False)
    t = Text()
    if state is None:
        t.append("no handoff runs" if sup is not None else "-", style="dim")
    else:
        t.append_text(state_badge(state))
    if estopped:
        t.append("  E-STOP LATCHED (u resumes)", style="bold white on red")
    if sup is not None:
        t.append(f"  handoffs this episode {sup.handoffs}")
    return t


def state_badge(state: str) -> Text:
    """A supervisor state in its colour (AUTONOMOUS green ... SAFE_STOP white on red)."""
    return Text(f" {state.upper()} ", style=STATE_STYLE.get(state, "bold"))


def _holder(v: RobotView, station: str) -> Text:
    h = v.holder.holder if v.holder is not None else (
        v.supervisor.holder if v.supervisor is not None else (v.status.holder if v.status else None))
    if h is None:
        return Text("nobody (the policy or the supervisor drives)", style="dim")
    if h == station:
        return Text(f"you ({h})", style="bold magenta")
    return Text(h, style="bold")


def _alert(v: RobotView, age_s: float | None) -> Text:
    a = v.alert
    if a is None:
        return Text("none open", style="dim")
    age = "" if age_s is None else f", open {age_s:.1f} s"
    p = "-" if a.p is None else f"{a.p:.2f}"
    tau = "-" if a.tau is None else f"{a.tau:.2f}"
    return Text(f"OPEN {a.id} at step {a.step}: p {p} < tau {tau}{age}  (c claims)", style="bold yellow")


def _tau(v: RobotView) -> float | None:
    for m in reversed(v.confidence):
        if m.tau is not None:
            return m.tau
    return v.supervisor.tau if v.supervisor is not None else None
