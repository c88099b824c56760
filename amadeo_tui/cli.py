"""The ``amadeo`` command line: sessions, batch simulation and the paper's experiments."""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table
from rich.text import Text

from amadeo_console.core.choices import Estimate, SafePolicy, WireProtocol
from amadeo_console.tui.config_file import (
    COMMANDS,
    ConfigError,
    config_path,
    env_var,
    environment,
    with_prefix,
)
from amadeo_console.tui.config_file import load as load_config
from amadeo_console.tui.cpus import keep_to_control, keep_to_rest
from amadeo_console.tui.defaults import DEFAULT_VARIANTS, DEVICE_HELP
from amadeo_console.tui.logs import STATUS_EVERY_S, open_log

# The rest is imported where a command needs it: ``amadeo --help`` and shell completion
# then load no numpy and no numba.
if TYPE_CHECKING:
    from amadeo_console.core.engine import Summary
    from amadeo_console.core.recording import Recording
    from amadeo_console.core.report import SessionReport
    from amadeo_console.core.rlnn import RLNN
    from amadeo_console.core.variants import Variant
    from amadeo_console.tui.compare import Comparison
    from amadeo_console.tui.experiments import EpochLog

UI_NICENESS = 10
"""How much lower than the session's the console's drawing runs (``nice``)."""

app = typer.Typer(
    help="Assist-as-needed session console for the Amadeo finger robot.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=True,
    rich_markup_mode=None,
)
out = Console()
err = Console(stderr=True)


def _version(show: bool) -> None:
    from amadeo_console.tui.sessions import software_version

    if show:
        print(f"amadeo {software_version()}")
        raise typer.Exit()


@app.callback()
def _options(
    ctx: typer.Context,
    version: Annotated[
        bool,
        typer.Option(
            "--version", callback=_version, is_eager=True, help="Print the version and exit."
        ),
    ] = False,
) -> None:
    """Assist-as-needed session console for the Amadeo finger robot."""
    if ctx.invoked_subcommand in COMMANDS:
        # The config file's values are the commands' defaults (click's default_map):
        # an AMADEO_* variable and a flag come first.
        try:
            environment()
            ctx.default_map = load_config(config_path()).default_map()
        except ConfigError as exc:
            fail(str(exc))


DeviceOption = Annotated[
    str, typer.Option(help=f"Device URL: {DEVICE_HELP}.", envvar=env_var("device"))
]
LogFileOption = Annotated[
    Path | None,
    typer.Option(
        help="Log the start, a status line a minute, failures and the end to FILE "
        "(rotated at 10 MB, 5 kept).",
        dir_okay=False,
    ),
]
PatientOption = Annotated[
    str,
    typer.Option(
        help="Preset (healthy, mild, moderate, severe, flaccid, spastic) or a .toml file."
    ),
]
PeriodOption = Annotated[
    float,
    typer.Option(help="Control period, ms (1-50).", min=1.0, max=50.0, envvar=env_var("period_ms")),
]
OutOption = Annotated[
    Path,
    typer.Option(
        "--out", help="Folder for the session's recording (.mcap).", envvar=env_var("out")
    ),
]
RecordOption = Annotated[
    bool, typer.Option("--record/--no-record", help="Record the session to MCAP.")
]
PatientIdOption = Annotated[
    str, typer.Option(help="Pseudonymous patient id stored in the recording.")
]
LslOption = Annotated[
    bool,
    typer.Option(
        "--lsl/--no-lsl",
        help="Stream positions and forces (stream 'tyroS', the lab tyroS bridge's layout) "
        "and the events ('tyroS-markers') over Lab Streaming Layer.",
        envvar=env_var("lsl"),
    ),
]
AsciiOption = Annotated[
    bool | None,
    typer.Option(
        "--ascii/--unicode",
        help="Draw with ASCII only, for a terminal without UTF-8 (default: ASCII when "
        "the terminal's encoding is not UTF-8). NO_COLOR set: monochrome.",
        show_default=False,
    ),
]


def ascii_terminal(choice: bool | None) -> bool:
    """``--ascii``/``--unicode`` as given, else whether stdout cannot take UTF-8."""
    if choice is not None:
        return choice
    return "utf" not in (getattr(sys.stdout, "encoding", None) or "").lower()


FoxgloveOption = Annotated[
    str | None,
    typer.Option(
        "--foxglove",
        help="Serve the session live to Foxglove (WebSocket) on HOST:PORT, e.g. "
        "127.0.0.1:8765 (examples/foxglove-layout.json shows it).",
        envvar=env_var("foxglove"),
    ),
]
PrefixOption = Annotated[
    str,
    typer.Option(
        help="Put before --patient-id (a site's code; ZH- makes 0042 ZH-0042).",
        envvar=env_var("patient_id_prefix"),
    ),
]
"""Options ``run`` and ``console`` share."""


ControllerOption = Annotated[
    str,
    typer.Option(
        help="rlnn (RLNN+PID), pid, emken (pid plus a force learned repetition by "
        "repetition), wolbrecht (pid plus an adaptive model of the need over the "
        "position) or constant, with modifiers: rlnn+assist (the network learns the "
        "assistance), rlnn+frozen, rlnn+zero, rlnn+persistence, rlnn+assist+binary, "
        "pid+shared (governor and hold), +governor, +no-hold...; or your own policy, "
        "python:module:factory (docs/python.md).",
    ),
]
FrozenOption = Annotated[
    bool, typer.Option("--frozen", help="rlnn: no learning (an ablation; modifier +frozen).")
]
ZeroOption = Annotated[
    bool,
    typer.Option("--zero-weights", help="rlnn: start from all-zero weights (an ablation; +zero)."),
]
EstimateOption = Annotated[
    Estimate,
    typer.Option(
        help="rlnn: the patient force the AAN uses: the network's estimate, or the last "
        "measured one (persistence, an ablation; +persistence).",
    ),
]


PATIENTS_HELP = (
    "Comma-separated presets, .toml files or cohorts (a .csv table, or generate:N:SEED; "
    "docs/python.md)."
)


def controller_variant(
    controller: str,
    frozen: bool = False,
    zero_weights: bool = False,
    estimate: Estimate = Estimate.NETWORK,
) -> Variant:
    """``--controller`` with the ablation flags as its modifiers (one-line error)."""
    from amadeo_console.core.policy import is_policy
    from amadeo_console.core.variants import Variant

    flags = (
        ("frozen", "--frozen", frozen),
        ("zero", "--zero-weights", zero_weights),
        ("persistence", "--estimate persistence", estimate == Estimate.PERSISTENCE),
    )
    extra = [name for name, _, on in flags if on]
    given = [option for _, option, on in flags if on]
    if given and is_policy(controller):
        fail(f"--controller: {given[0]} is for the RLNN's controllers, not a policy")
    try:
        return Variant.parse("+".join([controller, *extra]))
    except ValueError as exc:
        fail(f"--controller: {exc}")
        raise  # not reached: fail exits


