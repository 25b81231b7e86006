"""The core stays pure: its modules import only the core, the numeric libraries and pure stdlib.

Read from the source with ``ast`` (nothing is imported), so a lazy import inside a function
counts as much as one at the top. Time comes from the frames, files come from
:mod:`whonetd.shell.loaders`, sockets and threads live in the shell.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

CORE = Path(__file__).resolve().parent.parent / "whonetd" / "core"
CORE_MODULES = sorted(p for p in CORE.glob("*.py") if p.name != "__init__.py")

#: Third-party packages the core may use (python-can only for its Message record).
THIRD_PARTY = {"numpy", "pyproj", "onnxruntime", "cantools"}
FROM_CAN = {"Message"}
#: Standard-library modules without I/O, clocks, threads or processes.
PURE_STDLIB = {
    "__future__",
    "abc",
    "bisect",
    "collections",
    "contextlib",
    "copy",
    "dataclasses",
    "datetime",
    "enum",
    "functools",
    "hashlib",
    "heapq",
    "itertools",
    "json",
    "logging",
    "math",
    "numbers",
    "operator",
    "pathlib",
    "re",
    "statistics",
    "struct",
    "typing",
}
#: The project's modules outside the core that it may use, and which names: exceptions,
#: and the config's records and tables (not its TOML loader, which reads files).
OUTSIDE = {
    "whonetd.errors": None,
    "whonetd.config": {
        "Config",
        "COORDINATE_ROLES",
        "DIR_ROLES",
        "GNSS_QUALITY_ROLE",
        "HEMISPHERE_ROLES",
        "WHEEL_ROLES",
        "WHEEL_UNITS",
        "YAW_DIR_ROLE",
        "YAW_QUALITY_ROLE",
        "YAW_UNITS",
        "normalise_unit",
    },
}
#: Never in the core, whatever the lists above say.
FORBIDDEN = {
    "time",
    "socket",
    "asyncio",
    "threading",
    "subprocess",
    "selectors",
    "signal",
    "termios",
    "os",
    "io",
    "multiprocessing",
    "concurrent",
}
#: Calls that read or write files.
FILE_CALLS = {"open", "read_text", "read_bytes", "write_text", "write_bytes", "unlink", "mkdir"}


def _violations(path: Path) -> list[str]:
    """Every import or file call in ``path`` that the core may not make."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: list[str] = []

    def check(module: str, names: list[str], line: int) -> None:
        top = module.split(".")[0]
        if top in FORBIDDEN:
            found.append(f"{path.name}:{line}: imports {module}")
        elif module == "whonetd.core" or module.startswith("whonetd.core."):
            return
        elif module in OUTSIDE:
            allowed = OUTSIDE[module]
            bad = [n for n in names if allowed is not None and n not in allowed]
            if bad or (allowed is not None and not names):
                found.append(
                    f"{path.name}:{line}: imports {', '.join(bad) or module} from {module}"
                )
        elif top == "can":
            if module != "can" or not names or set(names) - FROM_CAN:
                found.append(f"{path.name}:{line}: imports {module} {names} (only Message)")
        elif top not in THIRD_PARTY and top not in PURE_STDLIB:
            found.append(f"{path.name}:{line}: imports {module}")

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                check(alias.name, [], node.lineno)
        elif isinstance(node, ast.ImportFrom):
            module = ("." * node.level) + (node.module or "")
            if node.level:
                module = "whonetd.core" + ("." + node.module if node.module else "")
            check(module, [a.name for a in node.names], node.lineno)
        elif isinstance(node, ast.Call):
            func = node.func
            name = (
                func.id
                if isinstance(func, ast.Name)
                else func.attr
                if isinstance(func, ast.Attribute)
                else None
            )
            if name in FILE_CALLS:
                found.append(f"{path.name}:{node.lineno}: calls {name}()")
    return found


def test_the_core_has_modules_to_check() -> None:
    names = {p.stem for p in CORE_MODULES}
    assert {"pipeline", "signals", "model", "fusion", "window", "layout"} <= names


@pytest.mark.parametrize("path", CORE_MODULES, ids=lambda p: p.stem)
def test_core_module_imports_only_pure_things(path: Path) -> None:
    assert _violations(path) == []


def test_errors_module_is_pure_too() -> None:
    errors = CORE.parent / "errors.py"
    tree = ast.parse(errors.read_text(encoding="utf-8"))
    imported = {
        (n.module or "").split(".")[0] if isinstance(n, ast.ImportFrom) else a.name.split(".")[0]
        for n in ast.walk(tree)
        if isinstance(n, ast.Import | ast.ImportFrom)
        for a in n.names
    }
    assert imported <= PURE_STDLIB


def test_the_checker_catches_what_it_must(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text(
        "import time\n"
        "from can import Bus\n"
        "from whonetd.config import load_config\n"
        "import requests\n"
        "def f(p):\n"
        "    import socket\n"
        "    return open(p).read() + p.read_text()\n",
        encoding="utf-8",
    )
    found = _violations(bad)
    assert sorted(f.split(": ", 1)[1] for f in found) == sorted(
        [
            "imports time",
            "imports can ['Bus'] (only Message)",
            "imports load_config from whonetd.config",
            "imports requests",
            "imports socket",
            "calls open()",
            "calls read_text()",
        ]
    )
