"""The Sparse Planner on the shared evaluator: CVAE sampling, zero-copy evaluation, fallback."""
import numpy as np
import torch

from warp_sp.scenes.bev import BevScene
from warp_sp.core.containers import REJECT_COLLISION, EgoState, ObstaclePrediction, PlanningProblem
from warp_sp.planners.cvae import CVAE, CVAEConfig, save_checkpoint
from warp_sp.core.evaluator import BatchEvaluator
from warp_sp.core.params import EvalConfig
from warp_sp.planners.sampling import SamplingPlanner
from warp_sp.planners.base import PlanContext
from warp_sp.core.refpath import straight_path
from warp_sp.planners.options import PlannerOptions
from warp_sp.planners.sparse import CVAESampler, make_sparse_planner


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
    from warp_sp.core.params import SamplingGrid
    from warp_sp.planners.sampling import GridSampler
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
    planner = make_sparse_planner(32, ev, PlannerOptions(checkpoint=str(ck)))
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


# ----------------------------------------------------------------------------------------------
# CVAESampler: graph-path code, seeds, BEV contract, sampling box, scene cache
# ----------------------------------------------------------------------------------------------
import pytest  # noqa: E402

from warp_sp.scenes.bev import BevConfig, BevRenderer  # noqa: E402
from warp_sp.planners.cvae import CheckpointError, load_checkpoint  # noqa: E402
from warp_sp.planners.sparse import DEFAULT_CHECKPOINT, bev_config_of, bev_scene_of, check_bev_contract  # noqa: E402


def _ctx(prob, bev, step):
    poses = np.array([[10.0 + 0.8 * k, 0.1 * k, 0.0] for k in range(step + 1)])
    return PlanContext(PlanningProblem(prob.path, prob.obstacles, prob.ego, 13.5, step), step, ego_poses=poses,
                       scene=bev)


def test_static_buffer_path_equals_eager_and_is_seeded():
    """On the CPU the graph path runs its static-buffer code without capture: same noise stream,
    same math as CVAE.sample, so the samples are identical; reset() replays the sequence."""
    torch.set_num_threads(1)
    prob, bev = _scene(parked_at=50.0)
    m = _model(2)
    eager = CVAESampler(m, 24, include_mean=True, seed=7, graph=False)
    static = CVAESampler(m, 24, include_mean=True, seed=7, graph=True)
    assert static.graph and static.amp is None and not eager.graph  # fp32 on the CPU
    first = []
    for step in range(3):
        a, b = eager.propose(_ctx(prob, bev, step)), static.propose(_ctx(prob, bev, step)).clone()
        assert a.shape == b.shape == (24, 3) and b.dtype == torch.float32
        assert torch.equal(a, b), step
        first.append(b)
    assert not torch.equal(first[0][1:], first[1][1:])  # fresh noise every cycle
    static.reset()
    assert torch.equal(static.propose(_ctx(prob, bev, 0)), first[0])  # seeded, reproducible
    other = CVAESampler(m, 24, include_mean=True, seed=8, graph=True)
    x = other.propose(_ctx(prob, bev, 0))
    assert torch.equal(x[0], first[0][0]) and not torch.equal(x[1:], first[0][1:])  # row 0 = prior mean
    # the output is the prior decode of that very noise
    g = torch.Generator().manual_seed(7)
    ref = m.sample(torch.from_numpy(static.render(_ctx(prob, bev, 0))).unsqueeze(0), 24, include_mean=True,
                   generator=g)
    assert torch.equal(ref, first[0])


def test_a_v_target_model_is_fed_the_cycles_target_speed():
    """CVAEConfig.ego_v_target: the sampler passes the problem's v_target as the 5th ego feature,
    the same as sampling the model by hand with ego_features(frenet, v_target)."""
    from warp_sp.planners.cvae import ego_features
    torch.set_num_threads(1)
    prob, bev = _scene(parked_at=50.0)
    torch.manual_seed(4)
    m = CVAE(CVAEConfig(width_mult=0.125, ego_state=True, ego_v_target=True)).eval()
    s = CVAESampler(m, 16, seed=7, graph=False)
    out = {}
    for vt in (13.5, 28.0):
        c = _ctx(prob, bev, 0)
        c = PlanContext(PlanningProblem(prob.path, prob.obstacles, prob.ego, vt, 0), 0, ego_poses=c.ego_poses, scene=bev)
        s.reset()
        out[vt] = s.propose(c).clone()
        g = torch.Generator().manual_seed(7)
        ref = m.sample(torch.from_numpy(s.render(c)).unsqueeze(0), 16, generator=g,
                       ego=ego_features(prob.ego.as_array(), vt))
        assert torch.equal(out[vt], ref), vt
    assert not torch.equal(out[13.5], out[28.0])


