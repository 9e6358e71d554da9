"""Where a policy's gait fails: flat-ground trials under fixed velocity commands.

The gait check (``python -m shc.evaluate --joystick N``) samples random commands, so
which command a fall came under is known only for the falls. This diagnostic holds
each trial's command fixed for the whole episode (the env's ``cmd_*`` ranges pinned
to one value, no zero commands) over a grid of (vx, vy) and yaw rates, and reports
per command: fell or not, time walked, the linear-velocity and yaw-rate tracking
errors (``shc.metrics.tracking_errors``, the first second left out) and the mean body
velocity reached. Nominal env params, as in the evaluation.

    python -m bench.command_grid --checkpoint training/locomotion/policy \
        --vx -0.6,-0.3,0,0.5,1.0 --vy -0.4,0,0.4 --yaw 0 --seconds 10 --out grid.json

All trials run in one jitted, vmapped call (one compile). Prints a markdown table.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from shc import evaluate


def grid_commands(vx, vy, yaw) -> np.ndarray:
    """f32 [N, 3]: every (vx, vy, wz) of the grid, vx slowest."""
    return np.array(list(itertools.product(vx, vy, yaw)), np.float32).reshape(-1, 3)


def run_grid(policy: evaluate.Policy, commands: np.ndarray, seconds: float, seed: int = 0,
             settle_s: float = evaluate.JOYSTICK_SETTLE_S, log=print) -> dict:
    """One trial per command row (f32 [N, 3]) of :func:`shc.evaluate.joystick_trial`;
    returns {metric: np.ndarray [N]}, with the velocities reached as mean_vx / mean_vy /
    mean_yaw_rate."""
    if policy.kind != "mjx":
        raise evaluate.ArgumentError(f"{policy.name}: a command grid needs a checkpoint policy")
    commands = np.asarray(commands, np.float32)
    if commands.ndim != 2 or commands.shape[1] != 3 or len(commands) == 0:
        raise evaluate.ArgumentError(f"commands must be [N, 3] with N > 0, got {commands.shape}")
    dt = float(policy.env_cfg.ctrl_dt)
    settle = int(round(settle_s / dt))
    env, num_steps, layouts, reset_keys = evaluate.joystick_batch(
        policy.env_cfg, len(commands), seed, seconds)
    base = evaluate.eval_params(env)

    def pinned(cmd):  # each command range of one value: the env samples exactly ``cmd``
        pin = lambda v: jnp.stack([v, v])  # noqa: E731
        return base.replace(cmd_lin_x=pin(cmd[0]), cmd_lin_y=pin(cmd[1]),
                            cmd_yaw=pin(cmd[2]), cmd_zero_prob=jnp.zeros(()))

    t0 = time.time()
    # The gait check's sweep (one program for both), with per-trial env params
    sweep = evaluate.make_joystick_sweep(env, policy.policy_fn, num_steps, settle)
    out = jax.device_get(sweep(jax.vmap(pinned)(jnp.asarray(commands)), policy.params,
                               policy.init_carry, layouts, reset_keys))
    out = {k: np.asarray(v) for k, v in out.items()}
    log(f"[grid] {policy.name}: {len(commands)} commands x {num_steps} steps in "
        f"{time.time() - t0:.1f} s (compile included)")
    # The env must have given exactly the pinned command at every running step: it is
    # the last one's, and no change restarted the settle window (resampling from a range
    # of one value gives it again; no zero draws).
    end = np.stack([out["end_cmd_x"], out["end_cmd_y"], out["end_cmd_yaw"]], -1)
    running = np.round(out["episode_time"] / dt).astype(np.int64)
    if not (np.allclose(end, commands, atol=1e-6)
            and np.all(out["tracked_steps"] == np.maximum(running - settle, 0))):
        raise AssertionError("the env's commands left the pinned ones")
    out["mean_vx"], out["mean_vy"] = out.pop("mean_lin_vel").T
    return out


def markdown(commands: np.ndarray, m: dict, seconds: float) -> str:
    lines = [f"| vx | vy | wz | fell | time walked s (of {seconds:g}) | lin err m/s | "
             "yaw err rad/s | mean vx | mean vy | mean wz |",
             "|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|"]
    f = lambda x, sign="": "n/a" if not np.isfinite(x) else f"{x:{sign}.2f}"  # noqa: E731
    for i, c in enumerate(commands):
        lines.append(
            f"| {c[0]:+.2f} | {c[1]:+.2f} | {c[2]:+.2f} | {'yes' if m['fall'][i] else 'no'} | "
            f"{m['episode_time'][i]:.1f} | {f(m['lin_vel_error'][i])} | "
            f"{f(m['yaw_rate_error'][i])} | {f(m['mean_vx'][i], '+')} | "
            f"{f(m['mean_vy'][i], '+')} | {f(m['mean_yaw_rate'][i], '+')} |")
    return "\n".join(lines)


def _floats(s: str) -> list[float]:
    try:
        return [float(x) for x in s.split(",") if x.strip()]
    except ValueError as e:
        raise evaluate.ArgumentError(f"not a comma-separated list of numbers: {s!r}") from e


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True,
                    help="[NAME=]run folder, checkpoints folder or policy export")
    ap.add_argument("--vx", default="-0.6,-0.3,0,0.5,1.0")
    ap.add_argument("--vy", default="-0.4,0,0.4")
    ap.add_argument("--yaw", default="0")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="", help="write the per-command metrics as JSON here")
    a = ap.parse_args(argv)
    if not a.seconds > 0:
        raise evaluate.ArgumentError(f"--seconds must be > 0, got {a.seconds}")
    cmds = grid_commands(_floats(a.vx), _floats(a.vy), _floats(a.yaw))
    policy = evaluate.checkpoint_policy(a.checkpoint)
    m = run_grid(policy, cmds, a.seconds, a.seed, log=lambda s: print(s, file=sys.stderr))
    md = markdown(cmds, m, a.seconds)
    print(md)
    res = {"policy": policy.name, "seconds": a.seconds, "seed": a.seed,
           "commands": cmds.tolist(),
           "metrics": {k: v.tolist() for k, v in m.items()},
           "markdown": md}
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(res, fh, indent=1)
    return res


if __name__ == "__main__":
    try:
        main()
    except evaluate.ArgumentError as e:  # a bad flag or checkpoint: one line, no traceback
        raise SystemExit(f"error: {e}") from None
