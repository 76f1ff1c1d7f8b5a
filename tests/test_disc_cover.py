"""The disc cover of footprints (``warp_sp.core.params.disc_cover`` / ``disc_count``) against the exact
rectangle test of shapely: the cover is conservative (no missed collision) and the per-footprint
count ceil(l / w) + 1 is less conservative than the former fixed 3 discs.  The Warp kernel must
report the same collisions as the float64 oracle for mixed vehicle sizes (trucks next to the ego)."""
import numpy as np
import pytest
from shapely.geometry import Polygon

from warp_sp.core.containers import REJECT_COLLISION, EgoState, ObstaclePrediction, PlanningProblem
from warp_sp.core.evaluator import BatchEvaluator
from warp_sp.core.params import MAX_DISCS, EvalConfig, VehicleParams, disc_count, disc_cover
from warp_sp.core.reference import covers_overlap, evaluate_reference
from warp_sp.core.refpath import straight_path

# (length, width) classes [m]: truck, bus, car, bike, pedestrian-sized box
SIZES = ((12.0, 2.7), (12.0, 2.5), (18.0, 2.55), (4.5, 1.8), (4.569, 1.844), (2.0, 0.8), (0.6, 0.6))


def rect(c, h, length, width):
    ca, sa = np.cos(h), np.sin(h)
    pts = [(sx * length / 2, sy * width / 2) for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    return Polygon([(c[0] + ca * x - sa * y, c[1] + sa * x + ca * y) for x, y in pts])


def random_pairs(rng, n):
    """n random (ego, obstacle) footprints, near each other: sizes from SIZES or uniform."""
    out = []
    for _ in range(n):
        dims = []
        for _ in range(2):
            if rng.random() < 0.7:
                dims.append(SIZES[rng.integers(len(SIZES))])
            else:
                w = rng.uniform(0.4, 3.0)
                dims.append((w * rng.uniform(0.8, 8.0), w))
        (l1, w1), (l2, w2) = dims
        reach = 0.5 * (l1 + l2) + 0.5 * (w1 + w2)
        c2 = rng.uniform(-reach, reach, 2)
        h1, h2 = rng.uniform(-np.pi, np.pi, 2)
        if rng.random() < 0.4:  # many parallel neighbours (next lane, same lane), as on roads
            h2 = h1 + rng.choice([0.0, np.pi]) + rng.normal(0, 0.05)
        out.append(((0.0, 0.0), h1, l1, w1, c2, h2, l2, w2))
    return out


def disc_hit(pair, n1=None, n2=None):
    c1, h1, l1, w1, c2, h2, l2, w2 = pair
    return covers_overlap(c1, h1, disc_cover(l1, w1, n1), c2, h2, disc_cover(l2, w2, n2))


def test_disc_count_rule():
    assert disc_count(4.5, 1.8) == 4 and disc_count(12.0, 2.7) == 6 and disc_count(2.0, 0.8) == 4
    assert disc_count(1.0, 1.0) == 2 and disc_count(100.0, 1.0) == MAX_DISCS
    r, off = disc_cover(12.0, 2.7)
    assert len(off) == 6 and r == pytest.approx(np.hypot(1.0, 1.35))
    np.testing.assert_allclose(off, [-5, -3, -1, 1, 3, 5])
    assert VehicleParams().discs == 4 and VehicleParams(n_discs=3).discs == 3
    with pytest.raises(ValueError, match="n_discs"):
        VehicleParams(n_discs=0)


@pytest.mark.parametrize("length,width", SIZES + ((7.3, 0.9), (3.0, 2.9)))
def test_cover_contains_the_rectangle(length, width):
    # every point of the rectangle (grid incl. the corners) lies in some disc
    r, off = disc_cover(length, width)
    u, v = np.meshgrid(np.linspace(-length / 2, length / 2, 121), np.linspace(-width / 2, width / 2, 31))
    gap = np.min(np.hypot(u[..., None] - off, v[..., None]), axis=-1)
    assert gap.max() <= r + 1e-9


def test_no_missed_collision_and_fewer_false_positives():
    rng = np.random.default_rng(11)
    pairs = random_pairs(rng, 6000)
    exact = np.array([rect(p[0], p[1], p[2], p[3]).intersects(rect(p[4], p[5], p[6], p[7])) for p in pairs])
    new = np.array([disc_hit(p) for p in pairs])
    old = np.array([disc_hit(p, 3, 3) for p in pairs])
    assert 0.1 < exact.mean() < 0.9  # both outcomes are well represented
    # conservative: every exact collision is a disc collision, with the new and the old cover
    assert not np.any(exact & ~new), f"missed collisions: {np.flatnonzero(exact & ~new)[:5]}"
    assert not np.any(exact & ~old)
    fp_new = np.mean(new[~exact])
    fp_old = np.mean(old[~exact])
    # the tighter cover is strictly less conservative (measured with this seed: 0.125 -> 0.060)
    assert fp_new < 0.75 * fp_old
    # and most so for long footprints (measured: 0.129 -> 0.049)
    long_ = np.array([p[2] >= 2.5 * p[3] and p[6] >= 2.5 * p[7] for p in pairs])
    assert np.mean(new[long_ & ~exact]) < np.mean(old[long_ & ~exact])


def test_truck_in_next_lane_no_longer_blocks_the_ego():
    # a 12 x 2.7 truck centred in the next lane (3.5 m to the left), ego driving straight in its lane:
    # the rectangles are 1.23 m apart; the former 3-disc cover (r = 2.41 m) flagged a collision
    truck = ObstaclePrediction.static([[30.0, 3.5, 0.0, 12.0, 2.7]], n_steps=80)
    prob = PlanningProblem(straight_path(300), truck, EgoState(10, 8, 0, 0, 0, 0), 8.0)
    cand = np.array([[0.0, 8.0, 4.0],  # stays in its lane: free
                     [1.7, 8.0, 4.0],  # drifts 1.7 m left, into the truck (gap 1.23 - 1.7 < 0)
                     [0.0, 8.0, 3.0]], np.float32)
    cfg = EvalConfig()
    ev = BatchEvaluator(cfg)
    ev.set_problem(prob)
    res = ev.evaluate(cand, output="numpy")
    ref = evaluate_reference(prob, cand, cfg)
    np.testing.assert_array_equal(res.reasons, ref["reasons"])
    assert res.reasons[0] == 0 and res.reasons[2] == 0
    assert res.reasons[1] & REJECT_COLLISION
    # the same side-by-side pose under both covers, and its exact gap
    ego_l, ego_w = cfg.vehicle.length, cfg.vehicle.width
    side = ((30.0, 0.0), 0.0, ego_l, ego_w, (30.0, 3.5), 0.0, 12.0, 2.7)
    assert rect((30.0, 0.0), 0.0, ego_l, ego_w).distance(rect((30.0, 3.5), 0.0, 12.0, 2.7)) == pytest.approx(1.228)
    assert disc_hit(side, 3, 3) and not disc_hit(side)


@pytest.mark.parametrize("seed", [3, 4])
def test_kernel_matches_oracle_for_mixed_sizes(seed):
    # trucks, cars and bikes around a straight road; the kernel derives each obstacle's disc count
    rng = np.random.default_rng(seed)
    m = 9
    sizes = [SIZES[i % len(SIZES)] for i in range(m)]
    # neighbours in both side lanes (some nudged towards the ego), one car far ahead in the ego's lane
    boxes = [[rng.uniform(15, 70), rng.choice([-3.5, 3.5]) + rng.uniform(-0.6, 0.6), rng.normal(0, 0.03), l, w]
             for l, w in sizes] + [[75.0, 0.0, 0.0, 4.5, 1.8]]
    prob = PlanningProblem(straight_path(300), ObstaclePrediction.static(boxes, n_steps=60),
                           EgoState(10, 9, 0, 0, 0, 0), 12.0)
    cand = np.stack([rng.uniform(-1.7, 1.7, 120), rng.uniform(0, 14, 120), rng.uniform(3, 5, 120)], -1)
    cand = cand.astype(np.float32)
    ev = BatchEvaluator(EvalConfig())
    ev.set_problem(prob)
    res = ev.evaluate(cand, output="numpy")
    ref = evaluate_reference(prob, cand)
    np.testing.assert_array_equal(res.reasons, ref["reasons"])
    col = (ref["reasons"] & REJECT_COLLISION) != 0
    assert 0 < col.sum() < len(cand)
