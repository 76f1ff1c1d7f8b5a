import os
from pathlib import Path

os.environ.setdefault("WARP_CACHE_PATH", str(Path(__file__).resolve().parents[1] / ".warp_cache"))


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def bundled_scenes():
    """The 13 bundled scenarios as built scenes, built once per session (needs CommonRoad)."""
    from warp_sp.scenes.scenario import build_scene
    return [build_scene(p) for p in sorted((Path(__file__).resolve().parents[1] / "data" / "scenarios").glob("*.xml.gz"))]


@pytest.fixture(scope="session")
def cpu_ev():
    """A CPU evaluator with the default config ("ours") and 2 Warp threads."""
    from warp_sp.core.evaluator import BatchEvaluator
    from warp_sp.core.params import EvalConfig
    return BatchEvaluator(EvalConfig(), device="cpu", cpu_threads=2)


@pytest.fixture(scope="session")
def bundled_cached(bundled_scenes):
    """The 13 bundled scenarios as cached scenes (``warp_sp.scenes.scene_cache.cache_scene``: the
    arrays the GPU machine runs on), built once per session."""
    from warp_sp.scenes.scene_cache import cache_scene
    return [cache_scene(s) for s in bundled_scenes]
