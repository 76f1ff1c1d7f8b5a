"""Train the Sparse Planner CVAE on an expert dataset folder (see training/dataset.py).

    python -m training.train --data DIR --out DIR [--epochs 30 --batch-size 256 --workers 14 --device cuda --amp]

Ablations (paper Sec. "CVAE Architecture": the gen term and the conditional prior), same data/seed:

    full       --ablation full        (prior conditional, gen_weight 1)   [default]
    no_gen     --ablation no_gen      (prior conditional, gen_weight 0)
    std_prior  --ablation std_prior   (prior standard N(0, I), gen_weight 1)

(--prior / --gen-weight given explicitly override the preset.)  Validation metrics per epoch: the
MSE of prior samples (``val_prior_mse``: one z ~ p(z|y) per validation example, squared error
summed over the 3 normalised dims, mean over examples; also per dimension in SI units,
``val_prior_mse_si`` = [m^2, (m/s)^2, s^2]) and, with ``--offline-val N``, the offline SP metrics
of training/offline_val.py on N val frames (``oval_pB``: share of frames where none of 64 prior
samples is feasible; ``oval_cost_ratio_median``: best-of-64 cost / the expert's).  best.pt is
selected on ``--select``: "auto" = the offline metrics (pB, then the cost ratio) when
--offline-val is given, else val_prior_mse.  --offline-val imports Warp; nothing else here does.

The dataset's sampling box and BEV settings (manifest.json) go into the model config, hence into
every checkpoint (the BEV contract: warp_sp.planners.sparse refuses a renderer with other settings).

Data loading: --workers N spawned worker processes render the BEVs (training.dataset.loader_kwargs;
forked workers can deadlock in OpenCV).

Smoke run (seconds, CPU or GPU; what tools/remote/train_gpu.sh runs first): --smoke (width 0.125,
batch 8, 2 epochs unless given), e.g. ``--smoke --data DIR --epochs 1 --max-train-batches 4
--max-val-batches 2 --device cuda --amp --workers 4``; it must print an "epoch 1/1" line.

Outputs in --out: last.pt (resume state: model, optimizer, step/epoch, RNG, best; written after every
epoch, every --save-every-min minutes mid-epoch and at the --max-minutes deadline), best.pt (fp32),
best_fp16.pt (deployment copy), history.jsonl (one JSON line per finished epoch), config.json,
summary.json.  Log: one flushed line per epoch with samples/s and the ETA, and (with --no-progress)
a progress line every --log-every-s seconds.

Wall-time budget (10-minute GPU calls): --max-minutes M stops before M minutes, keeping a reserve
for validation and checkpointing, saves last.pt (possibly mid-epoch: the data order of an epoch is a
seeded permutation, so --resume continues exactly at the next batch) and exits with status 0;
``summary["finished"]`` / the last printed line tells whether training is complete.  Chain calls with
``--resume`` (same --out) until finished.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import random
import sys
import time
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler

from training.dataset import ExpertDataset, loader_kwargs, make_synthetic_dataset
from warp_sp.planners.cvae import (CVAE, CVAEConfig, CheckpointError, count_parameters, denormalize_x,
                          load_checkpoint, load_resnet18_weights, save_checkpoint)
from warp_sp.core.runtime import set_threads

ABLATIONS = {"full": dict(prior="conditional", gen_weight=1.0),
             "no_gen": dict(prior="conditional", gen_weight=0.0),
             "std_prior": dict(prior="standard", gen_weight=1.0)}
TRAIN_STATE_VERSION = 1
_TERMS = ("loss", "rec", "kl", "gen")


# ----------------------------------------------------------------------------------------------
def build_arg_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m training.train", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--data", help="dataset folder (manifest.json, samples.npz, scenes/); with --smoke and no "
                                  "--data a synthetic one is written to OUT/smoke_data")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--lr", type=float, default=3e-4, help="AdamW peak learning rate (cosine decay per step)")
    p.add_argument("--min-lr-frac", type=float, default=0.01, help="final lr / peak lr")
    p.add_argument("--warmup-frac", type=float, default=0.02, help="linear lr warm-up, fraction of all steps")
    p.add_argument("--lr-horizon", choices=("epochs", "budget"), default="epochs",
                   help="what the cosine decay spans: all --epochs (default), or, with --max-minutes, whichever "
                        "ends first of the epochs and this call's time budget (a run cut by its budget then "
                        "still ends at the low learning rate; a resumed run decays the rest over its new budget)")
    p.add_argument("--weight-decay", type=float, default=0.01, help="AdamW decay (weights only, not norms/biases/pos)")
    p.add_argument("--grad-clip", type=float, default=1.0, help="max grad norm (0 = off)")
    p.add_argument("--workers", type=int, default=0, help="DataLoader workers (render BEVs)")
    p.add_argument("--bev-store", default=None, metavar="FILE",
                   help="pre-rendered BEV stacks of the dataset (python -m training.bev_store): read rows "
                        "instead of rendering (the same images; checked against samples.npz)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cpu | cuda | cuda:N")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0,
                   help="torch / OpenCV threads of the main process, set before workers start (0 = default)")
    p.add_argument("--width-mult", type=float, default=0.5, help="ResNet18 channel multiplier (0.5: fp16 ckpt ~6 MB)")
    p.add_argument("--n-blocks", type=int, default=1, help="attention blocks per stage")
    p.add_argument("--dropout", type=float, default=0.1)
    p.add_argument("--ablation", choices=sorted(ABLATIONS), default="full", help="preset of --prior/--gen-weight")
    p.add_argument("--ego-state", action="store_true",
                   help="condition on the ego Frenet state as one extra context token (beyond the paper)")
    p.add_argument("--prior", choices=["conditional", "standard", "pooled"], default=None,
                   help="override the preset's prior")
    p.add_argument("--gen-weight", type=float, default=None, help="override the preset's generative MSE weight")
    p.add_argument("--beta", type=float, default=1.0, help="KL weight")
    p.add_argument("--ego-v-target", action="store_true",
                   help="with --ego-state: the cycle's target speed as a 5th ego feature (ours)")
    p.add_argument("--kl-free-nats", type=float, default=0.0,
                   help="free nats of the posterior against posterior collapse (0 = the paper's ELBO; ours)")
    p.add_argument("--beta-warmup-epochs", type=float, default=0.0, help="linear KL warm-up 0 -> beta over E epochs")
    p.add_argument("--labels-per-scene", type=int, default=0, metavar="M",
                   help="train on M labels per BEV, drawn from the expert's near-optimal set that the recorder "
                        "keeps (top_ends / top_costs) with weights exp(-(c - c0) / (label_temp * c0)): the "
                        "distribution of good end states, not only the argmin (ours; 0 = the argmin, the paper)")
    p.add_argument("--label-temp", type=float, default=0.02,
                   help="relative cost temperature of the label weights (inf: uniform over the set)")
    p.add_argument("--gen-samples", type=int, default=1, metavar="S",
                   help="prior samples of the gen term, a set distance to the M labels with S or M > 1 "
                        "(CVAEConfig.gen_samples; ours; 1 = the paper's)")
    p.add_argument("--mirror", type=float, default=0.0, metavar="P",
                   help="mirror augmentation with probability P: the BEV flipped across the ego's axis, "
                        "d -> -d in the labels and the ego state (ours; 0 = off)")
    p.add_argument("--hard-weight", type=float, default=0.0, metavar="ALPHA",
                   help="draw the training cycles with weight clip((median n_feasible / n_feasible) ** ALPHA, 1, "
                        "--hard-weight-cap): more of the cycles whose dense grid has few feasible end states "
                        "(ours; 0 = a uniform permutation per epoch)")
    p.add_argument("--hard-weight-cap", type=float, default=20.0, help="largest draw weight of --hard-weight")
    p.add_argument("--select", default="auto",
                   choices=["auto", "offline", "val_prior_mse", "val_bestof_mse", "val_loss", "val_prior_mean_mse"],
                   help="validation metric (lower is better) that picks best.pt; auto = offline if --offline-val "
                        "else val_prior_mse; offline = (oval_pB, oval_cost_ratio_median)")
    p.add_argument("--val-best-of", type=int, default=16, metavar="K",
                   help="val_bestof_mse: per val example the smallest squared error of K prior samples (what SP "
                        "needs: one good sample among N); 0 = off")
    p.add_argument("--keep-epochs", action="store_true",
                   help="also keep every epoch's fp16 weights as epochs/epoch_NNN_fp16.pt, and those a time budget "
                        "ended with as epochs/final_fp16.pt (for a later offline selection: training.coverage)")
    p.add_argument("--offline-val", type=int, default=0, metavar="N_FRAMES",
                   help="offline SP metrics on N val frames per validation (needs Warp and DIR/problems/)")
    p.add_argument("--offline-val-samples", type=int, default=64, help="prior samples per offline-val frame")
    p.add_argument("--offline-val-device", default="cpu", help="Warp evaluator device of the offline validation")
    p.add_argument("--max-minutes", type=float, default=0.0, help="wall-time budget (0 = none); stop and checkpoint")
    p.add_argument("--reserve-s", type=float, default=None, help="seconds kept for val + checkpoint under "
                                                                 "--max-minutes (default: estimated)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt if it exists")
    p.add_argument("--smoke", action="store_true", help="tiny config (width 0.125, 2 epochs, batch 8) for CI")
    p.add_argument("--init-resnet", default=None, help="local torchvision resnet18 state dict (width 1 only)")
    p.add_argument("--init", default=None, metavar="CKPT",
                   help="start from the weights of a trained CVAE checkpoint (fine-tuning on a new dataset); its "
                        "architecture (width, blocks, prior, ego state) must be the one these arguments build, "
                        "its box and BEV settings those of --data; the optimiser and schedule start fresh")
    p.add_argument("--amp", action="store_true", help="autocast on CUDA (bf16 by default)")
    p.add_argument("--amp-dtype", choices=["bf16", "fp16"], default="bf16")
    p.add_argument("--channels-last", action="store_true", help="channels_last memory format for the backbone")
    p.add_argument("--compile", action="store_true", help="torch.compile the model (CUDA)")
    p.add_argument("--max-train-batches", type=int, default=0, help="cap batches per epoch (debug; 0 = all)")
    p.add_argument("--max-val-batches", type=int, default=0, help="cap validation batches (smoke runs; 0 = all)")
    p.add_argument("--save-every-min", type=float, default=5.0, help="also write last.pt mid-epoch this often (0 = off)")
    p.add_argument("--log-every-s", type=float, default=30.0, help="progress line interval with --no-progress (0 = off)")
    p.add_argument("--val-every", type=int, default=1, help="validate every k epochs (and at the last)")
    p.add_argument("--stop-after-steps", type=int, default=0,
                   help="debug/tests: behave as if the time budget ran out after N steps of this call")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bars (one line per epoch only)")
    return p


class EpochSampler(Sampler[int]):
    """Seeded order per epoch (seed, epoch); ``start`` skips the first indices (mid-epoch resume).

    Without ``weights`` a permutation; with them, n draws with replacement, each index with
    probability proportional to its weight (``hard_cycle_weights``)."""

    def __init__(self, n: int, seed: int, weights: np.ndarray | None = None) -> None:
        self.n, self.seed, self.epoch, self.start = int(n), int(seed), 0, 0
        self.weights = None if weights is None else torch.as_tensor(np.asarray(weights, np.float64))
        if self.weights is not None and (len(self.weights) != self.n or not bool((self.weights > 0).all())):
            raise ValueError(f"EpochSampler: need {self.n} positive weights")

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = int(epoch), int(start)

    def __iter__(self):
        g = torch.Generator().manual_seed(self.seed * 100_003 + self.epoch)
        if self.weights is None:
            order = torch.randperm(self.n, generator=g)
        else:
            order = torch.multinomial(self.weights, self.n, replacement=True, generator=g)
        return iter(order[self.start:].tolist())

    def __len__(self) -> int:
        return max(0, self.n - self.start)


def hard_cycle_weights(n_feasible: np.ndarray, alpha: float, cap: float = 20.0) -> np.ndarray:
    """Draw weights that favour the cycles whose dense grid has few feasible end states (ours).

    w = clip((median(n_f) / n_f) ** alpha, 1, cap): a cycle with the median feasible count or
    more keeps weight 1, one with 1/k of it gets k ** alpha, at most ``cap``.  These are the
    hard-braking cycles where SP's samples miss the small feasible set (docs/training.md).
    Cycles without a recorded count (n_f < 0) keep weight 1; alpha = 0 gives all ones."""
    nf = np.asarray(n_feasible, np.float64)
    if alpha < 0 or cap < 1:
        raise ValueError(f"hard_cycle_weights: alpha must be >= 0 and cap >= 1, got {alpha}, {cap}")
    known = nf >= 0
    if alpha == 0 or not known.any():
        return np.ones(len(nf))
    ref = max(1.0, float(np.median(nf[known])))
    w = np.where(known, (ref / np.maximum(nf, 1.0)) ** alpha, 1.0)
    return np.clip(w, 1.0, cap)


def _lr_at(step: int, total: int, peak: float, warmup: int, min_frac: float,
           progress: float | None = None) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine decay from ``peak`` to ``min_frac * peak``.

    The decay's position is the step fraction of ``total``, or ``progress`` (0..1, the share of a
    time budget spent, ``--lr-horizon budget``) where that is further along."""
    if warmup > 0 and step < warmup:
        return peak * (step + 1) / warmup
    t = min(1.0, (step - warmup) / max(1, total - warmup))
    if progress is not None:
        t = max(t, min(1.0, max(0.0, progress)))
    return peak * (min_frac + (1.0 - min_frac) * 0.5 * (1.0 + math.cos(math.pi * t)))


