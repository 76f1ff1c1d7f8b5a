"""Recorded launches (kernels.frenet.LaunchCache, wp.launch(record_cmd=True)) with struct
arguments: a changed field of the same instance and a new instance both reach the kernel.

Warp 1.5.1 (GPU machine) and 1.20 (CI) share the mechanism this relies on: ``pack_arg`` returns
the struct instance's own ctypes object, which ``setattr`` updates in place (only 1.20 runs here).
On the CPU, repeated launches run through LaunchCache's CPU call (``kernels.frenet.cpu_call_supported``)."""
import numpy as np
import pytest
import warp as wp

from kernels.frenet import LaunchCache
from warp_sp.core.evaluator import init_warp

init_warp()


@wp.struct
class Scaled:
    scale: float
    data: wp.array(dtype=float)


@wp.kernel
def scale_kernel(s: Scaled, offset: int, out: wp.array(dtype=float)):
    i = wp.tid()
    out[i] = s.scale * s.data[i] + float(offset)


def _scaled(scale: float, data) -> Scaled:
    s = Scaled()
    s.scale = scale
    s.data = wp.array(data, dtype=float, device="cpu")
    return s


def test_recorded_launch_sees_struct_changes():
    cache = LaunchCache()
    out = wp.zeros(3, dtype=float, device="cpu")
    s = _scaled(2.0, [1.0, 2.0, 3.0])
    cache.launch(scale_kernel, 3, [s, 0, out], "cpu")
    np.testing.assert_array_equal(out.numpy(), [2, 4, 6])
    s.scale = 3.0  # same instance, scalar field changed
    cache.launch(scale_kernel, 3, [s, 0, out], "cpu")
    np.testing.assert_array_equal(out.numpy(), [3, 6, 9])
    s.data = wp.array([1.0, 1.0, 1.0], dtype=float, device="cpu")  # same instance, array field replaced
    cache.launch(scale_kernel, 3, [s, 0, out], "cpu")
    np.testing.assert_array_equal(out.numpy(), [3, 3, 3])
    t = _scaled(-1.0, [4.0, 5.0, 6.0])  # a new instance is re-packed
    cache.launch(scale_kernel, 3, [t, 1, out], "cpu")
    np.testing.assert_array_equal(out.numpy(), [-3, -4, -5])
    out.zero_()
    cache.launch(scale_kernel, 2, [t, 1, out], "cpu")  # a new (small) dimension: its own recorded launch
    np.testing.assert_array_equal(out.numpy(), [-3, -4, 0])
    assert len(cache._cmds) == 2
    t.scale = -2.0  # seen by the dim-3 launch recorded before (same instance) ...
    cache.launch(scale_kernel, 3, [t, 1, out], "cpu")
    np.testing.assert_array_equal(out.numpy(), [-7, -9, -11])
    u = _scaled(1.0, [1.0, 2.0, 3.0])  # ... and a new instance is re-packed into it as well
    cache.launch(scale_kernel, 3, [u, 0, out], "cpu")
    np.testing.assert_array_equal(out.numpy(), [1, 2, 3])
    assert len(cache._cmds) == 2  # one recorded launch per small dim served every call


def test_large_launches_share_one_recorded_launch():
    cache = LaunchCache()
    n = LaunchCache.SMALL_DIM + 10
    s = _scaled(1.0, np.arange(n + 5, dtype=np.float32))
    out = wp.zeros(n + 5, dtype=float, device="cpu")
    cache.launch(scale_kernel, n + 5, [s, 0, out], "cpu")
    out.zero_()
    cache.launch(scale_kernel, n, [s, 0, out], "cpu")  # resized, not recorded again
    expect = np.arange(n + 5, dtype=np.float32)
    expect[n:] = 0
    np.testing.assert_array_equal(out.numpy(), expect)
    assert len(cache._cmds) == 1


def test_cpu_call_replays_the_recorded_launch():
    """From its second launch on, a recorded CPU launch runs through LaunchCache's CPU call (the
    call of Warp's invoke without its bookkeeping) where the installed Warp has that call; a
    changed argument sends the next launch through Warp again.  Results as above."""
    import kernels.frenet as KF
    if not KF.cpu_call_supported():
        pytest.skip(f"Warp {wp.config.version}: its CPU invoke is not the one LaunchCache replays")
    cache = LaunchCache()
    out = wp.zeros(3, dtype=float, device="cpu")
    s = _scaled(2.0, [1.0, 2.0, 3.0])
    cache.launch(scale_kernel, 3, [s, 0, out], "cpu")
    (hit,) = cache._cmds.values()
    assert hit[3]  # built after the first launch through Warp
    s.scale = 4.0  # same instance, field changed: seen by the CPU call, which copies the struct every call
    cache.launch(scale_kernel, 3, [s, 0, out], "cpu")
    np.testing.assert_array_equal(out.numpy(), [4, 8, 12])
    cache.launch(scale_kernel, 3, [s, 2, out], "cpu")  # a changed scalar: through Warp once more
    np.testing.assert_array_equal(out.numpy(), [6, 10, 14])
    assert hit[3]  # (rebuilt)
    out.zero_()
    s.data = wp.array([0.0, 1.0, 2.0], dtype=float, device="cpu")  # array field replaced in place
    cache.launch(scale_kernel, 3, [s, 2, out], "cpu")
    np.testing.assert_array_equal(out.numpy(), [2, 6, 10])


def test_evaluator_results_do_not_depend_on_the_cpu_call(monkeypatch):
    """The same sequence of problems and small calls (FISS+'s score, roll-outs, evaluate) on two
    evaluators, one with the CPU call and one without: bit-identical results."""
    import kernels.launch as KL
    from warp_sp.core.params import EvalConfig
    from warp_sp.core.evaluator import BatchEvaluator

    from .helpers import random_candidates, random_problem

    rng = np.random.default_rng(4)
    problems = [random_problem(rng, n_obs=5, t0=t) for t in (0, 2, 5)]
    pool = random_candidates(rng, 60)

    def run(enabled: bool) -> list:
        monkeypatch.setattr(KL, "_CPU_CALL", [enabled])  # the CPU call's switch (kernels.launch)
        ev = BatchEvaluator(EvalConfig(), device="cpu", cpu_threads=1)
        got = []
        for prob in problems + problems[:1]:  # (a problem set twice: its structs are refilled in place)
            ev.set_problem(prob)
            for k in (1, 7, 3, 7):
                got.append(ev.score(pool[:k]))
            r = ev.rollout(pool[10:12])
            got.append((r.traj.tolist(), r.terms.tolist()))
            e = ev.evaluate(pool[20:60])
            got.append((e.cost.tolist(), e.reasons.tolist(), e.best))
        hits = [h for h in ev._small.launches._cmds.values() if h[3]]
        return got, len(hits)

    if not KL.cpu_call_supported():
        pytest.skip(f"Warp {wp.config.version}: its CPU invoke is not the one LaunchCache replays")
    with_call, n_with = run(True)
    without, n_without = run(False)
    assert n_with > 0 and n_without == 0
    assert with_call == without
