"""A researcher's policy in a session (``--controller python:module:factory``): refused
in one line when it cannot run; late, wrong or failing answers counted and held while
the loop runs on; absurd values held; the same in ``batch`` and ``compare``."""

from __future__ import annotations

import importlib
import json
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from amadeo_console.core.protocol import N_FINGERS, Mode
from amadeo_console.tui.runner import ProcessRunner
from amadeo_console.tui.sessions import SessionRequest, SetupError, build_session, policy_runner
from tests.test_bad_files import run_cli, run_process
from tests.test_runner import run_to_its_end

POLICIES = '''
import os
import pathlib
import time
import numpy as np

GATE = pathlib.Path(__file__).with_suffix(".gate")
"""What a ``late`` policy waits for, on its late calls: this file (the test makes it;
the policy runs in a process of its own on a device)."""

class Counting:
    """pid's assistance would be better; zeros are enough here. Misbehaves on the calls
    ``bad`` names (the probe makes the first six; on a device, in the policy's own
    process, on a policy of its own)."""

    def __init__(self, bad=(), how="sleep", value=0.0):
        self.calls, self.bad, self.how, self.value = 0, set(bad), how, value

    def __call__(self, obs):
        self.calls += 1
        if self.calls in self.bad:
            if self.how == "sleep":
                time.sleep(0.05)
            elif self.how == "long":
                time.sleep(0.3)
            elif self.how == "wait":
                deadline = time.monotonic() + 10.0
                while not GATE.exists() and time.monotonic() < deadline:
                    time.sleep(0.0005)
            elif self.how == "hog":
                pow(7, 1_000_000)  # a C call that keeps Python's lock, about 0.25 s
            elif self.how == "exit":
                os._exit(3)
            elif self.how == "overflow":
                return [10**400] * 5
            elif self.how == "raise":
                raise RuntimeError("boom")
            elif self.how == "shape":
                return np.zeros(4)
        assert obs.shape == (5, 6)
        return np.full(5, self.value)

def zeros():
    return Counting()

def late():
    return Counting(bad=range(40, 43), how="wait")

def sleepy():
    return Counting(bad=range(40, 43), how="sleep")

def failing():
    return Counting(bad=range(40, 43), how="raise")

def late_at_end():
    return Counting(bad=range(95, 200), how="long")

def hog():
    return Counting(bad={40}, how="hog")

def dying():
    return Counting(bad={40}, how="exit")

def ragged():
    return lambda obs: [1.0, [2.0, 3.0]]

def overflowing():
    return Counting(bad=range(40, 43), how="overflow")

def overflowing_at_once():
    return lambda obs: [10**400] * 5

class Batched:
    batched = True

    def __call__(self, obs):
        return np.zeros(5)  # one session's answer, whatever the batch

def batched_wrong():
    return Batched()

def misshapen():
    return Counting(bad=range(40, 43), how="shape")

def nan():
    return Counting(value=float("nan"))

def huge():
    return Counting(value=1e9)

def slow():
    return Counting(bad=range(1, 100), how="sleep")

def wrong_shape():
    return lambda obs: np.zeros(3)

def not_callable():
    return 42

def broken_factory():
    raise KeyError("weights")

def offset_policy():
    p = Counting(value=1.0)
    p.action = "offset"
    return p

def bad_action():
    p = Counting()
    p.action = "torque"
    return p
'''


MODULE = "amadeo_test_policies"
PID_POLICY = "python:amadeo_console.core.policy:pid_assistance"
"""The policy that answers pid's own assistance."""


