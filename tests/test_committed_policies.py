"""The policies committed to the repository (``training/<run>/policy``, the latest export of
each training run, and ``policies/<name>``, the shipped ones) load with the current code:
their observation spec is the one their own env config builds today, the actor runs and
gives finite actions, and each stays within the few-MB rule for files in git (a shipped
policy is actor-only, under 5 MB; a training run's export may hold its critics too, the
repository's resumable copy of the run: under 8 MB)."""

import glob
import json
import os

import jax
import numpy as np
import pytest

from shc import evaluate
from shc.agents import checkpoint as ckpt_lib
from shc.agents import load_policy

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# shipped policies first: the CLI test below evaluates the first one (issue 7: "CI runs a
# short evaluation of the shipped policy"), a training run's export while none is shipped
COMMITTED = (sorted(glob.glob(os.path.join(ROOT, "policies", "*")))
             + sorted(glob.glob(os.path.join(ROOT, "training", "*", "policy"))))
MAX_BYTES = 5_000_000             # actor + normalizer (a G1 policy: 3.9 MB)
MAX_BYTES_WITH_CRITICS = 8_000_000  # every parameter + normalizer (a G1 run: 6.6 MB)


def test_there_is_a_committed_policy():
    assert COMMITTED, "no committed policy export found under training/*/policy or policies/*"


@pytest.mark.parametrize("path", COMMITTED, ids=[os.path.relpath(p, ROOT) for p in COMMITTED])
def test_committed_policy_loads_and_acts(path):
    from shc.envs import nav

    policy_fn, params, carry = load_policy(path)  # checks format, CRC and shapes
    with open(os.path.join(path, ckpt_lib.POLICY_META)) as f:
        meta = json.load(f)
    critics = bool(meta.get("includes_critics", False))
    shipped = os.path.relpath(path, ROOT).split(os.sep)[0] == "policies"
    assert not (critics and shipped), \
        f"{path}: a shipped policy holds the actor only (export it without critics)"
    size = sum(os.path.getsize(f) for f in glob.glob(os.path.join(path, "*")))
    assert size < (MAX_BYTES_WITH_CRITICS if critics else MAX_BYTES), f"{path}: {size} bytes"
    env = nav.NavEnv(evaluate.load_env_config(path))
    spec = {k: (list(s), np.dtype(d).name) for k, (s, d) in env.observation_spec.items()}
    saved = {k: (list(s), np.dtype(d).name)
             for k, (s, d) in meta["spec"]["observation_spec"].items()}
    assert spec == saved, "the env config saved with the policy no longer builds its observations"
    assert meta["spec"]["action_size"] == env.action_size
    rng = np.random.default_rng(0)
    obs = {k: (rng.normal(size=s).astype(d) if np.dtype(d) != bool else np.ones(s, bool))
           for k, (s, d) in env.observation_spec.items()}
    step = jax.jit(policy_fn)
    a1, carry = step(params, carry, obs)
    a2, _ = step(params, carry, obs)
    assert a1.shape == (env.action_size,)
    assert np.all(np.isfinite(a1)) and np.all(np.isfinite(a2))
    if carry:  # the GRU state carries information from one step to the next
        assert not np.allclose(a1, a2)


@pytest.mark.parametrize("path", COMMITTED[:1],
                         ids=[os.path.relpath(p, ROOT) for p in COMMITTED[:1]])
def test_committed_policy_runs_the_evaluation_cli(path, tmp_path):
    """The CI's short evaluation of a committed policy: ``python -m shc.evaluate
    --checkpoint DIR`` on this fresh install, the CPU, the MJX env with LiDAR (a 0.5 s
    gait check; its numbers are not asserted: the policy may not walk yet)."""
    out = evaluate.main(["--checkpoint", f"committed={path}", "--scenarios", "none",
                         "--joystick", "1", "--joystick-seconds", "0.5", "--out",
                         str(tmp_path)])
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["settings"]["joystick_time_s"] == 0.5
    (trial,) = res["results"]["committed"]["joystick"]["trials"]
    assert trial["diverged"] is False
    assert 0.0 < trial["episode_time"] <= 0.5 + 1e-6
    assert out["markdown"].startswith("### Gait")
    assert "| committed |" in (tmp_path / "results.md").read_text()