def _param_groups(model: torch.nn.Module, wd: float) -> list[dict]:
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if p.ndim >= 2 and not name.endswith(("_pos", "agg_query")):
            decay.append(p)
        else:
            no_decay.append(p)
    return [{"params": decay, "weight_decay": wd}, {"params": no_decay, "weight_decay": 0.0}]


def _rng_state() -> dict:
    st = {"torch": torch.get_rng_state(), "python": random.getstate(),
          "numpy": [np.random.get_state()[0], torch.from_numpy(np.random.get_state()[1].astype(np.int64)),
                    *np.random.get_state()[2:]]}
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def _set_rng_state(st: dict) -> None:
    torch.set_rng_state(st["torch"])
    random.setstate(tuple(st["python"][:1]) + (tuple(st["python"][1]),) + tuple(st["python"][2:]))
    n = st["numpy"]
    np.random.set_state((n[0], n[1].numpy().astype(np.uint32), *n[2:]))
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


def _log(msg: str) -> None:
    print(msg, flush=True)


# ----------------------------------------------------------------------------------------------
def unpack(batch, label_set: bool) -> tuple:
    """A loader batch -> (bev, x (B, 3), label set (B, K, 3) or None, its weights (B, K) or None,
    ego features or None), whatever the dataset's ``label_set`` / ``with_ego``."""
    bev, x = batch[0], batch[1]
    rest = list(batch[2:])
    xset = wset = None
    if label_set:
        xset, wset = rest[0], rest[1]
        rest = rest[2:]
    return bev, x, xset, wset, (rest[0] if rest else None)


