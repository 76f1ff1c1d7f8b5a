"""The Sparse Planner CVAE: a BEV-conditioned sampler of Frenet end states x = (d, s_d, T).

Architecture (Sparse Planner paper, Sec. "CVAE Architecture"; method notes Sec. 2.3):

* **Tokenizer** -- a hand-written ResNet18 (torchvision parameter names, avgpool/fc removed,
  channel multiplier ``width_mult``) maps the uint8 BEV stack (B, 3, S, S) to its layer4 map
  (B, 512*width_mult, S/32, S/32); a 1x1 conv projects it to ``token_dim`` channels, giving
  ``n_bev_tokens = (S/32)^2`` tokens (64 for S = 256) plus a learned positional embedding.
* **x tokens** -- the normalised x (B, 3) -> Linear(3 -> 16*32) -> (B, 16, 32) + learned pos enc.
* **Attention block** -- residual multi-head cross-attention + LayerNorm, FFN 32->128->32
  residual + LayerNorm (post-norm), dropout 0.1; ``n_blocks`` blocks per stage.
* **Posterior** q(z|x,y): x tokens cross-attend to the BEV tokens -> mean over tokens ->
  Linear mu, Linear log sigma^2 (latent 64).
* **Prior** p(z|y): Linear mu_p, Linear log sigma^2_p on the flattened BEV context (64*32 -> 64)
  ("conditional"), on the mean-pooled 32-d context ("pooled" ablation), or N(0, I) ("standard").
* **Decoder** p(x|z,y): Linear(64 -> 16*32) -> 16 tokens + pos enc -> cross-attend BEV tokens ->
  a learned (1, 32) query cross-attends those 16 tokens -> Linear(32 -> 3) = normalised x_hat.

Loss (paper Eq. "loss"): L = |x_hat(z_q) - x|^2 + beta * KL(q || p) + gen_weight * |x_hat(z_p) - x|^2,
squared errors summed over the 3 normalised dims, everything averaged over the batch, with the
closed-form Gaussian KL.  ``beta_scale`` multiplies beta (KL warm-up).

Input normalisation: uint8 -> float / 255, then (v - BEV_MEAN) / BEV_STD per channel.  The BEV
(method notes Sec. 4) takes the values {0, .2, .4, .6, .8, 1}, mostly 0 (off-road) and 0.2
(lanelets); mean 0.2 and std 0.25 put it roughly at zero mean / unit scale.  The constants are
fixed (not learned, not stored in checkpoints) and identical for all three channels.

Normalisation of x: each axis maps [box_lo, box_hi] linearly onto [-1, 1]; defaults are the
project's sampling box (warp_sp.core.params.SAMPLING_BOX): d in [-1.7, 1.7] m, s_d in [0, 14] m/s,
T in [3, 5] s.

No network access anywhere: ``load_resnet18_weights`` only reads a local torchvision state dict.
"""
from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping, Optional

import torch
import torch.nn as nn

from warp_sp.core.params import SAMPLING_BOX

__all__ = [
    "BEV_MEAN", "BEV_STD", "CHECKPOINT_VERSION", "CVAE", "CVAEConfig", "CheckpointError",
    "ResNet18", "count_parameters", "denormalize_x", "gaussian_kl", "load_checkpoint",
    "load_resnet18_weights", "normalize_x", "save_checkpoint",
]

#: Bumped whenever the module structure (state-dict layout) or the checkpoint format changes.
CHECKPOINT_VERSION = 1

#: Per-channel input normalisation constants (applied after / 255), see module docstring.
BEV_MEAN = (0.2, 0.2, 0.2)
BEV_STD = (0.25, 0.25, 0.25)

_LOGVAR_MIN, _LOGVAR_MAX = -12.0, 8.0  # numerical guard on predicted log sigma^2

_PRIORS = ("conditional", "standard", "pooled")

_DEFAULT_LO = (float(SAMPLING_BOX.d_range[0]), float(SAMPLING_BOX.v_range[0]), float(SAMPLING_BOX.t_range[0]))
_DEFAULT_HI = (float(SAMPLING_BOX.d_range[1]), float(SAMPLING_BOX.v_range[1]), float(SAMPLING_BOX.t_range[1]))


class CheckpointError(RuntimeError):
    """A checkpoint file does not match the code (config fields, version or state dict)."""


