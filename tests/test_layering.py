"""The packages keep their layers: ``amadeo_tui`` over ``emulator`` over ``core``, no
import cycle, no private name used across packages, and every import names them as
installed (``amadeo_console.core``...); ``tests/layering.py`` holds the rules. The checks
read every import, under ``if TYPE_CHECKING:`` and inside functions too; the tests after
them feed the checker sources that break each rule."""

from __future__ import annotations

from textwrap import dedent

import pytest

from tests.conftest import ROOT
from tests.layering import (
    INSTALLED,
    PACKAGES,
    Source,
    first_party_sources,
    folder_name_imports,
    import_cycles,
    parse,
    private_crossings,
    upward_imports,
)


@pytest.fixture(scope="module")
def sources() -> list[Source]:
    found = first_party_sources(ROOT)
    assert {s.package for s in found} == {"core", "emulator", "amadeo_tui"}
    return found


def test_no_package_imports_a_higher_layer(sources: list[Source]) -> None:
    found = upward_imports(sources)
    if found:
        pytest.fail("\n".join(found), pytrace=False)


def test_no_import_cycle(sources: list[Source]) -> None:
    found = import_cycles(sources)
    if found:
        pytest.fail("\n".join(found), pytrace=False)


def test_no_private_name_across_packages(sources: list[Source]) -> None:
    found = private_crossings(sources)
    if found:
        pytest.fail("\n".join(found), pytrace=False)


def test_every_import_names_the_installed_package(sources: list[Source]) -> None:
    assert sorted(INSTALLED.values()) == sorted(PACKAGES)
    assert all(name.startswith("amadeo_console.") for name in INSTALLED)
    found = folder_name_imports(sources)
    if found:
        pytest.fail("\n".join(found), pytrace=False)


# -- the checker itself, on made-up modules ---------------------------------------------


def modules(**texts: str) -> list[Source]:
    """Sources from ``core__a="..."`` (module ``core.a``, file ``core/a.py``)."""
    out = []
    for key, text in texts.items():
        name = key.replace("__", ".")
        path = name.replace(".", "/") + ("/__init__.py" if "." not in name else ".py")
        out.append(parse(name, path, dedent(text)))
    return out


def test_an_upward_import_is_found_wherever_it_is() -> None:
    found = upward_imports(
        modules(
            core__a="import emulator.b\n",
            core__c="""\
                from typing import TYPE_CHECKING
                if TYPE_CHECKING:
                    from amadeo_tui.d import App
                """,
            emulator__b="""\
                def f():
                    from amadeo_tui import d
                """,
            amadeo_tui__d="from core import a\nfrom emulator.b import f\nclass App: ...\n",
        )
    )
    assert found == [
        "core/a.py:1: core.a (core) imports emulator.b (emulator), a higher layer",
        "core/c.py:3: core.c (core) imports amadeo_tui.d (amadeo_tui), a higher layer",
        "emulator/b.py:2: emulator.b (emulator) imports amadeo_tui.d (amadeo_tui), a higher layer",
    ]


def test_a_cycle_is_found_through_type_checking_and_function_imports() -> None:
    found = import_cycles(
        modules(
            core__a="from core.b import B\n",
            core__b="""\
                from typing import TYPE_CHECKING
                if TYPE_CHECKING:
                    from core.c import C
                class B: ...
                """,
            core__c="""\
                def f():
                    from . import a
                """,
            core__d="from core import a, b\n",
        )
    )
    assert found == [
        "core/a.py:1: import cycle among core.a, core.b, core.c: core/a.py:1 imports core.b; "
        "core/b.py:3 imports core.c; core/c.py:2 imports core.a"
    ]


def test_a_module_importing_itself_is_a_cycle() -> None:
    found = import_cycles(modules(core__a="def f():\n    import core.a\n"))
    assert found == ["core/a.py:2: import cycle among core.a: core/a.py:2 imports core.a"]


