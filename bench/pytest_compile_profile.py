"""A pytest plugin (profiling only): which test compiles which XLA program, and which
programs it writes to JAX's persistent compilation cache.

One JSON line per test to ``$CACHEPROF_OUT`` (default ``/tmp/cacheprof.jsonl``): its
wall time, the cache files it added (also those that a subprocess it started wrote) and
this process's ``/jax/core/compile/backend_compile_duration`` events of at least 1 s.
Run it on an empty cache, so that every program compiles::

    JAX_COMPILATION_CACHE_DIR=/tmp/empty-cache PYTHONPATH=bench:. \\
        python -m pytest -q -p pytest_compile_profile -p no:cacheprovider

(``bench/results/2026-12-17_cpu2_pytest_compiles.jsonl`` is one such run.)
"""

import json
import os
import pathlib
import time

import pytest

_compiles = []
_registered = False


def _listener(event, duration, **kw):
    if event.endswith("backend_compile_duration") and duration >= 1.0:
        _compiles.append((kw.get("fun_name", ""), round(duration, 2)))


def _cache_files():
    d = pathlib.Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    return {p.name: p.stat().st_size for p in d.glob("*-cache")} if d.is_dir() else {}


def pytest_configure(config):
    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        raise pytest.UsageError("pytest_compile_profile: set JAX_COMPILATION_CACHE_DIR "
                                "(an empty folder) so that cache writes can be attributed")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    global _registered
    import jax.monitoring
    if not _registered:
        jax.monitoring.register_event_duration_secs_listener(_listener)
        _registered = True
    before = _cache_files()
    _compiles.clear()
    t0 = time.time()
    yield
    new = {k: v for k, v in _cache_files().items() if k not in before}
    with open(os.environ.get("CACHEPROF_OUT", "/tmp/cacheprof.jsonl"), "a") as f:
        f.write(json.dumps({"test": item.nodeid, "secs": round(time.time() - t0, 1),
                            "new_cache": new, "compiles": list(_compiles)}) + "\n")
