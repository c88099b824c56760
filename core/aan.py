"""Assist-as-needed logic (the paper's section II), vectorised over fingers.

For each finger the direction of the exercise (grasp + or extension -) and the force
needed to follow it are compared with the force the patient applies (measured, or as
predicted by the RLNN):

* ``TRACK``: the slide moves under the patient's force: help only with the deficit;
* ``SUPPLY``: force but no motion: supply the force still missing;
* ``FRICTION``: no helping force: only friction compensation (about 2 N), plus the
  passive resistance of the hand and the tracking term that keeps the exercise going;
* ``ADEQUATE``: the patient's force is enough: no assistance.

The force needed to follow the exercise is friction plus the slide's damping at the
target speed, plus a spring-damper toward the target that acts only outside a
tolerance tunnel around it. A patient who keeps up (lags the target by less than the
tunnel) gets no assistance at all: the help ramps in over ``ramp_mm`` before the
tunnel's edge, so the patient always has the chance to move the slide first. Each
finger's sensitivity (0-1) scales its assistance.

The per-period computation is ``core.kernels``' ``aan_force`` (inside the controller's
kernel); this module holds the settings and the cases.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum


class AANCase(IntEnum):
    TRACK = 0
    SUPPLY = 1
    FRICTION = 2
    ADEQUATE = 3


@dataclass(frozen=True)
class AANConfig:
    friction_compensation_n: float = 2.0
    """Coulomb friction of the slide the assistance compensates, N."""
    slide_damping_n_s_per_mm: float = 0.005
    tunnel_mm: float = 3.0
    """A patient lagging the target by less than this gets no assistance, mm."""
    ramp_mm: float = 1.0
    """Assistance ramps in over this distance before the tunnel's edge, mm."""
    tracking_stiffness_n_per_mm: float = 1.0
    tracking_damping_n_s_per_mm: float = 0.02
    force_threshold_n: float = 0.3
    motion_threshold_mm_s: float = 2.0

    def __post_init__(self) -> None:
        if (
            min(
                self.friction_compensation_n,
                self.tunnel_mm,
                self.tracking_stiffness_n_per_mm,
                self.force_threshold_n,
                self.motion_threshold_mm_s,
            )
            < 0
        ):
            raise ValueError("AAN parameters must be >= 0")