def test_imports_down_the_layers_and_without_cycles_pass() -> None:
    sources = modules(
        core__a="import numpy as np\n",
        core__b="from core import a\n",
        emulator__c="from core.b import a\nfrom emulator import d\n",
        emulator__d="from core.a import np\n",
        amadeo_tui__e="import core.a\nfrom emulator.c import a\n",
    )
    assert upward_imports(sources) == [] and import_cycles(sources) == []


def test_a_private_name_imported_from_another_package_is_found() -> None:
    found = private_crossings(
        modules(
            core__k="def _sign(x): ...\ndef kernel(f): ...\n",
            core__c="from core.k import _sign\n",  # within core: allowed
            emulator__e="""\
                from core.k import _sign, kernel
                def f():
                    from core.k import __file__
                    import core._impl
                """,
        )
    )
    assert found == [
        "emulator/e.py:1: imports private _sign from core.k (core)",
        "emulator/e.py:4: imports private module core._impl (core)",
    ]


def test_a_private_name_through_a_module_alias_is_found() -> None:
    found = private_crossings(
        modules(
            core__k="def _sign(x): ...\n",
            emulator__e="""\
                from core import k as ck
                import core.k
                ck._sign(1.0)
                core.k._sign(2.0)
                ck.__file__
                """,
        )
    )
    assert found == [
        "emulator/e.py:3: uses private core.k._sign (core)",
        "emulator/e.py:4: uses private core.k._sign (core)",
    ]


def test_a_private_attribute_defined_only_in_another_package_is_found() -> None:
    found = private_crossings(
        modules(
            core__c="""\
                class Controller:
                    _flags = 0
                    def __init__(self):
                        self._k = 1
                        self._shared = 2
                    def _passive(self): ...
                _TABLE = {}
                """,
            emulator__e="""\
                def f(ctrl, dispatcher, obj):
                    ctrl._k
                    ctrl._passive()
                    setattr(ctrl, "_flags", 1)
                    ctrl.__dict__
                    dispatcher._cache
                    obj._shared
                class Emulator:
                    def __init__(self):
                        self._shared = 0
                        self._k
                """,
            amadeo_tui__u="def g(m):\n    m.state._TABLE\n",
        )
    )
    assert found == [
        "amadeo_tui/u.py:2: uses private attribute m.state._TABLE, defined only in core",
        "emulator/e.py:2: uses private attribute ctrl._k, defined only in core",
        "emulator/e.py:3: uses private attribute ctrl._passive, defined only in core",
        "emulator/e.py:4: uses private attribute ctrl._flags, defined only in core",
    ]


def test_an_import_by_the_folders_name_is_found() -> None:
    found = folder_name_imports(
        modules(
            core__a="import core.b\nfrom . import b\nimport numpy\n",
            core__b="import amadeo_console.core.a\nfrom amadeo_console.core import a\n",
            emulator__c="def f():\n    from emulator.d import g\n",
            amadeo_tui__e="from amadeo_tui import cli\n",
        )
    )
    assert found == [
        "amadeo_tui/e.py:1: imports amadeo_tui by its folder's name: installed, it is "
        "amadeo_console.tui",
        "core/a.py:1: imports core.b by its folder's name: installed, it is amadeo_console.core.b",
        "emulator/c.py:2: imports emulator.d by its folder's name: installed, it is "
        "amadeo_console.emulator.d",
    ]


def test_the_rules_read_installed_names_as_the_folders() -> None:
    sources = modules(
        core__k="def _sign(x): ...\n",
        core__a="from amadeo_console.tui.d import App\n",
        emulator__e="import amadeo_console.core.k\namadeo_console.core.k._sign(1.0)\n",
        amadeo_tui__d="from amadeo_console.core import a\nclass App: ...\n",
    )
    assert upward_imports(sources) == [
        "core/a.py:1: core.a (core) imports amadeo_tui.d (amadeo_tui), a higher layer"
    ]
    assert import_cycles(sources) == [
        "amadeo_tui/d.py:1: import cycle among amadeo_tui.d, core.a: amadeo_tui/d.py:1 "
        "imports core.a; core/a.py:1 imports amadeo_tui.d"
    ]
    assert private_crossings(sources) == ["emulator/e.py:2: uses private core.k._sign (core)"]