def draw_labels(xset: torch.Tensor, wset: torch.Tensor, m: int, generator: torch.Generator) -> torch.Tensor:
    """M labels per sample (B, M, 3), drawn with replacement from its set (B, K, 3) by weight (B, K)."""
    idx = torch.multinomial(wset.float(), m, replacement=True, generator=generator)  # (B, M)
    return torch.gather(xset, 1, idx[..., None].expand(-1, -1, 3))


#: the ego features that change sign in the mirror image (``warp_sp.planners.cvae.ego_features``:
#: s_d, s_dd, d, d_d[, v_target]): the lateral offset and its rate
_MIRRORED_EGO = (2, 3)


def mirror(bev: torch.Tensor, x: torch.Tensor, ego, p: float, generator: torch.Generator) -> tuple:
    """Mirror augmentation: with probability p per sample, the scene reflected across the ego's
    longitudinal axis.  The BEV (ego heading up, its left on the image's left, the ego on the
    column boundary S / 2) flips its columns exactly; the labels' d (normalised over a box that is
    symmetric in d) and the ego's d and d_d change sign."""
    flip = torch.rand(bev.shape[0], generator=generator, device=bev.device) < p
    if not bool(flip.any()):
        return bev, x, ego
    bev = torch.where(flip.view(-1, 1, 1, 1), bev.flip(-1), bev)
    sign = torch.ones(x.shape[-1], device=x.device, dtype=x.dtype)
    sign[0] = -1.0
    fl = flip.view((-1,) + (1,) * (x.ndim - 1))
    x = torch.where(fl, x * sign, x)
    if ego is not None:
        es = torch.ones(ego.shape[-1], device=ego.device, dtype=ego.dtype)
        es[list(_MIRRORED_EGO)] = -1.0
        ego = torch.where(flip.view(-1, 1), ego * es, ego)
    return bev, x, ego


