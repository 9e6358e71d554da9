"""A workaround for a deadlock of XLA's CPU runtime in vmapped MJX steps.

What happens (measured 2026-12-15 on a 2-core CPU, jax/jaxlib 0.10.2, mujoco-mjx 3.17):
``jax.vmap(env.step)`` of the G1 over 16 to 128 envs compiles (20-30 s) and then, at
some call, hangs for good with the CPU idle. At 64 envs the first call hung; at 32 and 48
envs a later call (within 100 steps). A native stack of the hung process shows both of
XLA's CPU worker threads inside jaxlib's batched LAPACK Cholesky (``lapack_spotrf_ffi``,
MJX's mass-matrix factorization and Newton solver), each in ``ParallelBatchMap`` waiting
for sub-tasks it queued on the same, now fully blocked, thread pool. Two Cholesky
factorizations ran at once: thread-pool starvation.

``--xla_cpu_multi_thread_eigen=false`` (a workaround reported elsewhere for XLA CPU
hangs under vmap) does not help here, nor does
``--xla_cpu_use_thunk_runtime=false``. ``--xla_cpu_enable_concurrency_optimized_scheduler=false``
does: with it 16 and 32 envs ran 1,500 steps each, 64 envs 300 and 128 envs 300 steps
without a hang (27, 44, 74 and 156 ms per step), where every run without it hung.
Its cost where the default scheduler still runs (4 and 16 envs): the physics floor
16-22 % and the env step 2-14 % slower (BENCHMARKS.md, 2026-12-15 CPU section).

:func:`apply` adds that flag to ``XLA_FLAGS`` when JAX can only run on the CPU (no PJRT
GPU/TPU plugin installed, or ``JAX_PLATFORMS=cpu``) and the user has not set the flag
either way. ``import shc`` calls it, so it must come before JAX creates its backends
(the first array); it warns when that is too late. ``SHC_XLA_CPU_WORKAROUND=0`` turns it off.
"""

from __future__ import annotations

import importlib.metadata
import os
import warnings

FLAG_NAME = "xla_cpu_enable_concurrency_optimized_scheduler"
FLAG = f"--{FLAG_NAME}=false"
OPT_OUT = "SHC_XLA_CPU_WORKAROUND"


def cpu_only(environ=os.environ) -> bool:
    """True when JAX can only use the CPU: ``JAX_PLATFORMS`` names nothing else, or (unset)
    no accelerator plugin is installed (the CUDA wheels register one as ``jax_plugins``)."""
    platforms = environ.get("JAX_PLATFORMS", "").strip().lower()
    if platforms:
        return {p.strip() for p in platforms.split(",") if p.strip()} <= {"cpu"}
    return not list(importlib.metadata.entry_points(group="jax_plugins"))


def apply(environ=os.environ) -> bool:
    """Adds :data:`FLAG` to ``environ["XLA_FLAGS"]`` where it applies (see the module
    docstring); returns whether the flag is now set by us or was set to false already."""
    flags = environ.get("XLA_FLAGS", "")
    if FLAG_NAME in flags:  # the user chose a value: theirs stands
        return FLAG in flags.split()
    if environ.get(OPT_OUT, "1") == "0" or not cpu_only(environ):
        return False
    environ["XLA_FLAGS"] = f"{flags} {FLAG}".strip()
    if environ is os.environ:
        try:
            from jax._src import xla_bridge
            late = xla_bridge.backends_are_initialized()
        except Exception:  # noqa: BLE001 - a private API: no warning rather than a crash
            late = False
        if late:
            warnings.warn(
                f"shc was imported after JAX created its backends, so {FLAG} (a workaround "
                "for a deadlock of vmapped MJX steps on the CPU, see shc.xla_cpu) does not "
                "apply in this process: import shc first, or set it in XLA_FLAGS yourself.",
                RuntimeWarning, stacklevel=3)
    return True
