"""Machine and version metadata, in one place: what every manifest and benchmark JSON records.

* ``device_name(device)``: the GPU's name, or the CPU model with its core count;
* ``versions()``: Python and the installed version of every dependency that affects results;
* ``git_info()`` / ``git_commit()``: the code commit (``$WARP_SP_COMMIT`` where there is no git);
* ``run_metadata(device, threads)``: the four above as one dict for a manifest.

Everything is looked up when called, never at import time.
"""
from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path
from typing import Optional

#: Distributions whose versions go into every manifest: (distribution name, import name).
#: The distribution's own metadata is read (``importlib.metadata``); the module's
#: ``__version__`` is the fallback for a source checkout without metadata.
RESULT_DEPENDENCIES = (
    ("warp-lang", "warp"),
    ("torch", "torch"),
    ("numpy", "numpy"),
    ("scipy", "scipy"),
    ("commonroad-io", "commonroad"),
    ("commonroad-route-planner", "commonroad_route_planner"),
    ("shapely", "shapely"),
    ("opencv-python-headless", "cv2"),
)


def _repo() -> Path:
    from ..core.paths import CHECKOUT
    return CHECKOUT


def _dist_version(dist: str, module: str) -> Optional[str]:
    from importlib import metadata

    names = [dist]
    if dist == "opencv-python-headless":  # any of the OpenCV wheels provides cv2
        names += ["opencv-python", "opencv-contrib-python", "opencv-contrib-python-headless"]
    for name in names:
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    try:
        mod = __import__(module)
    except Exception:  # noqa: BLE001  not installed or broken: recorded as None
        return None
    v = getattr(mod, "__version__", None)
    return str(v) if v is not None else None


def versions() -> dict:
    """{"python": ..., "<distribution>": version or None (not installed)} for every
    ``RESULT_DEPENDENCIES`` entry."""
    out = {"python": platform.python_version()}
    for dist, module in RESULT_DEPENDENCIES:
        out[dist] = _dist_version(dist, module)
    return out


def cpu_name() -> str:
    """The CPU model with the number of cores this process may use."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    name = None
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    name = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{name or platform.processor() or platform.machine() or 'cpu'} ({cores} cores)"


def device_name(device: str) -> str:
    """Human-readable name of a device string ("cpu", "cuda", "cuda:1")."""
    device = str(device)
    if device.startswith("cuda"):
        try:
            import torch

            idx = int(device.split(":", 1)[1]) if ":" in device else 0
            return torch.cuda.get_device_name(idx)
        except Exception:  # noqa: BLE001  torch without CUDA: ask Warp
            try:
                import warp as wp

                return str(wp.get_device(device).name)
            except Exception:  # noqa: BLE001
                return device
    return cpu_name()


def git_info() -> dict:
    """{"commit", "dirty" (tracked files only), "source"}.  Falls back to $WARP_SP_COMMIT where the
    checkout has no git (e.g. a copy on another machine)."""
    def run(*a):
        return subprocess.run(["git", *a], cwd=_repo(), capture_output=True, text=True, timeout=10)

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


def load_average() -> Optional[list]:
    """The 1, 5 and 15 minute load averages (None where the system has none)."""
    try:
        return [round(float(x), 2) for x in os.getloadavg()]
    except (OSError, AttributeError):
        return None


def cpu_count() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def run_metadata(device: str, threads: Optional[dict] = None) -> dict:
    """What a manifest records about where and with what a run ran: the device, the CPU model and
    its cores, the load average when the run starts (``timing_context`` adds the end's), versions
    and commit."""
    out = {"device": str(device), "device_name": device_name(device), "host": platform.node(),
           "platform": platform.platform(), "cpu": cpu_name(), "cpu_count": cpu_count(),
           "load_average_start": load_average(), "versions": versions(), "commit": git_commit()}
    if threads is not None:
        out["threads"] = dict(threads)
    return out


def timing_warning(manifest: dict) -> Optional[str]:
    """A line for the tables when the machine was busier than its cores during the run (its 1-minute
    load average above the core count at the start or the end): its times are then not the
    machine's own.  None otherwise."""
    cores = manifest.get("cpu_count") or 0
    loads = [la[0] for la in (manifest.get("load_average_start"), manifest.get("load_average_end")) if la]
    if not cores or not loads or max(loads) <= cores:
        return None
    return (f"Warning: the load average ({', '.join(f'{x:.1f}' for x in loads)} at the start / end) exceeded the "
            f"{cores} cores: other work shared the machine, so t̄ is not the planners' alone.")


__all__ = ["RESULT_DEPENDENCIES", "versions", "cpu_name", "cpu_count", "device_name", "git_info", "git_commit",
           "load_average", "run_metadata", "timing_warning"]
