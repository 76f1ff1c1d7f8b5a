"""Where a result came from: the code commit.  Kept for existing imports; the one
implementation lives in ``warp_sp.app.meta`` with the other machine and version metadata."""
from __future__ import annotations

from .meta import git_commit, git_info

__all__ = ["git_commit", "git_info"]
