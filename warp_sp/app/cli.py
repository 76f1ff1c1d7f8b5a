"""What every entry point (``eval.sweep``, ``eval.closed_loop``, ``training.record``) shares:
argument types with one-line errors, the scenario selection, device and checkpoint checks,
thread counts, quiet Warp start-up, the planner factory, the warm-up, and the run manifest.

Bad input never ends in a traceback: the checks raise ``CliError`` (one line, naming the
argument or file), and ``run_main`` prints it as ``<prog>: error: <message>`` and returns 2.
Nothing here runs at import time; every path is resolved when a function is called.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import sys
import time
from pathlib import Path
from typing import Callable, Optional, Sequence

from ..core.errors import UsageError
from ..core.paths import CHECKOUT as REPO, DATA

BUNDLED_SCENARIOS = DATA / "scenarios"

#: Planner kinds of the command line and their table labels.
def planner_labels() -> dict:
    """{kind: label} of the registered planners (``warp_sp.planners.registry``), in table order."""
    from ..planners.registry import planner_specs
    return {sp.kind: sp.label for sp in planner_specs()}
#: Largest N accepted on the command line (any planner).
MAX_N = 1_000_000

EXIT_USAGE = 2  # bad arguments or input (argparse uses 2 too)
EXIT_NOTHING_RAN = 3  # every scenario was skipped or failed


#: A one-line message for the user; the command exits with status 2 and no traceback.
CliError = UsageError


# ------------------------------------------------------------------------------------------------
# argument types (for argparse ``type=``; errors name the flag through argparse)
# ------------------------------------------------------------------------------------------------
def _int(text: str) -> int:
    try:
        return int(str(text).strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None


def positive_int(text: str) -> int:
    """An integer >= 1."""
    v = _int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {v}")
    return v


def n_value(text: str) -> int:
    """A sample count 1 ... MAX_N (whether it suits the planner is checked by ``check_n``)."""
    v = _int(text)
    if not 1 <= v <= MAX_N:
        raise argparse.ArgumentTypeError(f"must be an integer in 1..{MAX_N}, got {v}")
    return v


def check_n(kind: str, n: int) -> None:
    """Raise ValueError (a one-line reason) if planner ``kind`` cannot run with N = n (its
    ``PlannerSpec.check_n``: the grid planners' rule is ``warp_sp.core.params.check_grid_size``)."""
    if not isinstance(n, int) or not 1 <= n <= MAX_N:
        raise ValueError(f"{n!r} is out of range 1..{MAX_N}")
    from ..planners.registry import get_spec
    get_spec(kind).check_n(n)


class PlannerList(list):
    """The kinds of ``--planners``, with ``plugins``: the module:object references among them (a
    worker process registers them again)."""

    plugins: tuple = ()


def planner_list(text: str) -> list:
    """"fop,fiss,sp" -> ["fop", "fiss", "sp"] (known kinds, no repeats).  An item "module:object"
    registers the planners that object names (``warp_sp.planners.registry.register_from``: a
    ``PlannerSpec``, a list of them, or a callable returning one) and stands for their kinds."""
    items = [k.strip() for k in str(text).split(",") if k.strip()]
    if not items:
        raise argparse.ArgumentTypeError(f"no planner given; choose from {', '.join(planner_labels())}")
    kinds, refs = [], []
    for item in items:
        if ":" in item:
            from ..planners.registry import register_from
            try:
                kinds += register_from(item)
            except ValueError as e:
                raise argparse.ArgumentTypeError(str(e)) from None
            refs.append(item)
            continue
        k = item.lower()
        if k not in planner_labels():
            raise argparse.ArgumentTypeError(f"unknown planner {k!r}; choose from {', '.join(planner_labels())}, "
                                             f"or module:object for your own")
        kinds.append(k)
    out = PlannerList(dict.fromkeys(kinds))
    out.plugins = tuple(refs)
    return out


def parse_n_spec(text: str, kinds: Sequence[str]) -> dict:
    """The sweep's N lists: "125,1000" for every planner, or "fop=125,1000;sp=16,64".
    Raises ValueError with a one-line reason."""
    text = str(text).strip()
    if not text:
        raise ValueError("empty N list")
    if "=" not in text:
        vals = tuple(_n_from(v) for v in text.split(",") if v.strip())
        out = {k: vals for k in kinds}
    else:
        out = {}
        for part in text.split(";"):
            if not part.strip():
                continue
            if "=" not in part:
                raise ValueError(f"{part.strip()!r} is not <planner>=<N>,<N>,...")
            k, v = (x.strip() for x in part.split("=", 1))
            if k not in planner_labels():
                raise ValueError(f"unknown planner {k!r}; choose from {', '.join(planner_labels())}")
            out[k] = tuple(_n_from(x) for x in v.split(",") if x.strip())
    for k, ns in out.items():
        if not ns:
            raise ValueError(f"no N given for {k}")
        for n in ns:
            check_n(k, n)
    return out


def _n_from(text: str) -> int:
    try:
        return n_value(text)
    except argparse.ArgumentTypeError as e:
        raise ValueError(str(e)) from None


# ------------------------------------------------------------------------------------------------
# scenarios
# ------------------------------------------------------------------------------------------------
def scenario_root() -> Path:
    """The scenario collection, decided when called: ``$WARP_SP_SCENARIOS`` if set, else
    ``../shared/scenarios`` beside the checkout (it may not exist)."""
    env = os.environ.get("WARP_SP_SCENARIOS")
    if env:
        return Path(env).expanduser()
    return REPO.parent / "shared" / "scenarios"


def split_names() -> list:
    """Every name ``--scenarios`` accepts as a split: train, val, test and <split>-<population>
    (``warp_sp.scenes.splits.POPULATIONS``: usable, reachable, inbox)."""
    from ..scenes.splits import POPULATIONS, SPLITS

    return list(SPLITS) + [f"{s}-{p}" for p in POPULATIONS for s in SPLITS]


def scenario_files(arg: Optional[str], limit: Optional[int] = None) -> list:
    """The scenario files of ``--scenarios``: None = the bundled ``data/scenarios``; a folder
    (its ``*.xml`` / ``*.xml.gz``), one file, or a split name resolved in ``scenario_root()``."""
    if arg is None:
        root = BUNDLED_SCENARIOS
        files = _scenario_glob(root)
        if not files:
            raise CliError(f"--scenarios: the bundled scenarios are missing from {root}")
    elif Path(arg).is_dir():
        files = _scenario_glob(Path(arg))
        if not files:
            raise CliError(f"--scenarios: no scenario files (*.xml, *.xml.gz) in {arg}")
    elif Path(arg).is_file():
        files = [str(arg)]
    elif arg in split_names():
        from ..scenes.splits import scenario_paths

        root = scenario_root()
        if not root.is_dir():
            raise CliError(f"--scenarios {arg}: the scenario collection is not at {root}; set WARP_SP_SCENARIOS "
                           f"to its folder or place it at ../shared/scenarios beside the checkout")
        files = scenario_paths(arg, root=root)
        if not files:
            raise CliError(f"--scenarios {arg}: the split has no usable scenario")
    else:
        raise CliError(f"--scenarios: no such file or folder: {arg}; a split name is one of "
                       f"{', '.join(split_names())}")
    return files[:limit] if limit else files


def skip_reason(path, exc: BaseException) -> str:
    """Why a scenario file was skipped, in one line without repeating the path: a
    ``ScenarioError``'s own text, else "<ExceptionType>: <message>"."""
    from ..scenes.scenario import ScenarioError

    msg = str(exc).strip()
    for p in (str(path), Path(path).name):
        if msg.startswith(p + ": "):
            msg = msg[len(p) + 2:]
            break
    msg = msg.splitlines()[0] if msg else ""
    return msg if isinstance(exc, ScenarioError) else f"{type(exc).__name__}: {msg}"


def _scenario_glob(folder: Path) -> list:
    return sorted(str(p) for p in Path(folder).iterdir()
                  if p.is_file() and (p.name.endswith(".xml") or p.name.endswith(".xml.gz")))


# ------------------------------------------------------------------------------------------------
# device, checkpoint, threads, Warp start-up
# ------------------------------------------------------------------------------------------------
_DEVICE_RE = re.compile(r"^(cpu|cuda(:\d+)?)$")


def init_warp_quietly(verbose: bool = False) -> None:
    """Start Warp (kernel cache as ``warp_sp.core.evaluator.init_warp`` sets it).  Unless verbose,
    the start-up banner, module-load lines and the native "CUDA driver not found" warning
    (printed by Warp's C++ code on stderr) are silenced."""
    import warp as wp

    from ..core.evaluator import init_warp

    if not verbose:
        if hasattr(wp, "LOG_WARNING"):  # Warp >= 1.10: log levels replace config.quiet
            wp.config.log_level = wp.LOG_WARNING
        wp.config.quiet = True
    with (contextlib.nullcontext() if verbose else _silenced_stderr_fd()):
        init_warp(quiet=not verbose)


@contextlib.contextmanager
def _silenced_stderr_fd():
    """Point file descriptor 2 at /dev/null (native code prints there) for the block."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no real fd 2 (e.g. captured): nothing to silence
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def check_device(device: str, verbose: bool = False, need_torch: bool = False) -> str:
    """Validate ``--device`` ("cpu", "cuda", "cuda:<i>") against what Warp (and, for the CVAE,
    torch) can use here; returns the device string."""
    device = str(device).strip()
    if not _DEVICE_RE.match(device):
        raise CliError(f"--device: expected cpu, cuda or cuda:<index>, got {device!r}")
    if device == "cpu":
        return device
    init_warp_quietly(verbose)
    import warp as wp

    seen = ", ".join(str(d.alias) for d in wp.get_devices())
    if not wp.is_cuda_available():
        raise CliError(f"--device {device}: CUDA is not available here (warp sees: {seen})")
    if ":" in device and int(device.split(":")[1]) >= wp.get_cuda_device_count():
        raise CliError(f"--device {device}: no such CUDA device (warp sees: {seen})")
    if need_torch:
        import torch

        if not torch.cuda.is_available():
            raise CliError(f"--device {device}: this torch build ({torch.__version__}) has no CUDA; "
                           f"SP needs a CUDA build of torch")
    return device


def check_checkpoint(path) -> str:
    """Load the checkpoint once on the CPU; a file that is not a warp_sp CVAE checkpoint is a
    one-line ``CliError`` ("not a warp_sp checkpoint: <path> (<reason>)")."""
    from ..planners.cvae import CheckpointError, load_checkpoint

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CliError(f"--checkpoint: no such file: {path}")
    try:
        load_checkpoint(path, device="cpu")
    except CheckpointError as e:
        raise CliError(f"--checkpoint: not a warp_sp checkpoint: {path} ({_short_reason(str(e), path)})") from None
    return path


def _short_reason(msg: str, path: str) -> str:
    if msg.startswith(path + ": "):
        msg = msg[len(path) + 2:]
    msg = msg.splitlines()[0] if msg else msg
    m = re.match(r"^(.*?) \((\w+(?:Error|Exception)): ", msg)
    if len(msg) > 160 and m:  # torch's long advice: keep what failed and the exception type
        return f"{m.group(1)}: {m.group(2)}"
    return msg[:160]


def default_threads(workers: int = 1) -> int:
    """The Warp evaluator's CPU threads per process when ``--threads`` is not given: 1 with
    several worker processes, else min(2, cores)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return 1 if workers > 1 else max(1, min(2, cores))


def thread_plan(threads: Optional[int], workers: int = 1) -> dict:
    """{"torch": n, "warp_cpu": n} for one process.  ``--threads N`` sets both to N.  Without it
    torch gets 1 thread (the CVAE's small batch-1 convolutions only lose from more: torch's
    default pool oversubscribes the cores next to the evaluator's threads) and the Warp
    evaluator ``default_threads(workers)``."""
    if threads is not None:
        if int(threads) < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        return {"torch": int(threads), "warp_cpu": int(threads)}
    return {"torch": 1, "warp_cpu": default_threads(workers)}


def apply_threads(plan: dict) -> dict:
    """Set the process's thread counts from a ``thread_plan`` (``warp_sp.core.runtime.set_threads``:
    torch's intra- and inter-op pools and OpenCV's); returns every count in force, with the Warp
    evaluator's ``warp_cpu``, for the manifest."""
    from ..core.runtime import set_threads
    return {**set_threads(int(plan["torch"])), "warp_cpu": int(plan["warp_cpu"])}


# ------------------------------------------------------------------------------------------------
# planners and warm-up
# ------------------------------------------------------------------------------------------------
def warm_up(planner, scene) -> float:
    """One throw-away planning cycle on ``scene`` (kernels loaded, buffers allocated, the BEV
    renderer built), then the planner's ``warm_up(ctx)`` hook (the safety layer's candidates, a
    fallback sampler's), so that no timed cycle pays for a first call.  The planner is reset
    afterwards.  Returns the wall time [s]."""
    import numpy as np

    from ..sim.closed_loop import run_scenario
    from ..core.containers import EgoState
    from ..planners.base import PlanContext

    t = time.perf_counter()
    run_scenario(scene, planner, max_cycles=1)
    step = int(scene.t_start)
    ctx = PlanContext(problem=scene.problem(EgoState(**vars(scene.initial_state)), t0=step), step=step,
                      ego_poses=np.asarray([scene.initial_pose[:3]], np.float64), scene=scene)
    hook = getattr(planner, "warm_up", None)  # the optional hook of warp_sp.planners.base.Planner
    if hook is not None:
        hook(ctx)
    planner.reset()
    return time.perf_counter() - t


def prepare_scene(planner, scene) -> float:
    """The planner's per-scene set-up (its ``prepare`` hook, see ``warp_sp.planners.base.Planner``)
    before the scene's first timed cycle; returns its wall time [s] (0 without the hook)."""
    hook = getattr(planner, "prepare", None)
    if hook is None:
        return 0.0
    import numpy as np

    from ..core.containers import EgoState
    from ..planners.base import PlanContext

    t = time.perf_counter()
    step = int(scene.t_start)
    hook(PlanContext(problem=scene.problem(EgoState(**vars(scene.initial_state)), t0=step), step=step,
                     ego_poses=np.asarray([scene.initial_pose[:3]], np.float64), scene=scene))
    return time.perf_counter() - t


# ------------------------------------------------------------------------------------------------
# run folders and manifests
# ------------------------------------------------------------------------------------------------
def now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S")


def write_json(path, obj) -> None:
    """Write JSON atomically (a kill never leaves half a manifest)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=_json_default), encoding="utf-8")
    os.replace(tmp, path)


def _json_default(o):
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def fresh_run_dir(out: Optional[str], default: Path, resume: bool, holds_results: Callable[[Path], bool]) -> Path:
    """The run folder: ``--out`` if given (refused when it already holds results and --resume is
    not given), else ``default``, with the time appended when that one holds results already."""
    if out:
        d = Path(out)
        if not resume and holds_results(d):
            raise CliError(f"--out: {d} already holds results; pass --resume to continue it or choose another --out")
        return d
    d = default
    if resume:
        return d
    if holds_results(d):
        d = d.with_name(d.name + time.strftime("_%H%M%S"))
        i = 1
        while holds_results(d):
            d = d.with_name(f"{default.name}{time.strftime('_%H%M%S')}_{i}")
            i += 1
    return d


def repo_relative(path) -> str:
    """A path inside the checkout as a path relative to it (manifests carry no machine paths
    for the checkout's own files); any other path as given."""
    p = Path(path)
    try:
        return str(p.resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def file_sha256(path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def merge_scenarios(old: Sequence[str], new: Sequence[str]) -> list:
    """A resumed or extended run's scenario list: the earlier ones, then the new ones, once each."""
    return list(dict.fromkeys(list(old or []) + list(new or [])))


# ------------------------------------------------------------------------------------------------
# common flags and the main guard
# ------------------------------------------------------------------------------------------------
def add_common_args(ap: argparse.ArgumentParser, timing: bool = True, device: bool = True,
                    resume: bool = True, config: bool = True) -> None:
    """The flags every tool shares, with the same names and help everywhere."""
    from ..core.params import COST_PRESETS, DEFAULT_COST
    if device:
        ap.add_argument("--device", default="cpu", metavar="DEV",
                        help="cpu, cuda or cuda:<index> (default: cpu)")
    if timing:
        ap.add_argument("--threads", type=positive_int, default=None, metavar="N",
                        help="CPU threads per process, for torch and for the Warp evaluator (default: torch 1; "
                             "evaluator 1 with several workers, else min(2, cores)); written into the manifest")
    if resume:
        ap.add_argument("--resume", action="store_true",
                        help="continue the run in --out (without it an --out that holds results is refused)")
    if config:
        ap.add_argument("--config", default=None, metavar="FILE.toml",
                        help="cost weights, vehicle limits, evaluator settings and sampling box "
                             "(see warp_sp/core/config.py); the values used are written into the manifest")
        ap.add_argument("--cost", choices=tuple(COST_PRESETS), default=DEFAULT_COST,
                        help="cost weights that --config overrides: ours (default: Eq. 7 with w_v = 1 and a 5 s "
                             "speed cost-to-go, t_tail) or paper (Eq. 7 with the paper's weights)")
    ap.add_argument("--verbose", action="store_true",
                    help="show Warp's start-up banner, module loads and CUDA driver warnings")


def utf8_streams() -> None:
    """Write stdout and stderr as UTF-8 where the locale says otherwise (an ASCII "C" locale
    without Python's coercion, e.g. ``LC_ALL=C PYTHONCOERCECLOCALE=0``): the tables print J̄ and µ.
    Files are written with an explicit encoding everywhere."""
    for stream in (sys.stdout, sys.stderr):
        enc = (getattr(stream, "encoding", None) or "").lower().replace("-", "")
        if enc != "utf8" and hasattr(stream, "reconfigure"):
            stream.reconfigure(encoding="utf-8", errors="backslashreplace")


def run_main(fn: Callable[[Optional[list]], int], argv: Optional[list] = None, prog: Optional[str] = None) -> int:
    """Call ``fn(argv)``; a ``CliError`` (or a bad ``--config`` or scene cache) is printed as one line and
    returns 2, Ctrl-C returns 130.  Any other exception is a bug and keeps its traceback."""
    from ..core.config import ConfigError
    from ..scenes.scene_cache import CacheError

    prog = prog or Path(sys.argv[0]).name
    utf8_streams()
    try:
        return int(fn(argv) or 0)
    except (CliError, ConfigError, CacheError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


__all__ = ["CliError", "planner_labels", "positive_int", "n_value", "check_n", "planner_list",
           "parse_n_spec", "PlannerList", "scenario_root", "split_names", "scenario_files", "skip_reason", "init_warp_quietly", "check_device",
           "check_checkpoint", "default_threads", "thread_plan", "apply_threads", "warm_up", "prepare_scene", "write_json",
           "fresh_run_dir", "merge_scenarios", "repo_relative", "file_sha256", "add_common_args", "run_main", "EXIT_USAGE", "EXIT_NOTHING_RAN"]