# ----------------------------------------------------------------------------------------------
# Config
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CVAEConfig:
    """Hyper-parameters of the CVAE (all validated).

    width_mult: ResNet18 channel multiplier.  Stage widths are round(64, 128, 256, 512 x width_mult),
        e.g. 1.0 -> 64..512 (torchvision ResNet18, ~11.2 M backbone parameters), 0.5 -> 32..256,
        0.25 -> 16..128, 0.125 -> 8..64 (tests).  Layer4 has 512 * width_mult channels.
    image_size: BEV side in pixels (256 default; 64 / 128 / ... allowed, must be a multiple of 32);
        n_bev_tokens must equal (image_size / 32)^2 (64 for 256, 16 for 128, 4 for 64).
    prior: "conditional" (Linear heads on the flattened BEV context, the paper), "pooled"
        (Linear heads on the mean-pooled context, ablation), "standard" (fixed N(0, I), ablation).
    gen_weight: weight gamma of the generative MSE term |x_hat(z_p) - x|^2 (0 = ablation).
    beta: KL weight.  box_lo / box_hi: normalisation box of x (d [m], s_d [m/s], T [s]).
    kl_free_nats: free nats of the posterior (0 = the paper's ELBO).  Not in the paper: against the
        posterior collapse seen in training (KL ~0.02 nats, so the 64 prior samples decode to nearly one
        end state).  The KL is split by its gradient: KL(sg(q) || p) always trains the prior, and the
        posterior's part max(KL(q || sg(p)), kl_free_nats) leaves q free to carry up to kl_free_nats
        nats about x.  Above the threshold the gradient is exactly the ELBO's; the reported kl is the
        plain KL(q || p).
    ego_state: add the ego's Frenet start state (s_d, s_dd, d, d_d; scaled by EGO_SCALE) as one more
        context token (65 tokens).  Not in the paper: below ~4 m/s the ego moves less than a pixel
        per BEV frame, so the image barely shows the ego's speed, which the expert's label depends on.
    bev: the BEV settings the model was trained on (``warp_sp.scenes.bev.BevConfig.to_dict()``, copied
        from the dataset manifest), stored as sorted (field, value) pairs; a dict is accepted.
        Empty for checkpoints written before the BEV contract: they were trained on the default
        BevConfig at ``image_size`` px with ``in_channels`` frames (``warp_sp.planners.sparse.bev_config_of``).
        If given, its size_px / n_frames must equal image_size / in_channels.
    ego_v_target: with ego_state, the cycle's target speed v_target (the speed term's goal, which
        the goal timing changes per cycle) as a 5th ego feature.  Not in the paper: the expert's
        label depends on it and the BEV does not show it (a 28 m/s motorway target and a 13.5 m/s
        urban one look alike), so a model without it guesses the speed regime.
    gen_samples: S prior samples per example in the gen term, which becomes the symmetric set
        distance between the S decoded prior samples and the example's M labels (``CVAE.losses``
        with labels (B, M, 3)): 0.5 * (mean over labels of the squared error to the nearest sample
        + mean over samples of the squared error to the nearest label).  With S = M = 1 it is the
        paper's |x_hat(z_p) - x|^2.  Not in the paper: with several labels per scene (the expert's
        near-optimal set, ``warp_sp.planners.sampling.good_feasible``) the paper's term is smallest
        for a prior that decodes every sample to the labels' mean, the collapse it should prevent;
        the set distance is smallest for samples that cover the labels.
    """

    in_channels: int = 3
    image_size: int = 256
    width_mult: float = 1.0
    token_dim: int = 32
    n_bev_tokens: int = 64
    n_x_tokens: int = 16
    latent_dim: int = 64
    n_heads: int = 4
    n_blocks: int = 1
    ffn_dim: int = 128
    dropout: float = 0.1
    prior: str = "conditional"
    gen_weight: float = 1.0
    beta: float = 1.0
    box_lo: tuple[float, float, float] = _DEFAULT_LO
    box_hi: tuple[float, float, float] = _DEFAULT_HI
    ego_state: bool = False  # beyond the paper: the ego's Frenet state as one extra context token
    kl_free_nats: float = 0.0  # beyond the paper: free nats of the posterior (0 = plain ELBO)
    ego_v_target: bool = False  # beyond the paper: v_target as one more ego feature (needs ego_state)
    bev: tuple = ()  # BevConfig.to_dict() as sorted (field, value) pairs; () = legacy default
    gen_samples: int = 1  # beyond the paper: prior samples of the set-valued gen term (1 = the paper's)

    def __post_init__(self) -> None:
        def check(cond: bool, msg: str) -> None:
            if not cond:
                raise ValueError(f"CVAEConfig: {msg}")

        bev = self.bev
        if isinstance(bev, Mapping):
            bev = tuple(sorted(bev.items()))
        elif isinstance(bev, (list, tuple)):
            try:
                bev = tuple(sorted((str(k), v) for k, v in bev))
            except (TypeError, ValueError):
                check(False, f"bev must be a mapping or (field, value) pairs, got {self.bev!r}")
        else:
            check(False, f"bev must be a mapping or (field, value) pairs, got {type(bev).__name__}")
        check(all(isinstance(v, (int, float, str, bool)) for _, v in bev),
              f"bev values must be plain numbers / strings, got {dict(bev)!r}")
        object.__setattr__(self, "bev", bev)
        bd = dict(bev)
        if "size_px" in bd:
            check(bd["size_px"] == self.image_size, f"bev size_px {bd['size_px']} != image_size {self.image_size}")
        if "n_frames" in bd:
            check(bd["n_frames"] == self.in_channels, f"bev n_frames {bd['n_frames']} != in_channels {self.in_channels}")

        def is_int(v: Any) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        def is_num(v: Any) -> bool:
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        for name in ("in_channels", "image_size", "token_dim", "n_bev_tokens", "n_x_tokens",
                     "latent_dim", "n_heads", "n_blocks", "ffn_dim"):
            v = getattr(self, name)
            check(is_int(v) and v >= 1, f"{name} must be an int >= 1, got {v!r}")
        check(self.image_size % 32 == 0, f"image_size must be a multiple of 32, got {self.image_size}")
        side = self.image_size // 32
        check(self.n_bev_tokens == side * side,
              f"n_bev_tokens must be (image_size/32)^2 = {side * side} for image_size {self.image_size}, "
              f"got {self.n_bev_tokens}")
        check(self.token_dim % self.n_heads == 0,
              f"token_dim ({self.token_dim}) must be divisible by n_heads ({self.n_heads})")
        check(is_num(self.width_mult) and self.width_mult > 0, f"width_mult must be > 0, got {self.width_mult!r}")
        check(round(64 * self.width_mult) >= 1, f"width_mult {self.width_mult} gives < 1 channel in layer1")
        check(is_num(self.dropout) and 0.0 <= self.dropout < 1.0, f"dropout must be in [0, 1), got {self.dropout!r}")
        check(self.prior in _PRIORS, f"prior must be one of {_PRIORS}, got {self.prior!r}")
        check(is_num(self.gen_weight) and self.gen_weight >= 0, f"gen_weight must be >= 0, got {self.gen_weight!r}")
        check(is_num(self.beta) and self.beta >= 0, f"beta must be >= 0, got {self.beta!r}")
        check(is_num(self.kl_free_nats) and self.kl_free_nats >= 0,
              f"kl_free_nats must be >= 0, got {self.kl_free_nats!r}")
        check(isinstance(self.ego_v_target, bool), f"ego_v_target must be a bool, got {self.ego_v_target!r}")
        check(is_int(self.gen_samples) and self.gen_samples >= 1,
              f"gen_samples must be an int >= 1, got {self.gen_samples!r}")
        check(self.ego_state or not self.ego_v_target, "ego_v_target needs ego_state")
        for name in ("box_lo", "box_hi"):
            v = getattr(self, name)
            check(isinstance(v, tuple) and len(v) == 3 and all(is_num(e) for e in v),
                  f"{name} must be a tuple of 3 finite numbers, got {v!r}")
        check(all(lo < hi for lo, hi in zip(self.box_lo, self.box_hi)),
              f"box_lo must be < box_hi per axis, got {self.box_lo} / {self.box_hi}")

    @property
    def stage_channels(self) -> tuple[int, int, int, int]:
        """Output channels of layer1..layer4."""
        return tuple(max(1, int(round(c * self.width_mult))) for c in (64, 128, 256, 512))  # type: ignore

    @property
    def ego_dim(self) -> int:
        """Features of the ego-state token (``ego_input``): 4, plus v_target with ego_v_target; 0 without it."""
        return (len(EGO_SCALE) + int(self.ego_v_target)) if self.ego_state else 0

    @property
    def bev_grid(self) -> int:
        """Side of the layer4 map (8 for 256 px)."""
        return self.image_size // 32

    @property
    def bev_dict(self) -> dict[str, Any]:
        """The stored BEV settings as a dict ({} for a legacy checkpoint)."""
        return dict(self.bev)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["box_lo"] = list(self.box_lo)
        d["box_hi"] = list(self.box_hi)
        d["bev"] = dict(self.bev)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "CVAEConfig":
        """Strict: raises ValueError on unknown or missing fields."""
        if not isinstance(d, Mapping):
            raise ValueError(f"CVAEConfig.from_dict expects a mapping, got {type(d).__name__}")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        # fields added later, with the value that reproduces older checkpoints
        d = {**{k: v for k, v in _ADDED_FIELDS.items() if k not in d}, **dict(d)}
        missing = sorted(names - set(d))
        if unknown or missing:
            raise ValueError(f"CVAEConfig.from_dict: unknown fields {unknown}, missing fields {missing}")
        kw = dict(d)
        for name in ("box_lo", "box_hi"):
            v = kw[name]
            kw[name] = tuple(float(e) for e in v) if isinstance(v, (list, tuple)) else v
        return cls(**kw)

    def replace(self, **kw: Any) -> "CVAEConfig":
        d = self.to_dict()
        d.update(kw)
        if "image_size" in kw and "n_bev_tokens" not in kw:
            d["n_bev_tokens"] = (d["image_size"] // 32) ** 2
        return CVAEConfig.from_dict(d)


# ----------------------------------------------------------------------------------------------
# x normalisation
# ----------------------------------------------------------------------------------------------
def _box(config_or_lo: Any, hi: Any = None, like: torch.Tensor | None = None):
    if isinstance(config_or_lo, CVAEConfig):
        lo, hi = config_or_lo.box_lo, config_or_lo.box_hi
    elif config_or_lo is None:
        lo, hi = _DEFAULT_LO, _DEFAULT_HI
    else:
        lo = config_or_lo
    if like is not None:
        return (torch.as_tensor(lo, dtype=like.dtype, device=like.device),
                torch.as_tensor(hi, dtype=like.dtype, device=like.device))
    import numpy as np
    return np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)


