"""The emulated Amadeo and patient as a Gymnasium environment: ``Amadeo-v0``.

``import amadeo_console.emulator.gym_env`` registers it (or
``gymnasium.make("amadeo_console.emulator.gym_env:Amadeo-v0")``).
``AmadeoEnv`` is one session, ``AmadeoVectorEnv`` (``gymnasium.make_vec``) many, in
one batch of the emulator's arrays stepped together (``SimBatch``), not copies.

A step is one control period of ``amadeo run`` on the ``sim`` device, through the
same ``core.engine.Loop``: the observation (``core.policy.OBSERVATION``, (5, 6) per
session) before the period's command; the action (5 per session,
``core.choices.Action``: the assistive robot force in N, or the setpoint offset in mm)
into ``pid``'s force loop and then the safety stage, as in a real session; the reward,
what the period adds to the assist-as-needed objective (``core.metrics.objective``),
negated. An episode is a session (60 s by default) and is truncated at its end.
``reset(seed=s)`` is ``amadeo run --seed s`` (a vector env's: ``amadeo batch --seed
s``), its patient a preset, a TOML file, or drawn from a cohort
(``emulator.cohort``) with the seed.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from amadeo_console.core.choices import Action
from amadeo_console.core.controllers import ControllerConfig, ControllerKind
from amadeo_console.core.engine import BatchResult, Loop, SessionInfo, Summary
from amadeo_console.core.metrics import WORK_WEIGHT_MM2_S_PER_J, objective
from amadeo_console.core.policy import OBS_HIGH, OBS_LOW, OBSERVATION, action_bounds
from amadeo_console.core.protocol import DEFAULT_PERIOD_S, N_FINGERS
from amadeo_console.emulator.cohort import load_patients
from amadeo_console.emulator.device import build_batch
from amadeo_console.emulator.patient import PatientParams

ENV_ID = "Amadeo-v0"


def _observation_space() -> gym.spaces.Box:
    shape = (N_FINGERS, len(OBSERVATION))
    low = np.broadcast_to(OBS_LOW, shape).copy()
    high = np.broadcast_to(OBS_HIGH, shape).copy()
    return gym.spaces.Box(low, high, shape, dtype=np.float64)


def _action_space(action: Action, config: ControllerConfig) -> gym.spaces.Box:
    bound = action_bounds(action, config.safety)
    return gym.spaces.Box(-bound, bound, (N_FINGERS,), dtype=np.float64)


class SimBatch:
    """``n`` emulated sessions stepped together as the environments' steps: the same
    ``Loop`` (controller over the PID force loop with a policy's action, the safety
    stage, the measures) and ``BatchSimulator`` as ``amadeo batch``."""

    def __init__(
        self,
        n_sessions: int,
        action: Action,
        duration_s: float,
        period_s: float,
        work_weight: float,
        config: ControllerConfig,
    ) -> None:
        if n_sessions < 1:
            raise ValueError("need at least one session")
        if not duration_s >= period_s:
            raise ValueError("duration must be at least one period")
        self.n = n_sessions
        self.config = config
        self.period_s = period_s
        self.n_steps = round(duration_s / period_s)
        self.work_weight = work_weight
        self.k = 0
        self.patients: list[PatientParams] = []
        self.seed = 0
        self.loop: Loop | None = None
        self.command: tuple[np.ndarray, ...] = ()
        """The last period's safe command: mode, flags, setpoint (mm), speed (cm/s)."""

    def reset(self, patients: Sequence[PatientParams], seed: int) -> np.ndarray:
        """A new batch of ``patients`` with ``seed``; the first observation."""
        assert len(patients) == self.n
        config = self.config
        self.device = build_batch(list(patients), config, seed, self.period_s)
        self.loop = Loop(config, self.n, self.period_s, np.random.default_rng([seed, 1]))
        self.position, self.force = self.device.start()
        self.patients = list(patients)
        self.seed = seed
        self.k = 0
        self.cost = np.zeros(self.n)
        return self.loop.observe(0.0, self.position, self.force)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """One period with ``action`` (sessions, 5): (observation, reward, ended)."""
        loop = self.loop
        assert loop is not None, "reset first"
        t = self.k * self.period_s
        flat = np.asarray(action, dtype=float).reshape(self.n * N_FINGERS)
        command, _ = loop.period(t, self.position, self.force, None, flat)
        self.command = command
        self.position, self.force = self.device.exchange(*command)
        self.k += 1
        m = loop.metrics
        cost = objective(m.sq_error, m.robot_work, self.period_s, self.work_weight)
        reward = self.cost - cost
        self.cost = cost
        obs = loop.observe(self.k * self.period_s, self.position, self.force)
        return obs, reward, self.k >= self.n_steps

    def summary(self, session: int = 0) -> Summary:
        """Session ``session``'s summary so far, as ``amadeo run --json`` has it."""
        assert self.loop is not None, "reset first"
        info = SessionInfo(self.patients[session].name, self.seed, "policy", "sim")
        return BatchResult(self.k, self.period_s, self.loop).summary(session, info)


