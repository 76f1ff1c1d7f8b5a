"""The Sparse Planner: CVAE-proposed end states on the shared evaluator, FOP-125 fallback.

Per cycle (``SamplingPlanner.plan`` with a ``CVAESampler``):
  1. render the 3-frame BEV stack of the current step (``warp_sp.scenes.bev``);
  2. encode it once and decode N latents drawn from the prior p(z | BEV) in one batch;
  3. clip the samples to the sampling box of the checkpoint (done by ``CVAE.decode_prior``);
  4. hand the torch tensor, on the evaluator's device, zero-copy to the evaluator;
  5. take the cheapest feasible sample;
  6. if none is feasible, fall back to FOP on the 5 x 5 x 5 grid (counted as a fallback).

The BEV contract: a checkpoint's config carries the BEV settings it was trained on
(``CVAEConfig.bev``, copied from the dataset manifest) and its sampling box; the sampler renders
with exactly those settings and refuses any other (:func:`check_bev_contract`).

On CUDA the sampler replays one captured CUDA graph per cycle (encode + prior + decode, bf16
autocast); the eager fp32 path is kept for the CPU.  Both draw their noise from the same seeded
generator, so they propose the same samples up to bf16 rounding.
"""
from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from ..scenes.bev import BevConfig, BevRenderer, BevScene, ego_pose_stack
from .cvae import CVAE, CheckpointError, CVAEConfig, ego_input, load_checkpoint
from ..core.evaluator import BatchEvaluator
from .sampling import GridSampler, SamplingPlanner
from .base import PlanContext
from .options import PlannerOptions
from ..core.paths import ASSETS

DEFAULT_CHECKPOINT = ASSETS / "sp_default.pt"

__all__ = ["CVAESampler", "DEFAULT_CHECKPOINT", "bev_config_of", "bev_scene_of", "check_bev_contract",
           "make_sparse_planner", "shared_model", "cvae_propose_batch"]


def bev_scene_of(scene) -> BevScene:
    """The BEV input of a cycle's scene: a ``BevScene`` as it is, else the scene's own
    (``SceneLike.bev_scene``: built from CommonRoad, or the cached map arrays)."""
    return scene if isinstance(scene, BevScene) else scene.bev_scene

def bev_config_of(config: CVAEConfig) -> BevConfig:
    """The BEV settings a model was trained on: ``config.bev`` if the checkpoint carries them,
    else (checkpoints from before the contract) the defaults at ``image_size`` px with
    ``in_channels`` frames, which is how those were trained."""
    if config.bev:
        try:
            return BevConfig.from_dict(config.bev_dict)
        except ValueError as e:
            raise CheckpointError(f"the checkpoint's BEV settings cannot be read by this code: {e}") from None
    return BevConfig(size_px=config.image_size, n_frames=config.in_channels)


def check_bev_contract(config: CVAEConfig, bev_config: BevConfig, source: str = "the checkpoint") -> None:
    """Refuse (CheckpointError, one line) a renderer whose images differ from the training BEVs."""
    trained = bev_config_of(config)
    if trained.image_fields() != bev_config.image_fields():
        raise CheckpointError(f"BEV mismatch: {source} was trained on BEVs of {trained.describe()}, "
                              f"the sampler would render {bev_config.describe()}")


