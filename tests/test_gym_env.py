"""The Gymnasium environment ``Amadeo-v0``: the API (``check_env``, and the same checks
for the vector env, which ``check_env`` does not take), equality with ``amadeo run`` and
``amadeo batch``, the reward, and the safety stage under absurd actions."""

from __future__ import annotations

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402
from gymnasium.vector.utils import batch_space  # noqa: E402

from amadeo_console.core.choices import Action  # noqa: E402
from amadeo_console.core.controllers import ControllerConfig, ControllerKind  # noqa: E402
from amadeo_console.core.engine import SessionInfo  # noqa: E402
from amadeo_console.core.metrics import WORK_WEIGHT_MM2_S_PER_J  # noqa: E402
from amadeo_console.core.policy import pid_assistance  # noqa: E402
from amadeo_console.core.protocol import N_FINGERS  # noqa: E402
from amadeo_console.emulator import gym_env  # noqa: E402
from amadeo_console.emulator.cohort import load_patients  # noqa: E402
from amadeo_console.emulator.gym_env import AmadeoEnv, AmadeoVectorEnv  # noqa: E402
from amadeo_console.emulator.patient import preset  # noqa: E402
from amadeo_console.tui.sessions import SessionRequest, build_session, run_many  # noqa: E402

PID_POLICY = "python:amadeo_console.core.policy:pid_assistance"


def episode(env: AmadeoEnv, act, seed: int) -> float:  # noqa: ANN001
    obs, _ = env.reset(seed=seed)
    total = 0.0
    while True:
        obs, reward, terminated, truncated, _ = env.step(act(obs))
        total += reward
        if terminated or truncated:
            return total


def objective_of(fingers: list[dict[str, float]], duration_s: float, weight: float) -> float:
    """The documented objective, from a session summary's figures: the duration times
    the fingers' mean squared tracking RMS, plus the weight times their robot work."""
    tracking = duration_s * np.mean([f["tracking_rms_mm"] ** 2 for f in fingers])
    return float(tracking + weight * sum(f["robot_work_j"] for f in fingers))


@pytest.mark.parametrize("action", ["force", "offset"])
def test_check_env_passes_for_the_single_environment(action: str) -> None:
    check_env(AmadeoEnv(duration_s=0.5, action=action), skip_render_check=True)


def test_the_registered_id_makes_both_environments() -> None:
    env = gym.make("Amadeo-v0", duration_s=0.2)
    assert isinstance(env.unwrapped, AmadeoEnv)
    vec = gym.make_vec("Amadeo-v0", num_envs=3, vectorization_mode="vector_entry_point")
    assert isinstance(vec, AmadeoVectorEnv) and vec.num_envs == 3
    assert gym_env.ENV_ID in gym.registry


@pytest.mark.parametrize("seed", [3, 11])
@pytest.mark.parametrize("sensitivity", [1.0, 0.6])
def test_an_episode_of_pids_assistance_is_amadeo_run_with_pid(
    seed: int, sensitivity: float
) -> None:
    """A policy answering pid's own assistance (through the env's observation) gives
    the session ``amadeo run --controller pid`` gives (the compiled closed loop),
    figure for figure, and the episode's return is minus its objective."""
    duration = 2.0
    env = AmadeoEnv("moderate", duration_s=duration, sensitivity=sensitivity)
    ret = episode(env, pid_assistance(), seed)
    req = SessionRequest(
        patient="moderate",
        controller="pid",
        duration_s=duration,
        seed=seed,
        sensitivity=(sensitivity,) * N_FINGERS,
    )
    session, _ = build_session(req)
    expected = session.run().to_json()
    got = env.summary().to_json()
    assert got["fingers"] == expected["fingers"]
    assert got["steps"] == expected["steps"] == 200
    want = objective_of(expected["fingers"], duration, WORK_WEIGHT_MM2_S_PER_J)
    assert ret == pytest.approx(-want, rel=1e-9)


