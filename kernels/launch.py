"""Launch plumbing of the evaluator's kernels: recorded launches (``LaunchCache``), the leaner replay
of recorded CPU launches, CUDA launch bounds (``set_launch_bounds``) and the chunked CPU launch.
"""
from __future__ import annotations

import ctypes
import inspect
import operator

import warp as wp

# ---------------------------------------------------------------------------------------------
# Host launchers: each owns its kernel's dim and device and names the outputs it writes.
#
# ``LaunchCache`` records each launch once (``record_cmd=True``) and afterwards re-packs only
# the arguments that changed.  Struct arguments: ``pack_arg`` hands a recorded launch the
# struct instance's own ctypes object (Warp 1.5.1 and 1.20 alike), so changing a field of the
# same instance is seen by the next launch without re-packing; a different instance is
# re-packed here.  A captured CUDA graph, however, keeps the values it was captured with.

def set_launch_bounds(kernel, threads: int, blocks: int) -> None:
    """Compile ``kernel`` for CUDA with ``__launch_bounds__(threads, blocks)``: at most ``threads``
    threads per block, and registers few enough for ``blocks`` such blocks per SM (on sm_90,
    65536 / (threads * blocks) per thread).  Without it nvcc gives a kernel as many registers as
    it likes: candidate_steps took 116 on sm_90, so 2 blocks of 256 threads (16 of 64 warps) fit
    on an SM, too few to hide the latency of its chains of loads.  No effect on the CPU.  Call it
    before the module's first launch; every launch of the kernel must use <= ``threads`` threads
    per block.

    Newer Warp has the option itself (``launch_bounds`` of ``wp.kernel``, kept per kernel and
    hashed); Warp 1.5 (the GPU machine's payload) has not, so there the kernel's CUDA source gets
    the attribute through a wrapper of Warp's code generator, and the bounds also go into the
    module options, whose values Warp hashes (a changed bound is then a new module, not a stale
    cached one).  The wrapper is what the GPU machine runs: there the bounds showed as 80
    registers per thread in Nsight Compute for (256, 3), and as the timings of
    results/2026-12-23_gpu_latency/; on the CPU ``bounded_source`` is tested.  A launch of a bounded
    kernel with more threads per block than its bound is refused when it is first recorded
    (``LaunchCache.prepare``): CUDA would not run it, and Warp 1.5 only prints the error."""
    if threads > 0:
        kernel.options["launch_bounds"] = (int(threads), int(blocks))
    else:  # threads <= 0: no bounds
        kernel.options.pop("launch_bounds", None)
    module = kernel.module
    if "launch_bounds" not in inspect.signature(wp.kernel).parameters:
        _bounds_in_codegen()
        ks = module.kernels
        ks = ks.values() if isinstance(ks, dict) else ks
        tags = {k.key: k.options["launch_bounds"] for k in ks if "launch_bounds" in k.options}
        module.options["wp_sp_launch_bounds"] = repr(sorted(tags.items()))
    module.mark_modified()  # rehash (and so rebuild) at the next load, also after an earlier one


def _bounds_in_codegen() -> None:
    """Warp without a ``launch_bounds`` option: wrap ``warp.codegen.codegen_kernel`` (once) so that
    a CUDA kernel with ``options["launch_bounds"]`` is declared ``__launch_bounds__(t, b)``."""
    import warp.codegen as cg

    if getattr(cg.codegen_kernel, "wp_sp_bounds", False):
        return
    plain = cg.codegen_kernel

    def codegen_kernel(kernel, device, options):
        src = plain(kernel, device, options)
        b = kernel.options.get("launch_bounds")
        if device == "cuda" and b:
            src = bounded_source(src, b, kernel.key)
        return src

    codegen_kernel.wp_sp_bounds = True
    cg.codegen_kernel = codegen_kernel


def bounded_source(src: str, bounds: tuple, name: str = "kernel") -> str:
    """A kernel's CUDA source (Warp 1.5's template: ``extern "C" __global__ void <name>_cuda_kernel_forward(``,
    the forward kernel first) with ``__launch_bounds__(threads, blocks)`` on its forward kernel."""
    head = 'extern "C" __global__ void '
    if head not in src:
        raise RuntimeError(f"set_launch_bounds: unexpected CUDA source for {name} in Warp {wp.config.version}")
    return src.replace(head, f"{head}__launch_bounds__({bounds[0]}, {bounds[1]}) ", 1)


