"""Tests of training/dataset.py and training/train.py (CPU smoke runs on synthetic data)."""
from __future__ import annotations

import json
import os
import pickle

import numpy as np
import pytest
import torch

from training.dataset import (SYNTHETIC_SCENE_FORMAT, BevRequest, ExpertDataset, load_samples,
                              make_synthetic_dataset, synthetic_render, synthetic_render_fn)
from warp_sp.cvae import CVAEConfig, load_checkpoint


@pytest.fixture(autouse=True)
def _threads():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _bev_available() -> bool:
    try:
        import warp_sp.bev  # noqa: F401
        return True
    except ImportError:
        return False


# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("use_bev", [False, None])
def test_synthetic_dataset_format_and_splits(tmp_path, use_bev):
    root = make_synthetic_dataset(tmp_path / "ds", n_scenes=4, n_samples=30, seed=1, image_size=64, use_bev=use_bev)
    arr = load_samples(root)
    assert arr["scenario_index"].dtype == np.int32 and arr["step"].dtype == np.int32
    assert arr["label"].shape == (30, 3) and arr["label"].dtype == np.float32
    assert arr["frenet"].shape == (30, 6) and arr["ego_pose"].shape == (30, 3, 3) and arr["split"].dtype == np.uint8
    assert len(arr["scenario_ids"]) == 4
    for sid in arr["scenario_ids"]:
        assert os.path.isfile(os.path.join(root, "scenes", f"{sid}.npz"))
    with open(os.path.join(root, "manifest.json")) as f:
        man = json.load(f)
    kind = "bev" if (use_bev is None and _bev_available()) else "synthetic"
    assert man["scene_kind"] == [kind] and man["image_size"] == 64
    tr, va, al = ExpertDataset(root, "train"), ExpertDataset(root, "val"), ExpertDataset(root, "all")
    assert len(tr) + len(va) == len(al) == 30 and len(tr) > 0 and len(va) > 0
    assert set(tr.rows).isdisjoint(va.rows)
    # split by scenario: no scenario in both
    assert set(tr.scenario_index).isdisjoint(va.scenario_index)
    bev, x = tr[0]
    assert bev.dtype == torch.uint8 and bev.shape == (3, 64, 64) and x.dtype == torch.float32 and x.shape == (3,)
    assert bool((x >= -1).all() and (x <= 1).all())
    assert torch.allclose(x, torch.from_numpy(tr.x_norm[0]))
    assert torch.equal(tr[0][0], tr[0][0])  # deterministic render
    assert tr.image_shape == (3, 64, 64)
    assert len(tr._cache) >= 1
    assert len(pickle.loads(pickle.dumps(tr))._cache) == 0  # workers start with an empty renderer cache
    with pytest.raises(ValueError):
        ExpertDataset(root, "test")


@pytest.mark.skipif(not _bev_available(), reason="warp_sp.bev not available")
def test_real_bev_scene_renders(tmp_path):
    root = make_synthetic_dataset(tmp_path / "ds", n_scenes=2, n_samples=6, seed=2, use_bev=True)
    ds = ExpertDataset(root, "all")
    bev, _ = ds[0]
    assert bev.shape == (3, 256, 256)
    vals = set(np.unique(bev.numpy()).tolist())
    assert {0, 51, 102, 204} <= vals  # off-road, lanelet, route, ego


def test_render_fn_injection_and_synthetic_images(tmp_path):
    root = make_synthetic_dataset(tmp_path / "ds", n_scenes=2, n_samples=10, seed=0, image_size=64, use_bev=False)
    seen = []

    def fn(req: BevRequest) -> np.ndarray:
        seen.append((req.scenario_id, req.step))
        assert req.ego_pose.shape == (3, 3) and req.label.shape == (3,) and req.frenet.shape == (6,)
        return np.full((3, 32, 32), req.step, np.uint8)

    ds = ExpertDataset(root, "all", render_fn=fn)
    bev, _ = ds[3]
    assert bev.shape == (3, 32, 32) and int(bev[0, 0, 0]) == ds.step[3] and len(seen) == 1
    # synthetic images depend on the label (learnable) and are deterministic
    a = synthetic_render(7, 3, np.array([0.0, 5.0, 4.0]), 64)
    b = synthetic_render(7, 3, np.array([1.0, 5.0, 4.0]), 64)
    assert a.dtype == np.uint8 and a.shape == (3, 64, 64) and not np.array_equal(a, b)
    assert np.array_equal(a, synthetic_render(7, 3, np.array([0.0, 5.0, 4.0]), 64))
    ds2 = ExpertDataset(root, "all", render_fn=synthetic_render_fn(64))
    assert ds2[0][0].shape == (3, 64, 64)
    with np.load(os.path.join(root, "scenes", str(ds.scenario_ids[0]) + ".npz")) as z:
        assert str(z["synthetic_format"]) == SYNTHETIC_SCENE_FORMAT


