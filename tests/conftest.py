"""Test-session setup: offline model, cheap CPU compiles, one compile per session."""

import os
import pathlib
import tempfile

_ROOT = pathlib.Path(__file__).resolve().parents[1]
_SHARED = _ROOT.parent / "shared" / "menagerie"
if "MENAGERIE_ROOT" not in os.environ and _SHARED.is_dir():
    os.environ["MENAGERIE_ROOT"] = str(_SHARED)
elif os.environ.get("MENAGERIE_ROOT"):
    # The README's relative MENAGERIE_ROOT=../shared/menagerie must also hold for
    # subprocesses that start elsewhere (the notebook kernels run in notebooks/).
    os.environ["MENAGERIE_ROOT"] = os.path.abspath(os.environ["MENAGERIE_ROOT"])
# XLA's CPU backend spends most of a test's time optimizing code that then runs
# a handful of steps: turn the expensive passes off (tests only).
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                           " --xla_backend_optimization_level=0"
                           " --xla_llvm_disable_expensive_passes=true").strip()
# Share compiled programs between this process and the CLI subprocesses it starts.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      os.path.join(tempfile.gettempdir(), "shc-test-jax-cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "2")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import shc  # noqa: E402,F401  (before any JAX backend: shc.xla_cpu)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import pytest  # noqa: E402


def nominal_params(env):
    """Env params with randomization, noise and pushes off."""
    p = env.default_params()
    one = jnp.array([1.0, 1.0])
    return p.replace(friction=one, mass_scale=one, torso_mass_add=jnp.zeros(2),
                     armature_scale=one, frictionloss_scale=one, kp_scale=one, kd_scale=one,
                     init_qpos_noise=jnp.array(0.0), push_vel=jnp.array(0.0),
                     noise_level=jnp.array(0.0))


@pytest.fixture(scope="session")
def g1_env():
    from shc.envs import nav
    return nav.NavEnv(nav.default_config())


@pytest.fixture(scope="session")
def g1_fns(g1_env):
    """Jitted, vmapped reset/step of the LiDAR-free G1 env (compiled once)."""
    reset = jax.jit(jax.vmap(g1_env.reset, in_axes=(None, 0)))
    step = jax.jit(jax.vmap(g1_env.step, in_axes=(None, 0, 0)))
    return reset, step
