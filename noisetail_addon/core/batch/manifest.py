"""The batch's memory: a JSON-lines manifest in OUT, atomic output files, option hashes.

``OUT/manifest.jsonl`` gets one line per event, appended (and flushed to disk) by the one process
that drives the batch as each take ends: ``{"kind": "take", "take": ID, "status": "done" | "failed" |
"retry", ...}`` and ``{"kind": "run", ...}`` at the start and end of a run. The last line of a
take is its state. A power cut can tear only the line being written; reading skips a line that
is not JSON (it is the last one) and says so. Format: docs/batch.md.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import uuid
from contextlib import contextmanager
from pathlib import Path

MANIFEST_NAME = "manifest.jsonl"
MANIFEST_FORMAT = "noisetail-batch-manifest-1"
PARTIAL_MARK = ".partial-"  # in the name of an output being written (see atomic_path)
STATUS_DONE, STATUS_FAILED, STATUS_RETRY = "done", "failed", "retry"


@contextmanager
def atomic_path(path: Path):
    """Yield a temporary path beside ``path`` (same folder, so the rename is atomic; same suffix,
    so writers that pick a format by suffix behave); on success it replaces ``path``, on error it
    is removed. A killed process leaves only a hidden ``.NAME.partial-*`` file, never a half ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.stem}{PARTIAL_MARK}{os.getpid()}-{uuid.uuid4().hex[:8]}{path.suffix}")
    try:
        yield temporary
        os.replace(temporary, path)
    finally:
        if temporary.exists():
            temporary.unlink()


def write_json_atomic(path: Path, data) -> None:
    with atomic_path(path) as temporary:
        temporary.write_text(json.dumps(data, indent=1) + "\n")


def remove_partials(folder: Path) -> list[Path]:
    """Remove what killed writers left under ``folder`` (call when no writer runs)."""
    left = [p for p in Path(folder).rglob(f".*{PARTIAL_MARK}*") if p.is_file()]
    for path in left:
        path.unlink()
    return left


def options_hash(options: dict) -> str:
    """A stable hash of everything besides the take's bytes that decides a solve's outputs."""
    text = json.dumps(options, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class Manifest:
    """``OUT/manifest.jsonl``: appended as takes end, read back for resume."""

    def __init__(self, out: Path):
        self.path = Path(out) / MANIFEST_NAME
        self.notes: list[str] = []
        self.rows: dict[str, dict] = {}  # take id -> its last row
        self.history: dict[str, list[dict]] = {}  # take id -> all its rows, in order
        if self.path.exists():
            self._read()

    def _read(self) -> None:
        with self.path.open("r", encoding="utf-8") as handle:
            for number, line in enumerate(handle, 1):
                if not line.strip():
                    continue
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:
                    self.notes.append(f"{self.path}: line {number} is not JSON (a write cut short); ignored")
                    continue
                if row.get("kind") == "take" and "take" in row:
                    self.rows[row["take"]] = row
                    self.history.setdefault(row["take"], []).append(row)

    def append(self, row: dict) -> None:
        row = {"format": MANIFEST_FORMAT, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **row}
        line = json.dumps(row, default=str, separators=(",", ":")) + "\n"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a", encoding="utf-8") as handle:
            handle.write(line)
            handle.flush()
            os.fsync(handle.fileno())
        if row.get("kind") == "take":
            self.rows[row["take"]] = row
            self.history.setdefault(row["take"], []).append(row)

    def settled(self, take_id: str, checksum: str, options: str, out: Path) -> str | None:
        """STATUS_DONE: done before with these bytes and options, its outputs all still there;
        STATUS_FAILED: failed before on these very bytes (its input: it would fail again); else None."""
        row = self.rows.get(take_id)
        if not row or row.get("checksum") != checksum or row.get("options_hash") != options:
            return None
        if row.get("status") == STATUS_FAILED and row.get("error_kind") == "input":
            return STATUS_FAILED
        if row.get("status") != STATUS_DONE:
            return None
        outputs_there = all((Path(out) / relative).is_file() for relative in row.get("outputs", {}).values())
        return STATUS_DONE if outputs_there else None
