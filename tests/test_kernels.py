"""The compiled kernels against plain-numpy references of the formulas they replaced.

Each ``Ref*`` class below is the specification: the numpy code of the commit before the
kernels (2d95fbf: ``core/safety.py``, ``core/rlnn.py``, ``emulator/slide.py``,
``emulator/patient.py``, ``emulator/robot.py``, ``core/pid.py``, ``core/aan.py``,
``core/controllers.py``), written out compactly. The tests drive the public classes
(``SafetyStage``, ``RLNN``, ``Emulator``, ``Controller``) and the reference side by
side on seeded random inputs and compare every period: bit for bit where the kernel
does the same IEEE operations, within a tolerance for the RLNN (its sums run in
another order and its sigmoid is ``(1 - e^-|q|) / (1 + e^-|q|)`` with the sign).
Each test also checks that the branches it is meant to exercise were taken.

Two places differ from 2d95fbf on purpose: the controller's slide model uses the C
library's tanh (``libm_tanh``: the kernel's; ``np.tanh`` differs by a few ulp), and
``RefRLNN.restore`` also clears the stored critic gradient (the old code's leaked into
the cleared trace and re-poisoned a critic restored after a NaN).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest

from amadeo_console.core import kernels
from amadeo_console.core.aan import AANConfig
from amadeo_console.core.blocks import EMKEN_BINS, WOLBRECHT_BASES
from amadeo_console.core.controllers import Controller, ControllerConfig, ControllerKind
from amadeo_console.core.exercise import ExerciseConfig
from amadeo_console.core.pid import PIDConfig
from amadeo_console.core.protocol import Flag, Mode
from amadeo_console.core.rlnn import N_INPUTS, RLNN, RLNNConfig
from amadeo_console.core.safety import SafetyConfig, SafetyCounts, SafetyStage
from amadeo_console.emulator.patient import PARAMETER_NAMES, PatientParams, from_mapping, preset
from amadeo_console.emulator.robot import Emulator
from amadeo_console.emulator.slide import SlideParams

F = 5  # fingers per session
IDLE, PASSIVE, ACTIVE = int(Mode.IDLE), int(Mode.PASSIVE), int(Mode.ACTIVE)
STOP, RESET = int(Flag.STOP), int(Flag.RESET)


def assert_same(actual: object, expected: object, what: str) -> None:
    """Bit for bit (NaN equal to NaN), same dtype and shape."""
    a, e = np.asarray(actual), np.asarray(expected)
    assert a.dtype == e.dtype, f"{what}: dtype {a.dtype} != {e.dtype}"
    assert a.shape == e.shape, f"{what}: shape {a.shape} != {e.shape}"
    same = (a == e) | (np.isnan(a) & np.isnan(e)) if a.dtype.kind == "f" else a == e
    if not np.all(same):
        bad = np.flatnonzero(~same)
        i = bad[0]
        raise AssertionError(
            f"{what}: {bad.size} of {a.size} differ, first at {i}: "
            f"{a.reshape(-1)[i]!r} != {e.reshape(-1)[i]!r}"
        )


# -- 1. Safety stage ------------------------------------------------------------------


class RefSafety:
    """``SafetyStage.apply`` of 2d95fbf."""

    def __init__(self, cfg: SafetyConfig, n_sessions: int, period_s: float) -> None:
        self.cfg, self.period_s = cfg, period_s
        self.last_position = np.full(n_sessions * F, np.nan)
        self.last_offset = np.zeros(n_sessions * F)
        self.stop_latched = np.zeros(n_sessions, dtype=bool)
        self.counts = {f.name: 0 for f in fields(SafetyCounts)}

    def protective_stop(self, sessions: np.ndarray | None = None) -> None:
        self.stop_latched = self.stop_latched | (True if sessions is None else sessions)

    def reset(self, sessions: np.ndarray | None = None) -> None:
        self.stop_latched = self.stop_latched & (False if sessions is None else ~sessions)

    def apply(
        self,
        mode: np.ndarray,
        setpoint: np.ndarray,
        speed: np.ndarray,
        position: np.ndarray,
        force: np.ndarray,
        hold: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        cfg, c = self.cfg, self.counts
        k = cfg.servo_stiffness_n_per_mm
        pos_ok = np.isfinite(position)
        self.last_position = np.where(pos_ok, position, self.last_position)
        anchor = np.where(np.isfinite(self.last_position), self.last_position, 50.0)
        bad = ~(pos_ok & np.isfinite(setpoint) & np.isfinite(speed) & np.isfinite(force))
        c["nan_holds"] += int(bad.sum())
        offset = np.where(bad, 0.0, setpoint - anchor)
        speed = np.where(bad, 0.0, speed)
        # Force limit.
        limit = cfg.max_force_n / k
        clamped = np.clip(offset, -limit, limit)
        c["force_clamps"] += int(np.count_nonzero(clamped != offset))
        # Yield to a finger pushing beyond the limit.
        force = np.where(np.isfinite(force), force, 0.0)
        over_pos, over_neg = force > cfg.max_force_n, force < -cfg.max_force_n
        give = cfg.yield_force_n / k
        offset = np.where(over_pos, np.maximum(clamped, give), clamped)
        offset = np.where(over_neg, np.minimum(offset, -give), offset)
        c["yields"] += int(np.count_nonzero(over_pos | over_neg))
        # Slew limit.
        step = cfg.max_force_slew_n_per_s * self.period_s / k
        slewed = np.clip(offset, self.last_offset - step, self.last_offset + step)
        c["slew_limits"] += int(np.count_nonzero(slewed != offset))
        # Range.
        target = anchor + slewed
        ranged = np.clip(target, cfg.position_min_mm, cfg.position_max_mm)
        speed_r = np.clip(speed, 0.0, cfg.max_velocity_cm_s)
        c["range_clamps"] += int(np.count_nonzero((ranged != target) | (speed_r != speed)))
        # Protective stop and hold.
        idle = self.stop_latched if hold is None else self.stop_latched | hold
        idle_f = np.repeat(idle, F)
        ranged = np.where(idle_f, np.clip(anchor, cfg.position_min_mm, cfg.position_max_mm), ranged)
        speed_r = np.where(idle_f, 0.0, speed_r)
        mode_out = np.clip(np.where(idle, IDLE, np.asarray(mode, dtype=np.int64)), IDLE, ACTIVE)
        flags = np.where(self.stop_latched, STOP, 0)
        c["stopped_commands"] += int(self.stop_latched.sum())
        self.last_offset = np.where(np.repeat(mode_out, F) == IDLE, 0.0, ranged - anchor)
        return mode_out, flags, ranged, speed_r


def _with_bad_values(rng: np.random.Generator, a: np.ndarray, p: float) -> np.ndarray:
    """``a`` with a fraction ``p`` of its values replaced by NaN, inf or -inf."""
    a = a.copy()
    hit = rng.random(a.size) < p
    a[hit] = rng.choice([np.nan, np.inf, -np.inf], int(hit.sum()))
    return a


SAFETY_CASES = [
    (SafetyConfig(), 1, 0.010, 1),
    (SafetyConfig(), 3, 0.010, 2),
    (
        SafetyConfig(
            max_force_n=15.0,
            max_velocity_cm_s=8.0,
            position_min_mm=5.0,
            position_max_mm=95.0,
            servo_stiffness_n_per_mm=1.5,
            max_force_slew_n_per_s=600.0,
            yield_force_n=3.0,
        ),
        2,
        0.004,
        3,
    ),
]


@pytest.mark.parametrize(("cfg", "n_sessions", "period_s", "seed"), SAFETY_CASES)
def test_safety_stage_bitwise(
    cfg: SafetyConfig, n_sessions: int, period_s: float, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    stage = SafetyStage(cfg, n_sessions, period_s)
    ref = RefSafety(cfg, n_sessions, period_s)
    n = n_sessions * F
    position = rng.uniform(0.0, 100.0, n)
    for call in range(3000):
        r = rng.random()
        if r < 0.01:  # protective stop / reset, of all sessions or some
            some = None if rng.random() < 0.5 else rng.random(n_sessions) < 0.5
            for s in (stage, ref):
                (s.protective_stop if r < 0.005 else s.reset)(some)
        position = np.clip(position + rng.normal(0.0, 3.0, n), -10.0, 110.0)
        setpoint = position + rng.normal(0.0, rng.choice([1.0, 6.0, 20.0]), n)
        mode = rng.integers(-1, 4, n_sessions).astype(np.int64)
        hold = None if rng.random() < 0.6 else rng.random(n_sessions) < 0.3
        args = (
            mode,
            _with_bad_values(rng, setpoint, 0.03),
            _with_bad_values(rng, rng.uniform(-2.0, 12.0, n), 0.03),
            _with_bad_values(rng, position, 0.03),
            _with_bad_values(rng, rng.normal(0.0, 15.0, n), 0.03),
            hold,
        )
        got = stage.apply(*args)
        want = ref.apply(*args)
        for name, a, e in zip(("mode", "flags", "setpoint", "speed"), got, want, strict=True):
            assert_same(a, e, f"call {call}: {name}")
        assert_same(stage.last_position, ref.last_position, f"call {call}: last_position")
        assert_same(stage.last_offset, ref.last_offset, f"call {call}: last_offset")
        assert stage.counts == SafetyCounts(**ref.counts), f"call {call}"
    # Every rule acted.
    assert all(v > 0 for v in ref.counts.values()), ref.counts
    assert isinstance(stage.counts, SafetyCounts)


# -- 2. Emulator physics ----------------------------------------------------------------


class RefEmulator:
    """``Emulator`` of 2d95fbf: servo reference, backward-Euler slide with stiction and
    end stops, patient force (tremor, spasticity, fatigue), latches, sensors."""

    def __init__(
        self,
        patients: list[PatientParams],
        intention: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
        *,
        seed: int,
        period_s: float,
        slide: SlideParams,
        x0: np.ndarray,
    ) -> None:
        self.sp = sp = slide
        self.n_sessions, self.n = len(patients), len(patients) * F
        self.h = period_s / sp.substeps
        self.rng = np.random.default_rng(seed)
        self.p = {k: np.concatenate([pp.array(k) for pp in patients]) for k in PARAMETER_NAMES}
        self.fatigue = self.p["initial_fatigue"].copy()
        self.any_fatigue = bool(np.any(self.p["fatigue_per_j"] > 0) or np.any(self.fatigue > 0))
        self.slack = np.zeros(self.n)
        self.any_slacking = bool(np.any(self.p["slacking_per_n"] > 0))
        self.phase = self.rng.uniform(0.0, 2 * np.pi, self.n)
        self.omega = 2 * np.pi * self.p["tremor_frequency_hz"]
        self.intention = intention
        self.t = self.t0 = 0.0
        self.x, self.v = x0.copy(), np.zeros(self.n)
        self.ref, self.ref_rate, self.motor = x0.copy(), np.zeros(self.n), np.zeros(self.n)
        self.mode = np.zeros(self.n_sessions, dtype=np.int64)
        self.setpoint, self.speed = x0.copy(), np.zeros(self.n)
        self.safe = np.zeros(self.n_sessions, dtype=bool)
        self.stopped = np.zeros(self.n_sessions, dtype=bool)
        self.pending = None
        self.seen = dict.fromkeys(("saturated", "stuck", "end_stop", "outside", "spastic"), 0)
        self.finger, self.active, self.resist = self.patient(self.x, self.v)

    def patient(self, x: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, ...]:
        """``PatientModel.force_with`` at ``self.t``: (total, active, resist)."""
        p = self.p
        x_int, v_int = self.intention(self.t - self.t0 - p["reaction_delay_s"])
        cap = p["strength_n"] * (1.0 - self.fatigue)
        drive = p["effort_n"] * np.tanh(v_int * 0.2) + p["gain_n_per_mm"] * (x_int - x)
        voluntary = drive + p["damping_n_s_per_mm"] * (v_int - v)
        if self.any_slacking:  # the share the patient drops as the robot helps
            voluntary = voluntary * (1.0 - self.slack)
        self.v_int = v_int
        active = np.minimum(np.maximum(voluntary, -cap), cap)
        # Outside the active range the force fades out over 5 mm (factor 1 inside).
        beyond = np.maximum(p["active_rom_min_mm"] - x, x - p["active_rom_max_mm"])
        active = active * np.maximum(0.0, 1.0 - np.maximum(beyond, 0.0) * 0.2)
        resist = -p["passive_stiffness_n_per_mm"] * (x - p["rest_position_mm"])
        spastic = p["spasticity_n_s_per_mm"] * np.maximum(0.0, -v - p["spastic_threshold_mm_s"])
        resist = resist - spastic
        tremor = p["tremor_amplitude_n"] * np.sin(self.omega * self.t + self.phase)
        self.seen["outside"] += int(np.count_nonzero(beyond > 0))
        self.seen["spastic"] += int(np.count_nonzero(spastic > 0))
        return active + resist + tremor, active, resist

    def receive(
        self, mode: np.ndarray, flags: np.ndarray, setpoint: np.ndarray, speed_cm_s: np.ndarray
    ) -> None:
        reset = (flags & RESET) != 0
        self.safe &= ~reset
        self.stopped &= ~reset
        self.stopped |= (flags & STOP) != 0
        self.pending = (mode.copy(), np.array(setpoint, dtype=float), speed_cm_s * 10.0)

    def advance(self) -> None:
        self.integrate()
        if self.pending is not None:  # apply_pending
            mode, self.setpoint, self.speed = self.pending
            newly_on = (mode != IDLE) & (self.mode == IDLE)
            self.ref = np.where(np.repeat(newly_on, F), self.x, self.ref)
            self.mode, self.pending = mode, None

    def integrate(self) -> None:
        sp, h, n = self.sp, self.h, self.n
        m_h = sp.moving_mass_kg * 1e-3 / h
        gain_on = sp.servo_stiffness_n_per_mm * h + sp.servo_damping_n_s_per_mm
        denom_free = m_h + sp.viscous_damping_n_s_per_mm
        powered = np.repeat((self.mode != IDLE) & ~self.safe & ~self.stopped, F)
        on = powered.astype(float)
        reach = self.speed * h
        motor_sum = np.zeros(n)
        for _ in range(sp.substeps):
            # The servo reference: toward the setpoint at most the speed; unpowered, x.
            if powered.any():
                step = np.minimum(np.maximum(self.setpoint - self.ref, -reach), reach)
                self.ref = np.where(powered, self.ref + step, self.x)
                self.ref_rate = step * (1.0 / h) * on
            else:
                self.ref, self.ref_rate = self.x, np.zeros(n)
            force, active, _ = self.patient(self.x, self.v)
            # Backward Euler on the servo spring-damper and the guide's damping.
            x, v = self.x, self.v
            servo = sp.servo_stiffness_n_per_mm * (self.ref - x) + (
                sp.servo_damping_n_s_per_mm * self.ref_rate
            )
            momentum = m_h * v + force
            drive, gain = on * servo, on * gain_on
            motor_est = drive - gain * ((momentum + drive) / (denom_free + gain))
            saturated = np.abs(motor_est) > sp.motor_force_max_n
            applied = np.where(saturated, np.sign(motor_est) * sp.motor_force_max_n, drive)
            gain = np.where(saturated, 0.0, gain)
            denom = denom_free + gain
            # Friction with stiction: it stops a slide, never pushes it back.
            v_nofric = (momentum + applied) / denom
            at_rest = np.abs(v) < sp.stick_velocity_mm_s
            net = applied + force
            direction = np.sign(np.where(at_rest, net, v))
            v_new = v_nofric - direction * (sp.coulomb_friction_n / denom)
            hold = (v_new * v_nofric <= 0.0) | (at_rest & (np.abs(net) <= sp.static_friction_n))
            v_new = np.where(hold, 0.0, v_new)
            x_new = x + h * v_new
            # End stops.
            low, high = x_new < 0.0, x_new > 100.0
            v_new = np.where((low & (v_new < 0)) | (high & (v_new > 0)), 0.0, v_new)
            x_new = np.clip(x_new, 0.0, 100.0)
            motor_sum += applied - gain * v_new
            if self.any_fatigue:  # PatientModel.tire
                power_w = np.maximum(0.0, active * v_new) * 1e-3
                rate = self.p["fatigue_per_j"] * power_w - self.fatigue / self.p["recovery_s"]
                self.fatigue = np.clip(self.fatigue + h * rate, 0.0, 0.95)
            if self.any_slacking:  # toward slacking_per_n times the help along the intention
                help_n = np.maximum(0.0, (applied - gain * v_new) * np.sign(self.v_int))
                rate = (self.p["slacking_per_n"] * help_n - self.slack) / self.p["slacking_s"]
                self.slack = np.clip(self.slack + h * rate, 0.0, 0.9)
            self.x, self.v = x_new, v_new
            self.t += h
            self.seen["saturated"] += int(np.count_nonzero(saturated))
            self.seen["stuck"] += int(np.count_nonzero(hold & powered))
            self.seen["end_stop"] += int(np.count_nonzero(low | high))
        self.motor = motor_sum / sp.substeps
        self.finger, self.active, self.resist = self.patient(self.x, self.v)

    def measured(self) -> tuple[np.ndarray, np.ndarray]:
        sp = self.sp
        pos = np.rint(self.x / sp.position_resolution_mm) * sp.position_resolution_mm
        noisy = self.finger + self.rng.normal(0.0, sp.force_noise_n, self.n)
        force = np.rint(noisy / sp.force_resolution_n) * sp.force_resolution_n
        return pos, np.clip(force, -40.0, 40.0)


class Waves:
    """An elementwise intention (each time maps to its target on its own)."""

    elementwise = True

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.maximum(np.asarray(t, dtype=float), 0.0)
        return 50.0 - 45.0 * np.cos(1.7 * t), 76.5 * np.sin(1.7 * t)


def sweep(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An intention without ``elementwise``: the emulator asks for it time by time."""
    t = np.asarray(t, dtype=float)
    return 40.0 + 30.0 * np.sin(2.3 * t + 0.3), 69.0 * np.cos(2.3 * t + 0.3)