def test_bad_dataset_is_reported(tmp_path):
    root = make_synthetic_dataset(tmp_path / "ds", n_scenes=2, n_samples=6, image_size=64, use_bev=False)
    arr = load_samples(root)
    arr["label"] = arr["label"][:, :2]
    np.savez(os.path.join(root, "samples.npz"), **arr)
    with pytest.raises(ValueError, match="label"):
        ExpertDataset(root)
    with pytest.raises(FileNotFoundError):
        ExpertDataset(tmp_path / "nothing")


# ----------------------------------------------------------------------------------------------
def _args(data, out, *extra):
    return ["--data", str(data), "--out", str(out), "--smoke", "--no-progress", "--device", "cpu",
            "--threads", "1", "--seed", "3", *map(str, extra)]


def _sd(path):
    return torch.load(path, weights_only=True)["state_dict"]


def test_smoke_train_and_resume(tmp_path):
    from training.train import main
    data = make_synthetic_dataset(tmp_path / "ds", n_scenes=4, n_samples=40, seed=0, image_size=64)
    out = tmp_path / "run"
    s = main(_args(data, out, "--epochs", 2))
    assert s["finished"] and s["epoch"] == 2
    for f in ("best.pt", "best_fp16.pt", "last.pt", "history.jsonl", "config.json", "summary.json"):
        assert (out / f).is_file(), f
    hist = [json.loads(line) for line in open(out / "history.jsonl")]
    assert [h["epoch"] for h in hist] == [1, 2]
    for k in ("train_loss", "val_loss", "val_prior_mse", "val_prior_mse_si", "val_prior_mean_mse"):
        assert k in hist[0] and np.all(np.isfinite(hist[0][k]))
    m, cfg, extra = load_checkpoint(out / "best.pt")
    assert cfg.width_mult == 0.125 and cfg.image_size == 64 and cfg.prior == "conditional"
    assert extra["metric"] == "val_prior_mse"
    assert extra["value"] == pytest.approx(min(h["val_prior_mse"] for h in hist))
    m16, cfg16, _ = load_checkpoint(out / "best_fp16.pt")
    assert cfg16 == cfg and os.path.getsize(out / "best_fp16.pt") < os.path.getsize(out / "best.pt")
    bev = torch.zeros(1, 3, 64, 64, dtype=torch.uint8)
    assert m.sample(bev, 8).shape == (8, 3)
    # resume: one more epoch, history continues, step count continues
    s2 = main(_args(data, out, "--epochs", 3, "--resume"))
    assert s2["finished"] and s2["epoch"] == 3 and s2["global_step"] == s["global_step"] * 3 // 2
    hist = [json.loads(line) for line in open(out / "history.jsonl")]
    assert [h["epoch"] for h in hist] == [1, 2, 3]


def test_mid_epoch_stop_and_resume_is_exact(tmp_path):
    """A run interrupted mid-epoch (as by --max-minutes) and resumed equals an uninterrupted run."""
    from training.train import main
    data = make_synthetic_dataset(tmp_path / "ds", n_scenes=4, n_samples=40, seed=0, image_size=64, use_bev=False)
    a, b = tmp_path / "a", tmp_path / "b"
    sa = main(_args(data, a, "--epochs", 2, "--ablation", "std_prior"))
    sb = main(_args(data, b, "--epochs", 2, "--ablation", "std_prior", "--stop-after-steps", 2))
    assert not sb["finished"] and sb["stopped_on_budget"] and sb["step_in_epoch"] == 2
    assert not (b / "history.jsonl").exists() or not open(b / "history.jsonl").read().strip()
    sb = main(_args(data, b, "--epochs", 2, "--ablation", "std_prior", "--resume"))
    assert sb["finished"] and sb["global_step"] == sa["global_step"]
    sda, sdb = _sd(a / "last.pt"), _sd(b / "last.pt")
    assert sda.keys() == sdb.keys() and not any(k.startswith("p_") for k in sda)
    for k in sda:
        assert torch.allclose(sda[k].float(), sdb[k].float(), atol=1e-6), k
    ha = [json.loads(line) for line in open(a / "history.jsonl")]
    hb = [json.loads(line) for line in open(b / "history.jsonl")]
    assert [h["val_prior_mse"] for h in ha] == pytest.approx([h["val_prior_mse"] for h in hb], rel=1e-5)
    assert ha[-1]["train_loss"] == pytest.approx(hb[-1]["train_loss"], rel=1e-5)


def test_ablation_flags(tmp_path):
    from training.train import main
    data = make_synthetic_dataset(tmp_path / "ds", n_scenes=2, n_samples=12, seed=0, image_size=64, use_bev=False)
    out = tmp_path / "nogen"
    main(_args(data, out, "--epochs", 1, "--ablation", "no_gen", "--max-train-batches", 1))
    cfg = CVAEConfig.from_dict(json.load(open(out / "config.json"))["model"])
    assert cfg.gen_weight == 0.0 and cfg.prior == "conditional"
    out = tmp_path / "override"
    main(_args(data, out, "--epochs", 1, "--ablation", "std_prior", "--gen-weight", 0.5, "--max-train-batches", 1))
    cfg = CVAEConfig.from_dict(json.load(open(out / "config.json"))["model"])
    assert cfg.gen_weight == 0.5 and cfg.prior == "standard"
