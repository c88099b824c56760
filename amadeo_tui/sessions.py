"""Wiring: devices, patients and controllers into sessions (the CLI and console share it)."""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import importlib.metadata
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

from amadeo_console.core import kernels
from amadeo_console.core.controllers import ControllerConfig, ControllerKind
from amadeo_console.core.device import Device
from amadeo_console.core.engine import BatchResult, SafePolicy, Session, SessionInfo, run_batch
from amadeo_console.core.exercise import within_speed
from amadeo_console.core.link import LinkConfig, LinkError, UdpDevice, parse_udp_url
from amadeo_console.core.policy import PolicyError, PolicyRunner, load_policy, probe
from amadeo_console.core.protocol import N_FINGERS, Mode, State
from amadeo_console.core.recording import Recorder, RecordingError, new_recording_path
from amadeo_console.core.rlnn import RLNNConfig, read_weights
from amadeo_console.core.variants import Variant
from amadeo_console.emulator.device import (
    SimulatedDevice,
    build_batch,
    intention_for,
)
from amadeo_console.emulator.patient import PatientParams, load
from amadeo_console.emulator.robot import Emulator
from amadeo_console.emulator.server import STANDALONE_SPIN_S, EmulatorServer, bound_socket
from amadeo_console.tui import lifeline
from amadeo_console.tui.defaults import DEVICE_HELP

STARTUP_TIMEOUT_S = 30.0


class SetupError(ValueError):
    """A session that cannot be set up as asked (bad device, option or file)."""


@dataclass(frozen=True)
class SessionRequest:
    device: str = "sim"
    patient: str = "moderate"
    controller: Variant | ControllerKind | str = ControllerKind.RLNN
    """The controller and its modifiers (``core.variants``: ``rlnn``, ``pid+shared``...);
    a kind or a name is read as its ``Variant``."""
    duration_s: float = 60.0
    seed: int = 1
    mode: Mode = Mode.ACTIVE
    sensitivity: tuple[float, ...] = (1.0,) * N_FINGERS
    period_s: float = 0.010
    weights: Path | None = None
    safe_policy: SafePolicy = SafePolicy.RESET
    rlnn: RLNNConfig | None = None
    """The RLNN's settings (hidden units, learning); None: those of ``base``."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "controller", Variant.parse(self.controller))


def controller_config(
    req: SessionRequest, base: ControllerConfig | None = None
) -> ControllerConfig:
    base = base or ControllerConfig()
    rlnn = base.rlnn if req.rlnn is None else req.rlnn
    config = replace(base, mode=req.mode, sensitivity=tuple(req.sensitivity), rlnn=rlnn)
    if req.device.startswith("tyros://"):
        config = at_tyros_speed(config)
    return Variant.parse(req.controller).apply(config)


def at_tyros_speed(config: ControllerConfig) -> ControllerConfig:
    """``config`` with its exercise kept to tyroS's velocity limit (tyroS moves the
    slides no faster): what a tyros:// session runs, and the emulator as tyroS serves."""
    from amadeo_console.core.tyros import slowest_speed_mm_s

    return replace(config, exercise=within_speed(config.exercise, slowest_speed_mm_s()))


def emulator_for(req: SessionRequest, base: ControllerConfig | None = None) -> Emulator:
    """The emulated device and patient of a request (the same for sim and emulator)."""
    config = controller_config(req, base)
    return Emulator(
        [load(req.patient)],
        intention_for(config),
        seed=req.seed,
        period_s=req.period_s,
        initial_position_mm=config.exercise.rom_min_mm,
    )


def serve_bundled(conn: Connection, req: SessionRequest, base: ControllerConfig | None) -> None:
    """The bundled emulator's process: serve on a free loopback port until told to stop,
    or until the parent is gone (its end of the pipe closes; the kernel's SIGTERM ends
    it too: ``amadeo_tui.lifeline``)."""
    from amadeo_console.tui.cpus import keep_to_rest

    keep_to_rest()  # a robot has processors of its own: off the control loop's CPUs
    # The address first: the host prepares its controller while the emulator's kernels
    # load (compile, on a first run); its first datagrams wait in the socket.
    sock = bound_socket(("127.0.0.1", 0))
    conn.send(sock.getsockname())
    try:
        server = EmulatorServer(emulator_for(req, base), spin_s=STANDALONE_SPIN_S, sock=sock)
    except Exception as exc:  # noqa: BLE001 - told to the host, in one line
        conn.send(("error", str(exc) or type(exc).__name__))
        return
    server.start()
    conn.send("ready")
    with contextlib.suppress(EOFError, OSError):
        conn.recv()
    server.stop()


