"""Tests of training/dataset.py and training/train.py (CPU smoke runs on synthetic data)."""
from __future__ import annotations

import dataclasses
import json
import os
import pickle

import numpy as np
import pytest
import torch

from training.dataset import (SYNTHETIC_SCENE_FORMAT, BevRequest, ExpertDataset, load_samples,
                              make_synthetic_dataset, synthetic_render, synthetic_render_fn)
from warp_sp.planners.cvae import CVAEConfig, load_checkpoint

from .helpers import record_val_dataset


@pytest.fixture(autouse=True)
def _threads():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _bev_available() -> bool:
    try:
        import warp_sp.scenes.bev  # noqa: F401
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


@pytest.mark.skipif(not _bev_available(), reason="warp_sp.scenes.bev not available")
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


def test_planning_problem_leaves_out_obstacles_never_present(tmp_path):
    """A scene's obstacle that is valid at no recorded step has no size: the rebuilt problem leaves
    it out (the evaluator's disc cover divides by the width), the others are unchanged."""
    from training.dataset import planning_problem
    from warp_sp.core.evaluator import BatchEvaluator
    from warp_sp.core.containers import EgoState, PlanningProblem
    from warp_sp.core.params import EvalConfig
    data = make_synthetic_dataset(tmp_path / "ds", n_scenes=1, n_samples=4, seed=0, image_size=64, use_bev=True)
    sid = str(np.load(os.path.join(data, "samples.npz"))["scenario_ids"][0])
    prob_f, scene_f = (os.path.join(data, d, sid + ".npz") for d in ("problems", "scenes"))
    path, obs, vt = planning_problem(prob_f, scene_f)
    z = dict(np.load(scene_f))
    k, m = z["obstacle_valid"].shape
    z["obstacle_boxes"] = np.concatenate([z["obstacle_boxes"], np.zeros((k, 1, 5), z["obstacle_boxes"].dtype)], 1)
    z["obstacle_valid"] = np.concatenate([z["obstacle_valid"], np.zeros((k, 1), bool)], 1)
    np.savez(scene_f, **z)
    path2, obs2, _ = planning_problem(prob_f, scene_f)
    assert m >= 1 and obs2.valid.shape == obs.valid.shape == (k, m)
    assert np.array_equal(obs2.width, obs.width) and np.all(obs2.width > 0)
    ev = BatchEvaluator(EvalConfig())
    ev.set_problem(PlanningProblem(path2, obs2, EgoState(1, 5, 0, 0, 0, 0), vt, 0))
    assert ev.evaluate(np.array([[0.0, 5.0, 4.0]], np.float32)).feasible.shape == (1,)


def test_ego_state_with_v_target_and_free_nats_train(tmp_path):
    """--ego-state --ego-v-target --kl-free-nats: the model's ego token carries the samples' v_target
    (5 features), its config says so, and the loss holds the free-nats floor."""
    from training.dataset import ExpertDataset
    from training.train import main
    data = make_synthetic_dataset(tmp_path / "ds", n_scenes=4, n_samples=40, seed=0, image_size=64, use_bev=False)
    ds = ExpertDataset(data, "train", with_ego=True, with_v_target=True)
    assert ds[0][2].shape == (5,) and float(ds[0][2][4]) == pytest.approx(10.0 / 14.0)
    out = tmp_path / "run"
    s = main(_args(data, out, "--epochs", 1, "--ego-state", "--ego-v-target", "--kl-free-nats", 50))
    assert s["finished"]
    _, cfg, _ = load_checkpoint(out / "best.pt")
    assert cfg.ego_state and cfg.ego_v_target and cfg.kl_free_nats == 50.0
    h = json.loads(open(out / "history.jsonl").readline())
    assert h["train_loss"] >= 50.0 > h["train_kl"]  # the floor, not the (small) KL itself, is in the loss
    with pytest.raises(SystemExit, match="ego-state"):
        main(_args(data, tmp_path / "r2", "--ego-v-target"))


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


@pytest.mark.slow
def test_a_resumed_epoch_times_its_steps_without_the_loaders_start_up(tmp_path, monkeypatch):
    """Resumed 2 steps before a loss flush, the first step rate must not include the loader's
    start-up: on an H100 the first resumed model read 2 steps + 20 s of worker start-up as its step
    time, reserved minutes for validation and stopped at once (0.4 min of a 5.3 min budget)."""
    import time as _time

    from training import dataset as ds_mod
    from training.train import main
    data = make_synthetic_dataset(tmp_path / "ds", n_scenes=4, n_samples=84, seed=0, image_size=32, use_bev=False)
    out = tmp_path / "run"
    base = ["--epochs", 1, "--batch-size", 2, "--width-mult", 0.125]
    s = main(_args(data, out, *base, "--stop-after-steps", 23))
    assert s["stopped_on_budget"] and s["step_in_epoch"] == 23
    get = ds_mod.ExpertDataset.__getitem__
    slow = {"first": True}

    def slow_start(self, i):  # the first item after the resume comes 6 s late (a worker's start-up)
        if slow["first"]:
            slow["first"] = False
            _time.sleep(6.0)
        return get(self, i)

    monkeypatch.setattr(ds_mod.ExpertDataset, "__getitem__", slow_start)
    s = main(_args(data, out, *base, "--resume", "--max-minutes", 0.45))
    assert s["finished"] and s["step_in_epoch"] == 0 and s["epoch"] == 1, s