class ModeName(StrEnum):
    active = "active"
    passive = "passive"


def plot_width() -> int:
    """Plot columns that fit the terminal (80 columns when not a terminal)."""
    return max(30, min(100, out.width - 1))


def fail(message: str) -> None:
    err.print(f"error: {message}", highlight=False, markup=False, soft_wrap=True)
    raise typer.Exit(2)


def parse_sensitivity(text: str) -> tuple[float, ...]:
    from amadeo_console.core.protocol import N_FINGERS

    parts = [p.strip() for p in text.split(",") if p.strip()]
    if len(parts) == 1:
        parts *= N_FINGERS
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        fail(f"--sensitivity takes percentages, one or five comma-separated (got {text!r})")
    if len(values) != N_FINGERS or any(not 0 <= v <= 100 for v in values):
        fail(f"--sensitivity needs one or five values within 0-100 % (got {text!r})")
    return tuple(v / 100.0 for v in values)


def progress_bar(label: str) -> Progress:
    return Progress(
        TextColumn(label),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TimeRemainingColumn(),
        console=err,
        transient=True,
        disable=not err.is_terminal,
    )


PREPARING_AFTER_S = 2.5
"""Nothing to show after this long (the kernels compile on a machine's first run): say
so."""
PREPARING = (
    "preparing: compiling the controller on this machine's first run (10-20 s; later "
    "runs start at once), or waiting for the device"
)


@contextlib.contextmanager
def preparing_notice(after_s: float = PREPARING_AFTER_S) -> Iterator[Callable[[], None]]:
    """Yields ``started``, to call when the work shows progress; if it has not been
    called ``after_s`` after the block began, one line on stderr says what the wait
    is (the compile of a first run)."""
    shown = threading.Event()
    timer = threading.Timer(after_s, lambda: shown.is_set() or err.print(PREPARING, soft_wrap=True))
    timer.daemon = True
    timer.start()
    try:
        yield shown.set
    finally:
        shown.set()
        timer.cancel()


def summary_table(summary: Summary) -> Table:
    table = Table(
        title=f"{summary.controller} on {summary.patient}: {summary.duration_s:g} s, "
        f"{summary.steps} steps, seed {summary.seed}"
    )
    for col in (
        "finger",
        "tracking RMS (mm)",
        "mean |assist| (N)",
        "participation",
        "peak force (N)",
    ):
        table.add_column(col, justify="left" if col == "finger" else "right")
    for f in summary.fingers:
        table.add_row(
            f.name,
            f"{f.tracking_rms_mm:.2f}",
            f"{f.mean_assist_n:.2f}",
            f"{f.participation * 100:.1f} %",
            f"{f.peak_force_n:.2f}",
        )
    return table