class LaunchCache:
    """Recorded launches keyed by (kernel, slot); only changed arguments are re-packed.

    Launches of up to ``SMALL_DIM`` threads keep one recorded launch per dim: small searches
    such as FISS+ alternate between a few sizes, and ``set_dim`` costs about as much as a
    one-row CPU kernel (~2.5 us).  Larger ones share one per (kernel, slot) and are resized.

    On the CPU, a recorded launch that has run once is run again by ``_cpu_call``: the call of
    Warp's own CPU ``invoke`` without its per-launch bookkeeping (2.2 us of 7.7 for a one-row
    direct_rows), where ``cpu_call_supported`` finds that call in the installed Warp."""

    SMALL_DIM = 64

    def __init__(self):
        self._cmds: dict = {}  # key -> [recorded launch, its arguments, dim, CPU call (None: not built yet, False: none)]

    def launch(self, kernel, dim: int, args: list, device, slot=0, block_dim: int = 256) -> None:
        hit = self._entry(kernel, dim, args, device, slot, block_dim)
        call = hit[3]
        if call and call[3]._apic_capture is None:  # (under a CPU graph capture Warp records instead)
            fwd, args_type, params = call[:3]
            fwd(_byref(params[0]), _byref(args_type(*params[1:])))
            return
        hit[0].launch()
        if call is None:
            hit[3] = _cpu_call(hit[0]) or False  # False: Warp's own launch every time (CUDA)

    def prepare(self, kernel, dim: int, args: list, device, slot=0, block_dim: int = 256):
        """The recorded launch for (kernel, slot) with these arguments, not yet run."""
        return self._entry(kernel, dim, args, device, slot, block_dim)[0]

    def _entry(self, kernel, dim: int, args: list, device, slot, block_dim: int) -> list:
        key = (kernel.key, slot, dim if dim <= self.SMALL_DIM else 0, block_dim)
        hit = self._cmds.get(key)
        if hit is None:
            bound = kernel.options.get("launch_bounds")
            if bound and block_dim > bound[0]:  # the kernel's declared contract, on every device
                raise ValueError(f"{kernel.key}: {block_dim} threads per block exceed its launch bounds {bound}")
            cmd = wp.launch(kernel, dim=dim, inputs=args, device=device, record_cmd=True, block_dim=block_dim)
            hit = self._cmds[key] = [cmd, list(args), dim, None]
            return hit
        cmd, old, odim = hit[:3]
        if dim == odim and all(map(operator.is_, args, old)):  # the common case: nothing changed
            return hit
        for i, (new, prev) in enumerate(zip(args, old)):
            if new is prev:
                continue
            if type(new) is type(prev) and isinstance(new, (int, float)) and new == prev:
                continue  # equal scalars (arrays and struct instances are compared by identity)
            cmd.set_param_at_index(i, new)
            old[i] = new
            if hit[3]:
                hit[3] = None  # (the next launch goes through Warp, then the CPU call is rebuilt)
        if dim != odim:
            cmd.set_dim(dim)
            hit[2] = dim
            if hit[3]:
                hit[3] = None
        return hit


_byref = ctypes.byref
_CPU_CALL: list = []  # [bool]: cpu_call_supported's answer, found once


def cpu_call_supported() -> bool:
    """Whether the installed Warp runs a recorded CPU launch as ``_cpu_call`` replays it: Launch.launch
    calls ``invoke(self.kernel, self.hooks, self.params, self.adjoint)``, which packs the parameters
    after the launch bounds into the kernel's cached ``ArgsStruct`` and calls
    ``hooks.forward(ctypes.byref(params[0]), ctypes.byref(args))`` (Warp 1.20; found in the source
    text, so any other Warp falls back to ``Launch.launch``), where the only other step of its CPU
    branch is the CPU graph capture (APIC): while one is active (``runtime._apic_capture``), the
    launch goes through Warp.  Struct parameters are copied into the argument struct at every call,
    as Warp does, so a changed field of the same struct instance is seen."""
    if not _CPU_CALL:
        ok = False
        try:
            from warp._src import context as ctx

            inv, launch = inspect.getsource(ctx.invoke), inspect.getsource(ctx.Launch.launch)
            cpu = launch[launch.index("if self.device.is_cpu:"):launch.index("\n        else:\n")]  # its CPU branch
            ok = ("hooks.forward(ctypes.byref(params[0]), ctypes.byref(args))" in inv
                  and "args = ArgsStruct()" in inv and "setattr(args, field[0], params[1 + i])" in inv
                  and "apic_capture = _get_apic_capture_for_device(self.device)" in launch
                  and cpu.count("invoke(") == 2  # invoke_cpu_blocks (block_dim > 1) and invoke
                  and "invoke(self.kernel, self.hooks, self.params, self.adjoint)" in cpu
                  and hasattr(ctx.runtime, "_apic_capture"))
        except (ImportError, AttributeError, OSError, TypeError, ValueError):
            ok = False
        _CPU_CALL.append(ok)
    return _CPU_CALL[0]


def _cpu_call(cmd):
    """(forward hook, argument struct type, parameter list, Warp's runtime) of a recorded CPU launch that has run
    through Warp once (so that Warp has built and cached its argument struct type), or None."""
    if not (cmd.device.is_cpu and cpu_call_supported()) or cmd.adjoint or cmd.block_dim > 1:
        return None
    params = cmd.params
    cached = getattr(cmd.kernel, "_invoke_cache", {}).get((tuple(type(p) for p in params[1:]), False))
    if cached is None or len(cached) != 2:
        return None
    args_type, fields = cached
    if len(fields) != len(params) - 1:
        return None
    from warp._src import context as ctx
    return cmd.hooks.forward, args_type, params, ctx.runtime


def _launch(kernel, dim, args, device, cache: LaunchCache | None, slot=0, block_dim: int = 256) -> None:
    if dim <= 0:
        return
    if cache is None:
        wp.launch(kernel, dim=dim, inputs=args, device=device, block_dim=block_dim)
    else:
        cache.launch(kernel, dim, args, device, slot, block_dim)


def _chunked(kernel, n_total, args, device, pool, chunks, cache) -> None:
    """args + [tid_offset]; on the CPU with a pool, contiguous ranges run on several threads
    (Warp releases the GIL in CPU kernels); the launches are packed in this thread."""
    if pool is None or chunks <= 1 or not device.is_cpu:
        _launch(kernel, n_total, list(args) + [0], device, cache)
        return
    cache = cache if cache is not None else LaunchCache()
    bounds = [n_total * c // chunks for c in range(chunks + 1)]
    cmds = [cache.prepare(kernel, b - a, list(args) + [a], device, ("chunk", c))
            for c, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])) if b > a]
    futs = [pool.submit(cmd.launch) for cmd in cmds]
    for f in futs:
        f.result()
