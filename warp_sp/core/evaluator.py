"""Batched candidate evaluator: every Frenet candidate scored in one pass of Warp kernels.

Usage (any sampler)::

    ev = BatchEvaluator(EvalConfig(), device="cpu")        # or "cuda:0"; graph=True on CUDA
    ev.set_problem(problem)                                 # road, predictions, ego state
    res = ev.evaluate(candidates)                          # (N, 3) torch / numpy / warp
    res.best, res.cost[res.best], res.terms[:, res.best]   # read lazily
    plan = ev.best_plan()                                  # the argmin's trajectory, one copy
    total, reasons = ev.score(rows)                        # a few rows of a search (FISS+), as lists

Buffers are allocated on first use with a capacity and reused by every later call (they
grow only when a call needs more).  Road and obstacle uploads are cached: calling
``set_problem`` again with the same ``ReferencePath`` / ``ObstaclePrediction`` objects only
uploads the start state (ego state, target speed, start step).

``evaluate`` issues the kernels and returns without waiting for them (``CandidateResults``
reads its fields lazily).  With ``graph=True`` on CUDA, one cycle (start-state upload ->
evaluation -> argmin -> chosen trajectory -> one copy of the summary and the chosen plan to
pinned host memory) is captured once per shape and replayed with ``wp.capture_launch``; a
reused CUDA tensor evaluated without validation (a sampler's static output buffer) is copied in
by the graph itself.  ``best_plan`` then waits once and reads the plan, its cost terms and the
pass's feasible count (``BestPlan.n_feasible``) from that copy.

Launch shapes (``shape``): "rows" walks the time steps of a candidate in one thread (the CPU
default: cheapest there, with obstacle shortlists for grids and one fused kernel for arbitrary
samples); "steps" runs one thread per (time step, candidate) and reduces afterwards (the CUDA
default up to ``AUTO_STEPS_MAX`` candidates: latency), with obstacle shortlists for grid passes
of at least ``steps_shortlist_min`` candidates; "walk" builds the steps shape's step-major tables
and shortlists, then walks the steps of a candidate in one thread (large CUDA passes: many
problems; the steps shape's results bit for bit).  All give the same results (tested against the
float64 oracle; the shortlists and the full scan bit for bit).
"""
from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import warp as wp

from kernels import frenet as K

from .containers import TRAJ_FIELDS, BestPlan, CandidateResults, ObstaclePrediction, PlanningProblem, ReferencePath
from .params import COST_TERMS, EvalConfig, disc_cover
from .paths import CHECKOUT

try:  # torch is a dependency, but keep the evaluator importable without it
    import torch
except ImportError:  # pragma: no cover
    torch = None

_initialised = False
_SMALL = 4096  # CPU numpy candidates up to this many rows are copied into an owned buffer
S_MAX_NONE = 1.0e30  #: [m] the start state's s_max without a limit (finite in float32)
SHAPES = ("auto", "rows", "steps", "walk")
ORDERS = ("auto", "natural", "lon")  # thread order of grid passes: ``BatchEvaluator.order_for``


def init_warp(quiet: bool = True) -> None:
    """Initialise Warp once.  Kernels are cached in $WARP_CACHE_PATH, or in ``.warp_cache``
    of the work tree when that is unset, so they compile once per checkout."""
    global _initialised
    if not _initialised:
        wp.config.quiet = quiet
        cache = os.environ.get("WARP_CACHE_PATH")
        if not cache:
            cache = str(CHECKOUT / ".warp_cache")
        wp.config.kernel_cache_dir = cache
        wp.init()
        _initialised = True


#: the Warp modules whose kernels the planners launch (the evaluator's passes and FISS+'s search)
KERNEL_MODULES = ("kernels.frenet", "kernels.fiss", "kernels.episode")


def prepare_kernels(device: str = "cpu", announce=None) -> dict:
    """Load the planners' Warp kernels for ``device`` in this process, compiling them where the
    kernel cache lacks them, so that worker processes started afterwards only load them (the
    first run of a checkout compiles once, not once per worker) and no timed cycle compiles.
    ``announce(text)`` (e.g. ``print``) is told before a compilation starts and when it ends.
    Returns {"compiled": bool, "seconds": float, "modules": [...]}."""
    import importlib
    import time

    init_warp()
    dev = wp.get_device(device)
    try:  # Warp's module registry: warp._src.context in newer Warp, warp.context in 1.5
        from warp._src import context as _ctx
    except ImportError:
        import warp.context as _ctx

    mods = [importlib.import_module(name) and _ctx.get_module(name) for name in KERNEL_MODULES]
    dims = (1,) if dev.is_cpu else (256, 128, 64)  # CPU launches run at 1; small CUDA passes at 128, 64

    def cached(m, bd) -> bool:
        try:
            return os.path.isdir(os.path.join(wp.config.kernel_cache_dir, m.get_module_identifier(bd)))
        except (AttributeError, TypeError):  # another Warp: say nothing, just load
            return True

    todo = [(m, bd) for m in mods for bd in (dims if m.name == "kernels.frenet" else dims[:1]) if not cached(m, bd)]
    if todo and announce is not None:
        announce(f"compiling Warp kernels for {dev} (once per checkout and Warp version; 5-20 s on 2 cores) ...")
    t0 = time.perf_counter()
    for m in mods:
        for bd in dims if m.name == "kernels.frenet" else dims[:1]:
            try:
                m.load(dev, block_dim=bd)
            except TypeError:  # a Warp whose load takes no block size
                m.load(dev)
    dt = time.perf_counter() - t0
    if todo and announce is not None:
        announce(f"compiled Warp kernels in {dt:.1f} s (kept in {wp.config.kernel_cache_dir})")
    return {"compiled": bool(todo), "seconds": round(dt, 3), "modules": [m.name for m in mods]}


@dataclass(frozen=True)
class GridFactors:
    """Factorisation of a candidate set into shared lateral (d_f, T) and longitudinal (s_d_f, T)
    profiles.  Build it once per grid with ``factorize``; the evaluator then computes each
    profile once instead of once per candidate."""

    lat_src: np.ndarray  # (R_lat, 3) float32 rows [d_f, 0, T]
    lon_src: np.ndarray  # (R_lon, 3) float32 rows [0, s_d_f, T]
    lat_idx: np.ndarray  # (N,) int32 lateral row of each candidate
    lon_idx: np.ndarray  # (N,) int32 longitudinal row of each candidate

    @property
    def n(self) -> int:
        return len(self.lat_idx)


def factorize(candidates: np.ndarray) -> GridFactors:
    """Find the distinct (d_f, T) and (s_d_f, T) pairs of an (N, 3) candidate array."""
    c = np.ascontiguousarray(np.asarray(candidates, dtype=np.float32).reshape(-1, 3))
    lat, lat_idx = np.unique(c[:, [0, 2]], axis=0, return_inverse=True)
    lon, lon_idx = np.unique(c[:, [1, 2]], axis=0, return_inverse=True)
    lat_src = np.zeros((len(lat), 3), np.float32)
    lat_src[:, 0], lat_src[:, 2] = lat[:, 0], lat[:, 1]
    lon_src = np.zeros((len(lon), 3), np.float32)
    lon_src[:, 1], lon_src[:, 2] = lon[:, 0], lon[:, 1]
    return GridFactors(lat_src, lon_src, lat_idx.reshape(-1).astype(np.int32), lon_idx.reshape(-1).astype(np.int32))