def normalize_x(x, config: CVAEConfig | None = None):
    """(…, 3) x in SI units -> [-1, 1] per axis over the config's box.  Tensor or numpy in, same out."""
    if isinstance(x, torch.Tensor):
        lo, hi = _box(config, like=x)
        return 2.0 * (x - lo) / (hi - lo) - 1.0
    import numpy as np
    lo, hi = _box(config)
    return (2.0 * (np.asarray(x) - lo) / (hi - lo) - 1.0).astype(np.float32)


def denormalize_x(x_norm, config: CVAEConfig | None = None, clip: bool = False):
    """Inverse of normalize_x; clip=True clips the result to the box."""
    if isinstance(x_norm, torch.Tensor):
        lo, hi = _box(config, like=x_norm)
        x = lo + 0.5 * (x_norm + 1.0) * (hi - lo)
        return torch.maximum(torch.minimum(x, hi), lo) if clip else x
    import numpy as np
    lo, hi = _box(config)
    x = lo + 0.5 * (np.asarray(x_norm, dtype=np.float64) + 1.0) * (hi - lo)
    return np.clip(x, lo, hi) if clip else x


# ----------------------------------------------------------------------------------------------
# ResNet18 (torchvision parameter names)
# ----------------------------------------------------------------------------------------------
class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm2d(out_ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18(nn.Module):
    """torchvision.models.resnet18 without avgpool / fc, with a channel multiplier.

    Parameter names match torchvision (conv1, bn1, layer1..4.{0,1}.conv1/bn1/conv2/bn2/downsample.0/1),
    so a torchvision ImageNet state dict (minus fc.*) loads strictly when width_mult == 1.
    Returns the layer4 map (B, C4, S/32, S/32)."""

    def __init__(self, in_channels: int = 3, width_mult: float = 1.0) -> None:
        super().__init__()
        c1, c2, c3, c4 = (max(1, int(round(c * width_mult))) for c in (64, 128, 256, 512))
        self.out_channels = c4
        self.conv1 = nn.Conv2d(in_channels, c1, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(c1)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(c1, c1), BasicBlock(c1, c1))
        self.layer2 = nn.Sequential(BasicBlock(c1, c2, 2), BasicBlock(c2, c2))
        self.layer3 = nn.Sequential(BasicBlock(c2, c3, 2), BasicBlock(c3, c3))
        self.layer4 = nn.Sequential(BasicBlock(c3, c4, 2), BasicBlock(c4, c4))
        for m in self.modules():  # torchvision's init
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


def load_resnet18_weights(model: "CVAE", path: str | os.PathLike) -> None:
    """Load a local torchvision ResNet18 state dict (e.g. resnet18-f37072fd.pth) into model.backbone.

    Only for width_mult == 1 and in_channels == 3 (conv1 then matches the 3-frame stack).  Strict on
    the backbone keys; fc.* is ignored.  Raises CheckpointError with the offending keys otherwise.
    Never downloads anything."""
    path = os.fspath(path)
    cfg = model.config
    if cfg.width_mult != 1.0 or cfg.in_channels != 3:
        raise CheckpointError(f"{path}: ImageNet ResNet18 weights need width_mult == 1 and in_channels == 3, "
                              f"the model has width_mult={cfg.width_mult}, in_channels={cfg.in_channels}")
    if not os.path.isfile(path):
        raise CheckpointError(f"{path}: ResNet18 weight file not found")
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001
        raise CheckpointError(f"{path}: cannot read as a torch state dict ({e})") from e
    if isinstance(sd, Mapping) and "state_dict" in sd and isinstance(sd["state_dict"], Mapping):
        sd = sd["state_dict"]
    if not isinstance(sd, Mapping):
        raise CheckpointError(f"{path}: expected a state dict, got {type(sd).__name__}")
    sd = {k[len("module."):] if k.startswith("module.") else k: v for k, v in sd.items()}
    sd = {k: v for k, v in sd.items() if not k.startswith("fc.")}
    _check_state_dict(path, model.backbone, sd, what="ResNet18 backbone")
    model.backbone.load_state_dict(sd, strict=True)


# ----------------------------------------------------------------------------------------------
# Attention block
# ----------------------------------------------------------------------------------------------
class CrossAttentionBlock(nn.Module):
    """q <- LN(q + Drop(MHA(q, kv, kv))); q <- LN(q + Drop(FFN(q))).

    kv may have batch 1 while q has batch B (one scene, B queries): cross-attention treats every
    query token independently, so the B query sets are folded into one sequence of length B*L
    against the single key/value set -- exact, and the K/V projection runs once instead of B times."""

    def __init__(self, dim: int, n_heads: int, ffn_dim: int, dropout: float) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(dim, n_heads, dropout=dropout, batch_first=True)
        self.norm1 = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(ffn_dim, dim))
        self.norm2 = nn.LayerNorm(dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, q: torch.Tensor, kv: torch.Tensor) -> torch.Tensor:
        b, length, e = q.shape
        if kv.shape[0] == 1 and b > 1:
            qf = q.reshape(1, b * length, e)
            a = self.attn(qf, kv, kv, need_weights=False)[0].reshape(b, length, e)
        else:
            if kv.shape[0] != b:
                raise ValueError(f"kv batch {kv.shape[0]} must be 1 or equal the query batch {b}")
            a = self.attn(q, kv, kv, need_weights=False)[0]
        h = self.norm1(q + self.drop(a))
        return self.norm2(h + self.drop(self.ffn(h)))


