"""Every controller at 50 ms, the period of tyroS's 20 Hz samples (``core.pid``'s loop
gain cap, ``ControllerConfig.max_lead_s``; constant's damping and fade, emken's
learning lag): stable, never swinging its offset against the safety stage's force
limit, and tracking within reach of its 10 ms self. Sim sessions, 60 s of the moderate
patient, seed 1 (compiled: about a second each)."""

from __future__ import annotations

import numpy as np
import pytest

from amadeo_console.core.controllers import ControllerConfig
from amadeo_console.core.pid import PID, PIDConfig
from amadeo_console.core.variants import Variant
from amadeo_console.tui.sessions import SessionRequest, build_session

CONTROLLERS = ("rlnn", "rlnn+assist", "pid", "wolbrecht", "emken", "constant")
TRACKING_AT_50_MS = {"constant": 1.5}
"""How much worse than at 10 ms a controller may track at 50 ms: 1.3 times, but
constant 1.5 (it measures 1.41): its position control acts on every mm of error,
through a force loop that 50 ms slows; the AAN controllers act outside the tunnel."""


def run(
    controller: str, period_s: float, config: ControllerConfig | None = None
) -> tuple[float, float, int, int]:
    session, _ = build_session(
        SessionRequest(
            patient="moderate", controller=Variant.parse(controller), duration_s=60.0,
            period_s=period_s,
        ),
        config,
    )  # fmt: skip
    s = session.run()
    tracking = float(np.mean([f.tracking_rms_mm for f in s.fingers]))
    work = float(sum(f.robot_work_j for f in s.fingers))
    return tracking, work, s.safety["force_clamps"], s.safety["nan_holds"]


def check(controller: str) -> None:
    tracking10, work10, clamps10, _ = run(controller, 0.010)
    tracking50, work50, clamps50, nan50 = run(controller, 0.050)
    assert clamps10 == 0
    assert clamps50 == 0 and nan50 == 0, f"{controller}: {clamps50} force clamps at 50 ms"
    ratio = TRACKING_AT_50_MS.get(controller, 1.3)
    assert tracking50 <= ratio * tracking10, (tracking50, tracking10)
    assert work50 <= 1.4 * work10, (work50, work10)


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_a_controller_at_50_ms_is_stable_and_near_its_10_ms_self(controller: str) -> None:
    check(controller)


@pytest.mark.parametrize(
    ("controller", "without"),
    [
        ("constant", {"constant_damping_n_s_per_mm": 0.0}),
        ("emken", {"emken_lag_periods": 0}),
    ],
)
def test_without_its_mechanism_a_controller_swings_at_50_ms(
    controller: str, without: dict[str, float]
) -> None:
    # What each mechanism holds: without it the controller hits the force limit.
    _, _, clamps, _ = run(controller, 0.050, ControllerConfig(**without))
    assert clamps > 20, f"{controller} without {without}: {clamps} clamps"


def test_the_loop_gain_is_capped_beyond_the_nominal_period() -> None:
    cfg = PIDConfig()
    stiffness = 2.0
    at = {ms: PID(cfg, 5, ms / 1000, servo_stiffness_n_per_mm=stiffness) for ms in (1, 10, 50)}
    # Up to 15 ms the linear rescale (kp 0.2 mm/N per 10 ms: loop gain 0.4 at 10 ms).
    assert at[1].kp == pytest.approx(0.02) and at[10].kp == pytest.approx(0.2)
    assert at[10].kp * stiffness == pytest.approx(0.4)
    # At 50 ms: 1.0 mm/N linearly (loop gain 2, unstable); capped at 0.6 / 2 N/mm.
    assert at[50].kp * stiffness == pytest.approx(cfg.max_loop_gain)
    cut = cfg.max_loop_gain / (1.0 * stiffness)
    assert at[50].ki == pytest.approx(5e-3 * (5 * cut) ** 2)
    assert at[50].kd == at[10].kd