@torch.no_grad()
def evaluate(model: CVAE, loader: DataLoader, device: torch.device, autocast_kw: dict, seed: int,
             progress: bool = False, max_batches: int = 0, best_of: int = 0, label_set: bool = False) -> dict[str, Any]:
    """Validation: loss terms (beta_scale 1) and the MSE of prior samples / of the prior mean
    (over the first ``max_batches`` batches if > 0); with ``best_of`` K > 0 also
    ``val_bestof_mse``: the mean over examples of the smallest squared error (normalised, summed
    over the 3 dims) among K prior samples, the label-space proxy of "one of N samples is good"."""
    was = model.training
    model.eval()
    cfg = model.config
    g = torch.Generator(device=device).manual_seed(seed + 12345)
    sums = {k: 0.0 for k in ("loss", "rec", "kl", "gen", "prior_mean_mse")}
    bestof_sum = 0.0
    se_norm = torch.zeros(3, dtype=torch.float64)
    se_si = torch.zeros(3, dtype=torch.float64)
    n = 0
    it = loader
    if progress:
        from tqdm import tqdm
        it = tqdm(loader, desc="val", leave=False, mininterval=2.0, dynamic_ncols=True)
    for k, batch in enumerate(it):
        if max_batches > 0 and k >= max_batches:
            break
        bev, x, _, _, ego = unpack(batch, label_set)
        bev, x = bev.to(device, non_blocking=True), x.to(device, non_blocking=True)
        ego = ego.to(device, non_blocking=True) if ego is not None else None
        b = x.shape[0]
        with torch.autocast(**autocast_kw):
            ctx = model.encode_context(bev, ego)
            out = model.losses(ctx, x, beta_scale=1.0, generator=g)
            xm = model.decode(out["mu_p"], ctx).float()
            if best_of > 0:
                mu_p, lv_p = model.prior(ctx)
                eps = torch.randn((b, best_of, mu_p.shape[-1]), generator=g, device=mu_p.device, dtype=torch.float32)
                z = (mu_p.float()[:, None] + torch.exp(0.5 * lv_p.float())[:, None] * eps).reshape(b * best_of, -1)
                xk = model.decode(z, ctx.repeat_interleave(best_of, 0)).float().view(b, best_of, 3)
                bestof_sum += float(((xk - x[:, None].float()) ** 2).sum(-1).min(1).values.sum())
        xp = out["x_hat_p"].float()
        xp = xp[:, 0] if xp.ndim == 3 else xp  # gen_samples > 1: the first prior sample
        for k in ("loss", "rec", "kl", "gen"):
            sums[k] += float(out[k]) * b
        sums["prior_mean_mse"] += float(((xm - x) ** 2).sum(-1).sum())
        se_norm += ((xp - x) ** 2).sum(0).double().cpu()
        se_si += ((denormalize_x(xp, cfg) - denormalize_x(x, cfg)) ** 2).sum(0).double().cpu()
        n += b
    model.train(was)
    if n == 0:
        return {}
    res = {f"val_{k}": v / n for k, v in sums.items()}
    res["val_prior_mse"] = float(se_norm.sum() / n)
    if best_of > 0:
        res["val_bestof_mse"] = bestof_sum / n
        res["val_bestof_k"] = int(best_of)
    res["val_prior_mse_dims"] = (se_norm / n).tolist()
    res["val_prior_mse_si"] = (se_si / n).tolist()
    res["val_prior_rmse_si"] = (se_si / n).sqrt().tolist()
    res["val_n"] = n
    return res


def _save_last(out: str, raw: CVAE, opt, scaler, state: dict, args_d: dict) -> None:
    extra = {"train_state": {**state, "version": TRAIN_STATE_VERSION, "optimizer": opt.state_dict(),
                             "scaler": scaler.state_dict() if scaler is not None else None,
                             "rng": _rng_state(), "args": args_d}}
    save_checkpoint(os.path.join(out, "last.pt"), raw, raw.config, extra)


def _bev_contract(ds: ExpertDataset, c: int, s: int) -> dict:
    """The dataset's BEV settings as a full ``BevConfig.to_dict()`` (what the checkpoint carries),
    checked against the rendered image shape (C, S, S)."""
    bev = dict(ds.bev_config)
    try:
        from warp_sp.scenes.bev import BevConfig  # OpenCV; no Warp
        bev = BevConfig.from_dict(bev).to_dict()
    except ImportError:  # pragma: no cover - a synthetic-format dataset without OpenCV
        pass
    except ValueError as e:
        raise SystemExit(f"{ds.root}/manifest.json: bev_config is invalid: {e}") from None
    if bev.get("size_px", s) != s or bev.get("n_frames", c) != c:
        raise SystemExit(f"{ds.root}/manifest.json: bev_config says {bev.get('n_frames')} x {bev.get('size_px')} px, "
                         f"the scenes render {c} x {s} px")
    return bev


_INIT_FIELDS = ("in_channels", "image_size", "n_bev_tokens", "n_x_tokens", "token_dim", "latent_dim", "n_heads",
                "ffn_dim", "width_mult", "n_blocks", "prior", "ego_state", "ego_v_target", "box_lo", "box_hi", "bev")


def _init_from(model: CVAE, config: CVAEConfig, path: str) -> None:
    """--init: copy a trained checkpoint's weights into ``model`` (same architecture, box and BEV)."""
    try:
        src, cfg, _ = load_checkpoint(path)
    except (OSError, CheckpointError, RuntimeError, KeyError, ValueError) as e:
        raise SystemExit(f"error: --init {path}: {e}") from None
    a, b = cfg.to_dict(), config.to_dict()
    diff = [k for k in _INIT_FIELDS if a.get(k) != b.get(k)]
    if diff:
        raise SystemExit(f"error: --init {path}: the checkpoint's {', '.join(diff)} differ from what these arguments "
                         f"and --data give ({', '.join(f'{k}={a.get(k)!r} vs {b.get(k)!r}' for k in diff[:3])})")
    model.load_state_dict({k: v.float() for k, v in src.state_dict().items()})