def _tired(name: str, delays: list[float]) -> PatientParams:
    return from_mapping(
        name,
        {
            "fatigue_per_j": 3.0,
            "initial_fatigue": 0.2,
            "recovery_s": 20.0,
            "reaction_delay_s": delays,
        },
        base=preset(name),
    )


def _slacking(name: str) -> PatientParams:
    return from_mapping(
        name, {"slacking_per_n": [0.3, 0.6, 1.0, 0.0, 0.2], "slacking_s": 0.5}, base=preset(name)
    )


EMULATOR_CASES = {
    "moderate": ([preset("moderate")], sweep, 0.010, SlideParams()),
    "spastic-2": (
        [preset("spastic"), _tired("moderate", [0.1, 0.12, 0.12, 0.2, 0.05])],
        Waves(),
        0.020,
        SlideParams(substeps=3, motor_force_max_n=12.0),
    ),
    # 9+ sessions (over 40 fingers): the grouped-intention path.
    "batch-10": (
        [preset(p) for p in ("moderate", "spastic", "healthy", "severe", "mild", "flaccid")]
        + [_tired("spastic", [0.1, 0.3, 0.1, 0.3, 0.0]), _tired("mild", [0.08] * 5)]
        + [_slacking("spastic"), _slacking("severe")],
        Waves(),
        0.010,
        SlideParams(motor_force_max_n=20.0),
    ),
    # Over 200 fingers: the kernels' threaded (prange) path.
    "batch-48": (
        [preset(p) for p in ("moderate", "spastic", "healthy", "severe", "mild", "flaccid")] * 7
        + [_tired("spastic", [0.1, 0.3, 0.1, 0.3, 0.0]) for _ in range(6)],
        Waves(),
        0.010,
        SlideParams(motor_force_max_n=20.0),
    ),
}