class CVAESampler:
    """Samples N end states from the CVAE prior conditioned on the current BEV stack.

    ctx.scene is a ``warp_sp.scenes.scenario.Scene`` or a ``BevScene``; its BEV scene and renderer are
    built once and kept while the same scene object comes back (the closed loop passes one scene
    per run).  ctx.ego_poses is the executed (k, 3) pose history.

    bev_config: None = the checkpoint's (``bev_config_of``); anything else must match it.
    graph: capture encode + prior + decode as one CUDA graph with static buffers (None = on
        CUDA only).  On the CPU ``graph=True`` runs the same static-buffer code without capture.
    amp: autocast dtype of the graph path: "auto" = bf16 on CUDA, fp32 on the CPU; None = fp32.
    channels_last: convert the model's convolutions to channels_last (in place; None = on the CPU,
        where oneDNN runs the ResNet about 1.2-1.4x faster that way: width 0.5 encodes in 16 ms of CPU
        time instead of 23; the samples change by ~1e-6).
    The noise is drawn by ``torch.randn`` from a generator seeded with ``seed`` (``reset()``
    re-seeds it), outside the graph and in the same order as ``CVAE.sample``, so eager and graph
    paths see the same noise.  With the graph path, ``propose`` returns the static output buffer,
    overwritten by the next call.
    temperature: scale of the prior's standard deviation (ours; 1 = the paper's sampler): the
        noise is multiplied by it, so a wider prior covers more of the box with the same N."""

    def __init__(self, model: CVAE, n: int, bev_config: Optional[BevConfig] = None, include_mean: bool = False,
                 seed: int = 0, graph: Optional[bool] = None, amp="auto", channels_last: Optional[bool] = None,
                 temperature: float = 1.0):
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"CVAESampler: n must be an int >= 1, got {n!r}")
        if not (isinstance(temperature, (int, float)) and math.isfinite(temperature) and temperature > 0):
            raise ValueError(f"CVAESampler: temperature must be a number > 0, got {temperature!r}")
        self.temperature = float(temperature)
        if bev_config is None:
            bev_config = bev_config_of(model.config)
        else:
            check_bev_contract(model.config, bev_config)
        self.model = model.eval()
        if (model.device.type == "cpu") if channels_last is None else channels_last:
            model.to(memory_format=torch.channels_last)
        self.n = n
        self.bev_config = bev_config
        self.include_mean = include_mean
        self.name = f"cvae{n}"
        self.seed = seed
        dev = model.device
        self.device = dev
        self.graph = (dev.type == "cuda") if graph is None else bool(graph)
        if amp == "auto":
            amp = torch.bfloat16 if dev.type == "cuda" else None
        if amp not in (None, torch.bfloat16, torch.float16):
            raise ValueError(f"CVAESampler: amp must be 'auto', None, torch.bfloat16 or torch.float16, got {amp!r}")
        self.amp = amp if self.graph else None
        self._scene_key = None  # the scene object whose renderer is cached (held, so its id stays unique)
        self._renderer: Optional[BevRenderer] = None
        shape = (1,) + bev_config.shape
        # host image (pinned on CUDA) that the renderer writes into, and its device copy
        self._bev_host = torch.zeros(shape, dtype=torch.uint8, pin_memory=dev.type == "cuda")
        self._bev_np = self._bev_host.numpy()[0]
        self._bev_t = self._bev_host if dev.type == "cpu" else torch.zeros(shape, dtype=torch.uint8, device=dev)
        self._ego_t = torch.zeros((1, model.config.ego_dim), dtype=torch.float32, device=dev)  # unused without ego_state
        self._eps = torch.zeros((n, model.config.latent_dim), dtype=torch.float32, device=dev)
        self._out: Optional[torch.Tensor] = None
        self._cuda_graph = None
        self._gen = torch.Generator(device=dev)
        self._gen.manual_seed(seed)
        self.last_timings: dict = {}

    def reset(self) -> None:
        self._gen.manual_seed(self.seed)

    def slot_copy(self) -> "CVAESampler":
        """A sampler with this one's settings (model, N, BEV, seed, temperature, graph path) and its
        own seed stream and renderer: one per lockstep slot, so a slot samples as this one would."""
        return CVAESampler(self.model, self.n, bev_config=self.bev_config, include_mean=self.include_mean,
                           seed=self.seed, graph=self.graph, amp=self.amp, temperature=self.temperature)

    @staticmethod
    def propose_batch(samplers: list, ctxs: list, exact: bool = False):
        """The lockstep's batched hook (``warp_sp.planners.base.Sampler``): ``cvae_propose_batch``."""
        return cvae_propose_batch(samplers, ctxs, exact)

    def draw_noise(self, out: Optional[torch.Tensor] = None) -> torch.Tensor:
        """The next cycle's (n, latent_dim) noise from this sampler's seed stream: standard normal
        times the temperature, row 0 zeroed with include_mean (the prior mean); into ``out`` if given.
        Every path (graph, eager through ``CVAE.sample``, the lockstep batch) draws the same."""
        eps = torch.randn((self.n, self.model.config.latent_dim), generator=self._gen, device=self.device,
                          dtype=torch.float32, out=out)
        if self.temperature != 1.0:
            eps.mul_(self.temperature)
        if self.include_mean:
            eps[0] = 0.0
        return eps

    # -- BEV ------------------------------------------------------------------------------------
    def _renderer_for(self, scene) -> BevRenderer:
        if self._renderer is None or self._scene_key is not scene:
            self._renderer = BevRenderer(bev_scene_of(scene), self.bev_config)
            self._scene_key = scene
        return self._renderer

    def render(self, ctx: PlanContext) -> np.ndarray:
        """Render the current BEV stack into the sampler's host buffer and return it."""
        if ctx.ego_poses is None:
            raise ValueError("CVAESampler needs ctx.ego_poses (the executed pose history)")
        poses = ego_pose_stack(ctx.ego_poses, n_frames=self.bev_config.n_frames)
        return self._renderer_for(ctx.scene).render(ctx.step, poses, out=self._bev_np)

    # -- graph path -------------------------------------------------------------------------------
    def _body(self) -> torch.Tensor:
        """What the graph holds: a pure function of the static buffers (bev, eps, ego)."""
        ego = self._ego_t if self.model.config.ego_state else None
        dev_type = self.device.type
        with torch.autocast(device_type=dev_type, dtype=self.amp or torch.float32, enabled=self.amp is not None,
                            cache_enabled=False):
            return self.model.sample_from_noise(self._bev_t, self._eps, ego)

    def _capture(self) -> None:
        """Warm up on a side stream, then capture ``_body`` once (CUDA only)."""
        cur = torch.cuda.current_stream(self.device)
        side = torch.cuda.Stream(self.device)
        side.wait_stream(cur)
        with torch.cuda.stream(side):
            for _ in range(3):
                self._body()
        cur.wait_stream(side)
        g = torch.cuda.CUDAGraph()
        with torch.cuda.graph(g):
            self._out = self._body()
        self._cuda_graph = g

    def _run_static(self) -> torch.Tensor:
        self.draw_noise(out=self._eps)
        if self.device.type != "cuda":
            self._out = self._body()  # the graph path's code, without capture
            return self._out
        if self._cuda_graph is None:
            # capture consumes no random numbers (the noise is an input), so the stream stays
            # identical to the eager path's
            self._capture()
        self._cuda_graph.replay()
        return self._out

    # -- sampling ---------------------------------------------------------------------------------
    @torch.inference_mode()
    def propose(self, ctx: PlanContext):
        t = time.perf_counter()
        self.render(ctx)
        t1 = time.perf_counter()
        x = self.sample_bev(ctx.problem.ego.as_array(), ctx.problem.v_target)
        t2 = time.perf_counter()
        self.last_timings = {"bev": t1 - t, "cvae": t2 - t1}
        return x

    @torch.inference_mode()
    def sample_bev(self, ego_row: np.ndarray, v_target: float) -> torch.Tensor:
        """The N samples of the BEV last rendered into the host buffer (``render``): upload, noise,
        encode + prior + decode (the graph on CUDA), then wait for them.  ego_row: the ego's
        (s, s_d, s_dd, d, d_d, d_dd) for an ego-state model."""
        if self._bev_t is not self._bev_host:
            self._bev_t.copy_(self._bev_host, non_blocking=True)
        cfg = self.model.config
        if cfg.ego_state:
            self._ego_t.copy_(ego_input(cfg, ego_row, v_target), non_blocking=True)
        if self.graph:
            x = self._run_static()
        else:
            ego = self._ego_t if cfg.ego_state else None
            x = self.model.sample(self._bev_t, self.n, include_mean=self.include_mean, generator=self._gen, ego=ego,
                                  temperature=self.temperature)
        if x.device.type == "cuda":
            torch.cuda.synchronize(x.device)
        return x.contiguous()