@app.command()
def run(
    device: DeviceOption = "sim",
    patient: PatientOption = "moderate",
    controller: ControllerOption = "rlnn",
    frozen: FrozenOption = False,
    zero_weights: ZeroOption = False,
    estimate: EstimateOption = Estimate.NETWORK,
    duration: Annotated[float, typer.Option(help="Session length, s.", min=0.01)] = 60.0,
    seed: Annotated[
        int, typer.Option(help="Seed of every random thing in the session.", min=0)
    ] = 1,
    mode: Annotated[
        ModeName, typer.Option(help="active (assist-as-needed) or passive (CPM).")
    ] = ModeName.active,
    sensitivity: Annotated[
        str, typer.Option(help="Assistance per finger, %: one value or five (thumb..little).")
    ] = "100",
    period_ms: PeriodOption = 10.0,
    weights: Annotated[
        Path | None,
        typer.Option(help="Start the RLNN from weights saved by 'amadeo train' (.npz)."),
    ] = None,
    save_weights: Annotated[
        Path | None, typer.Option(help="Save the RLNN's weights at the end (.npz).")
    ] = None,
    reset: Annotated[
        bool,
        typer.Option(
            "--reset", help="Clear a SAFE or STOPPED latch left at the device, with RESET."
        ),
    ] = False,
    out_dir: OutOption = Path("sessions"),
    record: RecordOption = True,
    patient_id: PatientIdOption = "unassigned",
    patient_id_prefix: PrefixOption = "",
    lsl: LslOption = False,
    foxglove: FoxgloveOption = None,
    on_safe: Annotated[
        SafePolicy,
        typer.Option(
            help="When the device latches SAFE (its watchdog): reset (send RESET, assistance "
            "resumes) or wait (hold IDLE to the end)."
        ),
    ] = SafePolicy.RESET,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Run one rehabilitation session and print its summary per finger."""
    from amadeo_console.core.protocol import Mode
    from amadeo_console.tui.sessions import (
        SessionRequest,
        SetupError,
        attach_foxglove,
        attach_lsl,
        build_recorded_session,
    )

    req = SessionRequest(
        device=device,
        patient=patient,
        controller=controller_variant(controller, frozen, zero_weights, estimate),
        duration_s=duration,
        seed=seed,
        mode=Mode.PASSIVE if mode == ModeName.passive else Mode.ACTIVE,
        sensitivity=parse_sensitivity(sensitivity),
        period_s=period_ms / 1000.0,
        weights=weights,
        safe_policy=on_safe,
    )
    if device != "sim":
        keep_to_control()  # real time: the last CPU is the emulator's (amadeo_tui/cpus.py)
    patient_id = with_prefix(patient_id_prefix, patient_id)
    fox_bind = None if foxglove is None else parse_address(foxglove, "--foxglove")
    session = build_recorded_session(req, out_dir if record else None, patient_id)
    try:
        if lsl:
            attach_lsl(session, req, patient_id)
        if fox_bind is not None:
            url = attach_foxglove(session, fox_bind)
            err.print(f"foxglove: live on {url}", highlight=False)
    except SetupError:
        if session.recorder is not None:
            session.recorder.discard()  # nothing ran: no empty file left behind
        raise
    if reset:
        session.reset()
    with progress_bar("session") as bar, preparing_notice() as started:
        task = bar.add_task("run", total=session.n_steps)

        def progress(done: int, _total: int) -> None:
            started()
            bar.update(task, completed=done)

        summary = session.run(progress)
    if save_weights is not None:
        if session.controller.rlnn is None:
            fail("--save-weights needs --controller rlnn")
        save_npz(session.controller.rlnn, save_weights, summary.patient)
    report_session(summary, as_json, reset)


def report_session(summary: Summary, as_json: bool, reset: bool) -> None:
    """A session's summary (as JSON or a table), a warning if the device was STOPPED
    before it, and an ``error:`` line per problem (exit 1 if any)."""
    if as_json:
        print(json.dumps(summary.to_json()))
    else:
        print_summary(summary)
    if not reset and any(e["event"] == "device_stopped" and e["t_s"] == 0 for e in summary.events):
        err.print(
            "warning: the device was STOPPED (a protective stop latched before this session) "
            "and got only IDLE commands: run again with --reset to clear it",
            highlight=False,
            markup=False,
            soft_wrap=True,
        )
    problems = summary_problems(summary)
    for problem in problems:
        err.print(f"error: {problem}", highlight=False, markup=False, soft_wrap=True)
    if problems:
        raise typer.Exit(1)


def summary_problems(summary: Summary) -> list[str]:
    """What makes a session's exit code 1: it ended early, or its recording failed
    (the error says where the readable part ends)."""
    problems = [] if summary.ended is None else [f"session ended early: {summary.ended}"]
    for name, stream in (summary.streams or {}).items():
        if stream.get("failure"):
            problems.append(f"{name}: {stream['failure']}")
    rec = summary.recording
    return problems if rec is None or not rec["error"] else [*problems, str(rec["error"])]


def print_summary(summary: Summary) -> None:
    out.print(summary_table(summary))
    conv = summary.converged_s
    if conv:
        text = ", ".join("-" if c is None else f"{c:.1f} s" for c in conv)
        out.print(f"online error first stayed below its preset: {text}")
    if summary.events:
        out.print(f"events: {len(summary.events)} (first: {summary.events[0]})")
    if summary.link is not None:
        out.print(link_line(summary.link), highlight=False)
    rec = summary.recording
    if rec is not None:
        counts = rec["messages"]
        assert isinstance(counts, dict)
        line = f"recording: {rec['path']} ({sum(counts.values())} messages, {rec['bytes']} bytes"
        line += f", {rec['dropped']} dropped)" if rec["dropped"] else ")"
        out.print(line, highlight=False, markup=False, soft_wrap=True)


def link_line(link: dict[str, object]) -> str:
    rtt, react = link["round_trip_ms"], link["reaction_ms"]
    assert isinstance(rtt, dict) and isinstance(react, dict)
    rejects = sum(link["rejects"].values())  # type: ignore[attr-defined]
    return (
        f"link: {link['states_received']} states, {link['commands_sent']} commands, "
        f"loss {link['loss_pct']:.2f} %, duplicates {link['duplicates']}, late {link['late']}, "
        f"rejects {rejects}, link lost {link['losses']}x; reaction p50/p99 "
        f"{react['p50']}/{react['p99']} ms; round trip p50/p99 {rtt['p50']}/{rtt['p99']} ms"
    )


def save_npz(rlnn: RLNN, path: Path, patient: str) -> None:
    try:
        rlnn.save(path, meta={"patient": patient})
    except OSError as exc:
        fail(f"cannot write weights to {path}: {exc.strerror or exc}")


@app.command()
def batch(
    patients: Annotated[
        str, typer.Option(help=PATIENTS_HELP)
    ] = "healthy,mild,moderate,severe,flaccid",
    controller: ControllerOption = "rlnn",
    frozen: FrozenOption = False,
    zero_weights: ZeroOption = False,
    estimate: EstimateOption = Estimate.NETWORK,
    sessions: Annotated[int, typer.Option(help="Sessions per patient.", min=1, max=10000)] = 1,
    duration: Annotated[float, typer.Option(help="Session length, s.", min=0.01)] = 60.0,
    seed: Annotated[int, typer.Option(help="Seed of the batch.", min=0)] = 1,
    threads: Annotated[
        int | None,
        typer.Option(
            help="CPU threads for a batch of 40+ sessions (default: all); same results.",
            min=1,
            max=1024,
        ),
    ] = None,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print one JSON summary per session.")
    ] = False,
) -> None:
    """Run many simulated sessions at once (vectorised) and tabulate them."""
    import numpy as np

    from amadeo_console.core.controllers import ControllerConfig
    from amadeo_console.core.engine import SessionInfo
    from amadeo_console.emulator.cohort import load_patients
    from amadeo_console.tui.sessions import run_many

    names = [p.strip() for p in patients.split(",") if p.strip()]
    if not names:
        fail("--patients needs at least one patient")
    variant = controller_variant(controller, frozen, zero_weights, estimate)
    params = [p for n in names for p in load_patients(n) for _ in range(sessions)]
    config = variant.apply(ControllerConfig())
    with progress_bar(f"{len(params)} sessions") as bar, preparing_notice() as started:
        task = bar.add_task("batch", total=100)

        def progress(k: int, n: int) -> None:
            started()
            bar.update(task, completed=100 * k / n)

        result = run_many(params, config, duration, seed, progress, threads, variant.policy)
    summaries = [
        result.summary(i, SessionInfo(p.name, seed, variant.name, "sim"))
        for i, p in enumerate(params)
    ]
    if as_json:
        print(json.dumps([s.to_json() for s in summaries]))
        return
    table = Table(title=f"{variant}: {len(params)} sessions of {duration:g} s")
    for col in (
        "session",
        "patient",
        "tracking RMS (mm)",
        "mean |assist| (N)",
        "participation",
        "robot work (J)",
    ):
        table.add_column(col, justify="left" if col in ("patient",) else "right")
    for i, s in enumerate(summaries):
        f = s.fingers
        table.add_row(
            str(i),
            s.patient,
            f"{np.mean([x.tracking_rms_mm for x in f]):.2f}",
            f"{np.mean([x.mean_assist_n for x in f]):.2f}",
            f"{np.mean([x.participation for x in f]) * 100:.1f} %",
            f"{sum(x.robot_work_j for x in f):.2f}",
        )
    out.print(table)


@app.command("compare")
def compare_cmd(
    controllers: Annotated[
        str, typer.Option(help="Comma-separated controllers, with modifiers (see run).")
    ] = ",".join(DEFAULT_VARIANTS),
    patients: Annotated[str, typer.Option(help=PATIENTS_HELP)] = "mild,moderate,severe",
    baseline: Annotated[
        str, typer.Option(help="The controller the others are paired against.")
    ] = "rlnn",
    seeds: Annotated[
        int, typer.Option(help="Paired sessions per patient and controller.", min=2, max=1000)
    ] = 10,
    duration: Annotated[float, typer.Option(help="Session length, s.", min=0.1)] = 60.0,
    seed: Annotated[int, typer.Option(help="Seed of the batches.", min=0)] = 1,
    threads: Annotated[
        int | None, typer.Option(help="CPU threads (default: all); same results.", min=1)
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the results as JSON.")] = False,
    csv_path: Annotated[
        Path | None, typer.Option("--csv", help="Write every session's measures to FILE.")
    ] = None,
    dask: Annotated[
        str | None,
        typer.Option(
            help="Run the grid on a Dask cluster: a scheduler's address (tcp://host:8786) "
            "or 'local' (worker processes here); same figures.",
        ),
    ] = None,
    dask_workers: Annotated[
        int | None,
        typer.Option(help="Worker processes of --dask local (default: one a CPU).", min=1),
    ] = None,
) -> None:
    """Compare controllers over patients and paired seeds: means, 95 % intervals and
    paired differences against a baseline (* where the interval excludes zero)."""
    from amadeo_console.tui.compare import compare

    variants = [controller_variant(c.strip()) for c in controllers.split(",") if c.strip()]
    names = [p.strip() for p in patients.split(",") if p.strip()]
    if not variants or not names:
        fail("--controllers and --patients need at least one each")
    base = controller_variant(baseline)
    label = f"{len(names)} patients x {len(variants)} controllers"
    with (
        dask_client(dask, dask_workers) as client,  # reached before the progress bar
        progress_bar(label) as bar,
        preparing_notice() as started,
    ):
        task = bar.add_task("compare", total=1000)

        def progress(fraction: float) -> None:
            started()
            bar.update(task, completed=1000 * fraction)

        try:
            result = compare(
                names, variants, base, seeds, duration, seed, threads, progress, client
            )
        except ValueError as exc:  # a bad patient (PatientFileError) or controller
            fail(str(exc))
    if csv_path is not None:
        try:
            result.write_csv(csv_path)
        except OSError as exc:
            fail(f"cannot write {csv_path}: {exc}")
    if as_json:
        print(json.dumps(result.to_json()))
        return
    for patient, table in zip(result.patients, comparison_tables(result), strict=True):
        out.print(table)
        out.print(comparison_plot(result, patient), highlight=False, markup=False)


@contextlib.contextmanager
def dask_client(address: str | None, workers: int | None) -> Iterator[object | None]:
    """``--dask``'s client (None without it: the grid runs here)."""
    if address is None:
        if workers is not None:
            fail("--dask-workers needs --dask local")
        yield None
        return
    from amadeo_console.tui.dask_grid import client_for

    with client_for(address, workers) as client:
        n = len(client.scheduler_info(n_workers=-1).get("workers", {}))
        err.print(f"dask: {n} workers at {client.scheduler.address}", highlight=False)
        yield client


def comparison_plot(result: Comparison, patient: str) -> str:
    """The assist-as-needed trade-off of one patient: each session's robot work
    against its tracking RMS, a marker per controller (the first seven)."""
    from amadeo_console.tui.compare import MEASURES, ROBOT_WORK, TRACKING
    from amadeo_console.tui.termplot import MARKERS, line_plot

    rms, work = MEASURES.index(TRACKING), MEASURES.index(ROBOT_WORK)
    series = {
        v: (result.values[patient, v][:, rms], result.values[patient, v][:, work])
        for v in result.variants[: len(MARKERS)]
    }
    return line_plot(
        series,
        x_label=f"{patient}: tracking RMS (mm), one point per session",
        y_label="robot work (J)",
        width=plot_width(),
    )


def comparison_tables(result: Comparison) -> list[Table]:
    """Per patient, per measure and controller: the mean with its 95 % interval, and the
    paired difference against the baseline with its interval and p (* where the
    interval excludes zero)."""
    from amadeo_console.tui.compare import MEASURES

    tables = []
    for patient in result.patients:
        table = Table(
            title=f"{patient}: {result.seeds} paired seeds x {result.duration_s:g} s, "
            f"against {result.baseline}"
        )
        for col in ("measure", "controller", "mean [95 %]", "difference [95 %]", "p"):
            # A policy's name (python:path:factory) folds rather than lose its end.
            table.add_column(
                col,
                justify="left" if col in ("measure", "controller") else "right",
                overflow="fold" if col == "controller" else "ellipsis",
            )
        for m, measure in enumerate(MEASURES):
            label = f"{measure.name} ({measure.unit})" if measure.unit else measure.name
            for k, variant in enumerate(result.variants):
                iv = result.interval(patient, variant, m)
                diff, p = "", ""
                if variant != result.baseline:
                    d = result.difference(patient, variant, m)
                    mark = " *" if d.excludes_zero else ""
                    diff = f"{d.mean:+.3g} [{d.low:+.3g}, {d.high:+.3g}]{mark}"
                    p = f"{d.p:.2g}"
                table.add_row(
                    label if k == 0 else "",
                    variant,
                    f"{iv.mean:.3g} [{iv.low:.3g}, {iv.high:.3g}]",
                    diff,
                    p,
                    end_section=k == len(result.variants) - 1,
                )
        tables.append(table)
    return tables


@app.command("step-response")
def step_response_cmd(
    target: Annotated[float, typer.Option(help="Force step, N.", min=0.5, max=20.0)] = 10.0,
    weights: Annotated[
        Path | None,
        typer.Option(help="RLNN weights from 'amadeo train'; without, it trains first."),
    ] = None,
    epochs: Annotated[
        int, typer.Option(help="Training epochs when no --weights is given.", min=1)
    ] = 150,
    seed: Annotated[int, typer.Option(min=0)] = 1,
    csv_path: Annotated[
        Path | None, typer.Option("--csv", help="Write time_s,target_n,pid_n,rlnn_n here.")
    ] = None,
) -> None:
    """PID alone vs RLNN+PID on a force step, on the emulator (the paper's figure 8),
    with the ablations pid+shared and rlnn+persistence."""
    import numpy as np

    from amadeo_console.core.controllers import ControllerConfig
    from amadeo_console.core.protocol import N_FINGERS
    from amadeo_console.core.rlnn import RLNN
    from amadeo_console.tui.experiments import TrainConfig, step_response, train
    from amadeo_console.tui.termplot import line_plot

    config = ControllerConfig()
    if weights is not None:
        holder = RLNN(config.rlnn, N_FINGERS, 0.01, np.random.default_rng(0))
        holder.load(weights)
        trained = holder.weights()
    else:
        with progress_bar("training the RLNN") as bar:
            task = bar.add_task("train", total=epochs)
            res = train(
                config,
                TrainConfig(max_epochs=epochs, seed=seed),
                lambda log: bar.update(task, completed=log.epoch),
            )
        assert res.rig.controller.rlnn is not None
        trained = res.rig.controller.rlnn.weights()
    result = step_response(trained, config, target_n=target, seed=seed)
    table = Table(title=f"force step to {target:g} N on an isometric finger (mean of 5 fingers)")
    for col in (
        "controller",
        "rise time 10-90 % (s)",
        "overshoot (%)",
        "settling 2 % (s)",
        "steady state (N)",
    ):
        table.add_column(col, justify="left" if col == "controller" else "right")
    rows = [("PID alone", result.pid), ("RLNN+PID", result.rlnn), *result.ablations.items()]
    for name, m in rows:
        table.add_row(
            name,
            f"{m.rise_time_s:.3f}",
            f"{m.overshoot_pct:.2f}",
            f"{m.settling_time_s:.2f}",
            f"{m.final_n:.2f}",
        )
    out.print(table)
    out.print(
        line_plot(
            {
                "target": (result.time_s, result.target_n),
                "PID": (result.time_s, result.pid_n),
                "RLNN+PID": (result.time_s, result.rlnn_n),
            },
            x_label="time (s)",
            y_label="force (N)",
            width=plot_width(),
        ),
        highlight=False,
        markup=False,
    )
    if csv_path is not None:
        rows = zip(result.time_s, result.target_n, result.pid_n, result.rlnn_n, strict=True)
        try:
            with csv_path.open("w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(["time_s", "target_n", "pid_n", "rlnn_n"])
                w.writerows([f"{v:.6g}" for v in row] for row in rows)
        except OSError as exc:
            fail(f"cannot write {csv_path}: {exc.strerror or exc}")
        out.print(f"wrote {csv_path}")


def train_cmd(
    out_path: Annotated[
        Path, typer.Option("--out", help="Where to save the weights (.npz).")
    ] = Path("sessions/rlnn_weights.npz"),
    max_epochs: Annotated[int, typer.Option(help="Stop after this many epochs.", min=1)] = 1000,
    preset_error: Annotated[
        float,
        typer.Option(
            help="Stop once the median error of the last --stop-window epochs is below this.",
            min=0.0,
        ),
    ] = 5e-5,
    stop_window: Annotated[
        int, typer.Option(help="Epochs the stopping criterion's median spans.", min=1)
    ] = 10,
    hidden: Annotated[int, typer.Option(help="Hidden units per network.", min=1, max=200)] = 10,
    learning_rate: Annotated[
        float, typer.Option(help="Learning rate (manual).", min=1e-6, max=1.0)
    ] = 0.05,
    seed: Annotated[int, typer.Option(min=0)] = 1,
) -> None:
    """Offline pre-training on the emulator (the paper's figures 5 and 6)."""
    from amadeo_console.core.controllers import ControllerConfig
    from amadeo_console.core.rlnn import RLNNConfig
    from amadeo_console.tui.experiments import TrainConfig, train
    from amadeo_console.tui.termplot import line_plot

    if preset_error <= 0:
        fail("--preset-error must be > 0")
    config = ControllerConfig(
        rlnn=RLNNConfig(hidden_units=hidden, learning_rate=learning_rate, preset_error=preset_error)
    )
    logs = []
    with progress_bar("training") as bar:
        task = bar.add_task("train", total=max_epochs)

        def on_epoch(log: EpochLog) -> None:
            logs.append(log)
            bar.update(task, completed=log.epoch, description=f"error {log.error:.2e}")
            if not err.is_terminal and (log.epoch % 50 == 0 or log.epoch == 1):
                err.print(f"epoch {log.epoch}: error {log.error:.3e}", highlight=False)

        tcfg = TrainConfig(max_epochs=max_epochs, seed=seed, stop_window=stop_window)
        res = train(config, tcfg, on_epoch)
    assert res.rig.controller.rlnn is not None
    out_path.parent.mkdir(parents=True, exist_ok=True)
    save_npz(res.rig.controller.rlnn, out_path, "isometric")
    table = Table(title="training (every 10th epoch and the last)")
    for col in ("epoch", "error", "median", "reward difference", "policy-update difference"):
        table.add_column(col, justify="right")
    shown = logs[::10] + ([logs[-1]] if (len(logs) - 1) % 10 else [])
    for log in shown:
        table.add_row(
            str(log.epoch),
            f"{log.error:.3e}",
            f"{log.smoothed_error:.3e}",
            f"{log.reward_difference:.3e}",
            f"{log.policy_difference:.3e}",
        )
    out.print(table)
    out.print(
        line_plot(
            {
                "error": ([e.epoch for e in logs], [e.error for e in logs]),
                "median": ([e.epoch for e in logs], [e.smoothed_error for e in logs]),
            },
            x_label="epoch",
            y_label="training error",
            width=plot_width(),
            log_y=True,
        ),
        highlight=False,
        markup=False,
    )
    verdict = (
        f"the median error of {stop_window} epochs reached the preset error"
        if res.reached_preset
        else "stopped at max epochs"
    )
    out.print(f"{verdict} after {len(logs)} epochs; weights saved to {out_path}")


app.command("train")(train_cmd)


def parse_address(text: str, option: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        fail(f"{option} takes HOST:PORT, e.g. 127.0.0.1:47200 (got {text!r})")
    return host, int(port)


def warn_if_exposed(host: str, log: logging.Logger) -> None:
    if not host.startswith("127.") and host != "localhost":
        log.warning("listening on %s, not loopback: other machines can reach this port", host)


def serve_until_interrupted(
    status: Callable[[], str],
    duration: float | None,
    log: logging.Logger,
    failure: Callable[[], str | None] | None = None,
) -> None:
    """A live one-line status on a terminal (a line every 10 s otherwise) until Ctrl+C
    or ``duration`` seconds; into ``log`` (stderr and the file) every ``STATUS_EVERY_S``,
    and at the end."""
    end = None if duration is None else time.monotonic() + duration
    last_line = last_log = time.monotonic()
    why = "stopped: the duration is over" if duration is not None else "stopped"

    def clear_live_line() -> None:
        if err.is_terminal:
            err.file.write("\r" + " " * (err.width - 1) + "\r")
            err.file.flush()

    try:
        while end is None or time.monotonic() < end:
            time.sleep(0.25)
            if failure is not None and failure() is not None:
                why = f"failed: {failure()}"
                break
            if time.monotonic() - last_log >= STATUS_EVERY_S:
                last_log = time.monotonic()
                clear_live_line()
                log.info("status: %s", status())
            if err.is_terminal:
                err.file.write("\r" + status()[: max(20, err.width - 1)].ljust(err.width - 1))
                err.file.flush()
            elif time.monotonic() - last_line >= 10.0:
                last_line = time.monotonic()
                err.print(status(), highlight=False, markup=False, soft_wrap=True)
    except KeyboardInterrupt:
        why = "stopped: interrupted"
    clear_live_line()
    log.log(logging.ERROR if why.startswith("failed") else logging.INFO, "%s; %s", why, status())


@app.command("emulator")
def emulator_cmd(
    protocol: Annotated[
        WireProtocol,
        typer.Option(help="udp (protocol v1) or tyros (tyroS's data interface, TCP)."),
    ] = WireProtocol.UDP,
    bind: Annotated[
        str | None,
        typer.Option(
            help="HOST:PORT to listen on (default: 127.0.0.1:47200 for udp, 127.0.0.1:61585 "
            "for tyros)."
        ),
    ] = None,
    patient: PatientOption = "moderate",
    period_ms: Annotated[
        float | None,
        typer.Option(
            help="The device's period, ms (1-50; default 10 for udp, 50 for tyros: 20 Hz).",
            min=1.0,
            max=50.0,
        ),
    ] = None,
    mode: Annotated[
        ModeName, typer.Option(help="The exercise the patient follows: active or passive (CPM).")
    ] = ModeName.active,
    seed: Annotated[int, typer.Option(help="Seed of the emulated patient and sensors.", min=0)] = 1,
    duration: Annotated[
        float | None, typer.Option(help="Stop after this many seconds (default: Ctrl+C).", min=0.1)
    ] = None,
    spin_us: Annotated[
        float,
        typer.Option(
            help="Poll rather than sleep this long before each deadline, us (less jitter, "
            "more CPU).",
            min=0,
            max=5000,
        ),
    ] = 200.0,
    log_file: LogFileOption = None,
) -> None:
    """The bundled emulator as a device in real time: over UDP (protocol v1) or as tyroS."""
    from amadeo_console.core.controllers import ControllerConfig
    from amadeo_console.core.protocol import Mode
    from amadeo_console.emulator.server import EmulatorServer
    from amadeo_console.emulator.tyros_server import TyrosServer
    from amadeo_console.tui.sessions import (
        SessionRequest,
        at_tyros_speed,
        emulator_for,
        software_version,
    )

    tyros = protocol == WireProtocol.TYROS
    if bind is None:
        bind = "127.0.0.1:61585" if tyros else "127.0.0.1:47200"
    if period_ms is None:
        period_ms = 50.0 if tyros else 10.0
    host, port = parse_address(bind, "--bind")
    log = open_log(log_file, stream=err)
    req = SessionRequest(
        patient=patient,
        seed=seed,
        period_s=period_ms / 1000.0,
        mode=Mode.PASSIVE if mode == ModeName.passive else Mode.ACTIVE,
    )
    keep_to_rest()  # off the CPUs a host on this machine keeps to (amadeo_tui/cpus.py)
    server: EmulatorServer | TyrosServer
    if tyros:
        # Its patient follows the exercise a tyros:// host runs, slowed to tyroS's speed.
        server = TyrosServer(emulator_for(req, at_tyros_speed(ControllerConfig())), (host, port))
    else:
        server = EmulatorServer(emulator_for(req), (host, port), spin_s=spin_us * 1e-6)
    warn_if_exposed(host, log)
    name = server.emulator.patient.params[0].name
    started = (
        f"emulator: {name}, {period_ms:g} ms, seed {seed}, {mode.value}, listening on "
        f"{server.address[0]}:{server.address[1]} ({protocol.value})"
    )
    log.info("%s (amadeo %s; Ctrl+C stops)", started, software_version())
    server.start()
    try:
        serve_until_interrupted(server.status_line, duration, log, lambda: server.failure)
    finally:
        server.stop()
    if server.failure is not None:
        fail(server.failure)


@app.command("proxy")
def proxy_cmd(
    target: Annotated[str, typer.Option(help="The device's HOST:PORT.")] = "127.0.0.1:47200",
    listen: Annotated[
        str, typer.Option(help="HOST:PORT the host sends to instead.")
    ] = "127.0.0.1:47201",
    loss: Annotated[float, typer.Option(help="Datagrams dropped, %.", min=0, max=100)] = 0.0,
    duplicate: Annotated[
        float, typer.Option(help="Datagrams sent twice, %.", min=0, max=100)
    ] = 0.0,
    reorder: Annotated[
        float, typer.Option(help="Datagrams sent after the next one, %.", min=0, max=100)
    ] = 0.0,
    delay_ms: Annotated[float, typer.Option(help="Delay, ms.", min=0, max=10000)] = 0.0,
    jitter_ms: Annotated[
        float, typer.Option(help="Delay varies uniformly by +/- this, ms.", min=0, max=10000)
    ] = 0.0,
    seed: Annotated[int, typer.Option(help="Seed of the impairments.", min=0)] = 1,
    duration: Annotated[
        float | None, typer.Option(help="Stop after this many seconds (default: Ctrl+C).", min=0.1)
    ] = None,
    log_file: LogFileOption = None,
) -> None:
    """A seeded network-impairment proxy between a host and a device (UDP)."""
    from amadeo_console.emulator.proxy import DOWN, UP, Impairment, ImpairmentProxy
    from amadeo_console.tui.sessions import software_version

    imp = Impairment(loss / 100, duplicate / 100, reorder / 100, delay_ms, jitter_ms)
    host, port = parse_address(listen, "--listen")
    log = open_log(log_file, stream=err)
    proxy = ImpairmentProxy(parse_address(target, "--target"), imp, listen=(host, port), seed=seed)
    warn_if_exposed(host, log)
    started = (
        f"proxy: {proxy.address[0]}:{proxy.address[1]} -> {target}: loss {loss:g} %, "
        f"duplicate {duplicate:g} %, reorder {reorder:g} %, delay {delay_ms:g} +/- "
        f"{jitter_ms:g} ms, seed {seed}"
    )
    log.info("%s (amadeo %s; Ctrl+C stops)", started, software_version())

    def status() -> str:
        parts = []
        for label, key in (("to device", UP), ("to host", DOWN)):
            c = proxy.stats[key]
            parts.append(
                f"{label}: {c['received']} in, {c['dropped']} dropped, "
                f"{c['duplicated']} duplicated, {c['reordered']} reordered"
            )
        return "; ".join(parts)

    proxy.start()
    try:
        serve_until_interrupted(status, duration, log)
    finally:
        proxy.stop()


def report_table(rep: SessionReport) -> Table:
    state = "" if rep.complete else " (torn file: read to its last whole chunk)"
    table = Table(
        title=f"{Path(rep.file).name}: {rep.patient}, {rep.controller}, {rep.duration_s:g} s, "
        f"{len(rep.alarms)} alarms{state}"
    )
    table.caption = (
        "ROM: active range of motion; grasp, ext.: peak grasp and extension force; "
        "assist: mean |robot force|; part.: active participation; reps: grasp/release "
        "repetitions, at their peak frequency; RMS: tracking error"
    )
    for col in (
        "finger",
        "ROM mm",
        "grasp N",
        "ext. N",
        "assist N",
        "part.",
        "reps",
        "freq Hz",
        "RMS mm",
    ):
        table.add_column(col, justify="left" if col == "finger" else "right")
    for f in rep.fingers:
        table.add_row(
            f.name,
            f"{f.active_rom_mm:.1f}",
            f"{f.peak_grasp_force_n:.2f}",
            f"{f.peak_extension_force_n:.2f}",
            f"{f.mean_assist_n:.2f}",
            f"{f.participation * 100:.1f} %",
            str(f.repetitions),
            f"{f.repetition_frequency_hz:.3f}",
            f"{f.tracking_rms_mm:.2f}",
        )
    return table


def read_report(path: Path) -> tuple[Recording, SessionReport]:
    from amadeo_console.core.recording import read_recording
    from amadeo_console.core.report import report

    rec = read_recording(path)
    return rec, report(rec)


@app.command("console")
def console_cmd(
    device: DeviceOption = "emulator",
    patient: PatientOption = "moderate",
    controller: ControllerOption = "rlnn",
    duration: Annotated[float, typer.Option(help="Session length, s.", min=1.0)] = 300.0,
    seed: Annotated[int, typer.Option(help="Seed of every random thing.", min=0)] = 1,
    period_ms: PeriodOption = 10.0,
    out_dir: OutOption = Path("sessions"),
    record: RecordOption = True,
    patient_id: PatientIdOption = "unassigned",
    patient_id_prefix: PrefixOption = "",
    lsl: LslOption = False,
    foxglove: FoxgloveOption = None,
    log_file: LogFileOption = None,
    ascii_only: AsciiOption = None,
) -> None:
    """The session console: live bars, knobs, mode, graph and alarms (press ? for keys)."""
    from amadeo_console.core.engine import Session, Summary
    from amadeo_console.emulator.patient import load
    from amadeo_console.tui.console import ConsoleApp
    from amadeo_console.tui.runner import ProcessRunner
    from amadeo_console.tui.sessions import (
        SessionRequest,
        attach_foxglove,
        attach_lsl,
        build_recorded_session,
        software_version,
    )

    req = SessionRequest(
        device=device,
        patient=patient,
        controller=controller_variant(controller),
        duration_s=duration,
        seed=seed,
        period_s=period_ms / 1000.0,
        safe_policy=SafePolicy.WAIT,
    )
    load(patient)  # a bad patient is a one-line error here, before anything starts
    patient_id = with_prefix(patient_id_prefix, patient_id)
    log = open_log(log_file)

    if lsl:
        from amadeo_console.core.lsl import lsl_available

        why = lsl_available()
        if why is not None:
            fail(why)

    fox_bind = None if foxglove is None else parse_address(foxglove, "--foxglove")

    def make(request: SessionRequest) -> Session:
        session = build_recorded_session(request, out_dir if record else None, patient_id)
        if lsl:
            attach_lsl(session, request, patient_id)
        if fox_bind is not None:
            attach_foxglove(session, fox_bind)
        return session

    try:
        # The session runs in a process of its own: drawing never holds up its loop.
        runner = ProcessRunner(make, req, realtime=device == "sim")
    except RuntimeError as exc:
        fail(str(exc))
    # The session's process (and the emulator's) are forked: lowering this process's
    # priority now lowers only the drawing, so on a busy machine the control loop wins;
    # and the drawing keeps off the control loop's CPUs (amadeo_tui/cpus.py).
    with contextlib.suppress(OSError, AttributeError):
        os.nice(UI_NICENESS)
    keep_to_rest()
    ui = ConsoleApp(runner, ascii_only=ascii_terminal(ascii_only))
    log.info(
        "console: %s, %s, %s, %g s, patient id %s (amadeo %s)",
        device, patient, req.controller, duration, patient_id, software_version(),
    )  # fmt: skip
    try:
        ui.run()
    finally:
        # Textual's loop leaves SIGTERM at its default when it closes: ending the
        # session goes on as ctrl+c would go.
        signal.signal(signal.SIGTERM, _terminate)
        runner.stop()  # whatever ended the UI: device IDLE, recording finished
    # After a hang-up (SIGHUP: the SSH connection dropped) there is no terminal left to
    # print to; the session has ended cleanly all the same.
    with contextlib.suppress(OSError):
        if isinstance(runner.summary, Summary):
            print_summary(runner.summary)
        if ui.frames:
            err.print(
                f"console: {ui.frames} frames, {ui.frame_rate():.1f} frames/s", highlight=False
            )
    summary = runner.summary if isinstance(runner.summary, Summary) else None
    problems = [runner.gone, *(summary_problems(summary) if summary is not None else [])]
    problems = [p for p in problems if p is not None]
    for problem in problems:
        log.error("%s", problem)
        with contextlib.suppress(OSError):
            err.print(f"error: {problem}", highlight=False, markup=False, soft_wrap=True)
    if summary is None:
        log.info("console: ended without a session summary")
    else:
        why = summary.ended or "its whole duration"
        log.info("console: ended after %g s (%s)", summary.duration_s, why)
    if problems:
        raise typer.Exit(1)


@app.command("config")
def config_cmd(
    ctx: typer.Context,
    as_json: Annotated[bool, typer.Option("--json", help="Print it as JSON.")] = False,
    path_only: Annotated[bool, typer.Option("--path", help="Print the file's path only.")] = False,
    init: Annotated[
        bool, typer.Option("--init", help="Write a file with every key commented out.")
    ] = False,
) -> None:
    """The defaults run and console take: from the config file, AMADEO_* variables or
    built in (a flag overrides them all)."""
    from amadeo_console.tui.config_file import KEYS, TEMPLATE

    path = config_path()
    if path_only:
        out.print(str(path), highlight=False, markup=False, soft_wrap=True)
        return
    if init:
        if path.exists():
            fail(f"{path} exists: not overwritten")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with path.open("x", encoding="utf-8") as fh:
                fh.write(TEMPLATE)
        except OSError as exc:
            fail(f"cannot write {path}: {exc.strerror or exc}")
        out.print(f"wrote {path} (every key commented out)", highlight=False, markup=False)
        return
    try:
        variables = environment()
        cfg = load_config(path)
    except ConfigError as exc:
        fail(str(exc))
    group = ctx.find_root().command
    assert isinstance(group, typer.core.TyperGroup)
    rows = []
    for command in COMMANDS:
        params = {p.name: p for p in group.commands[command].params}
        for key in KEYS:
            got = cfg.value(command, key.name)
            if key.name in variables:
                value, source = variables[key.name], key.env
            elif got is not None:
                value, source = got
            else:
                default = params[key.param].default
                value = str(default) if isinstance(default, Path) else default
                source = "built-in"
            rows.append({"command": command, "key": key.name, "value": value, "from": source})
    if as_json:
        print(json.dumps({"file": str(path), "found": cfg.found, "settings": rows}))
        return
    state = "read" if cfg.found else "none there: built-in defaults"
    out.print(f"config file: {path} ({state})", highlight=False, markup=False, soft_wrap=True)
    table = Table("command", "key", "value", "from")
    for row in rows:
        value = row["value"]
        shown = f"{value:g}" if isinstance(value, float) else str(value)
        cells = (row["command"], row["key"], shown, row["from"])
        table.add_row(*(Text(str(cell)) for cell in cells))  # "[console]" is not markup
    out.print(table)


class FilesCommand(typer.core.TyperCommand):
    """A command whose list-of-files argument reads ``FILE <path>...`` in its help:
    typer (0.29) labels a list argument with its annotation, ``<list[Path]>``, and takes
    no label for it."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        for param in self.params:
            if isinstance(param, typer.core.TyperArgument) and param.nargs != 1:
                param.display_type_rich = lambda ctx: "<path>..."  # type: ignore[method-assign]


@app.command("report", cls=FilesCommand)
def report_cmd(
    files: Annotated[list[Path], typer.Argument(help="Recordings (.mcap).", metavar="FILE")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the reports as JSON.")] = False,
    csv_dir: Annotated[
        Path | None, typer.Option("--csv", help="Write each session's time series here.")
    ] = None,
    html_file: Annotated[
        Path | None,
        typer.Option(
            "--html",
            help="Write a printable report to FILE: the tables, alarms and per finger "
            "plots (needs the report extra: matplotlib).",
            metavar="FILE",
        ),
    ] = None,
) -> None:
    """The clinical report of recorded sessions: per finger ROM, forces, assistance,
    participation, repetitions and tracking; duration and alarms."""
    from amadeo_console.core.report import series, write_csv

    if html_file is not None:
        from amadeo_console.tui.html_report import ReportUnavailable, pyplot

        try:
            pyplot()
        except ReportUnavailable as exc:
            fail(str(exc))
    reports = []
    pages = []
    for path in files:
        rec, rep = read_report(path)
        reports.append(rep)
        if html_file is not None:
            pages.append((rep, series(rec)))
        if csv_dir is not None:
            try:
                csv_dir.mkdir(parents=True, exist_ok=True)
                written = write_csv(rec, csv_dir)
            except OSError as exc:
                fail(f"cannot write the time series to {csv_dir}: {exc.strerror or exc}")
            err.print(f"wrote {written}", highlight=False, markup=False)
    if html_file is not None:
        from datetime import UTC, datetime

        from amadeo_console.tui.html_report import render
        from amadeo_console.tui.sessions import software_version

        made = f"made {datetime.now(UTC):%Y-%m-%d %H:%M} UTC by amadeo {software_version()}"
        try:
            html_file.write_text(render(pages, made), encoding="utf-8")
        except OSError as exc:
            fail(f"cannot write {html_file}: {exc.strerror or exc}")
        err.print(f"wrote {html_file}", highlight=False, markup=False)
    if as_json:
        print(json.dumps([r.to_json() for r in reports]))
        return
    for rep in reports:
        out.print(report_table(rep))
        for alarm in rep.alarms[:10]:
            out.print(f"  alarm: {alarm}", highlight=False, markup=False)
        if len(rep.alarms) > 10:
            out.print(f"  ... and {len(rep.alarms) - 10} more alarms", highlight=False)


@app.command("recover")
def recover_cmd(
    source: Annotated[Path, typer.Argument(help="A torn or whole recording.")],
    target: Annotated[Path, typer.Argument(help="Where to write the complete file (new).")],
) -> None:
    """Rewrite a recording cut short (a crash, a full disk) into a complete, indexed file."""
    from amadeo_console.core.recording import recover

    kept, was_complete = recover(source, target)
    note = "the source was already complete" if was_complete else "torn tail dropped"
    out.print(f"wrote {target}: {kept} messages ({note})", highlight=False, markup=False)


@app.command("replay")
def replay_cmd(
    file: Annotated[Path, typer.Argument(help="A recording (.mcap).")],
    finger: Annotated[
        int, typer.Option(help="Finger to show, 1 (thumb) - 5 (little).", min=1, max=5)
    ] = 3,
    plot: Annotated[
        bool,
        typer.Option(
            "--plot",
            help="Print the report and a plot of the finger instead of opening the console "
            "(also what happens when the output is not a terminal).",
        ),
    ] = False,
    ascii_only: AsciiOption = None,
) -> None:
    """A recorded session in the console, read-only: play/pause, seek and speed (press ?
    for keys); or, with --plot, its report and a plot of one finger."""
    from amadeo_console.core.protocol import FINGERS
    from amadeo_console.core.report import series
    from amadeo_console.tui.termplot import line_plot

    rec, rep = read_report(file)
    if not plot and sys.stdout.isatty() and sys.stdin.isatty():
        from amadeo_console.tui.replay import ReplayApp, ReplayRunner

        app = ReplayApp(ReplayRunner(rec), ascii_only=ascii_terminal(ascii_only))
        app.selected = finger - 1
        app.run()
        return
    out.print(report_table(rep))
    s = series(rec)
    i = finger - 1
    name = FINGERS[i]
    for label, values, unit in (
        ("position", s.position, "mm"),
        ("force", s.force, "N"),
    ):
        out.print(
            line_plot(
                {f"{name} {label}": (s.t, values[:, i]) if len(s.t) else ([], [])},
                x_label="time (s)",
                y_label=f"{label} ({unit})",
                width=plot_width(),
            ),
            highlight=False,
            markup=False,
        )


def _terminate(signum: int, frame: object) -> None:
    """SIGTERM ends a command as ctrl+c does: a session's device is left IDLE and its
    recording finished (``Session.steps`` closes both on the way out)."""
    raise KeyboardInterrupt


def known_errors() -> tuple[type[Exception], ...]:
    """The errors a command reports in one line: imported only once one was raised, so
    ``amadeo --help`` loads none of their modules."""
    from amadeo_console.core.link import LinkError
    from amadeo_console.core.recording import RecordingError
    from amadeo_console.core.rlnn import WeightsFileError
    from amadeo_console.emulator.patient import PatientFileError
    from amadeo_console.tui.sessions import SetupError

    return (
        SetupError,
        PatientFileError,
        WeightsFileError,
        RecordingError,
        ValueError,
        LinkError,
        OSError,
    )


def main() -> None:
    """Entry point: every known error is one line on stderr and exit code 2."""
    signal.signal(signal.SIGTERM, _terminate)
    try:
        app()
    except Exception as exc:
        if not isinstance(exc, known_errors()):
            raise
        err.print(f"error: {exc}", highlight=False, markup=False, soft_wrap=True)
        sys.exit(2)
    except KeyboardInterrupt:
        err.print("interrupted", highlight=False)
        sys.exit(130)


if __name__ == "__main__":
    main()
