"""Offline coverage and regret of samplers on the recorded dense-expert cycles of a dataset.

What a sampling planner needs from its N samples in one cycle is (a) that at least one of them is
feasible, else it falls back, and (b) that the best of them is nearly as cheap as the dense
optimum.  Both can be measured without a closed loop: every recorded cycle of the val split is a
planning problem (reference path with its corridor, obstacle prediction, ego Frenet state, start
step, the cycle's target speed and map end; ``training.dataset.frame_problems``), and its dense
optimum is the expert's label, evaluated on that problem.  For each sampler and N:

  coverage@N      the share of cycles where at least one of the first N samples is feasible
                  (1 - coverage is the offline fallback rate p_B of a planner without warm start)
  regret@N        the best feasible sample's cost minus the dense optimum, over the covered
                  cycles: median and mean, absolute and relative to the optimum
  fb_regret@N     the same over every cycle, with the cost of the FOP-125 fallback (the 5 x 5 x
                  5 grid over the scene's box) where no sample is feasible: the cycle cost of
                  the planner as SP runs it, warm start off; +inf where FOP-125 fails too is
                  left out (counted in ``n_both_failed``)
  reasons         the share of the rejected samples per rejection reason (a sample can have several)

Samplers (``--samplers``, comma-separated):

  uniform         N uniform end states in the scene's sampling box (``PlannerOptions.box_for`` of
                  the scene's initial speed), one seeded stream per cycle: the RND control
  grid            the FOP grid of N over the scene's box, where N is a grid size (1, 8, 64, 125)
  cvae:CKPT[@TAU] the CVAE of checkpoint CKPT, N prior samples at temperature TAU (default: SP's
                  ``SP_TEMPERATURE``), clipped to its box; the noise is fixed per cycle
                  (one generator, seeded), so checkpoints are compared on the same draws

The first N of the largest N's samples are the samples at N (nested), so coverage rises with N
for every sampler except the grid, whose grids are not nested.

    python -m training.coverage --data DIR --samplers uniform,grid,cvae:warp_sp/assets/sp_default.pt \\
        --n 1,8,16,64,125 --frames 4000 --out coverage.json --markdown coverage.md
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from typing import Optional, Sequence

import numpy as np

__all__ = ["CoverageFrames", "coverage_rows", "parse_sampler", "score", "markdown"]

DEFAULT_N = (1, 8, 16, 64, 125)
FALLBACK_N = 125


def parse_sampler(spec: str) -> dict:
    """'uniform' | 'grid' | 'cvae:CKPT[@TAU]' -> {"kind", "checkpoint", "temperature", "name"}."""
    spec = spec.strip()
    if spec in ("uniform", "grid"):
        return {"kind": spec, "name": {"uniform": "RND", "grid": "FOP"}[spec]}
    if spec.startswith("cvae:"):
        rest = spec[len("cvae:"):]
        tau = None
        if "@" in rest:
            rest, t = rest.rsplit("@", 1)
            try:
                tau = float(t)
            except ValueError:
                raise ValueError(f"sampler {spec!r}: temperature {t!r} is not a number") from None
            if not (math.isfinite(tau) and tau > 0):
                raise ValueError(f"sampler {spec!r}: the temperature must be > 0")
        if not rest:
            raise ValueError(f"sampler {spec!r}: no checkpoint")
        if tau is None:
            from warp_sp.planners.options import SP_TEMPERATURE
            tau = SP_TEMPERATURE
        name = f"SP[{os.path.basename(os.path.dirname(rest)) or rest}/{os.path.basename(rest)}@{tau:g}]"
        return {"kind": "cvae", "checkpoint": rest, "temperature": tau, "name": name}
    if spec.startswith("mix:"):  # mix:SHARE:CKPT[@TAU]
        share, sep, rest = spec[len("mix:"):].partition(":")
        try:
            u = float(share)
        except ValueError:
            raise ValueError(f"sampler {spec!r}: the uniform share {share!r} is not a number") from None
        if not (sep and 0.0 <= u <= 1.0):
            raise ValueError(f"sampler {spec!r}: expected mix:SHARE:CKPT[@TAU] with 0 <= SHARE <= 1")
        inner = parse_sampler("cvae:" + rest)
        return {**inner, "kind": "mix", "share": u, "name": inner["name"].replace("SP[", f"SP+U{u:g}[", 1)}
    raise ValueError(f"unknown sampler {spec!r}: expected uniform, grid, cvae:CKPT[@TAU] or mix:SHARE:CKPT[@TAU]")


class CoverageFrames:
    """The val frames of a dataset folder as planning problems, with their dense optimum.

    frames: how many cycles, evenly spread over the val rows (None: all).  threads: the
    evaluator's CPU threads; device: the Warp evaluator's device.  Frames whose label is
    infeasible on the rebuilt problem are kept out (``n_label_infeasible``)."""

    def __init__(self, root: str, frames: Optional[int] = None, device: str = "cpu", threads: int = 1,
                 batch: int = 32) -> None:
        from training.dataset import ExpertDataset, frame_problems
        from warp_sp.core.evaluator import BatchEvaluator
        from warp_sp.planners.options import PlannerOptions

        self.root = str(root)
        ds = ExpertDataset(self.root, "val", with_ego=True)
        if len(ds) == 0:
            raise ValueError(f"{self.root}: the val split is empty")
        n = len(ds) if frames is None else min(int(frames), len(ds))
        idx = np.unique(np.round(np.linspace(0, len(ds) - 1, n)).astype(np.int64))
        self.dataset = ds
        problems, v0 = frame_problems(ds, idx)
        self.options = PlannerOptions()
        self.boxes = [self.options.box_for(v) for v in v0]
        self.batch = max(1, int(batch))
        from training.offline_val import _eval_config
        self.evaluator = BatchEvaluator(_eval_config(ds.manifest), device=device, cpu_threads=threads)
        self.device = device
        self._all_problems = problems
        labels = ds.labels[idx].astype(np.float32)
        feas, cost, _ = self._evaluate_on(problems, labels[:, None, :])
        keep = feas[:, 0]
        self.n_label_infeasible = int((~keep).sum())
        self.frames = idx[keep]
        self.problems = [p for p, k in zip(problems, keep) if k]
        self.boxes = [b for b, k in zip(self.boxes, keep) if k]
        self.optimum = cost[keep, 0]
        self.scenarios = ds.scenario_index[self.frames]
        rec = ds.manifest.get("labels")
        self.recorded_optimum = None
        from training.dataset import load_samples
        arrs = load_samples(self.root)
        if "top_costs" in arrs:  # the expert's own cost of its choice, as recorded
            self.recorded_optimum = arrs["top_costs"][ds.rows[self.frames], 0].astype(np.float64)
        self.labels_recorded = rec

    def __len__(self) -> int:
        return len(self.frames)

    def _evaluate_on(self, problems: list, samples: np.ndarray) -> tuple:
        """samples (F, N, 3) -> feasible (F, N) bool, cost (F, N) float64 (+inf where infeasible),
        reasons (F, N) int32."""
        F, N = samples.shape[:2]
        feas = np.zeros((F, N), bool)
        cost = np.full((F, N), np.inf)
        reasons = np.zeros((F, N), np.int32)
        hi = self.evaluator.config.max_horizon
        for a in range(0, F, self.batch):
            b = min(F, a + self.batch)
            self.evaluator.set_problems(problems[a:b])
            c = np.ascontiguousarray(samples[a:b], dtype=np.float32)
            c[..., 2] = np.clip(c[..., 2], 1e-3, hi)
            res = self.evaluator.evaluate(c, output="numpy")
            f = np.asarray(res.feasible).reshape(b - a, N)
            feas[a:b] = f
            cost[a:b] = np.where(f, np.asarray(res.cost, np.float64).reshape(b - a, N), np.inf)
            reasons[a:b] = np.asarray(res.reasons).reshape(b - a, N)
        return feas, cost, reasons

    def evaluate(self, samples: np.ndarray) -> tuple:
        return self._evaluate_on(self.problems, samples)

    # -- samplers ---------------------------------------------------------------------------------
    def uniform(self, n: int, seed: int = 0) -> np.ndarray:
        """(F, n, 3) uniform end states in each frame's box, one stream per frame (seed, frame)."""
        out = np.empty((len(self), n, 3), np.float32)
        for i, (f, box) in enumerate(zip(self.frames, self.boxes)):
            u = np.random.default_rng([int(seed), int(f)]).random((n, 3))
            out[i] = box.lower + u * (box.upper - box.lower)
        return out

    def grid(self, n: int) -> Optional[np.ndarray]:
        """(F, n, 3) the FOP-n grid over each frame's box; None where n is not a grid size."""
        from warp_sp.core.params import SamplingGrid, is_grid_size
        if not is_grid_size(n):
            return None
        cache: dict = {}
        out = np.empty((len(self), n, 3), np.float32)
        for i, box in enumerate(self.boxes):
            key = box.v_range
            if key not in cache:
                cache[key] = SamplingGrid.for_n(n, box=box).candidates().astype(np.float32)
            out[i] = cache[key]
        return out

    def cvae(self, checkpoint: str, n: int, temperature: float, seed: int = 0, device: str = "cpu",
             batch: int = 64) -> np.ndarray:
        """(F, n, 3) prior samples of the CVAE (``CVAE.decode_prior_batch``, the lockstep SP's), the
        noise standard normal times ``temperature`` from one generator seeded with ``seed``."""
        import torch

        from warp_sp.planners.cvae import ego_input, load_checkpoint
        model, cfg, _ = load_checkpoint(checkpoint, device=device)
        model.eval()
        ds = self.dataset
        g = torch.Generator().manual_seed(int(seed) + 777)
        eps = torch.randn((len(self), n, cfg.latent_dim), generator=g) * float(temperature)
        out = []
        with torch.inference_mode():
            for a in range(0, len(self), batch):
                b = min(len(self), a + batch)
                fr = self.frames[a:b]
                bev = torch.from_numpy(np.stack([ds.render(int(i)) for i in fr])).to(device)
                if tuple(bev.shape[1:]) != (cfg.in_channels, cfg.image_size, cfg.image_size):
                    raise ValueError(f"{checkpoint}: takes BEVs of {(cfg.in_channels, cfg.image_size, cfg.image_size)}, "
                                     f"the dataset renders {tuple(bev.shape[1:])}")
                ego = None
                if cfg.ego_state:
                    vt = np.array([p.v_target for p in self.problems[a:b]], np.float32)
                    ego = ego_input(cfg, ds.frenet[fr], vt).to(device)
                ctx = model.encode_context(bev, ego).float()
                out.append(model.decode_prior_batch(ctx, eps[a:b].to(device), clip=True).cpu().numpy())
        return np.concatenate(out).astype(np.float32)


