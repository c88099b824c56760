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
period (``PolicyRunner``): the policy answers from a process of its own, and a period
it does not answer in time (``late``), answers with the wrong shape (``rejected``) or
with an exception (``errors``) is counted and held (IDLE commands) while the session
runs on. A simulation (``sim``, ``batch``, ``compare``) waits for every answer, so that
its figures do not depend on the machine's speed, counts those over budget
(``slow``), and ends at a wrong answer or an exception.
``load_policy`` refuses, with one line (``PolicyError``), a policy that does not load;
``probe`` one that answers a sample observation with the wrong shape or too slowly.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import os
import select
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import Protocol

import numpy as np

from amadeo_console.core.choices import Action
from amadeo_console.core.protocol import (
    MEASURED_POSITION_RANGE_MM,
    N_FINGERS,
    POSITION_MAX_MM,
    POSITION_MIN_MM,
)
from amadeo_console.core.safety import SafetyConfig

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
START_TIMEOUT_S = 10.0
"""How long a device's session waits for its policy's process to have loaded it, s."""
ERROR_CHARS = 200
"""A policy's error, as counted and shown, is cut to this many characters."""
CLOSE_TIMEOUT_S = 0.5
"""How long the session's end waits for the policy's process to end before killing it."""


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
        # Registered while it runs, as an import is: dataclasses and pickle look it up.
        sys.modules[spec.name] = module
        try:
            spec.loader.exec_module(module)
        except BaseException:
            sys.modules.pop(spec.name, None)
            raise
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
        raise PolicyError(f"policy {spec!r} does not load: {one_line(exc)}") from None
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


def answers(policy: Policy, obs: np.ndarray) -> tuple[list[np.ndarray | None], str | None]:
    """The policy's action for each session of ``obs`` (sessions, 5, 6): a (5,) array,
    or None where its answer is not 5 numbers; or, if the policy (or turning its answer
    into numbers) raised, no actions and the exception in one line."""
    n = obs.shape[0]
    try:
        if policy.batched:
            got = action_of(policy.act(obs), n)
            return ([None] * n if got is None else list(got)), None
        return [_first(action_of(policy.act(o), 1)) for o in obs], None
    except Exception as exc:  # noqa: BLE001 - the user's code: counted, held
        return [], one_line(exc)


def one_line(exc: BaseException) -> str:
    """An exception as one line, of ``ERROR_CHARS`` at most."""
    text = str(exc).strip().splitlines()
    line = f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__
    return line if len(line) <= ERROR_CHARS else line[: ERROR_CHARS - 1] + "…"


def _readable(conn: Connection, timeout: float) -> bool:
    """Whether ``conn`` has something to read within ``timeout`` s, to the microsecond
    (``Connection.poll`` rounds its wait up to a whole millisecond)."""
    if os.name != "posix":
        return conn.poll(timeout)
    return bool(select.select([conn], [], [], timeout)[0])


def _first(a: np.ndarray | None) -> np.ndarray | None:
    return None if a is None else a[0]


def budget_s(period_s: float, n_sessions: int = 1) -> float:
    """How long a policy may take to answer a period of ``n_sessions`` sessions, s."""
    return BUDGET_OF_PERIOD * period_s * n_sessions


class Children(Protocol):
    """How a runner starts the policy's process and lets it go (``amadeo_tui.lifeline``:
    a child that cannot outlive this process; ``core`` imports no UI module, so the
    session's wiring hands it over)."""

    def start(
        self, target: Callable[..., None], args: tuple[object, ...], name: str, *, daemon: bool
    ) -> tuple[BaseProcess, Connection]: ...

    def release(self, conn: Connection) -> None: ...


