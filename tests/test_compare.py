"""``amadeo compare``: controllers × patients × paired seeds (``amadeo_tui.compare``)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from amadeo_console.core.controllers import ControllerConfig, ControllerKind
from amadeo_console.core.engine import SessionInfo
from amadeo_console.core.variants import Variant
from amadeo_console.emulator.patient import preset
from amadeo_console.tui.compare import MEASURES, compare
from amadeo_console.tui.sessions import run_many
from tests.test_cli import amadeo


def test_a_comparison_pairs_sessions_by_seed() -> None:
    fractions: list[float] = []
    result = compare(
        ["mild", "severe"],
        [Variant.parse("pid+shared"), Variant.parse("rlnn+persistence"), Variant.parse("pid")],
        Variant.parse("pid+shared"),
        seeds=3,
        duration_s=3.0,
        progress=fractions.append,
    )
    assert result.patients == ("mild", "severe")
    assert result.variants == ("pid+shared", "rlnn+persistence", "pid")
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    for patient in result.patients:
        for m in range(len(MEASURES)):
            # The same commands, bit for bit, session by session: a zero difference.
            same = result.difference(patient, "rlnn+persistence", m)
            assert (same.mean, same.low, same.high, same.p) == (0.0, 0.0, 0.0, 1.0)
        robot_work = result.values[patient, "pid"][:, 1]
        assert robot_work.shape == (3,) and np.all(robot_work > 0)
    # The figures are the sessions' own: a batch run by hand gives pid's robot work.
    config = ControllerConfig(kind=ControllerKind.PID)
    by_hand = run_many([preset("severe")] * 3, config, 3.0, 1)
    work = [
        sum(
            f.robot_work_j
            for f in by_hand.summary(i, SessionInfo("severe", 1, "pid", "sim")).fingers
        )
        for i in range(3)
    ]
    assert result.values["severe", "pid"][:, 1].tolist() == work


def test_compare_refuses_what_it_cannot_compare() -> None:
    with pytest.raises(ValueError, match="at least 2 seeds"):
        compare(["mild"], [Variant.parse("pid")], Variant.parse("pid"), seeds=1)
    with pytest.raises(ValueError, match="named twice"):
        compare(["mild"], [Variant.parse("pid"), Variant.parse("pid")], Variant.parse("rlnn"))


def test_the_compare_command_prints_json_and_writes_every_session(tmp_path: Path) -> None:
    out = tmp_path / "sessions.csv"
    res = amadeo(
        "compare", "--patients", "mild", "--controllers", "rlnn,pid", "--seeds", "3",
        "--duration", "2", "--json", "--csv", str(out),
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    data = json.loads(res.stdout)
    assert data["baseline"] == "rlnn" and data["seeds"] == 3
    rows = data["results"]
    assert len(rows) == 2 * len(MEASURES)
    pid_work = next(r for r in rows if r["controller"] == "pid" and r["measure"] == "robot work")
    low, high = pid_work["difference"]["ci95"]
    assert (
        low <= pid_work["difference"]["mean"] <= high and 0.0 <= pid_work["difference"]["p"] <= 1.0
    )
    with out.open() as fh:
        table = list(csv.reader(fh))
    assert table[0] == ["patient", "controller", "session", *(m.name for m in MEASURES)]
    assert len(table) == 1 + 2 * 3


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--patients", "nobody"), "error: unknown patient 'nobody'"),
        (("--controllers", "pid+frozen"), "error: --controller: 'frozen' is an rlnn modifier"),
    ],
)
def test_a_bad_comparison_is_one_error_line(args: tuple[str, ...], message: str) -> None:
    res = amadeo("compare", *args, "--seeds", "2", "--duration", "1")
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(message), res.stderr


def test_the_compare_command_draws_the_trade_off_per_patient() -> None:
    res = amadeo(
        "compare", "--patients", "mild,severe", "--controllers", "rlnn,pid,constant",
        "--seeds", "2", "--duration", "2",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert res.stdout.count("robot work (J)") >= 2  # a table row and a plot per patient
    for patient in ("mild", "severe"):
        assert f"{patient}: tracking RMS (mm), one point per session" in res.stdout
    assert "* rlnn   o pid   + constant" in res.stdout