def test_lr_schedule_by_hand():
    """Warm-up, cosine by steps, and the budget's progress where it is further along."""
    from training.train import _lr_at
    peak, mf = 1e-3, 0.01
    assert _lr_at(0, 100, peak, 10, mf) == pytest.approx(peak / 10)              # warm-up: (0 + 1) / 10
    assert _lr_at(10, 100, peak, 10, mf) == pytest.approx(peak)                  # end of warm-up: t = 0
    half = peak * (mf + (1 - mf) * 0.5)                                          # cos(pi / 2) = 0
    assert _lr_at(55, 100, peak, 10, mf) == pytest.approx(half)                  # t = 45 / 90
    assert _lr_at(10, 100, peak, 10, mf, progress=0.5) == pytest.approx(half)    # the budget is further along
    assert _lr_at(55, 100, peak, 10, mf, progress=0.1) == pytest.approx(half)    # the steps are further along
    assert _lr_at(10, 100, peak, 10, mf, progress=3.0) == pytest.approx(peak * mf)
    assert _lr_at(5, 100, peak, 10, mf, progress=0.9) == pytest.approx(peak * 6 / 10)  # warm-up first


def test_hard_cycle_weights_by_hand_and_the_weighted_epoch_order():
    """Weights from the feasible counts by hand; the weighted order draws in proportion and repeats per seed."""
    from training.train import EpochSampler, hard_cycle_weights
    nf = np.array([400, 100, 25, 4, 0, 1000, 2000, -1])          # median of the 7 known counts: 100
    w = hard_cycle_weights(nf, 1.0, cap=20.0)
    assert w.tolist() == pytest.approx([1.0, 1.0, 4.0, 20.0, 20.0, 1.0, 1.0, 1.0])  # 100/25, 100/4 capped, 100/max(0,1) capped
    assert hard_cycle_weights(nf, 0.5, cap=20.0)[2] == pytest.approx(2.0)      # (100/25) ** 0.5
    assert hard_cycle_weights(nf, 0.0).tolist() == [1.0] * 8
    with pytest.raises(ValueError):
        hard_cycle_weights(nf, -1.0)
    ws = np.array([1.0, 1.0, 2.0, 4.0])
    s = EpochSampler(4, seed=3, weights=ws)
    s.set_epoch(0)
    draws = []
    for e in range(400):
        s.set_epoch(e)
        draws += list(s)
    freq = np.bincount(draws, minlength=4) / len(draws)
    assert freq == pytest.approx(ws / ws.sum(), abs=0.02)                   # 1/8, 1/8, 1/4, 1/2
    s.set_epoch(7)
    a = list(s)
    s.set_epoch(7, start=2)
    assert list(s) == a[2:] and len(a) == 4                                 # a mid-epoch resume skips the same draws
    plain = EpochSampler(4, seed=3)
    plain.set_epoch(0)
    assert sorted(plain) == [0, 1, 2, 3]                                    # no weights: a permutation
    with pytest.raises(ValueError):
        EpochSampler(4, seed=0, weights=np.array([1.0, 0.0, 1.0, 1.0]))


def test_hard_weight_training_runs_on_recorded_counts(tmp_path):
    """--hard-weight trains on a dataset with n_feasible and refuses one without it."""
    from training.train import main
    data = make_synthetic_dataset(tmp_path / "ds", n_scenes=4, n_samples=40, seed=0, image_size=64)
    with pytest.raises(SystemExit, match="n_feasible"):
        main(_args(data, tmp_path / "a", "--epochs", 1, "--hard-weight", "1"))
    z = dict(np.load(os.path.join(data, "samples.npz"), allow_pickle=True))
    z["n_feasible"] = np.arange(len(z["label"]), dtype=np.int32)
    np.savez(os.path.join(data, "samples.npz"), **z)
    assert ExpertDataset(data, "train").n_feasible.min() >= 0
    s = main(_args(data, tmp_path / "b", "--epochs", 1, "--hard-weight", "1"))
    assert s["finished"]
    with pytest.raises(SystemExit, match="hard-weight"):
        main(_args(data, tmp_path / "c", "--epochs", 1, "--hard-weight", "-1"))