def uniform_count(n: int, share: float) -> int:
    """How many of SP's n samples are uniform ones at a uniform share (``PlannerOptions.sp_uniform_share``):
    round(share * n), and at most n - 1 while share < 1 (at least one CVAE sample)."""
    k = int(round(share * n))
    return min(k, n - 1) if share < 1.0 else n


def cvae_propose_batch(samplers: list, ctxs: list, exact: bool = False):
    """SP proposals of P scenarios: each slot's BEV stack rendered by its own ``CVAESampler``,
    the P stacks encoded as one batch, N latents per scenario drawn from the slot's own generator
    (the per-scenario seed stream), all P x N latents decoded as one batch.  Returns (P, N, 3)
    float32 on the model's device.

    exact: run each slot's ``CVAESampler.propose`` instead (encode and decode each scenario
    alone).  A batched convolution or attention rounds differently from a single one (about 1e-6 in
    the samples on the CPU) and the closed loop can amplify that; per-scenario proposals keep the
    per-scenario results bit for bit, and only the evaluation is batched."""
    if exact:
        return torch.stack([s.propose(c) for s, c in zip(samplers, ctxs)])
    s0 = samplers[0]
    model = s0.model
    n = s0.n
    with torch.inference_mode():
        bev = np.stack([s.render(c) for s, c in zip(samplers, ctxs)])
        bev_t = torch.from_numpy(bev).to(model.device)
        ego = None
        if model.config.ego_state:
            ego = ego_input(model.config, np.stack([c.problem.ego.as_array() for c in ctxs]),
                            np.array([c.problem.v_target for c in ctxs], np.float32)).to(model.device)
        was_training = model.training
        model.eval()
        try:
            ctx = model.encode_context(bev_t, ego)  # (P, T, E)
            eps = torch.stack([s.draw_noise() for s in samplers])  # (P, N, latent)
            P = len(samplers)
            x = model.decode_prior_batch(ctx, eps, clip=True)
        finally:
            model.train(was_training)
        if x.device.type == "cuda":
            torch.cuda.synchronize(x.device)
    return x.reshape(P, n, 3).contiguous()