def score(feas: np.ndarray, cost: np.ndarray, reasons: np.ndarray, optimum: np.ndarray,
          fallback_cost: np.ndarray) -> dict:
    """Metrics of one sampler at one N from its (F, N) results (see the module docstring)."""
    from warp_sp.core.containers import REJECT_NAMES
    covered = feas.any(1)
    best = np.where(feas, cost, np.inf).min(1)
    reg = best[covered] - optimum[covered]
    rel = reg / np.maximum(np.abs(optimum[covered]), 1e-9)
    cyc = np.where(covered, best, fallback_cost)
    ok = np.isfinite(cyc)
    fb_rel = (cyc[ok] - optimum[ok]) / np.maximum(np.abs(optimum[ok]), 1e-9)
    rej = ~feas
    n_rej = max(1, int(rej.sum()))
    shares = {name: float(((reasons & bit) != 0)[rej].sum() / n_rej) for bit, name in REJECT_NAMES.items()}

    def q(a, f):
        return float(f(a)) if len(a) else float("nan")

    return {"coverage": float(covered.mean()), "p_B": float(1.0 - covered.mean()),
            "regret_median": q(reg, np.median), "regret_mean": q(reg, np.mean),
            "rel_regret_median": q(rel, np.median), "rel_regret_mean": q(rel, np.mean),
            "fb_rel_regret_mean": q(fb_rel, np.mean), "fb_rel_regret_median": q(fb_rel, np.median),
            "n_both_failed": int((~ok).sum()), "feasible_share": float(feas.mean()),
            "reasons": {k: v for k, v in shares.items() if v > 0}}


