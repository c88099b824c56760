"""Controllers × patients × seeds, compared with paired intervals (``amadeo compare``).

Each controller variant (``core.variants``) runs every patient in one batch of
``seeds`` sim sessions with the same batch seed: session ``i`` of a patient meets the
same sensor noise and intention whatever the controller, and an RLNN starts from the
same random weights, so the sessions pair. Per patient, variant and measure the
comparison holds the mean over the seeds with its 95 % t interval, and the paired
difference against the baseline variant with its interval and paired t test
(``core.stats``).
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from amadeo_console.core.controllers import ControllerConfig
from amadeo_console.core.engine import SessionInfo
from amadeo_console.core.metrics import FingerSummary
from amadeo_console.core.stats import Interval, mean_interval, paired
from amadeo_console.core.variants import Variant
from amadeo_console.emulator.cohort import load_patients
from amadeo_console.emulator.patient import PatientParams
from amadeo_console.tui.sessions import run_many


@dataclass(frozen=True)
class Measure:
    name: str
    unit: str
    of: Callable[[Sequence[FingerSummary]], float]
    """The session's figure from its five fingers' summaries."""


TRACKING = Measure("tracking RMS", "mm", lambda fs: float(np.mean([f.tracking_rms_mm for f in fs])))
ROBOT_WORK = Measure("robot work", "J", lambda fs: float(sum(f.robot_work_j for f in fs)))
MEASURES = (
    TRACKING,
    ROBOT_WORK,
    Measure("participation", "", lambda fs: float(np.mean([f.participation for f in fs]))),
    Measure("mean assist", "N", lambda fs: float(np.mean([f.mean_assist_n for f in fs]))),
    Measure("peak force", "N", lambda fs: float(max(f.peak_force_n for f in fs))),
)
"""The session summary's measures: tracking RMS (mean of the fingers), robot work (their
sum), participation and mean assistance (means), peak force (the largest finger's)."""


@dataclass(frozen=True)
class Comparison:
    """What ``compare`` measured: ``values[patient, variant]`` is (seeds, measures)."""

    patients: tuple[str, ...]
    variants: tuple[str, ...]
    baseline: str
    seeds: int
    duration_s: float
    seed: int
    values: dict[tuple[str, str], np.ndarray]

    def interval(self, patient: str, variant: str, measure: int) -> Interval:
        return mean_interval(self.values[patient, variant][:, measure])

    def difference(self, patient: str, variant: str, measure: int) -> Interval:
        """``variant`` minus the baseline, paired by seed."""
        return paired(
            self.values[patient, variant][:, measure],
            self.values[patient, self.baseline][:, measure],
        )

    def to_json(self) -> dict[str, object]:
        rows = []
        for patient in self.patients:
            for variant in self.variants:
                for m, measure in enumerate(MEASURES):
                    iv = self.interval(patient, variant, m)
                    row: dict[str, object] = {
                        "patient": patient,
                        "controller": variant,
                        "measure": measure.name,
                        "unit": measure.unit,
                        "mean": iv.mean,
                        "ci95": [iv.low, iv.high],
                    }
                    if variant != self.baseline:
                        d = self.difference(patient, variant, m)
                        row["difference"] = {"mean": d.mean, "ci95": [d.low, d.high], "p": d.p}
                    rows.append(row)
        return {
            "seeds": self.seeds,
            "duration_s": self.duration_s,
            "seed": self.seed,
            "baseline": self.baseline,
            "results": rows,
        }

    def write_csv(self, path: Path) -> None:
        """One row per session: patient, controller, seed index, every measure."""
        with path.open("w", newline="", encoding="utf-8") as fh:
            out = csv.writer(fh)
            out.writerow(["patient", "controller", "session", *(m.name for m in MEASURES)])
            for patient in self.patients:
                for variant in self.variants:
                    for i, row in enumerate(self.values[patient, variant]):
                        out.writerow([patient, variant, i, *(f"{v:.6g}" for v in row)])


def batch_values(
    patient: PatientParams,
    variant: Variant,
    seeds: int,
    duration_s: float,
    seed: int,
    threads: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> np.ndarray:
    """One patient and controller: ``seeds`` paired sim sessions, every measure of
    each, (seeds, measures). What every cell of a comparison runs, locally or on a
    Dask worker (``amadeo_tui.dask_grid``)."""
    config = variant.apply(ControllerConfig())
    result = run_many(
        [patient] * seeds, config, duration_s, seed, progress, threads, variant.policy
    )
    info = SessionInfo(patient.name, seed, variant.name, "sim")
    fingers = [result.summary(i, info).fingers for i in range(seeds)]
    return np.array([[m.of(fs) for m in MEASURES] for fs in fingers])


def compare(
    patients: Sequence[str],
    variants: Sequence[Variant],
    baseline: Variant,
    seeds: int = 10,
    duration_s: float = 60.0,
    seed: int = 1,
    threads: int | None = None,
    progress: Callable[[float], None] | None = None,
    dask: object | None = None,
) -> Comparison:
    """Run every variant on every patient (presets, TOML files or cohorts:
    ``emulator.cohort``), ``seeds`` sessions each. ``progress(fraction)`` says how
    much of the work is done, 0-1. The baseline joins the variants if they lack it.
    A bad patient raises ``PatientFileError`` before anything runs. ``dask``: a Dask
    client (``amadeo_tui.dask_grid.client_for``) whose cluster runs the cells, one
    task each; the figures are the same."""
    if seeds < 2:
        raise ValueError("a comparison needs at least 2 seeds")
    params = [p for spec in patients for p in load_patients(spec)]
    if len({p.name for p in params}) != len(params):
        raise ValueError("two patients have the same name")
    names = [v.name for v in variants]
    if baseline.name not in names:
        variants = [baseline, *variants]
        names.insert(0, baseline.name)
    if len(set(names)) != len(names):
        raise ValueError("a controller is named twice")
    cells = [(patient, variant) for patient in params for variant in variants]
    if dask is not None:
        from amadeo_console.tui.dask_grid import run_grid

        tasks = [(p, v, seeds, duration_s, seed, 1) for p, v in cells]
        arrays = run_grid(dask, batch_values, tasks, progress)
    else:
        arrays = []
        for b, (patient, variant) in enumerate(cells):

            def tell(k: int, n: int, b: int = b) -> None:
                if progress is not None:
                    progress((b + k / max(1, n)) / len(cells))

            arrays.append(batch_values(patient, variant, seeds, duration_s, seed, threads, tell))
    values = {
        (patient.name, variant.name): np.asarray(a)
        for (patient, variant), a in zip(cells, arrays, strict=True)
    }
    if progress is not None:
        progress(1.0)
    return Comparison(
        tuple(p.name for p in params),
        tuple(names),
        baseline.name,
        seeds,
        duration_s,
        seed,
        values,
    )
