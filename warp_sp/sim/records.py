"""Record files: one JSON line per closed-loop run, appended and flushed as runs end, resumable."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Union

PathLike = Union[str, os.PathLike]


def read_records(path: PathLike) -> list:
    """Every complete JSON-line record of a file, in order.  A line cut by a kill (invalid
    JSON) is left out; a missing file gives []."""
    path = Path(path)
    if not path.exists():
        return []
    out = []
    with open(path) as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out


def prepare_records(out_jsonl: Path, resume: bool) -> set:
    """Get a JSON-lines results file ready for appending: with ``resume`` a last line cut by a
    kill is dropped and the scenario ids already there are returned; without it the file is
    emptied.  The folder is created."""
    out = Path(out_jsonl)
    out.parent.mkdir(parents=True, exist_ok=True)
    if resume:
        _repair_tail(out)
        return done_ids(out)
    out.write_text("", encoding="utf-8")
    return set()


def done_ids(out_jsonl: Path) -> set:
    """Scenario ids already in a JSON-lines results file (a line cut by a kill is ignored)."""
    return {r["scenario_id"] for r in read_records(out_jsonl) if "scenario_id" in r}


def _repair_tail(out_jsonl: Path) -> None:
    """Drop a last line cut by a kill (no trailing newline / invalid JSON) before appending."""
    if not out_jsonl.exists():
        return
    data = out_jsonl.read_bytes()
    if not data or data.endswith(b"\n"):
        return
    cut = data.rfind(b"\n") + 1
    with open(out_jsonl, "wb") as f:
        f.write(data[:cut])


def load_records(path: Union[str, os.PathLike]) -> list:
    """All JSON-line records of a results file (skipped ones included)."""
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


__all__ = ["read_records", "prepare_records", "done_ids", "load_records"]
