"""The layer rules of docs/architecture.md, checked on the source.

Every `import` and `from ... import` in gateway/ and protocol/ is read with `ast`, wherever it
stands: at the top, inside a function (a lazy import), under `if TYPE_CHECKING:`. Each rule
below has the id docs/architecture.md gives it ("**L1**" ...), and the last test checks that
the document and this file list the same rules, so a rule written there is a rule enforced
here.
"""

from __future__ import annotations

import ast
import re
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("protocol", "gateway")
DOC = ROOT / "docs" / "architecture.md"

# Standard-library modules that reach outside the process: ports, sockets, databases,
# processes, threads, event loops, clocks.
SYSTEM_IO = (
    "asyncio",
    "http",
    "multiprocessing",
    "select",
    "selectors",
    "serial",
    "signal",
    "socket",
    "sqlite3",
    "subprocess",
    "threading",
    "time",
    "urllib",
)
FILE_IO = ("io", "os", "pathlib", "shutil", "tempfile")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()


@dataclass(frozen=True)
class Import:
    module: str  # the importing module
    target: str  # the module imported (a module of ours when it is one)
    names: tuple[str, ...]  # names taken from it by `from target import ...`
    line: int

    def __str__(self) -> str:
        return f"{MODULES[self.module].relative_to(ROOT)}:{self.line} imports {self.target}"


def _imports(module: str) -> Iterator[Import]:
    path = MODULES[module]
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield Import(module, alias.name, (), node.lineno)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*parent, base] if base else parent)
            if base == "__future__":
                continue
            names = tuple(a.name for a in node.names)
            submodules = [f"{base}.{n}" for n in names if f"{base}.{n}" in MODULES]
            for sub in submodules:  # `from pkg import module`
                yield Import(module, sub, (), node.lineno)
            rest = tuple(n for n in names if f"{base}.{n}" not in MODULES)
            if rest or not submodules:
                yield Import(module, base, rest, node.lineno)


IMPORTS = [imp for m in MODULES for imp in _imports(m)]


