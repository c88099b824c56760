"""``compare --dask``: the grid on a Dask ``LocalCluster`` gives the local figures, with
progress; an unreachable scheduler is one line; the local workers end with the
command, SIGKILL included."""

from __future__ import annotations

import operator

import pytest

pytest.importorskip("distributed")

from amadeo_console.core.variants import Variant  # noqa: E402
from amadeo_console.tui import dask_grid  # noqa: E402
from amadeo_console.tui.compare import compare  # noqa: E402
from amadeo_console.tui.sessions import SetupError  # noqa: E402
from tests.kills import kill_the_command  # noqa: E402

POLICY = "python:amadeo_console.core.policy:pid_assistance"


def test_a_local_cluster_of_two_workers_gives_the_local_figures() -> None:
    args = (
        ["mild", "generate:2:5"],
        [Variant.parse(v) for v in ("pid", "constant", POLICY)],
        Variant.parse("rlnn"),
        3,
        1.0,
        4,
    )
    here = compare(*args)
    told: list[float] = []
    with dask_grid.client_for("local", 2) as client:
        assert len(client.scheduler_info(n_workers=-1)["workers"]) == 2
        there = compare(*args, progress=told.append, dask=client)
        # A failure that is not a task's one-line error (here a ZeroDivisionError).
        with pytest.raises(SetupError, match=r"^the Dask cluster failed the grid: Zero"):
            dask_grid.run_grid(client, operator.truediv, [(1, 2), (1, 0)])
    assert there.to_json() == here.to_json()
    for key, values in here.values.items():
        assert values.tobytes() == there.values[key].tobytes()
    assert told == sorted(told) and told[-1] == 1.0 and len(told) >= 12  # 3 x 4 cells


def test_an_unreachable_scheduler_is_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(dask_grid, "CONNECT_TIMEOUT_S", 1.0)
    with (
        pytest.raises(
            SetupError, match=r"^cannot reach the Dask scheduler at tcp://127\.0\.0\.1:9: "
        ) as caught,
        dask_grid.client_for("tcp://127.0.0.1:9"),
    ):
        pass
    assert "\n" not in str(caught.value)


def test_workers_is_for_a_local_cluster_only() -> None:
    with pytest.raises(SetupError, match="--dask local"), dask_grid.client_for("tcp://x:1", 2):
        pass


def test_the_local_workers_end_with_the_command() -> None:
    """``compare --dask local`` SIGKILLed mid-grid: its worker processes go too."""
    command = ["compare", "--dask", "local", "--dask-workers", "2", "--patients", "mild",
               "--controllers", "pid", "--seeds", "2", "--duration", "600"]  # fmt: skip
    assert kill_the_command(command, "dask: 2 workers") is not None