class BundledEmulator(UdpDevice):
    """``--device emulator``: an ``EmulatorServer`` in a process of its own (it has a core
    and an interpreter to itself, as a robot would) on a free loopback port, spoken to
    over real UDP; stopped when the session closes, or when this process ends."""

    def __init__(
        self, req: SessionRequest, base: ControllerConfig | None, config: LinkConfig | None = None
    ) -> None:
        # Forked before any thread of ours runs (build_session comes first), so nothing
        # is held across the fork; it cannot outlive this process (lifeline).
        self._process, self._conn = lifeline.start(
            serve_bundled, (req, base), "amadeo-emulator", daemon=True
        )
        if not self._conn.poll(STARTUP_TIMEOUT_S):
            self._end_process()
            raise SetupError(f"the bundled emulator did not start in {STARTUP_TIMEOUT_S:g} s")
        try:
            host, port = self._conn.recv()
        except EOFError as exc:
            self._end_process()
            raise SetupError("the bundled emulator stopped while starting") from exc
        super().__init__(host, port, req.period_s, config=config, url="emulator")
        self._ready = False

    def start(self) -> State:
        """Wait until the emulator has loaded its kernels (it sent its address first,
        so the host prepared its controller meanwhile), then claim it."""
        if not self._ready:
            if not self._conn.poll(STARTUP_TIMEOUT_S):
                raise SetupError(f"the bundled emulator did not start in {STARTUP_TIMEOUT_S:g} s")
            try:
                answer = self._conn.recv()
            except EOFError:
                answer = ("error", "it stopped while starting")
            if answer != "ready":
                raise SetupError(f"the bundled emulator could not start: {answer[1]}")
            self._ready = True
        return super().start()

    def close(self) -> None:
        try:
            super().close()
        finally:
            self._end_process()

    def _end_process(self) -> None:
        with contextlib.suppress(OSError, BrokenPipeError):
            self._conn.send("stop")
        self._process.join(timeout=3.0)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(timeout=3.0)
        lifeline.release(self._conn)


def device_for(
    req: SessionRequest, emulator: Emulator | None, base: ControllerConfig | None = None
) -> Device:
    """The device a URL names (``emulator`` is the sim device's)."""
    url = req.device
    if url == "sim":
        assert emulator is not None
        return SimulatedDevice(emulator)
    if url == "emulator":
        return BundledEmulator(req, base)
    if url.startswith("udp://"):
        try:
            host, port = parse_udp_url(url)
            return UdpDevice(host, port, req.period_s, url=url)
        except LinkError as exc:
            raise SetupError(str(exc)) from exc
    if url.startswith("tyros://"):
        from amadeo_console.core.tyros_link import TyrosDevice, parse_tyros_url

        try:
            host, port = parse_tyros_url(url)
            return TyrosDevice(host, port, req.period_s, url=url)
        except LinkError as exc:
            raise SetupError(str(exc)) from exc
    raise SetupError(f"unknown device {url!r}: use {DEVICE_HELP}")


def session_on(
    device: Device,
    req: SessionRequest,
    base: ControllerConfig | None = None,
    patient_name: str | None = None,
    weights: dict[str, np.ndarray] | None = None,
) -> Session:
    """A session of ``req`` on ``device`` (any device: tests wire proxies in here).
    ``weights``: ``req.weights`` as already read (``read_weights``), not read again."""
    config = controller_config(req, base)
    info = SessionInfo(
        patient=patient_name or req.patient,
        seed=req.seed,
        controller=str(req.controller),
        device=device.url,
    )
    # Separate streams: the emulator's noise and the controller's initial weights.
    rng = np.random.default_rng([req.seed, 1])
    session = Session(device, config, req.duration_s, info, rng, req.safe_policy)
    if req.weights is not None:
        if session.controller.rlnn is None:
            raise SetupError("--weights needs --controller rlnn")
        if weights is None:
            session.controller.rlnn.load(req.weights)
        else:
            session.controller.rlnn.set_weights(weights)
    spec = Variant.parse(req.controller).policy
    if spec is not None:  # last: its process runs from here on
        session.policy = policy_runner(spec, 1, session.period_s, device.url != "sim")
    return session


def policy_runner(spec: str, n_sessions: int, period_s: float, realtime: bool) -> PolicyRunner:
    """The policy ``spec`` names, loaded and probed (``core.policy``), ready to answer
    ``n_sessions`` sessions a period (``realtime``: on a device's clock, from a process
    of its own, which probes it there: warm, timed where it runs); a SetupError (one
    line) if it cannot."""
    try:
        policy = load_policy(spec)
        if not realtime:
            probe(policy, period_s, n_sessions)
        return PolicyRunner(policy, n_sessions, period_s, lifeline if realtime else None)
    except PolicyError as exc:
        raise SetupError(str(exc)) from None


