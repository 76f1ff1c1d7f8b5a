"""Where the package and the checkout it belongs to lie (decided once, here).

``PACKAGE`` is the ``warp_sp`` folder; ``CHECKOUT`` the folder that holds it: the source
checkout after ``pip install -e .`` (with ``data/``, ``eval/``, ``training/`` beside it), or
site-packages after a regular install."""
from __future__ import annotations

from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1]
CHECKOUT = PACKAGE.parent
ASSETS = PACKAGE / "assets"
DATA = CHECKOUT / "data"
#: where runs and tools write by default (git-ignored): nothing a tool writes by default is tracked
RUNS = CHECKOUT / "runs"

__all__ = ["PACKAGE", "CHECKOUT", "ASSETS", "DATA", "RUNS"]
