"""Eq. 7 in one place: CostTerm (names, order, weight fields) and warp_sp.core.cost.cost_terms."""
import math
from dataclasses import fields, replace

import numpy as np
import pytest

from warp_sp.core.cost import cost_terms, terms_dict
from warp_sp.core.params import (COST_PRESETS, COST_TERMS, DEFAULT_COST, PAPER_WEIGHTS, PLANNING_WEIGHTS, CostTerm,
                                  CostWeights, EvalConfig, cost_preset_of)


def test_cost_term_table():
    assert COST_TERMS == ("speed", "accel", "jerk", "obstacle", "lateral", "time")
    assert [t.value for t in CostTerm] == list(range(len(COST_TERMS)))
    names = {f.name for f in fields(CostWeights)}
    assert all(t.weight in names for t in CostTerm) and all(t.doc for t in CostTerm)
    assert len({t.weight for t in CostTerm}) == len(CostTerm)


def test_hand_computed_terms():
    w = PAPER_WEIGHTS
    j = cost_terms(s_d=[8.0, 9.0], s_dd=[1.0, 0.0], d=[0.5, 0.0], d_dd=[0.0, 2.0], s_ddd=[3.0, 0.0],
                   d_ddd=[0.0, 1.0], min_center_dist=[10.0, math.inf], v_target=10.0, weights=w, dt=0.1)
    expect = [0.1 * (4 + 1) * 0.1, 10 * (1 + 4) * 0.1, 10 * (9 + 1) * 0.1, 100 * math.exp(-1.0) * 0.1,
              10 * 0.25 * 0.1, 0.2]
    np.testing.assert_allclose(j, expect, rtol=1e-12)
    d = terms_dict(j)
    assert d["total"] == pytest.approx(sum(expect)) and d["obstacle"] == pytest.approx(expect[3])
    # the time term is the plan's horizon when given (a candidate), n dt otherwise (an executed run)
    assert cost_terms([1.0], [0], [0], [0], [0], [0], [np.inf], 1.0, w, 0.1, horizon=3.0)[CostTerm.TIME] == 3.0


@pytest.mark.parametrize("term", list(CostTerm))
def test_each_weight_scales_only_its_term(term):
    rng = np.random.default_rng(int(term))
    a = [rng.normal(size=20) for _ in range(6)] + [rng.uniform(1, 30, 20)]
    w = PAPER_WEIGHTS
    base = cost_terms(*a, v_target=12.0, weights=w, dt=0.1)
    w2 = replace(w, **{term.weight: 3.0 * getattr(w, term.weight)})
    new = cost_terms(*a, v_target=12.0, weights=w2, dt=0.1)
    np.testing.assert_allclose(new[term], 3.0 * base[term], rtol=1e-12)
    others = [t for t in CostTerm if t != term]
    np.testing.assert_array_equal(new[others], base[others])


def test_bad_input():
    with pytest.raises(ValueError, match="same length"):
        cost_terms([1.0, 2.0], [0.0], [0.0], [0.0], [0.0], [0.0], [1.0], 10.0)
    with pytest.raises(TypeError, match="CostWeights"):
        cost_terms([1.0], [0.0], [0.0], [0.0], [0.0], [0.0], [1.0], 10.0, weights=(0.1,))


def test_executed_cost_of_a_hand_computed_run():
    """The closed loop's price of an executed run (three 0.1 s steps), computed by hand: every term
    of Eq. 7 per executed state, the time term n dt, and no speed cost-to-go (t_tail prices a
    plan's end speed, not a run's)."""
    from warp_sp.sim.closed_loop import executed_cost
    w = CostWeights(w_v=1.0, w_a=10.0, w_j=10.0, w_d=100.0, w_dist=0.1, w_t=1.0, w_lc=10.0, t_tail=5.0)
    j = executed_cost(10.0, s_d=[10.0, 8.0, 12.0], s_dd=[0.0, -2.0, 1.0], d=[0.0, 1.0, -1.0], d_dd=[0.5, 0.0, 0.0],
                      s_ddd=[0.0, 0.0, 2.0], d_ddd=[0.0, 0.0, 0.0], min_center_dist=[math.inf, 10.0, 20.0],
                      weights=w, dt=0.1)
    assert j["speed"] == pytest.approx(1.0 * (0 + 4 + 4) * 0.1)  # (v_t - s_d)^2 summed, no end-speed term
    assert j["accel"] == pytest.approx(10.0 * (0.25 + 4 + 1) * 0.1)
    assert j["jerk"] == pytest.approx(10.0 * 4 * 0.1)
    assert j["obstacle"] == pytest.approx(100.0 * (math.exp(-1.0) + math.exp(-2.0)) * 0.1)  # the inf step adds 0
    assert j["lateral"] == pytest.approx(10.0 * 2 * 0.1)
    assert j["time"] == pytest.approx(0.3)
    assert j["total"] == pytest.approx(0.8 + 5.25 + 4.0 + 10.0 * (math.exp(-1.0) + math.exp(-2.0)) + 2.0 + 0.3)
    assert executed_cost(10.0, *([[]] * 7), weights=w)["total"] == 0.0  # no executed step, no cost


def test_speed_cost_to_go_only_for_a_plan_with_an_end_speed():
    w = CostWeights(w_v=0.5, t_tail=4.0)
    a = ([8.0, 9.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [np.inf, np.inf])
    run = cost_terms(*a, v_target=10.0, weights=w, dt=0.1)
    plan = cost_terms(*a, v_target=10.0, weights=w, dt=0.1, horizon=0.2, end_speed=9.5)
    assert run[CostTerm.SPEED] == pytest.approx(0.5 * (4 + 1) * 0.1)
    assert plan[CostTerm.SPEED] - run[CostTerm.SPEED] == pytest.approx(0.5 * 4.0 * 0.25)
    paper = cost_terms(*a, v_target=10.0, weights=CostWeights(w_v=0.5, t_tail=0.0), dt=0.1, end_speed=9.5)
    assert paper[CostTerm.SPEED] == pytest.approx(run[CostTerm.SPEED])


def test_one_cost_default_everywhere():
    """The library and the programs price with the same preset: CostWeights(), EvalConfig() and
    load_config's default are "ours"; the paper's is one name away."""
    from warp_sp.core.config import RunConfig, load_config
    assert DEFAULT_COST == "ours" and COST_PRESETS[DEFAULT_COST] == PLANNING_WEIGHTS == CostWeights()
    assert EvalConfig().weights == RunConfig().weights == load_config(None).weights == PLANNING_WEIGHTS
    assert PLANNING_WEIGHTS.w_v == 1.0 and PLANNING_WEIGHTS.t_tail == 5.0
    assert PAPER_WEIGHTS.w_v == 0.1 and PAPER_WEIGHTS.t_tail == 0.0 and load_config(None, "paper").weights == PAPER_WEIGHTS
    assert [cost_preset_of(w) for w in (CostWeights(), PAPER_WEIGHTS, CostWeights(w_d=1.0))] == ["ours", "paper", "custom"]