class _Stage(nn.Module):
    def __init__(self, cfg: CVAEConfig) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(
            CrossAttentionBlock(cfg.token_dim, cfg.n_heads, cfg.ffn_dim, cfg.dropout) for _ in range(cfg.n_blocks))

    def forward(self, q: torch.Tensor, kv: torch.Tensor) -> torch.Tensor:
        for blk in self.blocks:
            q = blk(q, kv)
        return q


def gaussian_kl(mu_q: torch.Tensor, logvar_q: torch.Tensor, mu_p: torch.Tensor, logvar_p: torch.Tensor) -> torch.Tensor:
    """KL(N(mu_q, e^logvar_q) || N(mu_p, e^logvar_p)) summed over the last dim -> (B,)."""
    return 0.5 * (logvar_p - logvar_q + (logvar_q.exp() + (mu_q - mu_p) ** 2) / logvar_p.exp() - 1.0).sum(-1)


# ----------------------------------------------------------------------------------------------
# CVAE
# ----------------------------------------------------------------------------------------------
#: Config fields added after CHECKPOINT_VERSION 1, and the value older checkpoints imply.
_ADDED_FIELDS = {"ego_state": False, "bev": (), "kl_free_nats": 0.0, "ego_v_target": False, "gen_samples": 1}

#: Scale of the ego-state features (s_d [m/s], s_dd [m/s^2], d [m], d_d [m/s]) -> about unit range.
EGO_SCALE = (14.0, 3.0, 1.7, 1.0)
#: Scale of the optional 5th ego feature, v_target [m/s] (CVAEConfig.ego_v_target).
V_TARGET_SCALE = 14.0


