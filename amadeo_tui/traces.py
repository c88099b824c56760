"""Per-step traces of a sim session, with the emulator's ground truth beside the host's
view: for the results script, the tests and anyone checking the controller."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from amadeo_console.core.engine import Summary
from amadeo_console.emulator.device import SimulatedDevice
from amadeo_console.tui.sessions import SessionRequest, emulator_for, session_on


@dataclass
class Trace:
    """Per-step arrays of one session, shape (steps, 5) except ``t`` (steps,)."""

    t: np.ndarray
    position: np.ndarray
    force: np.ndarray
    estimate: np.ndarray
    """The RLNN's force estimate (the measured force for controllers without one), N."""
    robot_force: np.ndarray
    """The host's estimate of the robot's force on the slide, N."""
    strength_cap: np.ndarray
    true_motor: np.ndarray
    true_finger: np.ndarray


def run_traced(req: SessionRequest) -> tuple[Trace, Summary]:
    """A ``sim`` session of ``req``, with the emulator's truth at each STATE."""
    device = SimulatedDevice(emulator_for(req), keep_truth=True)
    session = session_on(device, req, patient_name=device.emulator.patient.params[0].name)
    rows: dict[str, list[np.ndarray]] = {f.name: [] for f in fields(Trace)}
    for rec in session.steps():
        truth = device.truth
        assert truth is not None
        rows["t"].append(np.array(rec.t))
        rows["position"].append(rec.state.position)
        rows["force"].append(rec.state.force)
        rows["estimate"].append(rec.internals.rlnn_force_n.copy())
        rows["robot_force"].append(rec.internals.robot_force_n.copy())
        rows["strength_cap"].append(truth.strength_cap_n)
        rows["true_motor"].append(truth.motor_force_n)
        rows["true_finger"].append(truth.finger_force_n)
    return Trace(**{k: np.array(v) for k, v in rows.items()}), session.summary()


def estimate_error_windows(
    trace: Trace, early: tuple[float, float], late: tuple[float, float]
) -> tuple[float, float]:
    """Mean |estimate - next measured force| over two time windows (s), N."""
    return _prediction_error(trace, trace.estimate, early, late)


def persistence_error_windows(
    trace: Trace, early: tuple[float, float], late: tuple[float, float]
) -> tuple[float, float]:
    """The same for persistence, the last measured force as the prediction of the next
    (what ``estimate_error_windows``' estimate must beat to be worth using), N."""
    return _prediction_error(trace, trace.force, early, late)


def _prediction_error(
    trace: Trace, prediction: np.ndarray, *windows: tuple[float, float]
) -> tuple[float, ...]:
    """Mean |prediction - next measured force| in each window (s), N."""
    error = np.abs(prediction[:-1] - trace.force[1:])
    t = trace.t[1:]
    return tuple(float(error[(t >= lo) & (t < hi)].mean()) for lo, hi in windows)


def window_means(trace: Trace, width_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean |robot force| and mean strength cap over consecutive windows."""
    starts = np.arange(0.0, trace.t[-1] + 1e-9 - width_s + trace.t[1], width_s)
    assist, cap = [], []
    for lo in starts:
        m = (trace.t >= lo) & (trace.t < lo + width_s)
        assist.append(np.abs(trace.robot_force[m]).mean())
        cap.append(trace.strength_cap[m].mean())
    return np.array(assist), np.array(cap)
