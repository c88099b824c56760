"""Physics of the five Amadeo finger slides, vectorised over any number of slides.

Units throughout: position mm, velocity mm/s, force N, time s. Mass is given in kg
and converted once (1 kg = 1e-3 N*s^2/mm).

One slide (one finger) obeys

    m * dv/dt = F_motor + F_finger - F_friction - b * v

* ``F_motor``: the device servo. It moves an internal reference ``r`` toward the
  position setpoint no faster than the velocity setpoint and pulls the slide to it
  with a spring-damper ``K_s (r - x) + D_s (dr/dt - v)``, saturated at the motor's
  maximum force. In IDLE, SAFE and STOPPED the motor is free (``F_motor = 0``).
* ``F_finger``: the patient's force on the slide (see ``patient.py``); it is what the
  force sensor measures (+ = grasping, toward 100 mm).
* ``F_friction``: Coulomb friction (2 N, the device data sheet) with stiction: a
  slide at rest stays at rest until the applied force exceeds the static friction.
* Hard end stops at 0 and 100 mm.

The servo spring is integrated implicitly (backward Euler), the rest explicitly, over
``substeps`` sub-steps per control period, so the model is stable at any period the
protocol allows (1-50 ms).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.fastnp import count_nonzero as _count

KG_TO_N_S2_PER_MM = 1e-3
TRAVEL_MM = 100.0


_ZERO = np.array(0.0)


@dataclass(frozen=True)
class SlideParams:
    """Mechanical parameters of one finger slide and its servo (same for all five)."""

    moving_mass_kg: float = 0.25
    """Slide carriage plus fingertip, kg."""
    viscous_damping_n_s_per_mm: float = 0.005
    """Viscous damping of the guide, N per mm/s (5 N*s/m)."""
    coulomb_friction_n: float = 2.0
    """Kinetic (Coulomb) friction, N: 2 N as in the device data sheet."""
    static_friction_n: float = 2.4
    """Break-away (static) friction, N."""
    stick_velocity_mm_s: float = 0.5
    """Below this speed a slide counts as at rest for stiction, mm/s."""
    servo_stiffness_n_per_mm: float = 2.0
    """Stiffness of the device's position servo, N/mm."""
    servo_damping_n_s_per_mm: float = 0.02
    """Damping of the device's position servo, N per mm/s."""
    motor_force_max_n: float = 40.0
    """Saturation of the motor force, N."""
    force_noise_n: float = 0.03
    """Standard deviation of the force sensor's noise, N."""
    force_resolution_n: float = 0.01
    """Quantisation step of the force sensor, N."""
    position_resolution_mm: float = 0.01
    """Quantisation step of the position encoder, mm."""
    substeps: int = 2
    """Integration sub-steps per control period."""

    def __post_init__(self) -> None:
        positive = {
            "moving_mass_kg": self.moving_mass_kg,
            "servo_stiffness_n_per_mm": self.servo_stiffness_n_per_mm,
            "motor_force_max_n": self.motor_force_max_n,
        }
        for name, value in positive.items():
            if not value > 0:
                raise ValueError(f"slide parameter {name} must be > 0, got {value}")
        if self.static_friction_n < self.coulomb_friction_n:
            raise ValueError("static friction must be at least the Coulomb friction")
        if self.substeps < 1:
            raise ValueError("substeps must be >= 1")


def servo_reference(
    reference: np.ndarray, setpoint: np.ndarray, speed_mm_s: np.ndarray, h: float
) -> tuple[np.ndarray, np.ndarray]:
    """Move the servo reference toward the setpoint at most ``speed`` mm/s for ``h`` s.

    Returns the new reference and its rate (mm/s).
    """
    reach = speed_mm_s * h
    return servo_step(reference, setpoint, reach, -reach, np.array(1.0 / h))


