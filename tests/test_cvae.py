"""Tests of warp_sp.planners.cvae: shapes, loss, overfitting, checkpoints, prior conditioning."""
from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from warp_sp.planners.cvae import (CHECKPOINT_VERSION, CVAE, CVAEConfig, CheckpointError, ResNet18, count_parameters,
                          denormalize_x, gaussian_kl, load_checkpoint, load_resnet18_weights, normalize_x,
                          save_checkpoint)
from warp_sp.core.params import SAMPLING_BOX

SMALL = dict(width_mult=0.125, image_size=64, n_bev_tokens=4)


def small_cfg(**kw) -> CVAEConfig:
    return CVAEConfig(**{**SMALL, **kw})


def rand_bev(b: int, s: int = 64, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, 3, s, s), generator=g, dtype=torch.uint8)


@pytest.fixture(autouse=True)
def _seed_and_threads():
    """Seeded; one intra-op thread (tiny models on a shared 2-core box thrash with more); restored after."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(n)


# ----------------------------------------------------------------------------------------------
def test_config_validation_and_dict_roundtrip():
    c = CVAEConfig()
    assert c.image_size == 256 and c.n_bev_tokens == 64 and c.bev_grid == 8 and c.width_mult == 1.0
    assert c.stage_channels == (64, 128, 256, 512)
    assert CVAEConfig(width_mult=0.5).stage_channels == (32, 64, 128, 256)
    assert c.box_lo == (SAMPLING_BOX.d_range[0], SAMPLING_BOX.v_range[0], SAMPLING_BOX.t_range[0])
    assert CVAEConfig.from_dict(c.to_dict()) == c
    c2 = small_cfg(prior="standard", gen_weight=0.0)
    assert CVAEConfig.from_dict(c2.to_dict()) == c2
    for bad in (dict(n_bev_tokens=16), dict(image_size=100), dict(prior="flat"), dict(width_mult=0.0),
                dict(token_dim=30), dict(dropout=1.0), dict(gen_weight=-1.0), dict(box_lo=(0.0, 0.0)),
                dict(box_lo=(2.0, 0.0, 3.0))):
        with pytest.raises(ValueError):
            CVAEConfig(**bad)
    CVAEConfig(image_size=128, n_bev_tokens=16)
    with pytest.raises(ValueError, match="unknown"):
        CVAEConfig.from_dict({**c.to_dict(), "foo": 1})
    d = c.to_dict()
    del d["beta"]
    with pytest.raises(ValueError, match="missing"):
        CVAEConfig.from_dict(d)


def test_normalisation_roundtrip():
    c = CVAEConfig()
    lo, hi = torch.tensor(c.box_lo), torch.tensor(c.box_hi)
    assert torch.allclose(normalize_x(lo, c), -torch.ones(3))
    assert torch.allclose(normalize_x(hi, c), torch.ones(3))
    x = torch.tensor([[0.3, 7.0, 4.0], [-1.7, 0.0, 3.0]])
    assert torch.allclose(normalize_x(x, c)[0], torch.tensor([0.3 / 1.7, 0.0, 0.0]))
    assert torch.allclose(denormalize_x(normalize_x(x, c), c), x, atol=1e-6)
    xn = np.array([[2.0, -3.0, 0.0]])
    assert np.allclose(denormalize_x(xn, c, clip=True), [[1.7, 0.0, 4.0]])
    m = CVAE(small_cfg())
    assert torch.allclose(m.denormalize_x(m.normalize_x(x)), x, atol=1e-6)


def test_resnet_matches_torchvision_names_and_stride():
    r = ResNet18(3, 1.0)
    keys = set(r.state_dict())
    assert "conv1.weight" in keys and "bn1.running_var" in keys
    assert "layer2.0.downsample.0.weight" in keys and "layer2.0.downsample.1.running_mean" in keys
    assert "layer4.1.bn2.weight" in keys and not any(k.startswith(("fc.", "avgpool")) for k in keys)
    assert 11_000_000 < count_parameters(r) < 11_300_000  # torchvision resnet18 minus fc = 11.18 M
    assert ResNet18(3, 0.125)(torch.zeros(1, 3, 64, 64)).shape == (1, 64, 2, 2)


def test_shapes_default_tokens():
    cfg = CVAEConfig(width_mult=0.125)  # 256 px -> 8 x 8 = 64 tokens
    m = CVAE(cfg).eval()
    bev = rand_bev(2, 256)
    ctx = m.encode_context(bev)
    assert ctx.shape == (2, 64, 32)
    mu_p, lv_p = m.prior(ctx)
    x = torch.rand(2, 3) * 2 - 1
    mu_q, lv_q = m.posterior(x, ctx)
    for t in (mu_p, lv_p, mu_q, lv_q):
        assert t.shape == (2, 64)
    assert m.decode(mu_q, ctx).shape == (2, 3)
    out = m(bev, x)
    assert out["x_hat_q"].shape == (2, 3) and out["x_hat_p"].shape == (2, 3) and out["loss"].ndim == 0
    s = m.sample(bev[:1], 64)
    assert s.shape == (64, 3) and s.dtype == torch.float32 and s.device == m.device
    lo, hi = torch.tensor(cfg.box_lo), torch.tensor(cfg.box_hi)
    assert bool(((s >= lo) & (s <= hi)).all())
    with pytest.raises(ValueError):
        m.sample(bev, 4)  # two scenes
    with pytest.raises(ValueError):
        m.encode_context(rand_bev(1, 64))  # wrong image size


def test_sample_shared_context_is_exact_and_include_mean():
    m = CVAE(small_cfg()).eval()
    bev = rand_bev(1)
    with torch.no_grad():
        ctx = m.encode_context(bev)
        z = torch.randn(5, 64)
        a = m.decode(z, ctx)  # batch-1 context, folded queries
        b = m.decode(z, ctx.expand(5, -1, -1))  # explicit per-sample context
    assert torch.allclose(a, b, atol=1e-5)
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    s1 = m.sample(bev, 8, include_mean=True, generator=g1, clip=False)
    s2 = m.sample(ctx, 8, include_mean=True, generator=g2, clip=False)
    assert torch.allclose(s1, s2, atol=1e-5)
    with torch.no_grad():
        mu, _ = m.prior(ctx)
        mean_x = m.denormalize_x(m.decode(mu, ctx))[0]
    assert torch.allclose(s1[0], mean_x, atol=1e-5)
    assert s1[1:].std(0).sum() > 0  # the other rows are random
    m.train()
    m.sample(bev, 2)
    assert m.training  # mode restored


def test_loss_terms_and_kl():
    mu = torch.randn(4, 64)
    lv = torch.randn(4, 64) * 0.3
    assert torch.allclose(gaussian_kl(mu, lv, mu, lv), torch.zeros(4), atol=1e-6)
    mu2, lv2 = torch.randn(4, 64), torch.randn(4, 64) * 0.3
    ref = torch.distributions.kl_divergence(torch.distributions.Normal(mu, (0.5 * lv).exp()),
                                            torch.distributions.Normal(mu2, (0.5 * lv2).exp())).sum(-1)
    assert torch.allclose(gaussian_kl(mu, lv, mu2, lv2), ref, atol=1e-4)
    m = CVAE(small_cfg(beta=0.5, gen_weight=2.0))
    out = m(rand_bev(3), torch.rand(3, 3) * 2 - 1, beta_scale=0.3)
    expect = out["rec"] + 0.5 * 0.3 * out["kl"] + 2.0 * out["gen"]
    assert torch.allclose(out["loss"], expect)
    assert torch.allclose(out["kl"], gaussian_kl(out["mu_q"], out["logvar_q"], out["mu_p"], out["logvar_p"]).mean())
    # no_gen ablation: the generative term does not enter the loss
    m0 = CVAE(small_cfg(gen_weight=0.0))
    o0 = m0(rand_bev(3), torch.rand(3, 3) * 2 - 1)
    assert torch.allclose(o0["loss"], o0["rec"] + o0["kl"])


def _grads(cfg: CVAEConfig, state: dict, bev: torch.Tensor, x: torch.Tensor) -> tuple[dict, dict]:
    m = CVAE(cfg)
    m.load_state_dict(state)
    out = m(bev, x, generator=torch.Generator().manual_seed(7))
    out["loss"].backward()
    return {k: float(v.detach()) for k, v in out.items() if v.ndim == 0}, \
        {n: p.grad.clone() for n, p in m.named_parameters() if p.grad is not None}


def test_free_nats_split_the_kl_gradient_between_prior_and_posterior():
    """kl_free_nats: below the threshold only the prior is pulled toward the posterior; above it the
    gradient is the plain ELBO's.  Checked against models that differ only in that field (or beta)."""
    base = small_cfg(dropout=0.0)
    state = CVAE(base).state_dict()
    bev, x = rand_bev(3), torch.rand(3, 3) * 2 - 1
    t0, g0 = _grads(base, state, bev, x)
    assert t0["kl"] > 1e-3  # an untrained posterior differs from the prior
    # a threshold far above the KL: the loss carries the threshold, the posterior gets no KL gradient
    big = 50.0
    tb, gb = _grads(small_cfg(dropout=0.0, kl_free_nats=big), state, bev, x)
    assert tb["kl"] == pytest.approx(t0["kl"], rel=1e-6)  # the reported KL is the plain one
    assert tb["loss"] == pytest.approx(t0["rec"] + big + t0["gen"], rel=1e-5)
    _, g_rec = _grads(small_cfg(dropout=0.0, beta=0.0), state, bev, x)  # no KL gradient at all
    for name in ("q_mu.weight", "q_logvar.weight", "x_embed.weight"):
        assert torch.allclose(gb[name], g_rec[name], atol=1e-7), name
        assert not torch.allclose(gb[name], g0[name], atol=1e-7), name
    for name in ("p_mu.weight", "p_logvar.weight"):  # the prior's KL pull is unchanged
        assert torch.allclose(gb[name], g0[name], atol=1e-7), name
    # a threshold below the KL: exactly the ELBO
    ts, gs = _grads(small_cfg(dropout=0.0, kl_free_nats=1e-6), state, bev, x)
    assert ts["loss"] == pytest.approx(t0["loss"], rel=1e-6)
    for name, g in g0.items():
        assert torch.allclose(gs[name], g, atol=1e-6, rtol=1e-5), name
    with pytest.raises(ValueError, match="kl_free_nats"):
        small_cfg(kl_free_nats=-1.0)
    assert CVAEConfig.from_dict({k: v for k, v in base.to_dict().items() if k != "kl_free_nats"}) == base


