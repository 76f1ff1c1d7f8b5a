"""Move training runs through a lent device machine's $OUT folder and back (standard library only).

What comes back from a device call is limited: at most ``max_files`` (8) files in $OUT, each at
most ``max_file_mib`` (16 MiB), ``max_total_mib`` (64 MiB) together.  ``pack`` fits the runs of a
runs folder (one sub-folder per model, written by training/train.py) into that, by priority:

  1. ``summary.tgz``: every run's history.jsonl, summary.json, config.json and *.log, plus
     ``pack.json`` (what is in $OUT, what was left out and why);
  2. ``<run>.best.tar``: each run's best_fp16.pt (the deployment weights), in run order; the weights
     of at most a quarter of a file each travel together as ``small.best.tar`` (fewer files);
  3. ``<run>.epochs.tar``: each run's epochs/*.pt (``training.train --keep-epochs``: every validated
     epoch's fp16 weights, for a later offline selection), in run order;
  4. ``<run>.last.tar``: each run's last.pt (the resume state), in run order.

A tar larger than one file is split into ``<name>.00``, ``<name>.01``, ... (join with cat).  An item
that does not fit the remaining file count or size is left out whole (named in pack.json).
Unchanged items are not rewritten, so ``pack`` can run every minute while training goes on; each
file is replaced atomically, and files of an older pack that are no longer planned are removed.

``restore`` is the inverse, for the next call: from a folder holding a previous call's $OUT files
it re-creates runs/<run>/ (history, summaries, logs, best_fp16.pt, last.pt), so that
``training.train --resume`` continues where the last call stopped.

    python -m tools.remote.device_io pack --runs /tmp/sp_runs --out "$OUT" --order full,no_gen
    python -m tools.remote.device_io restore --src .devruns --runs /tmp/sp_runs
"""
from __future__ import annotations

import argparse
import io
import json
import os
import re
import sys
import tarfile
import time
from typing import Iterable, Optional, Sequence

MIB = 1 << 20
SMALL_FILES = ("history.jsonl", "summary.json", "config.json")
PACK_FORMAT = "warp_sp.device_pack/1"
_NAME_OK = re.compile(r"^[A-Za-z0-9._-]+$")

__all__ = ["fit", "pack", "plan", "restore"]


def _runs(runs_dir: str, order: Optional[Sequence[str]]) -> list[str]:
    names = sorted(d for d in os.listdir(runs_dir) if os.path.isdir(os.path.join(runs_dir, d))) \
        if os.path.isdir(runs_dir) else []
    for n in names:
        if not _NAME_OK.match(n):
            raise ValueError(f"{runs_dir}/{n}: run names may use letters, digits, '.', '_' and '-' only")
    if order:
        first = [n for n in order if n in names]
        names = first + [n for n in names if n not in first]
    return names


def _signature(paths: Iterable[str]) -> list:
    out = []
    for p in paths:
        st = os.stat(p)
        out.append([p, st.st_size, st.st_mtime_ns])
    return out


