"""Expert dataset for the Sparse Planner CVAE: (BEV stack, normalised expert end state) pairs.

On-disk format (written by the lead's recorder, and by ``make_synthetic_dataset`` below)::

    DIR/manifest.json          free-form metadata, not required; the default renderer uses
                               "bev_config" (dict of BevConfig fields) or else "image_size" (size_px)
    DIR/samples.npz            scenario_index (n,) int32   index into scenario_ids
                               step           (n,) int32   scenario time step t of the cycle
                               label          (n,3) float32 expert (d [m], s_d [m/s], T [s])
                               frenet         (n,6) float32 ego Frenet start state (for ablations)
                               ego_pose       (n,3,3) float32 ego (x, y, heading) at steps t-2, t-1, t
                               split          (n,) uint8   0 = train, 1 = val
                               scenario_ids   (m,) str
    DIR/scenes/<scenario_id>.npz
        either a warp_sp.scenes.bev scene (``BevScene.to_arrays()``; rendered with
        ``BevRenderer(BevScene.from_arrays(arrays), BevConfig()).render(step, ego_pose)``),
        or the synthetic fallback format (when warp_sp.scenes.bev is not available), recognised by the key
        ``synthetic_format`` == "warp_sp.synthetic_scene/1" plus ``seed`` (int64 scalar) and
        ``image_size`` (int64 scalar); it is rendered by ``synthetic_render`` (see there).

    DIR/problems/<scenario_id>.npz   (optional; written by training/record.py, read by the offline
        validation) the planning problem of every cycle except the ego state and step, which are per
        sample: see ``problem_arrays`` / ``planning_problem``.  Not needed for training.

The BEV settings (``warp_sp.scenes.bev.BevConfig.to_dict()``) are ``manifest["bev_config"]``; the sampling
box the labels are normalised to is ``manifest["sampling_box"]`` (or the expert ``grid``'s ranges):
see ``dataset_box``.  Both are copied into every checkpoint's config by training/train.py.

BEVs are rendered on the fly in the DataLoader workers.  Each worker holds its own LRU cache of
renderers keyed by scenario id (the cache is dropped when the dataset is pickled to a worker).
Workers are started with the "spawn" method (``loader_kwargs``): a worker forked from a parent
that has used OpenCV inherits OpenCV's thread pool in an undefined state, and reconfiguring or
using that pool in the child can deadlock (it did: every worker hung in ``cv2.setNumThreads``).
A spawned worker is a fresh interpreter, so ``worker_init`` can set its thread counts safely.
"""
from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
from collections import OrderedDict
from typing import Any, Callable, NamedTuple

import numpy as np
import torch
from torch.utils.data import Dataset

from warp_sp.core.params import SAMPLING_BOX

__all__ = ["BevRequest", "ExpertDataset", "PROBLEM_FORMAT", "SYNTHETIC_SCENE_FORMAT", "dataset_box", "load_samples",
           "loader_kwargs", "make_synthetic_dataset", "frame_problems", "planning_problem", "problem_arrays", "scene_speed", "synthetic_render",
           "synthetic_render_fn", "worker_init"]

SYNTHETIC_SCENE_FORMAT = "warp_sp.synthetic_scene/1"
PROBLEM_FORMAT = "warp_sp.planning_problem/2"  # /2: with the corridor and v0
PROBLEM_FORMATS = ("warp_sp.planning_problem/1", PROBLEM_FORMAT)
SPLITS = {"train": 0, "val": 1}
_BOX_LO = np.array([SAMPLING_BOX.d_range[0], SAMPLING_BOX.v_range[0], SAMPLING_BOX.t_range[0]], np.float64)
_BOX_HI = np.array([SAMPLING_BOX.d_range[1], SAMPLING_BOX.v_range[1], SAMPLING_BOX.t_range[1]], np.float64)


class BevRequest(NamedTuple):
    """Everything a render function may use for one sample."""

    index: int  # row in samples.npz
    scenario_id: str
    scene_path: str
    step: int
    ego_pose: np.ndarray  # (3, 3) x, y, heading at t-2, t-1, t
    label: np.ndarray  # (3,) SI units
    frenet: np.ndarray  # (6,)


RenderFn = Callable[[BevRequest], np.ndarray]


