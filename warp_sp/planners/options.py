"""What every planner of a run shares besides its evaluator and N: ``PlannerOptions``.

The planner factories (``make_fop``, ``make_fiss``, ``make_sparse_planner``) read their settings
from it, and ``warp_sp.planners.registry.make_planner`` adds the per-scene box and the safety layer
it names.  One frozen, validated object, passed explicitly; its defaults are the product's.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

from ..core.params import SAMPLING_BOX, SPEED_CAP, SPEED_MARGIN, SamplingGrid, adaptive_top_speed
from .safety import SafetyConfig

#: when SP refines its choice (``SamplingPlanner.refine_when``): every cycle, or only the cycles its fallback planned
REFINE_WHEN = ("always", "fallback")

#: SP's default sampling temperature (ours; the paper samples at 1).  Chosen on the validation
#: split with the offline metrics (``python -m training.offline_val --temperature 1 2 3``): 2
#: lowered the offline p_B of every model (e.g. 0.133 -> 0.099) at the best cost ratio; 3 helped
#: p_B a little more but cost more.
SP_TEMPERATURE = 2.0

#: SP's default share of uniform samples among its N (``PlannerOptions.sp_uniform_share``): none.
#: A share of 0.25 raised the offline coverage (val, 64 samples: 89.0 -> 92.7 %) and lowered the
#: closed-loop fallback rate with the warm start off, but with the warm start on it cost 1.2 % of
#: J̄ on the test split and doubled the emergency-brake steps (results/2026-12-24_sp_labels), so
#: the product samples the CVAE alone; ``--sp-uniform-share`` turns the mixture on.
SP_UNIFORM_SHARE = 0.0

#: the expert labels' cost band (``PlannerOptions.label_band``): end states within 5 % of the
#: cycle's cheapest feasible cost count as "almost as good" (``planners.sampling.good_feasible``)
LABEL_BAND = 0.05


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


@dataclass(frozen=True)
class PlannerOptions:
    """What every planner of a run shares besides its evaluator and N.

    box: the sampling box (its d, s_d and T ranges; the grid sizes are ignored).  The T range is
      the planning horizon range of every grid planner and of the SP fallback; the CVAE sampler
      clips to the box its checkpoint was trained with.
    safety: the safety layer (``enabled=False``: the paper's behaviour).
    checkpoint: the SP checkpoint (None: the bundled default).
    fallback_n: SP's fallback grid size (the paper: 125 = 5 x 5 x 5; 0 = none).
    warm_start: SP adds last cycle's chosen end state to its samples (ours, the default; False =
      the paper's SP).
    sp_temperature: scale of the CVAE prior's standard deviation when SP samples (ours, default
      ``SP_TEMPERATURE`` = 2; 1 = the paper's sampler).
    sp_refine: SP's refinement steps around the chosen end state (ours, ``SamplingPlanner.refine``;
      0 = none, the paper's SP).
    sp_refine_when: "always" (every cycle) or "fallback" (only cycles the fallback planned).
    sp_uniform_share: the share of SP's N samples drawn uniformly in the scene's box instead of
      from the CVAE (ours; default ``SP_UNIFORM_SHARE`` = 0, the paper's SP): a defensive mixture, so that
      the cycles where the CVAE puts every sample in an infeasible region still have feasible
      candidates (``warp_sp.planners.sparse.MixtureSampler``).
    keep_top / label_band: grid planners report up to ``keep_top`` labels per cycle (the
      recorder's; 0 = none): the feasible end states within ``label_band`` of the cheapest."""

    box: SamplingGrid = SAMPLING_BOX
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    checkpoint: Optional[str] = None
    fallback_n: int = 125
    adaptive_speed: bool = True  # widen the speed range for fast scenes (see box_for)
    speed_margin: float = SPEED_MARGIN  # top speed of the box = margin * the scene's initial speed ...
    speed_cap: float = SPEED_CAP  # [m/s] ... at most this (below the vehicle's v_max)
    warm_start: bool = True
    sp_temperature: float = SP_TEMPERATURE
    sp_refine: int = 0
    sp_refine_when: str = "always"
    sp_uniform_share: float = SP_UNIFORM_SHARE
    keep_top: int = 0  # report K labels per cycle, PlanResult.info["top"] (planners.sampling.good_feasible)
    label_band: float = LABEL_BAND  # the labels' cost band, relative to the cycle's cheapest feasible

    def __post_init__(self) -> None:
        _check(isinstance(self.box, SamplingGrid), "PlannerOptions.box must be a SamplingGrid")
        _check(isinstance(self.safety, SafetyConfig), "PlannerOptions.safety must be a SafetyConfig")
        _check(isinstance(self.fallback_n, int) and self.fallback_n >= 0, "PlannerOptions.fallback_n must be >= 0")
        _check(math.isfinite(self.speed_margin) and self.speed_margin >= 1.0, "PlannerOptions.speed_margin must be >= 1")
        _check(isinstance(self.sp_temperature, (int, float)) and math.isfinite(self.sp_temperature)
               and self.sp_temperature > 0, "PlannerOptions.sp_temperature must be a number > 0")
        _check(isinstance(self.sp_refine, int) and not isinstance(self.sp_refine, bool) and self.sp_refine >= 0,
               "PlannerOptions.sp_refine must be an int >= 0")
        _check(isinstance(self.keep_top, int) and not isinstance(self.keep_top, bool) and self.keep_top >= 0,
               "PlannerOptions.keep_top must be an int >= 0")
        _check(_is_num(self.label_band) and math.isfinite(self.label_band) and self.label_band >= 0,
               "PlannerOptions.label_band must be a number >= 0")
        _check(_is_num(self.sp_uniform_share) and 0.0 <= self.sp_uniform_share <= 1.0,
               "PlannerOptions.sp_uniform_share must be a number in [0, 1]")
        _check(self.sp_refine_when in REFINE_WHEN, f"PlannerOptions.sp_refine_when must be one of {REFINE_WHEN}")
        _check(math.isfinite(self.speed_cap) and self.speed_cap >= self.box.v_range[1],
               "PlannerOptions.speed_cap must be >= the box's top speed")

    def grid(self, n: int, box: Optional[SamplingGrid] = None) -> SamplingGrid:
        """The planner grid with n samples over ``box`` (default: this options' box)."""
        return SamplingGrid.for_n(n, box=box or self.box)

    def box_for(self, v0: float) -> SamplingGrid:
        """The sampling box of a scene whose ego starts at v0 [m/s].

        The paper's box tops out at 14 m/s, which makes a planner brake on a highway and be
        rear-ended by the recorded (non-reacting) traffic.  With ``adaptive_speed`` the top speed
        becomes max(box top, min(speed_cap, ceil(speed_margin * v0))): scenes starting below
        14 / 1.25 = 11.2 m/s keep the paper's box exactly; faster ones get room to keep up."""
        lo, hi = self.box.v_range
        if self.adaptive_speed:
            hi = adaptive_top_speed(v0, hi, self.speed_margin, self.speed_cap)
        if hi == self.box.v_range[1]:
            return self.box
        return SamplingGrid(1, 1, 1, d_range=self.box.d_range, v_range=(lo, hi), t_range=self.box.t_range)

    def as_dict(self) -> dict:
        from dataclasses import asdict
        return {"d_range": list(self.box.d_range), "v_range": list(self.box.v_range),
                "t_range": list(self.box.t_range), "safety": asdict(self.safety), "checkpoint": self.checkpoint,
                "fallback_n": self.fallback_n, "adaptive_speed": self.adaptive_speed,
                "speed_margin": self.speed_margin, "speed_cap": self.speed_cap, "warm_start": self.warm_start,
                "sp_temperature": self.sp_temperature, "sp_refine": self.sp_refine,
                "sp_refine_when": self.sp_refine_when, "sp_uniform_share": self.sp_uniform_share,
                "keep_top": self.keep_top,
                "label_band": self.label_band}


__all__ = ["LABEL_BAND", "PlannerOptions", "SP_TEMPERATURE", "SP_UNIFORM_SHARE", "REFINE_WHEN"]
