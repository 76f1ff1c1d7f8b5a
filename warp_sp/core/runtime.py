"""Process-wide thread settings, set explicitly by entry points (never at import).

On a small CPU (the project's CI box has 2 cores) torch's default intra-op pool, OpenCV's pool
and the evaluator's own threads oversubscribe the cores: a Sparse Planner cycle took 274-521 ms
with torch's default threads against 14-18 ms with one thread.  Entry points call
:func:`set_threads` once, before any parallel work and before starting worker processes, and
write what it returns into their manifests.

Warp's CPU evaluator threads are not a process-wide setting: they are the ``cpu_threads``
argument of ``warp_sp.core.evaluator.BatchEvaluator``.
"""
from __future__ import annotations

__all__ = ["set_threads"]


def set_threads(n: int, interop: int | None = None, opencv: int | None = None) -> dict:
    """Set torch's intra-op threads to ``n``, its inter-op threads to ``interop`` (default ``n``)
    where torch still allows it, and OpenCV's threads to ``opencv`` (default ``n``).

    Call it in the parent process, before a DataLoader or a process pool forks: OpenCV's thread
    pool must never be reconfigured in a forked child (it can deadlock there, see
    ``training.dataset.worker_init``).  Returns what was set, for manifests::

        {"torch_threads": 1, "torch_interop_threads": 1, "opencv_threads": 1}

    A value that could not be set is reported as the value in effect, with a ``*_note`` key
    saying why (torch refuses to change the inter-op pool once it has been used; OpenCV may be
    absent).  Raises ValueError for n < 1."""
    if not (isinstance(n, int) and not isinstance(n, bool) and n >= 1):
        raise ValueError(f"set_threads: n must be an int >= 1, got {n!r}")
    interop = n if interop is None else interop
    opencv = n if opencv is None else opencv
    for name, v in (("interop", interop), ("opencv", opencv)):
        if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
            raise ValueError(f"set_threads: {name} must be an int >= 1, got {v!r}")
    import torch

    out: dict = {}
    torch.set_num_threads(n)
    out["torch_threads"] = torch.get_num_threads()
    if torch.get_num_interop_threads() != interop:
        try:
            torch.set_num_interop_threads(interop)
        except RuntimeError as e:  # already used, or set once before
            out["torch_interop_threads_note"] = f"not changed: {e}".splitlines()[0]
    out["torch_interop_threads"] = torch.get_num_interop_threads()
    try:
        import cv2
    except ImportError:
        out["opencv_threads"] = None
        out["opencv_threads_note"] = "OpenCV not installed"
    else:
        cv2.setNumThreads(opencv)
        out["opencv_threads"] = cv2.getNumThreads()
    return out
