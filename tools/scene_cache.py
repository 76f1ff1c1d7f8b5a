#!/usr/bin/env python
"""The scene cache's command line: ``python tools/scene_cache.py build|pack|export-bev|info``.

``build`` builds (or refreshes) the cache entries of splits or of files (needs CommonRoad), ``pack``
splits a cache folder into chunk folders of at most a given size, ``export-bev`` writes the BEV map
arrays of the cached scenes in the expert recorder's layout, ``info`` counts a folder.  The format
is ``warp_sp.scenes.scene_cache``'s.  Example (train + val, compact, two processes)::

    python tools/scene_cache.py build --splits train,val --out build/scene_cache/trainval --workers 2
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from warp_sp.scenes.scene_cache import (PRECISIONS, CacheConfig, CacheError, SceneCache, build_cache,  # noqa: E402
                                        code_key, export_bev, pack_chunks)


def _select_files(args) -> list:
    from warp_sp.scenes.splits import SHARED_SCENARIOS, load_split

    if args.files:
        missing = [f for f in args.files if not Path(f).is_file()]
        if missing:
            raise CacheError(f"--files: no such file: {missing[0]}")
        return list(args.files)
    root = Path(args.scenarios) if args.scenarios else SHARED_SCENARIOS
    if not root.is_dir():
        raise CacheError(f"--scenarios: no such folder: {root}")
    files = []
    for sp in [s.strip() for s in args.splits.split(",") if s.strip()]:
        names = load_split(sp, usable_only=not args.all)
        if args.limit:
            names = names[: args.limit]
        files += [str(root / n) for n in names]
    return files


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python tools/scene_cache.py",
                                 description="Cache built scenes as compact arrays (closed loop without CommonRoad).")
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="build / refresh the cache entries of a split or of files")
    b.add_argument("--out", required=True, metavar="DIR", help="cache folder")
    b.add_argument("--splits", default="train,val", metavar="LIST", help="splits (default train,val)")
    b.add_argument("--scenarios", default=None, metavar="DIR", help="scenario folder (default: the shared collection)")
    b.add_argument("--files", nargs="*", metavar="FILE", help="explicit scenario files instead of --splits")
    b.add_argument("--limit", type=int, default=None, metavar="K", help="at most K files per split")
    b.add_argument("--all", action="store_true", help="also the files data/usable.csv marks unusable")
    b.add_argument("--precision", choices=PRECISIONS, default="compact")
    b.add_argument("--workers", type=int, default=1, metavar="K")
    b.add_argument("--chunk-mib", type=float, default=None, metavar="MiB",
                   help="afterwards split the cache into chunk folders of at most this size (DIR/chunks/chunk-NN)")
    b.add_argument("--drop-bev", action="store_true", help="chunks without the BEV map arrays (see pack)")
    p = sub.add_parser("pack", help="split a cache folder into chunk folders")
    p.add_argument("cache", metavar="DIR")
    p.add_argument("--out", default=None, metavar="DIR", help="default: DIR/chunks")
    p.add_argument("--chunk-mib", type=float, required=True, metavar="MiB")
    p.add_argument("--drop-bev", action="store_true",
                   help="leave out the BEV map arrays (enough for the expert recorder; export-bev needs the full cache)")
    e = sub.add_parser("export-bev", help="write <id>.npz BevScene arrays of the cached scenes (recorder layout)")
    e.add_argument("cache", metavar="DIR")
    e.add_argument("--out", required=True, metavar="DIR")
    i = sub.add_parser("info", help="counts and sizes of a cache folder")
    i.add_argument("cache", metavar="DIR")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "build":
            if args.workers < 1:
                ap.error("--workers must be >= 1")
            from warp_sp.scenes.splits import split_of_files
            files = _select_files(args)
            t = time.perf_counter()
            res = build_cache(files, args.out, CacheConfig(precision=args.precision), workers=args.workers,
                              splits=split_of_files())
            res["MiB"] = res["bytes"] / 2 ** 20
            if args.chunk_mib:
                from warp_sp.scenes.scenario import scenario_id_of
                res["chunks"] = pack_chunks(args.out, Path(args.out) / "chunks", args.chunk_mib,
                                            ids=[scenario_id_of(f) for f in files], drop_bev=args.drop_bev)
            res["wall_s"] = time.perf_counter() - t
            print(json.dumps(res, indent=1))
        elif args.cmd == "pack":
            res = pack_chunks(args.cache, args.out or Path(args.cache) / "chunks", args.chunk_mib,
                              drop_bev=args.drop_bev)
            print(json.dumps([{"folder": f, "entries": n, "MiB": b / 2 ** 20} for f, n, b in res], indent=1))
        elif args.cmd == "export-bev":
            print(json.dumps({"written": export_bev(args.cache, args.out)}))
        else:
            c = SceneCache(args.cache, code=None)
            ok = [e for e in c.entries.values() if e.get("status") == "ok"]
            print(json.dumps({"folder": str(c.folder), "entries": len(c), "ok": len(ok), "skipped": len(c) - len(ok),
                              "MiB": c.nbytes() / 2 ** 20, "code_key": c.index.get("code_key"),
                              "this_checkout": code_key(), "precision": c.index.get("precision")}, indent=1))
    except CacheError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
