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


WORK_WEIGHT_MM2_S_PER_J = 30.0
"""The assist-as-needed objective's price of robot work: 1 J of it costs as much as
30 mm²·s of squared tracking error (``objective``). With it the two terms weigh about
the same for ``pid`` on the moderate preset over 60 s (297 and 299 mm²·s, mean of 10
seeds); a controller that gives less help for the same tracking scores better."""


def objective(
    sq_error: np.ndarray, robot_work: np.ndarray, period_s: float, work_weight: float
) -> np.ndarray:
    """The assist-as-needed objective per session, lower is better: what ``compare``
    weighs, tracking error against robot work, in one figure,
    ``J = dt * mean_f sum_k e_fk^2 + w * sum_f W_f`` (mm²·s: the session's duration
    times the mean of its fingers' squared tracking RMS, plus ``w`` times its robot
    work in J). From the per-finger sums of ``Metrics`` (session-major)."""
    tracking = period_s * sq_error.reshape(-1, N_FINGERS).mean(axis=1)
    return tracking + work_weight * robot_work.reshape(-1, N_FINGERS).sum(axis=1)


def finger_dicts(fingers: list[FingerSummary]) -> list[dict[str, float | str]]:
    return [asdict(f) for f in fingers]
