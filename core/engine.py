"""The session engine: runs a controller against a device, one period at a time.

``Session`` drives any ``Device`` (the engine cannot tell sim, emulator and robot
apart) and yields one ``StepRecord`` per period; ``run_batch`` steps many emulated
sessions at once with the same vectorised controller, for batch simulation. Every
command passes ``core.safety.SafetyStage`` last, in both.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from amadeo_console.core.choices import SafePolicy
from amadeo_console.core.collector import quiet_collector
from amadeo_console.core.controllers import Controller, ControllerConfig, Internals
from amadeo_console.core.convergence import ConvergenceWatch
from amadeo_console.core.device import Device
from amadeo_console.core.link import LinkLost
from amadeo_console.core.metrics import FingerSummary, Metrics, finger_dicts
from amadeo_console.core.policy import PolicyRunner, clip_observation
from amadeo_console.core.protocol import FINGERS, N_FINGERS, Mode, State, seq_diff
from amadeo_console.core.recording import ERROR, EVENT_LEVELS, INFO, Recorder
from amadeo_console.core.rlnn import RLNNConfig, learning_summary
from amadeo_console.core.safety import SafetyStage
from amadeo_console.core.step_record import PeriodBlock, StepRecord


class Stream(Protocol):
    """A live stream of a session (``core.lsl.LslOutlet``): never waits."""

    def step(self, record: StepRecord) -> None: ...

    def event(self, t: float, level: int, text: str) -> None: ...

    def close(self) -> None: ...

    def stats(self) -> dict[str, object]: ...


@dataclass(frozen=True)
class SessionInfo:
    patient: str
    seed: int
    controller: str
    device: str


@dataclass(frozen=True)
class Summary:
    duration_s: float
    steps: int
    controller: str
    patient: str
    seed: int
    fingers: list[FingerSummary]
    events: list[dict[str, object]] = field(default_factory=list)
    converged_s: list[float | None] = field(default_factory=list)
    safety: dict[str, int] = field(default_factory=dict)
    link: dict[str, object] | None = None
    """The UDP link's statistics (None for the in-process ``sim`` device)."""
    ended: str | None = None
    """Why the session ended before its duration (None: it ran its whole duration)."""
    recording: dict[str, object] | None = None
    """The recording's file, message counts, drops and error (None: not recorded)."""
    streams: dict[str, dict[str, object]] | None = None
    """Each live stream's counts (``lsl``...; None: none)."""

    def to_json(self) -> dict[str, object]:
        extra: dict[str, object] = {} if self.link is None else {"link": self.link}
        if self.streams:
            extra["streams"] = self.streams
        if self.ended is not None:
            extra["ended"] = self.ended
        if self.recording is not None:
            extra["recording"] = self.recording
        return {
            "duration_s": self.duration_s,
            "steps": self.steps,
            "controller": self.controller,
            "patient": self.patient,
            "seed": self.seed,
            "fingers": finger_dicts(self.fingers),
            "events": self.events,
            "online_error_below_preset_s": self.converged_s,
            "safety": self.safety,
            **extra,
        }