def _synthetic_batch(n: int = 8, s: int = 64):
    from training.dataset import synthetic_render
    rng = np.random.default_rng(0)
    labels = np.stack([rng.uniform(-1.7, 1.7, n), rng.uniform(0, 14, n), rng.uniform(3, 5, n)], 1)
    bev = torch.from_numpy(np.stack([synthetic_render(i, 0, labels[i], s) for i in range(n)]))
    return bev, normalize_x(torch.tensor(labels, dtype=torch.float32))


def test_overfit_tiny_set():
    torch.manual_seed(0)
    bev, x = _synthetic_batch(8)
    m = CVAE(small_cfg(dropout=0.0))
    opt = torch.optim.Adam(m.parameters(), lr=2e-3)
    losses, gens = [], []
    for it in range(40):
        out = m(bev, x, beta_scale=min(1.0, it / 20))
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        losses.append(float(out["loss"].detach()))
        gens.append(float(out["gen"].detach()))
    first, last = np.mean(losses[:5]), np.mean(losses[-5:])
    assert last < 0.1 * first, (first, last)
    assert np.mean(gens[-5:]) < 0.1 * np.mean(gens[:5])
    # eval mode: the decoded prior mean is near each scene's own label (a model that ignores the
    # BEV could at best predict the mean label, error = total variance of x)
    m.eval()
    with torch.no_grad():
        ctx = m.encode_context(bev)
        mu_p, _ = m.prior(ctx)
        err = ((m.decode(mu_p, ctx) - x) ** 2).sum(-1).mean()
    var = float(((x - x.mean(0)) ** 2).sum(-1).mean())
    assert float(err) < 0.1 * var, (float(err), var)


