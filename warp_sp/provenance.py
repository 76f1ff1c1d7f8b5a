"""Where a result came from: the code commit, recorded in every benchmark, dataset and run manifest."""
from __future__ import annotations

import os
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def git_info() -> dict:
    """{"commit", "dirty" (tracked files only), "source"}.  Falls back to $WARP_SP_COMMIT where the
    checkout has no git (e.g. the copy on the GPU machine)."""
    def run(*a):
        return subprocess.run(["git", *a], cwd=REPO, capture_output=True, text=True, timeout=10)

    out = {"commit": None, "dirty": None, "source": "git"}
    try:
        r = run("rev-parse", "HEAD")
        if r.returncode == 0:
            out["commit"] = r.stdout.strip()
            st = run("status", "--porcelain", "--untracked-files=no")
            out["dirty"] = bool(st.stdout.strip()) if st.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        pass
    if out["commit"] is None and os.environ.get("WARP_SP_COMMIT"):
        out.update(commit=os.environ["WARP_SP_COMMIT"], dirty=None, source="env WARP_SP_COMMIT")
    return out


def git_commit() -> str:
    """The commit as one string, "-dirty" appended when tracked files differ; "unknown" if none."""
    g = git_info()
    if g["commit"] is None:
        return "unknown"
    return g["commit"] + ("-dirty" if g["dirty"] else "")