def load_samples(root: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read DIR/samples.npz into memory, checking array names and shapes."""
    path = os.path.join(os.fspath(root), "samples.npz")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no samples.npz (is {root} a dataset folder?)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrs = {k: z[k] for k in z.files}
    except ValueError:  # scenario_ids saved as an object array
        with np.load(path, allow_pickle=True) as z:
            arrs = {k: z[k] for k in z.files}
    need = {"scenario_index": (1,), "step": (1,), "label": (2, 3), "frenet": (2, 6), "ego_pose": (3, 3, 3),
            "split": (1,), "scenario_ids": (1,)}
    for k, shp in need.items():
        if k not in arrs:
            raise ValueError(f"{path}: missing array {k!r} (has {sorted(arrs)})")
        a = arrs[k]
        if a.ndim != shp[0] or tuple(a.shape[1:]) != tuple(shp[1:]):
            raise ValueError(f"{path}: array {k!r} has shape {a.shape}, expected (n, {', '.join(map(str, shp[1:]))})"
                             .replace(", )", ")"))
    n = len(arrs["label"])
    for k in ("scenario_index", "step", "frenet", "ego_pose", "split"):
        if len(arrs[k]) != n:
            raise ValueError(f"{path}: {k!r} has {len(arrs[k])} rows, label has {n}")
    arrs["scenario_ids"] = np.asarray([str(s) for s in arrs["scenario_ids"]])
    if n and (arrs["scenario_index"].min() < 0 or arrs["scenario_index"].max() >= len(arrs["scenario_ids"])):
        raise ValueError(f"{path}: scenario_index out of range of scenario_ids")
    return arrs


# ----------------------------------------------------------------------------------------------
# Synthetic renderer (tests / CI / fallback scene format)
# ----------------------------------------------------------------------------------------------
_PALETTE = np.array([0, 51, 102, 153, 204, 255], np.uint8)  # 0, .2, .4, .6, .8, 1.0


def synthetic_render(seed: int, step: int, label: np.ndarray, image_size: int = 256,
                     box_lo: np.ndarray = _BOX_LO, box_hi: np.ndarray = _BOX_HI) -> np.ndarray:
    """A deterministic fake BEV (3, S, S) uint8 from which the label can be read (so a model can fit it).

    Background: a random "lanelet" layout from (seed, step) in the BEV palette.  Foreground: an
    "obstacle" square (value 255) whose column encodes d, whose row encodes s_d and whose size
    encodes T; it moves by a few px across the 3 channels (t-2, t-1, t)."""
    s = int(image_size)
    u = np.clip((np.asarray(label, np.float64) - box_lo) / (box_hi - box_lo), 0.0, 1.0)
    rng = np.random.default_rng([int(seed) & 0x7FFFFFFF, int(step) & 0x7FFFFFFF])
    img = np.zeros((3, s, s), np.uint8)
    cell = max(2, s // 16)
    coarse = rng.integers(0, 3, size=(s // cell + 1, s // cell + 1))
    base = _PALETTE[np.kron(coarse, np.ones((cell, cell), np.int64))[:s, :s]]
    img[:] = base
    half = max(1, int(round(s * (0.03 + 0.06 * u[2]))))
    col = int(round(half + u[0] * (s - 1 - 2 * half)))
    row = int(round(half + u[1] * (s - 1 - 2 * half)))
    for c in range(3):
        r = int(np.clip(row + (c - 2) * max(1, s // 64), half, s - 1 - half))
        img[c, r - half:r + half + 1, col - half:col + half + 1] = 255
    img[:, s // 2 - 1:s // 2 + 2, s // 2 - 1:s // 2 + 2] = 204  # ego at the centre
    return img


class _SyntheticRenderFn:
    """Picklable (spawned workers) render_fn of ``synthetic_render_fn``."""

    def __init__(self, image_size: int, seed: int) -> None:
        self.image_size, self.seed = int(image_size), int(seed)

    def __call__(self, req: BevRequest) -> np.ndarray:
        key = (self.seed * 1_000_003 + sum(ord(ch) * 31 ** i for i, ch in enumerate(req.scenario_id))) & 0x7FFFFFFF
        return synthetic_render(key, req.step, req.label, self.image_size)


def synthetic_render_fn(image_size: int = 256, seed: int = 0) -> RenderFn:
    """A render_fn for ExpertDataset that ignores the scene files (tests): synthetic_render keyed by
    (seed, scenario index of the row's scenario id, step)."""
    return _SyntheticRenderFn(image_size, seed)


# ----------------------------------------------------------------------------------------------
# DataLoader workers
# ----------------------------------------------------------------------------------------------
def worker_init(worker_id: int) -> None:
    """DataLoader ``worker_init_fn``: one torch thread and one OpenCV thread per worker (the
    workers already run in parallel).  Only for freshly started (spawned) workers, where no
    OpenCV pool exists yet; never call it in a forked child."""
    torch.set_num_threads(1)
    try:
        import cv2
    except ImportError:
        return
    cv2.setNumThreads(1)


def loader_kwargs(workers: int, prefetch_factor: int = 4) -> dict:
    """DataLoader keyword arguments for ``workers`` BEV-rendering worker processes: spawned
    (never forked: see the module docstring), single-threaded, persistent across epochs."""
    if not (isinstance(workers, int) and workers >= 0):
        raise ValueError(f"workers must be an int >= 0, got {workers!r}")
    if workers == 0:
        return {"num_workers": 0}
    return {"num_workers": workers, "multiprocessing_context": mp.get_context("spawn"), "worker_init_fn": worker_init,
            "persistent_workers": True, "prefetch_factor": int(prefetch_factor)}


# ----------------------------------------------------------------------------------------------
# Default renderer: one per scene file, cached per worker
# ----------------------------------------------------------------------------------------------
class _SceneRenderer:
    def __init__(self, scene_path: str, bev_config: dict | None = None) -> None:
        if not os.path.isfile(scene_path):
            raise FileNotFoundError(f"{scene_path}: scene file missing")
        with np.load(scene_path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        self.synthetic = "synthetic_format" in arrays
        if self.synthetic:
            fmt = str(arrays["synthetic_format"])
            if fmt != SYNTHETIC_SCENE_FORMAT:
                raise ValueError(f"{scene_path}: unknown synthetic scene format {fmt!r}")
            self.seed = int(arrays["seed"])
            self.image_size = int(arrays["image_size"])
        else:
            try:
                from warp_sp.scenes.bev import BevConfig, BevRenderer, BevScene
            except ImportError as e:
                raise ImportError(f"{scene_path} is a BEV scene but warp_sp.scenes.bev cannot be imported ({e})") from e
            self.renderer = BevRenderer(BevScene.from_arrays(arrays), BevConfig.from_dict(bev_config or {}))

    def __call__(self, req: BevRequest) -> np.ndarray:
        if self.synthetic:
            return synthetic_render(self.seed, req.step, req.label, self.image_size)
        return self.renderer.render(int(req.step), np.asarray(req.ego_pose, np.float64))


# ----------------------------------------------------------------------------------------------
# Manifest: sampling box and BEV settings
# ----------------------------------------------------------------------------------------------
def dataset_box(manifest: dict) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (3,) of the sampling box [d m, s_d m/s, T s] the labels live in: the manifest's
    "sampling_box" {d_range, v_range, t_range}, else its expert "grid" ranges (training/record.py),
    else "box_lo"/"box_hi", else the project default ``warp_sp.core.params.SAMPLING_BOX``."""
    for key in ("sampling_box", "grid"):
        b = manifest.get(key)
        if isinstance(b, dict) and all(k in b for k in ("d_range", "v_range", "t_range")):
            lo = np.array([b["d_range"][0], b["v_range"][0], b["t_range"][0]], np.float64)
            hi = np.array([b["d_range"][1], b["v_range"][1], b["t_range"][1]], np.float64)
            break
    else:
        if "box_lo" in manifest and "box_hi" in manifest:
            lo, hi = np.asarray(manifest["box_lo"], np.float64), np.asarray(manifest["box_hi"], np.float64)
        else:
            lo, hi = _BOX_LO.copy(), _BOX_HI.copy()
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo) & np.isfinite(hi)) or not np.all(lo < hi):
        raise ValueError(f"manifest sampling box is invalid: lo {lo.tolist()}, hi {hi.tolist()}")
    return lo, hi


def dataset_bev_config(manifest: dict) -> dict:
    """The BEV settings of a dataset as BevConfig fields: manifest "bev_config" (``BevConfig.to_dict()``),
    else {"size_px": manifest "image_size"} (older synthetic sets), else {} (the defaults)."""
    bc = manifest.get("bev_config")
    if isinstance(bc, dict):
        return dict(bc)
    if "image_size" in manifest:
        return {"size_px": int(manifest["image_size"])}
    return {}


# ----------------------------------------------------------------------------------------------
# Planning problems (offline validation)
# ----------------------------------------------------------------------------------------------
def problem_arrays(path, v_target: float, origin, scenario_id: str = "", t_start: int = 0,
                   n_steps: int = 0, v0: float = float("nan")) -> dict:
    """Arrays for DIR/problems/<id>.npz: what the planning problem of a recorded cycle needs besides
    the obstacles (read from the scene's BevScene, the same prediction) and the ego state / step
    (per sample).  ``path`` is the scene's ``ReferencePath`` (uniform arc length); it is stored as
    float32 relative to ``origin`` (the BevScene origin), which is finer than the float32 world
    table the evaluator uploads, with its drivable corridor (d_left, d_right; +-inf: none).  v0
    [m/s]: the scene's initial speed, which sets its sampling box (``PlannerOptions.box_for``)."""
    o = np.asarray(origin, np.float64).reshape(2)
    s = np.asarray(path.s, np.float64)
    if len(s) > 1 and not np.allclose(np.diff(s), path.ds, rtol=0, atol=1e-6):
        raise ValueError("problem_arrays: the reference path's arc length is not uniform")
    table = np.stack([path.x - o[0], path.y - o[1], path.theta, path.kappa, path.dkappa], 1).astype(np.float32)
    corridor = np.stack([np.asarray(path.d_left, np.float64), np.asarray(path.d_right, np.float64)], 1)
    return {"format": np.array(PROBLEM_FORMAT), "origin": o, "path": table, "path_s0": np.float64(s[0]),
            "path_ds": np.float64(path.ds), "v_target": np.float64(v_target), "scenario_id": np.array(str(scenario_id)),
            "t_start": np.int64(t_start), "n_steps": np.int64(n_steps), "corridor": corridor.astype(np.float32),
            "v0": np.float64(v0)}


def planning_problem(problem_npz: str, scene_npz: str):
    """(ReferencePath, ObstaclePrediction, v_target) of a recorded scene, rebuilt from
    DIR/problems/<id>.npz and DIR/scenes/<id>.npz; ``PlanningProblem(path, obstacles,
    EgoState.from_array(frenet), v_target, t0=step, s_max=...)`` is then the problem of a sample.
    Files of format /1 carry no corridor (the path is then unbounded sideways)."""
    return _planning_problem(problem_npz, scene_npz)[:3]


def scene_speed(problem_npz: str) -> float:
    """[m/s] the scene's initial speed recorded in DIR/problems/<id>.npz (NaN in format /1)."""
    return _planning_problem(problem_npz, None)[3]


def _planning_problem(problem_npz: str, scene_npz):
    from warp_sp.core.containers import ObstaclePrediction, ReferencePath

    for f in (problem_npz, scene_npz):
        if f is not None and not os.path.isfile(f):
            raise FileNotFoundError(f"{f}: missing (record the dataset with training/record.py)")
    with np.load(problem_npz, allow_pickle=False) as z:
        fmt = str(z["format"]) if "format" in z.files else "?"
        if fmt not in PROBLEM_FORMATS:
            raise ValueError(f"{problem_npz}: format {fmt!r}, expected one of {PROBLEM_FORMATS}")
        o = np.asarray(z["origin"], np.float64)
        t = np.asarray(z["path"], np.float64)
        s0, ds, vt = float(z["path_s0"]), float(z["path_ds"]), float(z["v_target"])
        corridor = np.asarray(z["corridor"], np.float64) if "corridor" in z.files else None
        v0 = float(z["v0"]) if "v0" in z.files else float("nan")
    if scene_npz is None:
        return None, None, vt, v0
    path = ReferencePath(s0 + ds * np.arange(len(t)), t[:, 0] + o[0], t[:, 1] + o[1], t[:, 2], t[:, 3], t[:, 4], ds,
                         None if corridor is None else corridor[:, 0], None if corridor is None else corridor[:, 1])
    with np.load(scene_npz, allow_pickle=False) as z:
        boxes = np.asarray(z["obstacle_boxes"], np.float64)
        valid = np.asarray(z["obstacle_valid"], bool)
        so = np.asarray(z["origin"], np.float64) if "origin" in z.files else np.zeros(2)
    if len(boxes):  # an obstacle never present in the recorded steps has no size: left out
        keep = valid.any(0)
        boxes, valid = boxes[:, keep], valid[:, keep]
    center = boxes[..., :2] + so
    length = np.where(valid, boxes[..., 3], 0.0).max(0) if len(boxes) else np.zeros(boxes.shape[1])
    width = np.where(valid, boxes[..., 4], 0.0).max(0) if len(boxes) else np.zeros(boxes.shape[1])
    obs = ObstaclePrediction(np.where(valid[..., None], center, 0.0), np.where(valid, boxes[..., 2], 0.0), valid,
                             length, width)
    return path, obs, vt, v0


def frame_problems(ds: "ExpertDataset", rows) -> tuple:
    """The planning problems of samples ``rows`` of a dataset (indices into ``ds``): each with its
    scene's path, corridor and obstacles, the sample's ego state and step, its cycle's target speed
    (the scene's where not recorded) and map-end bound.  Returns (problems, v0 (F,) the scenes'
    initial speeds, NaN where not recorded)."""
    from warp_sp.core.containers import EgoState, PlanningProblem

    parts: dict = {}
    problems, v0 = [], []
    for i in np.asarray(rows, np.int64):
        sid = str(ds.scenario_ids[ds.scenario_index[i]])
        if sid not in parts:
            pnpz = os.path.join(ds.root, "problems", sid + ".npz")
            parts[sid] = _planning_problem(pnpz, os.path.join(ds.root, "scenes", sid + ".npz"))
        path, obs, vt, speed = parts[sid]
        if np.isfinite(ds.v_target[i]):
            vt = float(ds.v_target[i])
        s_max = float(ds.s_max[i]) if np.isfinite(ds.s_max[i]) and ds.s_max[i] < 1e29 else math.inf
        problems.append(PlanningProblem(path, obs, EgoState.from_array(ds.frenet[i]), vt, int(ds.step[i]), s_max))
        v0.append(speed)
    return problems, np.array(v0, np.float64)


# ----------------------------------------------------------------------------------------------
# Dataset
# ----------------------------------------------------------------------------------------------
class ExpertDataset(Dataset):
    """Samples of one split of a dataset folder -> (bev uint8 (3, S, S), x_norm float32 (3,)).

    split: "train", "val", or "all"/None.  render_fn: optional BevRequest -> (3, S, S) uint8 (e.g.
    ``synthetic_render_fn``); by default the scene file is rendered (warp_sp.scenes.bev or synthetic format)
    with an LRU cache of ``max_cached_scenes`` renderers per worker.  box_lo/box_hi: normalisation box
    (pass the model config's).  Labels are not clipped."""

    def __init__(self, root: str | os.PathLike, split: str | None = "train", render_fn: RenderFn | None = None,
                 box_lo=None, box_hi=None, max_cached_scenes: int = 32, with_ego: bool = False,
                 with_v_target: bool = False, label_set: bool = False, label_temp: float = 0.02) -> None:
        self.root = os.fspath(root)
        self.with_ego = bool(with_ego)
        self.with_v_target = bool(with_v_target)  # the ego features get v_target as a 5th (CVAEConfig.ego_v_target)
        arrs = load_samples(self.root)
        mpath = os.path.join(self.root, "manifest.json")
        self.manifest: dict[str, Any] = {}
        if os.path.isfile(mpath):
            with open(mpath) as f:
                self.manifest = json.load(f)
        if split in (None, "all"):
            idx = np.arange(len(arrs["label"]))
        elif split in SPLITS:
            idx = np.flatnonzero(arrs["split"] == SPLITS[split])
        else:
            raise ValueError(f"split must be 'train', 'val' or 'all', got {split!r}")
        self.split = split
        self.rows = idx.astype(np.int64)
        self.scenario_ids = arrs["scenario_ids"]
        self.scenario_index = arrs["scenario_index"][idx].astype(np.int64)
        self.step = arrs["step"][idx].astype(np.int64)
        self.labels = arrs["label"][idx].astype(np.float32)
        self.frenet = arrs["frenet"][idx].astype(np.float32)
        self.ego_pose = arrs["ego_pose"][idx].astype(np.float32)
        # [m/s] the cycle's target speed (NaN, or absent in older datasets: the scenario's)
        vt = arrs.get("v_target")
        self.v_target = (np.full(len(idx), np.nan, np.float32) if vt is None or len(vt) != len(arrs["label"])
                         else vt[idx].astype(np.float32))
        sm = arrs.get("s_max")  # [m] the cycle's map-end bound (inf: none; absent in older datasets)
        self.s_max = (np.full(len(idx), np.inf, np.float32) if sm is None or len(sm) != len(arrs["label"])
                      else sm[idx].astype(np.float32))
        nf = arrs.get("n_feasible")  # the dense grid's feasible end states of the cycle (-1: not recorded)
        self.n_feasible = (np.full(len(idx), -1, np.int64) if nf is None or len(nf) != len(arrs["label"])
                           else nf[idx].astype(np.int64))
        mlo, mhi = dataset_box(self.manifest)
        lo = mlo if box_lo is None else np.asarray(box_lo, np.float64)
        hi = mhi if box_hi is None else np.asarray(box_hi, np.float64)
        self.box_lo, self.box_hi = lo, hi
        self.x_norm = (2.0 * (self.labels - lo) / (hi - lo) - 1.0).astype(np.float32)
        # the expert's near-optimal set per sample (recorder --labels K): (n, K, 3) normalised and
        # (n, K) weights exp(-(c_k - c_0) / (label_temp * |c_0|)), 0 past a sample's labels; without
        # recorded sets, K = 1: the label itself
        self.label_set = bool(label_set)
        if not (math.isfinite(label_temp) or label_temp == math.inf) or label_temp <= 0:
            raise ValueError(f"label_temp must be a number > 0 (inf: uniform), got {label_temp!r}")
        self.label_temp = float(label_temp)
        self.set_norm, self.set_weight = None, None
        if self.label_set:
            te, tc = arrs.get("top_ends"), arrs.get("top_costs")
            if te is None or tc is None or len(te) != len(arrs["label"]):
                ends, costs = self.labels[:, None, :], np.zeros((len(idx), 1), np.float32)
            else:
                ends, costs = te[idx].astype(np.float32), tc[idx].astype(np.float64)
            ok = np.isfinite(costs) & np.isfinite(ends).all(-1)
            ok[:, 0] |= ~ok.any(1)  # a sample always has its own label
            ends = np.where(ok[..., None], ends, self.labels[:, None, :])
            c0 = np.where(np.isfinite(costs[:, :1]), costs[:, :1], 0.0)
            rel = np.where(ok, (np.where(ok, costs, 0.0) - c0) / np.maximum(np.abs(c0), 1e-9), np.inf)
            rel[:, 0] = 0.0
            w = np.exp(-rel / self.label_temp) if math.isfinite(self.label_temp) else ok.astype(np.float64)
            self.set_norm = (2.0 * (ends - lo) / (hi - lo) - 1.0).astype(np.float32)
            self.set_weight = np.where(ok, w, 0.0).astype(np.float32)
        if self.with_v_target and not (self.with_ego and np.isfinite(self.v_target).all()):
            raise ValueError(f"{self.root}: ego features with v_target need with_ego and a finite v_target per sample "
                             f"(samples.npz of a recorder from 2026-12-15 on)")
        self.render_fn = render_fn
        self.bev_config: dict = dataset_bev_config(self.manifest)
        self.max_cached_scenes = int(max_cached_scenes)
        self._cache: OrderedDict[str, _SceneRenderer] = OrderedDict()
        self._cache_pid = os.getpid()

    def __len__(self) -> int:
        return len(self.rows)

    def __getstate__(self) -> dict:
        st = self.__dict__.copy()
        st["_cache"] = OrderedDict()  # every worker builds its own renderers
        st["_cache_pid"] = -1
        return st

    def request(self, i: int) -> BevRequest:
        sid = str(self.scenario_ids[self.scenario_index[i]])
        return BevRequest(int(self.rows[i]), sid, os.path.join(self.root, "scenes", sid + ".npz"), int(self.step[i]),
                          self.ego_pose[i], self.labels[i], self.frenet[i])

    def _renderer(self, req: BevRequest) -> _SceneRenderer:
        if self._cache_pid != os.getpid():  # a (forked) worker: build its own renderers
            self._cache.clear()
            self._cache_pid = os.getpid()
        r = self._cache.get(req.scenario_id)
        if r is None:
            r = _SceneRenderer(req.scene_path, self.bev_config)
            self._cache[req.scenario_id] = r
            while len(self._cache) > self.max_cached_scenes:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(req.scenario_id)
        return r

    def render(self, i: int) -> np.ndarray:
        req = self.request(i)
        img = self.render_fn(req) if self.render_fn is not None else self._renderer(req)(req)
        img = np.asarray(img)
        if img.dtype != np.uint8 or img.ndim != 3:
            raise ValueError(f"render of sample {req.index} ({req.scenario_id}, step {req.step}) gave "
                             f"{img.dtype} {img.shape}, expected uint8 (C, S, S)")
        return img

    def __getitem__(self, i: int):
        """(bev uint8 (C,S,S), x_norm (3,)), then with ``label_set`` the sample's label set (K, 3)
        normalised and its weights (K,), then the ego features (4,) when ``with_ego`` ((5,) with
        ``with_v_target``)."""
        bev = torch.from_numpy(np.ascontiguousarray(self.render(i)))
        out = [bev, torch.from_numpy(self.x_norm[i].copy())]
        if self.label_set:
            out += [torch.from_numpy(self.set_norm[i].copy()), torch.from_numpy(self.set_weight[i].copy())]
        if self.with_ego:
            from warp_sp.planners.cvae import ego_features
            out.append(ego_features(self.frenet[i], self.v_target[i] if self.with_v_target else None)[0])
        return tuple(out)

    @property
    def image_shape(self) -> tuple[int, int, int]:
        """(C, S, S) of the rendered BEVs (renders the first sample)."""
        if len(self) == 0:
            raise ValueError(f"{self.root}: split {self.split!r} is empty")
        return tuple(self.render(0).shape)  # type: ignore[return-value]


# ----------------------------------------------------------------------------------------------
# Synthetic dataset writer
# ----------------------------------------------------------------------------------------------
def _try_bev_scene(rng: np.random.Generator, n_steps: int):
    """A real warp_sp.scenes.bev.BevScene: a straight 3-lane road along +x (3.5 m lanes, route = middle
    lane, reference path = its centre line) and 2..5 boxes driving along it; None if warp_sp.scenes.bev
    cannot be imported."""
    try:
        from warp_sp.scenes.bev import BevScene
    except ImportError:
        return None
    x0, x1, w = _SYN_X0, _SYN_X0 + _SYN_LEN, 3.5
    lanes = [np.array([[x0, y - w / 2], [x1, y - w / 2], [x1, y + w / 2], [x0, y + w / 2]], np.float32)
             for y in (-w, 0.0, w)]
    ref = np.array([[x0, 0.0], [x1, 0.0]], np.float32)
    m = int(rng.integers(2, 6))
    t = 0.1 * np.arange(n_steps)[:, None]
    start = rng.uniform(-20.0, 80.0, m)
    lane_y = rng.choice([-w, 0.0, w], m)
    speed = rng.uniform(0.0, 14.0, m)
    boxes = np.zeros((n_steps, m, 5), np.float32)
    boxes[..., 0] = start + speed * t
    boxes[..., 1] = lane_y
    boxes[..., 3] = 4.5
    boxes[..., 4] = 1.8
    valid = np.ones((n_steps, m), bool)
    return BevScene(lanes, [lanes[1]], ref, boxes, valid)


_SYN_X0, _SYN_LEN = -60.0, 320.0  # the synthetic road: x in [-60, 260] along +x, reference path y = 0


def make_synthetic_dataset(root: str | os.PathLike, n_scenes: int = 4, n_samples: int = 64, seed: int = 0,
                           image_size: int = 256, val_fraction: float = 0.25, use_bev: bool | None = None) -> str:
    """Write a small dataset folder in the on-disk format above (smoke tests / CI).

    Labels lie on the dense expert grid (0.1 m, 0.5 m/s, 0.1 s); ego poses drive forward at the
    labelled speed; scenes are split by scenario (last ceil(val_fraction * n_scenes) scenes = val).
    use_bev: True = real warp_sp.scenes.bev scenes (a straight 3-lane road with a few moving boxes; error if
    warp_sp.scenes.bev is unavailable), None (default) = those if warp_sp.scenes.bev imports, else the synthetic
    scene format; False = always the synthetic format (label-dependent images, so a model can fit
    them).  image_size is recorded in manifest.json (``bev_config``) and used for both kinds.  Real
    BEV scenes also get DIR/problems/<id>.npz (the straight reference path, v_target 10 m/s), so the
    offline validation runs on them; ego Frenet states are along that path (x = -60 m + s).
    Returns the folder path."""
    root = os.fspath(root)
    if n_scenes < 1 or n_samples < 1:
        raise ValueError("n_scenes and n_samples must be >= 1")
    rng = np.random.default_rng(seed)
    os.makedirs(os.path.join(root, "scenes"), exist_ok=True)
    ids = np.asarray([f"SYN_{seed}_{i:04d}" for i in range(n_scenes)])
    n_val_scenes = min(n_scenes - 1, int(np.ceil(val_fraction * n_scenes))) if n_scenes > 1 else 0
    kinds = []
    for i, sid in enumerate(ids):
        scene = _try_bev_scene(rng, n_samples + 3) if use_bev in (True, None) else None
        if scene is None and use_bev is True:
            raise RuntimeError("make_synthetic_dataset(use_bev=True): warp_sp.scenes.bev cannot be imported")
        path = os.path.join(root, "scenes", sid + ".npz")
        if scene is not None:
            np.savez_compressed(path, **scene.to_arrays())
            from warp_sp.core.refpath import straight_path
            os.makedirs(os.path.join(root, "problems"), exist_ok=True)
            np.savez_compressed(os.path.join(root, "problems", sid + ".npz"),
                                **problem_arrays(straight_path(_SYN_LEN, origin=(_SYN_X0, 0.0)), 10.0, scene.origin,
                                                 sid, 0, n_samples + 3))
            kinds.append("bev")
        else:
            np.savez(path, synthetic_format=np.array(SYNTHETIC_SCENE_FORMAT), seed=np.int64(rng.integers(0, 2**31 - 1)),
                     image_size=np.int64(image_size))
            kinds.append("synthetic")
    scen = np.sort(rng.integers(0, n_scenes, n_samples)).astype(np.int32)
    scen[: min(n_scenes, n_samples)] = np.arange(min(n_scenes, n_samples))  # every scene used
    scen = np.sort(scen)
    step = np.zeros(n_samples, np.int32)
    for s in range(n_scenes):
        m = scen == s
        step[m] = np.arange(m.sum())
    d = -1.7 + 0.1 * rng.integers(0, 34, n_samples)
    v = 0.5 * rng.integers(0, 28, n_samples)
    t = 3.0 + 0.1 * rng.integers(0, 20, n_samples)
    label = np.stack([d, v, t], 1).astype(np.float32)
    frenet = np.zeros((n_samples, 6), np.float32)
    frenet[:, 0] = 1.0 + step * 1.0  # s
    frenet[:, 1] = label[:, 1]  # s_d
    frenet[:, 3] = rng.uniform(-1, 1, n_samples)  # d
    ego = np.zeros((n_samples, 3, 3), np.float32)
    for k in range(3):
        ego[:, k, 0] = _SYN_X0 + frenet[:, 0] - (2 - k) * 0.1 * label[:, 1]
        ego[:, k, 1] = frenet[:, 3]
    split = (scen >= n_scenes - n_val_scenes).astype(np.uint8)
    v_target = np.full(n_samples, 10.0, np.float32)  # the problems' target speed (problems/ below)
    np.savez(os.path.join(root, "samples.npz"), scenario_index=scen, step=step, label=label, frenet=frenet,
             ego_pose=ego, split=split, scenario_ids=ids, v_target=v_target)
    manifest = {"format": "warp_sp.expert_dataset", "version": 1, "synthetic": True, "seed": seed,
                "n_samples": int(n_samples), "n_scenes": int(n_scenes), "scene_kind": sorted(set(kinds)),
                "image_size": int(image_size), "n_train": int((split == 0).sum()), "n_val": int((split == 1).sum()),
                "box_lo": _BOX_LO.tolist(), "box_hi": _BOX_HI.tolist(),
                "sampling_box": {k: [float(_BOX_LO[i]), float(_BOX_HI[i])]
                                 for i, k in enumerate(("d_range", "v_range", "t_range"))}}
    try:
        from warp_sp.scenes.bev import BevConfig
        manifest["bev_config"] = BevConfig(size_px=int(image_size)).to_dict()
    except ImportError:
        manifest["bev_config"] = {"size_px": int(image_size)}
    with open(os.path.join(root, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=2)
    return root
