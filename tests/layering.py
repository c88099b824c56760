"""The layering rules of the first-party packages, read from their source with ``ast``.

Every import counts: at module level, under ``if TYPE_CHECKING:``, inside a function.
The rules:

- no upward import: ``core`` imports neither ``emulator`` nor ``amadeo_tui``, and
  ``emulator`` does not import ``amadeo_tui``;
- no import cycle among first-party modules;
- no private name across packages: ``from X import _name``, ``alias._name`` with ``alias``
  bound to a module, and ``obj._name`` where ``_name`` is defined only in another
  first-party package, are each refused when ``X``, the module or the definition belong to
  another first-party package than the file that uses them. Dunder names are not private,
  and private names of third-party objects are outside these rules.

The packages are installed under one namespace (``pyproject.toml``'s ``package-dir``:
``amadeo_console.core`` is the folder ``core``): imports name them so, and the rules
read those names as the folders'. An import by the folder's name (``import core.x``)
works only from the repository's root, so it is refused too.

Each check takes the parsed sources and returns one message per violation, in file and
line order, each naming the file, the line and the offending name.
"""

from __future__ import annotations

import ast
import tomllib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

PACKAGES = ("core", "emulator", "amadeo_tui")
"""The first-party packages' folders, lowest layer first: each may import only those
before it."""

