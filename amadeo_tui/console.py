"""``amadeo console``: the session console, a Textual app for a terminal (SSH, 80x24,
256 colours, no mouse needed).

Left: per-finger bars of position and force, and the five sensitivity knobs. Right: a
rolling graph of the selected finger (position against target, force against the
desired assistance) and the learning panel. Top: the session line and the alarm line;
bottom: the status bar. Every action has a key (``?`` lists them); the protective stop
(space) works from every screen. The session runs in a runner (``runner_protocol.Runner``:
a thread, a process, or a recording played back); the UI reads a snapshot 20 times a
second.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np
from rich.text import Text
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.css.query import NoMatches
from textual.events import Click
from textual.message import Message
from textual.screen import ModalScreen, Screen
from textual.widget import Widget
from textual.widgets import Footer, Static

from amadeo_console.core.protocol import FINGERS, Mode
from amadeo_console.core.rlnn import learning_summary
from amadeo_console.tui import bars, braille
from amadeo_console.tui.logs import LOGGER, log_alarms
from amadeo_console.tui.palette import Palette, palette_for
from amadeo_console.tui.runner_protocol import Runner
from amadeo_console.tui.settings import Choice, SettingsScreen
from amadeo_console.tui.snapshot import Snapshot

FRAME_S = 1 / 20
FORCE_RANGE_N = 20.0
"""The finger panel's force bars span +-this."""
CHART_FORCE_N = 10.0
"""The finger's force chart spans +-this."""
WINDOWS_S = (10.0, 5.0, 2.0)
"""The finger's chart's windows (``w`` steps through them), s: within the snapshot's
10 s of history."""
ALARM_BACKGROUND = "#b00000"
ALARM_STYLE = f"bold #ffffff on {ALARM_BACKGROUND}"
"""Alarms (the alarm line, a link that is not ok): white on dark red, a contrast of
7.4:1 (WCAG asks 4.5:1), and still red and white in 256 colours."""
_SESSION_LABELS = {"gone": "NO SESSION", "silent": "SESSION SILENT"}
"""The status bar's word where there is no link to speak of: the session process is
gone, or not answering (``runner.ProcessRunner``)."""

KEYS = (
    ("space", "PROTECTIVE STOP (from every screen)"),
    ("r", "reset a stop or a SAFE device"),
    ("s", "start the session"),
    ("p", "pause / resume"),
    ("m", "mode: ACTIVE / PASSIVE"),
    ("c", "settings: patient, hidden units, learning rate"),
    ("1-5", "select a finger for the graph"),
    ("w", "the graph's window: 10, 5, 2 s"),
    ("tab", "next knob; left/right +-1 %, shift +-10 %"),
    ("?", "this help (escape closes)"),
    ("q", "quit (or ctrl+c): device IDLE, recording done"),
)


SPARKS = "▁▂▃▄▅▆▇█"
ASCII_SPARKS = "_.-=*#"


