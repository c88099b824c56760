"""``amadeo replay FILE``: a recording played back in the console, read-only.

``ReplayRunner`` stands where the live console has its session runner (it is a
``runner_protocol.Runner``): it builds the same ``Snapshot`` from the recording at a
playback cursor, which runs at a chosen speed or stands still (play/pause, seek, speed).
No device is touched.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path

import numpy as np
from rich.text import Text
from textual.binding import Binding

from amadeo_console.core.protocol import FINGERS, N_FINGERS, Mode, Status
from amadeo_console.core.recording import CONTROLLER, EVENTS, STATE, WARNING, Recording
from amadeo_console.core.report import series
from amadeo_console.core.rlnn import RLNNConfig
from amadeo_console.tui.console import ConsoleApp
from amadeo_console.tui.snapshot import HISTORY_ROWS, HISTORY_S, Snapshot

SPEEDS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)
ALARM_WINDOW_S = 3.0
"""A recorded warning stays on the alarm line this long after its time, s."""


def recorded_rlnn(meta: dict[str, str]) -> RLNNConfig:
    """The RLNN settings a recording's metadata names (defaults where it does not)."""
    try:
        saved = json.loads(meta.get("controller_config", "{}")).get("rlnn", {})
        known = {f.name for f in fields(RLNNConfig)}
        return RLNNConfig(**{k: v for k, v in saved.items() if k in known})
    except (ValueError, TypeError, AttributeError):
        return RLNNConfig()