@pytest.mark.parametrize("case", sorted(EMULATOR_CASES))
def test_emulator_physics_bitwise(case: str) -> None:
    patients, intention, period_s, slide = EMULATOR_CASES[case]
    seed = 1234 + len(case)
    rng = np.random.default_rng(seed + 1)
    n_sessions = len(patients)
    n = n_sessions * F
    x0 = rng.uniform(5.0, 95.0, n)
    em = Emulator(
        patients, intention, seed=seed, period_s=period_s, slide=slide, initial_position_mm=x0
    )
    ref = RefEmulator(patients, intention, seed=seed, period_s=period_s, slide=slide, x0=x0)
    mode = np.full(n_sessions, ACTIVE, dtype=np.int64)
    setpoint = x0.copy()
    speed = np.full(n, 5.0)
    for period in range(400):
        # Now and then a session gets a new command: mode, setpoints (some beyond the
        # travel), speeds; rarely a STOP, a RESET or the watchdog.
        change = rng.random(n_sessions) < 0.03
        mode[change] = rng.choice([IDLE, PASSIVE, ACTIVE, ACTIVE], int(change.sum()))
        fingers = np.repeat(change, F)
        k = int(fingers.sum())
        setpoint[fingers] = np.where(
            rng.random(k) < 0.4, rng.choice([-10.0, 110.0], k), rng.uniform(0.0, 100.0, k)
        )
        speed[fingers] = rng.uniform(0.0, 10.0, k)
        flags = np.where(rng.random(n_sessions) < 0.01, STOP, 0)
        flags |= np.where(rng.random(n_sessions) < 0.05, RESET, 0)
        em.receive(mode, flags, setpoint, speed)
        ref.receive(mode, flags, setpoint, speed)
        if rng.random() < 0.01:
            trip = rng.random(n_sessions) < 0.5
            em.trip_watchdog(trip)
            ref.safe |= trip
        if period == 150:
            em.begin_exercise()
            ref.t0 = ref.t
        em.advance()
        ref.advance()
        truth = em.truth()
        at = f"{case}, period {period}"
        assert em.t == ref.t, at
        assert_same(truth.position_mm, ref.x, f"{at}: x")
        assert_same(truth.velocity_mm_s, ref.v, f"{at}: v")
        assert_same(em.ref, ref.ref, f"{at}: servo reference")
        assert_same(em.ref_rate, ref.ref_rate, f"{at}: servo reference rate")
        assert_same(truth.motor_force_n, ref.motor, f"{at}: motor force")
        assert_same(em.patient.fatigue, ref.fatigue, f"{at}: fatigue")
        assert_same(em.patient.slack, ref.slack, f"{at}: slack")
        assert_same(truth.finger_force_n, ref.finger, f"{at}: finger force")
        assert_same(truth.active_force_n, ref.active, f"{at}: active force")
        assert_same(truth.resistive_force_n, ref.resist, f"{at}: resistive force")
        for name, a, e in zip(("position", "force"), em.measured(), ref.measured(), strict=True):
            assert_same(a, e, f"{at}: measured {name}")
    # The run went through every regime of the model (the default motor, 40 N, cannot
    # saturate against a 2 N/mm servo within the travel).
    regimes = {k for k, v in ref.seen.items() if v > 0}
    assert regimes >= set(ref.seen) - ({"saturated"} if slide.motor_force_max_n >= 40 else set())
    if ref.any_fatigue:
        assert np.ptp(ref.fatigue) > 0.01
    if ref.any_slacking:
        assert ref.slack.max() > 0.05


# -- 3. RLNN ----------------------------------------------------------------------------


def _tanh_sigmoid(q: np.ndarray) -> np.ndarray:
    return np.tanh(0.5 * q)