class MixtureSampler:
    """SP's defensive mixture (ours): N = n_cvae + n_uniform samples per cycle, the CVAE's first
    and then uniform ones in the scene's sampling box (``warp_sp.planners.uniform.UniformSampler``,
    seeded per scenario).  A CVAE that is confidently wrong puts all its samples in one infeasible
    region; the uniform share keeps a few candidates spread over the box, so the cycle seldom
    needs the fallback grid, while the CVAE's samples keep the cost low (defensive importance
    sampling).  Lockstep: ``propose_batch`` batches the CVAE part as ``cvae_propose_batch`` does
    and draws each slot's uniform part from that slot's own stream."""

    def __init__(self, cvae: CVAESampler, uniform):
        self.cvae, self.uniform = cvae, uniform
        self.n = cvae.n + uniform.n
        self.name = f"cvae{cvae.n}+uniform{uniform.n}"

    def __getattr__(self, name):  # the CVAE sampler's settings (model, bev_config, temperature, graph, ...)
        if name == "cvae":
            raise AttributeError(name)
        return getattr(self.cvae, name)

    def reset(self) -> None:
        self.cvae.reset()
        self.uniform.reset()

    def slot_copy(self) -> "MixtureSampler":
        return MixtureSampler(self.cvae.slot_copy(), self.uniform.slot_copy())

    def warm_up(self, ctx) -> None:
        hook = getattr(self.cvae, "warm_up", None)
        if hook is not None:
            hook(ctx)

    def propose(self, ctx: PlanContext):
        x = self.cvae.propose(ctx)
        u = torch.from_numpy(self.uniform.propose(ctx)).to(x.device)
        return torch.cat([x, u], 0)

    @staticmethod
    def propose_batch(samplers: list, ctxs: list, exact: bool = False):
        x = cvae_propose_batch([s.cvae for s in samplers], ctxs, exact)  # (P, n_cvae, 3)
        u = torch.from_numpy(np.stack([s.uniform.propose(c) for s, c in zip(samplers, ctxs)])).to(x.device)
        return torch.cat([x, u], 1).contiguous()