def coverage_rows(frames: CoverageFrames, samplers: list, ns: Sequence[int], seed: int = 0,
                  torch_device: str = "cpu", log=print) -> list:
    """One row per (sampler, N): {"sampler", "kind", "n", **score(...)}."""
    n_max = max(ns)
    fb = frames.grid(FALLBACK_N)
    fb_feas, fb_cost, _ = frames.evaluate(fb)
    fallback_cost = np.where(fb_feas, fb_cost, np.inf).min(1)
    rows = []
    for sp in samplers:
        t = time.time()
        per_n = {}
        if sp["kind"] == "grid":
            for n in ns:
                g = frames.grid(n)
                if g is not None:
                    per_n[n] = frames.evaluate(g)
        elif sp["kind"] == "mix":  # n - round(share n) CVAE samples and round(share n) uniform ones
            from warp_sp.planners.sparse import uniform_count
            fc, cc, rc = frames.evaluate(frames.cvae(sp["checkpoint"], n_max, sp["temperature"], seed, torch_device))
            fu, cu, ru = frames.evaluate(frames.uniform(n_max, seed))
            for n in ns:
                k = uniform_count(n, sp["share"])
                per_n[n] = tuple(np.concatenate([a[:, :n - k], b[:, :k]], 1)
                                 for a, b in ((fc, fu), (cc, cu), (rc, ru)))
        else:
            x = (frames.uniform(n_max, seed) if sp["kind"] == "uniform"
                 else frames.cvae(sp["checkpoint"], n_max, sp["temperature"], seed, torch_device))
            feas, cost, reasons = frames.evaluate(x)
            per_n = {n: (feas[:, :n], cost[:, :n], reasons[:, :n]) for n in ns}
            if sp["kind"] == "cvae":  # the spread of the samples, per axis, against the labels' set
                sd = x[:, :min(n_max, 64)].std(1).mean(0)
                sp = dict(sp, sample_std=[float(v) for v in sd])
        for n in ns:
            if n not in per_n:
                continue
            r = score(*per_n[n], frames.optimum, fallback_cost)
            rows.append({"sampler": sp["name"], "kind": sp["kind"], "n": int(n), **r,
                         **({"temperature": sp["temperature"], "checkpoint": sp["checkpoint"],
                             "sample_std": sp.get("sample_std")} if sp["kind"] in ("cvae", "mix") else {}),
                         **({"uniform_share": sp["share"]} if sp["kind"] == "mix" else {})})
        log(f"  {sp['name']}: {time.time() - t:.1f} s")
    return rows