def test_a_session_with_the_policy_is_a_pid_session() -> None:
    """``--controller python:...pid_assistance``: the session's own path (a period at a
    time, the policy called each period) gives pid's session."""
    common = {"patient": "mild", "duration_s": 1.5, "seed": 4}
    mine, _ = build_session(SessionRequest(controller=PID_POLICY, **common))
    summary = mine.run()
    pid, _ = build_session(SessionRequest(controller="pid", **common))
    assert summary.to_json()["fingers"] == pid.run().to_json()["fingers"]
    assert summary.safety["policy_calls"] == 150
    assert summary.safety["policy_rejected"] == summary.safety["policy_errors"] == 0


def test_the_vector_env_is_amadeo_batch() -> None:
    """Session i of the vector env is session i of ``amadeo batch`` (run_many) with the
    same seed and patients."""
    n, duration, seed = 4, 1.0, 9
    env = AmadeoVectorEnv(n, "moderate", duration_s=duration)
    policy = pid_assistance()
    obs, _ = env.reset(seed=seed)
    while True:
        obs, _, _, truncated, _ = env.step(policy(obs))
        if truncated.all():
            break
    batch = run_many(
        [preset("moderate")] * n, ControllerConfig(kind=ControllerKind.PID), duration, seed
    )
    for i in range(n):
        info = SessionInfo("moderate", seed, "pid", "sim")
        assert env.summary(i).to_json()["fingers"] == batch.summary(i, info).to_json()["fingers"]


def test_the_reward_is_minus_each_periods_share_of_the_objective() -> None:
    """Summed over an episode the rewards are minus the objective; a period's reward
    is never positive (both terms only grow), and a zero work weight leaves the
    tracking term alone."""
    env = AmadeoEnv("severe", duration_s=1.0, work_weight=0.0)
    obs, _ = env.reset(seed=2)
    rewards = []
    for _ in range(100):
        obs, r, _, _, _ = env.step(np.full(N_FINGERS, 2.0))
        rewards.append(r)
    assert max(rewards) <= 0.0
    fingers = env.summary().to_json()["fingers"]
    assert sum(rewards) == pytest.approx(-objective_of(fingers, 1.0, 0.0), rel=1e-9)


def check_vector_env(env: AmadeoVectorEnv, seed: int = 123) -> None:
    """What ``check_env`` checks of a single env, for the vector one: its spaces,
    reset and step determinism, data inside the spaces and never reused."""
    n = env.num_envs
    assert env.observation_space == batch_space(env.single_observation_space, n)
    assert env.action_space == batch_space(env.single_action_space, n)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(5)]
    runs = []
    for _ in range(2):
        obs, info = env.reset(seed=seed)
        assert obs in env.observation_space
        trace = [obs]
        for a in actions:
            obs, reward, terminated, truncated, _ = env.step(a)
            assert obs in env.observation_space
            assert reward.shape == terminated.shape == truncated.shape == (n,)
            assert reward.dtype == np.float64 and terminated.dtype == np.bool_
            assert not np.shares_memory(obs, trace[-1])
            trace += [obs, reward]
        runs.append(trace)
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a, b)


def test_the_vector_env_passes_the_checks_and_resets_next_step() -> None:
    env = AmadeoVectorEnv(3, "generate:5:2", duration_s=0.05)
    check_vector_env(env)
    obs, info = env.reset(seed=1)
    cohort = {p.name for p in load_patients("generate:5:2")}
    assert len(info["patient"]) == 3 and set(info["patient"]) <= cohort
    for k in range(5):
        obs, reward, _, truncated, _ = env.step(np.zeros((3, N_FINGERS)))
        assert truncated.all() == (k == 4)
    # Next-step autoreset: a new batch, its first observation, no reward.
    obs, reward, terminated, truncated, _ = env.step(np.zeros((3, N_FINGERS)))
    assert not reward.any() and not terminated.any() and not truncated.any()
    assert env.sim.k == 0


