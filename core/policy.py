"""A researcher's own policy in a session: ``--controller python:module:factory``.

A policy is any callable from an observation (``OBSERVATION``, per finger: (5, 6)) to
an action (per finger: (5,)); ``module:factory`` names a function that returns it
(``module`` importable, or a ``.py`` file). The callable says what its action is with
an ``action`` attribute (``"force"``, the default, or ``"offset"``:
``core.choices.Action``); with ``batched = True`` it is called once a period for
every session of a batch, (sessions, 5, 6) to (sessions, 5). The action runs over
``pid``'s force loop (``ControllerConfig.action``), and the safety stage comes after
it, as after every controller.

On a device the control loop never waits on a policy longer than its budget, half the
period (``PolicyRunner``): the policy answers from a thread of its own, and a period
it does not answer in time (``late``), answers with the wrong shape (``rejected``) or
with an exception (``errors``) is counted and held (IDLE commands) while the session
runs on. A simulation (``sim``, ``batch``, ``compare``) waits for every answer, so that
its figures do not depend on the machine's speed, and counts those over budget
(``slow``).
``load_policy`` refuses, with one line (``PolicyError``), a policy that does not load;
``probe`` one that answers a sample observation with the wrong shape or too slowly.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from amadeo_console.core.choices import Action
from amadeo_console.core.protocol import (
    MEASURED_POSITION_RANGE_MM,
    N_FINGERS,
    POSITION_MAX_MM,
    POSITION_MIN_MM,
)

PREFIX = "python:"
"""How ``--controller`` names a policy: ``python:module:factory``."""

OBSERVATION = (
    ("position_mm", MEASURED_POSITION_RANGE_MM[0], MEASURED_POSITION_RANGE_MM[1]),
    ("velocity_mm_s", -1000.0, 1000.0),
    ("force_n", -100.0, 100.0),
    ("target_mm", POSITION_MIN_MM, POSITION_MAX_MM),
    ("target_velocity_mm_s", -1000.0, 1000.0),
    ("phase", 0.0, 1.0),
)
"""An observation's columns, per finger, with their bounds (values beyond are clipped to
them): the measured position (the last finite one where it is not), the filtered
velocity and the measured force (the finger's on the slide, + toward grasp), as the
controller takes them; the exercise's target and its velocity at the controller's aim
(the period's time plus its lead, 15 ms at 10 ms); where the aim is in the
grasp/release cycle, 0-1."""
OBS_LOW = np.array([low for _, low, _ in OBSERVATION])
OBS_HIGH = np.array([high for _, _, high in OBSERVATION])
BUDGET_OF_PERIOD = 0.5
"""A policy answers within this share of the period, or its period is held."""
SWITCH_INTERVAL_S = 0.0005
"""While a policy runs, the interpreter hands the processor between threads this often
(``sys.setswitchinterval``; Python's default is 5 ms, half a period): the policy's
thread then answers, and the loop's wakes at its deadline, within it."""


class PolicyError(ValueError):
    """A policy that cannot run (one line: it does not load, or answers wrongly)."""


@dataclass(frozen=True)
class Policy:
    spec: str
    """``python:module:factory``."""
    act: Callable[[np.ndarray], object]
    action: Action
    batched: bool


def is_policy(spec: str) -> bool:
    return str(spec).startswith(PREFIX)


def clip_observation(obs: np.ndarray) -> np.ndarray:
    """``obs`` (..., 6) within ``OBSERVATION``'s bounds, in place; returns it."""
    np.clip(obs, OBS_LOW, OBS_HIGH, out=obs)
    return obs


def _module(name: str) -> object:
    if name.endswith(".py"):
        path = Path(name)
        if not path.is_file():
            raise PolicyError(f"policy {name!r}: no such file")
        spec = importlib.util.spec_from_file_location(f"amadeo_policy_{path.stem}", path)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    if "" not in sys.path and str(Path.cwd()) not in sys.path:
        sys.path.insert(0, str(Path.cwd()))  # a module beside the user, as python -m finds
    return importlib.import_module(name)


def load_policy(spec: str) -> Policy:
    """The policy ``python:module:factory`` names: a new ``factory()`` callable each
    call (a session's own). A PolicyError names what is wrong, in one line."""
    body = spec[len(PREFIX) :] if is_policy(spec) else spec
    where, sep, factory_name = body.rpartition(":")
    if not sep or not where or not factory_name:
        raise PolicyError(f"policy {spec!r}: use python:module:factory")
    try:
        module = _module(where)
    except PolicyError:
        raise
    except Exception as exc:  # noqa: BLE001 - the user's module: any error, one line
        raise PolicyError(f"policy {spec!r} does not load: {type(exc).__name__}: {exc}") from None
    factory = getattr(module, factory_name, None)
    if not callable(factory):
        raise PolicyError(f"policy {spec!r}: the module has no function {factory_name!r}")
    try:
        act = factory()
    except Exception as exc:  # noqa: BLE001
        raise PolicyError(f"policy {spec!r}: {factory_name}() failed: {exc}") from None
    if not callable(act):
        raise PolicyError(f"policy {spec!r}: {factory_name}() returned no callable")
    try:
        action = Action(getattr(act, "action", Action.FORCE))
    except ValueError:
        known = ", ".join(a.value for a in Action)
        raise PolicyError(f"policy {spec!r}: its action must be one of {known}") from None
    return Policy(spec, act, action, bool(getattr(act, "batched", False)))


@functools.cache
def policy_action(spec: str) -> Action:
    """What the policy ``spec`` names commands (``load_policy``'s, once a spec)."""
    return load_policy(spec).action


def sample_observation(n_sessions: int = 1) -> np.ndarray:
    """A plausible observation (every finger at rest at the exercise's start), for
    ``probe``: (sessions, 5, 6)."""
    one = np.array([10.0, 0.0, 0.0, 10.0, 0.0, 0.0])
    return np.tile(one, (n_sessions, N_FINGERS, 1))


def action_of(raw: object, sessions: int) -> np.ndarray | None:
    """A policy's answer as a float array (sessions, 5), or None if it is not one."""
    try:
        a = np.asarray(raw, dtype=float)
    except (TypeError, ValueError):
        return None
    if a.shape == (N_FINGERS,) and sessions == 1:
        a = a[None, :]
    return a if a.shape == (sessions, N_FINGERS) else None


class PolicyRunner:
    """Calls a policy each period: ``act`` returns the period's action and the sessions
    it holds. An answer of the wrong shape, or an exception, holds the sessions it
    concerns. Each is counted (``counts``), with every call.

    ``realtime`` (a device's session): the policy answers from a thread of its own
    and the loop waits at most ``budget_s`` (``BUDGET_OF_PERIOD`` of the period); a
    period it did not answer in time, or while it was still busy with an earlier one,
    is held (``policy_late``). Otherwise (a simulation, whose time is not the wall
    clock's): the policy is called directly and its answer always used, so that a
    simulation gives the same figures however fast the machine; a call that took
    longer than the budget (half a period per session) is counted
    (``policy_slow``)."""

    def __init__(
        self, policy: Policy, n_sessions: int, period_s: float, realtime: bool = True
    ) -> None:
        self.policy = policy
        self.n_sessions = n_sessions
        self.realtime = realtime
        self.budget_s = BUDGET_OF_PERIOD * period_s * (1 if realtime else n_sessions)
        late = "policy_late" if realtime else "policy_slow"
        self.counts = {"policy_calls": 0, late: 0, "policy_rejected": 0, "policy_errors": 0}
        self.first_problem: str | None = None
        """The first late, slow, rejected or failed period's one-line description."""
        self._go = threading.Event()
        self._done = threading.Event()
        self._busy = False
        self._closed = False
        self._obs = np.zeros((n_sessions, N_FINGERS, len(OBSERVATION)))
        self._answers: list[object] = []
        self._failure: BaseException | None = None
        self._switch = sys.getswitchinterval()
        if realtime:
            sys.setswitchinterval(min(self._switch, SWITCH_INTERVAL_S))
            self._thread = threading.Thread(target=self._serve, name="amadeo-policy", daemon=True)
            self._thread.start()

    def _answer(self, obs: np.ndarray) -> None:
        """The policy's answers to ``obs`` (or its exception), kept for ``_actions``."""
        act = self.policy.act
        try:
            self._answers = [act(obs)] if self.policy.batched else [act(o) for o in obs]
            self._failure = None
        except Exception as exc:  # noqa: BLE001 - the user's code: counted, held
            self._answers, self._failure = [], exc

    def _serve(self) -> None:
        while True:
            self._go.wait()
            self._go.clear()
            if self._closed:
                return
            self._answer(self._obs)
            self._done.set()

    def _problem(self, kind: str, text: str) -> None:
        self.counts[kind] += 1
        if self.first_problem is None:
            self.first_problem = text

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The action of every finger (sessions × 5, flat; zeros where held) for the
        observation (sessions, 5, 6), and the sessions held (None: none)."""
        n = self.n_sessions
        action = np.zeros(n * N_FINGERS)
        held = np.ones(n, dtype=bool)
        ms = f"{self.budget_s * 1e3:g} ms"
        if not self.realtime:
            self.counts["policy_calls"] += 1
            start = time.perf_counter()
            self._answer(obs)
            if time.perf_counter() - start > self.budget_s:
                self._problem("policy_slow", f"the policy took more than {ms} to answer")
            return self._actions(action, held)
        if self._busy and not self._done.is_set():
            self._problem("policy_late", "the policy was still busy with an earlier period")
            return action, held
        self.counts["policy_calls"] += 1
        self._busy = True
        self._obs = obs
        self._done.clear()
        self._go.set()
        if not self._done.wait(self.budget_s):
            self._problem("policy_late", f"the policy did not answer within {ms}")
            return action, held
        self._busy = False
        return self._actions(action, held)

    def _actions(
        self, action: np.ndarray, held: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The answers into ``action``; the sessions without a usable one stay held."""
        n = self.n_sessions
        if self._failure is not None:
            exc = self._failure
            self._problem("policy_errors", f"the policy failed: {type(exc).__name__}: {exc}")
            return action, held
        if self.policy.batched:
            got = action_of(self._answers[0], n)
            per_session = [None] * n if got is None else list(got)
        else:
            per_session = [action_of(a, 1) for a in self._answers]
        for s, a in enumerate(per_session):
            if a is None:
                self._problem(
                    "policy_rejected", f"the policy's action is not {N_FINGERS} numbers a session"
                )
                continue
            action[s * N_FINGERS : (s + 1) * N_FINGERS] = a.reshape(-1)
            held[s] = False
        return action, (held if held.any() else None)

    def close(self) -> None:
        """Stop the policy's thread (it ends once a call in progress returns)."""
        if not self._closed:
            self._closed = True
            if self.realtime:
                self._go.set()
                sys.setswitchinterval(self._switch)


def probe(policy: Policy, period_s: float, calls: int = 5) -> None:
    """Call ``policy`` on a sample observation, once to warm it up and ``calls`` times
    timed; a PolicyError (one line) if it fails, answers with the wrong shape, or its
    median answer takes longer than its budget (half the period)."""
    budget = BUDGET_OF_PERIOD * period_s
    obs = sample_observation(1)
    took = []
    for _ in range(calls + 1):
        start = time.perf_counter()
        try:
            raw = policy.act(obs if policy.batched else obs[0])
        except Exception as exc:  # noqa: BLE001
            raise PolicyError(
                f"policy {policy.spec!r} failed on a sample observation: "
                f"{type(exc).__name__}: {exc}"
            ) from None
        took.append(time.perf_counter() - start)
        if action_of(raw, 1) is None:
            shape = np.shape(raw) if isinstance(raw, np.ndarray | list | tuple) else type(raw)
            raise PolicyError(
                f"policy {policy.spec!r} returned {shape}, not {N_FINGERS} numbers (one per finger)"
            )
    median = float(np.median(took[1:]))
    if median > budget:
        raise PolicyError(
            f"policy {policy.spec!r} takes {median * 1e3:.1f} ms to answer, more than "
            f"its {budget * 1e3:g} ms (half the {period_s * 1e3:g} ms period)"
        )


def action_bounds(action: Action, max_force_n: float, servo_n_per_mm: float) -> float:
    """The action's documented bound, ± (the safety stage limits whatever comes):
    the force limit, N, or the offset that asks it of the servo, mm."""
    return max_force_n if action == Action.FORCE else max_force_n / servo_n_per_mm


class PidAssistance:
    """``pid``'s own assist-as-needed force as a policy (``python:amadeo_console.core.
    policy:pid_assistance``): a session of it is a ``pid`` session, period for period
    (``tests/test_gym_env.py``), a baseline to start from. Batched."""

    action = Action.FORCE
    batched = True

    def __init__(self) -> None:
        from amadeo_console.core.controllers import Controller, ControllerConfig, ControllerKind

        # The AAN's constants do not depend on the period.
        ctrl = Controller(
            ControllerConfig(kind=ControllerKind.PID), 1, 0.01, np.random.default_rng(0)
        )
        self._k, self._flags = ctrl.constants, ctrl.kernel_flags

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        from amadeo_console.core.command_kernels import aan_assistance

        flat = np.ascontiguousarray(obs, dtype=float).reshape(-1, len(OBSERVATION))
        out = np.empty(flat.shape[0])
        aan_assistance(flat, self._k, self._flags, out)
        return out.reshape(np.shape(obs)[:-1])


def pid_assistance() -> PidAssistance:
    return PidAssistance()