_MODELS: dict = {}  # (checkpoint, torch device) -> CVAE: one model per checkpoint and device, shared by every SP planner


def shared_model(checkpoint, device: str) -> CVAE:
    """The CVAE of ``checkpoint`` on ``device``, loaded once per process and shared."""
    key = (str(checkpoint), str(device))
    if key not in _MODELS:
        _MODELS[key] = load_checkpoint(key[0], device=key[1])[0]
    return _MODELS[key]


def make_sparse_planner(n: int, evaluator: BatchEvaluator, options: Optional[PlannerOptions] = None, *,
                        model: Optional[CVAE] = None, include_mean: bool = False,
                        bev_config: Optional[BevConfig] = None, graph: Optional[bool] = None) -> SamplingPlanner:
    """SP with N samples per cycle, from ``options`` (default ``PlannerOptions()``, the product's
    defaults): the checkpoint (``options.checkpoint``, else the bundled one; ``model`` overrides it),
    the FOP fallback on the ``options.fallback_n`` grid over ``options.box``, the warm start, the
    temperature and the refinement.  The planner alone: the registry's ``make_planner("sp", ...)``
    adds the per-scene box and the safety layer.

    The BEV is rendered with the checkpoint's settings (``bev_config`` must match them if given),
    and the samples lie in the checkpoint's sampling box, whose horizon must fit the evaluator's
    ``max_horizon``; either mismatch raises CheckpointError with one line."""
    options = options or PlannerOptions()
    source = "the given model"
    if model is None:
        source = str(options.checkpoint or DEFAULT_CHECKPOINT)
        model = shared_model(source, _torch_device(evaluator))
    cfg = model.config
    t_lo, t_hi = cfg.box_lo[2], cfg.box_hi[2]
    if not (0.0 < t_lo and t_hi <= evaluator.config.max_horizon + 1e-9):
        raise CheckpointError(f"{source}: its sampling box has T in [{t_lo:g}, {t_hi:g}] s, but the evaluator "
                              f"accepts 0 < T <= max_horizon = {evaluator.config.max_horizon:g} s")
    if bev_config is not None:
        check_bev_contract(cfg, bev_config, source)
    k = uniform_count(n, float(options.sp_uniform_share))
    sampler = CVAESampler(model, n - k, bev_config=bev_config, include_mean=include_mean, graph=graph,
                          temperature=float(options.sp_temperature)) if k < n else None
    if k:
        from .uniform import UniformSampler
        uni = UniformSampler(k, options.box, seed=1)
        sampler = uni if sampler is None else MixtureSampler(sampler, uni)
    fallback = GridSampler(options.grid(options.fallback_n)) if options.fallback_n else None
    return SamplingPlanner(sampler, evaluator, fallback=fallback, name=f"SP-{n}", warm_start=options.warm_start,
                           refine=options.sp_refine, refine_box=options.box, refine_when=options.sp_refine_when)


def _torch_device(evaluator: BatchEvaluator) -> str:
    d = evaluator.device
    return "cpu" if d.is_cpu else f"cuda:{d.ordinal}"
