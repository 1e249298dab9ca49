"""Every code name docs/architecture.md puts in backticks exists in the package.

A backticked span counts as a code name when, after dropping a trailing call
``(...)``, it is

* a Python identifier or dotted name (``SlidingModeController``,
  ``controller.step``, ``run.setup.prepare``): its last part must be defined
  (def, class, assignment, annotated field, or ``self.x = ...``) in the package's
  sources; when the parts before it name a module or package of the package
  (``observer.spo_update``, ``ffotsmc_cli.plants.base.Plant``), in that module
  (or imported into it, ``import *`` included), and when they name a class
  (``LogWriter.write_row``), in that class; a bare name may also be one the package
  uses from a library (numba's ``njit``, written ``numba.njit`` in ``jit.py``);
* a file path (``foo.py``, ``run/lockstep.py``, ``plants/``, ``ffotsmc_cli/jit.py``,
  ``tests/test_jit.py``): it must be a file or directory of the repository,
  found as written or as a path under ``ffotsmc_cli/``.

Not code names, by rule: spans with whitespace, ``=``, ``:``, ``[`` or ``...``
(statements, ``--set KEY=VALUE``, TOML tables, ``builtin:`` prefixes); spans
starting with ``-`` or ``/`` (options, the log's topics such as ``/tf``); spans
with other characters (config names such as ``siso/paper-fig3``, operators);
slash paths not ending in ``.py`` or ``/`` (built-in config names); and the words
of the known sets below: the command line's commands and the statuses a run ends
with, which the docs name in backticks but which are strings, not definitions.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "ffotsmc_cli"
DOC = ROOT / "docs" / "architecture.md"

#: Commands of the ``ffotsmc`` command line (``ffotsmc --help``).
CLI_COMMANDS = {
    "run",
    "compare",
    "validate",
    "configs",
    "info",
    "replay",
    "export",
    "identify",
    "init",
    "emulate",
    "sweep",
    "tune",
    "tune-budget",
    "reproduce",
    "report",
}
#: The statuses a run's log closes with.
RUN_STATUSES = {"completed", "interrupted", "diverged", "safety_stop", "crashed"}

IDENT = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*")
PATH = re.compile(r"[\w.]+(/[\w.]+)*(\.py|/)|([\w.]+/)+[\w.]+\.py")
CALL = re.compile(r"^([^()\s]+)\(.*\)$")


def code_names(text: str) -> list[str]:
    """The backticked spans of ``text`` that are code names (module docstring), in order."""
    out = []
    for span in re.findall(r"`([^`\n]+)`", text):
        m = CALL.match(span)
        name = m.group(1) if m else span
        if re.search(r"\s|=|:|\[|\.\.\.", name) or name.startswith(("-", "/")):
            continue
        if name in CLI_COMMANDS or name in RUN_STATUSES:
            continue
        if IDENT.fullmatch(name) or (PATH.fullmatch(name) and "/" in name or name.endswith(".py")):
            out.append(name)
    return out


class Definitions:
    """What the package's sources define, per module and per class."""

    def __init__(self, package: Path = PACKAGE) -> None:
        self.modules: dict[str, set[str]] = {}  # dotted module -> names defined or imported there
        self.classes: dict[str, set[str]] = {}  # class name -> names defined in its body or on self
        self.anywhere: set[str] = set()
        self.external: set[str] = set()  # names the package takes from libraries
        stars: dict[str, list[str]] = {}  # module -> the package's modules it star-imports
        package_name = package.name
        for path in sorted(package.rglob("*.py")):
            parts = list(path.relative_to(package.parent).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            module = ".".join(parts)
            names = self.modules.setdefault(module, set())
            tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
            libraries = _imported_libraries(tree, package_name)
            for node in ast.walk(tree):
                defined = _defined(node)
                names |= defined
                self.anywhere |= defined
                if isinstance(node, (ast.Import, ast.ImportFrom)):
                    names |= {(a.asname or a.name).split(".")[0] for a in node.names if a.name != "*"}
                if isinstance(node, ast.ImportFrom) and node.module and not node.level:
                    if node.module.split(".")[0] == package_name:
                        if any(a.name == "*" for a in node.names):
                            stars.setdefault(module, []).append(node.module)
                    else:
                        self.external |= {a.name for a in node.names}
                if (
                    isinstance(node, ast.Attribute)
                    and isinstance(node.value, ast.Name)
                    and node.value.id in libraries
                ):
                    self.external.add(node.attr)
                if isinstance(node, ast.ClassDef):
                    members = self.classes.setdefault(node.name, set())
                    for sub in ast.walk(node):
                        if sub is not node:
                            members |= _defined(sub)
        for module, sources in stars.items():
            for src in sources:
                self.modules[module] |= {n for n in self.modules.get(src, ()) if not n.startswith("_")}
        # The modules themselves are names too (``urdf_kinematics``, ``controller``).
        self.anywhere |= {m.rpartition(".")[2] for m in self.modules}

    def modules_named(self, dotted: str) -> list[str]:
        """The modules whose dotted name is ``dotted`` or ends with ``.dotted``."""
        return [m for m in self.modules if m == dotted or m.endswith("." + dotted)]

    def exists(self, name: str) -> bool:
        prefix, _, last = name.rpartition(".")
        if not prefix:
            return last in self.anywhere or last in self.external
        mods = self.modules_named(prefix)
        if mods:
            return any(last in self.modules[m] or f"{m}.{last}" in self.modules for m in mods)
        head = prefix.rpartition(".")[2]
        if head in self.classes:
            return last in self.classes[head]
        return last in self.anywhere


def _imported_libraries(tree: ast.Module, package_name: str) -> set[str]:
    """The names under which ``tree`` imports modules from outside the package."""
    return {
        (a.asname or a.name).split(".")[0]
        for n in ast.walk(tree)
        if isinstance(n, ast.Import)
        for a in n.names
        if a.name.split(".")[0] != package_name
    }


def _defined(node: ast.AST) -> set[str]:
    if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
        return {node.name}
    targets: list[ast.AST] = []
    if isinstance(node, ast.Assign):
        targets = list(node.targets)
    elif isinstance(node, (ast.AnnAssign, ast.AugAssign)):
        targets = [node.target]
    out = set()
    for t in targets:
        for sub in ast.walk(t):
            if isinstance(sub, ast.Name):
                out.add(sub.id)
            elif isinstance(sub, ast.Attribute):
                out.add(sub.attr)
    return out


def path_exists(name: str) -> bool:
    rel = name.rstrip("/")
    if (ROOT / rel).exists():
        return True
    return any(p.as_posix().endswith("/" + rel) for p in PACKAGE.rglob("*"))


def missing_names(text: str, defs: Definitions) -> list[str]:
    out = []
    for name in dict.fromkeys(code_names(text)):
        is_path = "/" in name or name.endswith(".py")
        if not (path_exists(name) if is_path else defs.exists(name)):
            out.append(name)
    return out


def test_the_rule_picks_code_names():
    """The rule of the module docstring on spans of each kind."""
    text = (
        "`SlidingModeController`, `controller.step(...)`, `run/lockstep.py`, `plants/`, "
        "`foo.py`, `x, xdot = plant.measure()`, `--set KEY=VALUE`, `[plant]`, `/tf`, "
        "`siso/paper-fig3`, `sweeps/...`, `builtin:`, `+=`, `run`, `diverged`, `prepare(...) -> Session`"
    )
    assert code_names(text) == [
        "SlidingModeController",
        "controller.step",
        "run/lockstep.py",
        "plants/",
        "foo.py",
    ]


def test_the_check_finds_what_exists_and_what_does_not():
    """Names the package defines pass, in their module or class; names it does not fail."""
    defs = Definitions()
    for name in ("SlidingModeController", "controller.step", "observer.spo_update", "LogWriter.write_row"):
        assert defs.exists(name), name
    for name in ("no_such_function", "observer.no_such_kernel", "LogWriter.no_such_method"):
        assert not defs.exists(name), name
    assert path_exists("run/lockstep.py") and path_exists("plants/") and not path_exists("run/no_such.py")


def test_the_known_sets_are_what_they_say():
    """The skipped words are the command line's commands and strings the package uses
    as run statuses, so the rule skips no code name by accident."""
    from ffotsmc_cli.cli.app import app

    commands = {c.name or c.callback.__name__ for c in app.registered_commands}
    commands |= {g.name for g in app.registered_groups}
    assert commands == CLI_COMMANDS
    strings = {
        n.value
        for p in PACKAGE.rglob("*.py")
        for n in ast.walk(ast.parse(p.read_text(encoding="utf-8")))
        if isinstance(n, ast.Constant) and isinstance(n.value, str)
    }
    assert strings >= RUN_STATUSES


def test_architecture_names_exist():
    """Every code name in docs/architecture.md's backticks is a file or a definition of the package."""
    missing = missing_names(DOC.read_text(encoding="utf-8"), Definitions())
    print("\n".join(missing))
    assert not missing, f"docs/architecture.md names what the package does not define: {', '.join(missing)}"