class _Buffers:
    """Reusable device buffers of one evaluator pass, with their parameter structs.
    ``get`` grows an array only when needed and bumps ``generation`` when it reallocates."""

    def __init__(self, device):
        self.device = device
        self._arrays: dict = {}
        self._views: dict = {}  # id(array) -> (array, its numpy view), see ``view``
        self._split: dict = {}  # name -> (flat array, its views), see ``get_best``
        self.launches = K.LaunchCache()
        self.generation = 0
        self.lay = K.Layout()
        self.tab = K.Tables()
        self.out = K.Outputs()
        self.layout = ((None,) * 6, None)  # (arrays, counts) last written into ``lay`` (see BatchEvaluator._prepare)
        self.wired = None  # (mode, sizes) the structs were last wired for (see BatchEvaluator._prepare)
        self.last = None  # what the last pass computed (see BatchEvaluator._run)
        self.wired_small = None  # the layout ``score`` wired (see BatchEvaluator._score_cpu)
        self.rows_in = None  # (the rows ``rows_pass`` copied in last, the buffer's pointer then)

    def get(self, name: str, shape: tuple, dtype, grow_axis: int = 0, pinned: bool = False):
        """An array of at least ``shape``; reallocated (1.5x along grow_axis) only when too small."""
        a = self._arrays.get(name)
        dtype = _DTYPES.get(dtype, dtype)
        if a is not None and a.dtype == dtype and _fits(a.shape, shape):  # every axis of a is >= 1
            return a
        shape = tuple(max(int(n), 1) for n in shape)
        cap = list(shape)
        if a is not None and len(a.shape) == len(shape):
            cap = [max(c, h) for c, h in zip(cap, a.shape)]
            if a.shape[grow_axis] < shape[grow_axis]:
                cap[grow_axis] = max(shape[grow_axis], int(1.5 * a.shape[grow_axis]))
        if pinned and self.device.is_cuda:
            a = wp.zeros(tuple(cap), dtype=dtype, device="cpu", pinned=True)
        else:
            a = wp.zeros(tuple(cap), dtype=dtype, device=self.device)
        self._arrays[name] = a
        self._views.clear()  # drop views of replaced arrays
        self.generation += 1
        return a

    def drop(self, prefix: str, keep=None) -> None:
        """Forget the arrays whose names start with prefix (but ``keep``)."""
        for name in [n for n, a in self._arrays.items() if n.startswith(prefix) and a is not keep]:
            del self._arrays[name]
        self._views.clear()

    def get_best(self, P: int, k_max: int, pinned: bool = False, mapped: bool = False) -> tuple:
        """(best_info (P, N_BEST), best_traj (P, k_max, len(TRAJ_FIELDS)), flat (P, W)): strided Warp
        views of one float32 allocation whose row p is problem p's summary then its trajectory, so
        that the chosen plans of the first P problems come back in one contiguous copy.

        pinned (CUDA): the page-locked host buffer, viewed as host arrays.  mapped (CUDA): the same
        buffer viewed as arrays of this device: a kernel writing them writes straight into host
        memory (page-locked memory is mapped into the device's address space), so that no copy
        follows; the host reads them after the stream is synchronised."""
        F = len(TRAJ_FIELDS)
        host = pinned or mapped
        name = "best_host" if host else "best"
        flat = self.get(name, (P, K.N_BEST + k_max * F), float, pinned=host)
        key = "best_mapped" if mapped else name
        hit = self._split.get(key)
        if hit is None or hit[0] is not flat:
            row = flat.strides[0]
            pin = host and self.device.is_cuda and not mapped
            dev = "cpu" if pin else self.device
            cap = flat.shape[0]
            info = wp.array(ptr=flat.ptr, dtype=float, shape=(cap, K.N_BEST), strides=(row, 4),
                            capacity=flat.capacity, device=dev, pinned=pin)
            traj = wp.array(ptr=flat.ptr + 4 * K.N_BEST, dtype=float, shape=(cap, k_max, F),
                            strides=(row, 4 * F, 4), capacity=flat.capacity - 4 * K.N_BEST, device=dev, pinned=pin)
            hit = self._split[key] = (flat, info, traj)
        return hit[1], hit[2], hit[0]

    def view(self, a: wp.array) -> np.ndarray:
        """``a.numpy()`` of a host array, built once per array (``numpy()`` makes a new view
        on every call).  Only for arrays that live on the host (CPU device or pinned)."""
        hit = self._views.get(id(a))
        if hit is None or hit[0] is not a:
            hit = self._views[id(a)] = (a, a.numpy())
        return hit[1]


_DTYPES = {float: wp.float32, int: wp.int32}


def _same_objects(a: tuple, b: tuple) -> bool:
    """Whether two equally long tuples hold the same objects (by identity)."""
    for x, y in zip(a, b):
        if x is not y:
            return False
    return True


def _fits(have: tuple, need: tuple) -> bool:
    """Whether an array of shape ``have`` holds ``need`` (same rank, every axis as long)."""
    if len(have) != len(need):
        return False
    for h, n in zip(have, need):
        if h < n:
            return False
    return True


def _set(struct, name: str, value) -> None:
    """Set a struct field only when it changes (arrays by identity, scalars by value)."""
    cur = getattr(struct, name)
    if cur is value or (not isinstance(value, wp.array) and cur == value):
        return
    setattr(struct, name, value)


def _to_problem_list(problems) -> list:
    if isinstance(problems, PlanningProblem):
        return [problems]
    problems = list(problems)
    if not problems:
        raise ValueError("set_problems: at least one planning problem is needed")
    for i, p in enumerate(problems):
        if not isinstance(p, PlanningProblem):
            raise TypeError(f"set_problems: item {i} is {type(p).__name__}, expected PlanningProblem")
    return problems


