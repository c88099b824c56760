"""Patient models: the force each finger applies to its slide.

A patient follows the exercise shown to them (the intention) with a reaction delay,
inside their active range of motion, and pushes toward it with a force that is capped
by their strength. On top come passive stiffness of the hand, velocity-dependent
spastic resistance to extension, tremor, and fatigue that lowers the strength cap with
the work done (and recovers with rest).

Per finger (arrays of shape (n,)), the force on the slide in N (+ = grasping):

    cap    = strength * (1 - fatigue)
    active = clip(effort * tanh(v_int / 5 mm/s) + gain * (x_int - x)
                  + damping * (v_int - v), -cap, cap)
             (fading to 0 within 5 mm outside the active range of motion)
    passive= -passive_stiffness * (x - rest_position)
    spastic= -spasticity * max(0, -v - spastic_threshold)      (resists extension only)
    tremor = tremor_amplitude * sin(2 pi tremor_frequency t + phase)

    d fatigue/dt = fatigue_per_j * max(0, active * v) / 1000 - fatigue / recovery_s

Parameter files are TOML (see ``presets/*.toml`` and the README): a ``[patient]``
table of parameters, each a number (all fingers) or a list of five (thumb .. little).
"""

from __future__ import annotations

import functools
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path

import numpy as np

from core.fastnp import count_nonzero as _count
from emulator import kernels

FINGERS = ("thumb", "index", "middle", "ring", "little")
N_FINGERS = len(FINGERS)
ACTIVE_FADE_MM = 5.0
"""Outside its active range a finger's force fades to nothing over this distance, mm."""
PRESETS = ("healthy", "mild", "moderate", "severe", "flaccid", "spastic")


# Constants as 0-d arrays: numpy combines them with arrays faster than Python floats.
_FIFTH = np.array(0.2)


class PatientFileError(ValueError):
    """A patient file that cannot be read or holds an invalid parameter."""


