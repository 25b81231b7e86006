"""``manifest.json``, the corpus description of contract section 7, read and written once.

``whonet-sim --corpus`` writes it; ``whonet-eval`` takes each log's group from it and
``whonet-train`` what it trained on. Paths inside are relative to the manifest.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from whonetd.errors import LogError

MANIFEST_NAME: Final = "manifest.json"


@dataclass(frozen=True)
class Manifest:
    """A parsed manifest: its top-level keys and its file entries by resolved log path."""

    path: Path
    data: dict[str, Any]
    entries: dict[Path, dict[str, Any]]

    def scenario(self, log: Path) -> str | None:
        """The scenario the manifest gives ``log``, None when it does not list it."""
        entry = self.entries.get(log.resolve())
        return None if entry is None or "scenario" not in entry else str(entry["scenario"])


def read_manifest(path: Path) -> Manifest:
    """Read and check ``path``; LogError naming it when unreadable or without a file list."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise LogError(f"{path}: cannot read manifest: {err}") from None
    files = data.get("files") if isinstance(data, dict) else None
    if not isinstance(files, list):
        raise LogError(f"{path}: manifest has no list of files")
    entries = {
        (path.parent / str(e["log"])).resolve(): e
        for e in files
        if isinstance(e, dict) and "log" in e
    }
    return Manifest(path, data, entries)


def write_manifest(root: Path, doc: dict[str, Any]) -> Path:
    """Write ``doc`` as ``root/manifest.json`` (indented, newline-terminated); its path."""
    path = root / MANIFEST_NAME
    path.write_text(json.dumps(doc, indent=1, sort_keys=False) + "\n", encoding="utf-8")
    return path