class BatchDevice(Protocol):
    """Many devices stepped together, as flat per-finger arrays (session-major)."""

    @property
    def period_s(self) -> float: ...

    @property
    def n_sessions(self) -> int: ...

    def start(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured position (mm) and force (N) of every finger."""
        ...

    def exchange(
        self, mode: np.ndarray, flags: np.ndarray, setpoint_mm: np.ndarray, speed_cm_s: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Apply one period's commands; return the next measurements."""
        ...


def warm_up(config: ControllerConfig, period_s: float) -> None:
    """Run two periods of a throwaway loop of ``config``, so the compiled kernels a
    session's loop calls are loaded (or, on a machine's first run, compiled) before its
    device's clock starts: a real-time session's first period is then as quick as the
    rest; a third period, with a non-finite force, runs the NaN guard too. Then the
    garbage collector is quieted (``core.collector``). Touches nothing of any other
    loop."""
    loop = Loop(config, 1, period_s, np.random.default_rng(0))
    position = np.full(N_FINGERS, 20.0)
    force = np.zeros(N_FINGERS)
    for k in range(2):
        if config.action is not None:
            loop.observe(k * period_s, position, force)  # a policy's observation too
        (_, _, setpoint, _), _ = loop.period(k * period_s, position, force)
        position = setpoint
    # A non-finite force: the NaN guard.
    loop.period(2 * period_s, position, np.full(N_FINGERS, np.nan))
    quiet_collector()  # no full garbage collection in the session's middle


class Loop:
    """One control period, the same for a single session and a batch: controller, then
    the safety stage (always last), then the measures."""

    def __init__(
        self, config: ControllerConfig, n_sessions: int, period_s: float, rng: np.random.Generator
    ) -> None:
        self.controller = Controller(config, n_sessions, period_s, rng)
        self.safety = SafetyStage(config.safety, n_sessions, period_s)
        self.metrics = Metrics(n_sessions, period_s)
        self.convergence = ConvergenceWatch(n_sessions * N_FINGERS)

    def period(
        self,
        t: float,
        position: np.ndarray,
        force: np.ndarray,
        hold: np.ndarray | None = None,
        action: np.ndarray | None = None,
    ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], Internals]:
        """``hold``: sessions whose device cannot take assistance now (IDLE commands)."""
        safe, internals = self.command(t, position, force, hold, action)
        self.account(t, position, force, internals)
        return safe, internals

    def command(
        self,
        t: float,
        position: np.ndarray,
        force: np.ndarray,
        hold: np.ndarray | None = None,
        action: np.ndarray | None = None,
    ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], Internals]:
        """The period's first half: controller and safety stage, what the device needs
        (``Controller.command``: one call of ``core.command_kernels.command_period``);
        ``action``: a policy's (``core.policy``)."""
        return self.controller.command(t, position, force, self.safety, hold, action=action)

    def observe(self, t: float, position: np.ndarray, force: np.ndarray) -> np.ndarray:
        """A policy's observation of the period, (sessions, 5, 6), within its bounds
        (``Controller.observe``, ``core.policy.OBSERVATION``)."""
        obs = self.controller.observe(t, position, force)
        return clip_observation(obs.reshape(self.controller.n_sessions, N_FINGERS, -1))

    def act(
        self,
        policy: PolicyRunner | None,
        t: float,
        position: np.ndarray,
        force: np.ndarray,
        hold: np.ndarray | None,
    ) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The policy's action for the period (None without a policy) and the sessions
        held: those ``hold`` holds, and those the policy did not answer for in time or
        rightly. A held period does not ask the policy."""
        if policy is None:
            return None, hold
        if hold is not None and hold.all():
            return None, hold
        action, unanswered = policy.act(self.observe(t, position, force))
        if unanswered is None:
            return action, hold
        return action, unanswered if hold is None else (hold | unanswered)

    def account(
        self, t: float, position: np.ndarray, force: np.ndarray, internals: Internals
    ) -> np.ndarray:
        """The period's second half, once the command has gone: the measures. Returns
        the exercise target at ``t``."""
        ctrl = self.controller
        target, _ = ctrl.reference(t)
        self.metrics.update(
            position, target, internals.velocity_mm_s, force, internals.robot_force_n
        )
        if ctrl.rlnn is not None:
            self.convergence.update(t, ctrl.rlnn.error, ctrl.rlnn.cfg.preset_error)
        return target


class Session:
    """One session: a controller driving a device for a duration.

    Time is the device's: ``t = (seq - first seq) * period``, so STATEs lost on the way
    move the session's clock on as they move the device's. While the device is latched
    (SAFE or STOPPED) the session holds: its commands are IDLE, and the PID starts
    afresh when the latch clears. Only a RESET clears a latch: sent when the operator
    calls ``reset()``, or, for SAFE, by the ``SafePolicy.RESET`` policy.
    """

    def __init__(
        self,
        device: Device,
        config: ControllerConfig,
        duration_s: float,
        info: SessionInfo,
        rng: np.random.Generator,
        safe_policy: SafePolicy = SafePolicy.RESET,
    ) -> None:
        if not duration_s > 0:
            raise ValueError("duration must be > 0 s")
        self.device = device
        self.config = config
        self.info = info
        self.period_s = device.period_s
        self.duration_s = duration_s
        self.n_steps = round(duration_s / self.period_s)
        self.loop = Loop(config, 1, self.period_s, rng)
        self.controller = self.loop.controller
        self.safety = self.loop.safety
        self.metrics = self.loop.metrics
        self.safe_policy = safe_policy
        self.steps_done = 0
        self.periods_elapsed = 0
        self.events: list[tuple[float, str, str]] = []
        """Session events: (t, kind, detail), kinds device_safe, device_stopped,
        reset_sent, resumed, link_lost, link_recovered, link_gave_up, clock_drift,
        clock_recovered (and the operator's)."""
        self.ended: str | None = None
        self.recorder: Recorder | None = None
        """Set before ``steps()`` to record the session (``core.recording``)."""
        self.streams: dict[str, Stream] = {}
        """Live streams (``core.lsl``...), by name: each period's record and every event,
        handed over without waiting (each queues and sends from a thread of its own)."""
        self.paused = False
        """While True the session holds: IDLE commands, the session clock runs on."""
        self.policy: PolicyRunner | None = None
        """A researcher's policy (``core.policy``), set before ``steps()``: its action
        each period, for a controller with ``ControllerConfig.action``."""
        self._policy_told = False
        self.t = 0.0
        """Session time of the newest STATE, s."""
        self._reset_next = False
        self._latched = False
        self._hold = np.zeros(1, dtype=bool)
        self._paused = np.ones(1, dtype=bool)
        self._link_events_seen = 0
        self._nan_events_seen = 0
        self._recording_alarms: list[str] = []

    # -- the operator ------------------------------------------------------------------
    def release(self) -> None:
        """Let go of what the session holds, the device and the policy's process (the
        end of ``steps``, or a session that will not run)."""
        self.device.close()
        if self.policy is not None:
            self.policy.close()

    def protective_stop(self, why: str = "operator") -> None:
        """Latch the protective stop: every command from the next one on is IDLE with
        STOP, until ``reset()``."""
        self.safety.protective_stop()
        self._event(self.t, "protective_stop", why)

    def note(self, kind: str, detail: str) -> None:
        """An event from outside the loop (the console's runner), at the session's
        time now; recorded at its kind's level (``core.recording.EVENT_LEVELS``)."""
        self._event(self.t, kind, detail)

    def reset(self) -> None:
        """Clear the protective stop here and, with the next command, at the device."""
        self.safety.reset()
        self._reset_next = True
        self._event(self.t, "reset_requested", "operator")

    def set_sensitivity(self, finger: int, value: float) -> None:
        """One finger's knob, 0-1: the controller has it from the next period."""
        self.controller.set_sensitivity(finger, value)
        self._event(self.t, "sensitivity", f"{FINGERS[finger]} {value * 100:.0f} %")

    def set_mode(self, mode: Mode) -> None:
        self.controller.set_mode(mode)
        self._event(self.t, "mode", mode.name)

    def set_learning(self, cfg: RLNNConfig) -> None:
        """The RLNN's learning settings, from the next period (``RLNN.set_learning``)."""
        rl = self.controller.rlnn
        if rl is None:
            raise ValueError("learning settings apply to the rlnn controller only")
        rl.set_learning(cfg)
        self.config = replace(self.config, rlnn=cfg)
        self._event(self.t, "learning", learning_summary(cfg))

    def _event(self, t: float, kind: str, detail: str) -> None:
        self.events.append((t, kind, detail))
        text = f"{kind}: {detail}" if detail else kind
        if self.recorder is not None:
            self.recorder.event(t, EVENT_LEVELS.get(kind, INFO), text)
        for stream in self.streams.values():
            stream.event(t, EVENT_LEVELS.get(kind, INFO), text)

    def _watch_device(self, t: float, state: State) -> None:
        """Latches, RESET policy and link events, before the period's command."""
        for when, kind, detail in self.device.link_events()[self._link_events_seen :]:
            self._event(when, kind, detail)
            self._link_events_seen += 1
        while self._recording_alarms:
            self._event(t, "recording_failed", self._recording_alarms.pop(0))
        latched = state.safe or state.stopped
        if latched and not self._latched:
            self._event(t, "device_stopped" if state.stopped else "device_safe", "")
        elif self._latched and not latched:
            self.controller.pid.reset(np.ones(self.controller.n, dtype=bool))
            self._event(t, "resumed", "")
        # RESET clears both latches: the policy never sends it over a protective stop.
        auto = state.safe and not state.stopped and self.safe_policy == SafePolicy.RESET
        if auto and not self._reset_next:
            self._reset_next = True
            if not self._latched:
                self._event(t, "reset_sent", "policy: reset")
        self._latched = latched
        self._hold[0] = latched

    def steps(self) -> Iterator[StepRecord]:
        device = self.device
        recorder = self.recorder
        try:
            check_pairing(self.policy, self.config)
        except ValueError:
            self.release()
            raise
        try:
            warm_up(self.config, self.period_s)
            state = device.start()
            first = state.seq
            if recorder is not None:
                recorder.alarm = self._recording_alarms.append  # from the writer thread
                recorder.start(self._weights("rlnn_weights_start.npz"))
            while True:
                # The device is the clock, one STATE per period: time is k periods (the
                # same arithmetic as run_batch, so a batch of one is this session).
                k = seq_diff(state.seq, first)
                if k >= self.n_steps:
                    break
                self.periods_elapsed = k + 1
                t = self.t = k * self.period_s
                self._watch_device(t, state)
                hold = self._hold if self._latched else (self._paused if self.paused else None)
                action, hold = self.loop.act(self.policy, t, state.position, state.force, hold)
                safe, internals = self.loop.command(t, state.position, state.force, hold, action)
                self._tell_policy(t)
                command = self.safety.command(state.seq, *safe, reset=self._reset_next)
                self._reset_next = False
                # The command goes first: the measures, and whoever reads the record, come
                # after it, while the device's period runs.
                device.send(command)
                target = self.loop.account(t, state.position, state.force, internals)
                self.steps_done += 1
                record = StepRecord(t, state, command, internals, target)
                if recorder is not None:
                    self._record(recorder, record)
                for stream in self.streams.values():
                    stream.step(record)
                yield record
                try:
                    state = device.receive()
                except LinkLost as exc:
                    self.ended = str(exc)
                    self._event(t, "link_gave_up", str(exc))
                    return
        finally:
            self.release()
            for name, stream in self.streams.items():
                stream.close()
                failure = stream.stats().get("failure")
                if failure:
                    self._event(self.t, "stream_failed", f"{name}: {failure}")
            if recorder is not None and recorder.started:
                self._finish_recording(recorder)
            elif recorder is not None:
                recorder.discard()

    def _tell_policy(self, t: float) -> None:
        """The policy's first held period (in a simulation: first slow one), as an event
        (the summary counts them all)."""
        policy = self.policy
        if policy is not None and not self._policy_told and policy.first_problem is not None:
            self._policy_told = True
            kind = "policy_held" if policy.realtime else "policy_slow"
            self._event(t, kind, policy.first_problem)

    def _record_events(self, recorder: Recorder) -> None:
        """The controller's events since the last call, to the recording."""
        events = self.controller.events
        for t, finger, kind in events[self._nan_events_seen :]:  # already in the summary
            recorder.event(t, EVENT_LEVELS.get(kind, INFO), f"{kind}: {FINGERS[finger]}")
        self._nan_events_seen = len(events)

    def _record(self, recorder: Recorder, record: StepRecord) -> None:
        self._record_events(recorder)
        if not recorder.step(record) and recorder.stats.dropped == 1:
            self._event(record.t, "recording_dropped", "the recording queue was full")

    def _finish_recording(self, recorder: Recorder) -> None:
        dropped = recorder.stats.dropped
        if dropped:
            recorder.event(self.t, ERROR, f"recording_dropped: {dropped} periods not recorded")
        link = self.device.link_stats()
        if link is not None:
            # What the link counted (rejects by reason, losses, reconnects...), in the
            # file as in the summary; its events are in the file already.
            counts = {k: v for k, v in link.items() if k != "events"}
            recorder.event(self.t, INFO, f"link_stats: {json.dumps(counts, sort_keys=True)}")
        recorder.close(self._weights("rlnn_weights_end.npz"))
        while self._recording_alarms:
            self._event(self.t, "recording_failed", self._recording_alarms.pop(0))

    def _weights(self, name: str) -> list[tuple[str, bytes]]:
        rl = self.controller.rlnn
        return [] if rl is None else [(name, rl.to_bytes({"patient": self.info.patient}))]

    def run(self, progress: Callable[[int, int], None] | None = None) -> Summary:
        """Run the whole session and return its summary; ``progress(periods done,
        periods)`` now and then. A session nothing else drives (not paused or latched)
        on a device that can run the loop itself (the ``sim`` device:
        ``emulator.closed_loop``) runs there in compiled code, the same periods bit for
        bit, its recorder (if any) fed a simulated second at a time; any other runs
        period by period (``steps``)."""
        fast = getattr(self.device, "run_closed_loop", None)
        quiet = not self.paused and not self._reset_next
        if (
            fast is not None
            and quiet
            and self.policy is None  # a policy answers each period as it comes
            and not self.streams  # live streams take each period as it comes
            and self.steps_done == 0
            and self._closed_loop(fast, progress)
        ):
            return self.summary()
        every = max(1, self.n_steps // 200)
        for k, _ in enumerate(self.steps(), start=1):
            if progress is not None and k % every == 0:
                progress(k, self.n_steps)
        return self.summary()

    def _closed_loop(
        self, fast: Callable[..., bool], progress: Callable[[int, int], None] | None
    ) -> bool:
        """``run`` on the device's own loop; False (nothing done) where it cannot."""
        n = self.n_steps
        tell = None if progress is None else (lambda k: progress(k, n))
        recorder = self.recorder
        record = None
        if recorder is not None:
            first_weights = self._weights("rlnn_weights_start.npz")

            def record(block: PeriodBlock) -> None:
                if not recorder.started:
                    recorder.alarm = self._recording_alarms.append  # from the writer thread
                    recorder.start(first_weights)
                # The session's clock: the block's last period (events say when).
                self.t = float(block.t[-1])
                self.steps_done = self.periods_elapsed = round(self.t / self.period_s) + 1
                self._record_events(recorder)
                if not recorder.periods(block) and recorder.stats.dropped == len(block):
                    why = "the recording queue was full"
                    self._event(float(block.t[0]), "recording_dropped", why)

        try:
            done = fast(self.loop, n, self.safety.seq_after(n), tell, record)
        except BaseException:
            self.device.close()
            if recorder is not None:
                if recorder.started:
                    self._finish_recording(recorder)
                else:
                    recorder.discard()  # nothing ran: no empty file left behind
            raise
        if not done:
            return False
        self.device.close()
        self.safety.count_commands(n)
        self.steps_done = self.periods_elapsed = n
        self.t = (n - 1) * self.period_s
        if recorder is not None:
            self._finish_recording(recorder)
        return True

    def summary(self) -> Summary:
        events: list[dict[str, object]] = [
            {"t_s": round(t, 3), "finger": i, "event": e} for t, i, e in self.controller.events
        ]
        events += [
            {"t_s": round(t, 3), "finger": None, "event": e, "detail": d} for t, e, d in self.events
        ]
        events.sort(key=lambda e: e["t_s"])  # type: ignore[arg-type, return-value]
        return Summary(
            duration_s=round(self.periods_elapsed * self.period_s, 6),
            steps=self.steps_done,
            controller=self.info.controller,
            patient=self.info.patient,
            seed=self.info.seed,
            fingers=self.metrics.fingers(0),
            events=events,
            converged_s=self.loop.convergence.times(0) if self.controller.rlnn is not None else [],
            safety=safety_counts(self.loop, self.policy),
            link=self.device.link_stats(),
            ended=self.ended,
            recording=None if self.recorder is None else self.recorder.summary(),
            streams={name: s.stats() for name, s in self.streams.items()} or None,
        )


def check_pairing(policy: PolicyRunner | None, config: ControllerConfig) -> None:
    """A ValueError unless a policy comes with a controller that takes an action."""
    if (policy is None) != (config.action is None):
        raise ValueError("a policy and a controller with an action go together")


def safety_counts(loop: Loop, policy: PolicyRunner | None) -> dict[str, int]:
    """The safety stage's counts, and a policy's (``PolicyRunner.counts``) if any."""
    counts = dict(vars(loop.safety.counts))
    return counts if policy is None else counts | policy.counts


@dataclass(frozen=True)
class BatchResult:
    steps: int
    period_s: float
    loop: Loop
    policy: PolicyRunner | None = None

    def summary(self, session: int, info: SessionInfo) -> Summary:
        events = [
            {"t_s": round(t, 3), "finger": i % N_FINGERS, "event": e}
            for t, i, e in self.loop.controller.events
            if i // N_FINGERS == session
        ]
        rl = self.loop.controller.rlnn
        return Summary(
            duration_s=round(self.steps * self.period_s, 6),
            steps=self.steps,
            controller=info.controller,
            patient=info.patient,
            seed=info.seed,
            fingers=self.loop.metrics.fingers(session),
            events=events,
            converged_s=self.loop.convergence.times(session) if rl is not None else [],
            safety=safety_counts(self.loop, self.policy),
        )


def run_batch(
    device: BatchDevice,
    config: ControllerConfig,
    duration_s: float,
    rng: np.random.Generator,
    progress: Callable[[int, int], None] | None = None,
    policy: PolicyRunner | None = None,
) -> BatchResult:
    """Run ``device.n_sessions`` sessions at once, vectorised, for ``duration_s``;
    ``policy``: a researcher's (``core.policy``), for a ``config`` with an action."""
    if not duration_s > 0:
        raise ValueError("duration must be > 0 s")
    check_pairing(policy, config)
    period = device.period_s
    n_steps = round(duration_s / period)
    loop = Loop(config, device.n_sessions, period, rng)
    fast = getattr(device, "run_closed_loop", None)
    tell = None if progress is None else (lambda k: progress(k, n_steps))
    if policy is None and fast is not None and fast(loop, n_steps, tell):
        return BatchResult(n_steps, period, loop)  # the device ran the loop itself
    position, force = device.start()
    every = max(1, n_steps // 100)
    try:
        for k in range(n_steps):
            t = k * period
            action, hold = loop.act(policy, t, position, force, None)
            (mode, flags, setpoint, speed), _ = loop.period(t, position, force, hold, action)
            position, force = device.exchange(mode, flags, setpoint, speed)
            if progress is not None and (k + 1) % every == 0:
                progress(k + 1, n_steps)
    finally:
        if policy is not None:
            policy.close()
    return BatchResult(n_steps, period, loop, policy)
