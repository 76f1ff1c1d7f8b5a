"""The console scripts' trampoline: the one place of the library that names the programs.

Only ``warp_sp`` and ``kernels`` are installed packages.  ``eval/`` and ``training/`` are programs of
the source checkout (``python -m eval.sweep``, the design card's commands): they read the
checkout's ``data/`` and write its run folders, and their generic names stay out of site-packages.
After ``pip install -e .`` the console scripts of ``pyproject.toml`` (``warp-sp-sweep``, ...) run
those programs from the checkout that ``warp_sp`` points to; from a regular install there is no
checkout, and the script says so in one line.
"""
from __future__ import annotations

import importlib
import sys
from typing import Callable, Optional

from ..core.paths import CHECKOUT

#: Console script -> the program module of the checkout whose ``main(argv)`` it runs.
PROGRAMS = {
    "warp-sp-sweep": "eval.sweep",
    "warp-sp-closed-loop": "eval.closed_loop",
    "warp-sp-figures": "eval.figures",
    "warp-sp-record": "training.record",
    "warp-sp-train": "training.train",
}
EXIT_USAGE = 2


def run_program(module: str, argv: Optional[list] = None) -> int:
    """Run ``<module>.main(argv)`` of the source checkout this ``warp_sp`` belongs to."""
    root = CHECKOUT
    top = module.split(".")[0]
    if not (root / top / "__init__.py").is_file():
        print(f"{module}: this warp_sp is not a source checkout ({root} has no {top}/); install it with "
              f"`pip install -e .` from the checkout, or run `python -m {module}` there", file=sys.stderr)
        return EXIT_USAGE
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    rc = importlib.import_module(module).main(argv)
    return rc if isinstance(rc, int) else 0


def _entry(script: str) -> Callable[[], None]:
    def entry() -> None:
        sys.exit(run_program(PROGRAMS[script]))
    entry.__name__ = script.replace("-", "_")
    entry.__doc__ = f"Console script {script}: ``python -m {PROGRAMS[script]}``."
    return entry


sweep_entry = _entry("warp-sp-sweep")
closed_loop_entry = _entry("warp-sp-closed-loop")
figures_entry = _entry("warp-sp-figures")
record_entry = _entry("warp-sp-record")
train_entry = _entry("warp-sp-train")

__all__ = ["PROGRAMS", "run_program", "sweep_entry", "closed_loop_entry", "figures_entry", "record_entry",
           "train_entry"]