def ego_features(frenet, v_target=None) -> torch.Tensor:
    """(B, 6) Frenet states [s, s_d, s_dd, d, d_d, d_dd] -> (B, 4) scaled ego features; with
    ``v_target`` ((B,) or a scalar [m/s]) -> (B, 5), v_target / V_TARGET_SCALE appended."""
    f = torch.as_tensor(frenet, dtype=torch.float32)
    f = f.reshape(-1, 6)[:, [1, 2, 3, 4]]
    f = f / torch.tensor(EGO_SCALE, dtype=torch.float32, device=f.device)
    if v_target is None:
        return f
    vt = torch.as_tensor(v_target, dtype=torch.float32, device=f.device).reshape(-1)
    if vt.numel() == 1:
        vt = vt.expand(f.shape[0])
    if vt.shape[0] != f.shape[0] or not bool(torch.isfinite(vt).all()):
        raise ValueError(f"ego_features: v_target must be {f.shape[0]} finite speeds, got {tuple(vt.shape)}")
    return torch.cat([f, (vt / V_TARGET_SCALE)[:, None]], 1)


def ego_input(config: "CVAEConfig", frenet, v_target=None) -> Optional[torch.Tensor]:
    """What ``encode_context`` takes as ``ego`` for a model of this config: None without
    ego_state, else ``ego_features(frenet[, v_target])``."""
    if not config.ego_state:
        return None
    if config.ego_v_target and v_target is None:
        raise ValueError("this CVAE is conditioned on v_target: pass the cycle's target speed")
    return ego_features(frenet, v_target if config.ego_v_target else None)


