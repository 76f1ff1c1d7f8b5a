#!/usr/bin/env python
"""Build the scene cache of a split or of files: ``python tools/build_scene_cache.py build --out DIR ...``.

The same as ``python -m warp_sp.scenes.scene_cache`` (sub-commands build, pack, export-bev, info); see
``warp_sp.scenes.scene_cache`` for the format.  Example (train + val, compact, two processes, chunks of at most
12 MiB for device calls)::

    python tools/build_scene_cache.py build --splits train,val --out build/scene_cache/trainval \\
        --workers 2 --chunk-mib 12
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from warp_sp.scenes.scene_cache import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
