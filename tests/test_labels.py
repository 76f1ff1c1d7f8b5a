"""The expert's label sets and what learns from them: good_feasible by hand, the recorder's
label columns against an independent ranking of the dense grid, the multi-label CVAE loss, the
mirror augmentation against a mirrored scene's BEV, and the offline coverage table against a
frame-by-frame loop."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from warp_sp.planners.cvae import CVAE, CVAEConfig
from warp_sp.planners.sampling import good_feasible

from .helpers import record_val_dataset

INF = math.inf


def test_good_feasible_by_hand():
    # costs of 8 candidates, two infeasible; cheapest 100, the 5 % band is c <= 105
    cost = np.array([104.0, INF, 100.0, 103.0, 120.0, 101.0, INF, 105.0], np.float32)
    cand = np.arange(24, dtype=np.float32).reshape(8, 3)
    ends, costs = good_feasible(cost, cand, k=8, band=0.05)
    # within the band, by cost: 100 (2), 101 (5), 103 (3), 104 (0), 105 (7); 120 is out
    assert costs[0, :5].tolist() == [100.0, 101.0, 103.0, 104.0, 105.0] and np.isinf(costs[0, 5:]).all()
    assert np.array_equal(ends[0, :5], cand[[2, 5, 3, 0, 7]]) and np.isnan(ends[0, 5:]).all()
    # k = 3 of those m = 5: ranks round(linspace(0, 4, 3)) = 0, 2, 4
    ends, costs = good_feasible(cost, cand, k=3, band=0.05)
    assert costs[0].tolist() == [100.0, 103.0, 105.0] and np.array_equal(ends[0], cand[[2, 3, 7]])
    # band 0: the argmin alone; a problem with nothing feasible: no labels
    ends, costs = good_feasible(np.stack([cost, np.full(8, INF, np.float32)]), np.stack([cand, cand]), k=2, band=0.0)
    assert costs[0].tolist() == [100.0, INF] and np.array_equal(ends[0, 0], cand[2])
    assert np.isinf(costs[1]).all() and np.isnan(ends[1]).all()
    # torch in, the same out (the lockstep's CUDA path hands torch tensors)
    t_ends, t_costs = good_feasible(torch.from_numpy(cost), torch.from_numpy(cand), k=3, band=0.05)
    assert np.array_equal(t_costs, good_feasible(cost, cand, 3, 0.05)[1])
    with pytest.raises(ValueError):
        good_feasible(cost, cand, k=0)
    with pytest.raises(ValueError):
        good_feasible(cost, cand, k=2, band=-1.0)


# ----------------------------------------------------------------------------------------------
def _tiny_model(**kw) -> CVAE:
    torch.manual_seed(0)
    return CVAE(CVAEConfig(width_mult=0.125, image_size=64, n_bev_tokens=4, dropout=0.0, **kw)).eval()


def test_multi_label_loss_reduces_to_the_papers_and_gen_is_the_set_distance():
    m1 = _tiny_model()
    bev = torch.randint(0, 255, (3, 3, 64, 64), dtype=torch.uint8)
    x = torch.rand(3, 3) * 2 - 1
    ctx = m1.encode_context(bev)
    a = m1.losses(ctx, x, generator=torch.Generator().manual_seed(5))
    b = m1.losses(ctx, x[:, None, :], generator=torch.Generator().manual_seed(5))  # M = 1: the same
    for k in ("loss", "rec", "kl", "gen"):
        assert torch.allclose(a[k], b[k], atol=1e-6), k
    # S = 4 prior samples, M = 5 labels: gen = 0.5 (mean_labels min_samples + mean_samples min_labels)
    m4 = _tiny_model(gen_samples=4)
    m4.load_state_dict(m1.state_dict())
    xs = torch.rand(3, 5, 3) * 2 - 1
    out = m4.losses(m4.encode_context(bev), xs, generator=torch.Generator().manual_seed(1))
    xp = out["x_hat_p"].detach()
    assert xp.shape == (3, 4, 3) and out["x_hat_q"].shape == (3, 5, 3)
    cover = np.mean([[min(float(((xp[i, s] - xs[i, j]) ** 2).sum()) for s in range(4)) for j in range(5)]
                     for i in range(3)])
    prec = np.mean([[min(float(((xp[i, s] - xs[i, j]) ** 2).sum()) for j in range(5)) for s in range(4)]
                    for i in range(3)])
    assert float(out["gen"].detach()) == pytest.approx(0.5 * (cover + prec), rel=1e-5)
    rec = np.mean([float(((out["x_hat_q"].detach()[i, j] - xs[i, j]) ** 2).sum()) for i in range(3) for j in range(5)])
    assert float(out["rec"].detach()) == pytest.approx(rec, rel=1e-5)
    with pytest.raises(ValueError):
        CVAEConfig(gen_samples=0)
    assert CVAEConfig.from_dict({k: v for k, v in CVAEConfig().to_dict().items() if k != "gen_samples"}).gen_samples == 1


def test_label_draws_follow_the_weights_and_mirror_flips_d():
    from training.train import draw_labels, mirror
    xset = torch.tensor([[[0.1, 0.2, 0.3], [0.4, 0.5, 0.6], [9.0, 9.0, 9.0]]])
    w = torch.tensor([[3.0, 1.0, 0.0]])  # the third is padding
    x = draw_labels(xset.expand(4000, -1, -1), w.expand(4000, -1), 2, torch.Generator().manual_seed(0))
    assert x.shape == (4000, 2, 3) and not bool((x == 9.0).any())
    assert float((x[..., 0] == 0.1).float().mean()) == pytest.approx(0.75, abs=0.02)
    bev = torch.arange(2 * 3 * 4 * 4, dtype=torch.uint8).reshape(2, 3, 4, 4)
    lab = torch.tensor([[[0.5, 0.1, 0.2]], [[-0.3, 0.4, 0.9]]])
    ego = torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0], [1.0, 2.0, 3.0, 4.0, 5.0]])
    b2, l2, e2 = mirror(bev, lab, ego, 1.0, torch.Generator().manual_seed(0))
    assert torch.equal(b2, bev.flip(-1)) and torch.equal(l2[..., 0], -lab[..., 0]) and torch.equal(l2[..., 1:], lab[..., 1:])
    assert e2.tolist()[0] == [1.0, 2.0, -3.0, -4.0, 5.0]
    b0, l0, e0 = mirror(bev, lab, ego, 0.0, torch.Generator().manual_seed(0))
    assert torch.equal(b0, bev) and torch.equal(l0, lab) and torch.equal(e0, ego)


def test_the_flipped_bev_is_the_bev_of_the_mirrored_scene():
    """What the mirror augmentation assumes: reflect the scene across the ego's longitudinal axis
    and its BEV is the original's with the columns reversed."""
    from warp_sp.scenes.bev import BevConfig, BevRenderer, BevScene

    pose = np.array([12.0, -4.0, 0.6])  # the ego: x, y, heading

    def reflect(p):  # reflect world points across the ego's axis
        c, s = math.cos(pose[2]), math.sin(pose[2])
        d = np.asarray(p, np.float64) - pose[:2]
        fwd, left = d @ np.array([c, s]), d @ np.array([-s, c])
        return pose[:2] + np.stack([fwd * c + left * s, fwd * s - left * c], -1)

    lane = np.array([[-30.0, -6.0], [60.0, 10.0], [62.0, 14.0], [-28.0, 1.0]])
    route = np.array([[-10.0, -5.0], [40.0, 4.0], [41.0, 7.5], [-9.0, -1.5]])
    xs = np.linspace(-20, 50, 30)
    ref = np.stack([xs, -9.0 + 0.25 * (xs + 20) + 0.002 * (xs + 20) ** 2], 1)
    boxes = np.zeros((3, 2, 5))
    for t in range(3):
        boxes[t, 0] = [20.0 + t, 2.0, 0.3, 4.5, 1.9]
        boxes[t, 1] = [5.0 - t, -12.0, -1.1, 6.0, 2.5]
    valid = np.ones((3, 2), bool)
    scene = BevScene([lane], [route], ref, boxes, valid)
    mb = boxes.copy()
    mb[..., :2] = reflect(boxes[..., :2])
    mb[..., 2] = 2 * pose[2] - boxes[..., 2]
    mirrored = BevScene([reflect(lane)[::-1]], [reflect(route)[::-1]], reflect(ref), mb, valid)
    poses = np.stack([pose, pose, pose])  # a history along the heading (on the mirror's axis)
    poses[:2, :2] = pose[:2] - np.outer([2.0, 1.0], [math.cos(pose[2]), math.sin(pose[2])])
    cfg = BevConfig()
    a = BevRenderer(scene, cfg).render(2, poses)
    b = BevRenderer(mirrored, cfg).render(2, poses)
    flipped = a[..., ::-1]
    differ = flipped != b
    # the static layers are rasterised once in a world-aligned map and resampled per pose, so a
    # mirrored map rounds its edges differently: a few per cent of the pixels, each one on an edge
    # (the mirrored value is found within 2 px of it); the obstacles and the ego are drawn per frame
    assert differ.mean() < 0.03, differ.mean()
    pad = np.pad(flipped, ((0, 0), (2, 2), (2, 2)), mode="edge")
    near = np.zeros_like(differ)
    for dr in range(-2, 3):
        for dc in range(-2, 3):
            near |= pad[:, 2 + dr:2 + dr + flipped.shape[1], 2 + dc:2 + dc + flipped.shape[2]] == b
    assert near[differ].mean() > 0.99  # (a few pinholes where polygon edges meet the path line)
    assert (a != b).mean() > 0.05  # the scene is not symmetric, so the test can fail


# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A real recorded dataset with label sets: the lockstep recorder on one bundled scenario,
    15 cycles, marked as the val split."""
    return record_val_dataset(tmp_path_factory.mktemp("rec"), "--max-cycles", 15, "--lockstep", 1, "--labels", 8)


def test_recorded_label_sets_are_the_dense_grids_near_optimal_set(recorded):
    """On the rebuilt problem of each cycle, rank the dense grid by cost with a plain sort: the
    recorded labels are its argmin and the rank-stratified members of the 5 % band."""
    from training.dataset import ExpertDataset, frame_problems, load_samples
    from warp_sp.core.evaluator import BatchEvaluator
    from warp_sp.core.params import CostWeights, EvalConfig, SamplingGrid
    from warp_sp.planners.options import LABEL_BAND, PlannerOptions
    import json
    arr = load_samples(recorded)
    assert arr["top_ends"].shape == (len(arr["label"]), 8, 3) and arr["top_ends"].dtype == np.float16
    man = json.load(open(recorded / "manifest.json"))
    assert man["labels"] == 8 and man["label_band"] == LABEL_BAND
    ds = ExpertDataset(recorded, "val")
    problems, v0 = frame_problems(ds, np.arange(len(ds)))
    assert np.isfinite(v0).all()
    ev = BatchEvaluator(EvalConfig(weights=CostWeights(**man["cost_weights"])), cpu_threads=1)
    for i, prob in enumerate(problems):
        grid = SamplingGrid.for_n(19040, box=PlannerOptions().box_for(v0[i])).candidates()
        ev.set_problem(prob)
        c = np.asarray(ev.evaluate(grid).cost, np.float64).copy()
        order = np.argsort(c, kind="stable")
        c0 = c[order[0]]
        m = int((c <= c0 + LABEL_BAND * abs(c0)).sum())
        ranks = np.arange(m) if m <= 8 else np.unique(np.round(np.linspace(0, m - 1, 8)).astype(int))
        want = grid[order[ranks]]
        got = arr["top_ends"][i].astype(np.float32)
        assert np.allclose(got[:len(ranks)], want, atol=2e-2), i  # float16 storage
        assert np.allclose(arr["top_costs"][i, :len(ranks)], c[order[ranks]], rtol=1e-5), i
        assert np.allclose(arr["label"][i], grid[order[0]], atol=1e-5), i
        assert int(arr["n_feasible"][i]) == int(np.isfinite(c).sum())


def test_coverage_table_equals_a_frame_by_frame_loop(recorded):
    from training.coverage import CoverageFrames, coverage_rows, parse_sampler
    from warp_sp.core.evaluator import BatchEvaluator
    frames = CoverageFrames(str(recorded), None, threads=1, batch=4)
    assert len(frames) >= 10 and frames.recorded_optimum is not None
    assert np.allclose(frames.optimum, frames.recorded_optimum, rtol=1e-5)  # the rebuilt problems price as recorded
    rows = coverage_rows(frames, [parse_sampler("uniform"), parse_sampler("grid")], (1, 8, 16, 27), seed=4,
                         log=lambda *a: None)
    by = {(r["sampler"], r["n"]): r for r in rows}
    assert ("FOP", 16) not in by and ("FOP", 27) in by  # the grid only at grid sizes
    ev = BatchEvaluator(frames.evaluator.config, cpu_threads=1)
    x = frames.uniform(27, seed=4)
    for n in (1, 8, 16, 27):
        covered, regrets = [], []
        for i, prob in enumerate(frames.problems):
            ev.set_problem(prob)
            r = ev.evaluate(x[i, :n])
            c = np.where(r.feasible, r.cost, np.inf)
            covered.append(bool(np.isfinite(c).any()))
            if covered[-1]:
                regrets.append((c.min() - frames.optimum[i]) / frames.optimum[i])
        assert by[("RND", n)]["coverage"] == pytest.approx(np.mean(covered)), n
        assert by[("RND", n)]["rel_regret_median"] == pytest.approx(np.median(regrets), rel=1e-4, abs=1e-6), n
    cov = [by[("RND", n)]["coverage"] for n in (1, 8, 16, 27)]
    assert cov == sorted(cov)  # nested samples: coverage never falls with N
    # FOP-1 is the box's centre
    g = frames.grid(1)
    assert np.allclose(g[0, 0], (frames.boxes[0].lower + frames.boxes[0].upper) / 2)
    with pytest.raises(ValueError):
        parse_sampler("cvae:")
    with pytest.raises(ValueError):
        parse_sampler("cvae:x.pt@-1")
    with pytest.raises(ValueError):
        parse_sampler("gauss")