@pytest.mark.slow
def test_lr_horizon_budget_ends_a_cut_run_at_the_low_rate(tmp_path):
    """--lr-horizon budget: a run stopped by --max-minutes long before its epochs ends at the final
    learning rate, where the epoch horizon is still near the peak; it needs a budget."""
    from training.train import main
    data = make_synthetic_dataset(tmp_path / "ds", n_scenes=2, n_samples=16, seed=0, image_size=64, use_bev=False)
    lrs = {}
    for horizon in ("epochs", "budget"):
        out = tmp_path / horizon
        s = main(_args(data, out, "--epochs", 100000, "--batch-size", 4, "--max-minutes", 0.12, "--reserve-s", 0,
                       "--lr", 1e-3, "--warmup-frac", 0, "--lr-horizon", horizon))
        assert not s["finished"] and s["stopped_on_budget"]
        ts = torch.load(out / "last.pt", weights_only=False)["extra"]["train_state"]
        lrs[horizon] = ts["optimizer"]["param_groups"][0]["lr"]
        assert (ts["lr_progress"] is None) == (horizon == "epochs")
    assert lrs["epochs"] > 0.99e-3
    assert lrs["budget"] < 0.05e-3
    with pytest.raises(SystemExit, match="--lr-horizon budget needs --max-minutes"):
        main(_args(data, tmp_path / "x", "--lr-horizon", "budget"))


def test_init_from_a_checkpoint_copies_its_weights_and_refuses_another_architecture(tmp_path):
    from training.train import main
    data = make_synthetic_dataset(tmp_path / "ds", n_scenes=2, n_samples=12, seed=0, image_size=64, use_bev=False)
    main(_args(data, tmp_path / "a", "--epochs", 1))
    src = tmp_path / "a" / "best.pt"
    main(_args(data, tmp_path / "b", "--epochs", 1, "--init", src, "--lr", 0, "--weight-decay", 0, "--seed", 9))
    a, b = _cvae_params(src), _cvae_params(tmp_path / "b" / "last.pt")
    assert a.keys() == b.keys() and len(a) > 10
    for k in a:  # lr 0: the weights are the source's (BatchNorm buffers move with the forward passes)
        assert torch.equal(a[k], b[k]), k
    fresh = _cvae_params(tmp_path / "a" / "last.pt")
    main(_args(data, tmp_path / "c", "--epochs", 1, "--lr", 0, "--weight-decay", 0, "--seed", 9))
    assert any(not torch.equal(fresh[k], v) for k, v in _cvae_params(tmp_path / "c" / "last.pt").items())
    with pytest.raises(SystemExit, match="--init .*width_mult"):
        main(_args(data, tmp_path / "d", "--epochs", 1, "--init", src, "--width-mult", 0.25))
    with pytest.raises(SystemExit, match="--init .*nope.pt"):
        main(_args(data, tmp_path / "e", "--epochs", 1, "--init", tmp_path / "nope.pt"))


def _cvae_params(path):
    model, _, _ = load_checkpoint(path)
    return {k: v.detach().float().clone() for k, v in model.named_parameters()}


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


# ----------------------------------------------------------------------------------------------
# DataLoader workers: spawned, single-threaded, and a --workers run that must finish
# ----------------------------------------------------------------------------------------------
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


class _ThreadProbe:
    """A picklable render_fn that writes the worker's OpenCV / torch thread counts into the image."""

    def __call__(self, req):
        import cv2
        img = np.zeros((3, 32, 32), np.uint8)
        img[0, 0, 0], img[1, 0, 0] = cv2.getNumThreads(), torch.get_num_threads()
        img[2, 0, 0] = 1 if torch.utils.data.get_worker_info() is not None else 0
        return img


def test_loader_workers_are_spawned_and_single_threaded(tmp_path):
    from torch.utils.data import DataLoader

    from training.dataset import loader_kwargs, worker_init
    assert loader_kwargs(0) == {"num_workers": 0}
    kw = loader_kwargs(2)
    assert kw["multiprocessing_context"].get_start_method() == "spawn"  # never fork (OpenCV's pool)
    assert kw["worker_init_fn"] is worker_init and kw["persistent_workers"]
    with pytest.raises(ValueError):
        loader_kwargs(-1)
    root = make_synthetic_dataset(tmp_path / "ds", n_scenes=2, n_samples=8, image_size=64, use_bev=False)
    ds = ExpertDataset(root, "all", render_fn=_ThreadProbe())
    bev = next(iter(DataLoader(ds, batch_size=8, **kw)))[0]
    assert bev[:, 2, 0, 0].tolist() == [1] * 8  # rendered in workers
    assert bev[:, 0, 0, 0].tolist() == [1] * 8 and bev[:, 1, 0, 0].tolist() == [1] * 8


_NO_WARP_RUN = """
import sys
from training.train import main
s = main(sys.argv[1:])
assert s["finished"], s
bad = sorted(m for m in sys.modules if m == "warp" or m.startswith("warp."))
assert not bad, bad
print("NO_WARP_OK")
"""


