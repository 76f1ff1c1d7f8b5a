"""Pre-rendered BEV stores (training/bev_store.py): the same images as rendering on the fly, the
same training run, and refusal of a store that belongs to other samples or BEV settings."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from training.bev_store import BevStore, BevStoreError, main as store_main, render_store
from training.dataset import ExpertDataset, make_synthetic_dataset


@pytest.fixture(autouse=True)
def _threads():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def real_bev_data(tmp_path_factory):
    """Real warp_sp.scenes.bev scenes (synthetic roads and traffic, rendered by BevRenderer)."""
    return make_synthetic_dataset(tmp_path_factory.mktemp("bs") / "ds", n_scenes=3, n_samples=20, seed=4,
                                  image_size=64, use_bev=True)


def test_store_rows_equal_on_the_fly_renders_with_two_workers(real_bev_data, tmp_path):
    out = tmp_path / "bev.npy"
    meta = render_store(real_bev_data, out, workers=2, chunk=7, progress=False)
    ds = ExpertDataset(real_bev_data, "all")
    assert meta["n"] == len(ds) == 20 and meta["shape"] == [3, 64, 64]
    arr = np.load(out)
    assert arr.dtype == np.uint8 and arr.shape == (20, 3, 64, 64)
    for i in range(len(ds)):
        np.testing.assert_array_equal(arr[i], ds.render(i))
    assert arr.any()  # not an empty array that matches empty renders by accident
    # as a render_fn: the train / val splits read their own rows (row = samples.npz index)
    store = BevStore(out, real_bev_data)
    for split in ("train", "val"):
        plain, stored = ExpertDataset(real_bev_data, split), ExpertDataset(real_bev_data, split, render_fn=store)
        assert len(plain) == len(stored) > 0
        for i in range(len(plain)):
            np.testing.assert_array_equal(plain[i][0].numpy(), stored[i][0].numpy())
            np.testing.assert_array_equal(plain[i][1].numpy(), stored[i][1].numpy())


def test_training_from_the_store_equals_training_from_renders(real_bev_data, tmp_path):
    from training.train import main

    render_store(real_bev_data, tmp_path / "bev.npy", workers=1, progress=False)
    common = ["--data", str(real_bev_data), "--smoke", "--no-progress", "--device", "cpu", "--threads", "1",
              "--seed", "5", "--epochs", "1"]
    a = main(common + ["--out", str(tmp_path / "a")])
    b = main(common + ["--out", str(tmp_path / "b"), "--bev-store", str(tmp_path / "bev.npy"), "--workers", "2"])
    assert a["finished"] and b["finished"]
    sa = torch.load(tmp_path / "a" / "last.pt", weights_only=True)["state_dict"]
    sb = torch.load(tmp_path / "b" / "last.pt", weights_only=True)["state_dict"]
    for k in sa:
        torch.testing.assert_close(sa[k], sb[k], rtol=0, atol=0, msg=k)


def test_a_store_of_other_samples_or_settings_is_refused(real_bev_data, tmp_path):
    out = tmp_path / "bev.npy"
    render_store(real_bev_data, out, workers=1, progress=False)
    other = make_synthetic_dataset(tmp_path / "other", n_scenes=2, n_samples=10, seed=9, image_size=64, use_bev=True)
    with pytest.raises(BevStoreError, match="other samples"):
        BevStore(out, other)
    meta = json.loads((tmp_path / "bev.npy.json").read_text())
    meta["bev_config"] = dict(meta["bev_config"], extent_m=50.0)
    (tmp_path / "bev.npy.json").write_text(json.dumps(meta))
    with pytest.raises(BevStoreError, match="BEV settings"):
        BevStore(out, real_bev_data)
    with pytest.raises(BevStoreError, match="no BEV store"):
        BevStore(tmp_path / "missing.npy", real_bev_data)


def test_cli_bad_input_is_one_line(tmp_path, capsys):
    assert store_main(["--data", str(tmp_path / "nope"), "--out", str(tmp_path / "x.npy")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope" in err[0] and "samples.npz" in err[0]
