"""Offline validation of the CVAE sampler on recorded expert frames, with the Warp evaluator.

What the Sparse Planner needs from its prior is that at least one of N samples is feasible, and
that the best of them is cheap.  The prior-sample MSE does not measure that; this does:

per validation frame (one recorded cycle of the val split), draw ``n_samples`` (64) end states
from the prior p(z | BEV), evaluate them on that cycle's planning problem (reference path,
obstacle prediction, ego Frenet state, start step t0, rebuilt from the dataset: see
``training.dataset.frame_problems``), and evaluate the expert's own end state (the label) on the
same problem.  Metrics (``oval_*``):

  feasible_share      share of frames where at least one sample is feasible
  pB                  1 - feasible_share: the offline fallback rate (closed-loop SP falls back to
                      FOP exactly when no sample is feasible)
  cost_ratio_median   best feasible sample's cost / the expert's cost, over the frames that
  cost_ratio_mean     have a feasible sample (1 = as good as the dense expert)
  n_frames            frames scored; n_expert_infeasible frames whose label is infeasible on the
                      rebuilt problem (left out, and counted)

The frames (evenly spread over the val rows) and the noise are fixed at construction, so the
metric changes between epochs only through the model.  Selection key (lower is better):
(pB, cost_ratio_median), see ``selection_key``.

Warp is imported here, and this module is imported by training/train.py only with
``--offline-val``: training without it needs no Warp.

    python -m training.offline_val --data DIR --checkpoint A.pt [B.pt ...] --frames 512
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from typing import Any, Optional, Sequence

import numpy as np
import torch

from training.dataset import ExpertDataset, frame_problems

__all__ = ["OfflineValidator", "score_samples", "selection_key"]

METRIC_KEYS = ("oval_feasible_share", "oval_pB", "oval_cost_ratio_median", "oval_cost_ratio_mean", "oval_n_frames",
               "oval_n_expert_infeasible")


def selection_key(rec: dict) -> Optional[tuple[float, float]]:
    """(pB, cost_ratio_median) of a history record, for choosing checkpoints (lexicographic, lower
    is better); None without offline metrics.  A model with no feasible sample anywhere ranks last."""
    if "oval_pB" not in rec:
        return None
    ratio = rec.get("oval_cost_ratio_median")
    return float(rec["oval_pB"]), float(ratio) if ratio is not None and math.isfinite(ratio) else math.inf


def score_samples(feasible: np.ndarray, cost: np.ndarray, expert_cost: np.ndarray) -> dict:
    """The metrics from per-frame results: feasible (F, N) bool, cost (F, N) (+inf where
    infeasible), expert_cost (F,) (+inf where the label is infeasible: such frames are left out)."""
    feasible = np.asarray(feasible, bool)
    cost = np.asarray(cost, np.float64)
    expert_cost = np.asarray(expert_cost, np.float64).reshape(-1)
    if feasible.shape != cost.shape or feasible.ndim != 2 or feasible.shape[0] != len(expert_cost):
        raise ValueError(f"score_samples: shapes feasible {feasible.shape}, cost {cost.shape}, expert {expert_cost.shape}")
    ok = np.isfinite(expert_cost) & (expert_cost > 0)
    any_feas = feasible[ok].any(1)
    best = np.where(feasible[ok], cost[ok], np.inf).min(1)
    ratio = best[any_feas] / expert_cost[ok][any_feas]
    n = int(ok.sum())
    share = float(any_feas.mean()) if n else float("nan")
    return {"oval_feasible_share": share, "oval_pB": 1.0 - share if n else float("nan"),
            "oval_cost_ratio_median": float(np.median(ratio)) if len(ratio) else float("nan"),
            "oval_cost_ratio_mean": float(np.mean(ratio)) if len(ratio) else float("nan"),
            "oval_n_frames": n, "oval_n_expert_infeasible": int((~ok).sum())}


def _eval_config(manifest: dict):
    from warp_sp.core.params import CostWeights, EvalConfig
    w = manifest.get("cost_weights")
    return EvalConfig(weights=CostWeights(**w)) if isinstance(w, dict) else EvalConfig()


class OfflineValidator:
    """Scores a CVAE on ``n_frames`` fixed validation frames of a dataset folder.

    device: where the CVAE runs (the model's device is used if it differs); eval_device: where
    the Warp evaluator runs ("cpu" or "cuda:N"; default: the CVAE's CUDA device if Warp has CUDA,
    else "cpu").  batch: frames per evaluator call.  Raises FileNotFoundError / ValueError (one
    line, naming the file) if the dataset has no val split or no recorded planning problems."""

    def __init__(self, root: str, n_frames: int, n_samples: int = 64, seed: int = 0, with_ego: bool = False,
                 eval_device: Optional[str] = None, batch: int = 16, cpu_threads: int = 1) -> None:
        if not (isinstance(n_frames, int) and n_frames >= 1):
            raise ValueError(f"offline validation: n_frames must be an int >= 1, got {n_frames!r}")
        if not (isinstance(n_samples, int) and n_samples >= 1):
            raise ValueError(f"offline validation: n_samples must be an int >= 1, got {n_samples!r}")
        self.root, self.n_samples, self.seed, self.batch = str(root), n_samples, int(seed), max(1, int(batch))
        ds = ExpertDataset(self.root, "val", with_ego=with_ego)  # v_target comes from the problems below
        if len(ds) == 0:
            raise ValueError(f"{self.root}: the val split is empty (offline validation needs val frames)")
        self.frames = np.unique(np.round(np.linspace(0, len(ds) - 1, min(n_frames, len(ds)))).astype(np.int64))
        self.dataset = ds
        self.problems, _ = frame_problems(ds, self.frames)  # corridor, the cycle's v_target and map end
        self.labels = ds.labels[self.frames].astype(np.float32)
        self.frenet = ds.frenet[self.frames].astype(np.float32)
        self.v_target = np.array([p.v_target for p in self.problems], np.float32)  # the problems' own
        self.bevs = torch.stack([torch.from_numpy(np.ascontiguousarray(ds.render(int(i)))) for i in self.frames])

        from warp_sp.core.evaluator import BatchEvaluator  # Warp, only here
        if eval_device is None:
            eval_device = "cpu"
        self.eval_device = eval_device
        self.evaluator = BatchEvaluator(_eval_config(ds.manifest), device=eval_device, cpu_threads=cpu_threads)
        self.expert_cost = self._evaluate(self.labels[:, None, :])[1].reshape(-1)
        self._eps: Optional[torch.Tensor] = None

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    def _evaluate(self, samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """samples (F, N, 3) -> feasible (F, N), cost (F, N) float64 (+inf where infeasible)."""
        F, N = samples.shape[:2]
        feas = np.zeros((F, N), bool)
        cost = np.full((F, N), np.inf)
        lo, hi = 1e-3, self.evaluator.config.max_horizon
        for a in range(0, F, self.batch):
            b = min(F, a + self.batch)
            self.evaluator.set_problems(self.problems[a:b])
            c = np.ascontiguousarray(samples[a:b], dtype=np.float32)
            c[..., 2] = np.clip(c[..., 2], lo, hi)
            res = self.evaluator.evaluate(c if b - a > 1 else c[0], output="numpy")
            f = np.asarray(res.feasible).reshape(b - a, N)
            feas[a:b] = f
            cost[a:b] = np.where(f, np.asarray(res.cost, np.float64).reshape(b - a, N), np.inf)
        return feas, cost

    @torch.no_grad()
    def sample(self, model, device: Optional[torch.device] = None, batch: int = 32,
               temperature: float = 1.0) -> np.ndarray:
        """(F, n_samples, 3) prior samples of ``model`` for the fixed frames and the fixed noise,
        scaled by ``temperature`` (the sampler's, ``warp_sp.planners.sparse.CVAESampler``)."""
        device = device or model.device
        cfg = model.config
        if self._eps is None or self._eps.shape[-1] != cfg.latent_dim:
            g = torch.Generator().manual_seed(self.seed + 777)
            self._eps = torch.randn((self.n_frames, self.n_samples, cfg.latent_dim), generator=g)
        if tuple(self.bevs.shape[1:]) != (cfg.in_channels, cfg.image_size, cfg.image_size):
            raise ValueError(f"offline validation: the dataset's BEVs are {tuple(self.bevs.shape[1:])}, the model "
                             f"takes {(cfg.in_channels, cfg.image_size, cfg.image_size)}")
        was = model.training
        model.eval()
        out = []
        try:
            for a in range(0, self.n_frames, batch):
                b = min(self.n_frames, a + batch)
                ego = None
                if cfg.ego_state:
                    from warp_sp.planners.cvae import ego_input
                    ego = ego_input(cfg, self.frenet[a:b], self.v_target[a:b]).to(device)
                ctx = model.encode_context(self.bevs[a:b].to(device), ego).float()  # (B, T, E)
                k = self.n_samples
                x = model.decode_prior_batch(ctx, (float(temperature) * self._eps[a:b]).to(device), clip=True)
                out.append(x.reshape(b - a, k, 3).cpu().numpy())
        finally:
            model.train(was)
        return np.concatenate(out)

    def __call__(self, model, device: Optional[torch.device] = None, temperature: float = 1.0) -> dict[str, Any]:
        t = time.time()
        samples = self.sample(model, device, temperature=temperature)
        feas, cost = self._evaluate(samples)
        rec = score_samples(feas, cost, self.expert_cost)
        rec["oval_time_s"] = time.time() - t
        return rec


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training.offline_val", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="dataset folder (samples.npz, scenes/, problems/)")
    ap.add_argument("--checkpoint", nargs="+", required=True, help="one or more CVAE checkpoints")
    ap.add_argument("--frames", type=int, default=512, help="validation frames (evenly spread over the val split)")
    ap.add_argument("--samples", type=int, default=64, help="prior samples per frame")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu", help="CVAE device")
    ap.add_argument("--eval-device", default="cpu", help="Warp evaluator device")
    ap.add_argument("--threads", type=int, default=1, help="torch / OpenCV / evaluator CPU threads")
    ap.add_argument("--temperature", type=float, nargs="+", default=[1.0], metavar="TAU",
                    help="prior temperatures to score (the sampler's; default 1)")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    args = ap.parse_args(argv)
    if not all(math.isfinite(t) and t > 0 for t in args.temperature):
        ap.error(f"argument --temperature: every value must be a number > 0, got {args.temperature}")
    from warp_sp.planners.cvae import CheckpointError, load_checkpoint
    from warp_sp.core.runtime import set_threads
    threads = set_threads(args.threads)
    rows = []
    validators: dict[bool, OfflineValidator] = {}
    try:
        for ck in args.checkpoint:
            model, cfg, _ = load_checkpoint(ck, device=args.device)
            if cfg.ego_state not in validators:
                validators[cfg.ego_state] = OfflineValidator(args.data, args.frames, args.samples, args.seed,
                                                             with_ego=cfg.ego_state, eval_device=args.eval_device,
                                                             cpu_threads=args.threads)
            for tau in args.temperature:
                rec = validators[cfg.ego_state](model, temperature=tau)
                rows.append({"checkpoint": ck, "temperature": tau, **rec})
                print(f"{ck} (temperature {tau:g}): offline pB {rec['oval_pB']:.3f} (feasible share "
                      f"{rec['oval_feasible_share']:.3f}), best-of-{args.samples} cost / expert: median "
                      f"{rec['oval_cost_ratio_median']:.3f}, mean {rec['oval_cost_ratio_mean']:.3f} | "
                      f"{rec['oval_n_frames']} frames ({rec['oval_n_expert_infeasible']} expert-infeasible left out) "
                      f"| {rec['oval_time_s']:.1f} s", flush=True)
    except (CheckpointError, FileNotFoundError, ValueError) as e:
        print(f"offline_val: {e}", file=sys.stderr)
        return 2
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"threads": threads, "frames": args.frames, "samples": args.samples, "rows": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