def _within(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def _ours(name: str) -> bool:
    return _within(name, PACKAGES)


@dataclass(frozen=True)
class Rule:
    id: str
    applies_to: tuple[str, ...]  # module prefixes
    may_import: tuple[str, ...] | None = None  # the only modules of ours allowed (None: any)
    must_not_import: tuple[str, ...] = ()  # modules of ours, or stdlib modules, refused
    stdlib_only: bool = False  # besides `may_import`, nothing but the standard library

    def violations(self) -> list[str]:
        bad = []
        for imp in IMPORTS:
            if not _within(imp.module, self.applies_to):
                continue
            t = imp.target
            if _within(t, self.must_not_import):
                bad.append(str(imp))
            elif _ours(t):
                if self.may_import is not None and not (
                    t == "gateway" or _within(t, self.may_import)
                ):
                    bad.append(str(imp))
            elif self.stdlib_only and t.partition(".")[0] not in sys.stdlib_module_names:
                bad.append(str(imp))
        return bad


# what wires the API to a running gateway, and the programs around it
ABOVE_THE_API = (
    "gateway.service",
    "gateway.mqtt",
    "gateway.commands",
    "gateway.cli",
    "gateway.emulator",
)

RULES = [
    Rule("L1", ("protocol",), may_import=("protocol",), stdlib_only=True),
    Rule(
        "L2",
        ("gateway.core",),
        may_import=("gateway.core", "gateway.geometry", "protocol"),
        must_not_import=SYSTEM_IO + FILE_IO,
    ),
    Rule(
        "L3",
        ("gateway.geometry",),
        may_import=("gateway.geometry", "protocol"),
        must_not_import=SYSTEM_IO + FILE_IO,
    ),
    Rule(
        "L4",
        ("gateway.calibration",),
        may_import=("gateway.calibration", "gateway.geometry", "gateway.core", "protocol"),
        must_not_import=SYSTEM_IO,
    ),
    Rule(
        "L5",
        ("gateway.emulator",),
        may_import=("gateway.emulator", "gateway.io.capture", "protocol"),
    ),
    Rule("L6", ("gateway.io",), must_not_import=("gateway.api", *ABOVE_THE_API)),
    Rule("L7", ("gateway.api",), must_not_import=ABOVE_THE_API),
    Rule(
        "L8",
        ("gateway.service", "gateway.mqtt", "gateway.config", "gateway.pipeline_config"),
        must_not_import=("gateway.commands", "gateway.cli"),
    ),
    Rule("L9", ("gateway.commands",), must_not_import=("gateway.cli",)),
]


@pytest.mark.parametrize("rule", RULES, ids=[r.id for r in RULES])
def test_layer_rule(rule: Rule) -> None:
    assert rule.violations() == []


def _cycles() -> list[list[str]]:
    """Strongly connected components of more than one module (or a module importing
    itself) in the graph of our imports (Tarjan)."""
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for imp in IMPORTS:
        if imp.target in MODULES:
            graph[imp.module].add(imp.target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or v in graph[v]:
                out.append(sorted(comp))

    for m in sorted(graph):
        if m not in index:
            visit(m)
    return out


def test_L10_no_import_cycle() -> None:
    assert _cycles() == []


def _private_uses(module: str) -> list[str]:
    """`_name`s used on another object than self/cls that the module does not define itself,
    and `_name`s imported from a module outside its own package (the modules of one package,
    such as protocol/xbee/, may share their internals by import)."""
    path = MODULES[module]
    source = path.read_text(encoding="utf-8")
    tree = ast.parse(source, str(path))
    bad = []

    def private(name: str) -> bool:
        return name.startswith("_") and not name.startswith("__")

    def defined_here(name: str) -> bool:
        n = re.escape(name)
        definitions = (
            rf"\b(def|class) {n}\b",  # a function, method or class
            rf"\bself\.{n}\s*(:[^=\n]*)?=",  # an instance attribute
            rf"(?m)^\s*{n}\s*[:=]",  # a module or class attribute, a dataclass field
            rf"[\"']{n}[\"']",  # a __slots__ entry
        )
        return any(re.search(d, source) for d in definitions)

    for node in ast.walk(tree):
        source_module = node.module or "" if isinstance(node, ast.ImportFrom) else ""
        own_package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        if (
            isinstance(node, ast.ImportFrom)
            and _ours(source_module)
            and source_module.rpartition(".")[0] != own_package
            and source_module != own_package
        ):
            bad += [
                f"{path.relative_to(ROOT)}:{node.lineno} imports {a.name} from {node.module}"
                for a in node.names
                if private(a.name)
            ]
        elif isinstance(node, ast.Attribute) and private(node.attr):
            owner = node.value
            if isinstance(owner, ast.Name) and owner.id in ("self", "cls"):
                continue
            if not defined_here(node.attr):
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno} uses .{node.attr}")
    return bad


def test_L11_no_private_names_across_modules() -> None:
    assert [use for m in MODULES for use in _private_uses(m)] == []


def test_the_rules_here_are_the_rules_of_docs_architecture_md() -> None:
    written = set(re.findall(r"\*\*(L\d+)\*\*", DOC.read_text(encoding="utf-8")))
    enforced = {r.id for r in RULES} | {
        name.split("_")[1] for name in globals() if re.fullmatch(r"test_L\d+_\w+", name)
    }
    assert written == enforced


def test_the_checks_see_lazy_and_type_checking_imports() -> None:
    """The reader finds imports inside functions and under TYPE_CHECKING: the service's
    uvicorn import and commands/common.py's GatewayService are both of those kinds."""
    found = {(i.module, i.target) for i in IMPORTS}
    assert ("gateway.service", "uvicorn") in found
    assert ("gateway.commands.common", "gateway.service") in found