@pytest.fixture(scope="module")
def policies(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """The policies, as a file and (for the sessions run here) a module, ``MODULE``."""
    folder = tmp_path_factory.mktemp("policies")
    path = folder / f"{MODULE}.py"
    path.write_text(textwrap.dedent(POLICIES), encoding="utf-8")
    path.with_suffix(".gate").unlink(missing_ok=True)
    sys.path.insert(0, str(folder))
    yield path
    sys.path.remove(str(folder))
    sys.modules.pop(MODULE, None)


def spec(path: Path, factory: str) -> str:
    return f"python:{path}:{factory}"


def run_steps(  # noqa: ANN201
    controller: str,
    duration_s: float = 1.0,
    open_after: int | None = None,
    realtime: bool = False,
    device: str = "sim",
):
    """A session's records; ``realtime``: its policy answers as on a device's clock
    (``PolicyRunner`` with its process, on the sim device); ``open_after``: open the late
    policy's gate once that many periods were held."""
    session, _ = build_session(
        SessionRequest(
            device=device, patient="moderate", controller=controller, duration_s=duration_s
        )
    )
    if realtime and session.policy is not None and not session.policy.realtime:
        session.policy.close()
        session.policy = policy_runner(controller, 1, session.period_s, realtime=True)
    records = []
    for record in session.steps():
        records.append(record)
        held = sum(r.command.mode == Mode.IDLE for r in records)
        if open_after is not None and held == open_after:
            importlib.import_module(MODULE).GATE.touch()
    return session, records


@pytest.mark.parametrize(
    ("factory", "message"),
    [
        ("nothing_here", "has no function 'nothing_here'"),
        ("not_callable", "returned no callable"),
        ("broken_factory", "broken_factory() failed: 'weights'"),
        ("wrong_shape", "returned (3,), not 5 numbers"),
        ("slow", "more than its 5 ms (half the 10 ms period)"),
        ("bad_action", "its action must be one of force, offset"),
        ("ragged", "returned a ragged list, not 5 numbers"),
        ("overflowing_at_once", "failed on a sample observation: OverflowError"),
    ],
)
def test_a_policy_that_cannot_run_is_refused_in_one_line(
    policies: Path, factory: str, message: str
) -> None:
    cases = [
        [cmd, option, spec(policies, factory), *extra]
        for cmd, option, extra in (
            ("run", "--controller", ["--duration", "0.1", "--no-record"]),
            ("batch", "--controller", ["--patients", "mild", "--duration", "0.1"]),
            ("compare", "--controllers", ["--patients", "mild", "--seeds", "2"]),
            ("console", "--controller", ["--duration", "1", "--no-record"]),
        )
    ]
    for res in run_cli(cases):
        assert res.code == 2, res.stderr
        assert message in res.stderr
        assert res.stderr.startswith("error: ") and "policy 'python:" in res.stderr
        assert "Traceback" not in res.stderr
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr


def test_a_module_that_does_not_load_is_one_line() -> None:
    for controller, message in (
        ("python:no_such_module_here:policy", "does not load: ModuleNotFoundError"),
        ("python:/no/such/file.py:policy", "no such file"),
        ("python:justaname", "use python:module:factory"),
    ):
        (res,) = run_cli([["run", "--controller", controller, "--no-record"]])
        assert res.code == 2 and message in res.stderr, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(
    ("factory", "count"),
    [
        ("late", "policy_late"),
        ("failing", "policy_errors"),
        ("misshapen", "policy_rejected"),
        ("overflowing", "policy_errors"),
    ],
)
def test_a_late_wrong_or_failing_answer_is_counted_and_held(
    policies: Path, factory: str, count: str
) -> None:
    """Calls 40-42 of the policy misbehave (the session's periods 34-36: its process
    loads a policy of its own and probes it with six calls; the late one waits until 10
    periods were held): each period it did not answer rightly in time is counted and
    its command is IDLE, and the session runs every period."""
    session, records = run_steps(f"python:{MODULE}:{factory}", 3.0, 10, realtime=True)
    assert len(records) == 300
    counts = session.summary().safety
    idle = [r.t for r in records if r.command.mode == Mode.IDLE]
    late_or_wrong = sum(
        counts.get(k, 0) for k in ("policy_late", "policy_errors", "policy_rejected")
    )
    assert counts[count] >= (10 if factory == "late" else 3)
    assert late_or_wrong == len(idle)
    assert idle[0] == pytest.approx(0.33)  # the 34th period
    assert any(r.command.mode == Mode.ACTIVE for r in records if r.t > idle[-1])
    kinds = [e["event"] for e in session.summary().events]
    assert kinds.count("policy_held") == 1


def test_in_a_simulation_a_slow_answer_is_counted_and_used(policies: Path) -> None:
    """A simulation waits for the answer: the figures are those of the same policy
    answering at once, and the slow calls are counted."""
    slow, records = run_steps(spec(policies, "sleepy"))
    fast, _ = run_steps(spec(policies, "zeros"))
    counts = slow.summary().safety
    assert counts["policy_slow"] == 3 and "policy_late" not in counts
    assert all(r.command.mode == Mode.ACTIVE for r in records)
    assert slow.summary().to_json()["fingers"] == fast.summary().to_json()["fingers"]


def test_on_a_device_a_sleeping_policy_is_held_and_the_loop_runs_on(policies: Path) -> None:
    """The bundled emulator, in real time over UDP: calls 40-42 sleep 50 ms, five
    periods each; the loop holds those periods (IDLE) and runs every period."""
    session, records = run_steps(spec(policies, "sleepy"), 2.0, device="emulator")
    counts = session.summary().safety
    idle = sum(r.command.mode == Mode.IDLE for r in records)
    assert counts["policy_late"] >= 3
    assert idle >= counts["policy_late"]
    assert session.steps_done == len(records) >= 190
    assert session.ended is None


def test_a_good_policy_is_never_held(policies: Path) -> None:
    session, records = run_steps(spec(policies, "zeros"))
    counts = session.summary().safety
    assert counts["policy_calls"] == 100
    assert counts["policy_slow"] == counts["policy_errors"] == counts["policy_rejected"] == 0
    assert all(r.command.mode == Mode.ACTIVE for r in records)


@pytest.mark.parametrize("factory", ["nan", "huge"])
def test_absurd_values_from_a_session_policy_are_held(policies: Path, factory: str) -> None:
    session, records = run_steps(spec(policies, factory), 0.5)
    safety = session.summary().safety
    limit = session.config.safety.max_force_n / session.config.safety.servo_stiffness_n_per_mm
    for r in records:
        offset = np.asarray(r.command.position_setpoint) - np.asarray(r.state.position)
        assert np.isfinite(offset).all() and (np.abs(offset) <= limit + 1e-9).all()
    events = {e["event"] for e in session.summary().events}
    if factory == "nan":
        assert events == {"nan_recovery"}
    else:  # 1e9 N: pushed as far as the force limit lets, all but the first periods
        assert safety["force_clamps"] > 0
        pushed = [np.asarray(r.command.position_setpoint) - np.asarray(r.state.position)
                  for r in records]  # fmt: skip
        assert np.isclose(pushed, limit).mean() > 0.9


def test_an_offset_policy_pushes_the_fingers_ahead(policies: Path) -> None:
    """A constant +1 mm offset: every setpoint leads its finger toward grasp."""
    session, records = run_steps(spec(policies, "offset_policy"), 0.5)
    assert session.config.action == "offset"
    for r in records[1:]:
        lead = np.asarray(r.command.position_setpoint) - np.asarray(r.state.position)
        assert (lead > 0.5).all()


def test_a_setup_error_names_the_policy(policies: Path) -> None:
    with pytest.raises(SetupError, match="half the 10 ms period"):
        build_session(SessionRequest(controller=spec(policies, "slow"), duration_s=0.1))


def test_batch_and_compare_take_a_policy(policies: Path) -> None:
    """The pid-reproducing policy in ``batch`` and ``compare`` gives pid's figures."""
    batch, compare = run_cli(
        [
            ["batch", "--controller", PID_POLICY, "--patients", "mild,severe", "--duration", "1",
             "--json"],
            ["compare", "--controllers", f"{PID_POLICY},pid", "--baseline", "pid", "--patients",
             "mild", "--seeds", "3", "--duration", "1", "--json"],
        ]
    )  # fmt: skip
    assert batch.code == 0 and compare.code == 0, batch.stderr + compare.stderr
    sessions = json.loads(batch.stdout)
    assert [s["controller"] for s in sessions] == [PID_POLICY, PID_POLICY]
    assert all(s["safety"]["policy_calls"] == 100 for s in sessions)
    rows = json.loads(compare.stdout)["results"]
    for row in rows:
        if row["controller"] == PID_POLICY:
            assert row["difference"]["mean"] == 0.0
    assert len(rows) == 2 * 5


def test_the_observation_is_what_the_controller_takes() -> None:
    """The observation's velocity, position and force are the period's inputs, and the
    target is the controller's aim."""
    session, _ = build_session(SessionRequest(controller=PID_POLICY))
    loop = session.loop
    zeros, force = np.zeros(N_FINGERS), np.linspace(-1.0, 3.0, N_FINGERS)
    loop.command(0.49, np.full(N_FINGERS, 10.0), force, None, zeros)
    position = np.linspace(10.0, 30.0, N_FINGERS)
    obs = loop.observe(0.5, position, force)[0]
    _, internals = loop.command(0.5, position, force, None, zeros)
    np.testing.assert_array_equal(obs[:, 0], position)
    np.testing.assert_array_equal(obs[:, 1], internals.velocity_mm_s)
    assert (obs[:, 1][1:] > 0).all()  # it moved
    np.testing.assert_array_equal(obs[:, 2], force)
    aim = 0.5 + loop.controller.lead_s
    x_ref, v_ref = loop.controller.reference(aim)
    np.testing.assert_array_equal(obs[:, 3], x_ref)
    np.testing.assert_array_equal(obs[:, 4], v_ref)
    cycle = session.config.exercise.cycle_s
    np.testing.assert_allclose(obs[:, 5], (aim / cycle) % 1.0, rtol=1e-12)
    assert session.policy is not None
    session.policy.close()


def session_of(req: SessionRequest) -> object:
    return build_session(req)[0]


def test_the_console_s_session_process_runs_a_policy_on_the_emulator() -> None:
    """The console's path: its session process builds the session with the policy,
    which answers from a process of its own while the session runs the emulator over
    UDP; the summary names it and counts its calls."""
    req = SessionRequest(device="emulator", patient="mild", duration_s=1.0, controller=PID_POLICY)
    runner = ProcessRunner(session_of, req, realtime=True)
    try:
        run_to_its_end(runner)
    finally:
        runner.stop()
    summary = runner.summary
    assert summary is not None and summary.controller == PID_POLICY
    assert summary.safety["policy_calls"] > 50
    assert summary.safety["policy_errors"] == summary.safety["policy_rejected"] == 0


def test_on_a_device_a_policy_that_keeps_python_s_lock_does_not_stall_the_loop(
    policies: Path,
) -> None:
    """Call 40 keeps Python's lock about 0.25 s in a C call; in its own process it
    cannot hold up the loop, which holds those periods and runs on over UDP (a thread
    would have stopped the loop, and the emulator's watchdog latched SAFE)."""
    session, records = run_steps(spec(policies, "hog"), 2.0, device="emulator")
    counts = session.summary().safety
    idle = [r.t for r in records if r.command.mode == Mode.IDLE]
    assert counts["policy_late"] >= 10 and len(idle) == counts["policy_late"]
    assert session.steps_done == len(records) >= 190 and session.ended is None
    assert not any(r.state.safe for r in records)
    assert any(r.command.mode == Mode.ACTIVE for r in records if r.t > idle[-1])


def test_a_policy_process_that_dies_holds_every_period_after(policies: Path) -> None:
    """Its process ends (``os._exit(3)``) at call 40, the session's 34th period."""
    session, records = run_steps(spec(policies, "dying"), 1.0, realtime=True)
    counts = session.summary().safety
    held = [r for r in records if r.command.mode == Mode.IDLE]
    assert len(records) == 100 and len(held) == 67  # periods 34-100
    # Late until its end reaches the pipe (the kernel frees its memory first), then
    # failed: every period after, with the loop running on.
    assert counts["policy_late"] + counts["policy_errors"] == 67
    assert counts["policy_errors"] >= 1 and counts["policy_calls"] == 34
    assert session.policy is not None
    assert session.policy._gone in (
        "the policy's process ended",
        "the policy's process ended (exit code 3)",
    )


def test_the_policy_s_process_ends_with_its_session(policies: Path) -> None:
    session, _ = run_steps(spec(policies, "zeros"), 0.2, realtime=True)
    assert session.policy is not None and not session.policy._process.is_alive()


def test_in_a_simulation_a_wrong_answer_ends_the_run_in_one_line(policies: Path) -> None:
    cases = [
        ["run", "--controller", spec(policies, "failing"), "--duration", "1", "--no-record"],
        ["batch", "--controller", spec(policies, "misshapen"), "--patients", "mild",
         "--duration", "1"],
        ["batch", "--controller", spec(policies, "batched_wrong"), "--patients",
         "mild,severe", "--duration", "1"],
    ]  # fmt: skip
    failing, misshapen, batched = run_cli(cases)
    for res in (failing, misshapen, batched):
        assert res.code == 2 and res.stderr.startswith("error: policy 'python:"), res.stderr
        assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    assert "failed: RuntimeError: boom" in failing.stderr
    assert "not 5 numbers a session" in misshapen.stderr
    assert "not 5 numbers (one per finger) for each of 2 sessions" in batched.stderr


def test_a_policy_file_with_a_dataclass_loads(tmp_path: Path) -> None:
    path = tmp_path / "dataclass_policy.py"
    path.write_text(
        "from __future__ import annotations\n"
        "from dataclasses import dataclass\n"
        "import numpy as np\n\n"
        "@dataclass\n"
        "class Gain:\n"
        "    k: float = 0.0\n\n"
        "    def __call__(self, obs: np.ndarray) -> np.ndarray:\n"
        "        return self.k * (obs[:, 3] - obs[:, 0])\n\n"
        "def policy() -> Gain:\n"
        "    return Gain(0.1)\n",
        encoding="utf-8",
    )
    session, records = run_steps(f"python:{path}:policy", 0.2)
    assert len(records) == 20 and session.summary().safety["policy_calls"] == 20


def test_the_rlnn_s_ablation_flags_are_refused_with_a_policy() -> None:
    cases = [["run", "--controller", PID_POLICY, *flag, "--no-record"] for flag in
             (["--frozen"], ["--zero-weights"], ["--estimate", "persistence"])]  # fmt: skip
    for res, flag in zip(run_cli(cases), ("--frozen", "--zero-weights", "--estimate"), strict=True):
        assert res.code == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert f"{flag}" in res.stderr and "is for the RLNN's controllers" in res.stderr


def test_a_policy_still_answering_at_the_end_leaves_no_traceback(policies: Path) -> None:
    """The session ends while its policy's process sleeps on a late call: the answer it
    then sends goes nowhere, quietly."""
    res = run_process(
        ["run", "--device", "emulator", "--controller", spec(policies, "late_at_end"),
         "--duration", "1", "--no-record"]
    )  # fmt: skip
    assert res.code == 0, res.stderr
    assert "Traceback" not in res.stderr and "Error" not in res.stderr, res.stderr


def test_compare_s_table_shows_a_policy_s_whole_name() -> None:
    """At 80 columns the name folds over lines rather than end in an ellipsis (two
    policies would otherwise look the same)."""
    (res,) = run_cli([["compare", "--controllers", f"{PID_POLICY},pid", "--patients", "mild",
                       "--seeds", "2", "--duration", "0.5"]])  # fmt: skip
    assert res.code == 0, res.stderr
    cells = [line.split("│")[2].strip() for line in res.stdout.splitlines()
             if line.startswith("│") and line.count("│") >= 6]  # fmt: skip
    assert PID_POLICY in "".join(cells) and "…" not in "".join(cells)
