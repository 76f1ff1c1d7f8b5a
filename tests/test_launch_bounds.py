"""CUDA launch bounds (``kernels.frenet.set_launch_bounds``): they reach the generated CUDA source
with this Warp's own option (newer Warp: CI).  Warp 1.5's code-generator wrapper runs only on the GPU
machine; here its string edit (``bounded_source``) is tested.  That the bounded kernel gives the
unbounded one's results bit for bit is a CUDA check (tests/test_cuda.py)."""
import re

import pytest
import warp as wp

import kernels.frenet as KF


def test_bounded_source_declares_the_forward_kernel_only():
    src = ('extern "C" __global__ void k_1a_cuda_kernel_forward(\n    int x)\n{}\n'
           'extern "C" __global__ void k_1a_cuda_kernel_backward(\n    int x)\n{}\n')
    out = KF.bounded_source(src, (256, 4), "k")
    assert 'extern "C" __global__ void __launch_bounds__(256, 4) k_1a_cuda_kernel_forward(' in out
    assert 'extern "C" __global__ void k_1a_cuda_kernel_backward(' in out
    with pytest.raises(RuntimeError, match="unexpected CUDA source"):
        KF.bounded_source("__global__ void f()", (256, 4), "f")


def test_the_bounds_table_names_kernels_and_the_threads_of_their_launches():
    assert KF.LAUNCH_BOUNDS, "no kernel has launch bounds"
    for name, (threads, blocks) in KF.LAUNCH_BOUNDS.items():
        kern = getattr(KF, name)
        assert kern.options["launch_bounds"] == (threads, blocks)
        assert threads >= 256 and blocks >= 1  # every launch of these uses Warp's 256 or WALK_BLOCK_DIM threads
    assert KF.WALK_BLOCK_DIM <= KF.LAUNCH_BOUNDS["candidate_walk"][0]
    assert "launch_bounds" not in KF.candidate_steps.options  # the small-pass twin keeps every register


def test_launch_bounds_reach_the_cuda_source(tmp_path):
    compile_aot = getattr(wp, "compile_aot_module", None)
    if compile_aot is None:
        pytest.skip("this Warp has no compile_aot_module")
    try:
        compile_aot(KF, arch=90, module_dir=str(tmp_path), use_ptx=True)
    except Exception as e:  # noqa: BLE001 - no NVRTC in this Warp build
        pytest.skip(f"no CUDA code generation here: {type(e).__name__}: {e}")
    src = next(tmp_path.glob("*.cu")).read_text()

    def declared(name):
        m = re.search(r'extern "C" ([^\n]*?)\b' + name + r'_[0-9a-f]+_cuda_kernel_forward\(', src)
        assert m, f"{name} not in the CUDA source"
        return re.findall(r"__launch_bounds__\((\d+), (\d+)\)", m.group(1))

    for name, (threads, blocks) in KF.LAUNCH_BOUNDS.items():
        assert declared(name) == [(str(threads), str(blocks))], name
    assert declared("candidate_steps") == []


def test_a_launch_beyond_the_bounds_is_refused_before_it_is_recorded():
    cache = KF.LaunchCache()
    threads = KF.LAUNCH_BOUNDS["candidate_walk"][0]
    with pytest.raises(ValueError, match="exceed its launch bounds"):  # refused before anything reaches Warp
        cache.prepare(KF.candidate_walk, 10, [], "cpu", block_dim=2 * threads)
    assert not cache._cmds