def test_temperature_scales_the_prior_noise_on_both_paths():
    """temperature tau: the samples are the decodes of mu + tau sigma eps for the same eps, on the
    eager and the static-buffer path alike; the prior-mean row stays; tau must be > 0."""
    torch.set_num_threads(1)
    prob, bev = _scene(parked_at=50.0)
    m = _model(2)
    ref = CVAESampler(m, 24, include_mean=True, seed=7, graph=False)
    eager = CVAESampler(m, 24, include_mean=True, seed=7, graph=False, temperature=2.5)
    static = CVAESampler(m, 24, include_mean=True, seed=7, graph=True, temperature=2.5)
    c = _ctx(prob, bev, 0)
    x1, a, b = ref.propose(c).clone(), eager.propose(c).clone(), static.propose(c).clone()
    assert torch.equal(a, b) and torch.equal(a[0], x1[0])  # row 0: the prior mean, whatever tau
    # by hand: the same noise, scaled
    g = torch.Generator().manual_seed(7)
    eps = torch.randn((24, m.config.latent_dim), generator=g) * 2.5
    eps[0] = 0.0
    img = torch.from_numpy(ref.render(c)).unsqueeze(0)
    assert torch.allclose(a, m.decode_prior(m.encode_context(img), eps), atol=1e-6)
    assert not torch.equal(a[1:], x1[1:])
    with pytest.raises(ValueError, match="temperature"):
        CVAESampler(m, 4, temperature=0.0)
    # the lockstep batch (one encode of all stacks) applies it too, per slot's own noise stream
    from warp_sp.planners.sparse import cvae_propose_batch
    mk = lambda seed: CVAESampler(m, 24, include_mean=True, seed=seed, graph=False, temperature=2.5)  # noqa: E731
    batch = cvae_propose_batch([mk(7), mk(8)], [c, _ctx(prob, bev, 1)])
    alone = torch.stack([mk(7).propose(c), mk(8).propose(_ctx(prob, bev, 1))])
    assert torch.allclose(batch, alone, atol=1e-4) and torch.allclose(batch[0], a, atol=1e-4)


def test_bev_contract_is_checked_when_the_sampler_is_built(tmp_path):
    prob, bev = _scene()
    small = CVAE(CVAEConfig(width_mult=0.125, image_size=64, n_bev_tokens=4,
                            bev=BevConfig(size_px=64).to_dict())).eval()
    assert bev_config_of(small.config) == BevConfig(size_px=64)
    s = CVAESampler(small, 8)  # renders what the model was trained on
    assert s.bev_config == BevConfig(size_px=64) and s.propose(_ctx(prob, bev, 0)).shape == (8, 3)
    with pytest.raises(CheckpointError, match="trained on BEVs of 64 px, 100 m, 3 frames.*256 px"):
        CVAESampler(small, 8, bev_config=BevConfig())
    ck = tmp_path / "smoke64.pt"
    save_checkpoint(ck, small)
    ev = BatchEvaluator(EvalConfig())
    with pytest.raises(CheckpointError) as e:
        make_sparse_planner(8, ev, PlannerOptions(checkpoint=str(ck)), bev_config=BevConfig())
    assert str(ck) in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(CheckpointError, match="v_route=90"):
        check_bev_contract(small.config, BevConfig(size_px=64, v_route=90))
    # a checkpoint from before the contract (no BEV settings in its config): the default BEV at its image size
    old = tmp_path / "legacy.pt"
    save_checkpoint(old, CVAE(CVAEConfig(width_mult=0.125)).eval())
    legacy, cfg, _ = load_checkpoint(old)
    assert cfg.bev == () and bev_config_of(cfg) == BevConfig(size_px=cfg.image_size, n_frames=cfg.in_channels)
    assert make_sparse_planner(4, ev, model=legacy).sampler.bev_config == BevConfig(size_px=cfg.image_size)