def test_reset_draws_the_patient_from_a_cohort_with_the_seed() -> None:
    env = AmadeoEnv("generate:20:1", duration_s=0.1)
    names = {env.reset(seed=s)[1]["patient"] for s in range(12)}
    assert len(names) > 3
    assert env.reset(seed=5)[1] == env.reset(seed=5)[1]
    _, info = env.reset(seed=5, options={"patient": "severe"})
    assert info["patient"] == "severe"


ABSURD = [np.nan, np.inf, -np.inf, 1e9, -1e9]


@pytest.mark.parametrize("action", list(Action))
@pytest.mark.parametrize("value", ABSURD)
def test_absurd_actions_are_held_by_the_nan_guard_and_the_safety_stage(
    action: Action, value: float
) -> None:
    """NaN and infinities drop the finger to friction compensation (the NaN guard,
    counted); 1e9 is clamped by the safety stage to the force limit. Every command is
    finite, inside the travel, and asks the servo for no more than the force limit."""
    env = AmadeoEnv("moderate", action=action, duration_s=1.0)
    env.reset(seed=1)
    safety = env.sim.config.safety
    limit_mm = safety.max_force_n / safety.servo_stiffness_n_per_mm
    offsets, setpoints = [], []
    for _ in range(50):
        position = env.sim.position.copy()
        obs, reward, *_ = env.step(np.full(N_FINGERS, value))
        _, _, setpoint, speed = env.sim.command
        assert np.isfinite(setpoint).all() and np.isfinite(speed).all()
        assert ((setpoint >= 0.0) & (setpoint <= 100.0)).all()
        assert (np.abs(setpoint - position) <= limit_mm + 1e-9).all()
        assert np.isfinite(obs).all() and np.isfinite(reward)
        offsets.append(setpoint - position)
        setpoints.append(np.array(setpoint))
    loop = env.sim.loop
    kinds = {e for _, _, e in loop.controller.events}
    pushed = np.array(offsets)
    if np.isfinite(value):
        assert loop.safety.counts.force_clamps > 0 and not kinds
        # Pushed as far as the force limit lets (or to the end of the travel).
        at_limit = np.isclose(pushed, np.sign(value) * limit_mm) | np.isclose(setpoints, 0.0)
        assert at_limit.mean() > 0.9 and (np.sign(pushed) != -np.sign(value)).all()
    else:
        assert kinds == {"nan_recovery"}
        assert len(loop.controller.events) == 50 * N_FINGERS
    assert max(f.peak_force_n for f in env.summary().fingers) < 2 * safety.max_force_n


def test_the_knobs_scale_an_offset_action() -> None:
    """A therapist's knob at k scales a 4 mm offset to k x 4 mm (at 0, no push): the
    first period's setpoints, from the same state, differ by exactly that."""
    first = {}
    for k in (0.0, 0.5, 1.0):
        env = AmadeoEnv("moderate", action="offset", duration_s=0.1, sensitivity=k)
        env.reset(seed=2)
        env.step(np.full(N_FINGERS, 4.0))
        first[k] = np.asarray(env.sim.command[2])
    np.testing.assert_allclose(first[0.5] - first[0.0], 2.0, atol=1e-9)
    np.testing.assert_allclose(first[1.0] - first[0.0], 4.0, atol=1e-9)


def test_a_vector_reset_s_patient_is_for_that_batch_only() -> None:
    env = AmadeoVectorEnv(2, "mild", duration_s=0.02)
    _, info = env.reset(seed=1, options={"patient": "severe"})
    assert list(info["patient"]) == ["severe", "severe"]
    env.step(np.zeros((2, N_FINGERS)))
    env.step(np.zeros((2, N_FINGERS)))  # the episode ends
    _, _, _, _, info = env.step(np.zeros((2, N_FINGERS)))  # the next batch
    assert list(info["patient"]) == ["mild", "mild"]