def test_prior_depends_on_bev():
    m = CVAE(small_cfg()).eval()
    with torch.no_grad():
        mu, lv = m.prior(m.encode_context(torch.cat([rand_bev(1, seed=1), rand_bev(1, seed=2)])))
    assert not torch.allclose(mu[0], mu[1], atol=1e-5)
    ms = CVAE(small_cfg(prior="standard")).eval()
    with torch.no_grad():
        mu, lv = ms.prior(ms.encode_context(torch.cat([rand_bev(1, seed=1), rand_bev(1, seed=2)])))
    assert torch.equal(mu, torch.zeros_like(mu)) and torch.equal(lv, torch.zeros_like(lv))
    assert not any(k.startswith("p_") for k in ms.state_dict())
    mp = CVAE(small_cfg(prior="pooled")).eval()
    assert mp.p_mu.in_features == 32


def _trained_small(cfg: CVAEConfig) -> CVAE:
    m = CVAE(cfg)
    opt = torch.optim.Adam(m.parameters(), lr=1e-3)
    bev, x = rand_bev(4), torch.rand(4, 3) * 2 - 1
    for _ in range(2):  # move BN statistics and weights away from init
        opt.zero_grad()
        m(bev, x)["loss"].backward()
        opt.step()
    return m.eval()


