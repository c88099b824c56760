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
from amadeo_console.tui.logs import LOGGER, log_alarms
from amadeo_console.tui.runner_protocol import Runner
from amadeo_console.tui.settings import Choice, SettingsScreen
from amadeo_console.tui.snapshot import Snapshot

FRAME_S = 1 / 20
FORCE_RANGE_N = 20.0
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
    ("tab", "next knob; left/right +-1 %, shift +-10 %"),
    ("?", "this help (escape closes)"),
    ("q", "quit (or ctrl+c): device IDLE, recording done"),
)


def bar(fraction: float, width: int, fill: str = "#", empty: str = ".") -> str:
    n = int(round(max(0.0, min(1.0, fraction)) * width))
    return fill * n + empty * (width - n)


def force_bar(force: float, width: int) -> str:
    """Extension to the left of the centre, grasp to the right."""
    half = max(1, width // 2)
    n = int(round(min(1.0, abs(force) / FORCE_RANGE_N) * half))
    left = " " * half if force >= 0 else " " * (half - n) + "<" * n
    right = ">" * n + " " * (half - n) if force > 0 else " " * half
    return left + "|" + right


def mini_chart(
    series: list[tuple[np.ndarray, str]], width: int, height: int, lo: float, hi: float
) -> list[str]:
    """Series (values, marker) resampled to ``width`` columns on ``height`` rows."""
    grid = [[" "] * width for _ in range(height)]
    span = hi - lo if hi > lo else 1.0
    for values, marker in series:
        if len(values) == 0:
            continue
        cols = np.linspace(0, len(values) - 1, width).round().astype(int)
        for c, v in enumerate(np.asarray(values)[cols]):
            if np.isfinite(v):
                r = int(round((hi - v) / span * (height - 1)))
                grid[min(height - 1, max(0, r))][c] = marker
    return ["".join(row) for row in grid]


SPARKS = "▁▂▃▄▅▆▇█"


def sparkline(values: np.ndarray, width: int) -> str:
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
    idx = np.round((logs - lo) / span * (len(SPARKS) - 1)).astype(int)
    return "".join(SPARKS[k] for k in idx).ljust(width)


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

    def __init__(self, finger: int, value: int, *, disabled: bool = False) -> None:
        super().__init__(id=f"knob-{finger}", disabled=disabled)
        self.finger = finger
        self.value = value

    def show(self, value: int) -> None:
        """Show ``value`` without asking for it (a replay's knobs follow the file)."""
        if value != self.value:
            self.value = value
            self.refresh()

    def render(self) -> Text:
        width = max(5, self.size.width - 20)
        mark = ">" if self.has_focus else " "
        return Text(
            f"{mark}{FINGERS[self.finger]:<7}{bar(self.value / 100, width, '=', '-')} "
            f"{self.value:3d} %"
        )

    def set_value(self, value: int) -> None:
        value = max(0, min(100, value))
        if value != self.value:
            self.value = value
            self.refresh()
            self.post_message(self.Changed(self.finger, value))

    def action_nudge(self, step: int) -> None:
        self.set_value(self.value + step)

    def on_click(self, event: Click) -> None:
        width = max(5, self.size.width - 20)
        self.set_value(round((event.x - 8) / width * 100))

    def on_focus(self) -> None:
        self.refresh()

    def on_blur(self) -> None:
        self.refresh()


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
    ]

    def __init__(
        self,
        runner: Runner,
        *,
        frozen: Snapshot | None = None,
        on_exit: Callable[[], None] | None = None,
    ) -> None:
        super().__init__()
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
        yield Static(id="session")
        yield Static(id="alarm")
        with Horizontal(id="main"):
            with Vertical(id="left"):
                yield Static(id="bars")
                sens = self.snap().sensitivity
                for i in range(5):
                    yield Knob(i, round(sens[i] * 100), disabled=self.READ_ONLY)
            with Vertical(id="right"):
                yield Static(id="graph")
                yield Static(id="learning")
        yield Static(id="status")
        yield Footer()

    def on_mount(self) -> None:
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
        clock = f"{s.t:6.1f} / {s.duration_s:g} s"
        self._put(
            "#session",
            Text(
                f"{s.patient}  {s.mode.name}  {s.state}  {clock}  finger {FINGERS[self.selected]}"
            ),
        )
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
        self._put("#graph", self.graph_text(s))
        self._put("#learning", self.learning_text(s))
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

    def bars_text(self, s: Snapshot) -> Text:
        # 11 columns of label, the bar, 14 of value: every line fits its half.
        width = max(8, self._main.query_one("#bars").size.width - 26)
        width -= width % 2
        lines = []
        for i, name in enumerate(FINGERS):
            lines.append(
                f"{name:<7}pos {bar(s.position[i] / 100, width + 1)} {s.position[i]:5.1f} mm"
            )
            lines.append(f"{'':<7}ext {force_bar(s.force[i], width)} grasp {s.force[i]:+5.1f} N")
        return Text("\n".join(lines), no_wrap=True, overflow="crop")

    def graph_text(self, s: Snapshot) -> Text:
        i = self.selected
        graph = self._main.query_one("#graph")
        width = max(10, graph.size.width - 9)
        rows = max(4, (graph.size.height - 2) // 2)  # two charts, a title, the error
        pos = mini_chart(
            [(s.history_target[:, i], "."), (s.history_position[:, i], "*")], width, rows, 0, 100
        )
        frc = mini_chart(
            [(s.history_desired[:, i], "."), (s.history_force[:, i], "*")],
            width,
            rows,
            -FORCE_RANGE_N / 2,
            FORCE_RANGE_N / 2,
        )
        err = float(s.position[i] - s.target[i])
        head = f"{FINGERS[i]}, 10 s: * measured . target"
        lines = [head, "mm 100 " + pos[0], *("       " + r for r in pos[1:-1]), "     0 " + pos[-1]]
        lines += ["N  +10 " + frc[0], *("       " + r for r in frc[1:-1]), "   -10 " + frc[-1]]
        held = s.link != "ok" or s.state == "paused"
        assist = "held (IDLE)" if held else f"{s.desired[i]:+5.2f} N"
        lines.append(f"error {err:+5.1f} mm  assist {assist}")
        return Text("\n".join(lines), no_wrap=True, overflow="crop")

    def learning_text(self, s: Snapshot) -> Text:
        i = self.selected
        err = s.online_error[i]
        trend = sparkline(
            s.history_error[:, i], max(8, self._main.query_one("#learning").size.width - 30)
        )
        state = "converged" if np.isfinite(err) and err < s.rlnn.preset_error else "learning"
        return Text(
            f"learning {learning_summary(s.rlnn)}\n"
            f"rate now {s.learning_rate[i]:.3g}, {s.rlnn.hidden_units} hidden units\n"
            + (f"online error {err:.1e} {trend} {state}" if np.isfinite(err) else "online error -"),
            no_wrap=True,
            overflow="crop",
        )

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
