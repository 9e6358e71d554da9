"""The CPU deadlock workaround (:mod:`shc.xla_cpu`): when it sets its XLA flag, and that a
vmapped G1 step over 64 envs (which hung on its first call without the flag, 2-core CPU)
runs to the end in a fresh process that imports shc."""

import os
import subprocess
import sys
import textwrap

import pytest

from shc import xla_cpu

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize("environ, applied, flags", [
    ({"JAX_PLATFORMS": "cpu"}, True, xla_cpu.FLAG),
    ({"JAX_PLATFORMS": "cpu", "XLA_FLAGS": "--a=1"}, True, f"--a=1 {xla_cpu.FLAG}"),
    ({"JAX_PLATFORMS": "cuda"}, False, None),
    ({"JAX_PLATFORMS": "cpu,cuda"}, False, None),
    ({"JAX_PLATFORMS": "cpu", xla_cpu.OPT_OUT: "0"}, False, None),
    # the user's own value of the flag stands, either way
    ({"JAX_PLATFORMS": "cpu", "XLA_FLAGS": f"--{xla_cpu.FLAG_NAME}=true"}, False,
     f"--{xla_cpu.FLAG_NAME}=true"),
    ({"JAX_PLATFORMS": "cuda", "XLA_FLAGS": xla_cpu.FLAG}, True, xla_cpu.FLAG),
])
def test_apply_sets_the_flag_only_where_it_belongs(environ, applied, flags):
    env = dict(environ)
    assert xla_cpu.apply(env) is applied
    assert env.get("XLA_FLAGS") == flags
    assert xla_cpu.apply(env) is applied  # idempotent
    assert env.get("XLA_FLAGS") == flags


def test_without_jax_platforms_the_installed_plugins_decide(monkeypatch):
    import importlib.metadata

    monkeypatch.setattr(importlib.metadata, "entry_points", lambda group: [])
    assert xla_cpu.cpu_only({})
    monkeypatch.setattr(importlib.metadata, "entry_points", lambda group: ["xla_cuda12"])
    assert not xla_cpu.cpu_only({})


def test_vmapped_g1_step_over_64_envs_does_not_hang():
    script = textwrap.dedent("""
        import os
        import jax, jax.numpy as jnp
        import shc  # sets the flag before the backend exists
        assert "--xla_cpu_enable_concurrency_optimized_scheduler=false" in os.environ["XLA_FLAGS"]
        from shc.envs import nav
        import configs.g1 as g1
        cfg = g1.get_config("locomotion").env
        cfg.unlock(); cfg.lidar.enabled = False
        env = nav.NavEnv(cfg)
        p = env.default_params()
        s = jax.jit(jax.vmap(lambda k: env.reset(p, k)))(jax.random.split(jax.random.PRNGKey(0), 64))
        step = jax.jit(jax.vmap(lambda s, a: env.step(p, s, a)))
        a = jnp.zeros((64, env.action_size))
        for _ in range(10):
            s = step(s, a)
            jax.block_until_ready(s)
        print("steps done", int(s.info.step[0]))
    """)
    env = dict(os.environ)
    # The conftest's XLA_FLAGS (cheap compiles) stay: with them and without shc's flag the
    # first call hung too (64 envs, 300 s, 2-core CPU, 2026-12-16), and the test takes 90 s
    # instead of 136 s. shc's flag must come from ``import shc`` (asserted in the script).
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split()
                                if xla_cpu.FLAG_NAME not in f)
    env["PYTHONPATH"] = ROOT
    try:
        out = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env,
                             capture_output=True, text=True, timeout=300)
    except subprocess.TimeoutExpired:
        pytest.fail("64 vmapped G1 steps did not finish in 300 s: the CPU deadlock is back "
                    "(see shc.xla_cpu)")
    assert out.returncode == 0, out.stderr[-3000:]
    assert "steps done" in out.stdout