def test_checkpoint_roundtrip(tmp_path):
    cfg = small_cfg()
    m = _trained_small(cfg)
    p = tmp_path / "m.pt"
    save_checkpoint(p, m, cfg, {"epoch": 3, "note": "x"})
    m2, cfg2, extra = load_checkpoint(p, "cpu")
    assert cfg2 == cfg and extra == {"epoch": 3, "note": "x"} and not m2.training
    raw = torch.load(p, weights_only=True)
    assert raw["code_version"] == CHECKPOINT_VERSION and raw["config"] == cfg.to_dict()
    bev = rand_bev(2, seed=5)
    z = torch.randn(2, 64)
    with torch.no_grad():
        c1, c2 = m.encode_context(bev), m2.encode_context(bev)
        assert torch.equal(c1, c2)
        assert torch.equal(m.decode(z, c1), m2.decode(z, c2))
        assert torch.equal(torch.stack(m.prior(c1)), torch.stack(m2.prior(c2)))
    s1 = m.sample(bev[:1], 16, generator=torch.Generator().manual_seed(0))
    s2 = m2.sample(bev[:1], 16, generator=torch.Generator().manual_seed(0))
    assert torch.equal(s1, s2)
    # fp16 storage: smaller file, fp32 after loading, close outputs
    p16 = tmp_path / "m16.pt"
    save_checkpoint(p16, m, cfg, fp16=True)
    assert os.path.getsize(p16) < 0.6 * os.path.getsize(p)
    m3, _, _ = load_checkpoint(p16, "cpu")
    assert all(v.dtype == torch.float32 for v in m3.state_dict().values() if v.is_floating_point())
    with torch.no_grad():
        assert torch.allclose(m3.decode(z, m3.encode_context(bev)), m.decode(z, c1), atol=5e-2)


def test_checkpoint_errors(tmp_path):
    cfg = small_cfg()
    m = CVAE(cfg)
    p = tmp_path / "ok.pt"
    save_checkpoint(p, m, cfg)
    obj = torch.load(p, weights_only=True)

    def write(name, o):
        q = tmp_path / name
        torch.save(o, q)
        return q

    q = write("unknown.pt", {**obj, "config": {**obj["config"], "new_field": 1}})
    with pytest.raises(CheckpointError, match="unknown.pt.*new_field"):
        load_checkpoint(q)
    d = dict(obj["config"])
    del d["latent_dim"]
    q = write("missing.pt", {**obj, "config": d})
    with pytest.raises(CheckpointError, match="missing.pt.*latent_dim"):
        load_checkpoint(q)
    # config says width 0.25 but the weights are width 0.125 -> shape mismatch
    q = write("width.pt", {**obj, "config": {**obj["config"], "width_mult": 0.25}})
    with pytest.raises(CheckpointError, match="width.pt.*shape mismatch.*conv1.weight"):
        load_checkpoint(q)
    # prior changed: unexpected p_mu / p_logvar keys
    q = write("prior.pt", {**obj, "config": {**obj["config"], "prior": "standard"}})
    with pytest.raises(CheckpointError, match="unexpected keys.*p_"):
        load_checkpoint(q)
    sd = dict(obj["state_dict"])
    del sd["out.bias"]
    q = write("nokey.pt", {**obj, "state_dict": sd})
    with pytest.raises(CheckpointError, match="missing keys: out.bias"):
        load_checkpoint(q)
    q = write("version.pt", {**obj, "code_version": CHECKPOINT_VERSION + 1})
    with pytest.raises(CheckpointError, match="version.pt.*code_version"):
        load_checkpoint(q)
    q = tmp_path / "garbage.pt"
    q.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="garbage.pt"):
        load_checkpoint(q)
    with pytest.raises(CheckpointError, match="nothere.pt"):
        load_checkpoint(tmp_path / "nothere.pt")


