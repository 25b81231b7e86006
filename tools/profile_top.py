"""The top entries of a pyinstrument profile: inclusive and self time per function.

    python -m pyinstrument -r pyisession -o run.pyisession -m whonetd.run.cli --replay LOG --fast
    python tools/profile_top.py run.pyisession [N]

A flame graph's widest boxes as two lists (pyinstrument is in the bench extra).
"""

from __future__ import annotations

import sys
from collections import defaultdict
from typing import Any

from pyinstrument.session import Session

#: Frames of the interpreter and the profiler themselves, left out of the lists.
_NOISE = ("runpy", "pyinstrument", "<string>")


def main() -> None:
    """Print the N widest functions by inclusive time, then by self time."""
    session = Session.load(sys.argv[1])
    top = int(sys.argv[2]) if len(sys.argv) > 2 else 25
    root = session.root_frame()
    assert root is not None
    inclusive: dict[str, float] = defaultdict(float)
    own: dict[str, float] = defaultdict(float)

    def walk(frame: Any, above: frozenset[str]) -> None:
        key = f"{frame.function}  {frame.file_path_short}:{frame.line_no}"
        own[key] += frame.total_self_time
        if key not in above:  # recursion counts once
            inclusive[key] += frame.time
        for child in frame.children:
            walk(child, above | {key})

    walk(root, frozenset())
    total = root.time
    print(f"total {total:.2f} s")
    for title, table in (("inclusive", inclusive), ("self", own)):
        print(f"-- {title} --")
        rows = [(k, v) for k, v in table.items() if not any(n in k for n in _NOISE)]
        for key, value in sorted(rows, key=lambda kv: -kv[1])[:top]:
            print(f"{100 * value / total:5.1f} %  {key}")


if __name__ == "__main__":
    main()
