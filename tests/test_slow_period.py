"""Every controller at 50 ms, the period of tyroS's 20 Hz samples (``core.pid``'s loop
gain cap, ``ControllerConfig.max_lead_s``): stable, never swinging its offset against
the safety stage's force limit, and tracking within reach of its 10 ms self. Sim
sessions, 60 s of the moderate patient, seed 1 (compiled: about a second each)."""

from __future__ import annotations

import numpy as np
import pytest

from amadeo_console.core.pid import PID, PIDConfig
from amadeo_console.core.variants import Variant
from amadeo_console.tui.sessions import SessionRequest, build_session

STABLE = ("rlnn", "rlnn+assist", "pid", "wolbrecht")
CHATTERING = ("constant", "emken")
"""Their force is a step where the finger crosses the target (constant's direction,
emken's phase bins): at 50 ms they still hit the force limit (1068 and 310 times a
minute). A known defect, not met: see docs/results.md."""


def run(controller: str, period_s: float) -> tuple[float, float, int, int]:
    session, _ = build_session(
        SessionRequest(
            patient="moderate", controller=Variant.parse(controller), duration_s=60.0,
            period_s=period_s,
        )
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
    assert tracking50 <= 1.3 * tracking10, (tracking50, tracking10)
    assert work50 <= 1.4 * work10, (work50, work10)


@pytest.mark.parametrize("controller", STABLE)
def test_a_controller_at_50_ms_is_stable_and_near_its_10_ms_self(controller: str) -> None:
    check(controller)


@pytest.mark.parametrize("controller", CHATTERING)
@pytest.mark.xfail(strict=True, reason="chatters against the force limit at 50 ms")
def test_the_chattering_controllers_at_50_ms(controller: str) -> None:
    check(controller)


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