def test_load_resnet18_weights(tmp_path):
    m = CVAE(CVAEConfig(width_mult=1.0, image_size=64, n_bev_tokens=4))
    ref = ResNet18(3, 1.0)
    sd = {k: torch.randn_like(v) if v.is_floating_point() else v for k, v in ref.state_dict().items()}
    sd["fc.weight"], sd["fc.bias"] = torch.zeros(1000, 512), torch.zeros(1000)  # torchvision head, ignored
    p = tmp_path / "resnet18.pth"
    torch.save(sd, p)
    load_resnet18_weights(m, p)
    assert torch.equal(m.backbone.layer3[1].conv2.weight,
                       sd["layer3.1.conv2.weight"])
    del sd["layer1.0.bn1.running_mean"]
    torch.save(sd, p)
    with pytest.raises(CheckpointError, match="resnet18.pth.*missing keys: layer1.0.bn1.running_mean"):
        load_resnet18_weights(m, p)
    with pytest.raises(CheckpointError, match="width_mult"):
        load_resnet18_weights(CVAE(small_cfg()), p)


def test_ego_state_token_changes_prior_and_round_trips(tmp_path):
    from warp_sp.planners.cvae import CVAE, CVAEConfig, ego_features, load_checkpoint, save_checkpoint
    torch.manual_seed(0)
    cfg = CVAEConfig(width_mult=0.125, image_size=64, n_bev_tokens=4, ego_state=True)
    m = CVAE(cfg).eval()
    bev = torch.randint(0, 255, (1, 3, 64, 64), dtype=torch.uint8)
    e1 = ego_features([[0.0, 2.0, 0.0, 0.0, 0.0, 0.0]])
    e2 = ego_features([[0.0, 12.0, 0.0, 0.5, 0.0, 0.0]])
    ctx1, ctx2 = m.encode_context(bev, e1), m.encode_context(bev, e2)
    assert ctx1.shape == (1, 5, 32)
    assert not torch.allclose(m.prior(ctx1)[0], m.prior(ctx2)[0])
    with pytest.raises(ValueError, match="ego"):
        m.encode_context(bev)
    p = tmp_path / "e.pt"
    save_checkpoint(p, m)
    m2, cfg2, _ = load_checkpoint(p)
    assert cfg2.ego_state
    g = torch.Generator().manual_seed(1)
    a = m.sample(bev, 4, generator=g, ego=e1)
    g = torch.Generator().manual_seed(1)
    b = m2.sample(bev, 4, generator=g, ego=e1)
    assert torch.allclose(a, b)


def test_v_target_feature_conditions_the_prior_and_is_validated(tmp_path):
    from warp_sp.planners.cvae import V_TARGET_SCALE, ego_features, ego_input
    fr = [[0.0, 8.0, 0.5, 0.3, 0.1, 0.0]]
    base = ego_features(fr)
    e5 = ego_features(fr, 28.0)
    assert base.shape == (1, 4) and e5.shape == (1, 5)
    assert torch.equal(e5[:, :4], base) and float(e5[0, 4]) == pytest.approx(28.0 / V_TARGET_SCALE)
    assert ego_features(np.zeros((3, 6)), np.array([1.0, 2.0, 3.0])).shape == (3, 5)
    with pytest.raises(ValueError, match="v_target"):
        ego_features(np.zeros((3, 6)), np.array([1.0, 2.0]))
    with pytest.raises(ValueError, match="v_target"):
        ego_features(fr, float("nan"))
    with pytest.raises(ValueError, match="ego_state"):
        small_cfg(ego_v_target=True)
    cfg = small_cfg(ego_state=True, ego_v_target=True)
    assert ego_input(small_cfg(), fr, 5.0) is None  # no ego token at all
    assert ego_input(small_cfg(ego_state=True), fr, 5.0).shape == (1, 4)  # v_target ignored
    with pytest.raises(ValueError, match="v_target"):
        ego_input(cfg, fr)
    m = CVAE(cfg).eval()
    bev = rand_bev(1)
    slow, fast = ego_input(cfg, fr, 13.5), ego_input(cfg, fr, 28.0)
    assert m.encode_context(bev, slow).shape == (1, 5, 32)
    assert not torch.allclose(m.prior(m.encode_context(bev, slow))[0], m.prior(m.encode_context(bev, fast))[0])
    p = tmp_path / "v.pt"
    save_checkpoint(p, m)
    m2, cfg2, _ = load_checkpoint(p)
    assert cfg2.ego_v_target and cfg2 == cfg
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    assert torch.allclose(m.sample(bev, 4, generator=g1, ego=fast), m2.sample(bev, 4, generator=g2, ego=fast))
    legacy = small_cfg(ego_state=True).to_dict()
    del legacy["ego_v_target"], legacy["kl_free_nats"]
    assert CVAEConfig.from_dict(legacy) == small_cfg(ego_state=True)


