"""The Sparse Planner: CVAE-proposed end states on the shared evaluator, FOP-125 fallback.

Per cycle (``SamplingPlanner.plan`` with a ``CVAESampler``):
  1. render the 3-frame BEV stack of the current step (``warp_sp.bev``);
  2. encode it once and decode N latents drawn from the prior p(z | BEV) in one batch;
  3. clip the samples to the sampling box (done by ``CVAE.sample``);
  4. hand the torch tensor, on the evaluator's device, zero-copy to the evaluator;
  5. take the cheapest feasible sample;
  6. if none is feasible, fall back to FOP on the 5 x 5 x 5 grid (counted as a fallback).
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from .bev import BevConfig, BevRenderer, BevScene, ego_pose_stack
from .cvae import CVAE, load_checkpoint
from .evaluator import BatchEvaluator
from .params import SamplingGrid
from .planners import GridSampler, SamplingPlanner
from .planning import PlanContext

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "assets" / "sp_default.pt"


def bev_scene_of(scene) -> BevScene:
    """The BEV scene data of a ``warp_sp.scenario.Scene`` (cached on the scene object)."""
    cached = getattr(scene, "_bev_scene", None)
    if cached is None:
        cached = BevScene.from_commonroad(scene.scenario, scene.route_lanelet_ids, scene.path.xy,
                                          n_steps=scene.obstacles.n_steps, prediction=scene.obstacles)
        try:
            scene._bev_scene = cached
        except AttributeError:  # pragma: no cover
            pass
    return cached


class CVAESampler:
    """Samples N end states from the CVAE prior conditioned on the current BEV stack.

    ctx.scene must be a ``Scene`` (or anything with a cached ``_bev_scene`` / a ``BevScene``),
    ctx.ego_poses the executed (k, 3) pose history."""

    def __init__(self, model: CVAE, n: int, bev_config: BevConfig = BevConfig(), include_mean: bool = False,
                 seed: int = 0):
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"CVAESampler: n must be an int >= 1, got {n!r}")
        self.model = model.eval()
        self.n = n
        self.bev_config = bev_config
        self.include_mean = include_mean
        self.name = f"cvae{n}"
        self.seed = seed
        self._renderer: Optional[BevRenderer] = None
        self._renderer_key = None
        self._bev = np.zeros(bev_config.shape, np.uint8)
        dev = model.device
        self._bev_t = torch.zeros((1,) + bev_config.shape, dtype=torch.uint8, device=dev)
        self._gen = torch.Generator(device=dev)
        self._gen.manual_seed(seed)
        self.last_timings: dict = {}

    def reset(self) -> None:
        self._gen.manual_seed(self.seed)

    def _renderer_for(self, scene) -> BevRenderer:
        key = id(scene)
        if self._renderer is None or self._renderer_key != key:
            bs = scene if isinstance(scene, BevScene) else bev_scene_of(scene)
            self._renderer = BevRenderer(bs, self.bev_config)
            self._renderer_key = key
        return self._renderer

    def render(self, ctx: PlanContext) -> np.ndarray:
        if ctx.ego_poses is None:
            raise ValueError("CVAESampler needs ctx.ego_poses (the executed pose history)")
        poses = ego_pose_stack(ctx.ego_poses, n_frames=self.bev_config.n_frames)
        return self._renderer_for(ctx.scene).render(ctx.step, poses, out=self._bev)

    @torch.inference_mode()
    def propose(self, ctx: PlanContext):
        t = time.perf_counter()
        bev = self.render(ctx)
        t1 = time.perf_counter()
        self._bev_t.copy_(torch.from_numpy(bev).unsqueeze(0))
        ego = None
        if self.model.config.ego_state:
            from .cvae import ego_features
            ego = ego_features(ctx.problem.ego.as_array()).to(self._bev_t.device)
        x = self.model.sample(self._bev_t, self.n, include_mean=self.include_mean, generator=self._gen, ego=ego)
        if x.device.type == "cuda":
            torch.cuda.synchronize(x.device)
        t2 = time.perf_counter()
        self.last_timings = {"bev": t1 - t, "cvae": t2 - t1}
        return x.contiguous()


def make_sparse_planner(n: int, evaluator: BatchEvaluator, checkpoint=None, fallback_n: int = 125,
                        include_mean: bool = False, model: Optional[CVAE] = None,
                        fallback_box: Optional[SamplingGrid] = None) -> SamplingPlanner:
    """SP with N samples per cycle and the FOP fallback on the fallback_n grid (5 x 5 x 5) over
    ``fallback_box`` (default: the paper's box)."""
    if model is None:
        model, _, _ = load_checkpoint(checkpoint or DEFAULT_CHECKPOINT, device=_torch_device(evaluator))
    sampler = CVAESampler(model, n, include_mean=include_mean)
    fallback = GridSampler(SamplingGrid.for_n(fallback_n, box=fallback_box)) if fallback_n else None
    return SamplingPlanner(sampler, evaluator, fallback=fallback, name=f"SP-{n}")


def _torch_device(evaluator: BatchEvaluator) -> str:
    d = evaluator.device
    return "cpu" if d.is_cpu else f"cuda:{d.ordinal}"