class RefRLNN:
    """``RLNN.step`` (``_actor``, ``_critic``), ``restore`` and the snapshot of 2d95fbf:
    the ADHDP actor-critic with sigmoid ``tanh(q / 2)``. The critic's trace ``tc`` is
    the old one (last period's gradient ``gc`` added at a critic turn), and ``restore``
    also clears ``gc`` (see there)."""

    def __init__(self, cfg: RLNNConfig, n: int, period_s: float, rng: np.random.Generator) -> None:
        h, i, r = cfg.hidden_units, N_INPUTS, cfg.init_range
        self.cfg = cfg
        self.wa1 = rng.uniform(-r, r, (n, h, i + 1))
        self.wa2 = rng.uniform(-r, r, (n, h + 1))
        self.wc1 = rng.uniform(-r, r, (n, h, i + 2))
        self.wc2 = rng.uniform(-r, r, (n, h + 1))
        self.ta1, self.ta2 = np.zeros_like(self.wa1), np.zeros_like(self.wa2)
        self.tc1, self.tc2 = np.zeros_like(self.wc1), np.zeros_like(self.wc2)
        self.gc1, self.gc2 = np.zeros_like(self.wc1), np.zeros_like(self.wc2)  # last period's
        self.u, self.j = np.zeros(n), np.zeros(n)
        self.have_prev = np.zeros(n, dtype=bool)
        self.error = np.full(n, np.nan)
        self.converged = np.zeros(n, dtype=bool)
        self.learning_rate = np.full(n, cfg.learning_rate)
        self.td_error = self.miss = self.critic_error = np.zeros(n)
        self.alpha = min(1.0, period_s / cfg.error_window_s)
        self.steps = 0
        self.good = self.weights()

    def weights(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k).copy() for k in ("wa1", "wa2", "wc1", "wc2")}

    def restore(self, mask: np.ndarray) -> None:
        for k, good in self.good.items():
            getattr(self, k)[mask] = good[mask]
        # Traces cleared, and (unlike 2d95fbf) last period's critic gradient too: the old
        # code added it to the cleared trace on the next period, so a NaN gradient of
        # the weights being replaced poisoned the restored critic at once (0 * NaN).
        for tr in (self.ta1, self.ta2, self.tc1, self.tc2, self.gc1, self.gc2):
            tr[mask] = 0.0
        self.have_prev[mask] = False
        self.u[mask] = 0.0
        self.j[mask] = 0.0

    def step(self, x: np.ndarray, outcome: np.ndarray) -> np.ndarray:
        cfg, n = self.cfg, len(x)
        one = np.ones((n, 1))
        # Actor: u = sigma(wa2 . [g, 1]), g = sigma(wa1 . [x, 1]), and grad u.
        xb = np.hstack([x, one])
        g = _tanh_sigmoid(np.einsum("nhi,ni->nh", self.wa1, xb))
        gb = np.hstack([g, one])
        u = _tanh_sigmoid(np.einsum("nh,nh->n", self.wa2, gb))
        du = 0.5 * (1.0 - u * u)
        ga2 = du[:, None] * gb
        ga1 = (du[:, None] * self.wa2[:, :-1] * 0.5 * (1.0 - g * g))[:, :, None] * xb[:, None, :]
        # Critic: J = wc2 . [p, 1], p = sigma(wc1 . [x, u, 1]), grad J and dJ/du.
        cb = np.hstack([x, u[:, None], one])
        p = _tanh_sigmoid(np.einsum("nhi,ni->nh", self.wc1, cb))
        pb = np.hstack([p, one])
        j = np.einsum("nh,nh->n", self.wc2, pb)
        dp = self.wc2[:, :-1] * 0.5 * (1.0 - p * p)
        gc1, gc2 = dp[:, :, None] * cb[:, None, :], pb
        dj_du = np.einsum("nh,nh->n", dp, self.wc1[:, :, N_INPUTS])
        # TD errors, running error, learning rate, stopping criterion with hysteresis.
        g_ = cfg.prediction_discount
        prev = self.have_prev
        delta = np.where(prev, (1.0 - g_) * outcome + g_ * u - self.u, 0.0)
        miss = np.where(prev, outcome - self.u, 0.0)
        cost = miss * miss
        error = np.where(prev & np.isnan(self.error), cost, self.error)
        self.error = np.where(prev, (1 - self.alpha) * error + self.alpha * cost, error)
        e = np.nan_to_num(self.error, nan=1.0)
        if cfg.adaptive_learning_rate:
            frac = e / (e + 10.0 * cfg.preset_error)
            lo, hi = cfg.learning_rate_min, cfg.learning_rate_max
            self.learning_rate = lo + (hi - lo) * frac
        self.converged = np.where(
            self.converged, e <= cfg.resume_factor * cfg.preset_error, e < cfg.preset_error
        )
        lr = np.where(cfg.learning & prev & ~self.converged, self.learning_rate, 0.0)
        if cfg.turn_steps:
            critic_turn = (self.steps // cfg.turn_steps) % 2 == 1
            actor_turn = not critic_turn
        else:
            critic_turn = actor_turn = True
        self.critic_error = np.where(prev, self.j - cost - cfg.discount * j, 0.0)
        if critic_turn:  # along the trace of last period's gradient
            lam_c = cfg.discount * cfg.trace_decay
            k = (lr * self.critic_error)[:, None]
            self.tc1 = self.tc1 * lam_c + self.gc1
            self.tc2 = self.tc2 * lam_c + self.gc2
            self.wc1 -= k[:, :, None] * self.tc1
            self.wc2 -= k * self.tc2
        if actor_turn:  # TD(lambda) on the prediction, minus the ADHDP critic term
            k = (lr * delta)[:, None]
            adhdp = (lr * cfg.critic_gain * j * dj_du)[:, None]
            self.wa1 += k[:, :, None] * self.ta1 - adhdp[:, :, None] * ga1
            self.wa2 += k * self.ta2 - adhdp * ga2
        self.ta1 = self.ta1 * cfg.trace_decay + ga1
        self.ta2 = self.ta2 * cfg.trace_decay + ga2
        self.gc1, self.gc2 = gc1, gc2
        self.u, self.j, self.td_error, self.miss = u, j, delta, miss
        self.have_prev = np.ones(n, dtype=bool)
        self.steps += 1
        if self.steps % cfg.snapshot_steps == 0:  # per finger (since the fused loop)
            weights = self.weights()
            ok = np.isfinite(self.u) & np.isfinite(self.j)
            for w in weights.values():
                ok &= np.isfinite(w.reshape(n, -1)).all(axis=1)
            for k, w in weights.items():
                self.good[k][ok] = w[ok]
        return u


RLNN_CONFIGS = {
    "default": RLNNConfig(),
    "adaptive": RLNNConfig(adaptive_learning_rate=True),
    "turns": RLNNConfig(turn_steps=3),
    "hidden-4": RLNNConfig(hidden_units=4, learning_rate=0.2),
    "converging": RLNNConfig(preset_error=0.05, resume_factor=1.5, residual=False),
}
RTOL, ATOL = 1e-9, 1e-13


def _close(actual: np.ndarray, expected: np.ndarray, what: str) -> None:
    np.testing.assert_allclose(actual, expected, rtol=RTOL, atol=ATOL, err_msg=what)


def _run_rlnn(name: str, restore_at: int | None) -> tuple[RLNN, RefRLNN, dict[str, int]]:
    """300 periods of 10 fingers, the RLNN and the reference side by side, compared
    every period; returns both and how often the reference's fingers converged and
    resumed learning."""
    cfg = RLNN_CONFIGS[name]
    n, period_s = 10, 0.01
    rl = RLNN(cfg, n, period_s, np.random.default_rng(7))
    ref = RefRLNN(cfg, n, period_s, np.random.default_rng(7))
    for k, w in ref.weights().items():
        assert_same(getattr(rl, k), w, f"initial {k}")
    rng = np.random.default_rng(8)
    amplitude = np.linspace(0.002, 0.5, n)  # some fingers' outcomes are easy to predict
    seen = {"converged": 0, "resumed": 0}
    for step in range(300):
        if step == restore_at:
            mask = rng.random(n) < 0.5
            rl.restore(mask)
            ref.restore(mask)
        x = rng.normal(0.0, 0.5, (n, N_INPUTS))
        # "converging": harder to predict for a while, so learning stops and resumes.
        boost = 2.0 if name == "converging" and 100 <= step < 200 else 1.0
        outcome = amplitude * boost * rng.normal(0.0, 1.0, n)
        was = ref.converged
        u = rl.step(x, outcome)
        ref.step(x, outcome)
        at = f"{name}, step {step}"
        _close(u, ref.u, f"{at}: u")
        for k in ("j", "td_error", "error"):
            _close(getattr(rl, k), getattr(ref, k), f"{at}: {k}")
        assert_same(rl.converged, ref.converged, f"{at}: converged")
        seen["converged"] += int(np.count_nonzero(ref.converged & ~was))
        seen["resumed"] += int(np.count_nonzero(was & ~ref.converged))
    for k in ("u", "j", "td_error", "miss", "critic_error", "error", "learning_rate"):
        _close(getattr(rl, k), getattr(ref, k), f"{name}: {k}")
    for k in ("wa1", "wa2", "wc1", "wc2"):
        _close(getattr(rl, k), getattr(ref, k), f"{name}: {k}")
    _close(rl.trace_a1, ref.ta1, f"{name}: trace_a1")
    _close(rl.trace_a2, ref.ta2, f"{name}: trace_a2")
    # (The critic's trace is not compared: the kernel keeps it one period ahead.)
    return rl, ref, seen


@pytest.mark.parametrize("name", sorted(RLNN_CONFIGS))
def test_rlnn_matches_numpy_reference(name: str) -> None:
    cfg = RLNN_CONFIGS[name]
    _, ref, seen = _run_rlnn(name, restore_at=None)
    # The networks learned (the comparison is not of weights that never moved).
    initial = RefRLNN(cfg, 10, 0.01, np.random.default_rng(7))
    assert np.abs(ref.wa1 - initial.wa1).max() > 1e-3
    assert np.abs(ref.wc1 - initial.wc1).max() > 1e-3
    if name == "converging":  # the stopping criterion and its hysteresis acted
        assert seen["converged"] > 0 and seen["resumed"] > 0, seen
    if name == "adaptive":
        assert np.ptp(ref.learning_rate) > 0


@pytest.mark.parametrize("name", ["default", "turns"])
def test_rlnn_restore_matches_numpy_reference(name: str) -> None:
    """``restore(mask)`` in the middle (after the snapshot at step 100): the restored
    fingers start again from the good weights with cleared traces (and no gradient of
    the period before: ``RefRLNN.restore``)."""
    rl, ref, _ = _run_rlnn(name, restore_at=150)
    assert not np.array_equal(
        rl.wa1, RefRLNN(RLNN_CONFIGS[name], 10, 0.01, np.random.default_rng(7)).wa1
    )


def test_rlnn_restore_after_nan_stays_finite() -> None:
    """A finger whose critic weights went NaN, restored, learns on from the good
    weights (it is not poisoned again by the NaN gradient of the bad period)."""
    cfg = RLNN_CONFIGS["default"]
    rl = RLNN(cfg, 5, 0.01, np.random.default_rng(31))
    ref = RefRLNN(cfg, 5, 0.01, np.random.default_rng(31))
    rng = np.random.default_rng(32)
    for step in range(120):
        if step == 110:
            rl.wc1[2, 0, 0] = ref.wc1[2, 0, 0] = np.nan
        x, o = rng.normal(0.0, 0.5, (5, N_INPUTS)), rng.normal(0.0, 0.3, 5)
        rl.step(x, o)
        ref.step(x, o)
        if step == 110:
            bad = ~rl.finite_fingers()
            assert bad.tolist() == [False, False, True, False, False]
            rl.restore(bad)
            ref.restore(bad)
        elif step > 110:
            assert rl.finite_fingers().all(), step
    for k in ("u", "j", "error", "wa1", "wa2", "wc1", "wc2"):
        _close(getattr(rl, k), getattr(ref, k), k)


@pytest.mark.parametrize("name", ["default", "adaptive", "turns"])
def test_rlnn_finger_alone_or_among_many(name: str) -> None:
    """A finger's numbers do not depend on the batch around it: bit for bit."""
    cfg = RLNN_CONFIGS[name]
    alone = RLNN(cfg, 5, 0.01, np.random.default_rng(11))
    many = RLNN(cfg, 500, 0.01, np.random.default_rng(12))
    many.set_weights(alone.weights())  # repeated over the batch
    blocks = [0, 37, 99]
    rows = np.concatenate([np.arange(b * 5, b * 5 + 5) for b in blocks])
    rng = np.random.default_rng(13)
    for step in range(300):
        x5 = rng.normal(0.0, 0.5, (5, N_INPUTS))
        o5 = rng.normal(0.0, 0.3, 5)
        x = rng.normal(0.0, 0.5, (500, N_INPUTS))  # the others see other inputs
        o = rng.normal(0.0, 0.3, 500)
        x[rows], o[rows] = np.tile(x5, (len(blocks), 1)), np.tile(o5, len(blocks))
        alone.step(x5, o5)
        many.step(x, o)
        for k in ("u", "j", "td_error", "error", "critic_error", "learning_rate"):
            got = getattr(many, k)[rows].reshape(len(blocks), 5)
            for b in range(len(blocks)):
                assert_same(got[b], getattr(alone, k), f"{name}, step {step}: {k}")
    for k in ("wa1", "wa2", "wc1", "wc2", "trace_a1", "trace_c2"):
        for b in blocks:
            assert_same(getattr(many, k)[b * 5 : b * 5 + 5], getattr(alone, k), f"{name}: {k}")
    assert not np.array_equal(many.u[5:10], alone.u)  # the neighbours did differ


# -- 4. Controller (PID and CONSTANT kinds) ----------------------------------------------

TRACK, SUPPLY, FRICTION, ADEQUATE = 0, 1, 2, 3


def libm_tanh(q: np.ndarray) -> np.ndarray:
    """tanh as the C library computes it (``math.tanh``, and numba's in the kernel).

    The old code used ``np.tanh``, which numpy 2.x evaluates with its own (SIMD)
    implementation: it differs from the C library's by 1-3 ulp on about a third of the
    arguments here, so the slide-force estimate (and from it the PID) of the kernel is
    not bit-identical to 2d95fbf's; it is to these formulas with the C library's tanh.
    """
    return np.array([math.tanh(v) for v in np.asarray(q, dtype=float).ravel()]).reshape(np.shape(q))


SLIDE_TANH = libm_tanh
"""The tanh of the controller reference's slide model (np.tanh: 2d95fbf's, see above)."""


def grasp_release(e: ExerciseConfig, t: float) -> tuple[float, float]:
    """``GraspRelease`` of 2d95fbf."""
    span, omega = e.rom_max_mm - e.rom_min_mm, 2.0 * np.pi / e.cycle_s
    phase = omega * np.maximum(t, 0.0)
    return e.rom_min_mm + 0.5 * span * (1.0 - np.cos(phase)), 0.5 * span * omega * np.sin(phase)


def cpm(e: ExerciseConfig, t: float) -> tuple[float, float]:
    """``ContinuousPassiveMotion`` of 2d95fbf: a triangle wave."""
    span = e.rom_max_mm - e.rom_min_mm
    period = 2.0 * span / e.cpm_speed_mm_s
    phase = np.mod(np.maximum(t, 0.0), period) / period
    rising = phase < 0.5
    frac = np.where(rising, 2.0 * phase, 2.0 - 2.0 * phase)
    return e.rom_min_mm + span * frac, np.where(rising, e.cpm_speed_mm_s, -e.cpm_speed_mm_s)


def assist_from_error(
    error: np.ndarray,
    v: np.ndarray,
    v_ref: np.ndarray,
    patient: np.ndarray,
    sensitivity: np.ndarray,
    direction: np.ndarray,
    aan: AANConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """``core.aan.assist_from_error`` of 2d95fbf (``direction``: its ``_direction``):
    (assistance, AAN case)."""
    abs_error = np.abs(error)
    lag = np.sign(error) * np.maximum(0.0, abs_error - aan.tunnel_mm)  # dead band
    need = (
        aan.friction_compensation_n * direction
        + aan.slide_damping_n_s_per_mm * v_ref
        + aan.tracking_stiffness_n_per_mm * lag
    )
    need = need + np.where(
        abs_error <= aan.tunnel_mm, 0.0, aan.tracking_damping_n_s_per_mm * (v_ref - v)
    )
    deficit = (need - patient) * direction
    gate = np.clip((error * direction - aan.tunnel_mm) / aan.ramp_mm + 1.0, 0.0, 1.0)
    help_ = np.maximum(0.0, deficit) * gate * direction * sensitivity
    case = np.where(np.abs(v) > aan.motion_threshold_mm_s, TRACK, SUPPLY)
    case = np.where(patient * direction < aan.force_threshold_n, FRICTION, case)
    case = np.where((deficit <= 0.0) | (gate <= 0.0), ADEQUATE, case)
    return help_, case.astype(np.int8)


class RefController:
    """``Controller.step`` and ``commanded`` of 2d95fbf for the PID and CONSTANT kinds
    (with ``core.pid.PID.update``, ``limit`` and ``reset``), with the governor and the
    hold rule written from their definitions (``ControllerConfig.governor_n``,
    ``hold_band_n``)."""

    def __init__(self, cfg: ControllerConfig, n_sessions: int, period_s: float) -> None:
        n = n_sessions * F
        self.cfg, self.dt = cfg, period_s
        self.lead = min(cfg.lead_periods * period_s, cfg.max_lead_s)
        self.mode = np.full(n_sessions, int(cfg.mode), dtype=np.int64)
        self.sensitivity = np.tile(np.asarray(cfg.sensitivity, dtype=float), n_sessions)
        # The linear rescale of the gains, its loop gain (kp times the servo's stiffness)
        # kept to max_loop_gain, the integral's by the square (core.pid's docstring).
        linear = cfg.pid.kp_um_per_n * 1e-3 * period_s / cfg.pid.nominal_period_s
        cut = min(1.0, cfg.pid.max_loop_gain / (linear * cfg.safety.servo_stiffness_n_per_mm))
        scale = period_s / cfg.pid.nominal_period_s * cut
        self.kp = cfg.pid.kp_um_per_n * 1e-3 * scale
        self.ki = cfg.pid.ki_um_per_n_sample * 1e-3 * scale * scale
        self.kd = cfg.pid.kd_um_per_n_per_sample * 1e-3
        self.velocity, self.prev_velocity = np.zeros(n), np.zeros(n)
        self.prev_position = np.full(n, np.nan)
        self.good_x, self.good_f = np.full(n, 50.0), np.zeros(n)
        self.position_now = np.full(n, 50.0)
        self.integral, self.derivative, self.offset = np.zeros(n), np.zeros(n), np.zeros(n)
        self.prev_measured = np.full(n, np.nan)
        # emken: per finger a learned force per phase bin, the last bin and its errors.
        self.learned = np.zeros((n, EMKEN_BINS))
        self.last_bin = np.zeros(n, dtype=int)
        self.error_sum, self.error_count = np.zeros(n), np.zeros(n)
        # wolbrecht: per finger and direction of motion, a weight per basis function.
        self.rbf = np.zeros((n, 2, WOLBRECHT_BASES))
        self.seen: set[str] = set()

    def step(self, t: float, position: np.ndarray, force: np.ndarray) -> dict[str, np.ndarray]:
        cfg, aan, pc = self.cfg, self.cfg.aan, self.cfg.pid
        # The measurement (the last finite one where it is not), the filtered velocity.
        finite_in = np.isfinite(position) & np.isfinite(force)
        x = np.where(finite_in, position, self.good_x)
        f = np.where(finite_in, force, self.good_f)
        self.good_x, self.good_f = x, f
        prev = np.where(np.isnan(self.prev_position), x, self.prev_position)
        a = cfg.velocity_filter
        v = a * self.velocity + (1.0 - a) * (x - prev) / self.dt
        self.prev_position = x
        # The exercise target one lead ahead, per the session's mode.
        passive = np.repeat(self.mode == PASSIVE, F)
        (xa, va), (xp, vp) = (
            grasp_release(cfg.exercise, t + self.lead),
            cpm(cfg.exercise, t + self.lead),
        )
        x_ref, v_ref = np.where(passive, xp, xa), np.where(passive, vp, va)
        error = x_ref - x
        moving = np.abs(v_ref) > aan.motion_threshold_mm_s
        direction = np.where(moving, np.sign(v_ref), np.sign(error))
        # The robot force the finger needs.
        if cfg.kind == ControllerKind.CONSTANT:
            # Along the moving target; toward a resting one, faded within constant_fade_mm.
            fade = cfg.constant_fade_mm
            toward = np.sign(error) if fade == 0 else np.clip(error / (fade or 1.0), -1.0, 1.0)
            along = np.where(moving, np.sign(v_ref), toward)
            if np.any(moving):
                self.seen.add("constant along")
            if np.any(~moving & (np.abs(error) < cfg.constant_fade_mm)):
                self.seen.add("constant fade")
            if cfg.constant_fade_mm == 0 and np.any(~moving):
                self.seen.add("constant sign")
            desired = (
                cfg.constant_assist_n * along
                + cfg.constant_stiffness_n_per_mm * error
                + cfg.constant_damping_n_s_per_mm * (v_ref - v)
            )
            desired = np.clip(desired, -cfg.safety.max_force_n, cfg.safety.max_force_n)
            case = np.full(len(x), TRACK, dtype=np.int8)
        else:
            desired, case = assist_from_error(error, v, v_ref, f, self.sensitivity, direction, aan)
            # The learned forces, times the sensitivity like the AAN's.
            if cfg.kind == ControllerKind.EMKEN:
                learned = self.emken(t + self.lead, error, ~passive, self.dt)
                desired = desired + self.sensitivity * learned
            if cfg.kind == ControllerKind.WOLBRECHT:
                learned = self.wolbrecht(x, error, v, v_ref, direction, ~passive)
                desired = desired + self.sensitivity * learned
        # The slide model m a + F_c tanh(v / v_s) + b v, less the finger's force.
        acceleration = (v - self.prev_velocity) * (1.0 / self.dt)
        self.prev_velocity = v
        slide = (
            cfg.slide_mass_kg * 1e-3 * acceleration
            + aan.friction_compensation_n * SLIDE_TANH(v * (1.0 / cfg.friction_velocity_mm_s))
            + aan.slide_damping_n_s_per_mm * v
        )
        robot = slide - f
        # The governor: the PID's reference leads the robot force by at most governor_n,
        # and its integral waits while it does. The hold rule: a slide at rest within
        # hold_band_n of the desired force keeps its offset, its integral cleared.
        reference, freeze, hold = desired, np.zeros(len(x), bool), np.zeros(len(x), bool)
        if cfg.uses_governor:
            lead = np.clip(desired - robot, -cfg.governor_n, cfg.governor_n)
            reference, freeze = robot + lead, np.abs(lead) >= cfg.governor_n
        if cfg.uses_hold:
            hold = (np.abs(desired - robot) < cfg.hold_band_n) & (
                np.abs(v) < cfg.hold_velocity_mm_s
            )
        # PID.update on the force error, derivative on the measurement.
        pid_error = reference - robot
        prev_m = np.where(np.isnan(self.prev_measured), robot, self.prev_measured)
        b = pc.derivative_filter
        self.derivative = b * self.derivative + (1.0 - b) * (prev_m - robot)
        self.prev_measured = robot.copy()  # (reset writes NaN into it)
        lim, ilim = pc.output_limit_mm, pc.integral_limit_mm
        unclipped = self.integral + self.ki * pid_error
        grown = np.clip(unclipped, -ilim, ilim)
        into_clamp = (np.abs(self.offset) >= lim) & (pid_error * self.offset > 0)
        self.integral = np.where(into_clamp | freeze, self.integral, grown)
        rate = self.kp * pid_error + self.integral + self.kd * self.derivative
        self.integral = np.where(hold, 0.0, self.integral)
        rate = np.where(hold, 0.0, rate)
        self.offset = np.clip(self.offset + rate, -lim, lim)
        setpoint = x + v * self.lead + self.offset
        speed = np.full(len(x), 10.0)
        # PASSIVE: position control along the CPM profile.
        cpm_speed = min(10.0, (1.5 * cfg.exercise.cpm_speed_mm_s + 5.0) / 10.0)
        setpoint = np.where(passive, x_ref, setpoint)
        speed = np.where(passive, cpm_speed, speed)
        desired = np.where(passive, 0.0, desired)
        # NaN guard: friction compensation toward the target, the PID reset.
        bad = ~(finite_in & np.isfinite(setpoint) & np.isfinite(desired))
        friction = aan.friction_compensation_n * direction
        desired = np.where(bad, friction, desired)
        setpoint = np.where(bad, x + friction / cfg.safety.servo_stiffness_n_per_mm, setpoint)
        speed = np.where(bad, 10.0, speed)
        for arr in (self.integral, self.derivative, self.offset):
            arr[bad] = 0.0
        self.prev_measured[bad] = np.nan
        self.velocity, self.position_now = v, x
        for label, hit in (
            ("clamp", into_clamp),
            ("integral limit", grown != unclipped),
            ("passive", passive),
            ("nan", bad),
            ("governor", freeze & ~passive),
            ("hold", hold & ~passive),
        ):
            if hit.any():
                self.seen.add(label)
        self.seen.update(f"case {c}" for c in np.unique(case[~passive]))
        return {
            "mode": self.mode.copy(),
            "setpoint": setpoint,
            "speed": speed,
            "target": x_ref,
            "target_velocity": v_ref,
            "velocity": v,
            "desired": desired,
            "robot": robot,
            "case": case,
            "pid_output": self.offset.copy(),
            "patient": f,
            "bad": bad,
        }

    def emken(self, t_aim: float, error: np.ndarray, learning: np.ndarray, dt: float) -> np.ndarray:
        """Emken et al. 2007 with a lead: u_{i+1}(phase) = f u_i(phase) + g e_i(phase +
        lag), a phase bin's force updated with the mean of the errors measured
        ``emken_lag_periods`` after it once they leave it; per finger of an ACTIVE
        session (``learning``), the force of the bin ``t_aim`` is in."""
        cfg = self.cfg
        omega = 2.0 * np.pi / cfg.exercise.cycle_s

        def bin_of(t: float) -> int:
            cycles = omega * max(t, 0.0) / (2.0 * np.pi)
            return min(int((cycles - np.floor(cycles)) * EMKEN_BINS), EMKEN_BINS - 1)

        force_bin = bin_of(t_aim)
        now = bin_of(t_aim - cfg.emken_lag_periods * dt)
        out = np.zeros(len(error))
        limit = cfg.safety.max_force_n
        for i in np.flatnonzero(learning):
            if self.last_bin[i] != now:
                if self.error_count[i] > 0:
                    b = self.last_bin[i]
                    u = cfg.emken_forgetting * self.learned[i, b] + cfg.emken_gain_n_per_mm * (
                        self.error_sum[i] / self.error_count[i]
                    )
                    self.learned[i, b] = min(limit, max(-limit, u))
                    self.seen.add("emken update")
                self.last_bin[i], self.error_sum[i], self.error_count[i] = now, 0.0, 0.0
            self.error_sum[i] += error[i]
            self.error_count[i] += 1.0
            out[i] = self.learned[i, force_bin]
        return out

    def wolbrecht(
        self,
        x: np.ndarray,
        error: np.ndarray,
        v: np.ndarray,
        v_ref: np.ndarray,
        direction: np.ndarray,
        learning: np.ndarray,
    ) -> np.ndarray:
        """Wolbrecht et al. 2008: the force ``sum_i phi_i(x) a_i`` of Gaussian basis
        functions of the position (centres 5, 15, ... 95 mm, standard deviation
        ``wolbrecht_width_mm``), a set of weights per direction of motion; then the
        adaptive law with its force-reducing term, ``a_i += dt (Gamma phi_i s - a_i /
        tau)`` along ``s = (v_ref - v) + lambda e``, the other direction's weights
        decaying only. Per finger of an ACTIVE session."""
        cfg = self.cfg
        keep = 1.0 - min(1.0, self.dt / cfg.wolbrecht_decay_s)
        gain = cfg.wolbrecht_gain * self.dt
        limit = cfg.safety.max_force_n
        out = np.zeros(len(x))
        for f in np.flatnonzero(learning):
            weights = self.rbf[f, 0 if direction[f] > 0 else 1]
            others = self.rbf[f, 1 if direction[f] > 0 else 0]
            s = (v_ref[f] - v[f]) + cfg.wolbrecht_lambda_per_s * error[f]
            force = 0.0
            for i in range(WOLBRECHT_BASES):
                z = (x[f] - (i + 0.5) * (100.0 / WOLBRECHT_BASES)) / cfg.wolbrecht_width_mm
                phi = math.exp(-0.5 * z * z)
                force += phi * weights[i]
                weights[i] = keep * weights[i] + gain * phi * s
                others[i] = keep * others[i]
            out[f] = min(limit, max(-limit, force))
            if force != 0.0:
                self.seen.add("wolbrecht force")
        return out

    def commanded(self, setpoint: np.ndarray) -> None:
        """PID.limit: where the safety stage cut the offset, the PID follows it."""
        commanded = setpoint - self.position_now - self.velocity * self.lead
        # The tolerance came after 2d95fbf: rounding is not a cut.
        cut = np.abs(commanded) < np.abs(self.offset) - kernels.CUT_TOLERANCE_MM
        self.offset = np.where(cut, commanded, self.offset)
        self.integral = np.where(cut & (self.integral * self.offset > 0), 0.0, self.integral)
        if cut.any():
            self.seen.add("cut")


CONTROLLER_CASES = {
    "pid": ControllerConfig(
        kind=ControllerKind.PID,
        sensitivity=(1.0, 0.8, 0.55, 0.3, 0.0),
        pid=PIDConfig(output_limit_mm=4.0),
    ),
    "pid-non-unit": ControllerConfig(
        kind=ControllerKind.PID,
        sensitivity=(0.9, 0.7, 1.0, 0.4, 0.65),
        aan=AANConfig(tracking_stiffness_n_per_mm=1.5, ramp_mm=2.0, tunnel_mm=2.0),
        pid=PIDConfig(derivative_filter=0.3, output_limit_mm=6.0, integral_limit_mm=0.03),
        velocity_filter=0.3,
        lead_periods=2.0,
        max_lead_s=0.05,  # two periods' lead at 10 ms, beyond the default cap
    ),
    "pid-shared": ControllerConfig(  # the RLNN path's governor and hold rule, on a PID
        kind=ControllerKind.PID,
        sensitivity=(1.0, 0.9, 0.7, 0.5, 1.0),
        governor=True,
        hold=True,
        governor_n=1.5,
        hold_band_n=0.6,
        hold_velocity_mm_s=3.0,
        pid=PIDConfig(output_limit_mm=1.0),
    ),
    "emken": ControllerConfig(
        kind=ControllerKind.EMKEN,
        sensitivity=(1.0, 0.8, 1.0, 0.6, 1.0),
        emken_gain_n_per_mm=0.4,
        emken_forgetting=0.8,
        emken_lag_periods=5,
        exercise=ExerciseConfig(cycle_s=0.8),  # 400 periods: a few repetitions
        pid=PIDConfig(output_limit_mm=4.0),
    ),
    "wolbrecht": ControllerConfig(
        kind=ControllerKind.WOLBRECHT,
        sensitivity=(1.0, 0.8, 1.0, 0.6, 1.0),
        wolbrecht_gain=0.2,
        wolbrecht_decay_s=0.5,
        wolbrecht_width_mm=7.0,
        pid=PIDConfig(output_limit_mm=4.0),
    ),
    "constant": ControllerConfig(
        kind=ControllerKind.CONSTANT,
        sensitivity=(0.5, 0.6, 0.7, 0.8, 0.9),
        constant_assist_n=4.0,
        constant_stiffness_n_per_mm=0.8,
        constant_damping_n_s_per_mm=0.05,
        constant_fade_mm=2.0,
        aan=AANConfig(motion_threshold_mm_s=30.0),  # the target rests at both ends
        pid=PIDConfig(output_limit_mm=5.0),
    ),
}
CONTROLLER_CASES["constant-nofade"] = replace(CONTROLLER_CASES["constant"], constant_fade_mm=0.0)
"""The standard protocol with its direction a sign, as without the fade."""
INTERNALS = {
    "target": "target_mm",
    "target_velocity": "target_velocity_mm_s",
    "velocity": "velocity_mm_s",
    "desired": "desired_assist_n",
    "robot": "robot_force_n",
    "case": "aan_case",
    "pid_output": "pid_output_mm",
    "patient": "rlnn_force_n",
    "bad": "nan_recovered",
}


@pytest.mark.parametrize(
    ("case", "period_s", "n_sessions"),
    [(case, period_s, 3) for case in sorted(CONTROLLER_CASES) for period_s in (0.010, 0.008)]
    + [("pid", 0.010, 48), ("constant", 0.010, 48)],  # over 200 fingers: the threaded path
)
def test_controller_bitwise(case: str, period_s: float, n_sessions: int) -> None:
    cfg = CONTROLLER_CASES[case]
    n = n_sessions * F
    ctrl = Controller(cfg, n_sessions, period_s, np.random.default_rng(0))
    ref = RefController(cfg, n_sessions, period_s)
    stage = SafetyStage(cfg.safety, n_sessions, period_s)
    ref_stage = RefSafety(cfg.safety, n_sessions, period_s)
    rng = np.random.default_rng(21 + len(case))
    position = rng.uniform(20.0, 80.0, n)
    ctrl.set_mode(Mode.PASSIVE, session=1)
    ref.mode[1] = PASSIVE
    for period in range(400):
        t = period * period_s
        if period in (200, 260):  # every session PASSIVE for a while, then ACTIVE
            m = Mode.PASSIVE if period == 200 else Mode.ACTIVE
            ctrl.set_mode(m)
            ref.mode[:] = int(m)
        elif rng.random() < 0.02:  # a session changes mode
            s = int(rng.integers(n_sessions))
            m = Mode.PASSIVE if ref.mode[s] == ACTIVE else Mode.ACTIVE
            ctrl.set_mode(m, session=s)
            ref.mode[s] = int(m)
        # Slides at rest, creeping or moving; forces of any size; a rare NaN.
        position = np.clip(position + rng.normal(0.0, rng.choice([0.0, 0.005, 0.3]), n), 0, 100)
        force = rng.normal(0.0, rng.choice([0.5, 3.0, 8.0]), n)
        position_in = _with_bad_values(rng, position, 0.003)
        force_in = _with_bad_values(rng, force, 0.003)
        (mode, _, setpoint, speed), internals = ctrl.command(t, position_in, force_in, stage)
        want = ref.step(t, position_in, force_in)
        at = f"{case} at {period_s} s, period {period}"
        for key, attr in INTERNALS.items():
            assert_same(getattr(internals, attr), want[key], f"{at}: {attr}")
        # The safety stage, then the PID follows what it let through (as the engine does).
        ref_safe = ref_stage.apply(
            want["mode"], want["setpoint"], want["speed"], position_in, force_in
        )
        assert_same(mode, ref_safe[0], f"{at}: mode")
        assert_same(setpoint, ref_safe[2], f"{at}: safe setpoint")
        assert_same(speed, ref_safe[3], f"{at}: safe speed")
        ref.commanded(ref_safe[2])
        pid = ctrl.pid
        assert_same(pid.offset, ref.offset, f"{at}: PID offset")
        assert_same(pid.integral, ref.integral, f"{at}: PID integral")
        assert_same(pid.derivative, ref.derivative, f"{at}: PID derivative")
        assert_same(pid.prev_measured, ref.prev_measured, f"{at}: PID measurement")
    expected = {"passive", "nan", "cut", "clamp"}
    if cfg.pid.integral_limit_mm < 0.1:
        expected.add("integral limit")
    if cfg.kind == ControllerKind.PID:
        expected |= {f"case {c}" for c in (TRACK, SUPPLY, FRICTION, ADEQUATE)}
    if cfg.kind == ControllerKind.EMKEN:
        expected.add("emken update")
    if cfg.kind == ControllerKind.CONSTANT:
        expected |= {"constant along", "constant fade" if cfg.constant_fade_mm else "constant sign"}
    if cfg.kind == ControllerKind.WOLBRECHT:
        expected.add("wolbrecht force")
    if cfg.uses_governor:
        expected.add("governor")
    if cfg.uses_hold:
        expected.add("hold")
    assert expected <= ref.seen, expected - ref.seen


def commanded(ctrl: Controller, setpoint: np.ndarray) -> None:
    """The anti-windup of a period (``kernels.controller_commanded``) on ``ctrl``'s live
    state rows."""
    kernels.controller_commanded(setpoint, ctrl.state_block, ctrl.lead_s)


def test_an_unchanged_setpoint_is_not_a_cut() -> None:
    """The PID follows the safety stage only where it shortened the offset: a setpoint
    passed through unchanged (equal to the PID's offset but for rounding) keeps the
    integral; a real cut takes the offset and clears an integral pushing the same way."""
    n_sessions = 40
    n = n_sessions * F
    ctrl = Controller(CONTROLLER_CASES["pid"], n_sessions, 0.010, np.random.default_rng(0))
    rng = np.random.default_rng(5)
    ctrl.position_now = rng.uniform(0.0, 100.0, n)
    ctrl.velocity = rng.normal(0.0, 30.0, n)
    offset = rng.normal(0.0, 3.0, n)
    integral = 0.01 * offset  # the same sign as the offset everywhere
    setpoint = ctrl.position_now + ctrl.velocity * ctrl.lead_s + offset
    rounded = setpoint - ctrl.position_now - ctrl.velocity * ctrl.lead_s
    assert np.count_nonzero(np.abs(rounded) < np.abs(offset)) > n // 10  # rounding bites
    ctrl.pid.offset, ctrl.pid.integral = offset.copy(), integral.copy()
    commanded(ctrl, setpoint)
    assert_same(ctrl.pid.offset, offset, "offset after an unchanged setpoint")
    assert_same(ctrl.pid.integral, integral, "integral after an unchanged setpoint")
    halfway = ctrl.position_now + ctrl.velocity * ctrl.lead_s + 0.5 * offset
    commanded(ctrl, halfway)
    np.testing.assert_allclose(ctrl.pid.offset, 0.5 * offset, rtol=1e-9, atol=1e-12)
    assert np.all(ctrl.pid.integral == 0.0)


def test_assert_same_sees_one_ulp_and_a_dtype() -> None:
    """The bitwise comparison every test uses does compare bits and types."""
    assert_same(np.array([1.0, np.nan]), np.array([1.0, np.nan]), "equal")
    with pytest.raises(AssertionError):
        assert_same(np.array([1.0, 2.0]), np.array([1.0, np.nextafter(2.0, 3.0)]), "ulp")
    with pytest.raises(AssertionError):
        assert_same(np.array([1, 2], dtype=np.int64), np.array([1, 2], dtype=np.int32), "dtype")


def test_a_kernel_compiles_uncached_where_no_cache_can_be_written(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Where numba finds no writable cache location it refuses cache=True at decoration
    # ("no locator available"): the kernel must still be made, uncached.
    import amadeo_console.core.kernels as kernels_module

    real = kernels_module.njit

    def no_cache_dir(**options: object) -> object:
        if options.get("cache"):
            raise RuntimeError("cannot cache function 'f': no locator available")
        return real(**options)

    monkeypatch.setattr(kernels_module, "njit", no_cache_dir)

    def double(a: np.ndarray) -> None:
        for i in range(a.shape[0]):
            a[i] *= 2.0

    compiled = kernels_module.kernel()(double)
    values = np.array([1.0, -3.0])
    compiled(values)
    assert values.tolist() == [2.0, -6.0]


def test_a_kernel_recompiles_when_a_kernel_it_compiles_in_changes(tmp_path: Path) -> None:
    """numba checks a cached kernel against its own file only: ``recompile_when_changed``
    flushes the cache of a module whose kernels call another module's when that one
    changes (a fix to a kernel the real-time command compiles in must reach it)."""
    inner = tmp_path / "inner_k.py"
    outer = tmp_path / "outer_k.py"
    inner.write_text(
        "from amadeo_console.core.kernels import kernel\n\n"
        "@kernel()\ndef f(x):\n    return x * 2.0\n"
    )
    outer.write_text(
        "import inner_k\nfrom amadeo_console.core.kernels import kernel, recompile_when_changed\n\n"
        "@kernel()\ndef g(x):\n    return inner_k.f(x) + 1.0\n\n"
        "recompile_when_changed(globals(), inner_k.__file__)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}

    def g_of_one() -> str:
        run = [sys.executable, "-c", "import outer_k; print(outer_k.g(1.0))"]
        done = subprocess.run(run, env=env, capture_output=True, text=True, check=True)
        return done.stdout.strip()

    assert g_of_one() == "3.0"
    assert g_of_one() == "3.0"  # from the cache
    assert list((tmp_path / "__pycache__").glob("outer_k.g-*.nbc"))
    inner.write_text(inner.read_text().replace("x * 2.0", "x * 5.0"))  # outer_k unchanged
    assert g_of_one() == "6.0"


# -- 5. The RLNN's gradients against finite differences ---------------------------------


def test_the_rlnn_learns_along_the_true_gradients_of_its_outputs() -> None:
    """The traces a period leaves (cleared before it, so they hold that period's
    gradients) are the derivatives of the actor's ``u`` by its weights and of the
    critic's ``J`` by its weights, as central finite differences of the networks'
    own outputs give them: the updates follow the true gradients, whatever formulas
    the kernel writes them with."""
    cfg = RLNNConfig(hidden_units=4, turn_steps=0, init_range=0.8)
    rng = np.random.default_rng(11)
    x = rng.uniform(-1.0, 1.0, (F, 7))
    outcome = rng.uniform(-0.5, 0.5, F)

    def net(weights: dict[str, np.ndarray]) -> RLNN:
        rl = RLNN(cfg, F, 0.01, np.random.default_rng(0))
        rl.set_weights(weights)
        return rl

    base = RLNN(cfg, F, 0.01, np.random.default_rng(1)).weights()
    probe = net(base)
    probe.step(x, outcome)  # the first period: nothing to learn from, the traces fill
    analytic = {
        "wa1": probe.trace_a1.copy(),
        "wa2": probe.trace_a2.copy(),
        "wc1": probe.trace_c1.copy(),
        "wc2": probe.trace_c2.copy(),
    }
    eps = 1e-6
    checked = 0
    for name, output in (("wa1", "u"), ("wa2", "u"), ("wc1", "j"), ("wc2", "j")):
        shape = base[name].shape
        for flat in rng.choice(int(np.prod(shape)), size=12, replace=False):
            index = np.unravel_index(flat, shape)
            values = []
            for sign in (1.0, -1.0):
                weights = {k: v.copy() for k, v in base.items()}
                weights[name][index] += sign * eps
                rl = net(weights)
                rl.step(x, outcome)
                values.append(getattr(rl, output)[index[0]])
            numeric = (values[0] - values[1]) / (2 * eps)
            assert analytic[name][index] == pytest.approx(numeric, rel=1e-5, abs=1e-8), (
                name,
                index,
            )
            checked += 1
    assert checked == 48
    # The gradients are not all zero (a test of something).
    assert all(np.abs(g).max() > 1e-3 for g in analytic.values())