class BatchEvaluator:
    """Evaluates (P, N, 3) candidate end states [d_f, s_d_f, T] for P planning problems.

    device: "cpu" or a CUDA device ("cuda", "cuda:0").  The same kernels run on both.
    cpu_threads: CPU threads that split large launches (default min(cpu_count, 8)).
    list_cap: obstacle shortlist capacity per point (rows shape, grids).
    graph: capture one evaluation cycle as a CUDA graph and replay it (CUDA only; ignored on the CPU).
    shape: "auto" (``shape_for``), "rows", "steps" or "walk" (see the module docstring).
    order: thread order of grid passes, "auto", "natural" or "lon" (``order_for``; same results).
    """

    def __init__(self, config: EvalConfig = EvalConfig(), device: str = "cpu", v_reverse: float = 0.1,
                 cpu_threads: Optional[int] = None, list_cap: int = 8, graph: bool = False, shape: str = "auto",
                 order: str = "auto"):
        if not isinstance(config, EvalConfig):
            raise TypeError(f"config must be an EvalConfig, got {type(config).__name__}")
        if shape not in SHAPES:
            raise ValueError(f"shape must be one of {SHAPES}, got {shape!r}")
        if order not in ORDERS:
            raise ValueError(f"order must be one of {ORDERS}, got {order!r}")
        if list_cap < 1:
            raise ValueError("list_cap must be >= 1")
        init_warp()
        self.config = config
        self.device = wp.get_device(device)
        self.k_max = config.max_steps
        self.v_reverse = float(v_reverse)
        self.list_cap = int(list_cap)
        if cpu_threads is None:
            cpu_threads = min(os.cpu_count() or 1, 8)
        self.cpu_threads = max(int(cpu_threads), 1)
        self.shape = shape  # "auto": chosen per pass by ``shape_for``
        self.order = order  # "auto": chosen per pass by ``order_for``
        self.graph = bool(graph) and self.device.is_cuda
        self._pool = ThreadPoolExecutor(self.cpu_threads) if (self.device.is_cpu and self.cpu_threads > 1) else None
        self._ego = self._ego_discs(config)
        self._road_window = config.road_window
        self._lim = self._limits(config, self.v_reverse)
        self._w = self._weights(config)
        self._main = _Buffers(self.device)
        self._aux = _Buffers(self.device)
        self._small = _Buffers(self.device)  # ``score`` (small searches), see _score_cpu
        self._rows = _Buffers(self.device)  # ``rows_pass`` (a caller's kernel over its rows)
        self._static = _Buffers(self.device)
        for B in (self._main, self._aux, self._small, self._rows):
            self._wire_dummies(B)
        self._road = K.Road()
        self._obs = K.Obstacles()
        self._starts = K.Starts()
        self._problems: Optional[list] = None
        self._static_key = None
        self._static_gen = 0
        self._factors_cache: dict = {}
        self._torch_alias: dict = {}
        self._torch_streams: dict = {}
        self._inflight = False  # async device work may still read the pinned staging buffers
        self._graphs: dict = {}  # pass key -> replay of its captured graph
        self._graph_fast: dict = {}  # grid key -> (candidates object, replay, input kind)

    # -- parameter structs --------------------------------------------------------------------
    @staticmethod
    def _ego_discs(cfg: EvalConfig):
        r, off = cfg.vehicle.cover()
        e = K.EgoDiscs()
        e.radius = float(r)
        e.first = float(off[0])
        e.spacing = float(off[1] - off[0]) if len(off) > 1 else 0.0
        e.count = int(len(off))
        e.bound = float(r + np.abs(off).max())
        e.half_length = 0.5 * float(cfg.vehicle.length)
        e.half_width = 0.5 * float(cfg.vehicle.width)
        e.half_diag = math.hypot(e.half_length, e.half_width)
        return e

    @staticmethod
    def _limits(cfg: EvalConfig, v_reverse: float):
        lim = K.Limits()
        lim.dt = float(cfg.dt)
        lim.k_max = int(cfg.max_steps)
        lim.v_max = float(cfg.vehicle.v_max)
        lim.a_max = float(cfg.vehicle.a_max)
        lim.kappa_max = float(cfg.vehicle.kappa_max)
        lim.check_kappa = int(cfg.check_curvature)
        lim.min_sd = float(cfg.min_speed_for_dprime)
        lim.v_reverse = float(v_reverse)
        lim.check_road = int(cfg.check_road)
        lim.road_tol = float(cfg.road_tolerance)
        lim.half_length = 0.5 * float(cfg.vehicle.length)
        return lim

    @staticmethod
    def _weights(cfg: EvalConfig):
        w = K.Weights()
        for name in ("w_v", "w_a", "w_j", "w_d", "w_dist", "w_t", "w_lc", "t_tail"):
            setattr(w, name, float(getattr(cfg.weights, name)))
        return w

    def _wire_dummies(self, B: _Buffers) -> None:
        """Give every struct array a valid (1-element) array until a pass wires the real one."""
        S = self._static
        f2 = S.get("dummy_f2", (1, 1), float)
        i1 = S.get("dummy_i1", (1,), int)
        i2 = S.get("dummy_i2", (1, 1), int)
        v2 = S.get("dummy_v2", (1, 1), wp.vec4)
        for name, a in (("cand", f2), ("lat_idx", i1), ("lon_idx", i1), ("lat_src", f2), ("lon_src", f2),
                        ("order", i1)):
            setattr(B.lay, name, a)
        B.lay.ordered = 0
        B.tab.lon_d = S.get("dummy_w2", (1, 1), wp.vec2)
        for name, a in (("lat", v2), ("lat_sum", S.get("dummy_v3", (1,), wp.vec3)),
                        ("lat_dmax", S.get("dummy_f1", (1,), float)), ("lon_a", v2), ("lon_b", v2), ("lon_c", v2),
                        ("lon_sum", S.get("dummy_v3", (1,), wp.vec3)), ("lon_flag", i1), ("lon_kflag", i2),
                        ("near", i2), ("near_n", i2), ("lat_dk", f2)):
            setattr(B.tab, name, a)
        B.tab.near_cap = self.list_cap
        B.tab.shortlist = 0
        for name, a in (("kflag", i2), ("kprox", f2), ("traj", S.get("dummy_f3", (1, 1, len(TRAJ_FIELDS)), float)),
                        ("total", S.get("dummy_f1", (1,), float))):
            setattr(B.out, name, a)

    # -- problems ---------------------------------------------------------------------------
    @property
    def n_problems(self) -> int:
        return 0 if self._problems is None else len(self._problems)

    def set_problem(self, problem: PlanningProblem) -> None:
        self.set_problems([problem])

    def set_problems(self, problems: Sequence[PlanningProblem]) -> None:
        """Upload a batch of problems.  Roads and predictions are re-uploaded only when the
        objects differ from the previous call; the start states (ego state, target speed,
        start step) are written every time (on CUDA into pinned memory, copied by the next
        evaluation or, with ``graph=True``, by the captured graph)."""
        problems = _to_problem_list(problems)
        P = len(problems)
        key = tuple([(id(p.path), id(p.obstacles)) for p in problems])
        state = []  # (P, 9) rows of Python floats; float32 once written into the start-state buffer
        for i, p in enumerate(problems):
            e = p.ego  # the float64 values of EgoState.as_array(), without the array
            row = [float(e.s), float(e.s_d), float(e.s_dd), float(e.d), float(e.d_d), float(e.d_dd)]
            if not all(map(math.isfinite, row)):  # (cheaper than np.isfinite for 6 values)
                raise ValueError(f"problem {i}: ego state contains NaN or inf: {p.ego}")
            if not (math.isfinite(p.v_target) and p.v_target >= 0):
                raise ValueError(f"problem {i}: v_target must be finite and >= 0, got {p.v_target}")
            if not (isinstance(p.t0, (int, np.integer)) and 0 <= p.t0 < 2 ** 24):
                raise ValueError(f"problem {i}: t0 must be an int in [0, 2^24), got {p.t0!r}")
            row.append(float(p.v_target))
            row.append(float(p.t0))  # exact below 2^24
            if math.isnan(p.s_max):
                raise ValueError(f"problem {i}: s_max is NaN")
            row.append(min(float(p.s_max), S_MAX_NONE))
            state.append(row)
        if key != self._static_key:
            self._upload_static(problems)
            self._static_key = key
        S = self._static
        dev_state = S.get("state", (P, 9), float)
        if dev_state is not self._starts.state:
            self._starts.state = dev_state
            self._static_gen += 1
        if self.device.is_cpu:
            S.view(dev_state)[:P] = state
        else:
            self._wait_host()
            host = S.get("state_host", dev_state.shape, float, pinned=True)
            host.numpy()[:P] = state
        self._problems = problems

    def _wait_host(self) -> None:
        """Before rewriting a pinned staging buffer, wait for device work that may still read it."""
        if self._inflight:
            wp.synchronize_device(self.device)
            self._inflight = False

    def _upload_static(self, problems: list) -> None:
        paths = [p.path for p in problems]
        for i, path in enumerate(paths):
            if not isinstance(path, ReferencePath):
                raise TypeError(f"problem {i}: path must be a ReferencePath")
        obs = [p.obstacles for p in problems]
        for i, o in enumerate(obs):
            if not isinstance(o, ObstaclePrediction):
                raise TypeError(f"problem {i}: obstacles must be an ObstaclePrediction")
        self._wait_host()
        d = self.device
        tables = [pth.table(window=self._road_window) for pth in paths]
        road = K.Road()
        road.table = wp.array(np.concatenate(tables), dtype=float, device=d)
        road.first = wp.array(np.cumsum([0] + [len(t) for t in tables[:-1]]).astype(np.int32), dtype=int, device=d)
        road.rows = wp.array(np.array([len(t) for t in tables], np.int32), dtype=int, device=d)
        road.s0 = wp.array(np.array([pth.s[0] for pth in paths], np.float32), dtype=float, device=d)
        road.ds = wp.array(np.array([pth.ds for pth in paths], np.float32), dtype=float, device=d)
        P = len(problems)
        S = max(max(o.n_steps for o in obs), 1)
        M = max(max(o.n_obstacles for o in obs), 1)
        pose = np.zeros((P, S, M, 4), np.float32)
        valid = np.zeros((P, S, M), np.int32)
        geom = np.zeros((P, M, 4), np.float32)
        n_obs = np.zeros(P, np.int32)
        for i, o in enumerate(obs):
            s, m = o.n_steps, o.n_obstacles
            n_obs[i] = m
            if m == 0:
                continue
            pose[i, :s, :m, 0:2] = o.center
            pose[i, :s, :m, 2] = np.cos(o.heading)
            pose[i, :s, :m, 3] = np.sin(o.heading)
            valid[i, :s, :m] = o.valid
            for j in range(m):  # per-obstacle cover, disc_count(l, w) discs; the kernel derives the count
                r, offs = disc_cover(float(o.length[j]), float(o.width[j]))
                geom[i, j] = (r, offs[0], offs[1] - offs[0] if len(offs) > 1 else 0.0, r + abs(offs[0]))
        ob = K.Obstacles()
        ob.pose = wp.array(pose.reshape(P * S, M, 4), dtype=wp.vec4, device=d)
        ob.valid = wp.array(valid.reshape(P * S, M), dtype=int, device=d)
        ob.geom = wp.array(geom, dtype=wp.vec4, device=d)
        ob.count = wp.array(n_obs, dtype=int, device=d)
        ob.steps = S
        self._sorted_obstacles(ob, pose.reshape(P * S, M, 4), valid.reshape(P * S, M), geom, n_obs)
        self._road, self._obs = road, ob  # new instances: recorded launches re-pack them
        self._static_gen += 1

    def _sorted_obstacles(self, ob, pose: np.ndarray, valid: np.ndarray, geom: np.ndarray, n_obs: np.ndarray) -> None:
        """Fill the sorted copy of ``Obstacles`` that ``direct_rows`` scans (``kernels.frenet.
        obstacles_near``): per (problem, step) row the present obstacles in ascending order along
        the axis (x or y) over which they spread more.  Only on the CPU (the rows shape of
        arbitrary samples, e.g. FISS+); on CUDA sorted = 0 and the kernels loop over all obstacles."""
        d = self.device
        R, M = valid.shape
        if d.is_cuda or M == 0:
            S = self._static
            ob.sorted = 0
            ob.spose = S.get("dummy_v2", (1, 1), wp.vec4)
            ob.sidx = S.get("dummy_i2", (1, 1), int)
            ob.nsorted = S.get("dummy_i1", (1,), int)
            ob.saxis = S.get("dummy_i1", (1,), int)
            ob.gmax = S.get("dummy_f1", (1,), float)
            return
        P = len(n_obs)
        present = valid != 0
        xy = pose[:, :, :2]
        lo = np.where(present[:, :, None], xy, np.inf).min(axis=1)  # (R, 2)
        hi = np.where(present[:, :, None], xy, -np.inf).max(axis=1)
        with np.errstate(invalid="ignore"):
            axis = ((hi[:, 1] - lo[:, 1]) > (hi[:, 0] - lo[:, 0])).astype(np.int32)  # rows without obstacles: 0
        key = np.where(present, np.take_along_axis(xy, axis[:, None, None], axis=2)[:, :, 0], np.inf)
        order = np.argsort(key, axis=1, kind="stable").astype(np.int32)
        n_sorted = present.sum(axis=1).astype(np.int32)
        finite = np.where(present, np.isfinite(xy).all(axis=2), True).all(axis=1)
        n_sorted[~finite] = -1
        spose = np.take_along_axis(pose, order[:, :, None].astype(np.int64), axis=1)
        gmax = np.zeros(P, np.float32)
        for i in range(P):
            if n_obs[i] > 0:
                gmax[i] = geom[i, : n_obs[i], 3].max()
        ob.sorted = 1
        ob.spose = wp.array(np.ascontiguousarray(spose, np.float32), dtype=wp.vec4, device=d)
        ob.sidx = wp.array(order, dtype=int, device=d)
        ob.nsorted = wp.array(n_sorted, dtype=int, device=d)
        ob.saxis = wp.array(axis, dtype=int, device=d)
        ob.gmax = wp.array(gmax, dtype=float, device=d)

    # -- candidates ---------------------------------------------------------------------------
    def _as_warp(self, candidates, P: int, validate: bool, B: Optional[_Buffers] = None):
        """(arr, N, kind): a float32 warp array on the evaluator's device whose first P * N
        rows are the candidates, zero-copy where possible (small CPU numpy inputs are copied
        into an owned buffer, which is cheaper than wrapping them)."""
        B = B or self._main
        c = candidates
        if (type(c) is np.ndarray and c.ndim == 2 and c.shape[1] == 3 and P == 1 and 0 < c.shape[0] <= _SMALL
                and self.device.is_cpu):  # the common small CPU case of the numpy branch below, first
            total = c.shape[0]
            if validate:
                self._validate_numpy(c)
            arr = B.get("cand", (total, 3), float)
            B.view(arr)[:total] = c
            return arr, total, "numpy"
        if torch is not None and isinstance(candidates, torch.Tensor):
            t = candidates
            if t.dim() not in (2, 3) or t.shape[-1] != 3:
                raise ValueError(f"candidates must have shape (N, 3) or (P, N, 3), got {tuple(t.shape)}")
            if t.dim() == 3 and t.shape[0] != P:
                raise ValueError(f"candidates: {t.shape[0]} problems given, set_problems has P = {P}; pass (N, 3) "
                                 f"for one problem or (P, N, 3)")
            if t.device.type != ("cpu" if self.device.is_cpu else "cuda") or (
                    self.device.is_cuda and t.device.index not in (None, self.device.ordinal)):
                raise ValueError(f"candidates are on {t.device}, the evaluator on {self.device}")
            if t.dtype != torch.float32 or not t.is_contiguous():
                t = t.to(torch.float32).contiguous()
            N = t.shape[-2]
            flat = t.reshape(-1, 3)
            if validate:
                self._validate_torch(flat)  # waits for the tensor
            elif self.device.is_cuda:  # the kernels (on Warp's stream) wait for torch's stream
                self.device.stream.wait_stream(self._torch_stream())
            key = (flat.data_ptr(), flat.shape[0])
            arr = self._torch_alias.get(key)
            if arr is None:
                if len(self._torch_alias) > 16:
                    self._torch_alias.clear()
                arr = wp.from_torch(flat, dtype=wp.float32)
                self._torch_alias[key] = arr
            total, kind = flat.shape[0], "torch"
        elif isinstance(candidates, wp.array):
            a = candidates
            if a.dtype == wp.vec3:
                a = wp.array(ptr=a.ptr, dtype=float, shape=(a.shape[0], 3), device=a.device, copy=False)
            if a.ndim != 2 or a.shape[1] != 3 or a.dtype != wp.float32:
                raise ValueError(f"warp candidates must be float32 (N, 3) or vec3 (N,), got {a.dtype} {a.shape}")
            if a.device != self.device:
                raise ValueError(f"candidates are on {a.device}, the evaluator on {self.device}")
            if validate:
                self._validate_numpy(a.numpy())
            N, total, kind, arr = a.shape[0] // P, a.shape[0], "warp", a
        else:
            c = np.asarray(candidates)
            if c.ndim not in (2, 3) or c.shape[-1] != 3:
                raise ValueError(f"candidates must have shape (N, 3) or (P, N, 3), got {c.shape}")
            if c.ndim == 3 and c.shape[0] != P:
                raise ValueError(f"candidates: {c.shape[0]} problems given, set_problems has P = {P}; pass (N, 3) "
                                 f"for one problem or (P, N, 3)")
            N = c.shape[-2]
            flat = c.reshape(-1, 3)
            total, kind = flat.shape[0], "numpy"
            if validate and self.device.is_cpu:
                self._validate_numpy(flat)
            if self.device.is_cpu and total > _SMALL:
                flat = np.ascontiguousarray(flat, dtype=np.float32)
                arr = wp.array(flat, dtype=float, device="cpu", copy=False)
                self._keepalive = flat
            elif self.device.is_cpu:
                arr = B.get("cand", (total, 3), float)
                B.view(arr)[:total] = flat
            else:  # host -> pinned staging -> device (asynchronous)
                self._wait_host()
                host = B.get("cand_host", (total, 3), float, pinned=True)
                host.numpy()[:total] = flat
                arr = B.get("cand", host.shape, float)
                wp.copy(arr, host, count=total * 3)
                if validate:  # checked on the device after the upload: one pass, three floats read back
                    self._validate_device(arr, total, B)
        if total == 0:
            raise ValueError("candidates: N = 0, nothing to evaluate")
        if total != P * N:
            raise ValueError(f"candidates: {total} rows for {P} problems; pass (N, 3) for one problem "
                             f"or (P, N, 3) with P = {P}")
        return arr, N, kind

    def _torch_stream(self):
        """torch's current CUDA stream on this device, as a Warp stream (cached per stream)."""
        ts = torch.cuda.current_stream(self.device.ordinal)
        hit = self._torch_streams.get(ts.cuda_stream)
        if hit is None:
            hit = self._torch_streams[ts.cuda_stream] = wp.stream_from_torch(ts)
        return hit

    def _check_values(self, finite: bool, t_min: float, t_max: float) -> None:
        if not finite:
            raise ValueError("candidates contain NaN or inf")
        if t_min <= 0:
            raise ValueError(f"candidates: horizon T must be > 0, got min T = {t_min}")
        if t_max > self.config.max_horizon + 1e-6:
            raise ValueError(f"candidates: T = {t_max} exceeds EvalConfig.max_horizon = {self.config.max_horizon}")

    def check_candidates(self, candidates) -> None:
        """Raise ValueError for candidates that ``evaluate(validate=True)`` rejects (NaN/inf,
        T outside (0, max_horizon]).  A planner whose rows all come from a box it checked once
        (grid cells, points clipped to the grid box) may then evaluate with validate=False."""
        self._validate_numpy(np.asarray(candidates, dtype=np.float32).reshape(-1, 3))

    def _validate_numpy(self, c: np.ndarray) -> None:
        if c.size == 0:
            raise ValueError("candidates: N = 0, nothing to evaluate")
        self._check_values(bool(np.isfinite(c).all()), float(c[:, 2].min()), float(c[:, 2].max()))

    def _validate_device(self, arr: wp.array, total: int, B: _Buffers) -> None:
        """``_validate_numpy`` of an uploaded (rows, 3) warp array, by the candidate_stats kernel."""
        if total == 0:
            raise ValueError("candidates: N = 0, nothing to evaluate")
        stats = B.get("cand_stats", (3,), float)
        host = B.get("cand_stats_host", (3,), float, pinned=True)
        host.numpy()[:] = (1.0, 3.0e38, -3.0e38)
        wp.copy(stats, host)
        K.launch_candidate_stats(total, arr, stats, device=self.device)
        wp.copy(host, stats)
        wp.synchronize_device(self.device)
        s = host.numpy()
        self._check_values(bool(s[0] > 0), float(s[1]), float(s[2]))

    def _validate_torch(self, t) -> None:
        if t.numel() == 0:
            raise ValueError("candidates: N = 0, nothing to evaluate")
        stats = torch.stack([torch.isfinite(t).all().float(), t[:, 2].min(), t[:, 2].max()]).cpu()
        self._check_values(bool(stats[0] > 0), float(stats[1]), float(stats[2]))

    # -- evaluation ---------------------------------------------------------------------------
    def evaluate(self, candidates, factors: Optional[GridFactors] = None, traj: bool = False,
                 validate: bool = True, output: Optional[str] = None) -> CandidateResults:
        """Score every candidate of every problem in one pass.

        candidates: (N, 3) or (P, N, 3) [d_f [m], s_d_f [m/s], T [s]]: torch tensor (CPU or
        CUDA, used zero-copy when float32 and contiguous), NumPy array or Warp array.  On CUDA
        a host NumPy array is uploaded and validated on the device every call: hand over a CUDA
        tensor where the candidates are made on the GPU.  One H200, 19 040 candidates per
        problem, 20 obstacles: P = 256 grid rows 8.3 ms from a tensor, 19.4 ms from NumPy;
        random rows 51 / 62 ms; P = 16 grid rows 1.0 / 1.5 ms
        (results/2026-12-24_gpu_h200_checks_batch).
        factors: optional ``GridFactors`` of the (N, 3) candidate set shared by all problems
        (grids); the lateral and longitudinal profiles are then computed once per distinct pair.
        traj: also return the full trajectories (N, K_max, len(TRAJ_FIELDS)).
        validate: check for NaN/inf and T outside (0, max_horizon] and raise ValueError (on
        CUDA this costs one small synchronisation).  Without it, invalid candidates are
        marked REJECT_INVALID (32) in the kernel and never crash it.
        output: "numpy", "torch" or "warp" (default: torch for torch input, else numpy).

        Returns without waiting for the device; ``best_plan()`` gives the chosen trajectory.
        """
        if output not in (None, "numpy", "torch", "warp"):
            raise ValueError(f"output must be 'numpy', 'torch' or 'warp', got {output!r}")
        if self.graph and not traj:
            return self._run_graph(candidates, factors, validate, output)
        return self._run(self._main, candidates, factors, traj, validate, output)

    def rollout(self, candidates, validate: bool = True, output: str = "numpy") -> CandidateResults:
        """Evaluate a few candidates with trajectories, into separate buffers, so that the
        results of the last ``evaluate`` call stay valid."""
        return self._run(self._aux, candidates, None, True, validate, output)

    #: ``score``: the CPU fast path's buffer starts with this many rows (it grows when needed).
    SCORE_ROWS = 8

    def score(self, candidates) -> tuple:
        """(total, reasons) of a few candidates of the single problem set, as Python lists: the raw
        total cost (the cost terms summed in float32 in term order, i.e. ``CandidateResults.total``;
        finite also for infeasible rows) and the rejection bits of each row.

        For searches that score a handful of rows per step (FISS+), with the same kernels and
        results as ``evaluate(candidates, validate=False)`` but without its generality: no
        validation (a NaN/inf row or a T outside (0, max_horizon] is marked REJECT_INVALID by
        the kernel), no argmin, no trajectories, and separate buffers, so the results of the last
        ``evaluate`` call stay valid.  On the CPU with one problem, numpy (k, 3) rows are copied
        into an owned buffer that is wired once and scored by one recorded ``direct_rows``
        launch (the rows shape); anything else takes the general path (``evaluate``'s) on the
        same buffers."""
        B = self._small
        c = candidates
        if (self.device.is_cpu and self.shape in ("auto", "rows") and type(c) is np.ndarray and c.ndim == 2
                and c.shape[1] == 3 and self._problems is not None and len(self._problems) == 1):
            k = c.shape[0]
            if k == 0:
                raise ValueError("candidates: N = 0, nothing to evaluate")
            return self._score_cpu(B, c, k)
        res = self._run(B, c, None, False, False, "numpy")
        return res.total.reshape(-1).tolist(), res.reasons.reshape(-1).tolist()

    def rows_pass(self, cells: np.ndarray) -> tuple:
        """The kernel arguments (lay, st, road, obs, ego, lim, w, out) of a pass over the rows of
        ``cells`` ((N, 3) float32 [d_f, s_d_f, T], rows inside the box the caller has checked with
        ``check_candidates``) for the one problem set, on buffers of their own, for a kernel of the
        caller's that evaluates rows with ``kernels.frenet.direct_row`` (FISS+'s search kernel):
        row i of ``out`` is then row i's result, with the same values as ``score``.  The rows are
        copied in when ``cells`` is another array object than last time; on CUDA the start states
        are copied here, so launch the kernel on this device's stream right after."""
        if self._problems is None:
            raise RuntimeError("rows_pass: call set_problem(s) first")
        if len(self._problems) != 1:
            raise ValueError(f"rows_pass: one problem at a time, got {len(self._problems)}")
        if not (isinstance(cells, np.ndarray) and cells.dtype == np.float32 and cells.ndim == 2
                and cells.shape[1] == 3 and cells.shape[0] > 0):
            raise ValueError("rows_pass: cells must be a non-empty (N, 3) float32 numpy array")
        B = self._rows
        N = cells.shape[0]
        arr = B.get("cand", (N, 3), float)
        src = B.rows_in
        if src is None or src[0] is not cells or src[1] != arr.ptr:
            if self.device.is_cuda:
                wp.copy(arr, wp.array(cells, dtype=float, device="cpu"), count=3 * N)
            else:
                B.view(arr)[:N] = cells
            B.rows_in = (cells, arr.ptr)
        self._prepare(B, arr, N, None, False)
        if self.device.is_cuda:
            self._copy_states(1)
            self._inflight = True
        return B.lay, self._starts, self._road, self._obs, self._ego, self._lim, self._w, B.out

    def _copy_states(self, P: int) -> None:
        """CUDA: the first P problems' start states (32 bytes each), from the pinned staging buffer
        set_problems wrote, into the device array the kernels read (in stream order)."""
        st = self._starts
        wp.copy(st.state, self._static.get("state_host", st.state.shape, float, pinned=True), count=P * 9)

    def _score_cpu(self, B: _Buffers, c: np.ndarray, k: int) -> tuple:
        """``score`` on the CPU: B's layout is wired for ``cap`` rows of its own candidate buffer
        (n = cap, so every row is problem 0's) and stays so until a larger call or a general pass
        on B rewires it; each call copies its rows in and launches direct_rows over k rows."""
        fast = B.wired_small
        if fast is None or k > fast[0] or B.layout is not fast[1] or B.generation != fast[2]:
            cap = max(k, self.SCORE_ROWS, 0 if fast is None else fast[0])
            arr = B.get("cand", (cap, 3), float)
            cap = arr.shape[0]
            self._prepare(B, arr, cap, None, False)
            fast = B.wired_small = (cap, B.layout, B.generation, B.view(arr), B.view(B.out.total),
                                    B.view(B.out.reasons))
        cand_h, total_h, reasons_h = fast[3:]
        cand_h[:k] = c
        K.launch_direct_rows(k, B.lay, self._starts, self._road, self._obs, self._ego, self._lim, self._w, B.out,
                             device=self.device, cache=B.launches)
        B.last = None  # (no result object refers to this pass)
        return total_h[:k].tolist(), reasons_h[:k].tolist()

    def _prepare(self, B: _Buffers, cand, N: int, factors, want_traj: bool):
        """Wire B's structs for this pass (P problems x N candidates); returns the pass description."""
        if self._problems is None:
            raise RuntimeError("evaluate: call set_problem(s) first")
        P = len(self._problems)
        n_total = P * N
        Kmax = self.k_max
        if factors is not None:
            if not isinstance(factors, GridFactors):
                raise TypeError(f"factors must be GridFactors, got {type(factors).__name__}")
            if factors.n != N:
                raise ValueError(f"factors describe {factors.n} candidates, got N = {N}")
        factorised = factors is not None
        shape = self.shape_for(n_total, factorised)
        direct = shape == "rows" and not factorised
        step_major = shape in ("steps", "walk")
        shortlist = step_major and factorised and n_total >= self.steps_shortlist_min
        ordered = factorised and self.order_for(shape) == "lon"
        if factorised:
            lat_src, lon_src, lat_idx, lon_idx, order = self._factor_arrays(factors, P, ordered)
            n_lat, n_lon = factors.lat_src.shape[0], factors.lon_src.shape[0]
        else:
            lat_src = lon_src = cand
            lat_idx = lon_idx = order = B.lay.lat_idx
            n_lat = n_lon = N
        lay, tab, out = B.lay, B.tab, B.out
        # skip the field writes where the layout is the last pass's (arrays by identity)
        arrays = (cand, lat_idx, lon_idx, lat_src, lon_src, order)
        counts = (N, n_lat, n_lon, 0 if factorised else 1, int(ordered))
        last_arrays, last_counts = B.layout
        if not _same_objects(arrays, last_arrays):
            for name, a in zip(("cand", "lat_idx", "lon_idx", "lat_src", "lon_src", "order"), arrays):
                _set(lay, name, a)
        if counts != last_counts:
            for name, v in zip(("n", "n_lat", "n_lon", "identity", "ordered"), counts):
                _set(lay, name, v)
        B.layout = (arrays, counts)
        # The buffers only grow, so a pass of the same mode that needs no more rows than the
        # last wiring finds the structs wired already (no buffer look-ups on the hot path).
        mode = (want_traj, direct, factorised, shape, shortlist, self._mapped_best())
        sizes = (P, P * n_lat, P * n_lon, n_total)
        wired = B.wired
        if wired is None or wired[0] != mode or not _fits(wired[1], sizes):
            nT = len(COST_TERMS)
            if shape == "rows" and not direct:  # profile tables, (rows, K): one thread walks a row
                _set(tab, "lat", B.get("lat", (P * n_lat, Kmax), wp.vec4))
                _set(tab, "lon_a", B.get("lon_a", (P * n_lon, Kmax), wp.vec4))
                _set(tab, "lon_b", B.get("lon_b", (P * n_lon, Kmax), wp.vec4))
                _set(tab, "lon_c", B.get("lon_c", (P * n_lon, Kmax), wp.vec4))
                _set(tab, "lon_d", B.get("lon_d", (P * n_lon, Kmax), wp.vec2))
            if shape == "rows" and factorised:
                _set(tab, "lat_sum", B.get("lat_sum", (P * n_lat,), wp.vec3))
                _set(tab, "lat_dmax", B.get("lat_dmax", (P,), float))
                _set(tab, "lon_sum", B.get("lon_sum", (P * n_lon,), wp.vec3))
                _set(tab, "lon_flag", B.get("lon_flag", (P * n_lon,), int))
                _set(tab, "near", B.get("near", (P * n_lon, Kmax * self.list_cap), int))
                _set(tab, "near_n", B.get("near_n", (P * n_lon, Kmax), int))
            if step_major:  # step-major (K, rows): a warp reads one step of 32 rows
                _set(tab, "lat", B.get("lat_k", (Kmax, P * n_lat), wp.vec4, grow_axis=1))
                _set(tab, "lon_a", B.get("lon_a_k", (Kmax, P * n_lon), wp.vec4, grow_axis=1))
                _set(tab, "lon_b", B.get("lon_b_k", (Kmax, P * n_lon), wp.vec4, grow_axis=1))
                _set(tab, "lon_c", B.get("lon_c_k", (Kmax, P * n_lon), wp.vec4, grow_axis=1))
                _set(tab, "lon_d", B.get("lon_d_k", (Kmax, P * n_lon), wp.vec2, grow_axis=1))
                _set(tab, "lon_kflag", B.get("lon_kflag", (Kmax, P * n_lon), int, grow_axis=1))
                if shape == "steps":  # the per-point results between candidate_steps and candidate_sums
                    _set(out, "kflag", B.get("kflag", (Kmax, n_total), int, grow_axis=1))
                    _set(out, "kprox", B.get("kprox", (Kmax, n_total), float, grow_axis=1))
                if shortlist:
                    _set(tab, "near", B.get("near_k", (Kmax, P * n_lon * self.list_cap), int, grow_axis=1))
                    _set(tab, "near_n", B.get("near_n_k", (Kmax, P * n_lon), int, grow_axis=1))
                    _set(tab, "lat_dk", B.get("lat_dk", (P, Kmax * K.DK_LANES), float))
            _set(tab, "shortlist", int(shortlist))
            _set(out, "cost", B.get("cost", (n_total,), float))
            _set(out, "total", B.get("total", (n_total,), float))
            _set(out, "reasons", B.get("reasons", (n_total,), int))
            _set(out, "terms", B.get("terms", (nT, n_total), float, grow_axis=1))
            _set(out, "npts", B.get("npts", (n_total,), int))
            _set(out, "best_cost", B.get("best_cost", (P, K.FEAS_LANES), float))
            _set(out, "best_idx", B.get("best_idx", (P,), int))
            _set(out, "n_feas", B.get("n_feas", (P, K.FEAS_LANES), int))
            info, traj, _ = B.get_best(P, Kmax, mapped=self._mapped_best())
            _set(out, "best_info", info)
            _set(out, "best_traj", traj)
            if want_traj:
                _set(out, "traj", B.get("traj", (n_total, Kmax, len(TRAJ_FIELDS)), float))
            _set(out, "want_traj", int(want_traj))
            B.wired = (mode, sizes)
        return P, N, n_total, n_lat, n_lon, factorised, direct, shape, shortlist

    #: "auto" on CUDA: one thread per (candidate, step) up to this many candidates per pass (the
    #: latency case: one or a few problems), one thread per candidate above it (the throughput case:
    #: 256 x 19040 on an H200, 2026-12-21: rows 21 ms, steps with shortlists 23.6 ms, without 41 ms).
    AUTO_STEPS_MAX = 65536
    #: steps shape, grids: from this many candidates per pass on, candidate_steps scans per-point
    #: obstacle shortlists (built by one more kernel) instead of every obstacle.  On an H200
    #: (2026-12-21, 20 obstacles, captured): N = 19040 0.162 ms with them, 0.178 ms without;
    #: N = 1000 0.064-0.073 ms without, 0.082 ms with (results/2026-12-21_gpu_latency/).
    steps_shortlist_min = 4096

    def shape_for(self, n_total: int, factorised: bool = True) -> str:
        """The launch shape of a pass over n_total candidates (see ``shape``).  "auto": rows on the
        CPU; on CUDA steps up to ``AUTO_STEPS_MAX`` candidates, above it walk for grids (256 x 19040
        on an H100: walk 13.4 ms, rows 16.5 ms, steps 21.8 ms; 2026-12-22, results/2026-12-22_gpu_h100_latency/)
        and rows for arbitrary samples (one fused kernel, no profile tables)."""
        if self.shape != "auto":
            return self.shape
        if self.device.is_cpu:
            return "rows"
        if n_total <= self.AUTO_STEPS_MAX:
            return "steps"
        return "walk" if factorised else "rows"

    def order_for(self, shape: str) -> str:
        """The thread order of a grid pass (see ``order``): "lon" runs the candidates longitudinal
        row by longitudinal row (``kernels.frenet.candidate_of``), "natural" in index order.  "auto":
        "lon" on CUDA for the shapes whose thread walks a candidate's steps (rows, walk), where a
        warp's threads would otherwise scan 32 different obstacle shortlists; "natural" elsewhere
        (for the steps shape with shortlists "lon" was slower on an H100: its lateral loads scatter).  Results are the
        same bit for bit either way; only the speed differs."""
        if self.order != "auto":
            return self.order
        return "lon" if self.device.is_cuda and shape in ("rows", "walk") else "natural"

    def _issue(self, B: _Buffers, desc, want_traj: bool, chosen: bool, readback: bool) -> bool:
        """Issue one pass on the device (no host synchronisation).  Returns whether the argmin
        ran: on the CPU the rows shape leaves it to the first read that needs it (``_argmin``;
        a search reading only costs and reasons skips one launch per call)."""
        P, N, n_total, n_lat, n_lon, factorised, direct, shape, shortlist = desc
        dev, cache = self.device, B.launches
        lay, tab, out = B.lay, B.tab, B.out
        st, road, obs, ego, lim, w = self._starts, self._road, self._obs, self._ego, self._lim, self._w
        if self.device.is_cuda:
            self._copy_states(P)
        if want_traj:
            if dev.is_cpu:  # the rows read back (rows >= n_steps of a candidate stay 0)
                B.view(out.traj)[:n_total] = 0.0
            else:
                out.traj.zero_()
        if shape == "rows":
            chunks = self.cpu_threads if (dev.is_cpu and n_total >= 2048) else 1
            if direct:
                K.launch_direct_rows(n_total, lay, st, road, obs, ego, lim, w, out, device=dev, pool=self._pool,
                                     chunks=chunks, cache=cache)
            else:
                K.launch_lateral_rows(P * n_lat, lay, st, lim, tab, device=dev, cache=cache)
                K.launch_longitudinal_rows(P * n_lon, lay, st, road, obs, ego, lim, tab, device=dev, cache=cache)
                K.launch_combine_rows(n_total, lay, st, obs, ego, lim, w, tab, out, device=dev, pool=self._pool,
                                      chunks=chunks, cache=cache)
            argmin = chosen or not dev.is_cpu
            if argmin and dev.is_cpu:
                K.launch_best_rows(P, N, out, device=dev, cache=cache)
            elif argmin:  # a serial scan per problem took 2.5 ms of a 256 x 19040 batch on an H100
                K.launch_parallel_argmin(P, N, out, device=dev, cache=cache)
        else:
            argmin = True
            K.launch_profile_steps(P * n_lat, P * n_lon, P, lay, st, road, lim, tab, out, device=dev, cache=cache)
            if shortlist:
                K.launch_shortlist_steps(P * n_lon, lay, st, obs, ego, lim, tab, device=dev, cache=cache)
            if shape == "walk":
                K.launch_candidate_walk(n_total, lay, st, obs, ego, lim, w, tab, out, device=dev, cache=cache)
            else:
                K.launch_candidate_steps(n_total, lay, st, obs, ego, lim, w, tab, out, device=dev, cache=cache)
                K.launch_candidate_sums(n_total, lay, st, lim, w, tab, out, device=dev, cache=cache)
            if want_traj:
                K.launch_candidate_traj(n_total, lay, lim, tab, out, device=dev, cache=cache)
            K.launch_argmin(n_total, N, out, device=dev, cache=cache)
        if chosen:
            K.launch_best_trajectory(P, lay, st, road, lim, tab, out, shape != "rows", device=dev, cache=cache)
        if readback:
            self._read_best(B, P)
        return argmin

    def _argmin(self, B: _Buffers, last: Optional[dict] = None) -> None:
        """Run the deferred argmin of B's last pass (rows shape on the CPU), once.  ``last``: the
        pass a result belongs to; a stale one (B ran again since) launches nothing."""
        last = B.last if last is None else last
        if last is B.last and not last["argmin"]:
            K.launch_best_rows(last["P"], last["N"], B.out, device=self.device, cache=B.launches)
            last["argmin"] = True

    def _host_best(self, B: _Buffers, P: int):
        """The pinned host copies (best_info, best_traj, flat) of the chosen plans (CUDA)."""
        return B.get_best(P, self.k_max, pinned=True)

    _best_readback = "mapped"

    @property
    def best_readback(self) -> str:
        """CUDA: how the chosen plans reach the host.  "mapped" (default): best_trajectory writes
        them into the pinned host buffer itself (``_Buffers.get_best(..., mapped=True)``); "copy": into device
        memory, then one device -> host copy.  Setting it drops the captured graphs and rewires
        the next pass."""
        return self._best_readback

    @best_readback.setter
    def best_readback(self, value: str) -> None:
        if value not in ("mapped", "copy"):
            raise ValueError(f"best_readback must be 'mapped' or 'copy', got {value!r}")
        if value != self._best_readback:
            self._best_readback = value
            self._graphs.clear()
            self._graph_fast.clear()
            for B in (self._main, self._aux, self._small, self._rows):
                B.wired = None

    def _mapped_best(self) -> bool:
        return self.device.is_cuda and self._best_readback == "mapped"

    def _read_best(self, B: _Buffers, P: int) -> None:
        """Issue the one device -> host copy of the first P problems' summaries and plans (none
        where best_trajectory writes them into host memory itself)."""
        if self._mapped_best():
            return
        flat_h = self._host_best(B, P)[2]
        flat_d = B.get_best(P, self.k_max)[2]
        wp.copy(flat_h, flat_d, count=P * flat_d.shape[1])

    def _run(self, B: _Buffers, candidates, factors, want_traj, validate, output) -> CandidateResults:
        if self._problems is None:
            raise RuntimeError("evaluate: call set_problem(s) first")
        P = len(self._problems)
        cand, N, kind = self._as_warp(candidates, P, validate, B)
        desc = self._prepare(B, cand, N, factors, want_traj)
        argmin = self._issue(B, desc, want_traj, chosen=False, readback=False)
        self._inflight = self.device.is_cuda
        B.last = {"P": P, "N": N, "chosen": False, "readback": False, "argmin": argmin, "steps": desc[7] != "rows"}
        return self._results(B, kind if output is None else output, P, N, want_traj)

    def _run_graph(self, candidates, factors, validate, output) -> CandidateResults:
        """One captured cycle.  The first call of a shape runs eagerly (allocation, module load)
        and captures; later calls copy the candidates into the graph's own buffer and replay.
        Calls with the same grid object (``factors`` given) as at capture upload nothing but the
        start states, which the graph copies itself.  Up to 4 shapes keep their graphs (e.g. SP
        and its fallback grid)."""
        B = self._main
        if self._problems is None:
            raise RuntimeError("evaluate: call set_problem(s) first")
        P = len(self._problems)
        if factors is not None:
            hit = self._graph_fast.get((P, factors.n, id(factors), B.generation, self._static_gen))
            if hit is not None and hit[0] is candidates:
                return self._replayed(B, hit[1], hit[2], P, factors.n, output)
        # the same CUDA tensor again without validation (a sampler's static output buffer): a graph
        # that also copies it in, replayed after torch's stream, with no other host work
        tkey = None
        if (factors is None and not validate and torch is not None and isinstance(candidates, torch.Tensor)
                and candidates.is_cuda and candidates.dtype == torch.float32 and candidates.is_contiguous()):
            tkey = ("torch", P, candidates.data_ptr(), tuple(candidates.shape), self._static_gen)
            hit = self._graph_fast.get(tkey)
            if hit is not None and hit[3] == B.generation:
                self.device.stream.wait_stream(self._torch_stream())
                return self._replayed(B, hit[1], "torch", P, hit[2], output)
        src, N, kind = self._as_warp(candidates, P, validate, B)
        n_total = P * N
        # The fast paths above replay without copying the candidates in (the grid's graph) or copy
        # them in inside the graph (the tensor's), so each owns its input buffer: sharing one, a
        # later pass of another shape overwrote the grid's candidates before its next replay.
        name = "cand_graph"  # the general path copies its candidates in before every replay
        if factors is not None:
            name = f"cand_graph/grid{id(factors)}"
        elif tkey is not None:
            name = f"cand_graph/t{tkey[2]}"
        own = B.get(name, (n_total, 3), float)
        desc = self._prepare(B, own, N, factors, False)
        if src.ptr != own.ptr:
            wp.copy(own, src, count=n_total * 3)
        key = (desc, B.generation, self._static_gen, id(factors), name)
        replay = self._graphs.get(key)
        if replay is not None:
            if tkey is not None:
                self._keep_source_graph(B, tkey, candidates, src, own, desc, N)
            return self._replayed(B, replay, kind, P, N, output)
        self._issue(B, desc, False, chosen=True, readback=True)  # this call's results, eagerly
        wp.synchronize_device(self.device)
        replay = self._capture(lambda: self._issue(B, desc, False, chosen=True, readback=True))
        if len(self._graphs) >= 4:
            self._graphs.clear()
            self._graph_fast.clear()
            B.drop("cand_graph/", keep=own)  # the input buffers of the dropped graphs
        self._graphs[(desc, B.generation, self._static_gen, id(factors), name)] = replay  # buffers may have grown
        if factors is not None:
            self._graph_fast[(P, N, id(factors), B.generation, self._static_gen)] = (candidates, replay, kind)
        if tkey is not None:
            self._keep_source_graph(B, tkey, candidates, src, own, desc, N)
        self._inflight = True
        B.last = {"P": P, "N": N, "chosen": True, "readback": True, "argmin": True}
        return self._results(B, kind if output is None else output, P, N, False)

    def _keep_source_graph(self, B: _Buffers, tkey, tensor, src, own, desc, N) -> None:
        """Capture (source tensor -> the graph's candidate buffer, then the pass) for the torch fast
        path of ``_run_graph``; the entry keeps the tensor, so its address stays its own."""
        n = desc[2] * 3
        replay = self._capture(lambda: (wp.copy(own, src, count=n),
                                        self._issue(B, desc, False, chosen=True, readback=True)))
        self._graph_fast[tkey] = (tensor, replay, N, B.generation)

    def _replayed(self, B: _Buffers, replay, kind, P, N, output) -> CandidateResults:
        replay()
        self._inflight = True
        B.last = {"P": P, "N": N, "chosen": True, "readback": True, "argmin": True}
        return self._results(B, kind if output is None else output, P, N, False)

    def _capture(self, issue):
        """Capture the device work of ``issue()`` as a CUDA graph; returns its replay."""
        with wp.ScopedCapture(device=self.device, force_module_load=False) as cap:
            issue()
        graph = cap.graph
        return lambda: wp.capture_launch(graph)

    def best_plan(self) -> BestPlan:
        """The cheapest feasible candidate of each problem of the last ``evaluate`` call, with its
        trajectory (written on the device by a small follow-up kernel, or by the captured graph),
        read in one device -> host copy.  Waits for the device."""
        B = self._main
        if B.last is None:
            raise RuntimeError("best_plan: call evaluate first")
        P = B.last["P"]
        if not B.last["chosen"]:
            self._argmin(B)
            K.launch_best_trajectory(P, B.lay, self._starts, self._road, self._lim, B.tab, B.out,
                                     B.last.get("steps", False), device=self.device, cache=B.launches)
            B.last["chosen"] = True
        if self.device.is_cpu:
            info = B.view(B.out.best_info)[:P]
            traj = B.view(B.out.best_traj)[:P]
        else:
            if not B.last["readback"]:
                self._read_best(B, P)
                B.last["readback"] = True
            wp.synchronize_device(self.device)
            self._inflight = False
            info_h, traj_h, _ = self._host_best(B, P)
            info, traj = B.view(info_h)[:P], B.view(traj_h)[:P]
        nT = len(COST_TERMS)
        return BestPlan(index=info[:, K.N_BEST - 1].astype(np.int64), cost=info[:, 0].astype(np.float64),
                        terms=info[:, 1:1 + nT].astype(np.float64), end_state=info[:, 1 + nT:4 + nT].astype(np.float64),
                        n_steps=info[:, 4 + nT].astype(np.int64), n_feasible=info[:, 5 + nT].astype(np.int64),
                        traj=traj.astype(np.float64))

    def _factor_arrays(self, f: GridFactors, P: int, ordered: bool):
        """The factors on the device, tiled over P problems: (lat_src, lon_src, lat_idx, lon_idx,
        order).  Ordered (longitudinal-row-major thread slots, ``order_for``), ``order`` lists the
        candidates by longitudinal row (stable), and the lateral rows are stored by (T, d_f): the
        threads of a warp, one longitudinal row's candidates in index order, then read consecutive
        lateral rows of the step-major tables.  Each row's profile is the same either way."""
        key = (id(f), P, ordered)
        hit = self._factors_cache.get(key)
        if hit is None or hit[0] is not f:
            d = self.device
            lat_src, lat_idx = f.lat_src, f.lat_idx
            order = np.arange(f.n, dtype=np.int32)
            if ordered:
                perm = np.lexsort((lat_src[:, 0], lat_src[:, 2]))  # by T, then d_f
                lat_src = lat_src[perm]
                lat_idx = np.argsort(perm).astype(np.int32)[lat_idx]
                order = np.argsort(f.lon_idx, kind="stable").astype(np.int32)
            hit = (f, wp.array(np.tile(lat_src, (P, 1)), dtype=float, device=d),
                   wp.array(np.tile(f.lon_src, (P, 1)), dtype=float, device=d),
                   wp.array(lat_idx, dtype=int, device=d), wp.array(f.lon_idx, dtype=int, device=d),
                   wp.array(order, dtype=int, device=d))
            if len(self._factors_cache) > 8:
                self._factors_cache.clear()
            self._factors_cache[key] = hit
        return hit[1:]

    def _results(self, B: _Buffers, output, P, N, want_traj) -> CandidateResults:
        if output == "torch" and torch is None:
            raise RuntimeError("output='torch' needs torch")
        return CandidateResults(_PassReader(self, B, output, P, N, want_traj))


