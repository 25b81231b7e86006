"""Import time and resident memory of the daemon's modules, in a fresh interpreter.

    PYTHONPATH=. python tools/daemon_import_cost.py [--without PACKAGE ...]

``--without asammdf`` makes that package unimportable, as on an install without the
extra that brings it (python-can imports asammdf whenever it is installed). Prints one
JSON line: milliseconds to import, VmRSS after it, modules loaded, and which extras'
packages were imported.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from importlib.abc import MetaPathFinder
from typing import Any

EXTRAS = ("matplotlib", "torch", "onnx", "asammdf", "pandas", "serial", "pyinstrument")


class _Without(MetaPathFinder):
    """Refuses the named top-level packages."""

    def __init__(self, names: list[str]) -> None:
        self.names = set(names)

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> None:
        """Raise ImportError for a refused package, else let the other finders look."""
        if name.split(".")[0] in self.names:
            raise ImportError(f"{name} refused by --without")


def main() -> None:
    """Import the daemon's entry points, timed; report RSS."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--without", nargs="*", default=[], metavar="PACKAGE")
    args = p.parse_args()
    sys.meta_path.insert(0, _Without(args.without))
    started = time.perf_counter()
    import whonetd.run.app
    import whonetd.run.cli
    import whonetd.run.daemon
    import whonetd.shell.live
    import whonetd.shell.server  # noqa: F401 - the daemon's modules, imported for the cost

    ms = 1000.0 * (time.perf_counter() - started)
    with open("/proc/self/status", encoding="ascii") as status:
        rss = next(float(line.split()[1]) / 1024.0 for line in status if line.startswith("VmRSS"))
    print(
        json.dumps(
            {
                "import_ms": round(ms),
                "rss_mb": round(rss, 1),
                "modules": len(sys.modules),
                "extras_imported": [m for m in EXTRAS if m in sys.modules],
                "python": sys.executable,
            }
        )
    )


if __name__ == "__main__":
    main()
