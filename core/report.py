"""The clinical report of a recorded session: the measures the paper names as its next
step, per finger, from a recording alone (vectorised over the whole session).

* active ROM: the range the finger moved through by itself, both ways: over the moving
  periods (over 2 mm/s) of ACTIVE mode in which the patient did positive work on the
  slide, at least as much as the robot, the 2nd to 98th percentile of its position
  while grasping and while releasing, and the overlap of the two, mm (a passive
  spring does positive work only toward its rest, one way at each position: it adds
  no range);
* peak grasp and peak extension force: the largest measured force each way, N;
* mean assistance: mean |estimated robot force|, N;
* active participation: patient's positive work / (patient's + robot's), 0-1;
* repetitions: grasp/release cycles, counted when the position crosses from below a
  quarter of the active range to above three quarters; their peak frequency is the
  strongest non-zero frequency of the position's spectrum, Hz;
* tracking RMS against the exercise target, mm;
* session duration and its alarms (events at WARNING or above).

The work and participation sums are those of ``core.metrics`` (the live summary), so a
report of a whole recording gives the session summary's figures.
"""

from __future__ import annotations

import csv
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from amadeo_console.core.protocol import FINGERS, Mode
from amadeo_console.core.recording import COMMAND, CONTROLLER, EVENTS, STATE, WARNING, Recording


@dataclass(frozen=True)
class FingerReport:
    name: str
    active_rom_mm: float
    peak_grasp_force_n: float
    peak_extension_force_n: float
    mean_assist_n: float
    participation: float
    repetitions: int
    repetition_frequency_hz: float
    tracking_rms_mm: float


REPORT_FORMAT = 1
"""The version of ``SessionReport.to_json``'s layout (``report --json``)."""


@dataclass(frozen=True)
class SessionReport:
    file: str
    recording_format: int
    """The recording's ``core.recording.FORMAT_VERSION``."""
    patient: str
    controller: str
    duration_s: float
    steps: int
    complete: bool
    alarms: list[str]
    fingers: list[FingerReport]

    def to_json(self) -> dict[str, object]:
        return {"report_format": REPORT_FORMAT, **asdict(self)}


@dataclass(frozen=True)
class Series:
    """The recording's periodic topics as arrays, shape (steps, 5) but ``t`` (steps,)."""

    t: np.ndarray
    mode: np.ndarray
    position: np.ndarray
    force: np.ndarray
    target: np.ndarray
    velocity: np.ndarray
    robot_force: np.ndarray
    desired_assist: np.ndarray


def series(rec: Recording) -> Series:
    """Periods present on every periodic topic (a torn file may end mid-period)."""
    states, ctrl = rec.messages[STATE], rec.messages[CONTROLLER]
    n = min(len(states), len(ctrl), len(rec.messages[COMMAND]))

    def col(msgs: list[dict[str, object]], key: str, width: int = 5) -> np.ndarray:
        if n == 0:
            return np.zeros((0, width))
        # NaN where a value was not finite (JSON null): as the live measures do, a
        # non-finite value counts as zero.
        values = np.array([m[key] for m in msgs[:n]], dtype=float).reshape(n, -1)
        return np.nan_to_num(values, nan=0.0, posinf=0.0, neginf=0.0)

    return Series(
        t=col(states, "t", 1)[:, 0],
        mode=col(states, "mode", 1)[:, 0],
        position=col(states, "position"),
        force=col(states, "force"),
        target=col(ctrl, "target_mm"),
        velocity=col(ctrl, "velocity_mm_s"),
        robot_force=col(ctrl, "robot_force_n"),
        desired_assist=col(ctrl, "desired_assist_n"),
    )