class _PassReader:
    """Reads the fields of one pass for its ``CandidateResults``: views of B's output buffers
    as numpy (cached views on the CPU, a copy from CUDA), torch or Warp arrays."""

    __slots__ = ("ev", "B", "output", "P", "N", "want_traj", "last", "synced")

    def __init__(self, ev: BatchEvaluator, B: _Buffers, output: str, P: int, N: int, want_traj: bool):
        if output not in ("numpy", "torch", "warp"):
            raise KeyError(output)
        self.ev, self.B, self.output, self.P, self.N, self.want_traj = ev, B, output, P, N, want_traj
        self.last = B.last
        self.synced = False

    def conv(self, a: wp.array):
        if self.output == "numpy":
            return self.numpy(a)
        if self.output == "torch":
            dev = self.ev.device
            if dev.is_cuda and not self.synced:  # torch's stream waits for the kernels on Warp's stream
                self.ev._torch_stream().wait_stream(dev.stream)
                self.synced = True
            return wp.to_torch(a)
        return a

    def numpy(self, a: wp.array) -> np.ndarray:
        return self.B.view(a) if self.ev.device.is_cpu else a.numpy()

    def best_host(self) -> np.ndarray:
        ev, B, P, dev = self.ev, self.B, self.P, self.ev.device
        if self.last.get("readback") and dev.is_cuda:
            wp.synchronize_device(dev)
            ev._inflight = False
            b = B.view(ev._host_best(B, P)[0])[:P, K.N_BEST - 1].astype(np.int64)
        else:
            ev._argmin(B, self.last)
            b = self.numpy(B.out.best_idx)[:P].astype(np.int64)  # one small copy (and wait) on CUDA
            b = np.where(b >= self.N, -1, b)
        return b

    def __call__(self, name: str):
        out, P, N = self.B.out, self.P, self.N
        n = P * N
        if self.output == "warp":
            if name == "best":
                self.ev._argmin(self.B, self.last)
                return out.best_idx
            if name == "feasible":
                return None
            return {"cost": out.cost, "reasons": out.reasons, "terms": out.terms, "n_steps": out.npts,
                    "traj": out.traj if self.want_traj else None}[name]
        if name == "best":
            b = self.best_host()
            return int(b[0]) if P == 1 else b
        if name == "feasible":
            return self("reasons") == 0
        if name == "traj":
            if not self.want_traj:
                return None
            t = self.conv(out.traj)[:n]
            return t.reshape(P, N, *t.shape[1:]) if P > 1 else t
        if name == "terms":
            t = self.conv(out.terms)[:, :n]
            return t.reshape(len(COST_TERMS), P, N) if P > 1 else t
        a = self.conv({"cost": out.cost, "reasons": out.reasons, "n_steps": out.npts}[name])[:n]
        return a.reshape(P, N) if P > 1 else a
