"""The Sparse Planner on the shared evaluator: CVAE sampling, zero-copy evaluation, fallback."""
import numpy as np
import torch

from warp_sp.bev import BevScene
from warp_sp.containers import REJECT_COLLISION, EgoState, ObstaclePrediction, PlanningProblem
from warp_sp.cvae import CVAE, CVAEConfig, save_checkpoint
from warp_sp.evaluator import BatchEvaluator
from warp_sp.params import EvalConfig
from warp_sp.planners import SamplingPlanner
from warp_sp.planning import PlanContext
from warp_sp.refpath import straight_path
from warp_sp.sparse import CVAESampler, make_sparse_planner


def _scene(parked_at=40.0):
    path = straight_path(300)
    obs = ObstaclePrediction.static([[parked_at, 0.0, 0.0, 4.5, 1.8]], n_steps=120)
    lane = np.array([[0, -1.75], [300, -1.75], [300, 1.75], [0, 1.75]], float)
    bev = BevScene.from_prediction([lane], [lane], path.xy, obs)
    prob = PlanningProblem(path, obs, EgoState(10, 8, 0, 0, 0, 0), 13.5, 0)
    return prob, bev


def _model(seed=0):
    torch.manual_seed(seed)
    return CVAE(CVAEConfig(width_mult=0.125)).eval()


class _Fixed:
    """A sampler that always proposes the same candidates (to force the fallback)."""
    name = "fixed"

    def __init__(self, cand):
        self.cand = torch.as_tensor(cand, dtype=torch.float32)

    def propose(self, ctx):
        return self.cand


def test_cvae_sampler_shapes_timings_and_box():
    prob, bev = _scene()
    s = CVAESampler(_model(), n=16)
    ctx = PlanContext(prob, 0, ego_poses=np.array([[10.0, 0.0, 0.0]]), scene=bev)
    x = s.propose(ctx)
    assert isinstance(x, torch.Tensor) and x.shape == (16, 3) and x.dtype == torch.float32
    lo, hi = torch.tensor([-1.7, 0.0, 3.0]), torch.tensor([1.7, 14.0, 5.0])
    assert bool(((x >= lo - 1e-6) & (x <= hi + 1e-6)).all())
    assert set(s.last_timings) == {"bev", "cvae"} and all(v > 0 for v in s.last_timings.values())


def test_forced_infeasible_samples_trigger_fallback_and_never_return_infeasible():
    prob, bev = _scene(parked_at=30.0)
    ev = BatchEvaluator(EvalConfig())
    # every proposal drives straight through the parked car
    bad = np.array([[0.0, 10.0, 4.0], [0.0, 12.0, 5.0], [0.1, 9.0, 3.5]], np.float32)
    from warp_sp.params import SamplingGrid
    from warp_sp.planners import GridSampler
    planner = SamplingPlanner(_Fixed(bad), ev, fallback=GridSampler(SamplingGrid.uniform(5)))
    ev.set_problem(prob)
    assert np.all(ev.evaluate(bad).reasons & REJECT_COLLISION)
    res = planner.plan(PlanContext(prob, 0, ego_poses=np.array([[10.0, 0.0, 0.0]]), scene=bev))
    assert res.success and res.fallback and res.n_evaluated == 3 + 125
    # the returned plan is feasible: re-evaluate its end state
    ev.set_problem(prob)
    chk = ev.evaluate(res.end_state[None].astype(np.float32))
    assert chk.reasons[0] == 0 and np.isclose(chk.cost[0], res.cost, rtol=1e-5)


def test_sparse_planner_with_checkpoint_plans_feasibly(tmp_path):
    prob, bev = _scene(parked_at=60.0)
    ck = tmp_path / "sp.pt"
    m = _model(1)
    save_checkpoint(ck, m, fp16=True)
    ev = BatchEvaluator(EvalConfig())
    planner = make_sparse_planner(32, ev, checkpoint=ck)
    for step in range(3):
        ctx = PlanContext(PlanningProblem(prob.path, prob.obstacles, prob.ego, 13.5, step), step,
                          ego_poses=np.array([[10.0, 0.0, 0.0]] * (step + 1)), scene=bev)
        res = planner.plan(ctx)
        assert res.success
        ev.set_problem(ctx.problem)
        assert ev.evaluate(res.end_state[None].astype(np.float32)).reasons[0] == 0
        for k in ("bev", "cvae", "evaluate", "select"):
            assert k in res.timings


def test_no_fallback_and_nothing_feasible_fails_cleanly():
    prob, bev = _scene(parked_at=12.0)  # the ego's front overlaps the parked car at once
    ev = BatchEvaluator(EvalConfig())
    planner = SamplingPlanner(_Fixed(np.array([[0.0, 5.0, 3.0]], np.float32)), ev, fallback=None)
    res = planner.plan(PlanContext(prob, 0, ego_poses=np.array([[10.0, 0.0, 0.0]]), scene=bev))
    assert not res.success and res.trajectory is None