def servo_step(
    reference: np.ndarray,
    setpoint: np.ndarray,
    reach: np.ndarray,
    neg_reach: np.ndarray,
    inv_h: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """``servo_reference`` with its per-command parts given: ``reach = speed * h``,
    ``-reach`` and ``1 / h``."""
    step = np.minimum(np.maximum(setpoint - reference, neg_reach), reach)
    return reference + step, step * inv_h


class SlideIntegrator:
    """Advances slides by one sub-step; constants are precomputed for the step ``h``."""

    def __init__(self, p: SlideParams, h: float) -> None:
        self.p = p
        self.h = h
        m = p.moving_mass_kg * KG_TO_N_S2_PER_MM
        self.m_h = m / h
        self.gain_on = p.servo_stiffness_n_per_mm * h + p.servo_damping_n_s_per_mm
        self.denom_free = m / h + p.viscous_damping_n_s_per_mm
        self.denom_on = self.denom_free + self.gain_on
        self._derive()

    def _derive(self) -> None:
        """The settings as 0-d arrays (numpy combines them faster than Python floats)."""
        p = self.p
        self._k_h = np.array(self.h)
        self._k_inv_h = np.array(1.0 / self.h)
        self._k_m_h = np.array(self.m_h)
        self._k_stiffness = np.array(p.servo_stiffness_n_per_mm)
        self._k_damping = np.array(p.servo_damping_n_s_per_mm)
        self._k_gain_on = np.array(self.gain_on)
        self._k_denom_free = np.array(self.denom_free)
        # A powered slide's denominator and friction term (denom_free + gain_on).
        denom_on = self.denom_free + self.gain_on
        self._k_denom_on = np.array(denom_on)
        self._k_coulomb_on = np.array(p.coulomb_friction_n / denom_on)
        self._k_fmax = np.array(p.motor_force_max_n)
        self._k_stick = np.array(p.stick_velocity_mm_s)
        self._k_coulomb = np.array(p.coulomb_friction_n)
        self._k_static = np.array(p.static_friction_n)
        self._k_travel = np.array(TRAVEL_MM)

    def step(
        self,
        x: np.ndarray,
        v: np.ndarray,
        r: np.ndarray,
        r_rate: np.ndarray,
        powered: np.ndarray,
        finger_force: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance every slide by ``h``. ``powered`` (bool): is the motor driving it?

        Returns the new position, velocity and the motor force over the step.
        """
        # Backward Euler on the servo spring-damper and the guide's damping:
        # v' (m/h + ks h + ds + b) = m v / h + ks (r - x) + ds r_rate + F - friction
        servo = self._k_stiffness * (r - x) + self._k_damping * r_rate
        momentum = self._k_m_h * v + finger_force
        all_on = _count(powered) == powered.size
        if all_on:
            # powered * a == a: the per-slide gain and denominator are the constants.
            drive = servo
            gain = self._k_gain_on
            denom = self._k_denom_on
        else:
            drive = powered * servo
            gain = powered * self._k_gain_on
            denom = self._k_denom_free + gain
        # Where the servo would exceed the motor's maximum, apply the maximum instead.
        motor_est = drive - gain * ((momentum + drive) / denom)
        saturated = np.abs(motor_est) > self._k_fmax
        if _count(saturated):
            applied = np.where(saturated, np.sign(motor_est) * self._k_fmax, drive)
            gain = np.where(saturated, _ZERO, gain)
            denom = self._k_denom_free + gain
            all_on = False
        else:
            applied = drive
        # Friction, with stiction: at rest, a net force below break-away holds the slide.
        v_nofric = (momentum + applied) / denom
        at_rest = np.abs(v) < self._k_stick
        resting = _count(at_rest)
        if resting:
            net = applied + finger_force
            direction = np.sign(np.where(at_rest, net, v))
        else:
            direction = np.sign(v)
        friction = self._k_coulomb_on if all_on else self._k_coulomb / denom
        v_new = v_nofric - direction * friction
        # Friction stops a slide within the step but never pushes it backwards.
        hold = v_new * v_nofric <= _ZERO
        if resting:
            hold |= at_rest & (np.abs(net) <= self._k_static)
        if _count(hold):
            v_new = np.where(hold, _ZERO, v_new)
        x_new = x + self._k_h * v_new
        # Hard end stops.
        low = x_new < _ZERO
        high = x_new > self._k_travel
        if _count(low) or _count(high):
            x_new = np.minimum(np.maximum(x_new, _ZERO), self._k_travel)
            v_new = np.where((low & (v_new < 0)) | (high & (v_new > 0)), 0.0, v_new)
        motor = applied - gain * v_new
        return x_new, v_new, motor