def _repetitions(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per finger: cycles (low quarter -> high quarter crossings), and the active range."""
    lo, hi = np.percentile(x, [2, 98], axis=0) if len(x) else (np.zeros(5), np.zeros(5))
    low, high = lo + 0.25 * (hi - lo), lo + 0.75 * (hi - lo)
    # A hysteresis state per finger: -1 below low, +1 above high, else the last one.
    mark = np.where(x <= low, -1, np.where(x >= high, 1, 0))
    idx = np.where(mark != 0, np.arange(len(x))[:, None], 0)
    np.maximum.accumulate(idx, axis=0, out=idx)
    held = np.take_along_axis(mark, idx, axis=0)
    rises = ((held[1:] == 1) & (held[:-1] == -1)).sum(axis=0)
    return rises, lo, hi


def _own_range(x: np.ndarray, own: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per finger, 2nd and 98th percentile of the positions where ``own`` (0 if none)."""
    masked = np.where(own, x, np.nan)
    has = own.any(axis=0)
    lo = np.zeros(x.shape[1] if x.ndim == 2 else 5)
    hi = lo.copy()
    if has.any():
        lo[has] = np.nanpercentile(masked[:, has], 2, axis=0)
        hi[has] = np.nanpercentile(masked[:, has], 98, axis=0)
    return lo, hi


def _peak_frequency(x: np.ndarray, dt: float) -> np.ndarray:
    if len(x) < 4:
        return np.zeros(x.shape[1] if x.ndim == 2 else 5)
    spectrum = np.abs(np.fft.rfft(x - x.mean(axis=0), axis=0))
    freqs = np.fft.rfftfreq(len(x), dt)
    spectrum[0] = 0.0
    return freqs[np.argmax(spectrum, axis=0)]


def report(rec: Recording) -> SessionReport:
    s = series(rec)
    n = len(s.t)
    dt = float(np.median(np.diff(s.t))) if n > 1 else 0.01
    meta = rec.metadata.get("session", {})
    active = s.mode == Mode.ACTIVE
    x_active = s.position[active] if active.any() else s.position
    reps, _, _ = _repetitions(x_active)
    freq = _peak_frequency(x_active, dt)
    robot_power = s.robot_force * s.velocity
    patient_power = s.force * s.velocity
    moving = active[:, None] & (np.abs(s.velocity) > 2.0)
    own = moving & (patient_power > 0.0) & (patient_power >= robot_power)
    # Both ways: a passive spring does positive work only toward its rest, one way at
    # each position; the patient's own range is where the patient moves the slide both
    # ways (grasping and releasing).
    lo_g, hi_g = _own_range(s.position, own & (s.velocity > 0.0))
    lo_r, hi_r = _own_range(s.position, own & (s.velocity < 0.0))
    lo, hi = np.maximum(lo_g, lo_r), np.minimum(hi_g, hi_r)
    hi = np.maximum(hi, lo)  # no overlap: no own range
    robot_work = (np.maximum(0.0, robot_power) * dt * 1e-3).sum(axis=0)
    patient_work = (np.maximum(0.0, patient_power) * dt * 1e-3).sum(axis=0)
    total = robot_work + patient_work
    part = np.divide(patient_work, total, out=np.zeros(5), where=total > 0)
    rms = np.sqrt(((s.position - s.target) ** 2).mean(axis=0)) if n else np.zeros(5)
    assist = np.abs(s.robot_force).mean(axis=0) if n else np.zeros(5)
    grasp = np.maximum(0.0, s.force.max(axis=0)) if n else np.zeros(5)
    extension = np.maximum(0.0, -s.force.min(axis=0)) if n else np.zeros(5)
    fingers = [
        FingerReport(
            name=FINGERS[i],
            active_rom_mm=round(float(hi[i] - lo[i]), 3),
            peak_grasp_force_n=round(float(grasp[i]), 3),
            peak_extension_force_n=round(float(extension[i]), 3),
            mean_assist_n=round(float(assist[i]), 4),
            participation=round(float(part[i]), 4),
            repetitions=int(reps[i]),
            repetition_frequency_hz=round(float(freq[i]), 4),
            tracking_rms_mm=round(float(rms[i]), 4),
        )
        for i in range(len(FINGERS))
    ]
    alarms = [e["message"] for e in rec.messages[EVENTS] if e.get("level", 0) >= WARNING]
    return SessionReport(
        file=str(rec.path),
        recording_format=rec.format_version,
        patient=meta.get("patient", "?"),
        controller=meta.get("controller", "?"),
        duration_s=round(n * dt, 3),
        steps=n,
        complete=rec.complete,
        alarms=alarms,
        fingers=fingers,
    )


def write_csv(rec: Recording, folder: Path) -> Path:
    """The session's time series, one row per period: ``<stem>.csv`` in ``folder``."""
    s = series(rec)
    path = folder / (Path(rec.path).stem + ".csv")
    columns = {
        "position_mm": s.position,
        "force_n": s.force,
        "target_mm": s.target,
        "robot_force_n": s.robot_force,
        "desired_assist_n": s.desired_assist,
    }
    header = ["t_s", "mode"] + [f"{key}_{f}" for key in columns for f in FINGERS]
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        rows = np.column_stack([s.t, s.mode, *columns.values()]) if len(s.t) else []
        w.writerows([f"{v:.6g}" for v in row] for row in rows)
    return path
