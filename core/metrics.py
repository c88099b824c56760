"""Session measures, accumulated per period, vectorised over fingers and sessions.

Everything here is computed from what the host sees (measured position and force and
the controller's own quantities), so a session on the robot is measured exactly like
one on the emulator.

* tracking RMS: position against the exercise target at the same instant, mm;
* assistance: the robot's force on the slide, estimated from the slide model and the
  measured finger force (``Controller.robot_force_estimate``), N;
* work: positive mechanical work on the slide, of the patient (measured force times
  velocity) and of the robot (estimated robot force times velocity), J;
* participation: patient's positive work / (patient's + robot's), 0-1.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from core.fastnp import all_finite as _finite
from core.protocol import FINGERS, N_FINGERS

_ZERO = np.array(0.0)
_MILLI = np.array(1e-3)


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
        self._k_dt = np.array(period_s)  # numpy combines 0-d arrays faster than floats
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
        error = position - target
        robot_power = robot_force * velocity
        patient_power = force * velocity
        if (
            _finite(error)
            and _finite(robot_force)
            and _finite(robot_power)
            and _finite(patient_power)
            and _finite(force)
        ):
            # np.nan_to_num would change nothing.
            abs_robot, abs_force = np.abs(robot_force), np.abs(force)
        else:
            error = np.nan_to_num(error)
            abs_robot = np.abs(np.nan_to_num(robot_force))
            robot_power = np.nan_to_num(robot_power)
            patient_power = np.nan_to_num(patient_power)
            abs_force = np.abs(np.nan_to_num(force))
        self.sq_error += error * error
        self.assist_abs += abs_robot
        # N * mm/s * s = mJ
        self.robot_work += np.maximum(_ZERO, robot_power) * self._k_dt * _MILLI
        self.patient_work += np.maximum(_ZERO, patient_power) * self._k_dt * _MILLI
        self.peak_force = np.maximum(self.peak_force, abs_force)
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
