"""Wiring: devices, patients and controllers into sessions (the CLI and console share it)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from core.controllers import ControllerConfig, ControllerKind
from core.engine import BatchResult, Session, SessionInfo, run_batch
from core.exercise import ContinuousPassiveMotion, GraspRelease
from core.protocol import N_FINGERS, Mode
from emulator.device import BatchSimulator, Emulator, SimulatedDevice
from emulator.patient import PatientParams, load

DEVICES_NOW = ("sim",)


class SetupError(ValueError):
    """A session that cannot be set up as asked (bad device, option or file)."""


@dataclass(frozen=True)
class SessionRequest:
    device: str = "sim"
    patient: str = "moderate"
    controller: ControllerKind = ControllerKind.RLNN
    duration_s: float = 60.0
    seed: int = 1
    mode: Mode = Mode.ACTIVE
    sensitivity: tuple[float, ...] = (1.0,) * N_FINGERS
    period_s: float = 0.010
    weights: Path | None = None


def controller_config(
    req: SessionRequest, base: ControllerConfig | None = None
) -> ControllerConfig:
    base = base or ControllerConfig()
    return replace(base, kind=req.controller, mode=req.mode, sensitivity=tuple(req.sensitivity))


def intention_for(config: ControllerConfig) -> GraspRelease | ContinuousPassiveMotion:
    """What the emulated patient sees: the exercise of the session's mode."""
    if config.mode == Mode.PASSIVE:
        return ContinuousPassiveMotion(config.exercise)
    return GraspRelease(config.exercise)


def build_session(
    req: SessionRequest, base: ControllerConfig | None = None
) -> tuple[Session, Emulator]:
    """A session on the in-process emulator (``--device sim``)."""
    if req.device not in DEVICES_NOW:
        raise SetupError(
            f"device {req.device!r} is not available: this build supports --device sim "
            "(the UDP link for 'emulator' and 'udp://HOST:PORT' is not built yet)"
        )
    patient = load(req.patient)
    config = controller_config(req, base)
    emulator = Emulator(
        [patient],
        intention_for(config),
        seed=req.seed,
        period_s=req.period_s,
        initial_position_mm=config.exercise.rom_min_mm,
    )
    info = SessionInfo(
        patient=patient.name, seed=req.seed, controller=str(req.controller), device=req.device
    )
    # Separate streams: the emulator's noise and the controller's initial weights.
    rng = np.random.default_rng([req.seed, 1])
    session = Session(SimulatedDevice(emulator), config, req.duration_s, info, rng)
    if req.weights is not None:
        if session.controller.rlnn is None:
            raise SetupError("--weights needs --controller rlnn")
        session.controller.rlnn.load(req.weights)
    return session, emulator


def build_batch(
    patients: list[PatientParams], config: ControllerConfig, seed: int, period_s: float = 0.010
) -> BatchSimulator:
    emulator = Emulator(
        patients,
        intention_for(config),
        seed=seed,
        period_s=period_s,
        initial_position_mm=config.exercise.rom_min_mm,
    )
    return BatchSimulator(emulator)


def run_many(
    patients: list[PatientParams],
    config: ControllerConfig,
    duration_s: float,
    seed: int,
    progress: Callable[[int, int], None] | None = None,
) -> BatchResult:
    """Many sim sessions at once, vectorised over sessions and fingers."""
    device = build_batch(patients, config, seed)
    return run_batch(device, config, duration_s, np.random.default_rng([seed, 1]), progress)
