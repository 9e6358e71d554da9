"""Does the gait carry over to C MuJoCo? The command grid in MJX and in C MuJoCo, side by side.

``bench.command_grid`` holds one fixed velocity command per flat-ground trial in the
training simulator (MJX: feet-only contacts, 3 / 5 solver iterations, meshes stripped).
This runs the same grid, trial for trial (same layouts: the gait check's origin and
heading of trial i), through ``shc.deploy.mujoco_runner`` as well: the ONNX export of the
same policy in C MuJoCo with the meshed Menagerie model, all its contact pairs and
MuJoCo's default 100 / 50 solver iterations. Both with noise-free LiDAR and nominal
parameters, as the evaluation. Per command and simulator: fell or not, time walked,
linear-velocity tracking error (the first second left out) and the velocities reached.

    python -m bench.sim2sim_grid --checkpoint training/locomotion/policy \
        --vx -0.6,-0.3,0,0.5,1.0 --vy -0.4,0,0.4 --yaw 0 --seconds 10 --out s2s.json
    python -m bench.sim2sim_grid --checkpoint training/locomotion/policy --joystick 30

``--joystick N`` runs the gait check itself instead (``shc.evaluate --joystick N``: 20 s
episodes, commands sampled and resampled by the env) in MJX, records the command of every
step, and replays those schedules in C MuJoCo.

The ONNX graph is checked against the checkpoint's network first (``shc.export``'s
check); a mismatch stops the run. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

from bench import command_grid
from shc import evaluate

EXPORT_TOLERANCE = 1e-5


def export_checked(checkpoint: str, folder: str) -> tuple[str, float]:
    """The ONNX export of ``checkpoint`` in ``folder`` and its max |ONNX - JAX| on random
    inputs (``shc.export``'s check); a RuntimeError above :data:`EXPORT_TOLERANCE`."""
    from shc.deploy import onnx_export

    onnx_path, _ = onnx_export.export_onnx(checkpoint, os.path.join(folder, "policy.onnx"))
    err = onnx_export.verify(checkpoint, onnx_path)
    if not err <= EXPORT_TOLERANCE:
        raise RuntimeError(f"the ONNX export of {checkpoint} differs from its network by "
                           f"{err:.3g} (> {EXPORT_TOLERANCE:g}); C MuJoCo would not run this "
                           "policy")
    return onnx_path, err


def run_mujoco(onnx_path: str, commands: np.ndarray, seconds: float, seed: int = 0,
               iterations: int = 100, ls_iterations: int = 50, log=print) -> dict:
    """One C-MuJoCo flat-ground episode per command row (trial i for row i; a row is a
    fixed command [3] or a schedule [T, 3]); returns {metric: np.ndarray [N]} with the
    keys of ``MujocoRunner.gait_metrics``."""
    from shc.deploy import mujoco_runner as mr
    from shc.deploy.policy import OnnxPolicy

    policy = OnnxPolicy(onnx_path)
    rows = []
    t0 = time.time()
    for i, cmd in enumerate(np.asarray(commands, np.float64)):  # [3] or a schedule [T, 3]
        runner = mr.MujocoRunner(policy, mr.FLAT, seed, lidar_noise=False,
                                 iterations=iterations, ls_iterations=ls_iterations,
                                 command=cmd, trial=i)
        runner.run(seconds)
        rows.append(runner.gait_metrics())
    log(f"[sim2sim] {len(rows)} C-MuJoCo episodes of {seconds:g} s in {time.time() - t0:.1f} s")
    return {k: np.array([r[k] for r in rows]) for k in rows[0]}


def mjx_joystick(policy: evaluate.Policy, trials: int, seed: int, seconds: float,
                 log=print) -> tuple[dict, np.ndarray]:
    """The gait check's ``trials`` flat-ground joystick episodes in MJX, the very program
    of ``shc.evaluate --joystick`` (:func:`shc.evaluate.run_joystick`; the env samples and
    resamples the commands) -> ({metric: [N]}, f32 [N, T, 3] the command each step acted
    on)."""
    m = evaluate.run_joystick(policy, trials, seed, seconds=seconds, log=log,
                              with_commands=True)
    cmds = m.pop("cmd")
    m["mean_vx"], m["mean_vy"] = m.pop("mean_lin_vel").T
    return m, cmds


def markdown_joystick(mjx: dict, muj: dict, seconds: float) -> str:
    f = lambda x: "n/a" if not np.isfinite(x) else f"{x:.2f}"  # noqa: E731

    def cell(m, i):
        walked = f"fell at {m['episode_time'][i]:.1f} s" if m["fall"][i] else "walked"
        return f"{walked} | {f(m['lin_vel_error'][i])} | {f(m['yaw_rate_error'][i])}"

    n = len(mjx["fall"])
    lines = [f"| trial | MJX ({seconds:g} s) | lin err | yaw err | C MuJoCo | lin err | "
             "yaw err |", "|---:|---|---:|---:|---|---:|---:|"]
    lines += [f"| {i} | {cell(mjx, i)} | {cell(muj, i)} |" for i in range(n)]

    def mean(m, k):  # over the trials with a tracking error (NaN: no step counted)
        v = np.asarray(m[k], np.float64)
        return f(v[np.isfinite(v)].mean()) if np.isfinite(v).any() else "n/a"

    lin, yaw = "lin_vel_error", "yaw_rate_error"
    lines.append(f"\nFalls: MJX {int(np.sum(mjx['fall']))} of {n}, C MuJoCo "
                 f"{int(np.sum(muj['fall']))} of {n}; mean linear error {mean(mjx, lin)} / "
                 f"{mean(muj, lin)} m/s, yaw-rate error {mean(mjx, yaw)} / {mean(muj, yaw)} "
                 "rad/s.")
    return "\n".join(lines)


def markdown(commands: np.ndarray, mjx: dict, muj: dict, seconds: float) -> str:
    f = lambda x: "n/a" if not np.isfinite(x) else f"{x:+.2f}"  # noqa: E731

    def cell(m, i):
        walked = "fell at {:.1f} s".format(m["episode_time"][i]) if m["fall"][i] else "walked"
        if m["diverged"][i]:
            walked = "diverged at {:.1f} s".format(m["episode_time"][i])
        err = m["lin_vel_error"][i]
        return (f"{walked} | {'n/a' if not np.isfinite(err) else f'{err:.2f}'} | "
                f"{f(m['mean_vx'][i])}, {f(m['mean_vy'][i])}, {f(m['mean_yaw_rate'][i])}")

    lines = [f"| command vx, vy, wz | MJX ({seconds:g} s) | lin err | reached vx, vy, wz | "
             "C MuJoCo | lin err | reached vx, vy, wz |",
             "|---|---|---:|---|---|---:|---|"]
    for i, c in enumerate(commands):
        lines.append(f"| {c[0]:+.2f}, {c[1]:+.2f}, {c[2]:+.2f} | {cell(mjx, i)} | "
                     f"{cell(muj, i)} |")
    return "\n".join(lines)


GRID_DEFAULTS = {"vx": "-0.6,-0.3,0,0.5,1.0", "vy": "-0.4,0,0.4", "yaw": "0"}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.sim2sim_grid",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True,
                    help="[NAME=]run folder, checkpoints folder or policy export")
    for k, v in GRID_DEFAULTS.items():  # None: not given (an error with --joystick)
        ap.add_argument(f"--{k}", default=None, help=f"grid values (default {v})")
    ap.add_argument("--joystick", type=int, default=0,
                    help="N > 0: instead of the grid, the gait check's N joystick episodes "
                         "(shc.evaluate --joystick N), their MJX commands replayed in C MuJoCo")
    ap.add_argument("--seconds", type=float, default=None,
                    help="episode length (default 10 s for the grid, 20 s for --joystick)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--iterations", type=int, default=100, help="C MuJoCo solver iterations")
    ap.add_argument("--ls-iterations", type=int, default=50)
    ap.add_argument("--out", default="", help="write both simulators' metrics as JSON here")
    a = ap.parse_args(argv)
    from shc.envs import scenarios as scen

    if a.joystick < 0:
        raise evaluate.ArgumentError(f"--joystick must be >= 0, got {a.joystick}")
    given = [k for k in GRID_DEFAULTS if getattr(a, k) is not None]
    if a.joystick and given:
        raise evaluate.ArgumentError(f"{', '.join('--' + k for k in given)}: the grid's "
                                     "values, not used with --joystick (its commands are "
                                     "the gait check's)")
    grid = {k: getattr(a, k) or v for k, v in GRID_DEFAULTS.items()}
    seconds = a.seconds if a.seconds is not None else (
        scen.JOYSTICK_TIME_S if a.joystick else 10.0)
    if not seconds > 0:
        raise evaluate.ArgumentError(f"--seconds must be > 0, got {seconds}")
    policy = evaluate.checkpoint_policy(a.checkpoint)
    path = policy.source  # as evaluate parsed [NAME=]DIR (a folder name may hold "=")
    log = lambda s: print(s, file=sys.stderr)  # noqa: E731
    with tempfile.TemporaryDirectory() as tmp:
        onnx_path, err = export_checked(path, tmp)
        log(f"[sim2sim] ONNX export checked: max |onnx - jax| = {err:.2g}")
        if a.joystick:
            mjx, cmds = mjx_joystick(policy, a.joystick, a.seed, seconds, log=log)
        else:
            cmds = command_grid.grid_commands(command_grid._floats(grid["vx"]),
                                              command_grid._floats(grid["vy"]),
                                              command_grid._floats(grid["yaw"]))
            mjx = command_grid.run_grid(policy, cmds, seconds, a.seed, log=log)
        muj = run_mujoco(onnx_path, cmds, seconds, a.seed, a.iterations, a.ls_iterations,
                         log=log)
    md = (markdown_joystick(mjx, muj, seconds) if a.joystick
          else markdown(cmds, mjx, muj, seconds))
    print(md)
    keys = ("fall", "diverged", "episode_time", "lin_vel_error", "yaw_rate_error", "mean_vx",
            "mean_vy", "mean_yaw_rate", "tracked_steps")
    res = {"policy": policy.name, "checkpoint": path, "seconds": seconds, "seed": a.seed,
           "joystick": a.joystick, "mujoco_iterations": [a.iterations, a.ls_iterations],
           "export_error": err,
           "commands": None if a.joystick else cmds.tolist(),
           "mjx": {k: np.asarray(mjx[k]).tolist() for k in keys},
           "mujoco": {k: np.asarray(muj[k]).tolist() for k in keys}, "markdown": md}
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(res, fh, indent=1)
    return res


if __name__ == "__main__":
    try:
        main()
    except evaluate.ArgumentError as e:  # a bad flag or checkpoint: one line, no traceback
        raise SystemExit(f"error: {e}") from None
