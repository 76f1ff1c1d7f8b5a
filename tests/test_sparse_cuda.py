"""CUDA-only checks of the Sparse Planner's CUDA-graph sampler (skipped without CUDA; run them on
the device machine with ``python -m pytest -q tests/test_sparse_cuda.py``)."""
import numpy as np
import pytest
import torch

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")

# |graph (bf16) - eager (fp32)| per axis, a quarter of the expert grid's spacing (0.1 m, 0.5 m/s, 0.1 s)
TOL = torch.tensor([0.025, 0.125, 0.025])


def _setup(width=0.25, seed=0, **cfg):
    from tests.test_sparse import _scene
    from warp_sp.planners.cvae import CVAE, CVAEConfig
    prob, bev = _scene(parked_at=45.0)
    torch.manual_seed(seed)
    return prob, bev, CVAE(CVAEConfig(width_mult=width, **cfg)).eval().to("cuda")


def _ctx(prob, bev, step):
    from tests.test_sparse import _ctx as ctx
    return ctx(prob, bev, step)


@pytest.mark.parametrize("width", [0.25, 1.0])
def test_graph_bf16_matches_eager_fp32(width):
    from warp_sp.planners.sparse import CVAESampler
    prob, bev, m = _setup(width)
    eager = CVAESampler(m, 64, seed=3, graph=False)
    graph = CVAESampler(m, 64, seed=3)  # the default on CUDA: graph + bf16
    assert graph.graph and graph.amp == torch.bfloat16
    for step in range(4):
        a = eager.propose(_ctx(prob, bev, step)).cpu()
        b = graph.propose(_ctx(prob, bev, step)).cpu()
        err = (a - b).abs().max(0).values
        assert bool((err <= TOL).all()), (step, err)


def test_graph_fp32_equals_eager_and_replays_reproducibly():
    from warp_sp.planners.sparse import CVAESampler
    prob, bev, m = _setup(0.25, ego_state=False)
    eager = CVAESampler(m, 32, seed=5, include_mean=True, graph=False)
    graph = CVAESampler(m, 32, seed=5, include_mean=True, graph=True, amp=None)
    outs = []
    for step in range(3):
        a = eager.propose(_ctx(prob, bev, step))
        b = graph.propose(_ctx(prob, bev, step)).clone()
        assert torch.allclose(a, b, atol=1e-4), step
        outs.append(b)
    graph.reset()
    assert torch.equal(graph.propose(_ctx(prob, bev, 0)), outs[0])


def test_graph_sampler_in_the_planner_on_cuda():
    from warp_sp.core.evaluator import BatchEvaluator
    from warp_sp.core.params import EvalConfig
    from warp_sp.planners.sparse import make_sparse_planner
    prob, bev, m = _setup(0.25)
    planner = make_sparse_planner(64, BatchEvaluator(EvalConfig(), device="cuda:0"), model=m)
    assert planner.sampler.graph
    for step in range(3):
        res = planner.plan(_ctx(prob, bev, step))
        assert res.success and np.isfinite(res.cost)