def markdown(rows: list, ns: Sequence[int]) -> str:
    """The coverage / regret table: one line per sampler, coverage@N and median relative regret@N."""
    names = list(dict.fromkeys(r["sampler"] for r in rows))
    by = {(r["sampler"], r["n"]): r for r in rows}
    head = ("| sampler | " + " | ".join(f"cov@{n}" for n in ns) + " | "
            + " | ".join(f"regret@{n}" for n in ns) + " | cycle regret@64 (with FOP-125 fallback) |")
    lines = [head, "|" + "---|" * (2 * len(ns) + 2)]
    for nm in names:
        cov = [f"{100 * by[(nm, n)]['coverage']:.1f} %" if (nm, n) in by else "–" for n in ns]
        reg = [f"{100 * by[(nm, n)]['rel_regret_median']:.2f} %" if (nm, n) in by else "–" for n in ns]
        fb = by.get((nm, 64))
        lines.append(f"| {nm} | " + " | ".join(cov) + " | " + " | ".join(reg) + " | "
                     + (f"{100 * fb['fb_rel_regret_mean']:.2f} %" if fb else "–") + " |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m training.coverage", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="Metrics: coverage@N, regret@N, fb_regret@N, reasons (see the module docstring).")
    ap.add_argument("--data", required=True, metavar="DIR", help="dataset folder with a val split and problems/")
    ap.add_argument("--samplers", default="uniform,grid,cvae:warp_sp/assets/sp_default.pt",
                    help="comma-separated: uniform, grid, cvae:CKPT[@TAU] (default: uniform, grid, the bundled CVAE)")
    ap.add_argument("--n", default=",".join(map(str, DEFAULT_N)), help="sample counts (default: 1,8,16,64,125)")
    ap.add_argument("--frames", type=int, default=4000, help="val cycles, evenly spread (0: all; default 4000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2, help="torch / OpenCV / evaluator CPU threads (default 2)")
    ap.add_argument("--device", default="cpu", help="Warp evaluator device (default cpu)")
    ap.add_argument("--torch-device", default="cpu", help="CVAE device (default cpu)")
    ap.add_argument("--out", default=None, metavar="FILE.json", help="write the rows and the set-up as JSON")
    ap.add_argument("--markdown", default=None, metavar="FILE.md", help="write the table as Markdown")
    return ap


def _main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        ns = sorted({int(v) for v in args.n.split(",") if v.strip()})
    except ValueError:
        ap.error(f"argument --n: expected comma-separated ints, got {args.n!r}")
    if not ns or ns[0] < 1:
        ap.error("argument --n: every N must be >= 1")
    if args.frames < 0:
        ap.error("argument --frames: must be >= 0")
    try:
        samplers = [parse_sampler(s) for s in args.samplers.split(",") if s.strip()]
    except ValueError as e:
        ap.error(f"argument --samplers: {e}")
    for sp in samplers:
        if sp["kind"] == "cvae" and not os.path.isfile(sp["checkpoint"]):
            ap.error(f"argument --samplers: no such checkpoint: {sp['checkpoint']}")
    from warp_sp.app.cli import init_warp_quietly
    from warp_sp.core.runtime import set_threads
    threads = set_threads(args.threads)
    init_warp_quietly()
    t0 = time.time()
    frames = CoverageFrames(args.data, None if args.frames == 0 else args.frames, args.device, args.threads)
    print(f"coverage: {len(frames)} val cycles of {args.data} ({frames.n_label_infeasible} whose label is "
          f"infeasible on the rebuilt problem left out), set up in {time.time() - t0:.1f} s", flush=True)
    if frames.recorded_optimum is not None:
        d = np.abs(frames.optimum - frames.recorded_optimum) / np.maximum(np.abs(frames.recorded_optimum), 1e-9)
        print(f"  the rebuilt problems price the labels as recorded: median |rel. diff| {np.median(d):.1e}, "
              f"max {np.max(d):.1e}", flush=True)
    rows = coverage_rows(frames, samplers, ns, args.seed, args.torch_device)
    table = markdown(rows, ns)
    print(table)
    from warp_sp.app.provenance import git_commit
    meta = {"what": "offline coverage / regret of samplers on recorded dense-expert cycles (training.coverage)",
            "data": args.data, "n_frames": len(frames), "n_label_infeasible": frames.n_label_infeasible,
            "n_scenarios": int(len(np.unique(frames.scenarios))), "ns": ns, "seed": args.seed,
            "threads": threads, "device": args.device, "code_commit": git_commit(),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "command": ["python", "-m", "training.coverage"] + list(argv if argv is not None else sys.argv[1:]),
            "wall_s": time.time() - t0}
    if args.out:
        with open(args.out, "w") as f:
            json.dump({**meta, "rows": rows}, f, indent=2)
    if args.markdown:
        with open(args.markdown, "w") as f:
            f.write(table + "\n")
    return 0


def main(argv=None) -> int:
    from warp_sp.app.cli import run_main
    return run_main(_main, argv, prog="training.coverage")


if __name__ == "__main__":
    sys.exit(main())
