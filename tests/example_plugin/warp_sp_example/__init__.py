"""GAUSS-N: an example warp_sp planner plug-in (docs/extending.md).

``GaussianSampler`` draws N end states (d_f, s_d_f, T) from a normal distribution around a
simple heuristic: keep the lane centre (d = 0), drive at the cycle's target speed
(s_d = ``problem.v_target``) and take the middle of the box's horizon range; each coordinate is
clipped to the scene's sampling box.  ``make_gauss_planner`` gives it the conventions of the
built-in RND (``warp_sp.planners.uniform``): SP's warm start, fallback grid and refinement.
``spec`` is what the sweep takes (``--planners warp_sp_example:spec``, or ``--planners gauss``
once this package is installed: its entry point).
"""
from __future__ import annotations

import zlib
from typing import Optional

import numpy as np

from warp_sp.core.params import SamplingGrid
from warp_sp.planners.registry import PlannerSpec

#: the standard deviations of (d_f [m], s_d_f [m/s], T [s]) around the heuristic end state
SIGMA = (0.8, 2.0, 0.5)


class GaussianSampler:
    """N end states ~ Normal(heuristic, SIGMA), clipped to ``box``; float32 (N, 3), seeded per scenario."""

    def __init__(self, n: int, box: SamplingGrid, seed: int = 0, sigma=SIGMA):
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"GaussianSampler: n must be an int >= 1, got {n!r}")
        self.n, self.box, self.seed, self.sigma = n, box, int(seed), tuple(float(s) for s in sigma)
        self.name = f"gauss{n}"
        self._rng: Optional[np.random.Generator] = None

    def reset(self) -> None:
        """A new scenario: the stream is seeded again at the next ``propose``."""
        self._rng = None

    def slot_copy(self) -> "GaussianSampler":
        """Lockstep gives every scenario slot its own copy: the same settings, its own stream."""
        return GaussianSampler(self.n, self.box, self.seed, self.sigma)

    def centre(self, ctx) -> np.ndarray:
        """The heuristic end state of this cycle: lane centre, target speed, middle horizon."""
        return np.array([0.0, ctx.problem.v_target, 0.5 * sum(self.box.t_range)])

    def propose(self, ctx) -> np.ndarray:
        if self._rng is None:  # the seed stream of this scenario: the same draws in every run of it
            sid = str(getattr(ctx.scene, "scenario_id", "") or "")
            self._rng = np.random.default_rng([self.seed, zlib.crc32(sid.encode())])
        x = self._rng.normal(self.centre(ctx), self.sigma, size=(self.n, 3))
        return np.clip(x, self.box.lower, self.box.upper).astype(np.float32)


def make_gauss_planner(n: int, evaluator, options, seed: int = 0, label: str = "GAUSS"):
    """GAUSS-N over ``options.box`` (the registry's factory: it adds the per-scene box and the
    safety layer), with the warm start, fallback grid and refinement of ``options`` as RND and SP.
    A variant (``functools.partial(make_gauss_planner, seed=1, label="GAUSS1")``) gets its own name."""
    from warp_sp.planners.sampling import GridSampler, SamplingPlanner  # the evaluator stack, on first use

    fallback = GridSampler(options.grid(options.fallback_n)) if options.fallback_n else None
    return SamplingPlanner(GaussianSampler(n, options.box, seed), evaluator, fallback=fallback, name=f"{label}-{n}",
                           warm_start=options.warm_start, refine=options.sp_refine, refine_box=options.box,
                           refine_when=options.sp_refine_when)


#: what the sweep takes: kind (the CLI name), label (the table's), the factory, the N lists of the
#: default and the paper's sweeps; has_fallback: the table reports p_B (the FOP fallback's share)
spec = PlannerSpec("gauss", "GAUSS", make_gauss_planner, default_n=(16, 64),
                   paper_n=(1, 8, 16, 64, 125, 216, 512, 1000), has_fallback=True,
                   doc="N Gaussian end states around (d=0, v_target, mid T), RND's warm start and fallback")

__all__ = ["SIGMA", "GaussianSampler", "make_gauss_planner", "spec"]
