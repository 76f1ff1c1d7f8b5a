"""RND: N uniform random end states, the control that the learned sampler is measured against.

``UniformSampler`` draws N end states (d_f, s_d_f, T) uniformly in the scene's sampling box, from
a seed stream of its own per scenario (the base seed and a hash of the scenario id), so that every
run of a scenario draws the same samples, per scenario or in lockstep (``slot_copy``).  The
planner (``make_random_planner``, registered as ``rnd``) is SP with this sampler in place of the
CVAE: the same warm start, the same FOP fallback, the same box.
"""
from __future__ import annotations

import zlib
from typing import Optional

import numpy as np

from ..core.evaluator import BatchEvaluator
from ..core.params import SamplingGrid
from .base import PlanContext
from .options import PlannerOptions
from .sampling import GridSampler, SamplingPlanner


class UniformSampler:
    """N uniform end states in ``box`` (its d, s_d and T ranges), float32 (N, 3), seeded per scenario."""

    def __init__(self, n: int, box: SamplingGrid, seed: int = 0):
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"UniformSampler: n must be an int >= 1, got {n!r}")
        if not isinstance(box, SamplingGrid):
            raise TypeError("UniformSampler needs the sampling box as a SamplingGrid")
        self.n = n
        self.box = box
        self.seed = int(seed)
        self.name = f"uniform{n}"
        self._lo = box.lower.astype(np.float64)
        self._hi = box.upper.astype(np.float64)
        self._rng: Optional[np.random.Generator] = None

    def reset(self) -> None:
        """A new scenario: the stream is seeded again at the next ``propose`` (from its scenario id)."""
        self._rng = None

    def slot_copy(self) -> "UniformSampler":
        """The per-slot hook (``warp_sp.planners.base.Sampler``): the same settings, its own stream."""
        return UniformSampler(self.n, self.box, self.seed)

    def _stream(self, ctx: PlanContext) -> np.random.Generator:
        if self._rng is None:
            sid = str(getattr(ctx.scene, "scenario_id", "") or "")
            self._rng = np.random.default_rng([self.seed, zlib.crc32(sid.encode())])
        return self._rng

    def propose(self, ctx: PlanContext) -> np.ndarray:
        u = self._stream(ctx).random((self.n, 3))
        return (self._lo + u * (self._hi - self._lo)).astype(np.float32)


def make_random_planner(n: int, evaluator: BatchEvaluator, options: Optional[PlannerOptions] = None,
                        seed: int = 0) -> SamplingPlanner:
    """RND-N: ``UniformSampler`` over ``options.box`` with SP's warm start, fallback grid
    (``options.fallback_n``) and refinement settings.  The planner alone: the registry's
    ``make_planner("rnd", ...)`` adds the per-scene box and the safety layer."""
    options = options or PlannerOptions()
    fallback = GridSampler(options.grid(options.fallback_n)) if options.fallback_n else None
    return SamplingPlanner(UniformSampler(n, options.box, seed), evaluator, fallback=fallback, name=f"RND-{n}",
                           warm_start=options.warm_start, refine=options.sp_refine, refine_box=options.box,
                           refine_when=options.sp_refine_when)


__all__ = ["UniformSampler", "make_random_planner"]