@pytest.mark.slow
def test_training_with_two_workers_finishes_and_needs_no_warp(tmp_path):
    """One step with --workers 2 on real (OpenCV) BEV scenes, in a subprocess with a timeout: a
    worker deadlock (as with forked workers) fails here instead of hanging CI.  Training without
    --offline-val must not import Warp."""
    root = make_synthetic_dataset(tmp_path / "ds", n_scenes=3, n_samples=18, seed=4, image_size=64, use_bev=True)
    cmd = [sys.executable, "-c", _NO_WARP_RUN, "--data", str(root), "--out", str(tmp_path / "run"), "--smoke",
           "--epochs", "1", "--max-train-batches", "1", "--max-val-batches", "1", "--workers", "2", "--device", "cpu",
           "--threads", "1", "--no-progress"]
    try:
        p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"training with --workers 2 hung (DataLoader workers deadlocked?): {e.stdout}")
    assert p.returncode == 0, p.stdout + p.stderr
    assert "epoch 1/1 " in p.stdout and "NO_WARP_OK" in p.stdout and "workers 2" in p.stdout
    code = ("import sys, training.train, training.dataset, training.offline_val, tools.remote.device_io, warp_sp.core.runtime;"
            "print(sorted(m for m in sys.modules if m == 'warp' or m.startswith('warp.')))")
    q = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert q.returncode == 0 and q.stdout.strip() == "[]", q.stdout + q.stderr


# ----------------------------------------------------------------------------------------------
# Logs, mid-epoch last.pt, deadline, the dataset's box and BEV settings in the checkpoint
# ----------------------------------------------------------------------------------------------
def test_progress_lines_eta_and_regular_last_pt(tmp_path, capsys, monkeypatch):
    import training.train as tt
    data = make_synthetic_dataset(tmp_path / "ds", n_scenes=4, n_samples=48, image_size=64, use_bev=False)
    saved = []
    real = tt._save_last
    monkeypatch.setattr(tt, "_save_last", lambda out, raw, opt, sc, state, a: (saved.append(
        (state["epoch"], state["step_in_epoch"])), real(out, raw, opt, sc, state, a)))
    n_train = len(ExpertDataset(data, "train"))
    assert 25 < n_train < 50
    s = tt.main(_args(data, tmp_path / "r", "--epochs", 2, "--batch-size", 1, "--log-every-s", 1e-9,
                      "--save-every-min", 1e-9))
    assert s["finished"]
    out = capsys.readouterr().out
    # mid-epoch last.pt at the 25-step flush, then one per finished epoch
    assert saved == [(0, 25), (1, 0), (1, 25), (2, 0)]
    assert f"  epoch 1/2 step 25/{n_train} | " in out and "samples/s" in out
    ep = [ln for ln in out.splitlines() if ln.startswith("epoch ")]
    assert len(ep) == 2 and all("samples/s | ETA " in ln for ln in ep) and ep[-1].endswith("ETA 0.0 min")
    hist = [json.loads(line) for line in open(tmp_path / "r" / "history.jsonl")]
    assert hist[0]["eta_s"] > 0 and hist[1]["eta_s"] == 0 and hist[0]["train_samples_per_s"] > 0


def test_deadline_writes_last_pt_and_resume_continues(tmp_path, capsys):
    from training.train import main
    data = make_synthetic_dataset(tmp_path / "ds", n_scenes=2, n_samples=12, image_size=64, use_bev=False)
    out = tmp_path / "r"
    s = main(_args(data, out, "--epochs", 1, "--max-minutes", 1e-6, "--reserve-s", 0))
    assert s["stopped_on_budget"] and not s["finished"] and (out / "last.pt").is_file()
    assert "time budget reached" in capsys.readouterr().out
    s = main(_args(data, out, "--epochs", 1, "--resume"))
    assert s["finished"] and s["epoch"] == 1


