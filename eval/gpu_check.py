"""Run the evaluator's oracle and hand-computed tests on CUDA without pytest (for the GPU
machine, whose Warp build has no CPU compiler).  ``python eval/gpu_check.py [device]``."""
from __future__ import annotations

import sys
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    dev = sys.argv[1] if len(sys.argv) > 1 else "cuda:0"
    import tests.test_evaluator as T
    checks = [("random_problems seed %d" % s, lambda s=s: T.test_random_problems_match_oracle(dev, s)) for s in (0, 1, 2)]
    checks += [("grid_factorisation", lambda: T.test_grid_factorisation_matches_oracle(dev)),
               ("batch_of_problems", lambda: T.test_batch_of_problems_equals_single_problems(dev))]
    import numpy as np
    import torch

    from warp_sp.evaluator import BatchEvaluator
    from warp_sp.params import EvalConfig

    def torch_cuda_zero_copy():
        rng = np.random.default_rng(3)
        prob = T.random_problem(rng)
        cand = T.random_candidates(rng, 40)
        ev = BatchEvaluator(EvalConfig(), device=dev)
        ev.set_problem(prob)
        t = torch.from_numpy(cand.copy()).to(dev)
        arr, n, kind = ev._as_warp(t, 1, validate=True)
        assert kind == "torch" and arr.ptr == t.data_ptr()
        res = ev.evaluate(t)
        assert isinstance(res.cost, torch.Tensor) and res.cost.device.type == "cuda"
        ref = T.evaluate_reference(prob, cand)
        np.testing.assert_array_equal(res.reasons.cpu().numpy(), ref["reasons"])
        fin = np.isfinite(ref["cost"])
        np.testing.assert_allclose(res.cost.cpu().numpy()[fin], ref["cost"][fin], rtol=1e-3, atol=1e-3)

    checks.append(("torch_cuda_zero_copy", torch_cuda_zero_copy))
    failed = 0
    for name, fn in checks:
        try:
            fn()
            print(f"PASS {name}")
        except Exception:  # noqa: BLE001
            failed += 1
            print(f"FAIL {name}\n{traceback.format_exc()}")
    print(f"{len(checks) - failed} passed, {failed} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