def test_the_sampling_box_comes_from_the_checkpoint():
    prob, bev = _scene(parked_at=80.0)
    box = dict(box_lo=(-1.0, 2.0, 3.0), box_hi=(1.0, 12.0, 6.0))  # another T range
    m = CVAE(CVAEConfig(width_mult=0.125, **box)).eval()
    with pytest.raises(CheckpointError, match="max_horizon = 5"):
        make_sparse_planner(16, BatchEvaluator(EvalConfig()), model=m)
    # the CVAE's samples (no uniform share here: those lie in the scene's box, see the next test)
    planner = make_sparse_planner(16, BatchEvaluator(EvalConfig(max_horizon=6.0)), PlannerOptions(sp_uniform_share=0.0),
                                  model=m)
    x = planner.sampler.propose(_ctx(prob, bev, 0))
    lo, hi = torch.tensor(box["box_lo"]), torch.tensor(box["box_hi"])
    assert bool(((x >= lo - 1e-6) & (x <= hi + 1e-6)).all())
    assert planner.plan(_ctx(prob, bev, 0)).success


def test_sp_mixes_uniform_samples_drawn_in_the_scenes_box():
    import zlib
    from warp_sp.planners.sparse import CVAESampler, MixtureSampler, uniform_count
    from warp_sp.planners.uniform import UniformSampler
    assert [uniform_count(n, s) for n, s in ((1, 0.25), (16, 0.25), (64, 0.25), (2, 0.9), (5, 1.0), (8, 0.0))] == \
        [0, 4, 16, 1, 5, 0]
    prob, bev = _scene(parked_at=80.0)
    m = CVAE(CVAEConfig(width_mult=0.125)).eval()
    ev = BatchEvaluator(EvalConfig())
    planner = make_sparse_planner(16, ev, PlannerOptions(sp_uniform_share=0.25), model=m)
    s = planner.sampler
    assert isinstance(s, MixtureSampler) and (s.cvae.n, s.uniform.n, s.n) == (12, 4, 16)
    assert s.bev_config == s.cvae.bev_config  # the CVAE's settings read through
    ctx = _ctx(prob, bev, 0)
    x = s.propose(ctx).cpu().numpy()
    box = PlannerOptions().box
    sid = str(getattr(ctx.scene, "scenario_id", "") or "")
    want = box.lower + np.random.default_rng([1, zlib.crc32(sid.encode())]).random((4, 3)) * (box.upper - box.lower)
    assert x.shape == (16, 3) and np.allclose(x[12:], want, atol=1e-5)  # uniform, seeded per scenario (seed 1)
    s.reset()
    assert np.allclose(s.propose(ctx).cpu().numpy(), x, atol=1e-6)  # reset: the same draws again
    assert planner.plan(ctx).success
    assert isinstance(make_sparse_planner(16, ev, PlannerOptions(sp_uniform_share=0.0), model=m).sampler, CVAESampler)
    assert isinstance(make_sparse_planner(16, ev, PlannerOptions(sp_uniform_share=1.0), model=m).sampler,
                      UniformSampler)
    assert isinstance(make_sparse_planner(1, ev, PlannerOptions(sp_uniform_share=0.25), model=m).sampler,
                      CVAESampler)  # SP-1: the CVAE
    assert isinstance(make_sparse_planner(16, ev, PlannerOptions(), model=m).sampler, CVAESampler)  # the default
    with pytest.raises(ValueError):
        PlannerOptions(sp_uniform_share=1.5)


def test_sampler_keeps_one_bev_scene_per_scene_and_writes_nothing_on_it():
    from pathlib import Path

    from warp_sp.scenes.scenario import build_scene
    f = sorted((Path(__file__).resolve().parents[1] / "data" / "scenarios").glob("*.xml.gz"))[0]
    scene = build_scene(f)
    scene.bev_scene  # the scene's own BEV scene, built on first use (SceneLike.bev_scene)
    before = set(vars(scene))
    s = CVAESampler(_model(), 4)
    pose = np.array([list(scene.initial_pose[:3])])
    ctx = PlanContext(scene.problem(scene.initial_state, scene.t_start), scene.t_start, ego_poses=pose, scene=scene)
    img = s.render(ctx).copy()
    r1 = s._renderer
    s.render(ctx)
    assert s._renderer is r1  # built once for this scene
    assert set(vars(scene)) == before  # no private cache on the scene
    # the image is the scene's own BEV: its lanelets and its obstacle prediction, rendered directly
    bs = bev_scene_of(scene)
    assert bs.n_steps == scene.obstacles.n_steps and bs.n_obstacles == scene.obstacles.n_obstacles
    ref = BevRenderer(bs, BevConfig()).render(scene.t_start, np.repeat(pose, 3, 0))
    assert np.array_equal(img, ref)
    other = build_scene(f)  # another scene object: a new renderer
    s.render(PlanContext(ctx.problem, ctx.step, ego_poses=pose, scene=other))
    assert s._renderer is not r1
