"""Session measures, accumulated per period, vectorised over fingers and sessions.

Everything here is computed from what the host sees (measured position and force and
the controller's own quantities), so a session on the robot is measured exactly like
one on the emulator.

* tracking RMS: position against the exercise target at the same instant, mm;
* assistance: the robot's force on the slide, estimated from the slide model and the
  measured finger force (``core.kernels.controller_output_finger``), N;
* work: positive mechanical work on the slide, of the patient (measured force times
  velocity) and of the robot (estimated robot force times velocity), J;
* participation: patient's positive work / (patient's + robot's), 0-1.

The per-period accumulation is the compiled ``core.kernels.metrics_update``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from amadeo_console.core import kernels
from amadeo_console.core.protocol import FINGERS, N_FINGERS


@dataclass(frozen=True)
class FingerSummary:
    name: str
    tracking_rms_mm: float
    mean_assist_n: float
    participation: float
    peak_force_n: float
    robot_work_j: float
    patient_work_j: float


class Metrics:
    def __init__(self, n_sessions: int, period_s: float) -> None:
        n = n_sessions * N_FINGERS
        self.n_sessions = n_sessions
        self.period_s = period_s
        self.steps = 0
        self.sq_error = np.zeros(n)
        self.assist_abs = np.zeros(n)
        self.robot_work = np.zeros(n)
        self.patient_work = np.zeros(n)
        self.peak_force = np.zeros(n)

    def update(
        self,
        position: np.ndarray,
        target: np.ndarray,
        velocity: np.ndarray,
        force: np.ndarray,
        robot_force: np.ndarray,
    ) -> None:
        kernels.metrics_update(
            np.asarray(position, dtype=float),
            target,
            velocity,
            np.asarray(force, dtype=float),
            robot_force,
            self.period_s,
            self.sq_error,
            self.assist_abs,
            self.robot_work,
            self.patient_work,
            self.peak_force,
        )
        self.steps += 1

    def fingers(self, session: int = 0) -> list[FingerSummary]:
        s = slice(session * N_FINGERS, (session + 1) * N_FINGERS)
        steps = max(self.steps, 1)
        rms = np.sqrt(self.sq_error[s] / steps)
        total = self.robot_work[s] + self.patient_work[s]
        part = np.divide(self.patient_work[s], total, out=np.zeros(N_FINGERS), where=total > 0)
        return [
            FingerSummary(
                name=FINGERS[i],
                tracking_rms_mm=float(rms[i]),
                mean_assist_n=float(self.assist_abs[s][i] / steps),
                participation=float(part[i]),
                peak_force_n=float(self.peak_force[s][i]),
                robot_work_j=float(self.robot_work[s][i]),
                patient_work_j=float(self.patient_work[s][i]),
            )
            for i in range(N_FINGERS)
        ]


def finger_dicts(fingers: list[FingerSummary]) -> list[dict[str, float | str]]:
    return [asdict(f) for f in fingers]
