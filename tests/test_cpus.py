"""The control loop keeps off the CPU the bundled emulator (and the console's drawing)
run on."""

from __future__ import annotations

import os

import pytest

from amadeo_console.tui.cpus import CPUS_VARIABLE, split
from amadeo_console.tui.sessions import BundledEmulator, SessionRequest

ALL = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set()


def test_the_last_cpu_is_the_rest_and_children_remember_the_whole_set(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv(CPUS_VARIABLE, "0,1,2,3")
    assert split() == ({0, 1, 2}, {3})
    monkeypatch.setenv(CPUS_VARIABLE, "5")
    assert split() is None  # one CPU: nothing to keep apart
    monkeypatch.setenv(CPUS_VARIABLE, "not,cpus")
    parts = split()  # a broken value: this process's own CPUs, remembered again
    assert os.environ[CPUS_VARIABLE] == ",".join(str(c) for c in sorted(ALL))
    assert parts is None if len(ALL) < 2 else parts == (ALL - {max(ALL)}, {max(ALL)})


@pytest.mark.skipif(len(ALL) < 2, reason="needs two CPUs")
def test_the_bundled_emulator_runs_on_the_last_cpu(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(CPUS_VARIABLE, raising=False)
    device = BundledEmulator(SessionRequest(device="emulator"), None)
    try:
        assert os.sched_getaffinity(device._process.pid) == {max(ALL)}
        assert os.sched_getaffinity(0) == ALL  # the caller is left as it was
    finally:
        device.close()