class ReplayRunner:
    """Plays ``rec`` back. ``clock`` is injected (tests freeze it)."""

    def __init__(self, rec: Recording, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.rec = rec
        self.clock = clock
        s = series(rec)
        if len(s.t) == 0:
            raise ValueError(f"{rec.path} holds no whole period to replay")
        self.t = s.t - s.t[0]
        self.s = s
        ctrl = rec.messages[CONTROLLER][: len(s.t)]
        self.learning_rate = _column(ctrl, "learning_rate", len(s.t))
        self.online_error = _column(ctrl, "online_error", len(s.t))
        states = rec.messages[STATE][: len(s.t)]
        self.status = np.array([int(m.get("status", 0)) for m in states])
        self.meta = rec.metadata.get("session", {})
        self.period_s = float(np.median(np.diff(self.t))) if len(self.t) > 1 else 0.01
        self.duration_s = float(self.t[-1]) + self.period_s
        self.rlnn = recorded_rlnn(self.meta)
        times = rec.event_times()
        self.events = [
            (t - float(s.t[0]), int(m.get("level", 0)), str(m.get("message", "")))
            for t, m in zip(times, rec.messages[EVENTS], strict=True)
        ]
        self.sensitivity = self._sensitivity_track()
        self.playing = False
        self.speed = 1.0
        self._cursor = 0.0
        self._mark = clock()

    # -- playback ----------------------------------------------------------------------
    @property
    def cursor(self) -> float:
        """Playback time, s from the start of the recording."""
        if not self.playing:
            return self._cursor
        now = self._cursor + (self.clock() - self._mark) * self.speed
        if now >= self.t[-1]:
            self._cursor, self.playing = float(self.t[-1]), False  # the end: stop there
            return self._cursor
        return now

    def _hold(self) -> None:
        self._cursor = self.cursor
        self._mark = self.clock()

    def play_pause(self) -> None:
        self._hold()
        if not self.playing and self._cursor >= self.t[-1]:
            self._cursor = 0.0  # played to the end: play again from the start
        self.playing = not self.playing

    def pause(self) -> None:
        self._hold()
        self.playing = False

    def seek(self, to_s: float) -> None:
        self._hold()
        self._cursor = float(min(max(0.0, to_s), self.t[-1]))

    def step_speed(self, step: int) -> None:
        self._hold()
        k = SPEEDS.index(self.speed) if self.speed in SPEEDS else SPEEDS.index(1.0)
        self.speed = SPEEDS[min(len(SPEEDS) - 1, max(0, k + step))]

    # -- what the console asks of a runner ---------------------------------------------
    # A recording is read-only: the requests that would drive a session do nothing
    # (the replay's keys do not ask for them), and its settings are the recorded ones.
    def stop(self) -> None:
        self.pause()

    def start(self) -> None:
        pass

    def protective_stop(self) -> None:
        pass

    def reset(self) -> None:
        pass

    def set_mode(self, mode: Mode) -> None:
        pass

    def set_paused(self, paused: bool) -> None:
        pass

    def set_sensitivity(self, finger: int, value: float) -> None:
        pass

    def configure(self, patient: str, rlnn: RLNNConfig) -> None:
        raise ValueError("a replay plays the recorded settings; none can be chosen")

    def snapshot(self) -> Snapshot:
        tc = self.cursor
        k = int(np.searchsorted(self.t, tc, side="right")) - 1
        k = max(0, k)
        s = self.s
        lo = int(np.searchsorted(self.t, tc - HISTORY_S, side="left"))
        rows = np.arange(lo, k + 1)
        rows = rows[::-1][:: max(1, -(-len(rows) // HISTORY_ROWS))][::-1]
        status = int(self.status[k])
        link = "ok"
        if status & Status.STOPPED:
            link = "STOPPED"
        elif status & Status.SAFE:
            link = "SAFE"
        recent = [e for e in self.events if e[0] <= tc]
        alarms = [
            f"{t:.1f} s {msg}"
            for t, level, msg in recent
            if level >= WARNING and tc - t <= ALARM_WINDOW_S
        ]
        recorded = int(s.mode[k])
        mode = Mode(recorded) if recorded in (0, 1, 2) else Mode.IDLE
        play = f"replay {'playing' if self.playing else 'paused'} x{self.speed:g}"
        return Snapshot(
            t=tc,
            duration_s=self.duration_s,
            state=play,
            mode=mode,
            position=s.position[k],
            force=s.force[k],
            desired=s.desired_assist[k],
            target=s.target[k],
            sensitivity=tuple(float(v) for v in self.sensitivity[k]),
            link=link,
            device=self.meta.get("device", "?"),
            loop_hz=1.0 / self.period_s,
            loss_pct=None,
            round_trip_ms=None,
            recording=str(self.rec.path),
            recording_bytes=0,
            alarms=tuple(alarms[-2:]),
            learning_rate=self.learning_rate[k],
            online_error=self.online_error[k],
            history_t=self.t[rows],
            history_position=s.position[rows],
            history_force=s.force[rows],
            history_desired=s.desired_assist[rows],
            history_target=s.target[rows],
            history_error=self.online_error[rows],
            patient=self.meta.get("patient", "?"),
            events=tuple(f"{t:.2f} s {msg}" for t, _, msg in recent[-5:]),
            device_mode=mode,
            patient_source=self.meta.get("patient_source", ""),
            rlnn=self.rlnn,
            rebuildable=False,
        )

    def _sensitivity_track(self) -> np.ndarray:
        """Per period, the five knobs: the recorded start, then each recorded change."""
        start = np.ones(N_FINGERS)
        with contextlib.suppress(ValueError, TypeError):  # a recording without it: 100 %
            start[:] = json.loads(self.meta.get("sensitivity", "[]"))
        track = np.tile(start, (len(self.t), 1))
        for t, _, msg in self.events:
            words = msg.removeprefix("sensitivity: ").split()
            if not msg.startswith("sensitivity: ") or len(words) != 3 or words[0] not in FINGERS:
                continue
            try:
                value = float(words[1]) / 100
            except ValueError:
                continue
            k = int(np.searchsorted(self.t, t, side="left"))
            track[k:, FINGERS.index(words[0])] = value
        return track


def _column(msgs: list[dict[str, object]], key: str, n: int) -> np.ndarray:
    """A five-wide controller field as floats (NaN where missing or null)."""
    out = np.full((n, N_FINGERS), np.nan)
    for k, m in enumerate(msgs):
        values = m.get(key)
        if isinstance(values, list) and len(values) == N_FINGERS:
            out[k] = [np.nan if v is None else float(v) for v in values]
    return out


REPLAY_KEYS = (
    ("p/space", "play / pause"),
    ("left", "back 5 s (shift: 30 s)"),
    ("right", "on 5 s (shift: 30 s)"),
    ("home/end", "to the start / the end"),
    ("-/+", "slower / faster (x0.25 - x16)"),
    ("1-5", "select a finger for the graph"),
    ("?", "this help (escape closes)"),
    ("q", "quit (or ctrl+c)"),
)


class ReplayApp(ConsoleApp, inherit_bindings=False):
    """The console over a recording: the same screens, read-only."""

    TITLE = "Amadeo replay"
    KEYS = REPLAY_KEYS
    READ_ONLY = True
    BINDINGS = [
        Binding("p,space", "play", "play/pause"),
        Binding("left", "seek(-5)", "-5 s"),
        Binding("right", "seek(5)", "+5 s"),
        Binding("shift+left", "seek(-30)", "-30 s", show=False),
        Binding("shift+right", "seek(30)", "+30 s", show=False),
        Binding("home", "seek_to(0)", "start", show=False),
        Binding("end", "seek_to(-1)", "end", show=False),
        Binding("minus", "speed(-1)", "slower"),
        Binding("plus,equals_sign", "speed(1)", "faster"),
        Binding("question_mark", "help", "help"),
        Binding("q", "quit", "quit"),
        Binding("ctrl+c", "quit", show=False, priority=True),
        *[Binding(str(i + 1), f"select({i})", show=False) for i in range(5)],
        Binding("w", "window", show=False),
    ]

    def __init__(self, runner: ReplayRunner, **kwargs: object) -> None:
        super().__init__(runner, **kwargs)  # type: ignore[arg-type]
        self.replay = runner

    def action_play(self) -> None:
        self.replay.play_pause()
        self.refresh_view()

    def action_seek(self, seconds: float) -> None:
        self.replay.seek(self.replay.cursor + seconds)
        self.refresh_view()

    def action_seek_to(self, where: float) -> None:
        self.replay.seek(self.replay.duration_s if where < 0 else where)
        self.refresh_view()

    def action_speed(self, step: int) -> None:
        self.replay.step_speed(step)
        self.refresh_view()

    def status_text(self, s: Snapshot) -> Text:
        name = Path(s.recording).name if s.recording else "?"
        return Text.assemble(
            f"{s.device}  ",
            self.link_label(s),
            f"  {s.loop_hz:4.0f} Hz  x{self.replay.speed:g}  {s.t:6.1f} / {s.duration_s:.1f} s\n",
            f"replay of {name} (read-only)",
            no_wrap=True,
            overflow="crop",
        )