def sparkline(values: np.ndarray, width: int, ascii_only: bool = False) -> str:
    """Positive finite ``values`` resampled to at most ``width`` columns, on a log scale
    (an error spans decades)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v) & (v > 0)]
    if len(v) == 0:
        return " " * width
    v = v[np.linspace(0, len(v) - 1, min(width, len(v))).round().astype(int)]
    logs = np.log10(v)
    lo, hi = float(logs.min()), float(logs.max())
    span = hi - lo if hi > lo else 1.0
    marks = ASCII_SPARKS if ascii_only else SPARKS
    idx = np.round((logs - lo) / span * (len(marks) - 1)).astype(int)
    return "".join(marks[k] for k in idx).ljust(width)


class Knob(Widget, can_focus=True):
    """One finger's sensitivity, 0-100 %."""

    BINDINGS = [
        Binding("left", "nudge(-1)", "-1 %", show=False),
        Binding("right", "nudge(1)", "+1 %", show=False),
        Binding("shift+left", "nudge(-10)", "-10 %", show=False),
        Binding("shift+right", "nudge(10)", "+10 %", show=False),
    ]

    class Changed(Message):
        def __init__(self, finger: int, value: int) -> None:
            super().__init__()
            self.finger = finger
            self.value = value

    def __init__(self, finger: int, value: int, *, read_only: bool = False) -> None:
        super().__init__(id=f"knob-{finger}")
        self.finger = finger
        self.value = value
        self.read_only = read_only
        """A replay's: shown as the file has it (``show``), never focused or changed."""
        self.can_focus = not read_only

    def show(self, value: int) -> None:
        """Show ``value`` without asking for it (a replay's knobs follow the file)."""
        if value != self.value:
            self.value = value
            self.refresh()

    def render(self) -> Text:
        """A slider: the finger, a track filled to a handle at the value, the value; the
        focused knob has a marker and is bold (and its row lit by the stylesheet)."""
        p: Palette = getattr(self.app, "palette", palette_for())
        g = p.glyphs
        width = max(5, self.size.width - 15)
        at = round(self.value / 100 * (width - 1))
        focus = self.has_focus
        out = Text(no_wrap=True, overflow="crop")
        out.append("▸" if focus and not p.ascii else ">" if focus else " ", style=p.knob)
        out.append(f"{FINGERS[self.finger]:<7}", style="bold" if focus else p.text)
        out.append(g.knob_fill * at, style=p.knob)
        out.append(g.knob_handle, style=f"bold {p.knob}")
        out.append(g.knob_track * (width - 1 - at), style=p.muted)
        out.append(f" {self.value:3d} %", style="bold" if focus else p.text)
        return out

    def set_value(self, value: int) -> None:
        if self.read_only:
            return
        value = max(0, min(100, value))
        if value != self.value:
            self.value = value
            self.refresh()
            self.post_message(self.Changed(self.finger, value))

    def action_nudge(self, step: int) -> None:
        self.set_value(self.value + step)

    def on_click(self, event: Click) -> None:
        width = max(5, self.size.width - 15)
        self.set_value(round((event.x - 8) / (width - 1) * 100))

    def on_focus(self) -> None:
        self.refresh()

    def on_blur(self) -> None:
        self.refresh()


def protective_stop_holds(s: Snapshot) -> bool:
    """Does a protective stop hold: the device says STOPPED, or the session latched
    one (the runner's alarm line says so)?"""
    return s.link == "STOPPED" or any("PROTECTIVE STOP" in a for a in s.alarms)


class ModeSwitch(Static):
    """The mode, as a two-way switch: the mode in effect lit, the other dim; a click
    toggles it (as ``m`` does)."""

    class Toggled(Message):
        pass

    shown: Mode | None = None

    def show(self, mode: Mode, p: Palette) -> None:
        if mode == self.shown:
            return
        self.shown = mode
        out = Text(no_wrap=True, overflow="crop")
        out.append("mode ", style=p.on_bar)
        for m in (Mode.ACTIVE, Mode.PASSIVE):
            on = m == mode
            style = f"bold {p.background} on {p.knob}" if on else p.on_bar
            out.append(f" {m.name} ", style=style)
        self.update(out)

    def on_click(self) -> None:
        self.post_message(self.Toggled())


class HelpScreen(ModalScreen[None]):
    BINDINGS = [Binding("escape,question_mark,q", "dismiss", "close")]

    def __init__(self, keys: tuple[tuple[str, str], ...] = KEYS) -> None:
        super().__init__()
        self.keys = keys

    def compose(self) -> ComposeResult:
        lines = "\n".join(f"  {key:<7} {what}" for key, what in self.keys)
        yield Static(f"Keys\n\n{lines}\n\n  escape closes this screen", id="help")


