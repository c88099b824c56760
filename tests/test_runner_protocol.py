"""Each runner has every method of ``runner_protocol.Runner``, with a signature the
console can call it by; and the protocol holds exactly what the console asks of it."""

from __future__ import annotations

import ast
import inspect
import typing
from collections.abc import Callable
from pathlib import Path

import pytest

from amadeo_console.core.protocol import Mode
from amadeo_console.core.rlnn import RLNNConfig
from amadeo_console.tui import console
from amadeo_console.tui.replay import ReplayRunner
from amadeo_console.tui.runner import ProcessRunner, SessionRunner
from amadeo_console.tui.runner_protocol import Runner
from amadeo_console.tui.snapshot import Snapshot

RUNNERS = (SessionRunner, ProcessRunner, ReplayRunner)


def protocol_methods(protocol: type) -> dict[str, Callable[..., object]]:
    """The public methods ``protocol`` declares."""
    return {
        name: value
        for name, value in vars(protocol).items()
        if inspect.isfunction(value) and not name.startswith("_")
    }


def _accepts(given: object, wanted: object) -> bool:
    """A parameter typed ``given`` takes every value of type ``wanted``."""
    return given is object or given == wanted


def _returns(given: object, wanted: object) -> bool:
    """A result of type ``given`` is one of type ``wanted``."""
    if wanted is object or given == wanted:
        return True
    return isinstance(given, type) and isinstance(wanted, type) and issubclass(given, wanted)


def mismatches(cls: type, protocol: type) -> list[str]:
    """Where ``cls`` fails ``protocol``: a method missing, or one that cannot be called
    as the protocol says (a parameter renamed, moved, retyped or added without a
    default), or whose result is not of the protocol's type."""
    found = []
    for name, wanted in protocol_methods(protocol).items():
        given = inspect.getattr_static(cls, name, None)
        if given is None:
            found.append(f"{cls.__name__} has no {name}")
            continue
        if not inspect.isfunction(given):
            found.append(f"{cls.__name__}.{name} is not a method")
            continue
        want_hints = typing.get_type_hints(wanted)
        give_hints = typing.get_type_hints(given)
        want_params = list(inspect.signature(wanted).parameters.values())[1:]
        give_params = list(inspect.signature(given).parameters.values())[1:]
        where = f"{cls.__name__}.{name}{inspect.signature(given)}"
        for k, param in enumerate(want_params):
            if k >= len(give_params):
                found.append(f"{where}: no parameter {param.name}")
                continue
            other = give_params[k]
            if other.name != param.name or other.kind != param.kind:
                found.append(f"{where}: parameter {k + 1} is {other.name}, not {param.name}")
            elif not _accepts(give_hints.get(other.name), want_hints.get(param.name)):
                found.append(
                    f"{where}: {other.name} is {give_hints.get(other.name)}, "
                    f"not {want_hints.get(param.name)}"
                )
        for other in give_params[len(want_params) :]:
            optional = other.default is not inspect.Parameter.empty or other.kind in (
                inspect.Parameter.VAR_POSITIONAL,
                inspect.Parameter.VAR_KEYWORD,
            )
            if not optional:
                found.append(f"{where}: {other.name} has no default")
        if not _returns(give_hints.get("return"), want_hints.get("return")):
            found.append(
                f"{where}: returns {give_hints.get('return')}, not {want_hints.get('return')}"
            )
    return found


@pytest.mark.parametrize("cls", RUNNERS, ids=lambda cls: cls.__name__)
def test_each_runner_implements_the_protocol(cls: type) -> None:
    assert mismatches(cls, Runner) == []


def test_the_protocol_is_what_the_console_asks_of_its_runner() -> None:
    """Every ``self.runner.<name>`` in the console is in the protocol, and every method
    of the protocol is asked for there."""
    tree = ast.parse(Path(console.__file__).read_text(encoding="utf-8"))
    asked = {
        node.attr
        for node in ast.walk(tree)
        if isinstance(node, ast.Attribute)
        and isinstance(node.value, ast.Attribute | ast.Name)
        and (node.value.attr if isinstance(node.value, ast.Attribute) else node.value.id)
        == "runner"
    }
    assert asked == set(protocol_methods(Runner))
    assert typing.get_type_hints(console.ConsoleApp.__init__)["runner"] is Runner


class Complete:
    """Every method of the protocol, as it says (a default added, a result narrowed)."""

    def snapshot(self) -> Snapshot: ...
    def start(self) -> None: ...
    def stop(self, timeout: float = 1.0) -> None: ...
    def protective_stop(self) -> bool: ...
    def reset(self) -> None: ...
    def set_mode(self, mode: Mode) -> None: ...
    def set_paused(self, paused: bool) -> None: ...
    def set_sensitivity(self, finger: int, value: float) -> None: ...
    def configure(self, patient: str, rlnn: RLNNConfig) -> None: ...


def _with(**methods: object) -> type:
    return type("Changed", (Complete,), methods)


def test_the_check_passes_a_complete_runner() -> None:
    assert mismatches(Complete, Runner) == []


@pytest.mark.parametrize("name", sorted(protocol_methods(Runner)))
def test_the_check_finds_a_missing_method(name: str) -> None:
    lacking = type("Lacking", (), {k: v for k, v in vars(Complete).items() if k != name})
    assert mismatches(lacking, Runner) == [f"Lacking has no {name}"]


def test_the_check_finds_a_method_it_cannot_call() -> None:
    def renamed(self: object, m: Mode) -> None: ...

    def retyped(self: object, mode: int) -> None: ...

    def required(self: object, mode: Mode, why: str) -> None: ...

    def short(self: object) -> None: ...

    def answers(self: object) -> int: ...

    def found(**methods: object) -> str:
        (one,) = mismatches(_with(**methods), Runner)
        return one

    assert found(set_mode=renamed).endswith("parameter 1 is m, not mode")
    assert "mode is <class 'int'>, not <enum 'Mode'>" in found(set_mode=retyped)
    assert found(set_mode=required).endswith("why has no default")
    assert found(set_mode=short).endswith("no parameter mode")
    assert found(reset=answers).endswith("returns <class 'int'>, not <class 'NoneType'>")
    assert found(snapshot=42) == "Changed.snapshot is not a method"