@dataclass(frozen=True)
class PatientParams:
    """One patient, per finger. Every field holds five values, thumb to little."""

    name: str
    strength_n: tuple[float, ...]
    """Maximum active force the finger can produce, N."""
    effort_n: tuple[float, ...]
    """Force the patient puts into an intended movement from the start (their learned
    sense of the slide's friction), in its direction, N."""
    gain_n_per_mm: tuple[float, ...]
    """How hard the patient pushes per mm between intention and slide, N/mm."""
    damping_n_s_per_mm: tuple[float, ...]
    """Patient's velocity feedback toward the intended speed, N per mm/s."""
    reaction_delay_s: tuple[float, ...]
    """Delay between the exercise target and the patient's intention, s."""
    active_rom_min_mm: tuple[float, ...]
    """Lower end of the range the patient can reach actively, mm."""
    active_rom_max_mm: tuple[float, ...]
    """Upper end of the range the patient can reach actively, mm."""
    passive_stiffness_n_per_mm: tuple[float, ...]
    """Passive stiffness of the finger around its rest position, N/mm."""
    rest_position_mm: tuple[float, ...]
    """Where the relaxed finger rests, mm."""
    spasticity_n_s_per_mm: tuple[float, ...]
    """Velocity-dependent resistance to extension, N per mm/s."""
    spastic_threshold_mm_s: tuple[float, ...]
    """Extension speed above which spastic resistance sets in, mm/s."""
    tremor_amplitude_n: tuple[float, ...]
    """Tremor force amplitude, N."""
    tremor_frequency_hz: tuple[float, ...]
    """Tremor frequency, Hz."""
    fatigue_per_j: tuple[float, ...]
    """Fatigue gained per joule of positive active work (1 = strength gone), 1/J."""
    recovery_s: tuple[float, ...]
    """Time constant of recovery from fatigue, s."""
    initial_fatigue: tuple[float, ...]
    """Fatigue at the start of the session, 0-1 (a patient who arrives tired)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "name":
                continue
            values = getattr(self, f.name)
            if len(values) != N_FINGERS:
                raise PatientFileError(f"{f.name}: needs {N_FINGERS} values, got {len(values)}")
            arr = np.asarray(values, dtype=float)
            if not np.all(np.isfinite(arr)):
                raise PatientFileError(f"{f.name}: values must be finite numbers")
            if f.name != "name" and np.any(arr < 0):
                raise PatientFileError(f"{f.name}: values must be >= 0, got {list(values)}")
        if any(v >= 1 for v in self.initial_fatigue):
            raise PatientFileError("initial_fatigue: values must be below 1")
        lo, hi = np.asarray(self.active_rom_min_mm), np.asarray(self.active_rom_max_mm)
        if np.any(lo > hi) or np.any(hi > 100):
            raise PatientFileError("active range: need 0 <= active_rom_min_mm <= max <= 100")
        if any(v <= 0 for v in self.recovery_s):
            raise PatientFileError("recovery_s: values must be > 0")

    def array(self, name: str) -> np.ndarray:
        return np.asarray(getattr(self, name), dtype=float)

    def scaled(self, **factors: float) -> PatientParams:
        """A copy with some parameters multiplied by a factor (e.g. ``strength_n=0.5``)."""
        changes = {k: tuple(float(v) * f for v in getattr(self, k)) for k, f in factors.items()}
        return _replace(self, **changes)


def _replace(p: PatientParams, **changes: object) -> PatientParams:
    values = {f.name: getattr(p, f.name) for f in fields(p)}
    values.update(changes)
    return PatientParams(**values)  # type: ignore[arg-type]


PARAMETER_NAMES = tuple(f.name for f in fields(PatientParams) if f.name != "name")


def from_mapping(
    name: str, table: dict[str, object], base: PatientParams | None = None
) -> PatientParams:
    """Build a patient from a mapping of parameter -> number or list of five numbers.

    Parameters missing from the mapping come from ``base`` (a preset named by the
    key ``base`` in a file), or it is an error when there is no base.
    """
    unknown = sorted(set(table) - set(PARAMETER_NAMES) - {"base", "name"})
    if unknown:
        raise PatientFileError(
            f"unknown parameter {unknown[0]!r} (known: {', '.join(PARAMETER_NAMES)})"
        )
    values: dict[str, object] = {"name": str(table.get("name", name))}
    for key in PARAMETER_NAMES:
        if key in table:
            raw = table[key]
            if isinstance(raw, bool) or not isinstance(raw, int | float | list):
                raise PatientFileError(f"{key}: expected a number or a list of {N_FINGERS} numbers")
            items = raw if isinstance(raw, list) else [raw] * N_FINGERS
            if len(items) != N_FINGERS:
                raise PatientFileError(f"{key}: needs {N_FINGERS} values, got {len(items)}")
            if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in items):
                raise PatientFileError(f"{key}: every value must be a number")
            values[key] = tuple(float(v) for v in items)
        elif base is not None:
            values[key] = getattr(base, key)
        else:
            raise PatientFileError(f"missing parameter {key!r} (or name a preset with base = ...)")
    return PatientParams(**values)  # type: ignore[arg-type]


@functools.cache
def preset(name: str) -> PatientParams:
    """One of the bundled presets: healthy, mild, moderate, severe, flaccid, spastic
    (read once: the parameters are frozen)."""
    if name not in PRESETS:
        raise PatientFileError(
            f"unknown patient preset {name!r} (choose from {', '.join(PRESETS)})"
        )
    text = resources.files("emulator.presets").joinpath(f"{name}.toml").read_text()
    return _parse(text, name, source=f"preset {name}")


def _parse(text: str, name: str, source: str) -> PatientParams:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise PatientFileError(f"{source}: not valid TOML ({exc})") from None
    table = doc.get("patient")
    if not isinstance(table, dict):
        raise PatientFileError(f"{source}: needs a [patient] table")
    base_name = table.get("base")
    try:
        base = preset(str(base_name)) if base_name is not None else None
        return from_mapping(name, table, base)
    except PatientFileError as exc:
        raise PatientFileError(f"{source}: {exc}") from None


def load(spec: str) -> PatientParams:
    """A preset name, or the path of a TOML patient file."""
    if spec in PRESETS:
        return preset(spec)
    path = Path(spec)
    if path.suffix != ".toml" and not path.exists():
        raise PatientFileError(
            f"unknown patient {spec!r}: give a preset ({', '.join(PRESETS)}) or a .toml file"
        )
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise PatientFileError(f"cannot read patient file {spec}: {exc}") from None
    return _parse(text, path.stem, source=str(path))


_KERNEL_ROWS = (
    (kernels.P_STRENGTH, "strength_n"),
    (kernels.P_EFFORT, "effort_n"),
    (kernels.P_GAIN, "gain_n_per_mm"),
    (kernels.P_DAMPING, "damping_n_s_per_mm"),
    (kernels.P_ROM_LO, "active_rom_min_mm"),
    (kernels.P_ROM_HI, "active_rom_max_mm"),
    (kernels.P_PASSIVE, "passive_stiffness_n_per_mm"),
    (kernels.P_REST, "rest_position_mm"),
    (kernels.P_SPASTICITY, "spasticity_n_s_per_mm"),
    (kernels.P_SPASTIC_THRESHOLD, "spastic_threshold_mm_s"),
    (kernels.P_FATIGUE_RATE, "fatigue_per_j"),
    (kernels.P_RECOVERY, "recovery_s"),
    (kernels.P_TREMOR_AMPLITUDE, "tremor_amplitude_n"),
)
_DERIVED_ROWS = (kernels.P_TREMOR_PHASE, kernels.P_TREMOR_OMEGA)  # set by PatientModel
assert sorted([row for row, _ in _KERNEL_ROWS] + list(_DERIVED_ROWS)) == list(
    range(kernels.N_PATIENT_PARAMS)
)


def effort_shape(v_int: np.ndarray) -> np.ndarray:
    """``tanh(v_int / 5 mm/s)``: how much of ``effort_n`` an intended speed draws."""
    return np.tanh(v_int * _FIFTH)


class PatientModel:
    """The patients of ``n_sessions`` sessions, vectorised over all their fingers.

    ``params`` is one PatientParams per session; arrays are flat, shape
    (n_sessions * 5,), session-major.
    """

    def __init__(self, params: list[PatientParams], rng: np.random.Generator) -> None:
        self.params = params
        self.n = len(params) * N_FINGERS

        def stack(name: str) -> np.ndarray:
            return np.concatenate([p.array(name) for p in params])

        # The parameters the physics kernel reads, as rows of one block: the named
        # arrays are views of it (changing one in place changes the physics).
        block = np.empty((kernels.N_PATIENT_PARAMS, self.n))
        for row, name in _KERNEL_ROWS:
            block[row] = stack(name)
        self.kernel_params = block
        self.strength = block[kernels.P_STRENGTH]
        self.effort = block[kernels.P_EFFORT]
        self.gain = block[kernels.P_GAIN]
        self.damping = block[kernels.P_DAMPING]
        self.rom_lo = block[kernels.P_ROM_LO]
        self.rom_hi = block[kernels.P_ROM_HI]
        self.k_passive = block[kernels.P_PASSIVE]
        self.rest = block[kernels.P_REST]
        self.spasticity = block[kernels.P_SPASTICITY]
        self.spastic_threshold = block[kernels.P_SPASTIC_THRESHOLD]
        self.fatigue_rate = block[kernels.P_FATIGUE_RATE]
        self.recovery = block[kernels.P_RECOVERY]
        self.delay = stack("reaction_delay_s")
        self.tremor_amp = block[kernels.P_TREMOR_AMPLITUDE]
        self.tremor_freq = stack("tremor_frequency_hz")
        self.fatigue = stack("initial_fatigue").copy()
        self.tremor_phase = block[kernels.P_TREMOR_PHASE]
        self.tremor_phase[...] = rng.uniform(0.0, 2 * np.pi, self.n)
        self.tremor_omega = block[kernels.P_TREMOR_OMEGA]
        self.tremor_omega[...] = 2 * np.pi * self.tremor_freq
        self.any_spastic = bool(np.any(self.spasticity > 0))
        self.any_tremor = bool(np.any(self.tremor_amp > 0))
        self.any_fatigue = bool(np.any(self.fatigue_rate > 0) or np.any(self.fatigue > 0))
        self._delays_of: np.ndarray | None = None  # the delays _delays was made for
        self._delays = self._delay_of = self.delay

    @property
    def kernel_flags(self) -> int:
        """Which optional terms the physics kernel adds (``emulator.kernels.F_*``)."""
        return (
            (kernels.F_SPASTIC if self.any_spastic else 0)
            | (kernels.F_TREMOR if self.any_tremor else 0)
            | (kernels.F_FATIGUE if self.any_fatigue else 0)
        )

    def intentions(
        self, intention: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], t: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """What each finger intends at the times ``t`` (a column (k, 1)) of an
        elementwise exercise ``intention`` shows, seen ``reaction_delay_s`` late:
        position, velocity and ``tanh(v_int / 5 mm/s)``, each (k, m) for the ``m``
        distinct delays, and each finger's column of them (n,).

        Each is computed once per distinct delay (fingers often share one): the same
        values as ``intention(t - delay)`` finger by finger.
        """
        seen = self._delays_of
        if seen is None or seen.shape != self.delay.shape or _count(seen != self.delay):
            # (Re)group the fingers by delay (the delays may have been changed in place).
            self._delays, at = np.unique(self.delay, return_inverse=True)
            self._delay_of = at.reshape(-1)
            self._delays_of = self.delay.copy()
        times = t - self._delays
        x_u, v_u = intention(times.reshape(-1))
        x_u, v_u = x_u.reshape(times.shape), v_u.reshape(times.shape)
        return x_u, v_u, effort_shape(v_u), self._delay_of

    @property
    def strength_cap(self) -> np.ndarray:
        """The force each finger can produce now, N."""
        return self.strength * (1.0 - self.fatigue)
