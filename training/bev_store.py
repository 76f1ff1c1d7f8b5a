"""Pre-rendered BEV stacks of a dataset: render every sample once, train many models from it.

Training several CVAEs side by side on the GPU machine was bound by BEV rendering in the
DataLoader workers (about 1 800 samples/s on 16 cores for all models together), not by the GPU.
The renders are deterministic (scene, step, ego pose), so rendering every sample once into one
uint8 array and reading rows from it gives the same images at memory speed, shared by every
model and epoch through the page cache.

Files (``OUT`` is the array file)::

    OUT        .npy, uint8 (n_samples, C, S, S), row i = the BEV stack of samples.npz row i
    OUT.json   {"format", "samples_sha1", "n", "shape", "bev_config", "wall_s", "workers", ...}

A store whose ``samples_sha1`` differs from the dataset's ``samples.npz`` is refused (it was
rendered for other samples).  Sizes: 3 x 256 x 256 = 192 KiB per sample, so ~100 000 samples
take ~19 GiB of disk (the GPU machine has 64 GiB; keep it off a small /dev/shm).

    python -m training.bev_store --data DIR --out /tmp/bev.npy --workers 15
    python -m training.train --data DIR --bev-store /tmp/bev.npy ...
"""
from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing as mp
import os
import sys
import time
from typing import Optional, Sequence

import numpy as np

__all__ = ["BEV_STORE_FORMAT", "BevStore", "BevStoreError", "render_store", "samples_sha1"]

BEV_STORE_FORMAT = "warp_sp.bev_store/1"


class BevStoreError(ValueError):
    """A store that does not belong to the dataset, or a bad store file."""


