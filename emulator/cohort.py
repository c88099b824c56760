"""Cohorts of emulated patients: a table of their parameters, or a seeded generator.

``load_patients(spec)`` reads what ``--patients`` and the Gymnasium environment take:

* a preset or a TOML patient file (``emulator.patient.load``): one patient;
* a ``.csv`` table, one patient a row: a ``name`` column, optionally a ``base`` column
  (a preset the row's missing parameters come from), and any of the parameters
  (``emulator.patient.PARAMETER_NAMES``), each cell one number for every finger or
  five separated by spaces (thumb to little); an empty cell is the base's value;
* ``generate:N`` or ``generate:N:SEED``: N plausible patients drawn with SEED (1 by
  default), each between the ``healthy`` and ``severe`` presets (``generated``).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from amadeo_console.core.protocol import N_FINGERS
from amadeo_console.emulator.patient import (
    PARAMETER_NAMES,
    PatientFileError,
    PatientParams,
    from_mapping,
    load,
    preset,
)

GENERATE = "generate:"
JITTERED = ("strength_n", "effort_n", "gain_n_per_mm", "damping_n_s_per_mm")
"""The generator's parameters that vary from finger to finger as well."""
JITTER = 0.1
"""Their per-finger spread: a log-normal factor with this standard deviation (about
±20 % for 95 % of the fingers)."""
MAX_COHORT = 10000


def generated(n: int, seed: int = 1) -> list[PatientParams]:
    """``n`` plausible patients: each has a severity ``s`` drawn uniformly in 0-1, and
    every parameter is ``healthy + s (severe - healthy)`` of the two presets, finger
    by finger (so between them: strength 15 N down to 1.2 N, reaction 0.05-0.2 s,
    active range 0-100 mm down to 30-65 mm...), ``JITTERED``'s times a per-finger
    log-normal factor (``JITTER``). Named ``gen<seed>-<i>``."""
    if not 1 <= n <= MAX_COHORT:
        raise PatientFileError(f"a generated cohort holds 1-{MAX_COHORT} patients, not {n}")
    rng = np.random.default_rng([seed, 7])
    lo, hi = preset("healthy"), preset("severe")
    patients = []
    for i in range(n):
        s = rng.uniform()
        values: dict[str, object] = {}
        for key in PARAMETER_NAMES:
            a, b = np.array(getattr(lo, key)), np.array(getattr(hi, key))
            v = a + s * (b - a)
            if key in JITTERED:
                v = v * np.exp(rng.normal(0.0, JITTER, N_FINGERS))
            values[key] = [float(x) for x in v]
        patients.append(from_mapping(f"gen{seed}-{i}", values))
    return patients


def _cell(text: str, where: str) -> float | list[float]:
    parts = text.split()
    try:
        numbers = [float(p) for p in parts]
    except ValueError:
        raise PatientFileError(f"{where}: {text!r} is not a number") from None
    if len(numbers) == 1:
        return numbers[0]
    if len(numbers) != N_FINGERS:
        raise PatientFileError(f"{where}: needs one number or {N_FINGERS}, got {len(numbers)}")
    return numbers


def read_table(path: Path) -> list[PatientParams]:
    """A cohort table (``.csv``): one patient a row (see the module)."""
    try:
        # utf-8-sig: a spreadsheet's "CSV UTF-8" starts with a byte-order mark.
        with path.open(newline="", encoding="utf-8-sig") as fh:
            rows = [
                {None if k is None else k.strip(): v for k, v in row.items()}
                for row in csv.DictReader(fh)
            ]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise PatientFileError(f"cannot read cohort {path}: {exc}") from None
    if not rows:
        raise PatientFileError(f"cohort {path}: no patients (a header and a row a patient)")
    patients = []
    for line, row in enumerate(rows, start=2):
        where = f"{path}:{line}"
        if None in row or None in row.values():
            raise PatientFileError(f"{where}: the row's cells do not match the header")
        table: dict[str, object] = {}
        for key, text in row.items():
            assert key is not None  # a row longer than the header was refused above
            if key in ("name", "base") or not text.strip():
                continue
            table[key] = _cell(text, f"{where}: {key}")
        base_name = (row.get("base") or "").strip()
        name = (row.get("name") or "").strip() or f"{path.stem}-{line - 1}"
        try:
            base = preset(base_name) if base_name else None
            patients.append(from_mapping(name, table, base))
        except PatientFileError as exc:
            raise PatientFileError(f"{where}: {exc}") from None
    if len({p.name for p in patients}) != len(patients):
        raise PatientFileError(f"cohort {path}: two patients have the same name")
    return patients


def load_patients(spec: str) -> list[PatientParams]:
    """The patients ``spec`` names: a preset, a TOML file, a ``.csv`` cohort or
    ``generate:N[:SEED]``. A PatientFileError (one line) names what is wrong."""
    spec = spec.strip()
    if spec.startswith(GENERATE):
        parts = spec[len(GENERATE) :].split(":")
        try:
            n = int(parts[0])
            seed = int(parts[1]) if len(parts) > 1 else 1
        except (ValueError, IndexError):
            raise PatientFileError(f"{spec!r}: use generate:N or generate:N:SEED") from None
        if len(parts) > 2 or seed < 0:
            raise PatientFileError(f"{spec!r}: use generate:N or generate:N:SEED")
        return generated(n, seed)
    if spec.endswith(".csv"):
        return read_table(Path(spec))
    return [load(spec)]
