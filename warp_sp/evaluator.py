"""Batched candidate evaluator: every Frenet candidate scored in one pass of Warp kernels.

Usage (any sampler)::

    ev = BatchEvaluator(EvalConfig(), device="cpu")        # or "cuda:0"
    ev.set_problem(problem)                                 # road, predictions, ego state
    res = ev.evaluate(candidates)                          # (N, 3) torch / numpy / warp
    res.best, res.cost[res.best], res.terms[:, res.best]

Buffers are allocated on first use with a capacity and reused by every later call (they
grow only when a call needs more).  Road and obstacle uploads are cached: calling
``set_problem`` again with the same ``ReferencePath`` / ``ObstaclePrediction`` objects only
uploads the ego state, the start step and the target speed.
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import warp as wp

from kernels import frenet as K

from .containers import (TRAJ_FIELDS, CandidateResults, EgoState, ObstaclePrediction, PlanningProblem,
                         ReferencePath)
from .params import COST_TERMS, EvalConfig, disc_cover

try:  # torch is a dependency, but keep the evaluator importable without it
    import torch
except ImportError:  # pragma: no cover
    torch = None

_initialised = False


def init_warp(quiet: bool = True) -> None:
    """Initialise Warp once.  Kernels are cached in $WARP_CACHE_PATH, or in ``.warp_cache``
    of the work tree when that is unset, so they compile once per checkout."""
    global _initialised
    if not _initialised:
        wp.config.quiet = quiet
        cache = os.environ.get("WARP_CACHE_PATH")
        if not cache:
            cache = str(Path(__file__).resolve().parents[1] / ".warp_cache")
        wp.config.kernel_cache_dir = cache
        wp.init()
        _initialised = True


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
    """Reusable device buffers of one evaluator; ``get`` grows an array only when needed."""

    def __init__(self, device):
        self.device = device
        self._arrays: dict = {}
        self.launches = K.LaunchCache()

    def get(self, name: str, shape: tuple, dtype, grow_axis: int = 0):
        """An array of at least ``shape``; reallocated (1.5x along grow_axis) only when too small."""
        a = self._arrays.get(name)
        dtype = {float: wp.float32, int: wp.int32}.get(dtype, dtype)
        shape = tuple(max(int(n), 1) for n in shape)
        if a is not None and a.dtype == dtype and len(a.shape) == len(shape) and all(
                have >= need for have, need in zip(a.shape, shape)):
            return a
        cap = list(shape)
        if a is not None and len(a.shape) == len(shape):
            cap = [max(c, h) for c, h in zip(cap, a.shape)]
            if a.shape[grow_axis] < shape[grow_axis]:
                cap[grow_axis] = max(shape[grow_axis], int(1.5 * a.shape[grow_axis]))
        a = wp.zeros(tuple(cap), dtype=dtype, device=self.device)
        self._arrays[name] = a
        return a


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
    """

    def __init__(self, config: EvalConfig = EvalConfig(), device: str = "cpu", v_reverse: float = 0.1,
                 cpu_threads: Optional[int] = None, list_cap: int = 8):
        if not isinstance(config, EvalConfig):
            raise TypeError(f"config must be an EvalConfig, got {type(config).__name__}")
        init_warp()
        self.config = config
        self.device = wp.get_device(device)
        self.k_max = config.max_steps
        self.v_reverse = float(v_reverse)
        if list_cap < 1:
            raise ValueError("list_cap must be >= 1")
        self.list_cap = int(list_cap)
        if cpu_threads is None:
            cpu_threads = min(os.cpu_count() or 1, 8)
        self.cpu_threads = max(int(cpu_threads), 1)
        self._pool = ThreadPoolExecutor(self.cpu_threads) if (self.device.is_cpu and self.cpu_threads > 1) else None
        veh = config.vehicle
        r, off = veh.cover()
        self._ego = (float(r), float(off[0]), float(off[1] - off[0]) if len(off) > 1 else 0.0, len(off),
                     float(r + np.abs(off).max()))
        self._main = _Buffers(self.device)
        self._aux = _Buffers(self.device)
        self._static = _Buffers(self.device)
        self._problems: Optional[list] = None
        self._static_key = None
        self._factors_cache: dict = {}
        self._host: dict = {}

    # -- problems ---------------------------------------------------------------------------
    @property
    def n_problems(self) -> int:
        return 0 if self._problems is None else len(self._problems)

    def set_problem(self, problem: PlanningProblem) -> None:
        self.set_problems([problem])

    def set_problems(self, problems: Sequence[PlanningProblem]) -> None:
        """Upload a batch of problems.  Roads and predictions are re-uploaded only when the
        objects differ from the previous call; ego states, start steps and target speeds are
        uploaded every time."""
        problems = _to_problem_list(problems)
        P = len(problems)
        key = tuple((id(p.path), id(p.obstacles)) for p in problems)
        if key != self._static_key:
            self._upload_static(problems)
            self._static_key = key
        ego = np.zeros((P, 6), np.float32)
        vt = np.zeros(P, np.float32)
        t0 = np.zeros(P, np.int32)
        for i, p in enumerate(problems):
            e = p.ego.as_array()
            if not np.all(np.isfinite(e)):
                raise ValueError(f"problem {i}: ego state contains NaN or inf: {p.ego}")
            if not (math.isfinite(p.v_target) and p.v_target >= 0):
                raise ValueError(f"problem {i}: v_target must be finite and >= 0, got {p.v_target}")
            if not (isinstance(p.t0, (int, np.integer)) and p.t0 >= 0):
                raise ValueError(f"problem {i}: t0 must be an int >= 0, got {p.t0!r}")
            ego[i], vt[i], t0[i] = e, p.v_target, p.t0
        self._ego_arr = self._static.get("ego", (P, 6), float)
        self._vt_arr = self._static.get("vt", (P,), float)
        self._t0_arr = self._static.get("t0", (P,), int)
        self._copy_in(self._ego_arr, ego)
        self._copy_in(self._vt_arr, vt)
        self._copy_in(self._t0_arr, t0)
        self._problems = problems

    def _copy_in(self, dst, src: np.ndarray) -> None:
        if self.device.is_cpu:  # the warp array's memory is a numpy view on the CPU
            view = dst.numpy()
            view.reshape(-1)[: src.size] = src.reshape(-1)
        else:
            host = self._host.get(dst.ptr)
            if host is None or host.shape != dst.shape:
                host = wp.zeros(dst.shape, dtype=dst.dtype, device="cpu", pinned=True)
                self._host[dst.ptr] = host
            host.numpy().reshape(-1)[: src.size] = src.reshape(-1)
            wp.copy(dst, host, count=int(src.size))

    def _upload_static(self, problems: list) -> None:
        paths = [p.path for p in problems]
        for i, path in enumerate(paths):
            if not isinstance(path, ReferencePath):
                raise TypeError(f"problem {i}: path must be a ReferencePath")
        tables = [pth.table() for pth in paths]
        off = np.cumsum([0] + [len(t) for t in tables[:-1]]).astype(np.int32)
        self._path = wp.array(np.concatenate(tables), dtype=float, device=self.device)
        self._path_off = wp.array(off, dtype=int, device=self.device)
        self._path_len = wp.array(np.array([len(t) for t in tables], np.int32), dtype=int, device=self.device)
        self._path_s0 = wp.array(np.array([pth.s[0] for pth in paths], np.float32), dtype=float, device=self.device)
        self._path_ds = wp.array(np.array([pth.ds for pth in paths], np.float32), dtype=float, device=self.device)
        obs = [p.obstacles for p in problems]
        for i, o in enumerate(obs):
            if not isinstance(o, ObstaclePrediction):
                raise TypeError(f"problem {i}: obstacles must be an ObstaclePrediction")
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
        self._obs_steps = S
        self._obs_pose = wp.array(pose.reshape(P * S, M, 4), dtype=wp.vec4, device=self.device)
        self._obs_valid = wp.array(valid.reshape(P * S, M), dtype=int, device=self.device)
        self._obs_geom = wp.array(geom, dtype=wp.vec4, device=self.device)
        self._n_obs = wp.array(n_obs, dtype=int, device=self.device)

    def update_state(self, ego: EgoState, t0: int, index: int = 0) -> None:
        """Change only problem ``index``'s start state and step (the closed loop's per-cycle update)."""
        if self._problems is None:
            raise RuntimeError("update_state: call set_problem first")
        p = self._problems[index]
        self._problems[index] = PlanningProblem(p.path, p.obstacles, ego, p.v_target, int(t0))
        self.set_problems(self._problems)

    # -- candidates ---------------------------------------------------------------------------
    def _as_warp(self, candidates, P: int, validate: bool):
        """(P*N, 3) float32 warp array on the evaluator's device, zero-copy where possible."""
        kind = "numpy"
        if torch is not None and isinstance(candidates, torch.Tensor):
            kind = "torch"
            t = candidates
            if t.dim() not in (2, 3) or t.shape[-1] != 3:
                raise ValueError(f"candidates must have shape (N, 3) or (P, N, 3), got {tuple(t.shape)}")
            dev = wp.device_from_torch(t.device)
            if dev != self.device:
                raise ValueError(f"candidates are on {t.device}, the evaluator on {self.device}")
            if t.dtype != torch.float32 or not t.is_contiguous():
                t = t.to(torch.float32).contiguous()
            N = t.shape[-2]
            flat = t.reshape(-1, 3)
            if validate:
                self._validate_torch(flat)
            arr = wp.from_torch(flat, dtype=wp.float32)
        elif isinstance(candidates, wp.array):
            kind = "warp"
            a = candidates
            if a.dtype == wp.vec3:
                a = wp.array(ptr=a.ptr, dtype=float, shape=(a.shape[0], 3), device=a.device, copy=False)
            if a.ndim != 2 or a.shape[1] != 3 or a.dtype != wp.float32:
                raise ValueError(f"warp candidates must be float32 (N, 3) or vec3 (N,), got {a.dtype} {a.shape}")
            if a.device != self.device:
                raise ValueError(f"candidates are on {a.device}, the evaluator on {self.device}")
            N = a.shape[0] // P
            if validate:
                self._validate_numpy(a.numpy())
            arr = a
        else:
            c = np.asarray(candidates)
            if c.ndim not in (2, 3) or c.shape[-1] != 3:
                raise ValueError(f"candidates must have shape (N, 3) or (P, N, 3), got {c.shape}")
            N = c.shape[-2]
            flat = np.ascontiguousarray(c.reshape(-1, 3), dtype=np.float32)
            if validate:
                self._validate_numpy(flat)
            if self.device.is_cpu:
                arr = wp.array(flat, dtype=float, device="cpu", copy=False)
                self._keepalive = flat
            else:
                arr = wp.array(flat, dtype=float, device=self.device)  # host -> device copy
        total = arr.shape[0]
        if total == 0:
            raise ValueError("candidates: N = 0, nothing to evaluate")
        if total != P * N or (kind != "warp" and getattr(candidates, "ndim", 2) == 3 and candidates.shape[0] != P):
            raise ValueError(f"candidates: {total} rows for {P} problems; pass (N, 3) for one problem "
                             f"or (P, N, 3) with P = {P}")
        return arr, N, kind

    def _check_values(self, finite: bool, t_min: float, t_max: float) -> None:
        if not finite:
            raise ValueError("candidates contain NaN or inf")
        if t_min <= 0:
            raise ValueError(f"candidates: horizon T must be > 0, got min T = {t_min}")
        if t_max > self.config.max_horizon + 1e-6:
            raise ValueError(f"candidates: T = {t_max} exceeds EvalConfig.max_horizon = {self.config.max_horizon}")

    def _validate_numpy(self, c: np.ndarray) -> None:
        if c.size == 0:
            raise ValueError("candidates: N = 0, nothing to evaluate")
        self._check_values(bool(np.isfinite(c).all()), float(c[:, 2].min()), float(c[:, 2].max()))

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
        CUDA, used zero-copy when float32 and contiguous), NumPy array or Warp array.
        factors: optional ``GridFactors`` of the (N, 3) candidate set shared by all problems
        (grids); the lateral and longitudinal profiles are then computed once per distinct pair.
        traj: also return the full trajectories (N, K_max, len(TRAJ_FIELDS)).
        validate: check for NaN/inf and T outside (0, max_horizon] and raise ValueError (on
        CUDA this costs one small synchronisation).  Without it, invalid candidates are
        marked REJECT_INVALID (32) in the kernel and never crash it.
        output: "numpy", "torch" or "warp" (default: torch for torch input, else numpy).
        """
        return self._run(self._main, candidates, factors, traj, validate, output)

    def rollout(self, candidates, validate: bool = True, output: str = "numpy") -> CandidateResults:
        """Evaluate a few candidates with trajectories, into separate buffers, so that the
        results of the last ``evaluate`` call stay valid (e.g. to roll out the chosen plan)."""
        return self._run(self._aux, candidates, None, True, validate, output)

    def _run(self, B: _Buffers, candidates, factors, want_traj, validate, output) -> CandidateResults:
        if self._problems is None:
            raise RuntimeError("evaluate: call set_problem(s) first")
        cfg = self.config
        P = len(self._problems)
        cand, N, kind = self._as_warp(candidates, P, validate)
        n_total = P * N
        Kmax = self.k_max
        dev = self.device
        if factors is not None:
            if factors.n != N:
                raise ValueError(f"factors describe {factors.n} candidates, got N = {N}")
            lat_src, lon_src, lat_idx, lon_idx = self._factor_arrays(factors, P)
            n_lat, n_lon, identity = factors.lat_src.shape[0], factors.lon_src.shape[0], 0
        else:
            lat_src = lon_src = cand
            lat_idx = lon_idx = self._static.get("dummy_idx", (1,), int)
            n_lat = n_lon = N
            identity = 1
        lat_tab = B.get("lat_tab", (P * n_lat, Kmax), wp.vec4)
        lat_sum = B.get("lat_sum", (P * n_lat,), wp.vec3)
        lon_a = B.get("lon_a", (P * n_lon, Kmax), wp.vec4)
        lon_b = B.get("lon_b", (P * n_lon, Kmax), wp.vec4)
        lon_c = B.get("lon_c", (P * n_lon, Kmax), wp.vec4)
        lon_sum = B.get("lon_sum", (P * n_lon,), wp.vec3)
        lon_flag = B.get("lon_flag", (P * n_lon,), int)
        cost = B.get("cost", (n_total,), float)
        reasons = B.get("reasons", (n_total,), int)
        terms = B.get("terms", (len(COST_TERMS), n_total), float, grow_axis=1)
        npts = B.get("npts", (n_total,), int)
        tr = B.get("traj", (n_total, Kmax, len(TRAJ_FIELDS)), float) if want_traj else \
            self._static.get("traj_dummy", (1, 1, len(TRAJ_FIELDS)), float)
        best_cost = B.get("best_cost", (P,), float)
        best_idx = B.get("best_idx", (P,), int)
        if want_traj:
            tr.zero_()

        lat_dmax = B.get("lat_dmax", (P,), float)
        L = self.list_cap
        lon_list = B.get("lon_list", (P * n_lon, Kmax * L), int)
        lon_cnt = B.get("lon_cnt", (P * n_lon, Kmax), int)
        er, eo0, edo, ne, eb = self._ego

        # 1. lateral quintics, one per distinct (d_f, T) row
        K.launch_lateral_profiles(P * n_lat, lat_src, n_lat, self._ego_arr, cfg.dt, Kmax, lat_tab=lat_tab,
                                  lat_sum=lat_sum, lat_dmax=lat_dmax, device=dev, cache=B.launches)
        # 2. longitudinal quartics + reference-path lookup + obstacle shortlists, per (s_d_f, T) row
        lon_inputs = [lon_src, n_lon, self._ego_arr, self._vt_arr, self._path, self._path_off, self._path_len,
                      self._path_s0, self._path_ds, cfg.dt, Kmax, cfg.vehicle.a_max, self.v_reverse, lat_dmax,
                      self._t0_arr, self._obs_pose, self._obs_valid, self._obs_geom, self._obs_steps, self._n_obs,
                      eb, L]
        K.launch_longitudinal_profiles(P * n_lon, lon_inputs, lon_a=lon_a, lon_b=lon_b, lon_c=lon_c,
                                       lon_sum=lon_sum, lon_flag=lon_flag, lon_list=lon_list, lon_cnt=lon_cnt,
                                       device=dev, cache=B.launches)
        # 3. per candidate: Cartesian transform, limits, collision, cost terms
        w = cfg.weights
        inputs = [cand, N, identity, lat_idx, lon_idx, n_lat, n_lon, lat_tab, lat_sum, lon_a, lon_b, lon_c,
                  lon_sum, lon_flag, lon_list, lon_cnt, L, self._t0_arr, self._obs_pose, self._obs_valid, self._obs_geom,
                  self._obs_steps, self._n_obs, er, eo0, edo, ne, eb, cfg.dt, Kmax,
                  cfg.vehicle.v_max, cfg.vehicle.kappa_max, int(cfg.check_curvature),
                  cfg.min_speed_for_dprime, w.w_v, w.w_a, w.w_j, w.w_d, w.w_dist, w.w_t, w.w_lc, int(want_traj)]
        chunks = self.cpu_threads if (dev.is_cpu and n_total >= 2048) else 1
        K.launch_combine_candidates(n_total, inputs, cost=cost, reasons=reasons, terms=terms, npts=npts, traj=tr,
                                    device=dev, pool=self._pool, chunks=chunks, cache=B.launches)
        # 4. best feasible candidate per problem
        K.launch_best(n_total, cost, N, P, best_cost=best_cost, best_idx=best_idx, device=dev, cache=B.launches)
        return self._results(kind if output is None else output, P, N, cost, reasons, terms, npts, best_idx,
                             tr if want_traj else None)

    def _factor_arrays(self, f: GridFactors, P: int):
        key = (id(f), P)
        hit = self._factors_cache.get(key)
        if hit is None or hit[0] is not f:
            d = self.device
            hit = (f, wp.array(np.tile(f.lat_src, (P, 1)), dtype=float, device=d),
                   wp.array(np.tile(f.lon_src, (P, 1)), dtype=float, device=d),
                   wp.array(f.lat_idx, dtype=int, device=d), wp.array(f.lon_idx, dtype=int, device=d))
            if len(self._factors_cache) > 8:
                self._factors_cache.clear()
            self._factors_cache[key] = hit
        return hit[1:]

    def _results(self, output, P, N, cost, reasons, terms, npts, best_idx, tr) -> CandidateResults:
        n = P * N
        if output == "warp":
            conv = lambda a: a  # noqa: E731
        elif output == "torch":
            if torch is None:
                raise RuntimeError("output='torch' needs torch")
            conv = wp.to_torch
        elif output == "numpy":
            conv = lambda a: a.numpy()  # noqa: E731  (zero-copy view on the CPU, a copy from CUDA)
        else:
            raise ValueError(f"output must be 'numpy', 'torch' or 'warp', got {output!r}")
        if output == "warp":
            c, r, t, k, b = cost, reasons, terms, npts, best_idx
            feas = None
            best = b
            traj = tr
        else:
            c = conv(cost)[:n]
            r = conv(reasons)[:n]
            t = conv(terms)[:, :n]
            k = conv(npts)[:n]
            b = conv(best_idx)[:P]
            feas = r == 0
            traj = conv(tr)[:n] if tr is not None else None
            if output == "torch":
                b_host = b.cpu().numpy()
            else:
                b_host = np.asarray(b)
            b_host = np.where(b_host >= N, -1, b_host).astype(np.int64)
            if P > 1:
                c, r, k, feas = (x.reshape(P, N) for x in (c, r, k, feas))
                t = t.reshape(len(COST_TERMS), P, N)
                if traj is not None:
                    traj = traj.reshape(P, N, *traj.shape[1:])
                best = b_host
            else:
                best = int(b_host[0])
        return CandidateResults(cost=c, feasible=feas, reasons=r, terms=t, best=best, n_steps=k, traj=traj)