def fit(candidates: Sequence[tuple[str, str, str, int]], max_files: int = 8, max_file_mib: float = 16.0,
        max_total_mib: float = 64.0, summary_reserve_mib: float = 1.0) -> tuple[list[dict], list[dict], int]:
    """Greedy fit of (name, run, source, bytes) candidates, in priority order, after summary.tgz:
    -> (items, left_out, part_bytes).  Tar sizes are the member size plus 10 KiB (headers and
    padding); parts are ``max_file_mib`` minus 64 KiB, so that every part stays within the limit."""
    part = int(max_file_mib * MIB) - 64 * 1024
    budget_files = int(max_files) - 1
    budget_bytes = int(max_total_mib * MIB) - int(summary_reserve_mib * MIB)
    items, left = [], []
    for name, run, src, size in candidates:
        est = int(size) + 10 * 1024
        n_parts = max(1, -(-est // part))
        if n_parts > budget_files or est > budget_bytes:
            why = (f"needs {n_parts} file(s), {budget_files} left" if n_parts > budget_files
                   else f"needs {est / MIB:.1f} MiB, {budget_bytes / MIB:.1f} MiB left")
            left.append({"name": name, "run": run, "source": src, "reason": why})
            continue
        items.append({"name": name, "kind": name.rsplit(".", 2)[-2], "run": run,
                      "sources": list(src) if isinstance(src, (list, tuple)) else [src],
                      "n_parts": n_parts, "est_bytes": est})
        budget_files -= n_parts
        budget_bytes -= est
    return items, left, part


def plan(runs_dir: str, order: Optional[Sequence[str]] = None, max_files: int = 8, max_file_mib: float = 16.0,
         max_total_mib: float = 64.0) -> dict:
    """What ``pack`` would write: {"items": [...], "left_out": [...], "part_bytes": int}.  Each item:
    name, kind (summary / best / last), run, sources, n_parts, est_bytes (see ``fit``)."""
    runs = _runs(runs_dir, order)
    small = []
    for r in runs:
        d = os.path.join(runs_dir, r)
        small += [os.path.join(d, f) for f in sorted(os.listdir(d)) if f in SMALL_FILES or f.endswith(".log")]
    cands = []
    part_est = int(max_file_mib * MIB) - 64 * 1024
    for kind, fname in (("best", "best_fp16.pt"), ("epochs", "epochs"), ("last", "last.pt")):
        if kind == "best":  # small weights travel together (one file), where the first of them ranks
            small_w = [r for r in runs if os.path.isfile(os.path.join(runs_dir, r, fname))
                       and os.path.getsize(os.path.join(runs_dir, r, fname)) <= part_est // 4]
            if len(small_w) > 1:
                srcs = [os.path.join(runs_dir, r, fname) for r in small_w]
                group = ("small.best.tar", ",".join(small_w), srcs, sum(os.path.getsize(x) + 1024 for x in srcs))
        for r in runs:
            src = os.path.join(runs_dir, r, fname)
            if kind == "best" and len(small_w) > 1 and r in small_w:
                if r == small_w[0]:
                    cands.append(group)
                continue
            if kind == "epochs":  # training.train --keep-epochs: every validated epoch's fp16 weights
                eps = sorted(os.path.join(src, f) for f in os.listdir(src) if f.endswith(".pt")) \
                    if os.path.isdir(src) else []
                if eps:
                    cands.append((f"{r}.epochs.tar", r, eps, sum(os.path.getsize(e) + 1024 for e in eps)))
            elif os.path.isfile(src):
                cands.append((f"{r}.{kind}.tar", r, src, os.path.getsize(src)))
    items, left, part = fit(cands, max_files, max_file_mib, max_total_mib)
    summary = {"name": "summary.tgz", "kind": "summary", "run": None, "sources": small, "n_parts": 1,
               "est_bytes": MIB}
    return {"items": [summary] + items, "left_out": left, "part_bytes": part}


def _tar_bytes(sources: list[str], runs_dir: str, gz: bool) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz" if gz else "w") as tf:
        for src in sources:
            tf.add(src, arcname=os.path.relpath(src, runs_dir))
    return buf.getvalue()


def _write_atomic(path: str, data: bytes) -> None:
    tmp = os.path.join(os.path.dirname(path), "." + os.path.basename(path) + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def pack(runs_dir: str, out_dir: str, order: Optional[Sequence[str]] = None, max_files: int = 8,
         max_file_mib: float = 16.0, max_total_mib: float = 64.0, state_dir: Optional[str] = None) -> dict:
    """Write the plan's files into ``out_dir`` (see the module docstring); returns pack.json's dict.
    ``state_dir`` (default ``runs_dir``) keeps the signatures of what was written last time."""
    os.makedirs(out_dir, exist_ok=True)
    p = plan(runs_dir, order, max_files, max_file_mib, max_total_mib)
    state_path = os.path.join(state_dir or runs_dir, ".pack_state.json")
    try:
        with open(state_path) as f:
            prev = json.load(f)
    except (OSError, ValueError):
        prev = {}
    written: dict[str, list[str]] = {}
    new_state = {}
    for it in p["items"]:
        if it["kind"] == "summary":
            continue
        sig = _signature(it["sources"])
        files = [it["name"]] if it["n_parts"] == 1 else [f"{it['name']}.{k:02d}" for k in range(it["n_parts"])]
        old = prev.get(it["name"])
        if old and old["sig"] == sig and all(os.path.isfile(os.path.join(out_dir, f)) for f in old["files"]):
            written[it["name"]] = old["files"]
            new_state[it["name"]] = old
            continue
        data = _tar_bytes(it["sources"], runs_dir, gz=False)
        chunks = [data[a:a + p["part_bytes"]] for a in range(0, len(data), p["part_bytes"])]
        files = [it["name"]] if len(chunks) == 1 else [f"{it['name']}.{k:02d}" for k in range(len(chunks))]
        for f, chunk in zip(files, chunks):
            _write_atomic(os.path.join(out_dir, f), chunk)
        written[it["name"]] = files
        new_state[it["name"]] = {"sig": sig, "files": files}
    info = {"format": PACK_FORMAT, "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "runs": _runs(runs_dir, order),
            "files": {k: v for k, v in written.items()}, "left_out": p["left_out"],
            "limits": {"max_files": max_files, "max_file_mib": max_file_mib, "max_total_mib": max_total_mib},
            "join": "cat NAME.00 NAME.01 ... > NAME (then tar -xf NAME), or python -m tools.remote.device_io restore"}
    sources = [s for it in p["items"] if it["kind"] == "summary" for s in it["sources"]]
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        for src in sources:
            tf.add(src, arcname=os.path.relpath(src, runs_dir))
        blob = json.dumps(info, indent=2).encode()
        ti = tarfile.TarInfo("pack.json")
        ti.size, ti.mtime = len(blob), int(time.time())
        tf.addfile(ti, io.BytesIO(blob))
    _write_atomic(os.path.join(out_dir, "summary.tgz"), buf.getvalue())
    keep = {"summary.tgz"} | {f for files in written.values() for f in files}
    for f in os.listdir(out_dir):
        if f not in keep and (f.endswith(".tar") or re.search(r"\.tar\.\d\d$", f)):
            os.remove(os.path.join(out_dir, f))
    with open(state_path, "w") as f:
        json.dump(new_state, f)
    return info


def _safe_extract(tf: tarfile.TarFile, dest: str) -> None:
    root = os.path.realpath(dest)
    for m in tf.getmembers():
        target = os.path.realpath(os.path.join(dest, m.name))
        if not (target == root or target.startswith(root + os.sep)) or not (m.isfile() or m.isdir()):
            raise ValueError(f"refusing tar member {m.name!r} (outside {dest} or not a plain file)")
    try:
        tf.extractall(dest, filter="data")
    except TypeError:  # Python without extraction filters (< 3.11.4): members were checked above
        tf.extractall(dest)


def restore(src_dir: str, runs_dir: str) -> list[str]:
    """Unpack a previous call's $OUT files (``src_dir``) into ``runs_dir``; returns the runs found.
    Split tars are joined first.  A restored run continues with ``training.train --resume``."""
    if not os.path.isdir(src_dir):
        raise FileNotFoundError(f"{src_dir}: no such folder (the previous call's $OUT files)")
    os.makedirs(runs_dir, exist_ok=True)
    files = sorted(os.listdir(src_dir))
    tars: dict[str, list[str]] = {}
    for f in files:
        m = re.match(r"^(.+\.tar)(?:\.(\d\d))?$", f)
        if m:
            tars.setdefault(m.group(1), []).append(f)
    expected: dict = {}
    if "summary.tgz" in files:
        with tarfile.open(os.path.join(src_dir, "summary.tgz"), "r:gz") as tf:
            _safe_extract(tf, runs_dir)
        try:
            with open(os.path.join(runs_dir, "pack.json")) as f:
                expected = json.load(f).get("files", {})
        except (OSError, ValueError):
            expected = {}
    for name, want in expected.items():  # every part that pack wrote must be here
        missing = [p for p in want if p not in files]
        if missing:
            raise ValueError(f"{src_dir}: incomplete parts of {name}: missing {missing}")
    for name, parts in sorted(tars.items()):
        parts = sorted(parts)
        if len(parts) > 1 and parts != [f"{name}.{k:02d}" for k in range(len(parts))]:
            raise ValueError(f"{src_dir}: incomplete parts of {name}: {parts}")
        data = b"".join(open(os.path.join(src_dir, p), "rb").read() for p in parts)
        try:
            with tarfile.open(fileobj=io.BytesIO(data), mode="r:") as tf:
                _safe_extract(tf, runs_dir)
        except tarfile.TarError as e:
            raise ValueError(f"{src_dir}: {name} is incomplete or damaged ({e})") from None
    stray = os.path.join(runs_dir, "pack.json")
    if os.path.isfile(stray):
        os.replace(stray, os.path.join(runs_dir, ".restored_pack.json"))
    return _runs(runs_dir, None)


def pack_dataset(data_dir: str, out_tar: str, splits: Sequence[str] = ("train",), val_scenarios: int = 0) -> dict:
    """One uncompressed tar of what training reads from a dataset folder (manifest.json,
    samples.npz, scenes/<id>.npz), cut to ``splits`` plus the first ``val_scenarios`` val
    scenarios: a device call carries one file (few disk blocks) instead of thousands, and no
    problems/ (only the offline metrics read them).  Returns the counts and the size."""
    import numpy as np
    code = {"train": 0, "val": 1}
    with np.load(os.path.join(data_dir, "samples.npz"), allow_pickle=False) as z:
        arrs = {k: z[k] for k in z.files}
    keep = np.isin(arrs["split"], [code[s] for s in splits])
    if val_scenarios > 0:
        val_idx = np.unique(arrs["scenario_index"][arrs["split"] == 1])[:val_scenarios]
        keep |= np.isin(arrs["scenario_index"], val_idx) & (arrs["split"] == 1)
    used = np.unique(arrs["scenario_index"][keep])
    remap = np.full(len(arrs["scenario_ids"]), -1, np.int64)
    remap[used] = np.arange(len(used))
    n = len(arrs["split"])
    cut = {k: (v[keep] if v.ndim and len(v) == n and k != "scenario_ids" else v) for k, v in arrs.items()}
    cut["scenario_ids"] = arrs["scenario_ids"][used]
    cut["scenario_index"] = remap[arrs["scenario_index"][keep]].astype(np.int32)
    buf = io.BytesIO()
    np.savez_compressed(buf, **cut)
    with tarfile.open(out_tar, "w") as tf:
        for name in ("manifest.json", "stats.json"):
            f = os.path.join(data_dir, name)
            if os.path.isfile(f):
                tf.add(f, arcname=name)
        info = tarfile.TarInfo("samples.npz")
        info.size = buf.tell()
        buf.seek(0)
        tf.addfile(info, buf)
        for sid in cut["scenario_ids"]:
            tf.add(os.path.join(data_dir, "scenes", f"{sid}.npz"), arcname=f"scenes/{sid}.npz")
    return {"samples": int(keep.sum()), "scenarios": int(len(used)), "mib": os.path.getsize(out_tar) / MIB}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.remote.device_io", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("pack", help="fit the runs into an $OUT folder")
    a.add_argument("--runs", required=True)
    a.add_argument("--out", required=True)
    a.add_argument("--order", default="", help="comma-separated run names, highest priority first")
    a.add_argument("--max-files", type=int, default=8)
    a.add_argument("--max-file-mib", type=float, default=16.0)
    a.add_argument("--max-total-mib", type=float, default=64.0)
    a.add_argument("--quiet", action="store_true")
    b = sub.add_parser("restore", help="unpack a previous call's $OUT files into a runs folder")
    b.add_argument("--src", required=True)
    b.add_argument("--runs", required=True)
    c = sub.add_parser("dataset", help="one tar of a dataset's training inputs (manifest, samples, BEV scenes)")
    c.add_argument("--data", required=True)
    c.add_argument("--out", required=True, metavar="FILE.tar")
    c.add_argument("--splits", default="train", help="comma-separated: train, val (default train)")
    c.add_argument("--val-scenarios", type=int, default=0, help="also the first K val scenarios (validation)")
    args = ap.parse_args(argv)
    if args.cmd == "dataset":
        try:
            info = pack_dataset(args.data, args.out, [x for x in args.splits.split(",") if x], args.val_scenarios)
        except (OSError, KeyError, ValueError) as e:
            print(f"device_io dataset: {e}", file=sys.stderr)
            return 2
        print(f"dataset: {info['samples']} samples of {info['scenarios']} scenarios, {info['mib']:.1f} MiB in {args.out}")
        return 0
    try:
        if args.cmd == "pack":
            info = pack(args.runs, args.out, [s for s in args.order.split(",") if s], args.max_files,
                        args.max_file_mib, args.max_total_mib)
            if not args.quiet:
                n = sum(len(v) for v in info["files"].values()) + 1
                size = sum(os.path.getsize(os.path.join(args.out, f)) for f in os.listdir(args.out)
                           if os.path.isfile(os.path.join(args.out, f)))
                print(f"pack: {n} files, {size / MIB:.1f} MiB in {args.out}: summary.tgz "
                      + " ".join(f for v in info["files"].values() for f in v)
                      + "".join(f" | left out {x['name']} ({x['reason']})" for x in info["left_out"]), flush=True)
        else:
            runs = restore(args.src, args.runs)
            print(f"restore: {len(runs)} runs in {args.runs}: {' '.join(runs) or '-'}", flush=True)
    except (OSError, ValueError, tarfile.TarError) as e:
        print(f"device_io {args.cmd}: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