def _fmt_min(seconds: float) -> str:
    return f"{seconds / 60:.1f} min" if math.isfinite(seconds) else "?"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = build_arg_parser().parse_args(argv)
    t_start = time.time()
    budget = args.max_minutes * 60.0 if args.max_minutes and args.max_minutes > 0 else math.inf
    if args.smoke:
        explicit = set(a.split("=")[0] for a in (argv if argv is not None else sys.argv[1:]) if a.startswith("--"))
        if "--width-mult" not in explicit:
            args.width_mult = 0.125
        if "--epochs" not in explicit:
            args.epochs = 2
        if "--batch-size" not in explicit:
            args.batch_size = 8
    for name in ("epochs", "batch_size", "workers", "offline_val", "max_train_batches", "max_val_batches"):
        v = getattr(args, name)
        if v < (1 if name in ("epochs", "batch_size") else 0):
            raise SystemExit(f"--{name.replace('_', '-')} must be >= {1 if name in ('epochs', 'batch_size') else 0}, got {v}")
    select = args.select if args.select != "auto" else ("offline" if args.offline_val > 0 else "val_prior_mse")
    if args.lr_horizon == "budget" and not math.isfinite(budget):
        raise SystemExit("--lr-horizon budget needs --max-minutes M > 0")
    if args.hard_weight < 0 or not args.hard_weight_cap >= 1:
        raise SystemExit("--hard-weight must be >= 0 and --hard-weight-cap >= 1")
    if args.labels_per_scene < 0 or args.gen_samples < 1 or not 0.0 <= args.mirror <= 1.0 or not args.label_temp > 0:
        raise SystemExit("--labels-per-scene must be >= 0, --gen-samples >= 1, --mirror in [0, 1], --label-temp > 0")
    if args.ego_v_target and not args.ego_state:
        raise SystemExit("--ego-v-target needs --ego-state")
    if select == "val_bestof_mse" and args.val_best_of <= 0:
        raise SystemExit("--select val_bestof_mse needs --val-best-of K > 0")
    if select == "offline" and args.offline_val <= 0:
        raise SystemExit("--select offline needs --offline-val N_FRAMES")
    os.makedirs(args.out, exist_ok=True)
    if args.data is None:
        if not args.smoke:
            raise SystemExit("--data is required (or --smoke for a synthetic dataset)")
        args.data = os.path.join(args.out, "smoke_data")
        if not os.path.isfile(os.path.join(args.data, "samples.npz")):
            make_synthetic_dataset(args.data, n_scenes=4, n_samples=48, seed=args.seed, image_size=64)
    preset = dict(ABLATIONS[args.ablation])
    if args.prior is not None:
        preset["prior"] = args.prior
    if args.gen_weight is not None:
        preset["gen_weight"] = args.gen_weight
    if args.offline_val > 0 and str(args.offline_val_device).startswith("cuda"):
        # Warp's CUDA start before torch's: with Warp 1.5.1 and torch 2.11 (CUDA 13) on the device
        # machine, Warp's cuda_init failed (cuDeviceGetUuid entry point) once torch held the GPU.
        from warp_sp.core.evaluator import init_warp  # imports Warp, only for the offline validation
        init_warp()
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda but CUDA is not available")
    threads = set_threads(args.threads) if args.threads > 0 else {"torch_threads": torch.get_num_threads()}
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True

    # -- model / resume ------------------------------------------------------------------------
    last_path = os.path.join(args.out, "last.pt")
    resume_state = None
    if args.resume and os.path.isfile(last_path):
        model, config, extra = load_checkpoint(last_path, "cpu")
        resume_state = extra.get("train_state")
        if not resume_state or resume_state.get("version") != TRAIN_STATE_VERSION:
            raise CheckpointError(f"{last_path}: no compatible train_state for --resume")
        _log(f"resuming from {last_path}: epoch {resume_state['epoch']} step {resume_state['step_in_epoch']}")
    elif args.resume:
        _log(f"--resume: no {last_path} yet, starting fresh")
    render_fn = None
    if args.bev_store:
        from training.bev_store import BevStore, BevStoreError
        try:
            render_fn = BevStore(args.bev_store, args.data)
        except BevStoreError as e:
            raise SystemExit(f"error: --bev-store: {e}") from None
        _log(f"BEV store {args.bev_store}: {render_fn.meta['n']} stacks {tuple(render_fn.meta['shape'])}")
    train_ds = ExpertDataset(args.data, "train", render_fn=render_fn)
    if len(train_ds) == 0:
        raise SystemExit(f"{args.data}: the train split is empty")
    c, s, s2 = train_ds.image_shape
    if s != s2:
        raise SystemExit(f"{args.data}: BEVs must be square, got {(c, s, s2)}")
    bev = _bev_contract(train_ds, c, s)
    box_lo, box_hi = tuple(map(float, train_ds.box_lo)), tuple(map(float, train_ds.box_hi))
    if resume_state is None:
        config = CVAEConfig(in_channels=c, image_size=s, n_bev_tokens=(s // 32) ** 2, width_mult=args.width_mult,
                            n_blocks=args.n_blocks, dropout=args.dropout, prior=preset["prior"],
                            gen_weight=preset["gen_weight"], beta=args.beta, ego_state=args.ego_state,
                            kl_free_nats=args.kl_free_nats, ego_v_target=args.ego_v_target, box_lo=box_lo, box_hi=box_hi, bev=bev,
                            gen_samples=args.gen_samples)
        model = CVAE(config)
        if args.init_resnet:
            load_resnet18_weights(model, args.init_resnet)
            _log(f"backbone initialised from {args.init_resnet}")
        if args.init:
            _init_from(model, config, args.init)
            _log(f"weights initialised from {args.init}")
    else:
        if (config.in_channels, config.image_size) != (c, s):
            raise CheckpointError(f"{last_path}: model expects {config.in_channels}x{config.image_size}^2 BEVs, "
                                  f"the dataset gives {c}x{s}^2")
        if config.bev and config.bev_dict != bev:
            raise CheckpointError(f"{last_path}: trained on other BEV settings than {args.data}/manifest.json gives")
        if (config.box_lo, config.box_hi) != (box_lo, box_hi):
            raise CheckpointError(f"{last_path}: sampling box {config.box_lo}..{config.box_hi} differs from the "
                                  f"dataset's {box_lo}..{box_hi}")
        model.train()
    label_set = args.labels_per_scene > 0
    train_ds = ExpertDataset(args.data, "train", render_fn=render_fn, box_lo=config.box_lo, box_hi=config.box_hi,
                             with_ego=config.ego_state, with_v_target=config.ego_v_target, label_set=label_set,
                             label_temp=args.label_temp)
    val_ds = ExpertDataset(args.data, "val", render_fn=render_fn, box_lo=config.box_lo, box_hi=config.box_hi,
                           with_ego=config.ego_state, with_v_target=config.ego_v_target, label_set=label_set,
                           label_temp=args.label_temp)
    if label_set and train_ds.set_norm.shape[1] == 1:
        _log(f"--labels-per-scene {args.labels_per_scene}: {args.data} has no recorded label sets (recorder "
             f"--labels K); every draw is the argmin")
    raw = model.to(device)
    if args.channels_last:
        raw = raw.to(memory_format=torch.channels_last)
    raw.train()
    fwd = torch.compile(raw) if args.compile else raw
    n_params = count_parameters(raw)
    args_d = {k: v for k, v in vars(args).items()}
    oval = None
    if args.offline_val > 0:
        from training.offline_val import OfflineValidator, selection_key  # imports Warp
        t = time.time()
        oval = OfflineValidator(args.data, args.offline_val, args.offline_val_samples, seed=args.seed,
                                with_ego=config.ego_state, eval_device=args.offline_val_device,
                                cpu_threads=max(1, args.threads))
        _log(f"offline validation: {oval.n_frames} val frames x {args.offline_val_samples} prior samples on "
             f"{oval.eval_device} (set up in {time.time() - t:.1f} s)")
    with open(os.path.join(args.out, "config.json"), "w") as f:
        json.dump({"model": config.to_dict(), "args": args_d, "n_params": n_params, "select": select,
                   "threads": threads, "n_train": len(train_ds), "n_val": len(val_ds)}, f, indent=2)
    _log(f"CVAE {n_params / 1e6:.2f} M params | prior={config.prior} gen_weight={config.gen_weight} "
         f"beta={config.beta} width={config.width_mult}{' ego' if config.ego_state else ''}{'+v_target' if config.ego_v_target else ''}"
         f"{f' free_nats={config.kl_free_nats:g}' if config.kl_free_nats > 0 else ''} | "
         f"train {len(train_ds)} val {len(val_ds)} | {device} | workers {args.workers} | select {select}")

    # -- data ----------------------------------------------------------------------------------
    weights = None
    if args.hard_weight > 0:
        if (train_ds.n_feasible < 0).all():
            raise SystemExit(f"--hard-weight: {args.data} records no n_feasible per cycle (a recorder from 2026-12-23 on)")
        weights = hard_cycle_weights(train_ds.n_feasible, args.hard_weight, args.hard_weight_cap)
        _log(f"hard-cycle weights: alpha {args.hard_weight:g}, cap {args.hard_weight_cap:g}: "
             f"{(weights > 1).mean():.1%} of the cycles above 1, mean {weights.mean():.2f}")
    sampler = EpochSampler(len(train_ds), args.seed, weights)
    lk = dict(loader_kwargs(args.workers), pin_memory=device.type == "cuda")
    # own generator: creating a loader iterator must not consume the global RNG (exact --resume)
    train_loader = DataLoader(train_ds, batch_size=args.batch_size, sampler=sampler, drop_last=False,
                              generator=torch.Generator().manual_seed(args.seed), **lk)
    val_loader = DataLoader(val_ds, batch_size=args.batch_size, shuffle=False,
                            generator=torch.Generator().manual_seed(args.seed + 1), **lk) if len(val_ds) else None
    full_batches = math.ceil(len(train_ds) / args.batch_size)
    batches_per_epoch = min(full_batches, args.max_train_batches) if args.max_train_batches > 0 else full_batches
    total_steps = batches_per_epoch * args.epochs
    warmup = int(round(args.warmup_frac * total_steps))

    aug_gen = torch.Generator(device=device).manual_seed(args.seed + 4242)  # label draws and mirroring

    # -- optimiser -----------------------------------------------------------------------------
    opt = torch.optim.AdamW(_param_groups(raw, args.weight_decay), lr=args.lr, betas=(0.9, 0.999))
    use_amp = bool(args.amp and device.type == "cuda")
    amp_dtype = torch.bfloat16 if args.amp_dtype == "bf16" else torch.float16
    autocast_kw = dict(device_type=device.type, dtype=amp_dtype, enabled=use_amp)
    scaler = torch.amp.GradScaler("cuda") if use_amp and amp_dtype == torch.float16 else None

    state = {"epoch": 0, "step_in_epoch": 0, "global_step": 0, "best": math.inf, "best_epoch": -1,
             "best_key": None, "sums": {}, "count": 0, "lr_progress": None}
    if resume_state is not None:
        opt.load_state_dict(resume_state["optimizer"])
        if scaler is not None and resume_state.get("scaler"):
            scaler.load_state_dict(resume_state["scaler"])
        for k in state:
            state[k] = resume_state.get(k, state[k])
        if state["best_key"] is None and math.isfinite(state["best"]):  # last.pt of an older version
            state["best_key"] = [state["best"]]
        _set_rng_state(resume_state["rng"])
    # --lr-horizon budget: the decay runs over this call's budget (less a margin for the last
    # validation and save), from where a resumed run left it
    time_horizon = args.lr_horizon == "budget" and math.isfinite(budget)
    p0 = float(state["lr_progress"] or 0.0)
    lr_span = max(1.0, 0.92 * budget - (time.time() - t_start))
    history_path = os.path.join(args.out, "history.jsonl")
    if resume_state is None and os.path.exists(history_path):
        os.remove(history_path)

    progress = not args.no_progress
    if progress:
        from tqdm import tqdm
    timing = {"mean_step": 0.0, "epoch_s": []}  # wall seconds per train step (at host syncs) / per epoch
    last_val_s: float | None = None
    stopped = False
    steps_this_call = 0
    last_save = last_log = time.time()

    def reserve() -> float:
        if args.reserve_s is not None:
            return args.reserve_s
        mean_step = timing["mean_step"]
        n_val_batches = len(val_loader) if val_loader is not None else 0
        if args.max_val_batches > 0:
            n_val_batches = min(n_val_batches, args.max_val_batches)
        est_val = last_val_s if last_val_s is not None else 0.6 * n_val_batches * mean_step
        return 1.3 * est_val + 3.0 * mean_step + 10.0

    def eta_s(epoch: int, bi: int) -> float:
        """Seconds left for the run: this epoch's remaining steps, then whole epochs."""
        if timing["epoch_s"]:
            per_epoch = float(np.mean(timing["epoch_s"]))
        elif timing["mean_step"] > 0:
            per_epoch = timing["mean_step"] * batches_per_epoch * 1.15
        else:
            return math.inf
        rest = timing["mean_step"] * max(0, batches_per_epoch - bi) if timing["mean_step"] > 0 else 0.0
        return rest + per_epoch * max(0, args.epochs - epoch - 1)

    def flush(acc: torch.Tensor, last: torch.Tensor, epoch: int, bi: int, bar, lr: float) -> None:
        """Move the accumulated loss sums to the host (one sync per 25 steps); fail on NaN/inf."""
        sums, lastv = acc.tolist(), last.tolist()
        if not all(math.isfinite(v) for v in sums):
            raise FloatingPointError(f"non-finite loss by epoch {epoch + 1} step {bi + 1}: "
                                     + ", ".join(f"{k} {v}" for k, v in zip(_TERMS, lastv)))
        for k, v in zip(_TERMS, sums):
            state["sums"][k] = state["sums"].get(k, 0.0) + v
        if bar is not None:
            bar.set_postfix(loss=f"{lastv[0]:.3f}", rec=f"{lastv[1]:.3f}", kl=f"{lastv[2]:.2f}",
                            gen=f"{lastv[3]:.3f}", lr=f"{lr:.1e}", refresh=False)

    while state["epoch"] < args.epochs and not stopped:
        epoch = state["epoch"]
        start = state["step_in_epoch"]
        t_ep = time.time()
        if start < batches_per_epoch:
            sampler.set_epoch(epoch, start * args.batch_size)
            it = iter(train_loader)
            bar = tqdm(total=batches_per_epoch, initial=start, desc=f"epoch {epoch + 1}/{args.epochs}",
                       mininterval=2.0, dynamic_ncols=True) if progress else None
            acc = None
            for bi in range(start, batches_per_epoch):
                if time.time() - t_start + reserve() > budget or \
                        (args.stop_after_steps > 0 and steps_this_call >= args.stop_after_steps):
                    stopped = True
                    break
                try:
                    bev_b, x, xset, wset, ego = unpack(next(it), label_set)
                except StopIteration:
                    break
                if bi == start:  # the step rate is timed from the first batch: not the loader's start-up
                    t_first = time.time()
                gs = state["global_step"]
                if time_horizon:
                    state["lr_progress"] = p0 + (1.0 - p0) * (time.time() - t_start) / lr_span
                lr = _lr_at(gs, total_steps, args.lr, warmup, args.min_lr_frac, state["lr_progress"])
                for pg in opt.param_groups:
                    pg["lr"] = lr
                frac = epoch + bi / batches_per_epoch
                beta_scale = min(1.0, frac / args.beta_warmup_epochs) if args.beta_warmup_epochs > 0 else 1.0
                bev_b = bev_b.to(device, non_blocking=True)
                x = x.to(device, non_blocking=True)
                ego = ego.to(device, non_blocking=True) if ego is not None else None
                if label_set:  # M labels per BEV from its near-optimal set
                    x = draw_labels(xset.to(device, non_blocking=True), wset.to(device, non_blocking=True),
                                    args.labels_per_scene, aug_gen)
                if args.mirror > 0:
                    bev_b, x, ego = mirror(bev_b, x, ego, args.mirror, aug_gen)
                with torch.autocast(**autocast_kw):
                    out = fwd(bev_b, x, beta_scale=torch.tensor(beta_scale, device=device) if args.compile else beta_scale,
                              ego=ego)
                loss = out["loss"]
                opt.zero_grad(set_to_none=True)
                if scaler is not None:
                    scaler.scale(loss).backward()
                    scaler.unscale_(opt)
                else:
                    loss.backward()
                if args.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(raw.parameters(), args.grad_clip)
                if scaler is not None:
                    scaler.step(opt)
                    scaler.update()
                else:
                    opt.step()
                b = x.shape[0]
                terms = torch.stack([out[k].detach().float() for k in _TERMS])  # no host sync here
                acc = terms * b if acc is None else acc + terms * b
                state["count"] += b
                state["global_step"] = gs + 1
                steps_this_call += 1
                state["step_in_epoch"] = bi + 1
                if (bi + 1) % 25 == 0 or bi + 1 == batches_per_epoch:
                    flush(acc, terms, epoch, bi, bar, lr)
                    acc = None
                    now = time.time()
                    if bi > start:  # a resumed epoch's first flush may come after 2 steps: 1 timed
                        timing["mean_step"] = (now - t_first) / (bi - start)
                    if not progress and args.log_every_s > 0 and now - last_log >= args.log_every_s \
                            and bi + 1 < batches_per_epoch:
                        last_log = now
                        _log(f"  epoch {epoch + 1}/{args.epochs} step {bi + 1}/{batches_per_epoch} | "
                             f"{args.batch_size / timing['mean_step']:.0f} samples/s | loss "
                             f"{state['sums']['loss'] / max(1, state['count']):.4f} | ETA {_fmt_min(eta_s(epoch, bi + 1))}")
                    if args.save_every_min > 0 and now - last_save >= 60.0 * args.save_every_min \
                            and bi + 1 < batches_per_epoch:
                        _save_last(args.out, raw, opt, scaler, state, args_d)
                        last_save = time.time()
                if bar is not None:
                    bar.update(1)
            if acc is not None:
                flush(acc, terms, epoch, bi, bar, lr)
                acc = None
            if bar is not None:
                bar.close()
            n_steps_ep = state["step_in_epoch"] - start
            train_time = time.time() - t_ep
            del it
        else:
            n_steps_ep, train_time = 0, 0.0
        if stopped:
            _save_last(args.out, raw, opt, scaler, state, args_d)
            if args.keep_epochs:  # the weights the budget ended with (with --lr-horizon budget: at the low rate)
                os.makedirs(os.path.join(args.out, "epochs"), exist_ok=True)
                save_checkpoint(os.path.join(args.out, "epochs", "final_fp16.pt"), raw, raw.config,
                                {"epoch": epoch + state["step_in_epoch"] / max(1, batches_per_epoch),
                                 "metric": select, "args": args_d, "stopped_on_budget": True}, fp16=True)
            rate = args.batch_size / timing["mean_step"] if timing["mean_step"] > 0 else float("nan")
            _log(f"time budget reached at epoch {epoch + 1} step {state['step_in_epoch']}/{batches_per_epoch} "
                 f"({(time.time() - t_start) / 60:.1f} min, {rate:.0f} samples/s): saved {last_path}; "
                 f"continue with --resume")
            break
        # -- end of epoch: validation, checkpoints, history ---------------------------------------
        cnt = max(1, state["count"])
        n_samples_ep = min(len(train_ds), n_steps_ep * args.batch_size)
        rec = {"epoch": epoch + 1, "global_step": state["global_step"],
               **{f"train_{k}": v / cnt for k, v in state["sums"].items()},
               "lr": opt.param_groups[0]["lr"], "train_time_s": train_time,
               "train_samples_per_s": n_samples_ep / train_time if train_time > 0 and n_samples_ep else None}
        do_val = val_loader is not None and ((epoch + 1) % max(1, args.val_every) == 0 or epoch + 1 == args.epochs)
        if do_val:
            tv = time.time()
            rec.update(evaluate(raw, val_loader, device, autocast_kw, args.seed, progress, args.max_val_batches,
                                best_of=args.val_best_of, label_set=label_set))
            if oval is not None:
                rec.update(oval(raw, device))
            last_val_s = time.time() - tv
            rec["val_time_s"] = last_val_s
        if select == "offline":
            key = selection_key(rec) if do_val else None
        else:
            metric = rec.get(select, rec.get("val_prior_mse")) if do_val else None
            if metric is None and val_loader is None:
                metric = rec["train_loss"]  # no val split: fall back to the train loss
            key = None if metric is None else (float(metric),)
        improved = key is not None and (state["best_key"] is None or list(key) < list(state["best_key"]))
        if improved:
            state["best"], state["best_key"], state["best_epoch"] = float(key[0]), list(key), epoch + 1
            meta = {"epoch": epoch + 1, "metric": select, "value": float(key[0]), "key": list(key), "record": rec,
                    "args": args_d}
            save_checkpoint(os.path.join(args.out, "best.pt"), raw, raw.config, meta)
            save_checkpoint(os.path.join(args.out, "best_fp16.pt"), raw, raw.config, meta, fp16=True)
        if args.keep_epochs:
            os.makedirs(os.path.join(args.out, "epochs"), exist_ok=True)
            save_checkpoint(os.path.join(args.out, "epochs", f"epoch_{epoch + 1:03d}_fp16.pt"), raw, raw.config,
                            {"epoch": epoch + 1, "metric": select, "record": rec, "args": args_d}, fp16=True)
        rec["best"] = state["best"]
        rec["best_epoch"] = state["best_epoch"]
        rec["elapsed_s"] = time.time() - t_start
        epoch_wall = time.time() - t_ep
        if n_steps_ep == batches_per_epoch:  # a whole epoch in this call: its wall time predicts the others
            timing["epoch_s"].append(epoch_wall)
        rec["epoch_wall_s"] = epoch_wall
        rec["eta_s"] = eta_s(epoch, batches_per_epoch) if epoch + 1 < args.epochs else 0.0
        with open(history_path, "a") as f:
            f.write(json.dumps(rec) + "\n")
        state.update(epoch=epoch + 1, step_in_epoch=0, sums={}, count=0)
        _save_last(args.out, raw, opt, scaler, state, args_d)
        last_save = time.time()
        msg = (f"epoch {epoch + 1}/{args.epochs} train loss {rec.get('train_loss', float('nan')):.4f} "
               f"(rec {rec.get('train_rec', float('nan')):.4f} kl {rec.get('train_kl', float('nan')):.3f} "
               f"gen {rec.get('train_gen', float('nan')):.4f})")
        if do_val:
            si = rec["val_prior_rmse_si"]
            msg += (f" | val loss {rec['val_loss']:.4f} prior-sample MSE {rec['val_prior_mse']:.4f} "
                    f"(RMSE d {si[0]:.3f} m, v {si[1]:.3f} m/s, T {si[2]:.3f} s) mean-MSE {rec['val_prior_mean_mse']:.4f}")
            if "val_bestof_mse" in rec:
                msg += f" best-of-{rec['val_bestof_k']} MSE {rec['val_bestof_mse']:.4f}"
            if oval is not None:
                msg += (f" | offline pB {rec['oval_pB']:.3f} cost/expert {rec['oval_cost_ratio_median']:.3f} "
                        f"({rec['oval_n_frames']} frames)")
        msg += f" | best {state['best']:.4f}@{state['best_epoch']}{' *' if improved else ''}"
        msg += f" | {epoch_wall:.0f}s"
        if rec["train_samples_per_s"]:
            msg += f", {rec['train_samples_per_s']:.0f} samples/s"
        msg += f" | ETA {_fmt_min(rec['eta_s'])}"
        _log(msg)

    finished = state["epoch"] >= args.epochs
    summary = {"finished": finished, "stopped_on_budget": stopped, "epoch": state["epoch"],
               "step_in_epoch": state["step_in_epoch"], "global_step": state["global_step"],
               "best": state["best"], "best_key": state["best_key"], "best_epoch": state["best_epoch"],
               "select": select, "out": args.out, "elapsed_s": time.time() - t_start, "n_params": n_params,
               "threads": threads}
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    _log(("FINISHED " if finished else "NOT FINISHED ") + json.dumps(summary))
    return summary


def cli(argv: list[str] | None = None) -> int:
    """``python -m training.train``: bad input ends with one line on stderr and status 2."""
    try:
        summary = main(argv)
    except (CheckpointError, FileNotFoundError, ValueError) as e:
        print(f"training.train: {e}", file=sys.stderr, flush=True)
        return 2
    return 0 if summary is not None else 1


if __name__ == "__main__":
    sys.exit(cli())