INSTALLED: dict[str, str] = tomllib.loads(
    (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text(encoding="utf-8")
)["tool"]["setuptools"]["package-dir"]
"""Each package's installed name and its folder: ``amadeo_console.core`` → ``core``."""

ACCESSORS = frozenset({"getattr", "setattr", "hasattr", "delattr"})
"""Builtins whose second argument names an attribute."""


@dataclass(frozen=True)
class Source:
    """One first-party module: its dotted name, the path shown in messages, its tree."""

    module: str
    path: str
    tree: ast.Module

    @property
    def package(self) -> str:
        return self.module.split(".")[0]

    @property
    def is_package(self) -> bool:
        return Path(self.path).name == "__init__.py"


@dataclass(frozen=True)
class Import:
    """One imported first-party module, and the line of the import that names it."""

    importer: Source
    module: str
    line: int

    def where(self) -> str:
        return f"{self.importer.path}:{self.line}"


def _report(found: Iterable[tuple[str, int, str]]) -> list[str]:
    """``path:line: what`` for each (path, line, what), once each, in that order."""
    return [f"{path}:{line}: {what}" for path, line, what in sorted(set(found))]


def parse(module: str, path: str, text: str) -> Source:
    return Source(module, path, ast.parse(text, filename=path))


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def first_party_sources(root: Path) -> list[Source]:
    """Every ``.py`` file of the first-party packages under ``root``, parsed."""
    sources = []
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            rel = path.relative_to(root).as_posix()
            sources.append(parse(module_name(root, path), rel, path.read_text(encoding="utf-8")))
    return sources


def is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def local(module: str) -> str:
    """The folder's name of an installed first-party name (``amadeo_console.core.x`` is
    ``core.x``); any other name as it is."""
    for installed, folder in INSTALLED.items():
        if module == installed or module.startswith(installed + "."):
            return folder + module[len(installed) :]
    return module


def installed(module: str) -> str:
    """The installed name of a folder's module name (``core.x`` is
    ``amadeo_console.core.x``)."""
    top, dot, rest = module.partition(".")
    names = {folder: name for name, folder in INSTALLED.items()}
    return names[top] + dot + rest


def _package_of(module: str) -> str | None:
    top = module.split(".")[0]
    return top if top in PACKAGES else None


def _absolute(source: Source, node: ast.ImportFrom) -> str:
    """The module a ``from ... import`` reads from, relative imports resolved."""
    if node.level == 0:
        return local(node.module or "")
    base = source.module.split(".")
    if not source.is_package:
        base.pop()
    if node.level > 1:
        base = base[: len(base) - (node.level - 1)]
    return ".".join([*base, *([node.module] if node.module else [])])


def imports(source: Source, modules: frozenset[str]) -> Iterator[Import]:
    """Each first-party module ``source`` imports anywhere in its tree.

    ``from pkg import name`` names the module ``pkg.name`` when that is a module, else
    ``pkg``; a module outside ``modules`` but under a first-party package still counts
    (it is reported under its own name)."""
    for node in ast.walk(source.tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if _package_of(local(alias.name)):
                    yield Import(source, local(alias.name), node.lineno)
        elif isinstance(node, ast.ImportFrom):
            base = _absolute(source, node)
            if not _package_of(base):
                continue
            for alias in node.names:
                child = f"{base}.{alias.name}"
                yield Import(source, child if child in modules else base, node.lineno)


def upward_imports(sources: Iterable[Source]) -> list[str]:
    """One message per import of a package from a lower layer."""
    sources = list(sources)
    modules = frozenset(s.module for s in sources)
    found: list[tuple[str, int, str]] = []
    for source in sources:
        rank = PACKAGES.index(source.package)
        for imp in imports(source, modules):
            target = _package_of(imp.module)
            if target is not None and PACKAGES.index(target) > rank:
                found.append(
                    (
                        source.path,
                        imp.line,
                        f"{source.module} ({source.package}) imports {imp.module} "
                        f"({target}), a higher layer",
                    )
                )
    return _report(found)


def import_graph(sources: Iterable[Source]) -> dict[str, list[Import]]:
    """Each first-party module's imports of other first-party modules."""
    sources = list(sources)
    modules = frozenset(s.module for s in sources)
    graph: dict[str, list[Import]] = {s.module: [] for s in sources}
    for source in sources:
        edges = {(imp.line, imp.module): imp for imp in imports(source, modules)}
        graph[source.module] = [imp for imp in edges.values() if imp.module in modules]
    return graph


def _components(graph: Mapping[str, list[Import]]) -> list[list[str]]:
    """The strongly connected components of ``graph`` (Tarjan), members sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for imp in graph[node]:
            if imp.module not in index:
                visit(imp.module)
                low[node] = min(low[node], low[imp.module])
            elif imp.module in on_stack:
                low[node] = min(low[node], index[imp.module])
        if low[node] == index[node]:
            members = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                members.append(member)
                if member == node:
                    break
            components.append(sorted(members))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(components)


def import_cycles(sources: Iterable[Source]) -> list[str]:
    """One message per set of modules that import each other, directly or not.

    Every import between members of such a set lies on a cycle; the message lists each
    of them with its file and line."""
    graph = import_graph(sources)
    found: list[tuple[str, int, str]] = []
    for members in _components(graph):
        inside = set(members)
        edges = sorted(
            (imp for m in members for imp in graph[m] if imp.module in inside),
            key=lambda imp: (imp.importer.path, imp.line, imp.module),
        )
        if len(members) == 1 and not edges:
            continue
        first = edges[0]
        found.append(
            (
                first.importer.path,
                first.line,
                f"import cycle among {', '.join(members)}: "
                + "; ".join(f"{imp.where()} imports {imp.module}" for imp in edges),
            )
        )
    return _report(found)


def private_definitions(sources: Iterable[Source]) -> dict[str, set[str]]:
    """Each private name and the first-party packages that define it: as ``self._name``
    or ``cls._name`` assigned, a class-level ``_name``, or a module-level ``_name``."""
    defined: dict[str, set[str]] = {}

    def define(name: str, source: Source) -> None:
        if is_private(name):
            defined.setdefault(name, set()).add(source.package)

    def bound(target: ast.expr) -> Iterator[ast.expr]:
        if isinstance(target, ast.Tuple | ast.List):
            for element in target.elts:
                yield from bound(element)
        elif isinstance(target, ast.Starred):
            yield from bound(target.value)
        else:
            yield target

    def names_in(body: list[ast.stmt]) -> Iterator[str]:
        for stmt in body:
            if isinstance(stmt, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                yield stmt.name
            targets: list[ast.expr] = []
            if isinstance(stmt, ast.Assign):
                targets = stmt.targets
            elif isinstance(stmt, ast.AnnAssign | ast.AugAssign):
                targets = [stmt.target]
            for target in targets:
                for t in bound(target):
                    if isinstance(t, ast.Name):
                        yield t.id

    for source in sources:
        for name in names_in(source.tree.body):
            define(name, source)
        for node in ast.walk(source.tree):
            if isinstance(node, ast.ClassDef):
                for name in names_in(node.body):
                    define(name, source)
            elif (
                isinstance(node, ast.Attribute)
                and isinstance(node.ctx, ast.Store)
                and isinstance(node.value, ast.Name)
                and node.value.id in ("self", "cls")
            ):
                define(node.attr, source)
    return defined


def _module_aliases(source: Source, modules: frozenset[str]) -> dict[str, str]:
    """The names ``source`` binds to first-party modules by importing them."""
    aliases = {}
    for node in ast.walk(source.tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if not _package_of(local(alias.name)):
                    continue
                if alias.asname:
                    aliases[alias.asname] = alias.name
                else:
                    top = alias.name.split(".")[0]
                    aliases[top] = top
        elif isinstance(node, ast.ImportFrom):
            base = _absolute(source, node)
            if not _package_of(base):
                continue
            for alias in node.names:
                child = f"{base}.{alias.name}"
                if child in modules:
                    aliases[alias.asname or alias.name] = child
    return aliases


def _dotted(node: ast.expr) -> str | None:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        inner = _dotted(node.value)
        return None if inner is None else f"{inner}.{node.attr}"
    return None


def _module_of(node: ast.expr, aliases: Mapping[str, str], modules: frozenset[str]) -> str | None:
    """The first-party module ``node`` denotes through the file's imports, if any."""
    dotted = _dotted(node)
    if dotted is None:
        return None
    head, _, rest = dotted.partition(".")
    if head not in aliases:
        return None
    module = local(aliases[head] + (f".{rest}" if rest else ""))
    return module if module in modules or module in PACKAGES else None


def _attribute_uses(tree: ast.Module) -> Iterator[tuple[ast.expr, str, int]]:
    """Each ``obj.name`` and ``getattr(obj, "name")`` (and kin): the object, the name,
    the line."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):
            yield node.value, node.attr, node.lineno
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Name)
            and node.func.id in ACCESSORS
            and len(node.args) >= 2
            and isinstance(node.args[1], ast.Constant)
            and isinstance(node.args[1].value, str)
        ):
            yield node.args[0], node.args[1].value, node.lineno


def private_crossings(sources: Iterable[Source]) -> list[str]:
    """One message per use of another first-party package's private name."""
    sources = list(sources)
    modules = frozenset(s.module for s in sources)
    defined = private_definitions(sources)
    found: list[tuple[str, int, str]] = []
    for source in sources:
        here = source.package
        for node in ast.walk(source.tree):
            if isinstance(node, ast.ImportFrom):
                base = _absolute(source, node)
                owner = _package_of(base)
                if owner is None or owner == here:
                    continue
                for alias in node.names:
                    if is_private(alias.name):
                        found.append(
                            (
                                source.path,
                                node.lineno,
                                f"imports private {alias.name} from {base} ({owner})",
                            )
                        )
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    owner = _package_of(local(alias.name))
                    private = [p for p in alias.name.split(".") if is_private(p)]
                    if owner is not None and owner != here and private:
                        found.append(
                            (
                                source.path,
                                node.lineno,
                                f"imports private module {local(alias.name)} ({owner})",
                            )
                        )
        aliases = _module_aliases(source, modules)
        for obj, name, line in _attribute_uses(source.tree):
            if not is_private(name):
                continue
            if isinstance(obj, ast.Name) and obj.id in ("self", "cls"):
                continue
            module = _module_of(obj, aliases, modules)
            if module is not None:
                owner = module.split(".")[0]
                if owner != here:
                    found.append((source.path, line, f"uses private {module}.{name} ({owner})"))
                continue
            owners = defined.get(name, set())
            if owners and here not in owners:
                found.append(
                    (
                        source.path,
                        line,
                        f"uses private attribute {ast.unparse(obj)}.{name}, defined only in "
                        f"{', '.join(sorted(owners))}",
                    )
                )
    return _report(found)


def folder_name_imports(sources: Iterable[Source]) -> list[str]:
    """One message per absolute import of a first-party module by its folder's name
    (``core.x``): installed, only ``amadeo_console.core.x`` exists."""
    found: list[tuple[str, int, str]] = []
    for source in sources:
        for node in ast.walk(source.tree):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            else:
                continue
            for name in names:
                if _package_of(name):
                    found.append(
                        (
                            source.path,
                            node.lineno,
                            f"imports {name} by its folder's name: installed, it is "
                            f"{installed(name)}",
                        )
                    )
    return _report(found)