def samples_sha1(data_dir: str | os.PathLike) -> str:
    h = hashlib.sha1()
    with open(os.path.join(os.fspath(data_dir), "samples.npz"), "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _meta_path(path: str) -> str:
    return os.fspath(path) + ".json"


# -- rendering ---------------------------------------------------------------------------------
_W: dict = {}


def _worker_setup(data_dir: str, out: str) -> None:
    import torch

    torch.set_num_threads(1)
    try:
        import cv2

        cv2.setNumThreads(1)  # a spawned worker: no inherited OpenCV pool (see training/dataset.py)
    except ImportError:
        pass
    from training.dataset import ExpertDataset

    _W["ds"] = ExpertDataset(data_dir, "all", max_cached_scenes=8)
    _W["out"] = np.load(out, mmap_mode="r+")


def _render_rows(rows: np.ndarray) -> int:
    ds, out = _W["ds"], _W["out"]
    for i in rows:
        out[i] = ds.render(int(i))
    out.flush()
    return len(rows)


def render_store(data_dir: str | os.PathLike, out: str | os.PathLike, workers: int = 1, chunk: int = 64,
                 progress: bool = True) -> dict:
    """Render every sample of ``data_dir`` into the store ``out`` with ``workers`` spawned processes
    (rows grouped by scenario, so each worker's renderer cache is reused); returns the metadata."""
    from training.dataset import ExpertDataset

    data_dir, out = os.fspath(data_dir), os.fspath(out)
    if not (isinstance(workers, int) and workers >= 1):
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    t0 = time.time()
    ds = ExpertDataset(data_dir, "all")
    n = len(ds)
    if n == 0:
        raise BevStoreError(f"{data_dir}: no samples to render")
    shape = tuple(int(x) for x in ds.image_shape)
    arr = np.lib.format.open_memmap(out, mode="w+", dtype=np.uint8, shape=(n,) + shape)
    del arr
    order = np.lexsort((ds.step, ds.scenario_index))  # by scenario, then step
    chunks = [order[k:k + chunk] for k in range(0, n, chunk)]
    done = 0
    last = t0
    if workers == 1:
        _worker_setup(data_dir, out)
        it = map(_render_rows, chunks)
        pool = None
    else:
        pool = mp.get_context("spawn").Pool(workers, initializer=_worker_setup, initargs=(data_dir, out))
        it = pool.imap_unordered(_render_rows, chunks)
    try:
        for k in it:
            done += k
            now = time.time()
            if progress and (now - last > 15 or done == n):
                last = now
                rate = done / max(now - t0, 1e-9)
                print(f"bev store: {done}/{n} rendered, {rate:.0f} samples/s, ETA {(n - done) / rate:.0f} s",
                      flush=True)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
        _W.clear()
    meta = {"format": BEV_STORE_FORMAT, "samples_sha1": samples_sha1(data_dir), "n": n, "shape": list(shape),
            "bev_config": ds.bev_config, "data": os.path.abspath(data_dir), "wall_s": round(time.time() - t0, 2),
            "workers": workers, "samples_per_s": round(n / max(time.time() - t0, 1e-9), 1),
            "bytes": int(os.path.getsize(out))}
    with open(_meta_path(out), "w") as f:
        json.dump(meta, f, indent=2)
    return meta


# -- reading -----------------------------------------------------------------------------------
class BevStore:
    """A ``render_fn`` for ``ExpertDataset`` that reads the stored stack of the request's row.

    Checks at construction that the store was rendered from this dataset's samples.npz (and its
    row count); the array is memory-mapped lazily in each process (picklable for DataLoader
    workers)."""

    def __init__(self, path: str | os.PathLike, data_dir: str | os.PathLike) -> None:
        self.path = os.fspath(path)
        meta_path = _meta_path(self.path)
        if not (os.path.isfile(self.path) and os.path.isfile(meta_path)):
            raise BevStoreError(f"{self.path}: no BEV store there (render it: python -m training.bev_store "
                                f"--data {os.fspath(data_dir)} --out {self.path})")
        with open(meta_path) as f:
            self.meta = json.load(f)
        if self.meta.get("format") != BEV_STORE_FORMAT:
            raise BevStoreError(f"{meta_path}: format {self.meta.get('format')!r}, expected {BEV_STORE_FORMAT!r}")
        sha = samples_sha1(data_dir)
        if self.meta.get("samples_sha1") != sha:
            raise BevStoreError(f"{self.path}: rendered for other samples than {os.fspath(data_dir)}/samples.npz "
                                f"(sha1 {str(self.meta.get('samples_sha1'))[:12]} != {sha[:12]}); render it again")
        mpath = os.path.join(os.fspath(data_dir), "manifest.json")
        if os.path.isfile(mpath):
            from training.dataset import dataset_bev_config

            with open(mpath) as f:
                want = dataset_bev_config(json.load(f))
            if dict(self.meta.get("bev_config") or {}) != want:
                raise BevStoreError(f"{self.path}: rendered with other BEV settings than {mpath} gives; render it again")
        self._arr: Optional[np.ndarray] = None
        self._pid = -1
        arr = self._array()
        if arr.shape[0] != int(self.meta["n"]) or list(arr.shape[1:]) != list(self.meta["shape"]):
            raise BevStoreError(f"{self.path}: array {arr.shape} does not match its metadata")

    def _array(self) -> np.ndarray:
        if self._arr is None or self._pid != os.getpid():
            self._arr = np.load(self.path, mmap_mode="r")
            self._pid = os.getpid()
        return self._arr

    def __getstate__(self) -> dict:
        st = self.__dict__.copy()
        st["_arr"], st["_pid"] = None, -1
        return st

    @property
    def bev_config(self) -> dict:
        return dict(self.meta.get("bev_config") or {})

    def __call__(self, req) -> np.ndarray:
        return np.array(self._array()[int(req.index)])


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.bev_store", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="dataset folder (samples.npz, scenes/, manifest.json)")
    p.add_argument("--out", required=True, help="the store's .npy file (OUT.json is written beside it)")
    p.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2) - 1))
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if a.workers < 1:
        print(f"error: --workers must be >= 1, got {a.workers}", file=sys.stderr)
        return 2
    if not os.path.isfile(os.path.join(a.data, "samples.npz")):
        print(f"error: --data {a.data}: no samples.npz there", file=sys.stderr)
        return 2
    out_dir = os.path.dirname(os.path.abspath(a.out))
    if not os.path.isdir(out_dir):
        print(f"error: --out {a.out}: folder {out_dir} does not exist", file=sys.stderr)
        return 2
    try:
        meta = render_store(a.data, a.out, a.workers, progress=not a.no_progress)
    except (BevStoreError, ValueError, FileNotFoundError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(json.dumps({k: meta[k] for k in ("n", "shape", "wall_s", "samples_per_s", "bytes", "workers")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
