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

A patient who slacks (``slacking_per_n`` > 0) drops a share of the voluntary force (the
sum inside the clip above) as the robot helps along the intended movement:

    voluntary *= 1 - slack
    d slack/dt = (slacking_per_n * max(0, motor * sign(v_int)) - slack) / slacking_s
             (0 <= slack <= 0.9)

Parameter files are TOML (see ``presets/*.toml`` and the README): a ``[patient]``
table of parameters, each a number (all fingers) or a list of five (thumb .. little).
Every value lies within its physiological range (``RANGES``), checked for every
patient (presets, files, and patients made in code), and the name is short text.
"""

from __future__ import annotations

import functools
import math
import numbers
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path

import numpy as np

from amadeo_console.core.fastnp import count_nonzero as _count
from amadeo_console.emulator import kernels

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
class Range:
    """The values a patient parameter may take, both ends included."""

    unit: str
    low: float
    high: float
    why: str

    def text(self) -> str:
        """``0-100 mm``."""
        return f"{self.low:g}-{self.high:g}{' ' + self.unit if self.unit else ''}"


RANGES: dict[str, Range] = {
    "strength_n": Range("N", 0.0, 100.0, "0 is paralysis; a healthy fingertip presses 30-70 N"),
    "effort_n": Range(
        "N", 0.0, 20.0, "a movement's opening push, about the slides' 2 N friction; 10x that"
    ),
    "gain_n_per_mm": Range(
        "N/mm", 0.0, 10.0, "10 N for 1 mm off the intention is stiffer than any voluntary hold"
    ),
    "damping_n_s_per_mm": Range(
        "N s/mm", 0.0, 0.5, "0.5 resists the slides' top speed, 100 mm/s, with 50 N"
    ),
    "reaction_delay_s": Range(
        "s", 0.0, 2.0, "simple reaction times: 0.2 s healthy, up to about 1 s after a stroke"
    ),
    "active_rom_min_mm": Range("mm", 0.0, 100.0, "the slide's travel"),
    "active_rom_max_mm": Range("mm", 0.0, 100.0, "the slide's travel"),
    "passive_stiffness_n_per_mm": Range(
        "N/mm", 0.0, 1.0, "relaxed fingers resist 0.01-0.1 N/mm; 1 N/mm is 20 N over 20 mm"
    ),
    "rest_position_mm": Range("mm", 0.0, 100.0, "the relaxed finger rests on the slide's travel"),
    "spasticity_n_s_per_mm": Range(
        "N s/mm", 0.0, 0.5, "0.5 resists a 40 mm/s stretch with 20 N, the force limit"
    ),
    "spastic_threshold_mm_s": Range(
        "mm/s", 0.0, 200.0, "up to twice the slides' top speed, 100 mm/s (never acting)"
    ),
    "tremor_amplitude_n": Range(
        "N", 0.0, 10.0, "pathological tremor moves a fingertip's force by a few N at most"
    ),
    "tremor_frequency_hz": Range(
        "Hz", 1.0, 20.0, "hand tremors are 3-12 Hz; 20 Hz is below a 20 ms period's Nyquist"
    ),
    "fatigue_per_j": Range("1/J", 0.0, 10.0, "at 10 a finger is spent after 0.1 J of work"),
    "recovery_s": Range("s", 1.0, 3600.0, "from fatigue: seconds to an hour"),
    "initial_fatigue": Range(
        "", 0.0, kernels.FATIGUE_MAX, "the share of strength gone; the model tires no further"
    ),
    "slacking_per_n": Range(
        "1/N", 0.0, 1.0, "at 1 a patient helped with 1 N drops all they may (90 %)"
    ),
    "slacking_s": Range("s", 0.1, 600.0, "from a few periods to ten minutes"),
}
"""Each patient parameter's physiological range: unit, lowest, highest, and why."""

NAME_MAX_CHARS = 64
"""A patient's name is text of 1 to this many characters, without control characters."""


def _finger(i: int) -> str:
    """``the thumb``, ``the index finger``."""
    return "the thumb" if i == 0 else f"the {FINGERS[i]} finger"


def _offenders(values: Sequence[object], unit: str, bad: list[int]) -> str:
    """``500 mm for every finger``, ``150 N for the ring finger, 200 N for the little
    finger``, ``'strong' for every finger``."""

    def show(v: object) -> str:
        if isinstance(v, numbers.Real) and not isinstance(v, bool):
            return f"{float(v):g}{' ' + unit if unit else ''}"
        return repr(v)

    if len(bad) == N_FINGERS and len({show(v) for v in values}) == 1:
        return f"{show(values[0])} for every finger"
    return ", ".join(f"{show(values[i])} for {_finger(i)}" for i in bad)


def check_name(name: object) -> None:
    """A PatientFileError unless ``name`` is text of 1 to ``NAME_MAX_CHARS`` characters,
    without control characters (it titles tables and names recordings)."""
    if not isinstance(name, str):
        raise PatientFileError(
            f"name must be text (in quotes), not {name!r} ({type(name).__name__})"
        )
    if not name.strip():
        raise PatientFileError("name is empty")
    if len(name) > NAME_MAX_CHARS:
        raise PatientFileError(
            f"name is {len(name)} characters long, more than the {NAME_MAX_CHARS} allowed"
        )
    if not name.isprintable():
        raise PatientFileError(f"name {name!r} holds a control character (a line break, a tab)")


def check_parameter(key: str, values: object) -> tuple[float, ...]:
    """Five finite numbers within ``RANGES[key]``, as floats; a PatientFileError that
    names the parameter, the values, the fingers and the range otherwise."""
    if not isinstance(values, Sequence | np.ndarray) or isinstance(values, str):
        raise PatientFileError(f"{key}: expected {N_FINGERS} numbers, not {values!r}")
    if len(values) != N_FINGERS:
        raise PatientFileError(f"{key}: needs {N_FINGERS} values, got {len(values)}")
    rng = RANGES[key]
    bad = [
        i for i, v in enumerate(values) if isinstance(v, bool) or not isinstance(v, numbers.Real)
    ]
    if bad:
        raise PatientFileError(f"{key} is {_offenders(values, rng.unit, bad)}: not a number")
    floats = tuple(float(v) for v in values)
    bad = [i for i, v in enumerate(floats) if not math.isfinite(v)]
    if bad:
        raise PatientFileError(f"{key} is {_offenders(floats, rng.unit, bad)}: not a finite number")
    bad = [i for i, v in enumerate(floats) if not rng.low <= v <= rng.high]
    if bad:
        raise PatientFileError(
            f"{key} is {_offenders(floats, rng.unit, bad)}: outside {rng.text()} ({rng.why})"
        )
    return floats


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
    slacking_per_n: tuple[float, ...]
    """Share of the voluntary force the patient drops per N of the robot's help along
    the intended movement (Wolbrecht et al. 2008's slacking), 1/N."""
    slacking_s: tuple[float, ...]
    """Time constant in which the slacking follows the robot's help, s."""

    def __post_init__(self) -> None:
        check_name(self.name)
        for key in RANGES:
            # Stored as five floats once checked (a file's integers become floats).
            object.__setattr__(self, key, check_parameter(key, getattr(self, key)))
        lo, hi = self.active_rom_min_mm, self.active_rom_max_mm
        bad = [i for i in range(N_FINGERS) if lo[i] > hi[i]]
        if bad:
            pairs = [f"{lo[i]:g} > {hi[i]:g} mm" for i in range(N_FINGERS)]
            if len(bad) == N_FINGERS and len(set(pairs)) == 1:
                where = f"every finger ({pairs[0]})"
            else:
                where = ", ".join(f"{_finger(i)} ({pairs[i]})" for i in bad)
            raise PatientFileError(
                f"active range: active_rom_min_mm is above active_rom_max_mm for {where}"
            )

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
OPTIONAL = {"slacking_per_n": 0.0, "slacking_s": 10.0}
"""Parameters a file without ``base`` may leave out (added after the others: older files
lack them), and their values then: no slacking."""
assert set(PARAMETER_NAMES) == set(RANGES)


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
    values: dict[str, object] = {"name": table.get("name", name)}
    for key in PARAMETER_NAMES:
        if key in table:
            raw = table[key]
            # One value for every finger, or a list of five (PatientParams checks them).
            values[key] = tuple(raw) if isinstance(raw, list) else (raw,) * N_FINGERS
        elif base is not None:
            values[key] = getattr(base, key)
        elif key in OPTIONAL:
            values[key] = (OPTIONAL[key],) * N_FINGERS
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
    text = resources.files("amadeo_console.emulator.presets").joinpath(f"{name}.toml").read_text()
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
    (kernels.P_SLACK_RATE, "slacking_per_n"),
    (kernels.P_SLACK_TIME, "slacking_s"),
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
        self.slacking_rate = block[kernels.P_SLACK_RATE]
        self.slack = np.zeros(self.n)
        """Per finger, the share of the voluntary force dropped now (0-``SLACK_MAX``)."""
        self.tremor_phase = block[kernels.P_TREMOR_PHASE]
        self.tremor_phase[...] = rng.uniform(0.0, 2 * np.pi, self.n)
        self.tremor_omega = block[kernels.P_TREMOR_OMEGA]
        self.tremor_omega[...] = 2 * np.pi * self.tremor_freq
        self.any_spastic = bool(np.any(self.spasticity > 0))
        self.any_tremor = bool(np.any(self.tremor_amp > 0))
        self.any_fatigue = bool(np.any(self.fatigue_rate > 0) or np.any(self.fatigue > 0))
        self.any_slacking = bool(np.any(self.slacking_rate > 0))
        self._delays_of: np.ndarray | None = None  # the delays _delays was made for
        self._delays = self._delay_of = self.delay

    @property
    def kernel_flags(self) -> int:
        """Which optional terms the physics kernel adds (``emulator.kernels.F_*``)."""
        return (
            (kernels.F_SPASTIC if self.any_spastic else 0)
            | (kernels.F_TREMOR if self.any_tremor else 0)
            | (kernels.F_FATIGUE if self.any_fatigue else 0)
            | (kernels.F_SLACK if self.any_slacking else 0)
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