def build_session(
    req: SessionRequest, base: ControllerConfig | None = None
) -> tuple[Session, Emulator | None]:
    """A session on the device ``req.device`` names, and the in-process emulator behind
    it (``sim`` only; None for the others)."""
    weights = None
    if req.weights is not None:
        # A bad weights file is refused here, before any device starts or records.
        rlnn = controller_config(req, base).rlnn
        weights = read_weights(req.weights, rlnn.hidden_units, N_FINGERS, rlnn.role)
    emulator = emulator_for(req, base) if req.device == "sim" else None
    if emulator is not None:
        patient = emulator.patient.params[0].name
    elif req.device == "emulator":
        # The bundled emulator runs in its own process; its patient is checked here,
        # with a one-line error (without compiling the emulator's kernels twice).
        patient = load(req.patient).name
    else:
        patient = req.patient
    device = device_for(req, emulator, base)
    try:
        return session_on(device, req, base, patient, weights), emulator
    except Exception:
        device.close()
        raise


def run_many(
    patients: list[PatientParams],
    config: ControllerConfig,
    duration_s: float,
    seed: int,
    progress: Callable[[int, int], None] | None = None,
    threads: int | None = None,
    policy: str | None = None,
) -> BatchResult:
    """Many sim sessions at once, vectorised over sessions and fingers. From 40
    sessions on the kernels share the fingers among ``threads`` CPU threads (None:
    all numba may use); the results do not depend on it. ``policy``: a researcher's
    (``python:module:factory``), answering for every session each period."""
    device = build_batch(patients, config, seed)
    period = device.period_s
    runner = None if policy is None else policy_runner(policy, len(patients), period, False)
    rng = np.random.default_rng([seed, 1])
    with kernels.threads(threads):
        return run_batch(device, config, duration_s, rng, progress, runner)


def software_version() -> str:
    try:
        return importlib.metadata.version("amadeo-console")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def session_metadata(
    req: SessionRequest, session: Session, patient_id: str, start: float
) -> dict[str, str]:
    """The MCAP ``session`` metadata: who (pseudonymously), what, how, when."""
    config = session.config
    return {
        "patient_id": patient_id,
        "patient": session.info.patient,
        "patient_source": req.patient,
        "controller": str(req.controller),
        "controller_config": json.dumps(dataclasses.asdict(config), default=str),
        "mode": config.mode.name,
        "sensitivity": json.dumps(list(config.sensitivity)),
        "seed": str(req.seed),
        "device": session.device.url,
        "period_s": str(session.period_s),
        "duration_s": str(req.duration_s),
        "weights": str(req.weights) if req.weights else "",
        "software_version": software_version(),
        "start_time": datetime.datetime.fromtimestamp(start, datetime.UTC).isoformat(),
    }


def attach_recorder(
    session: Session, req: SessionRequest, folder: Path, patient_id: str
) -> Recorder:
    """Record ``session`` into ``folder/<UTC time>_<patient>.mcap`` (created 0640, never
    over an existing file). A folder that cannot be made or written is a SetupError.
    A ``sim`` session (faster than real time) is recorded whole: the loop waits for
    the writer rather than drop a period or an event (up to 5 s, for a hung sink); a
    real-time one never waits."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SetupError(f"cannot create the recordings folder {folder}: {exc.strerror}") from exc
    start = time.time()
    path = new_recording_path(folder, session.info.patient, start)
    try:
        recorder = Recorder(
            path,
            session_metadata(req, session, patient_id, start),
            lossless=session.device.url == "sim",
        )
    except RecordingError as exc:
        raise SetupError(str(exc)) from exc
    session.recorder = recorder
    return recorder


def attach_lsl(session: Session, req: SessionRequest, patient_id: str) -> None:
    """Stream the session over Lab Streaming Layer (``core.lsl``); a SetupError (the
    session released) if pylsl cannot load."""
    from amadeo_console.core.lsl import LslOutlet, lsl_available

    why = lsl_available()
    if why is not None:
        session.release()
        raise SetupError(why)
    info = {
        "patient_id": patient_id,
        "patient": session.info.patient,
        "controller": session.info.controller,
        "device": session.info.device,
        "software": f"amadeo {software_version()}",
    }
    rom = lambda: getattr(session.device, "rom", None)  # noqa: E731 - known once it starts
    session.streams["lsl"] = LslOutlet(1.0 / req.period_s, info, rom)


def attach_foxglove(session: Session, bind: tuple[str, int]) -> str:
    """Serve the session live to Foxglove (``core.foxglove_live``); its ws:// URL. A
    SetupError (the session released) if foxglove-sdk cannot load or the port is taken."""
    from amadeo_console.core.foxglove_live import FoxgloveLive, foxglove_available

    why = foxglove_available()
    if why is None:
        try:
            live = FoxgloveLive(*bind)
        except OSError as exc:
            why = str(exc)
    if why is not None:
        session.release()
        raise SetupError(why)
    session.streams["foxglove"] = live
    return live.url


def build_recorded_session(
    req: SessionRequest, folder: Path | None, patient_id: str = "unassigned"
) -> Session:
    """``build_session``, recording into ``folder`` (None: not recorded). If the
    recording cannot be set up, the device is released before the SetupError."""
    session, _ = build_session(req)
    if folder is not None:
        try:
            attach_recorder(session, req, folder, patient_id)
        except SetupError:
            session.release()
            raise
    return session