class CVAE(nn.Module):
    """The Sparse Planner CVAE.  See the module docstring; ``config`` fixes everything."""

    def __init__(self, config: CVAEConfig | None = None) -> None:
        super().__init__()
        cfg = config if config is not None else CVAEConfig()
        if not isinstance(cfg, CVAEConfig):
            raise TypeError(f"config must be a CVAEConfig, got {type(cfg).__name__}")
        self.config = cfg
        e, nt, nx, lat = cfg.token_dim, cfg.n_bev_tokens, cfg.n_x_tokens, cfg.latent_dim
        mean = BEV_MEAN if cfg.in_channels == 3 else (BEV_MEAN[0],) * cfg.in_channels
        std = BEV_STD if cfg.in_channels == 3 else (BEV_STD[0],) * cfg.in_channels
        self.register_buffer("bev_mean", torch.tensor(mean).view(1, -1, 1, 1), persistent=False)
        self.register_buffer("bev_std", torch.tensor(std).view(1, -1, 1, 1), persistent=False)
        self.register_buffer("box_lo", torch.tensor(cfg.box_lo, dtype=torch.float32), persistent=False)
        self.register_buffer("box_hi", torch.tensor(cfg.box_hi, dtype=torch.float32), persistent=False)
        # tokenizer
        self.backbone = ResNet18(cfg.in_channels, cfg.width_mult)
        self.bev_proj = nn.Conv2d(self.backbone.out_channels, e, 1)
        self.bev_pos = nn.Parameter(torch.randn(nt, e) * 0.02)
        if cfg.ego_state:
            self.ego_embed = nn.Linear(cfg.ego_dim, e)
        # posterior
        self.x_embed = nn.Linear(3, nx * e)
        self.x_pos = nn.Parameter(torch.randn(nx, e) * 0.02)
        self.enc_attn = _Stage(cfg)
        self.q_mu = nn.Linear(e, lat)
        self.q_logvar = nn.Linear(e, lat)
        # prior
        if cfg.prior != "standard":
            d_in = (nt + int(cfg.ego_state)) * e if cfg.prior == "conditional" else e
            self.p_mu = nn.Linear(d_in, lat)
            self.p_logvar = nn.Linear(d_in, lat)
        # decoder
        self.z_embed = nn.Linear(lat, nx * e)
        self.z_pos = nn.Parameter(torch.randn(nx, e) * 0.02)
        self.dec_attn = _Stage(cfg)
        self.agg_query = nn.Parameter(torch.randn(1, 1, e) * 0.02)
        self.agg_attn = _Stage(cfg)
        self.out = nn.Linear(e, 3)
        for lin in [self.q_logvar] + ([self.p_logvar] if cfg.prior != "standard" else []):
            nn.init.normal_(lin.weight, std=1e-3)  # start near unit variance
            nn.init.zeros_(lin.bias)

    # -- helpers --------------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return self.bev_pos.device

    def normalize_x(self, x: torch.Tensor) -> torch.Tensor:
        return 2.0 * (x - self.box_lo) / (self.box_hi - self.box_lo) - 1.0

    def denormalize_x(self, x_norm: torch.Tensor, clip: bool = False) -> torch.Tensor:
        x = self.box_lo + 0.5 * (x_norm + 1.0) * (self.box_hi - self.box_lo)
        return torch.maximum(torch.minimum(x, self.box_hi), self.box_lo) if clip else x

    def _check_bev(self, bev: torch.Tensor) -> None:
        c = self.config
        if bev.ndim != 4 or bev.shape[1:] != (c.in_channels, c.image_size, c.image_size):
            raise ValueError(f"BEV must be (B, {c.in_channels}, {c.image_size}, {c.image_size}), got {tuple(bev.shape)}")

    # -- parts ----------------------------------------------------------------------------------
    def encode_context(self, bev: torch.Tensor, ego: torch.Tensor | None = None) -> torch.Tensor:
        """uint8 (B, C, S, S) BEV -> context tokens (B, n_bev_tokens, token_dim).  A float input is
        taken as already scaled to [0, 1].  With config.ego_state, ``ego`` (B, 4) from
        ``ego_features`` is required and appended as one more token."""
        self._check_bev(bev)
        if self.config.ego_state:
            if ego is None:
                raise ValueError("this CVAE is conditioned on the ego state: pass ego=ego_features(frenet)")
            tok = self._bev_tokens(bev)
            e = self.ego_embed(ego.to(tok.device, tok.dtype).reshape(tok.shape[0], -1)).unsqueeze(1)
            return torch.cat([tok, e], 1)
        return self._bev_tokens(bev)

    def _bev_tokens(self, bev: torch.Tensor) -> torch.Tensor:
        bev = bev.to(self.device, non_blocking=True)
        v = bev.float() / 255.0 if bev.dtype == torch.uint8 else bev.float()
        v = (v - self.bev_mean) / self.bev_std
        if self.backbone.conv1.weight.is_contiguous(memory_format=torch.channels_last) and v.shape[1] > 1:
            v = v.contiguous(memory_format=torch.channels_last)  # model.to(memory_format=channels_last)
        f = self.bev_proj(self.backbone(v))  # (B, E, g, g)
        return f.flatten(2).transpose(1, 2) + self.bev_pos

    def prior(self, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """ctx (B, T, E) -> (mu_p, logvar_p), each (B, latent_dim)."""
        b = ctx.shape[0]
        if self.config.prior == "standard":
            z = ctx.new_zeros(b, self.config.latent_dim)
            return z, z
        h = ctx.reshape(b, -1) if self.config.prior == "conditional" else ctx.mean(1)
        return self.p_mu(h), self.p_logvar(h).clamp(_LOGVAR_MIN, _LOGVAR_MAX)

    def posterior(self, x_norm: torch.Tensor, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """normalised x (B, 3), ctx (B, T, E) -> (mu_q, logvar_q), each (B, latent_dim)."""
        b = x_norm.shape[0]
        tok = self.x_embed(x_norm.to(ctx.dtype)).view(b, self.config.n_x_tokens, self.config.token_dim) + self.x_pos
        h = self.enc_attn(tok, ctx).mean(1)
        return self.q_mu(h), self.q_logvar(h).clamp(_LOGVAR_MIN, _LOGVAR_MAX)

    def decode(self, z: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        """z (B, latent_dim), ctx (B or 1, T, E) -> normalised x_hat (B, 3).  With a batch-1 ctx all
        B latents are decoded against the same scene (K/V computed once)."""
        b = z.shape[0]
        tok = self.z_embed(z.to(ctx.dtype)).view(b, self.config.n_x_tokens, self.config.token_dim) + self.z_pos
        tok = self.dec_attn(tok, ctx)
        q = self.agg_query.expand(b, 1, -1)
        return self.out(self.agg_attn(q, tok)[:, 0])

    @staticmethod
    def reparameterize(mu: torch.Tensor, logvar: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
        return mu + torch.exp(0.5 * logvar) * eps

    # -- training -------------------------------------------------------------------------------
    def forward(self, bev: torch.Tensor, x_norm: torch.Tensor, beta_scale: float | torch.Tensor = 1.0,
                generator: torch.Generator | None = None, ego: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """bev uint8 (B, C, S, S), x_norm (B, 3) normalised labels ->
        dict(loss, rec, kl, gen, x_hat_q, x_hat_p, mu_q, logvar_q, mu_p, logvar_p).

        loss = rec + beta * beta_scale * kl_term + gen_weight * gen (scalars, batch means; fp32), where
        kl_term is the KL (config.kl_free_nats = 0) or its free-nats split (see CVAEConfig).
        x_hat_p decodes one z ~ p(z|y) per example (no gradient when gen_weight == 0)."""
        return self.losses(self.encode_context(bev, ego), x_norm, beta_scale, generator)

    def losses(self, ctx: torch.Tensor, x_norm: torch.Tensor, beta_scale: float | torch.Tensor = 1.0,
               generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """forward() after encode_context: the same dict from context tokens (B, T, E).

        x_norm: normalised labels (B, 3), or (B, M, 3) for M labels per scene (the expert's
        near-optimal set).  With M labels the ELBO terms (rec, KL) are averaged over the B * M
        (scene, label) pairs, each label with its own posterior sample against the scene's prior,
        and gen is the set distance of ``config.gen_samples`` prior samples to the M labels (see
        CVAEConfig.gen_samples).  x_hat_q is then (B, M, 3), x_hat_p (B, S, 3) with S > 1."""
        cfg = self.config
        x_norm = x_norm.to(ctx.device, non_blocking=True).float()
        multi = x_norm.ndim == 3
        b = ctx.shape[0]
        m = x_norm.shape[1] if multi else 1
        xs = x_norm.reshape(b * m, 3)
        ctx_m = ctx.repeat_interleave(m, 0) if m > 1 else ctx
        mu_q, lv_q = self.posterior(xs, ctx_m)
        mu_p, lv_p = self.prior(ctx)
        mu_pm, lv_pm = (mu_p.repeat_interleave(m, 0), lv_p.repeat_interleave(m, 0)) if m > 1 else (mu_p, lv_p)
        x_hat_q = self.decode(self.reparameterize(mu_q, lv_q, generator), ctx_m)
        S = cfg.gen_samples
        mu_s, lv_s, ctx_s = ((mu_p.repeat_interleave(S, 0), lv_p.repeat_interleave(S, 0), ctx.repeat_interleave(S, 0))
                             if S > 1 else (mu_p, lv_p, ctx))
        if cfg.gen_weight > 0:
            x_hat_p = self.decode(self.reparameterize(mu_s, lv_s, generator), ctx_s)
        else:
            with torch.no_grad():
                x_hat_p = self.decode(self.reparameterize(mu_s.detach(), lv_s.detach(), generator), ctx_s.detach())
        rec = ((x_hat_q.float() - xs) ** 2).sum(-1).mean()
        if S == 1 and m == 1:
            gen = ((x_hat_p.float() - xs) ** 2).sum(-1).mean()
        else:  # the symmetric set distance of the S samples and the M labels of each scene
            d2 = ((x_hat_p.float().view(b, S, 1, 3) - x_norm.view(b, 1, m, 3)) ** 2).sum(-1)  # (B, S, M)
            gen = 0.5 * (d2.min(1).values.mean() + d2.min(2).values.mean())
        kl = gaussian_kl(mu_q.float(), lv_q.float(), mu_pm.float(), lv_pm.float()).mean()
        if cfg.kl_free_nats > 0:
            # the same gradient as kl above the threshold; below it only the prior is pulled
            kl_prior = gaussian_kl(mu_q.detach().float(), lv_q.detach().float(), mu_pm.float(), lv_pm.float()).mean()
            kl_post = gaussian_kl(mu_q.float(), lv_q.float(), mu_pm.detach().float(), lv_pm.detach().float()).mean()
            kl_term = kl_prior + torch.clamp(kl_post, min=cfg.kl_free_nats) - kl_prior.detach()
        else:
            kl_term = kl
        bs = beta_scale if isinstance(beta_scale, torch.Tensor) else float(beta_scale)  # tensor: no recompiles
        loss = rec + (cfg.beta * bs) * kl_term + (cfg.gen_weight * gen if cfg.gen_weight > 0 else 0.0)
        if multi:
            x_hat_q = x_hat_q.view(b, m, 3)
        if S > 1:
            x_hat_p = x_hat_p.view(b, S, 3)
        return dict(loss=loss, rec=rec, kl=kl, gen=gen, x_hat_q=x_hat_q, x_hat_p=x_hat_p,
                    mu_q=mu_q, logvar_q=lv_q, mu_p=mu_p, logvar_p=lv_p)

    # -- inference ------------------------------------------------------------------------------
    @torch.inference_mode()
    def sample(self, bev_or_ctx: torch.Tensor, n: int, include_mean: bool = False,
               generator: torch.Generator | None = None, clip: bool = True,
               ego: torch.Tensor | None = None, temperature: float = 1.0) -> torch.Tensor:
        """n end states for ONE scene: z_i ~ p(z|y), x_i = f(z_i, y).

        bev_or_ctx: uint8 BEV (1, C, S, S) / (C, S, S), or a context from encode_context (1, T, E).
        The context is encoded once and shared by all n latents (one batched decode).
        include_mean=True makes row 0 the decode of the prior mean.  temperature scales the prior's
        standard deviation (z_i = mu_p + temperature * sigma_p * eps_i; 1 = the paper).  Returns (n, 3) float32 in SI units
        (d, s_d, T), clipped to the box (clip=True), on the model's device.  Runs in eval mode (the
        module's train/eval mode is restored afterwards)."""
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"n must be an int >= 1, got {n!r}")
        was_training = self.training
        self.eval()
        try:
            t = bev_or_ctx
            if t.ndim == 3 and t.dtype == torch.uint8:
                t = t.unsqueeze(0)
            if t.ndim == 4:
                ctx = self.encode_context(t, ego)
            elif t.ndim == 3:
                ctx = t.to(self.device)
            else:
                raise ValueError(f"expected a BEV (1, C, S, S) or a context (1, T, E), got {tuple(t.shape)}")
            if ctx.shape[0] != 1:
                raise ValueError(f"sample() takes one scene, got a batch of {ctx.shape[0]}")
            eps = torch.randn((n, self.config.latent_dim), generator=generator, device=ctx.device,
                              dtype=torch.float32)
            if temperature != 1.0:
                eps = eps * float(temperature)
            if include_mean:
                eps[0] = 0.0
            x = self.decode_prior(ctx, eps, clip=clip)
        finally:
            self.train(was_training)
        return x

    def decode_prior(self, ctx: torch.Tensor, eps: torch.Tensor, clip: bool = True) -> torch.Tensor:
        """The deterministic core of :meth:`sample`: z_i = mu_p + sigma_p * eps_i, x_i = f(z_i, y).

        ctx (1, T, E), eps (n, latent_dim) standard-normal noise -> (n, 3) float32 SI units.  The
        eager and the CUDA-graph sampler (``warp_sp.planners.sparse.CVAESampler``) both run exactly this,
        with the noise drawn from a seeded generator outside, so their samples agree."""
        mu, lv = self.prior(ctx)  # (1, latent)
        z = mu + torch.exp(0.5 * lv) * eps.to(mu.dtype)
        return self.denormalize_x(self.decode(z, ctx).float(), clip=clip)

    def decode_prior_batch(self, ctx: torch.Tensor, eps: torch.Tensor, clip: bool = True) -> torch.Tensor:
        """:meth:`decode_prior` for P scenes at once: ctx (P, T, E), eps (P, n, latent_dim) noise
        (already scaled by a temperature) -> (P, n, 3) float32 SI units.  What the lockstep's SP
        proposals and the offline coverage run; a batched decode rounds differently from P single
        ones (about 1e-6)."""
        p, n = eps.shape[0], eps.shape[1]
        mu, lv = self.prior(ctx)  # (P, latent)
        z = mu[:, None] + torch.exp(0.5 * lv)[:, None] * eps.to(mu.dtype)
        x = self.decode(z.reshape(p * n, -1), ctx.repeat_interleave(n, 0)).float()
        return self.denormalize_x(x, clip=clip).reshape(p, n, 3)

    def sample_from_noise(self, bev: torch.Tensor, eps: torch.Tensor, ego: torch.Tensor | None = None,
                          clip: bool = True) -> torch.Tensor:
        """encode_context + :meth:`decode_prior` for one uint8 BEV (1, C, S, S): a pure function of
        (bev, eps, ego) in eval mode, the unit that the CUDA-graph sampler captures."""
        return self.decode_prior(self.encode_context(bev, ego), eps, clip=clip)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


# ----------------------------------------------------------------------------------------------
# Checkpoints
# ----------------------------------------------------------------------------------------------
def _check_state_dict(path: str, module: nn.Module, sd: Mapping[str, torch.Tensor], what: str = "model") -> None:
    ref = module.state_dict()
    missing = sorted(set(ref) - set(sd))
    unexpected = sorted(set(sd) - set(ref))
    shape = sorted(k for k in set(ref) & set(sd)
                   if not isinstance(sd[k], torch.Tensor) or tuple(sd[k].shape) != tuple(ref[k].shape))
    if missing or unexpected or shape:
        def show(keys: list[str]) -> str:
            return ", ".join(keys[:6]) + (f", ... ({len(keys)} in all)" if len(keys) > 6 else "")
        parts = []
        if missing:
            parts.append(f"missing keys: {show(missing)}")
        if unexpected:
            parts.append(f"unexpected keys: {show(unexpected)}")
        if shape:
            parts.append("shape mismatch: " + ", ".join(
                f"{k} file {tuple(sd[k].shape) if isinstance(sd[k], torch.Tensor) else type(sd[k]).__name__}"
                f" vs code {tuple(ref[k].shape)}" for k in shape[:6]))
        raise CheckpointError(f"{path}: the {what} state dict does not match the code ({'; '.join(parts)})")


def save_checkpoint(path: str | os.PathLike, model: CVAE, config: CVAEConfig | None = None,
                    extra: dict | None = None, fp16: bool = False) -> None:
    """Write {"config", "code_version", "state_dict", "extra", "fp16"} atomically (tmp + rename).

    fp16=True stores floating tensors as float16 (deployment copy; cast back to fp32 on load).
    extra must hold only tensors / python primitives / containers (loaded with weights_only=True)."""
    path = os.fspath(path)
    config = config if config is not None else model.config
    if config != model.config:
        raise ValueError("save_checkpoint: config differs from model.config")
    sd = {}
    for k, v in model.state_dict().items():
        v = v.detach().cpu()
        sd[k] = v.half() if fp16 and v.is_floating_point() else v.clone()
    obj = {"config": config.to_dict(), "code_version": CHECKPOINT_VERSION, "state_dict": sd,
           "extra": dict(extra or {}), "fp16": bool(fp16)}
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[CVAE, CVAEConfig, dict]:
    """-> (model in eval mode on device, config, extra).  Raises CheckpointError (naming the file) if
    it cannot be read, has another code_version, its config has unknown/missing/invalid fields, or
    its state dict has missing/unexpected keys or shape mismatches."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CheckpointError(f"{path}: checkpoint file not found")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001
        raise CheckpointError(f"{path}: cannot read checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(obj, Mapping) or not {"config", "code_version", "state_dict"} <= set(obj):
        raise CheckpointError(f"{path}: not a warp_sp CVAE checkpoint (needs config, code_version, state_dict)")
    if obj["code_version"] != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint code_version {obj['code_version']!r} != code's {CHECKPOINT_VERSION}")
    try:
        config = CVAEConfig.from_dict(obj["config"])
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"{path}: config does not match the code: {e}") from e
    model = CVAE(config)
    sd = obj["state_dict"]
    if not isinstance(sd, Mapping):
        raise CheckpointError(f"{path}: state_dict is a {type(sd).__name__}, not a mapping")
    _check_state_dict(path, model, sd)
    ref = model.state_dict()
    sd = {k: (v.to(ref[k].dtype) if v.is_floating_point() else v) for k, v in sd.items()}
    model.load_state_dict(sd, strict=True)
    model.to(device).eval()
    return model, config, dict(obj.get("extra") or {})