def test_checkpoint_carries_the_datasets_box_and_bev_settings(tmp_path):
    from training.train import main
    from warp_sp.scenes.bev import BevConfig
    data = Path(make_synthetic_dataset(tmp_path / "ds", n_scenes=3, n_samples=12, seed=1, image_size=64, use_bev=True))
    man = json.load(open(data / "manifest.json"))
    man["sampling_box"]["t_range"] = [3.0, 6.0]  # a dataset recorded with another T range
    json.dump(man, open(data / "manifest.json", "w"))
    out = tmp_path / "r"
    main(_args(data, out, "--epochs", 1, "--max-train-batches", 1))
    for f in ("best.pt", "best_fp16.pt", "last.pt"):
        _, cfg, _ = load_checkpoint(out / f)
        assert cfg.box_lo == (-1.7, 0.0, 3.0) and cfg.box_hi == (1.7, 14.0, 6.0), f
        assert BevConfig.from_dict(cfg.bev_dict) == BevConfig(size_px=64), f
    ds = ExpertDataset(data, "train")
    assert np.allclose(ds.x_norm[:, 2], 2 * (ds.labels[:, 2] - 3.0) / 3.0 - 1, atol=1e-6)
    man["sampling_box"]["t_range"] = [3.0, 5.0]  # resuming on a dataset with another box is refused
    json.dump(man, open(data / "manifest.json", "w"))
    with pytest.raises(Exception, match="sampling box"):
        main(_args(data, out, "--epochs", 2, "--resume"))
    # the BEV settings follow the manifest: real scenes render at its size ...
    man["bev_config"]["size_px"] = 128
    json.dump(man, open(data / "manifest.json", "w"))
    assert ExpertDataset(data, "train").image_shape == (3, 128, 128)
    # ... a fixed-size (synthetic-format) scene that disagrees with it is refused: one line, exit
    syn = Path(make_synthetic_dataset(tmp_path / "syn", n_scenes=2, n_samples=8, image_size=64, use_bev=False))
    man = json.load(open(syn / "manifest.json"))
    man["bev_config"]["size_px"] = 128
    json.dump(man, open(syn / "manifest.json", "w"))
    p = subprocess.run([sys.executable, "-m", "training.train", *_args(syn, tmp_path / "x", "--epochs", 1)],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert p.returncode != 0 and "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert "bev_config" in p.stderr


def test_cli_bad_input_is_one_line(tmp_path):
    p = subprocess.run([sys.executable, "-m", "training.train", "--data", str(tmp_path / "none"), "--out",
                        str(tmp_path / "o"), "--device", "cpu"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "samples.npz" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


def test_set_threads_reports_what_it_set():
    import cv2

    from warp_sp.core.runtime import set_threads
    t0, c0 = torch.get_num_threads(), cv2.getNumThreads()
    try:
        r = set_threads(1)
        assert r["torch_threads"] == 1 == torch.get_num_threads() and r["opencv_threads"] == 1 == cv2.getNumThreads()
        assert r["torch_interop_threads"] == torch.get_num_interop_threads()
        r = set_threads(2, opencv=1)
        assert r["torch_threads"] == 2 and r["opencv_threads"] == 1
        json.dumps(r)
        for bad in (0, -1, 1.5, True):
            with pytest.raises(ValueError):
                set_threads(bad)
    finally:
        torch.set_num_threads(t0)
        cv2.setNumThreads(c0)


# ----------------------------------------------------------------------------------------------
# Offline validation
# ----------------------------------------------------------------------------------------------
def test_score_samples_by_hand():
    from training.offline_val import score_samples, selection_key
    inf = np.inf
    feas = np.array([[True, False, True], [False, False, False], [False, True, False], [True, True, True]])
    cost = np.array([[12.0, inf, 9.0], [inf, inf, inf], [inf, 30.0, inf], [5.0, 6.0, 7.0]])
    expert = np.array([10.0, 8.0, 20.0, inf])  # frame 3: the label is infeasible -> left out
    r = score_samples(feas, cost, expert)
    assert r["oval_n_frames"] == 3 and r["oval_n_expert_infeasible"] == 1
    assert r["oval_feasible_share"] == pytest.approx(2 / 3) and r["oval_pB"] == pytest.approx(1 / 3)
    assert r["oval_cost_ratio_median"] == pytest.approx((0.9 + 1.5) / 2)  # 9/10 and 30/20
    assert r["oval_cost_ratio_mean"] == pytest.approx((0.9 + 1.5) / 2)
    assert selection_key(r) == (pytest.approx(1 / 3), pytest.approx(1.2))
    assert selection_key({"val_prior_mse": 1.0}) is None
    none = score_samples(np.zeros((2, 4), bool), np.full((2, 4), inf), np.array([3.0, 4.0]))
    assert none["oval_pB"] == 1.0 and selection_key(none) == (1.0, inf)  # ranks behind any feasible model
    with pytest.raises(ValueError):
        score_samples(feas[:2], cost, expert)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A real recorded dataset: training.record (dense FOP expert) on one bundled scenario, 12 cycles,
    marked as the val split."""
    return record_val_dataset(tmp_path_factory.mktemp("rec"), "--max-cycles", 12, "--workers", 1)


def test_recorded_dataset_rebuilds_the_experts_planning_problem(recorded):
    """The stored arrays are enough: on the rebuilt problem of every recorded cycle, the dense
    expert grid's argmin is the recorded label."""
    from training.dataset import planning_problem
    from warp_sp.scenes.bev import BevConfig
    from warp_sp.core.containers import EgoState, PlanningProblem
    from warp_sp.core.evaluator import BatchEvaluator
    from warp_sp.core.params import PLANNING_WEIGHTS, CostWeights, EvalConfig, SamplingGrid
    man = json.load(open(recorded / "manifest.json"))
    assert BevConfig.from_dict(man["bev_config"]) == BevConfig()
    # the union of the speed-adaptive boxes: 0 .. PlannerOptions.speed_cap (40 m/s)
    assert man["sampling_box"] == {"d_range": [-1.7, 1.7], "v_range": [0.0, 40.0], "t_range": [3.0, 5.0]}
    arr = load_samples(recorded)
    sid = str(arr["scenario_ids"][0])
    path, obs, vt = planning_problem(str(recorded / "problems" / f"{sid}.npz"), str(recorded / "scenes" / f"{sid}.npz"))
    from warp_sp.scenes.scenario import build_scene
    scene = build_scene(REPO / "data" / "scenarios" / f"{sid}.xml.gz")
    assert vt == scene.v_target and np.allclose(path.x, scene.path.x, atol=1e-3) and path.ds == scene.path.ds
    assert np.allclose(path.theta, scene.path.theta, atol=1e-6) and np.allclose(path.kappa, scene.path.kappa, atol=1e-6)
    v = scene.obstacles.valid
    assert np.array_equal(obs.valid, v) and np.allclose(obs.center[v], scene.obstacles.center[v], atol=1e-3)
    assert np.allclose(obs.length, scene.obstacles.length, atol=1e-5)
    grid = SamplingGrid.dense_expert().candidates()
    # the expert's cost weights (the recorder's default, "ours") and each cycle's target speed
    assert man["cost_weights"] == dataclasses.asdict(PLANNING_WEIGHTS)
    ev = BatchEvaluator(EvalConfig(weights=CostWeights(**man["cost_weights"])), cpu_threads=1)
    assert np.all(arr["v_target"] <= vt + 1e-6)
    for i in range(len(arr["step"])):
        ev.set_problem(PlanningProblem(path, obs, EgoState.from_array(arr["frenet"][i]), float(arr["v_target"][i]),
                                       int(arr["step"][i])))
        assert np.allclose(grid[ev.evaluate(grid).best], arr["label"][i], atol=1e-5), i


def test_offline_validator_equals_per_frame_evaluation(recorded):
    """The batched validator against an independent loop: one frame at a time, its own evaluator,
    CVAE.decode_prior with the validator's noise."""
    from training.offline_val import OfflineValidator, score_samples
    from warp_sp.planners.cvae import CVAE
    from warp_sp.core.evaluator import BatchEvaluator
    from warp_sp.core.params import CostWeights, EvalConfig
    v = OfflineValidator(str(recorded), 5, n_samples=16, seed=3, batch=2)
    assert v.n_frames == 5 and np.all(np.isfinite(v.expert_cost))
    torch.manual_seed(0)
    m = CVAE(CVAEConfig(width_mult=0.125)).eval()
    rec = v(m)
    man = json.load(open(recorded / "manifest.json"))
    ev = BatchEvaluator(EvalConfig(weights=CostWeights(**man["cost_weights"])), cpu_threads=1)
    feas, cost, expert = [], [], []
    for k in range(v.n_frames):
        with torch.no_grad():
            x = m.decode_prior(m.encode_context(v.bevs[k:k + 1]), v._eps[k]).numpy()
        ev.set_problem(v.problems[k])
        r = ev.evaluate(x)
        feas.append(np.asarray(r.feasible).copy())
        cost.append(np.where(r.feasible, r.cost, np.inf))
        ev.set_problem(v.problems[k])
        expert.append(float(ev.evaluate(v.labels[k:k + 1]).cost[0]))
    assert np.allclose(v.expert_cost, expert, rtol=1e-6)
    ref = score_samples(np.array(feas), np.array(cost), np.array(expert))
    for k in ("oval_feasible_share", "oval_pB", "oval_n_frames"):
        assert rec[k] == ref[k], k
    for k in ("oval_cost_ratio_median", "oval_cost_ratio_mean"):
        assert rec[k] == pytest.approx(ref[k], rel=1e-5, nan_ok=True), k
    assert np.array_equal(v.sample(m), v.sample(m))  # fixed noise: the metric moves only with the model
    # a temperature scales that noise, as the sampler does (warp_sp.planners.sparse.CVAESampler)
    with torch.no_grad():
        hot = m.decode_prior(m.encode_context(v.bevs[:1]), 2.0 * v._eps[0]).numpy()
    assert np.allclose(v.sample(m, temperature=2.0)[0], hot, atol=1e-5)
    assert not np.allclose(v.sample(m, temperature=2.0), v.sample(m))


def test_training_selects_by_the_offline_metric(tmp_path):
    from training.train import main
    data = make_synthetic_dataset(tmp_path / "ds", n_scenes=3, n_samples=18, seed=2, image_size=64, use_bev=True)
    out = tmp_path / "r"
    s = main(_args(data, out, "--epochs", 2, "--max-train-batches", 1, "--offline-val", 4))
    assert s["select"] == "offline" and len(s["best_key"]) == 2
    hist = [json.loads(line) for line in open(out / "history.jsonl")]
    keys = [(h["oval_pB"], h["oval_cost_ratio_median"]) for h in hist]
    assert all(h["oval_n_frames"] >= 1 for h in hist)
    _, _, extra = load_checkpoint(out / "best.pt")
    assert tuple(extra["key"]) == min(keys) and extra["epoch"] == 1 + keys.index(min(keys))
    with pytest.raises(SystemExit):
        main(_args(data, tmp_path / "q", "--select", "offline"))


# ----------------------------------------------------------------------------------------------
# The device round trip: $OUT limits, restore, and the device script on the CPU
# ----------------------------------------------------------------------------------------------
def _fake_runs(root, sizes_mib, random=True):
    """Run folders with weight files of the given sizes: random bytes, or sparse zeros (sizes only)."""
    for name, (best, last) in sizes_mib.items():
        d = root / name
        d.mkdir(parents=True)
        (d / "history.jsonl").write_text(json.dumps({"epoch": 1, "name": name}) + "\n")
        (d / "train.log").write_text(f"log of {name}\n")
        for f, mib in (("best_fp16.pt", best), ("last.pt", last)):
            if mib:
                with open(d / f, "wb") as fh:
                    if random:
                        fh.write(os.urandom(int(mib * 2 ** 20)))
                    else:
                        fh.truncate(int(mib * 2 ** 20))


def test_pack_respects_the_out_limits_and_restores_byte_for_byte(tmp_path):
    import hashlib

    from tools.remote.device_io import pack, plan, restore
    runs = tmp_path / "runs"
    # four full-width models: fp16 weights 22 MiB, resume state 132 MiB each
    _fake_runs(runs, {"full": (22, 132), "no_gen": (22, 132), "std_prior": (22, 132), "ego": (22, 132)}, random=False)
    p = plan(str(runs), ["full", "no_gen", "std_prior", "ego"])
    assert [(i["name"], i["n_parts"]) for i in p["items"]] == [("summary.tgz", 1), ("full.best.tar", 2),
                                                                ("no_gen.best.tar", 2)]
    assert {x["name"] for x in p["left_out"]} == {"std_prior.best.tar", "ego.best.tar", "full.last.tar",
                                                   "no_gen.last.tar", "std_prior.last.tar", "ego.last.tar"}
    out = tmp_path / "out"
    info = pack(str(runs), str(out), ["full", "no_gen", "std_prior", "ego"])
    files = sorted(os.listdir(out))
    assert files == ["full.best.tar.00", "full.best.tar.01", "no_gen.best.tar.00", "no_gen.best.tar.01",
                     "summary.tgz"]
    sizes = [os.path.getsize(out / f) for f in files]
    assert len(files) <= 8 and max(sizes) <= 16 * 2 ** 20 and sum(sizes) <= 64 * 2 ** 20
    assert len(info["left_out"]) == 6
    # small runs: everything fits; an unchanged item is not rewritten; a dropped one is removed
    runs2 = tmp_path / "runs2"
    _fake_runs(runs2, {"a": (2, 17), "b": (1, 2)})
    out2 = tmp_path / "out2"
    pack(str(runs2), str(out2), ["a", "b"])
    # small weights (<= a quarter of a file) travel together, in one file
    assert sorted(os.listdir(out2)) == ["a.last.tar.00", "a.last.tar.01", "b.last.tar", "small.best.tar",
                                        "summary.tgz"]
    t = os.stat(out2 / "small.best.tar").st_mtime_ns
    (runs2 / "b" / "last.pt").unlink()
    pack(str(runs2), str(out2), ["a", "b"])
    assert os.stat(out2 / "small.best.tar").st_mtime_ns == t and not (out2 / "b.last.tar").exists()
    back = tmp_path / "back"
    assert restore(str(out2), str(back)) == ["a", "b"]
    digest = lambda f: hashlib.sha256(open(f, "rb").read()).hexdigest()  # noqa: E731
    for rel in ("a/best_fp16.pt", "a/last.pt", "b/best_fp16.pt", "a/history.jsonl", "b/train.log"):
        assert digest(back / rel) == digest(runs2 / rel), rel
    (out2 / "a.last.tar.01").unlink()
    with pytest.raises(ValueError, match="incomplete"):
        restore(str(out2), str(tmp_path / "back2"))


@pytest.mark.slow
def test_device_script_on_the_cpu_trains_packs_and_resumes(tmp_path):
    """tools/remote/train_gpu.sh with a CPU device override and a tiny model: smoke run, training, $OUT
    within its limits; a second call restores the first call's $OUT and continues the run."""
    data = make_synthetic_dataset(tmp_path / "ds", n_scenes=3, n_samples=24, seed=5, image_size=64, use_bev=True)
    env = {**os.environ, "RESERVE_S": "5", "PYTHON": sys.executable}
    base = ["bash", str(REPO / "tools" / "remote" / "train_gpu.sh"), "--data", str(data), "--device", "cpu",
            "--models", "tiny:std_prior:0.125:-:2.5", "--batch", "8", "--workers", "0", "--minutes", "4"]
    out1 = tmp_path / "out1"
    p = subprocess.run(base + ["--epochs", "1", "--runs", str(tmp_path / "runs1"), "--out", str(out1)], cwd=REPO,
                       env=env, capture_output=True, text=True, timeout=400)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-2000:]
    assert "== smoke run finished an epoch" in p.stdout and "[tiny] epoch 1/1 " in p.stdout
    # the spec's 5th field is the model's free nats, stored in its config
    assert json.load(open(tmp_path / "runs1" / "tiny" / "config.json"))["model"]["kl_free_nats"] == 2.5
    files = sorted(os.listdir(out1))
    assert files == ["summary.tgz", "tiny.best.tar", "tiny.last.tar"]
    assert sum(os.path.getsize(out1 / f) for f in files) <= 64 * 2 ** 20
    out2 = tmp_path / "out2"
    p = subprocess.run(base + ["--epochs", "2", "--no-smoke", "--resume-from", str(out1), "--runs",
                               str(tmp_path / "runs2"), "--out", str(out2)], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=400)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-2000:]
    assert "[tiny] resuming from" in p.stdout and "[tiny] epoch 2/2 " in p.stdout and "== smoke run" not in p.stdout
    hist = [json.loads(line) for line in open(tmp_path / "runs2" / "tiny" / "history.jsonl")]
    assert [h["epoch"] for h in hist] == [1, 2]
    bad = subprocess.run(["bash", str(REPO / "tools" / "remote" / "train_gpu.sh"), "--data", str(tmp_path / "nothing"),
                          "--out", str(tmp_path / "o")], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "samples.npz" in bad.stderr
    bad = subprocess.run(["bash", str(REPO / "tools" / "remote" / "train_gpu.sh"), "--data", str(data), "--models", "a:full:0.25:-:x",
                          "--out", str(tmp_path / "o")], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "FREE_NATS" in bad.stderr


def test_best_of_k_metric_kept_epochs_and_selection(tmp_path):
    """val_bestof_mse: the smallest of K prior-sample errors, so below the one-sample error; every
    validated epoch's fp16 weights kept under epochs/; best.pt selected on it."""
    from training.train import main
    data = make_synthetic_dataset(tmp_path / "ds", n_scenes=4, n_samples=40, seed=0, image_size=64)
    out = tmp_path / "run"
    s = main(_args(data, out, "--epochs", 2, "--val-best-of", 32, "--keep-epochs", "--select", "val_bestof_mse"))
    assert s["finished"]
    hist = [json.loads(line) for line in open(out / "history.jsonl")]
    for h in hist:
        assert h["val_bestof_k"] == 32 and 0 <= h["val_bestof_mse"] < h["val_prior_mse"]
    for e in (1, 2):
        m, cfg, extra = load_checkpoint(out / "epochs" / f"epoch_{e:03d}_fp16.pt")
        assert extra["epoch"] == e and extra["record"]["val_bestof_mse"] == pytest.approx(hist[e - 1]["val_bestof_mse"])
    _, _, extra = load_checkpoint(out / "best.pt")
    assert extra["metric"] == "val_bestof_mse"
    assert extra["value"] == pytest.approx(min(h["val_bestof_mse"] for h in hist))
    with pytest.raises(SystemExit, match="val-best-of"):
        main(_args(data, tmp_path / "r2", "--val-best-of", 0, "--select", "val_bestof_mse"))


def test_pack_brings_kept_epochs_after_the_best_weights_and_restores_them(tmp_path):
    import hashlib

    from tools.remote.device_io import pack, plan, restore
    runs = tmp_path / "runs"
    _fake_runs(runs, {"a": (2, 12), "b": (2, 12)})
    for r, n in (("a", 3), ("b", 2)):
        (runs / r / "epochs").mkdir()
        for e in range(1, n + 1):
            (runs / r / "epochs" / f"epoch_{e:03d}_fp16.pt").write_bytes(os.urandom(2 * 2 ** 20))
    p = plan(str(runs), ["a", "b"])
    names = [i["name"] for i in p["items"]]
    assert names[:4] == ["summary.tgz", "small.best.tar", "a.epochs.tar", "b.epochs.tar"]
    assert next(i for i in p["items"] if i["name"] == "a.epochs.tar")["sources"] == \
        [str(runs / "a" / "epochs" / f"epoch_{e:03d}_fp16.pt") for e in (1, 2, 3)]
    out = tmp_path / "out"
    pack(str(runs), str(out), ["a", "b"])
    back = tmp_path / "back"
    restore(str(out), str(back))
    digest = lambda f: hashlib.sha256(open(f, "rb").read()).hexdigest()  # noqa: E731
    for rel in ("a/epochs/epoch_003_fp16.pt", "b/epochs/epoch_001_fp16.pt"):
        assert digest(back / rel) == digest(runs / rel), rel
