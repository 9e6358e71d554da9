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
# XLA's older CPU code emitters compile the G1 programs ~30 % faster than its fusion
# emitters (the cold suite on 2 cores: 16 min 46 s -> 14 min 7 s, BENCHMARKS.md). An
# XLA that no longer knows the flag would abort at its first backend, so it is only
# added where a probe with this jaxlib accepted it (cached per jaxlib version).
_FAST_EMITTERS = "--xla_cpu_use_fusion_emitters=false"


def _xla_accepts(flag: str) -> bool:
    import importlib.metadata
    import subprocess
    import sys

    version = importlib.metadata.version("jaxlib")
    mark = pathlib.Path(tempfile.gettempdir()) / f"shc-xla-flag-{version}-{flag.strip('-')}"
    if not mark.exists():
        env = dict(os.environ, XLA_FLAGS=flag, JAX_PLATFORMS="cpu")
        ok = subprocess.run([sys.executable, "-c", "import jax; jax.devices()"], env=env,
                            capture_output=True).returncode == 0
        tmp = mark.with_name(f"{mark.name}.{os.getpid()}")
        tmp.write_text("1" if ok else "0")
        os.replace(tmp, mark)  # atomic: the other xdist worker reads all or nothing
    return mark.read_text() == "1"


if "fusion_emitters" not in os.environ["XLA_FLAGS"] and _xla_accepts(_FAST_EMITTERS):
    os.environ["XLA_FLAGS"] += " " + _FAST_EMITTERS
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


def step_quantities(**kw):
    """``rewards.StepQuantities`` of a standing robot (29 joints at 0, no obstacle, no
    command, feet down; ``rewards.standing_quantities``); ``kw`` overrides fields (bools
    stay bool, numbers float32)."""
    from shc.envs import rewards

    def arr(v):
        if isinstance(v, jax.Array):
            return v
        a = jnp.asarray(v)
        return a if a.dtype == jnp.bool_ else a.astype(jnp.float32)

    return rewards.standing_quantities(**{k: arr(v) for k, v in kw.items()})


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