def _config(action: Action | str, sensitivity: float | Sequence[float]) -> ControllerConfig:
    values = (sensitivity,) * N_FINGERS if np.isscalar(sensitivity) else sensitivity
    return ControllerConfig(
        kind=ControllerKind.PID,
        action=Action(action),
        sensitivity=tuple(float(v) for v in values),  # type: ignore[union-attr]
    )


def _seed_of(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2**31 - 1))


class AmadeoEnv(gym.Env[np.ndarray, np.ndarray]):
    """One session of the emulated Amadeo and patient (``Amadeo-v0``).

    ``patient``: a preset, a TOML file, or a cohort (``emulator.cohort``: a ``.csv``
    table, or ``generate:N:SEED``), from which each ``reset`` draws one with its seed
    (``options={"patient": ...}`` names another for that episode). ``action``:
    ``"force"`` or ``"offset"``. ``work_weight``: the objective's price of a joule of
    robot work, mm²·s. ``sensitivity``: the knobs, 0-1 (they scale either action)."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        patient: str = "moderate",
        action: Action | str = Action.FORCE,
        duration_s: float = 60.0,
        period_s: float = DEFAULT_PERIOD_S,
        work_weight: float = WORK_WEIGHT_MM2_S_PER_J,
        sensitivity: float | Sequence[float] = 1.0,
    ) -> None:
        self.cohort = load_patients(patient)
        config = _config(action, sensitivity)
        self.sim = SimBatch(1, Action(action), duration_s, period_s, work_weight, config)
        self.observation_space = _observation_space()
        self.action_space = _action_space(Action(action), config)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        cohort = self.cohort
        if options and "patient" in options:
            cohort = load_patients(str(options["patient"]))
        session_seed = _seed_of(self.np_random) if seed is None else seed
        pick = np.random.default_rng([session_seed, 2]).integers(len(cohort))
        obs = self.sim.reset([cohort[pick]], session_seed)
        return obs[0], {"patient": cohort[pick].name, "seed": session_seed}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, reward, ended = self.sim.step(np.asarray(action, dtype=float).reshape(1, N_FINGERS))
        return obs[0], float(reward[0]), False, ended, {"t_s": self.sim.k * self.sim.period_s}

    def summary(self) -> Summary:
        """The episode so far as ``amadeo run --json``'s summary."""
        return self.sim.summary(0)


class AmadeoVectorEnv(VectorEnv[np.ndarray, np.ndarray, np.ndarray]):
    """``num_envs`` sessions in one batch of the emulator (``gymnasium.make_vec``).
    Each session's patient is drawn from ``patient`` (a preset, a file or a cohort);
    all episodes end together, and the next ``step`` starts the next batch
    (``AutoresetMode.NEXT_STEP``: its observations, rewards 0)."""

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 256,
        patient: str = "moderate",
        action: Action | str = Action.FORCE,
        duration_s: float = 60.0,
        period_s: float = DEFAULT_PERIOD_S,
        work_weight: float = WORK_WEIGHT_MM2_S_PER_J,
        sensitivity: float | Sequence[float] = 1.0,
    ) -> None:
        self.num_envs = num_envs
        self.cohort = load_patients(patient)
        config = _config(action, sensitivity)
        self.sim = SimBatch(num_envs, Action(action), duration_s, period_s, work_weight, config)
        self.single_observation_space = _observation_space()
        self.single_action_space = _action_space(Action(action), config)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._rng = np.random.default_rng()
        self._ended = False

    def _start(
        self, seed: int, cohort: list[PatientParams] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        cohort = self.cohort if cohort is None else cohort
        picks = np.random.default_rng([seed, 2]).integers(len(cohort), size=self.num_envs)
        obs = self.sim.reset([cohort[i] for i in picks], seed)
        self._ended = False
        return obs, {"patient": np.array([cohort[i].name for i in picks]), "seed": seed}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """The batch's seed (as ``amadeo batch --seed``), or one drawn from the last;
        ``options={"patient": ...}``: this batch's patients (the next batches draw from
        the environment's own again)."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        cohort = None
        if options and "patient" in options:
            cohort = load_patients(str(options["patient"]))
        return self._start(_seed_of(self._rng) if seed is None else seed, cohort)

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        n = self.num_envs
        if self._ended:  # next-step autoreset: the new batch's first observation
            obs, info = self._start(_seed_of(self._rng))
            zeros = np.zeros(n, dtype=bool)
            return obs, np.zeros(n), zeros, zeros.copy(), info
        obs, reward, ended = self.sim.step(actions)
        self._ended = ended
        truncated = np.full(n, ended)
        return obs, reward, np.zeros(n, dtype=bool), truncated, {}

    def summary(self, session: int) -> Summary:
        return self.sim.summary(session)


gym.register(
    id=ENV_ID,
    entry_point=f"{__name__}:AmadeoEnv",
    vector_entry_point=f"{__name__}:AmadeoVectorEnv",
)
