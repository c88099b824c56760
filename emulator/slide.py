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
protocol allows (1-50 ms). The integration itself is the compiled kernel
``emulator.kernels.integrate``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from amadeo_console.emulator import kernels
from amadeo_console.emulator.patient import ACTIVE_FADE_MM

KG_TO_N_S2_PER_MM = 1e-3
TRAVEL_MM = 100.0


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


class SlideIntegrator:
    """The constants of one sub-step ``h`` of the slides' physics, for the kernel
    (``emulator.kernels.integrate``, which does the integration)."""

    def __init__(self, p: SlideParams, h: float) -> None:
        self.p = p
        self.h = h
        m = p.moving_mass_kg * KG_TO_N_S2_PER_MM
        self.m_h = m / h
        self.gain_on = p.servo_stiffness_n_per_mm * h + p.servo_damping_n_s_per_mm
        self.denom_free = m / h + p.viscous_damping_n_s_per_mm
        self.denom_on = denom_on = self.denom_free + self.gain_on
        k = np.zeros(kernels.N_SLIDE_CONSTANTS)
        k[kernels.S_H] = self.h
        k[kernels.S_INV_H] = 1.0 / self.h
        k[kernels.S_M_H] = self.m_h
        k[kernels.S_STIFFNESS] = p.servo_stiffness_n_per_mm
        k[kernels.S_DAMPING] = p.servo_damping_n_s_per_mm
        k[kernels.S_GAIN_ON] = self.gain_on
        k[kernels.S_DENOM_FREE] = self.denom_free
        k[kernels.S_DENOM_ON] = denom_on
        k[kernels.S_COULOMB_ON] = p.coulomb_friction_n / denom_on
        k[kernels.S_FMAX] = p.motor_force_max_n
        k[kernels.S_STICK] = p.stick_velocity_mm_s
        k[kernels.S_COULOMB] = p.coulomb_friction_n
        k[kernels.S_STATIC] = p.static_friction_n
        k[kernels.S_TRAVEL] = TRAVEL_MM
        k[kernels.S_INV_FADE] = 1.0 / ACTIVE_FADE_MM
        self.kernel_constants = k
        """The constants of ``emulator.kernels.integrate``."""
