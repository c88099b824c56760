"""Import ``amadeo_console`` from the folders of the tree these benchmarks belong to.

The installed package (``pip install -e .``) maps ``amadeo_console.core`` onto one
tree's ``core/`` folder, whichever tree was installed last. A benchmark run from another
tree (a git worktree of an older commit, run with this tree's interpreter by
``side_by_side.py``) must measure its own code: ``use_tree`` maps the namespace onto the
folders of its own tree (``pyproject.toml``'s ``package-dir``) before anything imports
it.
"""

from __future__ import annotations

import importlib.util
import sys
import tomllib
import types
from pathlib import Path

TREE = Path(__file__).resolve().parents[1]


def use_tree(root: Path = TREE) -> None:
    """Map ``amadeo_console`` and its packages onto ``root``'s folders."""
    pyproject = tomllib.loads((root / "pyproject.toml").read_text(encoding="utf-8"))
    folders: dict[str, str] = pyproject["tool"]["setuptools"]["package-dir"]
    top = types.ModuleType("amadeo_console")
    top.__path__ = []
    sys.modules["amadeo_console"] = top
    for name, folder in folders.items():
        where = root / folder
        spec = importlib.util.spec_from_file_location(
            name, where / "__init__.py", submodule_search_locations=[str(where)]
        )
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
        setattr(top, name.rpartition(".")[2], module)