# ----------------------------------------------------------------------------------------------
def test_config_carries_bev_settings_and_reads_legacy_dicts():
    bev = {"version": 1, "size_px": 64, "extent_m": 100.0, "n_frames": 3, "v_route": 102}
    c = small_cfg(bev=bev)
    assert c.bev_dict == bev and isinstance(c.bev, tuple) and hash(c) == hash(small_cfg(bev=dict(bev)))
    assert CVAEConfig.from_dict(c.to_dict()) == c and c.to_dict()["bev"] == bev
    with pytest.raises(ValueError, match="size_px"):
        small_cfg(bev={**bev, "size_px": 256})  # a 256 px BEV contract on a 64 px model
    with pytest.raises(ValueError, match="n_frames"):
        small_cfg(bev={**bev, "n_frames": 4})
    with pytest.raises(ValueError, match="bev"):
        small_cfg(bev={"size_px": [64]})
    legacy = small_cfg().to_dict()
    del legacy["bev"], legacy["ego_state"]  # a checkpoint config from before both fields
    assert CVAEConfig.from_dict(legacy) == small_cfg() and small_cfg().bev == ()


def test_decode_prior_is_the_sampling_core():
    """sample() == sample_from_noise() with the same noise (what the CUDA-graph sampler runs)."""
    m = CVAE(small_cfg()).eval()
    bev = rand_bev(1, seed=2)
    s = m.sample(bev, 12, include_mean=True, generator=torch.Generator().manual_seed(5))
    eps = torch.randn((12, 64), generator=torch.Generator().manual_seed(5))
    eps[0] = 0.0
    with torch.no_grad():
        t = m.sample_from_noise(bev, eps)
    assert torch.equal(s, t)
    with torch.no_grad():  # by hand: z = mu + sigma * eps, decoded against the shared context
        ctx = m.encode_context(bev)
        mu, lv = m.prior(ctx)
        x = m.denormalize_x(m.decode(mu + torch.exp(0.5 * lv) * eps, ctx), clip=True)
    assert torch.allclose(t, x, atol=1e-6)


def test_checkpoint_keeps_a_non_default_sampling_box(tmp_path):
    """A model trained with another T range carries it, and samples inside it."""
    cfg = small_cfg(box_lo=(-1.7, 0.0, 3.0), box_hi=(1.7, 14.0, 6.0))
    m = CVAE(cfg)
    save_checkpoint(tmp_path / "t6.pt", m, cfg, fp16=True)
    m2, cfg2, _ = load_checkpoint(tmp_path / "t6.pt")
    assert cfg2.box_hi == (1.7, 14.0, 6.0)
    with torch.no_grad():
        ctx = m2.encode_context(rand_bev(1))
        x = m2.decode_prior(ctx, torch.full((4, 64), 40.0), clip=False)  # far outside: the box's edge
        xc = m2.decode_prior(ctx, torch.full((4, 64), 40.0), clip=True)
    assert bool((xc[:, 2] <= 6.0).all() and (xc[:, 2] >= 3.0).all())
    assert torch.allclose(xc, torch.maximum(torch.minimum(x, m2.box_hi), m2.box_lo))
    assert torch.allclose(m2.normalize_x(torch.tensor([[0.0, 7.0, 4.5]])), torch.zeros(1, 3), atol=1e-6)
