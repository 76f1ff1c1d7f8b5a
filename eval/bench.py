"""Benchmark of the batched Warp candidate evaluator (and of FOP / FISS+ planning cycles), with
the C++ planners of ``fiss-planner`` as peer rows.  A benchmark, not a timed test.

    python -m eval.bench                          # cpu (+ cuda if present), full grid, peers
    python -m eval.bench --devices cuda --repeats 100
    python -m eval.bench --quick --no-peer --out runs/bench.json

Scene: ``straight_path(400)``, ego at s = 10 m, s_d = 10 m/s, d = 0; 0 / 5 / 20 moving cars in
lanes d in {0, +3.5, -3.5}, ahead and behind (seeded, nested: the 5-car set is the first 5 of
the 20), predicted 120 steps (dt = 0.1 s).  Candidate box d in [-1.7, 1.7] m,
s_d in [0, 14] m/s, T in [3, 5] s; v_target = 14 m/s.

Rows (``kind``):
  eval   one ``BatchEvaluator.evaluate`` call; mode "grid" (cube grid / dense expert with
         ``GridSampler.factors``, as FOP) or "random" (seeded uniform samples, identity path);
         input "numpy" or "torch" (CPU tensor; CUDA tensor = zero-copy path on the GPU).
  batch  P problems (distinct ego states and start steps) x N candidates in one call; mode
         "grid" ((P, N, 3) tiled grid + shared factors) or "random" ((P, N, 3) samples).
  plan   one ``SamplingPlanner.plan`` cycle of our FOP (set_problem + evaluate + select + rollout).
  cycle  one evaluator cycle as a planner can run it: set_problem + evaluate (grid) + best_plan()
         (the chosen trajectory, one device -> host copy).
  lean   one small ``evaluate`` of random samples with validate=False, reading only res.best
         (FISS+-style calls; the fixed cost per call).

``exec`` of eval / batch / cycle rows: "eager" (launches per call) or "graph" (CUDA only:
``BatchEvaluator(graph=True)``, one captured cycle replayed per call), measured in the same run.
CPU launches are split over ``--cpu-threads`` threads (recorded in the JSON's config).
  fiss   one ``warp_sp.planners.fiss`` FISS+ cycle (warm: history kept; cold: ``reset()`` before each
         call, outside the timed region); ``generated`` = PlanResult.n_evaluated.
  peer   one ``Planner.plan`` call of the C++ peer (``eval.peer``); ``generated`` =
         PlanStats.num_generated.
  pair   ``--fiss-pair``: our FISS+ plan call and the C++ ``fiss_plus`` one, interleaved call by
         call in one loop (the order alternates), so both see the same machine: on a shared VM
         whose speed drifts by 1.5x for seconds at a time, rows measured one after the other can
         land in different phases.  ``median_ms`` is ours, ``peer_median_ms`` the C++'s, and
         ``ratio_median`` the median of the per-pair ratios ours / C++.

Timing: >= 3 warm-up calls (kernel compilation excluded), then R repeats; after every call
``wp.synchronize_device``; ``time.perf_counter`` around call + synchronisation.  A case whose
calls are slow runs fewer repeats (at least 5) to stay within ``--max-case-s``; the row records
the repeats it ran.  Mcand-steps/s = sum of n_steps over all candidates / median time.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

_REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("WARP_CACHE_PATH", str(_REPO / ".warp_cache"))

import warp as wp  # noqa: E402

from warp_sp.core.containers import EgoState, ObstaclePrediction, PlanningProblem, ReferencePath  # noqa: E402
from warp_sp.core.evaluator import BatchEvaluator, init_warp  # noqa: E402
from warp_sp.core.params import EvalConfig, SamplingGrid, VehicleParams, n_steps  # noqa: E402
from warp_sp.core.params import is_grid_size  # noqa: E402
from warp_sp.core.paths import RUNS  # noqa: E402
from warp_sp.planners.sampling import GridSampler, make_fop  # noqa: E402
from warp_sp.planners.base import PlanContext  # noqa: E402
from warp_sp.app.provenance import git_info  # noqa: E402
from warp_sp.core.refpath import straight_path  # noqa: E402

from . import peer as peer_mod  # noqa: E402

try:
    import torch
except ImportError:  # pragma: no cover
    torch = None

SCHEMA = "warp_sp.bench/1"
FULL_N = (1, 8, 16, 64, 125, 216, 512, 1000, 19040)
FULL_OBS = (0, 5, 20)
QUICK_N = (8, 125)
QUICK_OBS = (0, 5)
BATCH_P = {"cpu": (1, 4), "cuda": (1, 16, 256)}
PEER_N = (125, 216, 512, 1000, 19040)  # 5^3 ... 10^3 and the 34 x 28 x 20 expert grid
LANES = (0.0, 3.5, -3.5)

#: Targets: (name, device type, row selector, limit [ms], peer reference [ms] measured earlier on this CPU).
TARGETS = (
    ("cpu_n1000_obs20", "cpu", {"kind": "eval", "mode": "grid", "n": 1000, "obstacles": 20}, 10.0, 31.0),
    ("cpu_n19040_obs20", "cpu", {"kind": "eval", "mode": "grid", "n": 19040, "obstacles": 20}, 60.0, 684.0),
    ("cpu_lean_n1", "cpu", {"kind": "lean", "n": 1}, 0.05, None),
    ("gpu_n19040_obs20", "cuda", {"kind": "eval", "mode": "grid", "n": 19040, "obstacles": 20}, 0.1, None),
    ("gpu_n1000_obs20", "cuda", {"kind": "eval", "mode": "grid", "n": 1000, "obstacles": 20}, 0.05, None),
    ("gpu_batch256_n19040", "cuda", {"kind": "batch", "mode": "grid", "n": 19040, "problems": 256}, 10.0, None),
    ("gpu_cycle_n19040_obs20", "cuda", {"kind": "cycle", "n": 19040, "obstacles": 20}, 0.3, None),
)
LEAN_N = (1, 8, 64)


# --- scene ------------------------------------------------------------------------------------

@dataclass
class Scene:
    """One synthetic planning problem (shared by our evaluator and the peer adapter)."""

    path: ReferencePath
    obstacles: ObstaclePrediction
    ego: EgoState
    v_target: float = 14.0
    t0: int = 0
    dt: float = 0.1
    d_range: tuple = (-1.7, 1.7)
    v_range: tuple = (0.0, 14.0)
    t_range: tuple = (3.0, 5.0)
    vehicle: VehicleParams = field(default_factory=VehicleParams)

    @property
    def problem(self) -> PlanningProblem:
        return PlanningProblem(self.path, self.obstacles, self.ego, self.v_target, self.t0)


def make_obstacles(path: ReferencePath, m: int, ego_s: float = 10.0, n_steps_pred: int = 120, dt: float = 0.1,
                   seed: int = 7, pool: int = 20) -> ObstaclePrediction:
    """m moving cars along a straight road (the first m of a seeded pool of max(m, pool) cars).

    Car i drives in lane LANES[i % 3] at constant speed in [6, 14] m/s, ahead of the ego
    (s0 - ego_s in [12, 110] m) when (i // 3) is even, else behind (in [-45, -10] m); cars of one
    lane are >= 9 m apart at t = 0."""
    rng = np.random.default_rng(seed)
    total = max(m, pool)
    s0, lane, speed, length = [], [], [], []
    for i in range(total):
        d = LANES[i % 3]
        ahead = (i // 3) % 2 == 0
        for _ in range(1000):
            s = ego_s + (rng.uniform(12.0, 110.0) if ahead else -rng.uniform(10.0, 45.0))
            if all(abs(s - s2) >= 9.0 for s2, d2 in zip(s0, lane) if d2 == d):
                break
        s0.append(s)
        lane.append(d)
        speed.append(rng.uniform(6.0, 14.0))
        length.append(rng.uniform(4.0, 5.0))
    s0, lane, speed, length = (np.asarray(a[:m], np.float64) for a in (s0, lane, speed, length))
    t = np.arange(n_steps_pred) * dt
    s = s0[None, :] + speed[None, :] * t[:, None]  # (S, m)
    d = np.broadcast_to(lane[None, :], s.shape)
    # the road is straight: world pose from its first sample and heading (also beyond its end)
    th = float(path.theta[0])
    center = np.stack([path.x[0] + s * math.cos(th) - d * math.sin(th),
                       path.y[0] + s * math.sin(th) + d * math.cos(th)], -1)
    heading = np.full(s.shape, th)
    valid = np.ones(s.shape, bool)
    return ObstaclePrediction(center.reshape(n_steps_pred, m, 2), heading, valid, length,
                              np.full(m, 1.8), ids=np.arange(1, m + 1))


def make_scene(m: int, seed: int = 7, ego_s: float = 10.0, ego_v: float = 10.0) -> Scene:
    path = straight_path(400)
    obs = make_obstacles(path, m, ego_s=ego_s, seed=seed)
    return Scene(path=path, obstacles=obs, ego=EgoState(s=ego_s, s_d=ego_v, s_dd=0.0, d=0.0, d_d=0.0, d_dd=0.0))


def random_candidates(n: int, scene: Scene, seed: int, shape_prefix: tuple = ()) -> np.ndarray:
    """Seeded uniform samples in the box, float32 (*shape_prefix, n, 3)."""
    rng = np.random.default_rng([seed, n] + list(shape_prefix))
    lo = np.array([scene.d_range[0], scene.v_range[0], scene.t_range[0]])
    hi = np.array([scene.d_range[1], scene.v_range[1], scene.t_range[1]])
    return rng.uniform(lo, hi, size=tuple(shape_prefix) + (n, 3)).astype(np.float32)


def batch_problems(scene: Scene, P: int) -> list:
    """P distinct problems on the scene's road and predictions (ego state and t0 vary)."""
    out = []
    for p in range(P):
        ego = EgoState(s=10.0 + (3.1 * p) % 40.0, s_d=6.0 + (0.37 * p) % 8.0, s_dd=((0.21 * p) % 1.0) - 0.5,
                       d=((0.13 * p) % 1.0) - 0.5, d_d=((0.07 * p) % 0.4) - 0.2, d_dd=0.0)
        out.append(PlanningProblem(scene.path, scene.obstacles, ego, scene.v_target, int(p % 10)))
    return out


# --- timing -----------------------------------------------------------------------------------

def time_calls(fn: Callable[[], object], sync: Callable[[], None], repeats: int, warmup: int = 3,
               max_case_s: float = 30.0, min_repeats: int = 5, before: Optional[Callable[[], None]] = None):
    """Warm up, then time ``repeats`` calls of fn() + sync().  Returns (times [s], last result)."""
    res = None
    t_last = 0.0
    for _ in range(max(warmup, 0)):
        if before is not None:
            before()
        t = time.perf_counter()
        res = fn()
        sync()
        t_last = time.perf_counter() - t
    if t_last > 0 and repeats * t_last > max_case_s:
        repeats = max(min_repeats, int(max_case_s / t_last))
    times = []
    for _ in range(repeats):
        if before is not None:
            before()
        t = time.perf_counter()
        res = fn()
        sync()
        times.append(time.perf_counter() - t)
    return times, res


def summarize(times) -> dict:
    a = np.asarray(times, dtype=np.float64) * 1e3
    return {"repeats": int(a.size), "median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)),
            "mean_ms": float(a.mean()), "min_ms": float(a.min()), "max_ms": float(a.max()),
            "std_ms": float(a.std())}


def _to_int(x) -> int:
    return int(x.sum().item()) if hasattr(x, "sum") and hasattr(x.sum(), "item") else int(np.asarray(x).sum())


# --- environment ------------------------------------------------------------------------------

def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8").splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def loadavg() -> Optional[list]:
    try:
        return [float(x) for x in Path("/proc/loadavg").read_text(encoding="utf-8").split()[:3]]
    except OSError:
        try:
            return list(os.getloadavg())
        except OSError:
            return None


def device_info(dev: str) -> dict:
    d = wp.get_device(dev)
    info = {"warp_device": str(d.alias), "name": cpu_name() if d.is_cpu else str(d.name)}
    if d.is_cpu:
        info.update(cpu_count=os.cpu_count())
    else:
        info["total_memory"] = getattr(d, "total_memory", None)
        if torch is not None and torch.cuda.is_available():
            idx = getattr(d, "ordinal", 0)
            info["torch_name"] = torch.cuda.get_device_name(idx)
            info["capability"] = list(torch.cuda.get_device_capability(idx))
    return info


def versions() -> dict:
    return {"python": platform.python_version(), "numpy": np.__version__, "warp": wp.config.version,
            "torch": None if torch is None else torch.__version__,
            "torch_cuda": None if torch is None else torch.version.cuda,
            "fiss_planner": peer_mod.peer_version(), "platform": platform.platform()}


def _free_bytes(dev: str) -> Optional[int]:
    d = wp.get_device(dev)
    free = getattr(d, "free_memory", None)
    if free is None and torch is not None and torch.cuda.is_available():
        free = torch.cuda.mem_get_info(getattr(d, "ordinal", 0))[0]
    return None if free is None else int(free)


# --- cases ------------------------------------------------------------------------------------

class Bench:
    def __init__(self, args):
        self.args = args
        self.rows: list = []
        self.notes: list = []
        self._scenes: dict = {}

    def scene(self, m: int) -> Scene:
        if m not in self._scenes:
            self._scenes[m] = make_scene(m, seed=self.args.seed)
        return self._scenes[m]

    def add(self, row: dict) -> dict:
        self.rows.append(row)
        if self.args.verbose:
            print(format_row(row), flush=True)
        return row

    def _timing(self, fn, sync, before=None, repeats=None):
        a = self.args
        return time_calls(fn, sync, repeats or a.repeats, warmup=a.warmup, max_case_s=a.max_case_s, before=before)

    # our evaluator, single problem
    def run_eval(self, dev: str, evs: dict):
        a = self.args
        ev0 = evs["eager"]
        sync = lambda: wp.synchronize_device(ev0.device)  # noqa: E731
        tdev = "cpu" if ev0.device.is_cpu else f"cuda:{ev0.device.ordinal}"
        for m in a.obstacles:
            sc = self.scene(m)
            for ev in evs.values():
                ev.set_problem(sc.problem)
            for n in a.n:
                modes = [md for md in a.modes if md != "grid" or is_grid_size(n)]
                for mode in modes:
                    if mode == "grid":
                        gs = GridSampler(SamplingGrid.for_n(n))
                        cand_np, factors = gs.candidates, gs.factors
                    else:
                        cand_np, factors = random_candidates(n, sc, a.seed), None
                    for inp in a.inputs:
                        if inp == "torch":
                            if torch is None:
                                continue
                            cand = torch.from_numpy(cand_np).to(tdev)
                        else:
                            cand = cand_np
                        for ex, ev in evs.items():
                            fn = lambda c=cand, f=factors, e=ev: e.evaluate(c, factors=f)  # noqa: E731
                            times, res = self._timing(fn, sync)
                            steps = _to_int(res.n_steps)
                            st = summarize(times)
                            self.add({"kind": "eval", "device": dev, "exec": ex, "mode": mode, "input": inp,
                                      "output": "torch" if inp == "torch" else "numpy", "n": n, "problems": 1,
                                      "obstacles": m, **st, "cand_steps": steps,
                                      "mcand_steps_per_s": steps / (st["median_ms"] * 1e-3) / 1e6,
                                      "n_feasible": _to_int(res.feasible), "best": int(res.best)})

    # small calls of random samples, validate=False, reading only the argmin (FISS+-style)
    def run_lean(self, dev: str, ev: BatchEvaluator):
        a = self.args
        sync = lambda: wp.synchronize_device(ev.device)  # noqa: E731
        m = 20 if 20 in a.obstacles else max(a.obstacles)
        sc = self.scene(m)
        ev.set_problem(sc.problem)
        for n in a.lean_n:
            cand = random_candidates(n, sc, a.seed)
            fn = lambda c=cand: ev.evaluate(c, validate=False).best  # noqa: E731
            times, best = self._timing(fn, sync)
            self.add({"kind": "lean", "device": dev, "exec": "eager", "mode": "random", "input": "numpy", "n": n,
                      "problems": 1, "obstacles": m, **summarize(times), "best": int(best)})

    # one evaluator cycle: state upload, evaluation, the chosen trajectory on the host
    def run_cycle(self, dev: str, evs: dict):
        a = self.args
        sync = lambda: wp.synchronize_device(evs["eager"].device)  # noqa: E731
        for m in a.obstacles:
            sc = self.scene(m)
            for n in a.plan_n:
                gs = GridSampler(SamplingGrid.for_n(n))
                for ex, ev in evs.items():
                    def fn(e=ev, g=gs):
                        e.set_problem(sc.problem)
                        e.evaluate(g.candidates, factors=g.factors)
                        return e.best_plan()

                    times, bp = self._timing(fn, sync)
                    self.add({"kind": "cycle", "device": dev, "exec": ex, "mode": "grid", "input": "numpy", "n": n,
                              "problems": 1, "obstacles": m, **summarize(times), "best": int(bp.index[0]),
                              "plan_steps": int(bp.n_steps[0])})

    # our evaluator, P problems in one call
    def run_batch(self, dev: str, evs: dict):
        a = self.args
        ev = evs["eager"]
        sync = lambda: wp.synchronize_device(ev.device)  # noqa: E731
        is_cpu = ev.device.is_cpu
        tdev = "cpu" if is_cpu else f"cuda:{ev.device.ordinal}"
        m = 20 if 20 in a.obstacles else max(a.obstacles)
        sc = self.scene(m)
        n = a.batch_n
        Ps = a.batch_p if a.batch_p is not None else BATCH_P["cpu" if is_cpu else "cuda"]
        modes = [md for md in a.modes if md != "grid" or is_grid_size(n)]
        if is_cpu and "random" in modes and not a.cpu_batch_random:
            modes.remove("random")
            self.notes.append("batch random mode skipped on CPU (pass --cpu-batch-random)")
        gs = GridSampler(SamplingGrid.for_n(n)) if is_grid_size(n) else None
        for P in Ps:
            for e in evs.values():
                e.set_problems(batch_problems(sc, P))
            for mode in modes:
                if mode == "grid":
                    cand_np, factors = np.tile(gs.candidates[None], (P, 1, 1)), gs.factors
                else:
                    cand_np, factors = random_candidates(n, sc, a.seed, (P,)), None
                    if not is_cpu:
                        need = P * n * (ev.k_max * (3 * 16 + 16 + 4 * (ev.list_cap + 1)) + 64)
                        free = _free_bytes(dev)
                        if free is not None and need > 0.6 * free:
                            self.notes.append(f"batch random P={P} N={n} on {dev} skipped: needs ~{need / 2**30:.1f} GiB"
                                              f" of {free / 2**30:.1f} GiB free")
                            continue
                # the batch as the caller holds it: a tensor on the device (zero-copy) and, where
                # asked for, a host NumPy array (uploaded and validated per call)
                inputs = [i for i in ("torch", "numpy") if i in a.inputs and (i == "numpy" or torch is not None)]
                for inp in inputs or ["numpy"]:
                    cand = torch.from_numpy(cand_np).to(tdev) if inp == "torch" else cand_np
                    for ex, e in evs.items():
                        fn = lambda c=cand, f=factors, e=e: e.evaluate(c, factors=f)  # noqa: E731
                        times, res = self._timing(fn, sync, repeats=a.batch_repeats or a.repeats)
                        steps = _to_int(res.n_steps)
                        st = summarize(times)
                        best = np.asarray(res.best).reshape(-1)
                        self.add({"kind": "batch", "device": dev, "exec": ex, "mode": mode, "input": inp,
                                  "output": inp, "n": n, "problems": P, "obstacles": m, **st, "cand_steps": steps,
                                  "mcand_steps_per_s": steps / (st["median_ms"] * 1e-3) / 1e6,
                                  "n_feasible": _to_int(res.feasible), "n_solved": int((best >= 0).sum())})
                        del res
                    del cand

    # our FOP planning cycle
    def run_fop_plan(self, dev: str, ev: BatchEvaluator):
        a = self.args
        sync = lambda: wp.synchronize_device(ev.device)  # noqa: E731
        for m in a.obstacles:
            sc = self.scene(m)
            for n in a.plan_n:
                pl = make_fop(n, ev)
                ctx = PlanContext(problem=sc.problem, step=sc.t0)
                times, res = self._timing(lambda: pl.plan(ctx), sync)
                st = summarize(times)
                self.add({"kind": "plan", "device": dev, "planner": pl.name, "mode": "grid", "input": "numpy",
                          "n": n, "problems": 1, "obstacles": m, **st, "generated": int(res.n_evaluated),
                          "n_feasible": int(res.n_feasible), "success": bool(res.success)})

    # our FISS+ planning cycle (warp_sp.planners.fiss, written in parallel; optional)
    def run_fiss(self, dev: str, ev: BatchEvaluator):
        a = self.args
        try:
            from warp_sp.planners.fiss import make_fiss
        except Exception as e:  # noqa: BLE001
            self.notes.append(f"our FISS+ rows skipped: warp_sp.planners.fiss.make_fiss unavailable ({type(e).__name__}: {e})")
            return
        sync = lambda: wp.synchronize_device(ev.device)  # noqa: E731
        for m in a.obstacles:
            sc = self.scene(m)
            for n in a.plan_n:
                try:
                    pl = make_fiss(n, ev)
                except Exception as e:  # noqa: BLE001
                    self.notes.append(f"our FISS+ N={n}: make_fiss failed ({type(e).__name__}: {e})")
                    continue
                ctx = PlanContext(problem=sc.problem, step=sc.t0)
                for variant in ("warm", "cold"):
                    gen: list = []

                    def fn():
                        r = pl.plan(ctx)
                        gen.append(int(r.n_evaluated))
                        return r

                    before = pl.reset if variant == "cold" else None
                    if variant == "warm":
                        pl.reset()
                    try:
                        times, res = self._timing(fn, sync, before=before)
                    except Exception as e:  # noqa: BLE001
                        self.notes.append(f"our FISS+ N={n} obs={m} {variant}: plan failed ({type(e).__name__}: {e})")
                        break
                    gen_t = gen[-len(times):]
                    st = summarize(times)
                    self.add({"kind": "fiss", "device": dev, "planner": getattr(pl, "name", "FISS+"),
                              "variant": variant, "mode": "grid", "input": "numpy", "n": n, "problems": 1,
                              "obstacles": m, **st, "generated": float(np.median(gen_t)),
                              "generated_min": int(min(gen_t)), "generated_max": int(max(gen_t)),
                              "n_feasible": int(res.n_feasible), "success": bool(res.success)})

    # our FISS+ and the C++ fiss_plus, interleaved call by call (``--fiss-pair``)
    def run_fiss_pair(self, dev: str, ev: BatchEvaluator):
        a = self.args
        from warp_sp.planners.fiss import make_fiss
        if not peer_mod.peer_available():
            self.notes.append("fiss pair rows skipped: fiss_planner is not installed")
            return
        for m in a.obstacles:
            sc = self.scene(m)
            ctx = PlanContext(problem=sc.problem, step=sc.t0)
            for n in a.peer_n:
                for variant in ("warm", "cold"):
                    ours = make_fiss(n, ev)
                    pp = peer_mod.make_peer("fiss_plus", n, sc, threads=1)
                    pp.reset_each_call = False
                    cold = variant == "cold"
                    t_ours, t_peer, gen = [], [], []

                    def call_ours():
                        if cold:
                            ours.reset()
                        t = time.perf_counter()
                        r = ours.plan(ctx)
                        t_ours.append(time.perf_counter() - t)
                        gen.append(int(r.n_evaluated))
                        return r

                    def call_peer():
                        if cold:
                            pp.planner.reset()
                        t_peer.append(peer_mod.peer_plan(pp)[0])

                    for i in range(a.warmup + a.repeats):
                        if i % 2 == 0:
                            res = call_ours()
                            call_peer()
                        else:
                            call_peer()
                            res = call_ours()
                    t_ours, t_peer = t_ours[a.warmup:], t_peer[a.warmup:]
                    ratios = np.asarray(t_ours) / np.asarray(t_peer)
                    peer_st = summarize(t_peer)
                    self.add({"kind": "pair", "device": dev, "planner": f"FISS+-{n}", "variant": variant,
                              "mode": "grid", "input": "numpy", "n": n, "problems": 1, "obstacles": m,
                              **summarize(t_ours), "peer": "fiss_plus", "peer_threads": 1,
                              "peer_median_ms": peer_st["median_ms"], "peer_p95_ms": peer_st["p95_ms"],
                              "ratio_median": float(np.median(ratios)),
                              "ours_faster_share": float(np.mean(ratios < 1.0)),
                              "generated": float(np.median(gen[a.warmup:])), "success": bool(res.success)})

    # the C++ peer
    def run_peer(self):
        a = self.args
        if not peer_mod.peer_available():
            self.notes.append("peer rows skipped: fiss_planner is not installed (pip install fiss-planner==1.0.0)")
            return
        for m in a.obstacles:
            sc = self.scene(m)
            for n in a.peer_n:
                for kind in a.peer_kinds:
                    variants = [("warm", False), ("cold", True)] if kind in ("fiss", "fiss_plus") else [("", False)]
                    for variant, reset in variants:
                        for threads in a.peer_threads:
                            try:
                                pp = peer_mod.make_peer(kind, n, sc, threads=threads, reset_each_call=reset)
                            except Exception as e:  # noqa: BLE001
                                self.notes.append(f"peer {kind} N={n}: {type(e).__name__}: {e}")
                                continue
                            stats: list = []

                            def fn():
                                dt, s = peer_mod.peer_plan(pp)
                                stats.append(s)
                                return dt

                            before = pp.planner.reset if reset else None
                            pp.reset_each_call = False  # reset via `before`, outside the timed region
                            times, _ = self._timing(fn, lambda: None, before=before)
                            ss = stats[-len(times):]
                            gen = [s.get("num_generated", 0) for s in ss]
                            st = summarize(times)
                            row = {"kind": "peer", "device": "cpu", "planner": kind, "variant": variant,
                                   "mode": "grid", "input": "-", "n": n, "problems": 1, "obstacles": m,
                                   "threads": threads, **st, "generated": float(np.median(gen)),
                                   "generated_min": int(min(gen)), "generated_max": int(max(gen)),
                                   "validated": float(np.median([s.get("num_validated", 0) for s in ss])),
                                   "iterations": float(np.median([s.get("num_iterations", 0) for s in ss])),
                                   "peer_time_ms_median": float(np.median([s.get("time_ms", float("nan")) for s in ss])),
                                   "success": bool(ss[-1].get("success")), "rejections": ss[-1].get("rejections"),
                                   "peer_config": pp.config}
                            gs = SamplingGrid.for_n(n)
                            steps = int(sum(n_steps(float(T), sc.dt) for T in np.linspace(*sc.t_range, gs.n_t))
                                        * gs.n_d * gs.n_v)
                            if kind in ("fop", "fop_plus"):
                                row["cand_steps"] = steps
                                row["mcand_steps_per_s"] = steps / (st["median_ms"] * 1e-3) / 1e6
                            self.add(row)


# --- targets, table ---------------------------------------------------------------------------

def check_targets(rows: list, devices: dict) -> list:
    out = []
    for name, dtype, sel, limit, peer_ref in TARGETS:
        match = [r for r in rows if (r["device"] == "cpu") == (dtype == "cpu")
                 and all(r.get(k) == v for k, v in sel.items())]
        entry = {"name": name, "device_type": dtype, "select": sel, "limit_ms": limit,
                 "peer_reference_ms": peer_ref}
        if not match:
            entry.update(measured=False, met=None)
        else:
            best = min(match, key=lambda r: r["median_ms"])
            entry.update(measured=True, median_ms=best["median_ms"], p95_ms=best["p95_ms"], input=best["input"],
                         exec=best.get("exec", "eager"),
                         device=best["device"], device_name=devices.get(best["device"], {}).get("name"),
                         met=bool(best["median_ms"] <= limit),
                         all={f"{r['input']}/{r.get('exec', 'eager')}": r["median_ms"] for r in match})
            if dtype == "cuda" and "H100" not in str(entry["device_name"]):
                entry["note"] = "target is stated for an H100"
        if dtype == "cpu" and "obstacles" in sel:
            pr = [r for r in rows if r["kind"] == "peer" and r["planner"] == "fop" and r["n"] == sel["n"]
                  and r["obstacles"] == sel["obstacles"] and r.get("threads") == 1]
            if pr:
                entry["peer_fop_median_ms_now"] = pr[0]["median_ms"]
        out.append(entry)
    return out


HEADER = (f"{'device':<7} {'kind':<5} {'mode/planner':<14} {'input':<5} {'N':>6} {'P':>4} {'obs':>3} "
          f"{'median ms':>10} {'p95 ms':>10} {'Mcs/s':>9} {'gen':>7} {'R':>3}")


def format_row(r: dict) -> str:
    label = r["mode"] if r["kind"] in ("eval", "batch", "cycle", "lean") else r.get("planner", "")
    if r.get("exec") == "graph":
        label += "/graph"
    if r.get("variant"):
        label += f"/{r['variant']}"
    if r["kind"] == "peer" and r.get("threads", 1) != 1:
        label += f"/t{r['threads']}"
    mcs = f"{r['mcand_steps_per_s']:9.1f}" if "mcand_steps_per_s" in r else f"{'-':>9}"
    gen = f"{r['generated']:7.0f}" if "generated" in r else f"{'-':>7}"
    return (f"{r['device']:<7} {r['kind']:<5} {label:<14} {r['input']:<5} {r['n']:>6} {r['problems']:>4} "
            f"{r['obstacles']:>3} {r['median_ms']:10.3f} {r['p95_ms']:10.3f} {mcs} {gen} {r['repeats']:>3}")


#: what each column of the printed table means (also in --help)
LEGEND = """columns: device; kind (eval, batch, plan, cycle, lean, fiss, peer, pair: see the kinds above);
  mode/planner (grid or random samples, or the planner; /graph: a replayed CUDA graph; /warm, /cold: FISS+
  with its history kept or reset; /tN: the peer's threads); input (numpy or torch); N candidates per problem;
  P problems; obs obstacles; median and p95 ms per call; Mcs/s million candidate-steps per second at the
  median; gen candidates generated per call (FISS+, peer); R repeats measured."""


def peer_summary(rows: list) -> list:
    """One line per (grid, cost row) where our planner and the C++ peer ran on the same scene:
    our FOP against the C++ FOP, our FISS+ (warm / cold) against the C++ fiss_plus, and at the end
    how often the C++ planner was the faster, so that no single obstacle count speaks for all."""
    ours = {}
    for r in rows:
        if r["kind"] == "plan" and r.get("device") == "cpu" and r.get("planner", "").startswith("FOP"):
            ours[("fop", "", r["n"], r["obstacles"])] = r["median_ms"]
        if r["kind"] == "fiss" and r.get("device") == "cpu":
            ours[("fiss_plus", r.get("variant", ""), r["n"], r["obstacles"])] = r["median_ms"]
    lines, faster = [], []
    for r in rows:
        if r["kind"] != "peer" or r.get("threads", 1) != 1:
            continue
        key = (r["planner"], r.get("variant", ""), r["n"], r["obstacles"])
        if key not in ours:
            continue
        mine, peer = ours[key], r["median_ms"]
        faster.append(peer < mine)
        name = r["planner"] + (f"/{r['variant']}" if r.get("variant") else "")
        lines.append(f"  {name:<16} N={r['n']:<5} obstacles {r['obstacles']:>2}: ours {mine:.3f} ms, C++ {peer:.3f} ms "
                     f"({'C++' if peer < mine else 'ours'} faster, ratio ours / C++ {mine / peer:.2f})")
    if faster:
        lines.append(f"  the C++ peer was faster in {sum(faster)} of {len(faster)} comparisons (one thread each, the "
                     f"same scenes)")
    return lines


def print_report(result: dict, targets: bool = False) -> None:
    print(HEADER)
    for r in result["rows"]:
        print(format_row(r))
    print(LEGEND)
    print(f"\nload average: start {result['host']['loadavg_start']} end {result['host']['loadavg_end']} "
          f"({result['host']['cpu_count']} cores; CPU threads {result['timing']['cpu_threads']})")
    summary = peer_summary(result["rows"])
    if summary:
        print("ours against the C++ fiss-planner (median per call):")
        for line in summary:
            print(line)
    for n in result["notes"]:
        print("note:", n)
    if not targets:
        return
    print("targets:")
    for t in result["targets"]:
        if not t["measured"]:
            print(f"  {t['name']:<22} <= {t['limit_ms']} ms: not measured")
            continue
        peer = f", peer fop now {t['peer_fop_median_ms_now']:.1f} ms" if "peer_fop_median_ms_now" in t else ""
        ref = f" (peer earlier {t['peer_reference_ms']} ms)" if t["peer_reference_ms"] else ""
        print(f"  {t['name']:<22} <= {t['limit_ms']} ms: {'MET' if t['met'] else 'NOT met'} "
              f"median {t['median_ms']:.4f} ms [{t['input']}/{t['exec']}, {t['device_name']}]{peer}{ref}"
              + (f"  ({t['note']})" if t.get("note") else ""))
    for r in result["rows"]:
        if r["kind"] == "pair":  # the FISS+ target: ours no slower than the C++ one, interleaved
            print(f"  cpu_fiss_{r['n']}_{r['variant']:<12} <= C++ fiss_plus: "
                  f"{'MET' if r['median_ms'] <= r['peer_median_ms'] else 'NOT met'} median {r['median_ms']:.3f} "
                  f"against {r['peer_median_ms']:.3f} ms, per-pair ratio {r['ratio_median']:.2f}, "
                  f"ours faster in {100 * r['ours_faster_share']:.0f} % of pairs")


# --- CLI --------------------------------------------------------------------------------------

def _ints(s: str) -> list:
    return [int(x) for x in s.split(",") if x.strip()]


def _strs(s: str) -> list:
    return [x.strip() for x in s.split(",") if x.strip()]


def parse_args(argv=None):
    p = build_parser()
    return _checked(p, p.parse_args(argv))


def build_parser() -> argparse.ArgumentParser:
    doc = __doc__.strip().split("\n\n")
    p = argparse.ArgumentParser(prog="python -m eval.bench", description=" ".join(doc[0].split()),
                                epilog="\n\n".join(doc[1:]) + "\n\n" + LEGEND,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--devices", type=_strs, default=None, help="comma list: cpu,cuda (default: cpu + cuda if present)")
    p.add_argument("--n", type=_ints, default=None, help=f"candidate counts (default {','.join(map(str, FULL_N))})")
    p.add_argument("--obstacles", type=_ints, default=None, help="obstacle counts (default 0,5,20)")
    p.add_argument("--modes", type=_strs, default=["grid", "random"], help="candidate sets, comma list: grid (a cube grid or the dense expert, with its factorisation, as FOP) and random (seeded uniform samples) (default: grid,random)")
    p.add_argument("--inputs", type=_strs, default=["numpy", "torch"], help="candidate containers, comma list: numpy, torch (a tensor on the device: zero-copy) (default: numpy,torch)")
    p.add_argument("--repeats", type=int, default=50, help="timed calls per case after the warm-up (default 50)")
    p.add_argument("--warmup", type=int, default=3, help="warm-up calls per case (>= 3 enforced)")
    p.add_argument("--max-case-s", type=float, default=30.0,
                   help="time budget per case; slow cases run fewer repeats (>= 5)")
    p.add_argument("--batch-n", type=int, default=None, help="candidates per problem in batch rows (default 19040)")
    p.add_argument("--batch-p", type=_ints, default=None, help="problem counts (default cpu 1,4; cuda 1,16,256)")
    p.add_argument("--batch-repeats", type=int, default=None, help="timed calls per batch case (default: --repeats)")
    p.add_argument("--cpu-batch-random", action="store_true", help="also (P, N, 3) random batch rows on the CPU")
    p.add_argument("--no-batch", action="store_true", help="skip the batch rows (P problems per call)")
    p.add_argument("--plan-n", type=_ints, default=None, help="N of FOP / FISS+ planning-cycle rows (default 125,1000,19040)")
    p.add_argument("--no-plan", action="store_true", help="skip our FOP / FISS+ planning-cycle rows")
    p.add_argument("--no-fiss", action="store_true", help="skip our FISS+ planning-cycle rows")
    p.add_argument("--fiss-timeout-s", type=float, default=900.0, help="limit of the FISS+ child process")
    p.add_argument("--section", choices=["all", "fiss"], default="all", help=argparse.SUPPRESS)
    p.add_argument("--no-peer", action="store_true", help="skip the fiss_planner peer rows")
    p.add_argument("--fiss-pair", action="store_true",
                   help="also our FISS+ and the C++ fiss_plus interleaved call by call (CPU, --peer-n grids)")
    p.add_argument("--peer-n", type=_ints, default=None, help=f"peer grids (default {','.join(map(str, PEER_N))})")
    p.add_argument("--peer-kinds", type=_strs, default=["fop", "fiss_plus"], help="the C++ planners of fiss-planner to time, comma list (default: fop,fiss_plus)")
    p.add_argument("--peer-threads", type=_ints, default=[1], help="the C++ planners' threads, comma list (default: 1, as ours)")
    p.add_argument("--cpu-threads", type=int, default=min(os.cpu_count() or 1, 8),
                   help="threads that split large CPU launches (default min(cpu_count, 8))")
    p.add_argument("--no-graph", action="store_true", help="skip the captured-graph (CUDA) rows")
    p.add_argument("--lean-n", type=_ints, default=None, help=f"N of the lean rows (default {','.join(map(str, LEAN_N))})")
    p.add_argument("--no-cycle", action="store_true", help="skip the evaluator-cycle rows")
    p.add_argument("--seed", type=int, default=7, help="seed of the scene's cars and the random candidates (default 7)")
    p.add_argument("--quick", action="store_true", help="tiny subset (CI): N 8,125; obstacles 0,5; batch P 1,2 of N=125")
    p.add_argument("--out", default=None, help="JSON path (default runs/bench/bench_<device>_<date>.json, git-ignored)")
    p.add_argument("--verbose", "-v", action="store_true", help="print each row as it is measured, and Warp's start-up banner and module loads (silenced otherwise)")
    p.add_argument("--targets", action="store_true", help="also check the project's speed targets and print them (MET / NOT met)")
    return p


def _checked(p: argparse.ArgumentParser, a):
    a.warmup = max(a.warmup, 3)
    if a.quick:
        a.n = a.n or list(QUICK_N)
        a.obstacles = a.obstacles if a.obstacles is not None else list(QUICK_OBS)
        a.batch_n = a.batch_n or 125
        a.batch_p = a.batch_p or [1, 2]
        a.plan_n = a.plan_n or [125]
        a.peer_n = a.peer_n or [125]
        a.devices = a.devices or ["cpu"]
    a.n = a.n or list(FULL_N)
    a.lean_n = a.lean_n or list(LEAN_N)
    if a.cpu_threads < 1:
        p.error("--cpu-threads must be >= 1")
    a.obstacles = a.obstacles if a.obstacles is not None else list(FULL_OBS)
    a.batch_n = a.batch_n or 19040
    a.plan_n = a.plan_n or [125, 1000, 19040]
    a.peer_n = a.peer_n or list(PEER_N)
    for k in ("modes", "inputs"):
        bad = set(getattr(a, k)) - ({"grid", "random"} if k == "modes" else {"numpy", "torch"})
        if bad:
            p.error(f"--{k}: unknown {sorted(bad)}")
    return a


def resolve_devices(req: Optional[list], notes: list) -> list:
    n_cuda = wp.get_cuda_device_count()
    if req is None:
        return ["cpu"] + (["cuda:0"] if n_cuda > 0 else [])
    out = []
    for d in req:
        if d == "cpu":
            out.append("cpu")
        elif d.startswith("cuda"):
            if n_cuda == 0:
                notes.append(f"device {d} requested but no CUDA device is present: skipped")
                continue
            out.append("cuda:0" if d == "cuda" else d)
        else:
            raise SystemExit(f"unknown device {d!r}")
    return out


def make_evaluators(dev: str, a) -> dict:
    """{"eager": evaluator} plus {"graph": a graph=True evaluator} on CUDA (unless --no-graph)."""
    evs = {"eager": BatchEvaluator(EvalConfig(), device=dev, cpu_threads=a.cpu_threads)}
    if wp.get_device(dev).is_cuda and not a.no_graph:
        evs["graph"] = BatchEvaluator(EvalConfig(), device=dev, cpu_threads=a.cpu_threads, graph=True)
    return evs


def run_fiss_isolated(b: Bench, a, dev: str) -> None:
    """Our FISS+ rows in a child process (``--section fiss``): the planner is new and a crash
    there must not take the whole benchmark down."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "fiss.json"
        cmd = [sys.executable, "-m", "eval.bench", "--section", "fiss", "--devices", dev, "--out", str(out),
               "--obstacles", ",".join(map(str, a.obstacles)), "--plan-n", ",".join(map(str, a.plan_n)),
               "--repeats", str(a.repeats), "--warmup", str(a.warmup), "--max-case-s", str(a.max_case_s),
               "--seed", str(a.seed), "--cpu-threads", str(a.cpu_threads)] + (["-v"] if a.verbose else [])
        try:
            r = subprocess.run(cmd, cwd=_REPO, capture_output=True, text=True, timeout=a.fiss_timeout_s)
        except subprocess.TimeoutExpired:
            b.notes.append(f"our FISS+ rows on {dev}: child timed out after {a.fiss_timeout_s} s")
            return
        if r.returncode != 0 or not out.exists():
            tail = (r.stderr or "").strip().splitlines()[-6:]
            b.notes.append(f"our FISS+ rows on {dev}: child process failed rc={r.returncode}: " + " | ".join(tail))
            return
        got = json.loads(out.read_text(encoding="utf-8"))
    for row in got["rows"]:
        b.add(row)
    b.notes.extend(got["notes"])


def main(argv=None) -> dict:
    a = parse_args(argv)
    from warp_sp.app.cli import init_warp_quietly
    init_warp_quietly(a.verbose)
    notes: list = []
    devices = resolve_devices(a.devices, notes)
    b = Bench(a)
    b.notes.extend(notes)
    started = _dt.datetime.now().astimezone()
    load0 = loadavg()
    dev_info = {d: device_info(d) for d in devices}
    if a.section == "fiss":  # child process of run_fiss_isolated: only our FISS+ rows
        for d in devices:
            b.run_fiss(d, BatchEvaluator(EvalConfig(), device=d, cpu_threads=a.cpu_threads))
        Path(a.out).write_text(json.dumps({"rows": b.rows, "notes": b.notes}, default=_json_default), encoding="utf-8")
        return {"rows": b.rows, "notes": b.notes}
    for d in devices:
        evs = make_evaluators(d, a)
        b.run_eval(d, evs)
        b.run_lean(d, evs["eager"])
        if not a.no_cycle:
            b.run_cycle(d, evs)
        if not a.no_plan:
            b.run_fop_plan(d, evs["eager"])
        del evs
        if not a.no_plan and not a.no_fiss:
            run_fiss_isolated(b, a, d)
        if a.fiss_pair and wp.get_device(d).is_cpu:
            b.run_fiss_pair(d, BatchEvaluator(EvalConfig(), device=d, cpu_threads=a.cpu_threads))
        if not a.no_batch:
            evb = make_evaluators(d, a)
            b.run_batch(d, evb)
            del evb
    if not a.no_peer:
        b.run_peer()
    elif not peer_mod.peer_available():
        b.notes.append("fiss_planner not installed")
    result = {
        "schema": SCHEMA,
        "date": started.isoformat(timespec="seconds"),
        "duration_s": (_dt.datetime.now().astimezone() - started).total_seconds(),
        "argv": list(sys.argv[1:] if argv is None else argv),
        "config": {k: v for k, v in vars(a).items()},
        "host": {"hostname": platform.node(), "cpu": cpu_name(), "cpu_count": os.cpu_count(),
                 "loadavg_start": load0, "loadavg_end": loadavg()},
        "devices": dev_info,
        "versions": versions(),
        "git": git_info(),
        "peer": peer_mod.describe(),
        "scene": {"road": "straight_path(400)", "ego": {"s": 10.0, "s_d": 10.0, "d": 0.0}, "v_target": 14.0,
                  "box": {"d": [-1.7, 1.7], "s_d": [0.0, 14.0], "T": [3.0, 5.0]}, "lanes": list(LANES),
                  "prediction_steps": 120, "dt": 0.1, "seed": a.seed},
        "timing": {"warmup": a.warmup, "sync": "wp.synchronize_device after every call", "clock": "time.perf_counter",
                   "max_case_s": a.max_case_s, "cpu_threads": a.cpu_threads,
                   "torch_threads": None if torch is None else torch.get_num_threads()},
        "rows": b.rows,
        "targets": check_targets(b.rows, dev_info) if a.targets else [],
        "notes": b.notes,
    }
    out = Path(a.out) if a.out else RUNS / "bench" / (
        f"bench_{'cuda' if any(d.startswith('cuda') for d in devices) else 'cpu'}_{started.strftime('%Y%m%d_%H%M%S')}.json")
    if out.suffix != ".json":
        out = out / f"bench_{started.strftime('%Y%m%d_%H%M%S')}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1, default=_json_default), encoding="utf-8")
    result["out"] = str(out)
    print_report(result, targets=a.targets)
    print(f"\nwrote {out}")
    return result


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    return str(o)


if __name__ == "__main__":
    main()