class PolicyRunner:
    """Calls a policy each period: ``act`` returns the period's action and the sessions
    it holds. Every call is counted (``counts``), with what went wrong.

    With ``children`` (a device's session, one session): the policy answers from a
    process of its own, so that nothing it does (a C call that keeps Python's lock, a
    hang, a crash) can hold up the loop, which waits at most ``budget_s``, half the
    period. A period it did not answer in time, or while still busy with an earlier
    one, is held (``policy_late``), as is one it answered wrongly (``policy_rejected``)
    or with an exception (``policy_errors``), and every period once its process is
    gone (``policy_errors``); the loop runs on. Without (a simulation, whose time is not
    the wall clock's): the policy is called directly and its answer always used, so
    that a simulation gives the same figures however fast the machine; a call over
    budget (half a period a session) is counted (``policy_slow``), and a wrong answer
    or an exception ends the run with a PolicyError (its figures would not be the
    policy's)."""

    def __init__(
        self,
        policy: Policy,
        n_sessions: int,
        period_s: float,
        children: Children | None = None,
    ) -> None:
        self.policy = policy
        self.n_sessions = n_sessions
        self.realtime = children is not None
        self.budget_s = budget_s(period_s, 1 if self.realtime else n_sessions)
        late = "policy_late" if self.realtime else "policy_slow"
        self.counts = {"policy_calls": 0, late: 0, "policy_rejected": 0, "policy_errors": 0}
        self.first_problem: str | None = None
        """The first late, slow, rejected or failed period's one-line description."""
        self._children = children
        self._seq = 0
        self._pending: int | None = None
        """The period the policy's process is still answering (None: it is free)."""
        self._gone: str | None = None
        if children is not None:
            self._process, self._conn = children.start(
                _serve_policy, (policy.spec, period_s), "amadeo-policy", daemon=True
            )
            self._started(policy.spec)

    def _started(self, spec: str) -> None:
        """Wait for the policy's process to have loaded and probed it; a PolicyError if
        it cannot."""
        text = f"its process did not start within {START_TIMEOUT_S:g} s"
        try:
            if self._conn.poll(START_TIMEOUT_S):
                kind, text = self._conn.recv()
                if kind == "ready":
                    return
        except (EOFError, OSError):
            self._process.join(1.0)
            text = f"its process ended at its start (exit code {self._process.exitcode})"
        self.close()
        raise PolicyError(text if text.startswith("policy ") else f"policy {spec!r}: {text}")

    def _problem(self, kind: str, text: str) -> None:
        self.counts[kind] += 1
        if self.first_problem is None:
            self.first_problem = text

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The action of every finger (sessions × 5, flat; zeros where held) for the
        observation (sessions, 5, 6), and the sessions held (None: none)."""
        action = np.zeros(self.n_sessions * N_FINGERS)
        held = np.ones(self.n_sessions, dtype=bool)
        if not self.realtime:
            self.counts["policy_calls"] += 1
            start = time.perf_counter()
            per_session, failure = answers(self.policy, obs)
            if time.perf_counter() - start > self.budget_s:
                ms = f"{self.budget_s * 1e3:g} ms"
                self._problem("policy_slow", f"the policy took more than {ms} to answer")
            if failure is not None or any(a is None for a in per_session):
                raise PolicyError(f"policy {self.policy.spec!r} {_wrong(failure)}")
            return self._actions(per_session, failure, action, held)
        if self._gone is not None:
            self._problem("policy_errors", self._gone)
            return action, held
        try:
            return self._ask(obs, action, held)
        except (EOFError, OSError):
            # Not waited for: its exit code if it is known already.
            code = self._process.exitcode
            self._gone = "the policy's process ended" + (
                f" (exit code {code})" if code is not None else ""
            )
            self._problem("policy_errors", self._gone)
            return action, held

    def _ask(
        self, obs: np.ndarray, action: np.ndarray, held: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """One period through the policy's process, at most ``budget_s``."""
        conn = self._conn
        while self._pending is not None and conn.poll(0):
            if conn.recv()[0] == self._pending:  # a late answer: too late to use
                self._pending = None
        if self._pending is not None:
            self._problem("policy_late", "the policy was still busy with an earlier period")
            return action, held
        self.counts["policy_calls"] += 1
        self._seq += 1
        deadline = time.monotonic() + self.budget_s
        conn.send((self._seq, obs))
        self._pending = self._seq
        while _readable(conn, max(0.0, deadline - time.monotonic())):
            seq, per_session, failure = conn.recv()
            if seq == self._seq:
                self._pending = None
                return self._actions(per_session, failure, action, held)
        ms = f"{self.budget_s * 1e3:g} ms"
        self._problem("policy_late", f"the policy did not answer within {ms}")
        return action, held

    def _actions(
        self,
        per_session: list[np.ndarray | None],
        failure: str | None,
        action: np.ndarray,
        held: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The answers into ``action``; the sessions without a usable one stay held."""
        if failure is not None:
            self._problem("policy_errors", f"the policy failed: {failure}")
            return action, held
        for s, a in enumerate(per_session):
            if a is None:
                self._problem("policy_rejected", f"the policy {_wrong(None)}")
                continue
            action[s * N_FINGERS : (s + 1) * N_FINGERS] = a
            held[s] = False
        return action, (held if held.any() else None)

    def close(self) -> None:
        """Let the policy's process go: it ends at once, or is ended (a hung policy)."""
        children, self._children = self._children, None
        if children is None:
            return
        children.release(self._conn)
        self._process.join(CLOSE_TIMEOUT_S)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(CLOSE_TIMEOUT_S)


def _wrong(failure: str | None) -> str:
    if failure is not None:
        return f"failed: {failure}"
    return f"answered with something that is not {N_FINGERS} numbers a session"


def _serve_policy(conn: Connection, spec: str, period_s: float) -> None:
    """The policy's process: load and probe it (which warms it up, here, where it
    runs), then answer each (period, observation) until the session's end closes the
    pipe (an answer it was still working on goes nowhere)."""
    try:
        try:
            policy = load_policy(spec)
            probe(policy, period_s)
        except PolicyError as exc:
            conn.send(("failed", str(exc)))
            return
        conn.send(("ready", ""))
        while True:
            seq, obs = conn.recv()
            conn.send((seq, *answers(policy, obs)))
    except (EOFError, OSError):  # the session is over
        return


def probe(policy: Policy, period_s: float, n_sessions: int = 1, calls: int = 5) -> None:
    """Call ``policy`` on a sample observation of ``n_sessions`` sessions (one, for a
    policy that is not batched), once to warm it up and ``calls`` times timed; a
    PolicyError (one line) if it fails, answers with the wrong shape, or its median
    answer takes longer than its budget (half the period a session)."""
    n = n_sessions if policy.batched else 1
    budget = budget_s(period_s, n)
    obs = sample_observation(n)
    took = []
    for _ in range(calls + 1):
        start = time.perf_counter()
        try:
            raw = policy.act(obs if policy.batched else obs[0])
            wrong = action_of(raw, n) is None
        except Exception as exc:  # noqa: BLE001
            raise PolicyError(
                f"policy {policy.spec!r} failed on a sample observation: {one_line(exc)}"
            ) from None
        took.append(time.perf_counter() - start)
        if wrong:
            raise PolicyError(
                f"policy {policy.spec!r} returned {_shape(raw)}, not {N_FINGERS} numbers "
                "(one per finger)" + (f" for each of {n} sessions" if policy.batched else "")
            )
    median = float(np.median(took[1:]))
    if median > budget:
        raise PolicyError(
            f"policy {policy.spec!r} takes {median * 1e3:.1f} ms to answer, more than "
            f"its {budget * 1e3:g} ms (half the {period_s * 1e3:g} ms period"
            + (f" a session, {n} sessions)" if n > 1 else ")")
        )


def _shape(raw: object) -> object:
    try:
        return np.shape(raw) if isinstance(raw, np.ndarray | list | tuple) else type(raw)
    except ValueError:  # a ragged list
        return "a ragged list"


def action_bounds(action: Action, safety: SafetyConfig) -> float:
    """The action's documented bound, ± (the safety stage limits whatever comes):
    the force limit, N, or the offset that asks it of the servo, mm."""
    return safety.max_force_n if action == Action.FORCE else safety.max_offset_mm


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