class ConsoleApp(App[None]):
    """The session console. ``runner`` is made by ``make_runner(patient)`` on start, so
    the patient can be chosen first (``c``); a given ``runner`` starts ready."""

    CSS_PATH = "console.tcss"
    TITLE = "Amadeo console"
    ENABLE_COMMAND_PALETTE = False
    """Every action has its key and is in the help (``?``)."""
    KEYS = KEYS
    READ_ONLY = False
    """A replay: the knobs follow the recording and nothing is sent anywhere."""
    BINDINGS = [
        Binding("space", "stop", "STOP", priority=True),
        Binding("r", "reset", "reset"),
        Binding("s", "start", "start"),
        Binding("p", "pause", "pause"),
        Binding("m", "mode", "mode"),
        Binding("c", "settings", "settings"),
        Binding("question_mark", "help", "help"),
        Binding("q", "quit", "quit"),
        # Textual's own ctrl+c only says how to quit: here it quits, as in a shell.
        Binding("ctrl+c", "quit", show=False, priority=True),
        *[Binding(str(i + 1), f"select({i})", show=False) for i in range(5)],
        Binding("w", "window", show=False),
    ]

    def __init__(
        self,
        runner: Runner,
        *,
        frozen: Snapshot | None = None,
        on_exit: Callable[[], None] | None = None,
        ascii_only: bool = False,
    ) -> None:
        super().__init__()
        self.palette = palette_for(ascii_only=ascii_only, mono=self.no_color)
        """Colours and glyphs (``NO_COLOR``: monochrome; ``--ascii``: no UTF-8)."""
        self.window_s = WINDOWS_S[0]
        self._stopped_shown = False
        self._graph_drawn: tuple[tuple[object, ...], float] | None = None
        """What the graph was last drawn for, and the session time then."""
        self.runner = runner
        self.frozen = frozen
        """A fixed snapshot to show instead of the live one (snapshot tests)."""
        self.selected = 2
        self._on_exit = on_exit
        self._shown: Snapshot | None = None
        self._main: Screen[object] | None = None
        self._paused = False
        self._frames = 0
        """Frames drawn (the status bar shows the rate; ``frame_rate`` the mean)."""
        self._frame_times: deque[float] = deque(maxlen=41)
        self._first_frame: float | None = None
        self._texts: dict[str, Text] = {}
        self._alarm_kinds: set[str] = set()
        """The alarms shown (their kinds), for the log (``amadeo_tui.logs``)."""
        self._mode = runner.snapshot().mode
        """The main screen, drawn also while the help screen is over it."""

    # -- layout -------------------------------------------------------------------------
    def compose(self) -> ComposeResult:
        with Horizontal(id="header"):
            yield Static(id="session")
            yield ModeSwitch(id="mode")
        yield Static(id="alarm")
        with Horizontal(id="main"):
            with Vertical(id="left"):
                yield Static(id="bars", classes="panel")
                sens = self.snap().sensitivity
                with Vertical(id="knobs", classes="panel"):
                    for i in range(5):
                        yield Knob(i, round(sens[i] * 100), read_only=self.READ_ONLY)
                yield Static(id="events", classes="panel")
            with Vertical(id="right"):
                yield Static(id="graph", classes="panel")
                yield Static(id="learning", classes="panel")
        yield Static(id="status")
        yield Footer()

    def _borders(self, stopped: bool) -> None:
        """The panels' borders: ASCII ones for ``--ascii``; heavy and red while a
        protective stop holds."""
        p = self.palette
        kind = "heavy" if stopped and not p.ascii else p.glyphs.border
        for panel in self.query(".panel"):
            panel.styles.border = (kind, p.beyond if stopped else p.muted)

    def _titles(self) -> None:
        """The panels' borders, titles and legends."""
        p = self.palette
        self.set_class(p.ascii, "ascii")  # the help and settings screens' borders too
        self._borders(False)
        for panel in self.query(".panel"):
            panel.styles.border_title_color = p.text
            panel.styles.border_subtitle_color = p.muted
        g = p.glyphs
        bars_ = self.query_one("#bars")
        bars_.border_title = f"Fingers {g.beyond_low} ext {g.centre} grasp {g.beyond_high}"
        full = g.eighths[8]
        bars_.border_subtitle = (
            f"[{p.position}]{full}[/] pos [{p.target}]{g.marker}[/] target "
            f"[{p.force}]{full}[/] force [{p.assist}]{g.marker}[/] assist"
        )
        solid, dots = ("━", "┄") if not p.ascii else ("*", ".")
        self.query_one("#graph").border_subtitle = (
            f"[{p.position}]{solid}[/]pos [{p.target}]{dots}[/]target "
            f"[{p.force}]{solid}[/]force [{p.assist}]{dots}[/]assist"
        )
        self.query_one("#knobs").border_title = "Sensitivity"
        self.query_one("#events").border_title = "Events"
        self.query_one("#learning").border_title = "Learning"

    def on_mount(self) -> None:
        self._titles()
        if self.frozen is None:
            self.set_interval(FRAME_S, self.refresh_view)
        # Drawn again once laid out (sizes are known then), and on every resize.
        self.call_after_refresh(self.refresh_view)
        # SIGHUP (the SSH connection dropped) and SIGTERM quit like q. Not everywhere
        # (Windows).
        for name in ("SIGHUP", "SIGTERM"):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError, AttributeError):
                asyncio.get_running_loop().add_signal_handler(getattr(signal, name), self.exit)

    def on_resize(self) -> None:
        self.call_after_refresh(self.refresh_view)

    def snap(self) -> Snapshot:
        return self.frozen if self.frozen is not None else self.runner.snapshot()

    # -- drawing ------------------------------------------------------------------------
    def refresh_view(self) -> None:
        """Draw the main screen (under the help screen too) from the newest snapshot."""
        try:
            self._draw(self.screen_stack[0])
        except (NoMatches, IndexError):
            return  # shutting down: the widgets are gone

    def _draw(self, main: Screen[object]) -> None:
        self._main = main  # the helpers below read their widgets' sizes from it
        s = self.snap()
        self._shown = s
        self._frames += 1
        self._frame_times.append(time.monotonic())
        if self._first_frame is None:
            self._first_frame = self._frame_times[-1]
        self._put("#session", self.session_text(s))
        self._main.query_one("#mode", ModeSwitch).show(s.mode, self.palette)
        stopped = protective_stop_holds(s)
        if stopped != self._stopped_shown:
            self._stopped_shown = stopped
            self._borders(stopped)
        if self.frozen is None:
            self._alarm_kinds = log_alarms(logging.getLogger(LOGGER), self._alarm_kinds, s.alarms)
        alarm = self._main.query_one("#alarm", Static)
        if s.alarms:
            self._put("#alarm", Text("ALARM: " + " | ".join(s.alarms), style=ALARM_STYLE))
            if not alarm.has_class("on"):
                alarm.add_class("on")
                alarm.styles.background = ALARM_BACKGROUND  # the whole line, not only the text
        else:
            self._put("#alarm", Text("no alarm", style="dim"))
            if alarm.has_class("on"):
                alarm.remove_class("on")
                alarm.styles.clear_rule("background")
        self._put("#bars", self.bars_text(s))
        if self._graph_due(s):
            self._put("#graph", self.graph_text(s))
        self._put("#learning", self.learning_text(s))
        self._put("#events", self.events_text(s))
        self._put("#status", self.status_text(s))
        if self.READ_ONLY:
            for i in range(5):
                self._main.query_one(f"#knob-{i}", Knob).show(round(s.sensitivity[i] * 100))

    def _put(self, selector: str, text: Text) -> None:
        """Show ``text`` in a panel of the main screen if it changed. The panels' sizes
        are fixed by the stylesheet, so no layout pass is needed (it is most of a
        frame's cost)."""
        if self._texts.get(selector) != text:
            self._texts[selector] = text
            self._main.query_one(selector, Static).update(text, layout=False)

    def session_text(self, s: Snapshot) -> Text:
        """The patient, the state and the time; a protective stop as a badge."""
        p = self.palette
        out = Text(no_wrap=True, overflow="crop")
        stopped = protective_stop_holds(s)
        if stopped:
            out.append(" STOPPED ", style=ALARM_STYLE)
            out.append(" ")
        out.append(f"{s.patient or '-'}", style="bold")
        out.append(f"  {s.state}  ", style=p.text)
        out.append(f"{s.t:6.1f} / {s.duration_s:g} s", style="bold")
        return out

    def _content_width(self, selector: str, least: int) -> int:
        return max(least, self._main.query_one(selector).content_size.width)

    def bars_text(self, s: Snapshot) -> Text:
        """Per finger: its position bar with the target marked, then its force bar
        centred on zero with the desired assistance marked."""
        p = self.palette
        width = self._content_width("#bars", 24)
        pos_cells = width - 16  # 7 of name, 9 of value
        half = (pos_cells - 1) // 2
        out = Text(no_wrap=True, overflow="crop")
        for i, name in enumerate(FINGERS):
            if i:
                out.append("\n")
            out.append(f"{name:<7}", style="bold" if i == self.selected else p.text)
            out.append_text(bars.position_bar(s.position[i], s.target[i], pos_cells, p))
            out.append(f" {s.position[i]:5.1f} mm", style=p.text)
            out.append("\n" + " " * 7)
            out.append_text(bars.force_bar(s.force[i], s.desired[i], half, FORCE_RANGE_N, p))
            out.append(" " * (pos_cells - 2 * half - 1) + f"  {s.force[i]:+5.1f} N", style=p.text)
        return out

    def _graph_due(self, s: Snapshot) -> bool:
        """Is the graph to be drawn again: a dot column's worth of time later (10 s over
        60 columns: 6 times a second), or another finger, window, size or state?"""
        graph = self._main.query_one("#graph")
        key = (self.selected, self.window_s, graph.content_size, s.link, s.state)
        column_s = self.window_s / max(1, 2 * (graph.content_size.width - 5))
        last = self._graph_drawn
        if last is not None and last[0] == key and abs(s.t - last[1]) < column_s:
            return False
        self._graph_drawn = (key, s.t)
        return True

    def graph_text(self, s: Snapshot) -> Text:
        """The selected finger over the window: position against target (mm), force
        against the desired assistance (N), braille lines on a shared time axis."""
        p = self.palette
        i = self.selected
        graph = self._main.query_one("#graph")
        dot = "-" if p.ascii else "·"
        title = f"{FINGERS[i]} {dot} last {self.window_s:g} s"
        if graph.border_title != title:  # a new title repaints the border: only if new
            graph.border_title = title
        g = p.glyphs
        width = max(10, graph.content_size.width - 5)
        height = graph.content_size.height
        rows = max(2, (height - 2) // 2)
        t_hi = s.t
        t_lo = t_hi - self.window_s
        t = s.history_t
        pos = braille.chart(
            [
                braille.Series(t, s.history_target[:, i], p.target, dotted=True),
                braille.Series(t, s.history_position[:, i], p.position),
            ],
            width, rows, (t_lo, t_hi), (0.0, 100.0), braille=g.braille,
        )  # fmt: skip
        frc = braille.chart(
            [
                braille.Series(t, s.history_desired[:, i], p.assist, dotted=True),
                braille.Series(t, s.history_force[:, i], p.force),
            ],
            width, rows, (t_lo, t_hi), (-CHART_FORCE_N, CHART_FORCE_N), braille=g.braille,
        )  # fmt: skip
        tick, axis = ("┤", "│") if not p.ascii else ("+", "|")
        out = Text(no_wrap=True, overflow="crop")

        def labelled(lines: list[Text], top: str, unit: str, bottom: str) -> None:
            for r, line in enumerate(lines):
                label = top if r == 0 else bottom if r == len(lines) - 1 else ""
                if r == len(lines) // 2 and not label:
                    label = unit
                edge = tick if label and label != unit else axis
                out.append(f"{label:>4}{edge}", style=p.muted)
                out.append_text(line)
                out.append("\n")

        labelled(pos, "100", "mm", "0")
        labelled(frc, f"+{CHART_FORCE_N:g}", "N", f"-{CHART_FORCE_N:g}")
        left, right = f"-{self.window_s:g} s", "now"
        rule = "─" if not p.ascii else "-"
        corner = "└" if not p.ascii else "+"
        fill = max(0, width - len(left) - len(right))
        out.append(f"{'':4}{corner}{left}{rule * fill}{right}", style=p.muted)
        err = float(s.position[i] - s.target[i])
        held = s.link != "ok" or s.state == "paused"
        assist = "held (IDLE)" if held else f"{s.desired[i]:+5.2f} N"
        out.append(f"\nerror {err:+5.1f} mm  assist {assist}", style=p.text)
        return out

    def events_text(self, s: Snapshot) -> Text:
        """The session's latest events, newest last."""
        events = self._main.query_one("#events")
        rows = max(1, events.content_size.height)
        shown = s.events[-rows:] if s.events else ("no events yet",)
        return Text("\n".join(shown), style=self.palette.text, no_wrap=True, overflow="crop")

    def learning_text(self, s: Snapshot) -> Text:
        i = self.selected
        err = s.online_error[i]
        p = self.palette
        trend = sparkline(
            s.history_error[:, i],
            max(4, self._content_width("#learning", 0) - 31),
            ascii_only=p.ascii,
        )
        state = "converged" if np.isfinite(err) and err < s.rlnn.preset_error else "learning"
        out = Text(no_wrap=True, overflow="crop", style=p.text)
        out.append(f"{learning_summary(s.rlnn)}\n")
        out.append(f"rate now {s.learning_rate[i]:.3g}, {s.rlnn.hidden_units} hidden units\n")
        if np.isfinite(err):
            out.append(f"online error {err:.1e} ")
            out.append(trend, style=p.position)
            out.append(f" {state}")
        else:
            out.append("online error -")
        return out

    def frame_rate(self, recent: bool = False) -> float:
        """Frames drawn per second: over the last 40 frames, or since the first."""
        times = self._frame_times
        if len(times) < 2:
            return 0.0
        first = times[0] if recent or self._first_frame is None else self._first_frame
        n = len(times) - 1 if recent or self._first_frame is None else self._frames - 1
        return n / (times[-1] - first) if times[-1] > first else 0.0

    @property
    def frames(self) -> int:
        return self._frames

    def status_text(self, s: Snapshot) -> Text:
        loss = "-" if s.loss_pct is None else f"{s.loss_pct:.1f} %"
        rtt = "-" if s.round_trip_ms is None else f"{s.round_trip_ms:.1f} ms"
        rec = "not recording"
        # The drawing rate, live only (a frozen screen must not depend on the clock).
        ui = "" if self.frozen is not None else f"  ui {self.frame_rate(recent=True):.0f} fps"
        if s.recording:
            rec = f"recording {Path(s.recording).name} {s.recording_bytes / 1e6:.1f} MB"
        return Text.assemble(
            f"{s.device}  ",
            self.link_label(s),
            f"  {s.loop_hz:4.0f} Hz  loss {loss}  rtt {rtt}  {s.t:6.1f} s\n{rec}{ui}",
            no_wrap=True,
            overflow="crop",
        )

    @staticmethod
    def link_label(s: Snapshot) -> Text:
        """The status bar's word on the device: bold when all is well, an alarm if not."""
        label = _SESSION_LABELS.get(s.link, f"link {s.link}")
        return Text(label, style="bold" if s.link == "ok" else ALARM_STYLE)

    # -- actions ------------------------------------------------------------------------
    def on_knob_changed(self, event: Knob.Changed) -> None:
        self.runner.set_sensitivity(event.finger, event.value / 100)
        if self.frozen is not None:
            self.refresh_view()

    def action_stop(self) -> None:
        self.runner.protective_stop()

    def action_reset(self) -> None:
        self.runner.reset()

    def action_start(self) -> None:
        self.runner.start()

    def action_pause(self) -> None:
        # Toggled here, not from the snapshot: two presses within a period both count.
        self._paused = not self._paused
        self.runner.set_paused(self._paused)

    def action_mode(self) -> None:
        self._mode = Mode.PASSIVE if self._mode == Mode.ACTIVE else Mode.ACTIVE
        self.runner.set_mode(self._mode)

    def action_select(self, finger: int) -> None:
        self.selected = finger
        self.refresh_view()

    def action_window(self) -> None:
        k = WINDOWS_S.index(self.window_s)
        self.window_s = WINDOWS_S[(k + 1) % len(WINDOWS_S)]
        self.refresh_view()

    def on_mode_switch_toggled(self, _: ModeSwitch.Toggled) -> None:
        if not self.READ_ONLY:
            self.action_mode()

    def action_help(self) -> None:
        self.push_screen(HelpScreen(self.KEYS))

    def action_settings(self) -> None:
        s = self.snap()

        def apply(choice: Choice) -> None:
            self.runner.configure(choice.patient, choice.rlnn)

        self.push_screen(SettingsScreen(s.patient_source, s.rlnn, s.rebuildable, apply))

    def on_unmount(self) -> None:
        self.runner.stop()
        if self._on_exit is not None:
            self._on_exit()
