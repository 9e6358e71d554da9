"""Evaluation sweep: policies x scenarios -> success rates, safety/comfort times, plots.

    python -m shc.evaluate --checkpoint runs/p3o_cbf [--checkpoint PPO=runs/ppo ...] \
        [--policy scripted] [--scenarios all|suspended,narrow,...] [--trials 30] \
        [--ablation-runs 10] [--seed 0] [--out eval/] [--max-steps N]

* Scenarios come from :mod:`shc.envs.scenarios`; trial ``i`` of a scenario uses
  :func:`~shc.envs.scenarios.trial_keys` ``(name, seed)``, so every policy sees the
  same layouts (and the same reset keys). ``suspended``, ``narrow``, ``cluttered``
  and ``dynamic`` get ``--trials`` trials (the paper: 30), ``ablation`` gets
  ``--ablation-runs`` (the paper: 10).
* A policy is either a checkpoint (``--checkpoint [NAME=]DIR``: loaded with
  ``shc.agents.load_policy``; the env is the checkpoint's saved ``env`` config -- the
  one the export or checkpoint holds, else the run's ``config.json``
  (:func:`find_config_json`) -- with randomization, pushes and noise at nominal)
  rolled out in the MJX env, or a scripted reference (``--policy scripted``: both planners of
  :mod:`shc.scripted`; or ``--policy potential_field`` / ``--policy blind``) rolled
  out kinematically on the same layouts.
* Commands come from the goal rule (:func:`shc.envs.commands.goal_command`) at a
  fixed goal speed (``--goal-speed``, 0.8 m/s).
* Per policy, all trials of all selected scenarios run as ONE ``jax.jit``-ed
  computation: ``vmap`` over trials of a ``lax.scan`` over steps (4 x 30 + 10 = 130
  MJX envs with the defaults: a GPU job; on a CPU keep ``--trials`` to a few). A trial's episode
  ends at a collision, a fall, a physics divergence, the goal or its scenario's time
  limit (``--max-steps`` overrides every scenario's limit; by default each uses its
  own, :data:`shc.envs.scenarios.TIME_LIMIT_S` at the env's control rate), and stays
  ended: its state, carry and metrics are frozen from then on.
* Metrics per trial: :mod:`shc.metrics` (success, collision, fall, time-out, time in
  unsafe / uncomfortable space, minimum D_obs, time to goal, path length, mean
  speed, approach speed, acceleration / jerk RMS).
* Outputs in ``--out``: ``results.md`` (also printed: success % per scenario per
  policy as the paper's Table III; unsafe / uncomfortable seconds on the ablation
  course as its Table II; a details table), ``results.json`` (settings, layouts and every
  trial's numbers) and ``trajectories_<scenario>.png`` (top-down paths of all
  policies on the same layouts, obstacles drawn as footprints: the paper's Fig. 3).

* Gait check (``--joystick N``, :func:`run_joystick`): N obstacle-free 20 s joystick
  episodes per checkpoint policy (the env samples and resamples the commands), with
  the fall rate and the velocity-tracking errors of :func:`shc.metrics.tracking_errors`
  (issue 7's gait goal); ``--scenarios none`` runs it alone.

* Devices: the trial axis is split over a 1D mesh of this process's devices
  (``--num-devices``, 0 = all; :mod:`shc.parallel`), the same way training splits
  its envs: the trial count is padded to a multiple of the device count (copies of
  the first trial, dropped from the results), policy and env parameters are
  replicated. Results do not depend on the device count.

The sweep core (:func:`make_mjx_sweep`, :func:`make_kinematic_sweep`,
:func:`evaluate`) takes any ``(policy_fn, params, init_carry)`` triple with
``policy_fn(params, carry, obs) -> (action, carry)``.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import math
import os
import sys
import time
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from shc import metrics as metrics_lib
from shc import parallel
from shc import scripted
from shc.envs import obstacles as obs_lib
from shc.envs import scenarios as scen

DEFAULT_GOAL_SPEED = 0.8
RESET_SALT = 0x5EED


class ArgumentError(ValueError):
    """Bad arguments to :func:`evaluate` (the CLI prints them as ``error: ...``)."""


# ------------------------------------------------------------------------- env config
def _tuplify(x):
    if isinstance(x, list):
        return tuple(_tuplify(v) for v in x)
    if isinstance(x, dict):
        return {k: _tuplify(v) for k, v in x.items()}
    return x


def _deep_update(base: dict, new: dict) -> dict:
    out = dict(base)
    for k, v in new.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_update(out[k], v)
        else:
            out[k] = _tuplify(v)
    return out


def default_env_config() -> ml_collections.ConfigDict:
    from shc.envs import nav

    return nav.default_config()


def env_config_from_dict(env: dict | None) -> ml_collections.ConfigDict:
    """The env config: ``nav.default_config()`` updated with a saved ``env`` section.

    Raises ValueError if that section is of another env (``kind`` not ``"g1"``, e.g. the
    toy CMDP's): the evaluation scenarios are G1 scenes."""
    kind = (env or {}).get("kind", "g1")
    if kind != "g1":
        raise ValueError(f"the checkpoint's env.kind is {kind!r}: the evaluation scenarios "
                         "and probes need a policy trained on the G1 env (env.kind 'g1')")
    base = default_env_config().to_dict()
    return ml_collections.ConfigDict(_deep_update(base, env or {}))


def find_config_json(checkpoint_dir: str, read_checkpoints: bool = True) -> dict | None:
    """The full training config saved with a checkpoint: the one the checkpoint itself
    holds (a policy export's ``policy.json``; with ``read_checkpoints``, the metadata of
    the latest step of an Orbax checkpoint folder or of a workdir's ``checkpoints/``),
    else ``config.json`` in the dir or up to two parents; None if there is none.

    The checkpoint's own config comes first: a run folder's ``config.json`` is its last
    launch's, which an older checkpoint of the run or an export copied elsewhere need not
    share. ``read_checkpoints=False`` where one process of several calls it (opening
    Orbax's checkpoint manager is collective)."""
    from shc.agents.checkpoint import saved_config  # lazy: only checkpoints need it

    d = os.path.abspath(checkpoint_dir)
    own = saved_config(d, read_checkpoints=read_checkpoints)
    if own is not None:
        return own
    for cand in (d, os.path.dirname(d), os.path.dirname(os.path.dirname(d))):
        p = os.path.join(cand, "config.json")
        if os.path.isfile(p):
            with open(p) as f:
                return json.load(f)
    return None


def load_env_config(checkpoint_dir: str) -> ml_collections.ConfigDict:
    cfg = find_config_json(checkpoint_dir)
    if cfg is None:
        print(f"warning: no config.json for {checkpoint_dir}; using the default env config",
              file=sys.stderr)
        return default_env_config()
    return env_config_from_dict(cfg.get("env"))


def eval_env_config(env_cfg: ml_collections.ConfigDict, num_steps: int):
    """A copy whose env time-out never cuts an evaluation episode (the sweep applies each
    scenario's own limit)."""
    cfg = ml_collections.ConfigDict(env_cfg.to_dict())
    cfg.episode_length = max(int(cfg.episode_length), int(num_steps) + 1)
    return cfg


def eval_params(env, goal_speed: float = DEFAULT_GOAL_SPEED):
    """Env params at nominal (no randomization, pushes or noise; the LiDAR scan from row
    0 of its pattern), fixed goal speed."""
    p = env.default_params()
    one = jnp.array([1.0, 1.0])
    p = p.replace(friction=one, mass_scale=one, torso_mass_add=jnp.zeros(2),
                  armature_scale=one, frictionloss_scale=one, kp_scale=one, kd_scale=one,
                  init_qpos_noise=jnp.array(0.0), push_vel=jnp.array(0.0),
                  noise_level=jnp.array(0.0), lidar_random_phase=jnp.array(False),
                  goal_speed=jnp.array([goal_speed, goal_speed], jnp.float32))
    if p.lidar is not None and hasattr(p.lidar, "noise_free"):
        p = p.replace(lidar=p.lidar.noise_free())
    return p


def slot_kinds_of(env_cfg) -> tuple:
    from shc.envs.nav import KIND_BY_NAME

    return tuple(KIND_BY_NAME[s] for s in env_cfg.slots)


# ------------------------------------------------------------------------ rollouts
def _tree_where(c, new, old):
    return jax.tree.map(lambda a, b: jnp.where(c, a, b), new, old)


def frozen_rollout(env, env_params, policy_fn, policy_params, init_carry, state, limit,
                   num_steps: int, record: Callable) -> dict:
    """``lax.scan`` of policy + env step from ``state``. A step is alive until the
    episode ends (``done``) or ``limit`` is reached; the env state and the policy carry
    are frozen from then on. ``record(prev, new, alive)`` (``new``: the state after the
    step, ``prev`` when not alive) gives each step's record; returns them stacked."""

    def body(c, t):
        st, carry, done = c
        alive = ~done & (t < limit)
        action, n_carry = policy_fn(policy_params, carry, st.obs)
        ns = env.step(env_params, st, action)
        new = _tree_where(alive, ns, st)
        rec = record(st, new, alive)
        carry = _tree_where(alive, n_carry, carry)
        return (new, carry, done | (alive & (ns.done > 0))), rec

    _, rec = jax.lax.scan(body, (state, init_carry, jnp.zeros((), bool)), jnp.arange(num_steps))
    return rec


def mjx_rollout(env, env_params, policy_fn, policy_params, init_carry, layout, key, limit,
                num_steps: int) -> metrics_lib.Trajectory:
    """One MJX trial from ``env.reset_to_layout``: ``lax.scan`` of policy + env step.
    Steps at or after ``limit`` or after the episode ended are not alive; the env
    state and the policy carry are frozen then."""

    def record(prev, st, alive):
        m = st.metrics
        return dict(d_obs=m["d_obs"], xy=st.data.qpos[:2], vel=st.data.qvel[:3],
                    alive=alive, reached=alive & (m["success"] > 0),
                    collision=alive & (m["collision"] > 0), fall=alive & (m["fall"] > 0),
                    diverged=alive & (m["nan_reset"] > 0))

    rec = frozen_rollout(env, env_params, policy_fn, policy_params, init_carry,
                         env.reset_to_layout(env_params, key, layout), limit, num_steps,
                         record)
    return metrics_lib.Trajectory(start_xy=layout.start[:2], **rec)


def joystick_rollout(env, env_params, policy_fn, policy_params, init_carry, layout, key,
                     num_steps: int) -> dict:
    """One flat-ground joystick trial (``scenarios.joystick_layout``): the env samples
    the commands. Records per step the command the policy acted on, the body-frame
    base velocity and yaw rate after the step, and the running / fall flags; the
    episode ends at a fall or a physics divergence (no obstacle, goal or time-out can
    end it) and stays ended."""
    from shc.envs import nav

    def record(prev, st, alive):
        return dict(cmd=prev.info.command,
                    lin_vel=nav.body_velocity(st.data.qpos, st.data.qvel)[:2],
                    yaw_rate=st.data.qvel[5], alive=alive,
                    fall=alive & (st.metrics["fall"] > 0),
                    diverged=alive & (st.metrics["nan_reset"] > 0))

    return frozen_rollout(env, env_params, policy_fn, policy_params, init_carry,
                          env.reset_to_layout(env_params, key, layout), num_steps,
                          num_steps, record)


def joystick_trial(env, env_params, policy_fn, policy_params, init_carry, layout, key,
                   num_steps: int, settle_steps: int) -> dict:
    """Metrics of one flat-ground joystick trial (:func:`joystick_rollout`): fall,
    diverged, episode_time, the :func:`shc.metrics.tracking_errors` (``settle_steps``
    after each command change left out), command_speed, and end_cmd_x / _y / _yaw: the
    command of the last running step, i.e. the one a fall came under."""
    r = joystick_rollout(env, env_params, policy_fn, policy_params, init_carry, layout,
                         key, num_steps)
    return joystick_metrics(r, float(env.cfg.ctrl_dt), settle_steps)


def joystick_metrics(r: dict, dt: float, settle_steps: int) -> dict:
    """:func:`joystick_trial`'s metrics of one recorded :func:`joystick_rollout` ``r``."""
    m = metrics_lib.tracking_errors(r["cmd"], r["lin_vel"], r["yaw_rate"], r["alive"],
                                    settle_steps)
    alive = r["alive"]  # a prefix of the steps: frozen once the episode ended
    n = jnp.sum(alive)
    speed = jnp.linalg.norm(r["cmd"][:, :2], axis=-1)
    end_cmd = r["cmd"][jnp.maximum(n - 1, 0)]  # the episode's last running step
    m.update(fall=jnp.any(r["fall"]), diverged=jnp.any(r["diverged"]),
             end_cmd_x=end_cmd[0], end_cmd_y=end_cmd[1], end_cmd_yaw=end_cmd[2],
             episode_time=metrics_lib.episode_time(alive, dt),
             command_speed=jnp.sum(jnp.where(alive, speed, 0.0)) / jnp.maximum(n, 1))
    return m


def make_joystick_sweep(env, policy_fn: Callable, num_steps: int, settle_steps: int,
                        mesh=None, with_commands: bool = False) -> Callable:
    """``sweep(env_params, policy_params, init_carry, layouts, keys) -> metrics {name:
    [N]}`` of :func:`joystick_trial`, jitted, the trials split over ``mesh``
    (``with_commands``: also ``cmd`` [N, T, 3], the command each step acted on, for
    ``bench.sim2sim_grid --joystick`` to replay). The env
    params are per trial (leading axis N; :func:`trial_params` repeats one set): the gait
    check and ``bench.command_grid`` (a pinned command per trial) run the same program.
    The sweep makes them strongly typed first (:func:`strongly_typed`), so that how a
    caller built them does not pick the program."""

    def one(env_params, policy_params, init_carry, layout, key):
        r = joystick_rollout(env, env_params, policy_fn, policy_params, init_carry, layout,
                             key, num_steps)
        m = joystick_metrics(r, float(env.cfg.ctrl_dt), settle_steps)
        return dict(m, cmd=r["cmd"]) if with_commands else m

    call = sharded_vmap(one, (0, None, None, 0, 0), mesh)

    def sweep(env_params, policy_params, init_carry, layouts, keys):
        return call(strongly_typed(env_params), policy_params, init_carry, layouts, keys)

    sweep.jitted, sweep.mesh = call.jitted, call.mesh
    return sweep


def strongly_typed(tree):
    """Each leaf of ``tree`` as a strongly typed array of its own dtype: a weakly typed
    leaf (``jnp.array(0.5)``) traces another program than the same value built with an
    explicit dtype."""
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.result_type(x)), tree)


def trial_params(env_params, n: int):
    """``env_params`` repeated along a new leading trial axis of length ``n``."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), env_params)


def joystick_steps(seconds: float, ctrl_dt: float) -> int:
    """Control steps of a joystick episode of ``seconds`` (at least one)."""
    return max(1, int(round(seconds / float(ctrl_dt))))


def joystick_batch(env_cfg, trials: int, seed: int, seconds: float):
    """What ``trials`` flat-ground joystick trials of ``seconds`` need: ``(env,
    num_steps, layouts, reset_keys)``, the env's time-out beyond the episode."""
    from shc.envs import nav

    num_steps = joystick_steps(seconds, env_cfg.ctrl_dt)
    env = nav.NavEnv(eval_env_config(env_cfg, num_steps))
    keys = scen.joystick_keys(seed, trials)
    layouts = jax.vmap(lambda k: scen.joystick_layout(k, env.slot_kinds))(keys)
    reset_keys = jax.vmap(lambda k: jax.random.fold_in(k, RESET_SALT))(keys)
    return env, num_steps, layouts, reset_keys


JOYSTICK_METRICS = ("fall", "diverged", "episode_time", "lin_vel_error", "yaw_rate_error",
                    "tracked_steps", "command_speed", "end_cmd_x", "end_cmd_y", "end_cmd_yaw")
JOYSTICK_SETTLE_S = 1.0  # seconds after a command change left out of the tracking errors


def run_joystick(policy: Policy, trials: int, seed: int, *, seconds: float | None = None,
                 log=print, mesh=None, with_commands: bool = False) -> dict:
    """The gait check of one MJX policy: ``trials`` flat-ground joystick episodes of
    ``scenarios.JOYSTICK_TIME_S`` at nominal env params (commands from the env's
    ``cmd_*`` ranges, resampled every ``cmd_resample`` steps). Returns per-trial
    metrics {name: np.ndarray [trials]} (``with_commands``: and ``cmd`` [trials, T, 3])."""
    dt = float(policy.env_cfg.ctrl_dt)
    seconds = scen.JOYSTICK_TIME_S if seconds is None else float(seconds)
    env, num_steps, layouts, reset_keys = joystick_batch(policy.env_cfg, trials, seed, seconds)
    t0 = time.time()
    sweep = make_joystick_sweep(env, policy.policy_fn, num_steps,
                                int(round(JOYSTICK_SETTLE_S / dt)), mesh=mesh,
                                with_commands=with_commands)
    m = jax.device_get(sweep(trial_params(eval_params(env), trials), policy.params,
                             policy.init_carry, layouts, reset_keys))
    log(f"[eval] {policy.name}: {trials} joystick trials x {num_steps} steps in "
        f"{time.time() - t0:.1f} s")
    return {k: np.asarray(v) for k, v in m.items()}


def summarize_joystick(m: dict) -> dict:
    out = {"trials": int(len(m["fall"])), "fall_rate": float(np.mean(m["fall"])),
           "diverged_rate": float(np.mean(m["diverged"]))}
    for k in ("episode_time", "lin_vel_error", "yaw_rate_error", "command_speed"):
        v = np.asarray(m[k], np.float64)
        fin = v[np.isfinite(v)]
        out[k] = {"mean": _num(fin.mean()) if len(fin) else None,
                  "std": _num(fin.std()) if len(fin) else None, "count": int(len(fin))}
    return out


def sharded_vmap(one: Callable, in_axes: Sequence, mesh=None) -> Callable:
    """``jax.jit(jax.vmap(one, in_axes))`` with the batch (trial) axis split over ``mesh``
    (default: all devices of this process). ``in_axes`` entries are 0 (batched) or None
    (shared, replicated). The returned function pads the batch to a multiple of the
    device count with copies of its first entry and returns results for the original
    entries only; ``.jitted`` is the underlying jitted function."""
    if any(a not in (0, None) for a in in_axes):
        raise ValueError(f"in_axes={in_axes}: only 0 (batched) or None (shared)")
    if mesh is None:
        mesh = parallel.make_mesh(0, jax.local_devices())
    d = parallel.mesh_size(mesh)
    rep, dat = parallel.replicated(mesh), parallel.data_sharding(mesh)
    shard = tuple(dat if a == 0 else rep for a in in_axes)
    fn = jax.jit(jax.vmap(one, in_axes=tuple(in_axes)), in_shardings=shard, out_shardings=dat)

    def call(*args):
        if len(args) != len(in_axes):
            raise TypeError(f"expected {len(in_axes)} arguments, got {len(args)}")
        batched = [a for a, ax in zip(args, in_axes) if ax == 0]
        padded, n = parallel.pad_leading(batched, d)
        it = iter(padded)
        full = [next(it) if ax == 0 else a for a, ax in zip(args, in_axes)]
        out = fn(*parallel.put(full, list(shard)))
        if jax.tree.leaves(out) and jax.tree.leaves(out)[0].shape[0] != n:
            out = jax.tree.map(lambda x: x[:n], out)
        return out

    call.jitted = fn
    call.mesh = mesh
    return call


def make_mjx_sweep(env, policy_fn: Callable, num_steps: int, mesh=None) -> Callable:
    """``sweep(env_params, policy_params, init_carry, layouts, keys, limits) ->
    (Trajectory [N, T], metrics {name: [N]})``, jitted; layouts/keys/limits carry the
    trial axis N, split over ``mesh`` (see :func:`sharded_vmap`)."""

    def one(env_params, policy_params, init_carry, layout, key, limit):
        traj = mjx_rollout(env, env_params, policy_fn, policy_params, init_carry, layout, key,
                           limit, num_steps)
        return traj, metrics_lib.trajectory_metrics(traj, env.cfg.ctrl_dt)

    return sharded_vmap(one, (None, None, None, 0, 0, 0), mesh)


def make_kinematic_sweep(planner: str, planner_cfg, num_steps: int, *, dt: float,
                         axis_z=(0.0, 1.3), goal_radius: float = 0.5, mesh=None) -> Callable:
    """``sweep(layouts, limits, speed) -> (Trajectory [N, T], metrics {name: [N]})``,
    jitted, for a scripted planner (:mod:`shc.scripted`); the trials are split over
    ``mesh`` (see :func:`sharded_vmap`)."""
    if planner not in scripted.PLANNERS:
        raise ValueError(f"unknown scripted planner {planner!r}; known: "
                         f"{', '.join(scripted.PLANNERS)}")
    axis_z = tuple(float(z) for z in axis_z)

    def one(layout, limit, speed):
        traj = scripted.kinematic_rollout(planner, planner_cfg, layout, limit, num_steps, dt=dt,
                                          speed=speed, axis_z=axis_z, goal_radius=goal_radius)
        return traj, metrics_lib.trajectory_metrics(traj, dt)

    return sharded_vmap(one, (0, 0, None), mesh)


# ------------------------------------------------------------------------- policies
@dataclasses.dataclass
class Policy:
    """A policy to evaluate: ``kind`` "mjx" (``policy_fn/params/init_carry`` in the MJX
    env built from ``env_cfg``) or "scripted" (``planner`` rolled out kinematically)."""

    name: str
    kind: str
    policy_fn: Callable | None = None
    params: Any = None
    init_carry: Any = None
    env_cfg: ml_collections.ConfigDict | None = None
    planner: str | None = None
    planner_cfg: ml_collections.ConfigDict | None = None
    source: str = ""


def scripted_policies(which: str = "scripted") -> list[Policy]:
    names = scripted.PLANNERS if which == "scripted" else (which,)
    return [Policy(name=f"scripted-{n}", kind="scripted", planner=n,
                   planner_cfg=scripted.default_config(), source="shc.scripted") for n in names]


def checkpoint_policy(spec: str) -> Policy:
    """``[NAME=]DIR`` -> a Policy via ``shc.agents.load_policy`` (imported lazily). A
    ``spec`` that is an existing path, or whose part before the first ``=`` holds a
    ``/``, is all ``DIR`` (a folder name may hold ``=``). An unreadable checkpoint or a
    policy of another env raises :class:`ArgumentError` saying why."""
    name, sep, path = spec.partition("=")
    if not sep or "/" in name or os.path.exists(spec):  # a path, maybe holding "="
        name, path = "", spec
    if not name:
        name = os.path.basename(os.path.normpath(path)) or path
    try:
        from shc.agents import CheckpointError, load_policy
    except ImportError as e:
        raise RuntimeError(f"--checkpoint needs shc.agents.load_policy, which is not "
                           f"importable ({e}); --policy scripted works without it") from e
    try:
        policy_fn, params, init_carry = load_policy(path)
        env_cfg = load_env_config(path)
    except (CheckpointError, ValueError) as e:  # unreadable, or not a G1 policy
        raise ArgumentError(f"--checkpoint: {e}") from e
    return Policy(name=name, kind="mjx", policy_fn=policy_fn, params=params,
                  init_carry=init_carry, env_cfg=env_cfg, source=path)


# ---------------------------------------------------------------------------- batch
@dataclasses.dataclass
class Batch:
    """All trials of the selected scenarios, concatenated along the trial axis."""

    scenarios: tuple
    slices: dict  # scenario -> slice into the trial axis
    layouts: scen.Layout  # [N]
    keys: jax.Array  # [N] reset keys
    limits: np.ndarray  # i32 [N] step limits
    num_steps: int  # scan length (max limit)
    limit_steps: dict  # scenario -> step limit


def make_batch(scenarios: Sequence[str], trials: int, ablation_runs: int, seed: int,
               slot_kinds, ctrl_dt: float, max_steps: int | None = None) -> Batch:
    layouts, keys, limits, slices, limit_steps = [], [], [], {}, {}
    n = 0
    for name in scenarios:
        m = ablation_runs if name == "ablation" else trials
        k = scen.trial_keys(name, seed, m)
        layouts.append(scen.make_layouts(name, k, slot_kinds))
        keys.append(jax.vmap(lambda kk: jax.random.fold_in(kk, RESET_SALT))(k))
        lim = int(max_steps) if max_steps is not None else scen.time_limit_steps(name, ctrl_dt)
        limit_steps[name] = lim
        limits.append(np.full(m, lim, np.int32))
        slices[name] = slice(n, n + m)
        n += m
    cat = lambda *xs: jnp.concatenate(xs, 0)  # noqa: E731
    return Batch(scenarios=tuple(scenarios), slices=slices,
                 layouts=jax.tree.map(cat, *layouts), keys=jnp.concatenate(keys, 0),
                 limits=np.concatenate(limits), num_steps=int(max(limit_steps.values())),
                 limit_steps=limit_steps)


def run_policy(policy: Policy, batch: Batch, *, goal_speed: float, env_cfg,
               log=print, mesh=None) -> tuple[metrics_lib.Trajectory, dict]:
    """Rolls out every trial of ``batch`` for one policy (one jitted call, the trials
    split over ``mesh``; default: all devices of this process)."""
    t0 = time.time()
    if policy.kind == "scripted":
        sweep = make_kinematic_sweep(policy.planner, policy.planner_cfg, batch.num_steps,
                                     dt=float(env_cfg.ctrl_dt), axis_z=tuple(env_cfg.axis_z),
                                     goal_radius=float(env_cfg.goal_radius), mesh=mesh)
        traj, m = sweep(batch.layouts, jnp.asarray(batch.limits), jnp.float32(goal_speed))
    elif policy.kind == "mjx":
        from shc.envs import nav

        env = nav.NavEnv(eval_env_config(policy.env_cfg, batch.num_steps))
        if slot_kinds_of(policy.env_cfg) != slot_kinds_of(env_cfg):
            raise ValueError(f"policy {policy.name}: its env has obstacle slots "
                             f"{tuple(policy.env_cfg.slots)}, the sweep's layouts were built "
                             f"for {tuple(env_cfg.slots)}")
        sweep = make_mjx_sweep(env, policy.policy_fn, batch.num_steps, mesh=mesh)
        traj, m = sweep(eval_params(env, goal_speed), policy.params, policy.init_carry,
                        batch.layouts, batch.keys, jnp.asarray(batch.limits))
    else:
        raise ValueError(f"unknown policy kind {policy.kind!r}")
    traj, m = jax.device_get((traj, m))
    log(f"[eval] {policy.name}: {len(batch.limits)} trials x {batch.num_steps} steps "
        f"on {parallel.mesh_size(sweep.mesh)} device(s) in {time.time() - t0:.1f} s")
    return traj, m


# -------------------------------------------------------------------------- results
def _num(x):
    x = x.item() if hasattr(x, "item") else x
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    x = float(x)
    return None if not math.isfinite(x) else x


def summarize(m: dict) -> dict:
    """Rates of the outcome flags and mean / std / median of the other metrics."""
    out = {"trials": int(len(next(iter(m.values()))))}
    for k in metrics_lib.METRIC_NAMES:
        v = np.asarray(m[k], np.float64)
        if k in metrics_lib.OUTCOMES:
            out[f"{k}_rate"] = float(v.mean()) if len(v) else None
            continue
        fin = v[np.isfinite(v)]
        out[k] = {"mean": _num(fin.mean()) if len(fin) else None,
                  "std": _num(fin.std()) if len(fin) else None,
                  "median": _num(np.median(fin)) if len(fin) else None, "count": int(len(fin))}
    return out


def _layout_record(layout) -> dict:
    o = layout.obstacles
    act = np.asarray(o.active)
    return {"start": np.asarray(layout.start).tolist(), "goal": np.asarray(layout.goal).tolist(),
            "obstacles": [{"kind": obs_lib.KIND_NAMES[int(o.kind[i])],
                           "pos": np.asarray(o.pos[i]).tolist(),
                           "yaw": float(o.yaw[i]), "size": np.asarray(o.size[i]).tolist(),
                           "vel": np.asarray(o.vel[i]).tolist(), "human": bool(o.human[i])}
                          for i in np.flatnonzero(act)]}


def _index(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def evaluate(policies: Sequence[Policy], scenarios: Sequence[str], *, trials: int = 30,
             ablation_runs: int = 10, seed: int = 0, max_steps: int | None = None,
             goal_speed: float = DEFAULT_GOAL_SPEED, env_cfg=None, out_dir: str | None = None,
             plot_trials: int = 4, log=print, num_devices: int = 0,
             joystick_trials: int = 0, joystick_seconds: float | None = None) -> dict:
    """Runs every policy on the same layouts; returns (and writes) the results dict.
    The trials are split over ``num_devices`` devices of this process (0 = all).
    ``joystick_trials`` > 0 adds the gait check of every MJX policy
    (:func:`run_joystick`, episodes of ``joystick_seconds``, default
    ``scenarios.JOYSTICK_TIME_S``; results under ``results[policy]["joystick"]``)."""
    for s in scenarios:
        if s not in scen.SCENARIOS:
            raise ArgumentError(f"unknown scenario {s!r}; known scenarios: "
                             f"{', '.join(scen.SCENARIOS)}")
    if len(set(scenarios)) != len(scenarios):
        raise ArgumentError(f"scenarios must be unique: {list(scenarios)}")
    if any(s != "ablation" for s in scenarios) and trials < 1:
        raise ArgumentError(f"trials per scenario must be >= 1, got {trials}")
    if "ablation" in scenarios and ablation_runs < 1:
        raise ArgumentError(f"ablation runs must be >= 1, got {ablation_runs}")
    if max_steps is not None and max_steps < 1:
        raise ArgumentError(f"max steps must be >= 1 (or None: each scenario's time limit), "
                            f"got {max_steps}")
    if not policies:
        raise ArgumentError("no policy to evaluate: give --checkpoint and/or --policy scripted")
    if joystick_trials < 0:
        raise ArgumentError(f"joystick trials must be >= 0, got {joystick_trials}")
    if not (math.isfinite(goal_speed) and goal_speed > 0):
        raise ArgumentError(f"goal speed must be a positive number of m/s, got {goal_speed}")
    goal_speed = float(goal_speed)
    if plot_trials < 0:
        raise ArgumentError(f"plot trials must be >= 0 (0: no plots), got {plot_trials}")
    if joystick_seconds is not None and joystick_trials <= 0:
        raise ArgumentError("a joystick episode length needs joystick trials (--joystick N)")
    joystick_seconds = scen.JOYSTICK_TIME_S if joystick_seconds is None else joystick_seconds
    if not joystick_seconds > 0:
        raise ArgumentError(f"joystick episodes must last > 0 s, got {joystick_seconds}")
    if not scenarios and joystick_trials <= 0:
        raise ArgumentError("nothing to evaluate: no scenario and no joystick trials")
    if joystick_trials > 0 and not any(p.kind == "mjx" for p in policies):
        raise ArgumentError("joystick trials need a checkpoint policy (scripted planners do not "
                         "walk)")
    names = [p.name for p in policies]
    if len(set(names)) != len(names):
        raise ArgumentError(f"policy names must be unique: {names}")
    if env_cfg is None:
        mjx = [p for p in policies if p.kind == "mjx"]
        env_cfg = mjx[0].env_cfg if mjx else default_env_config()
    for p in policies:  # the step limits and times are in the sweep's control steps
        if p.kind == "mjx" and float(p.env_cfg.ctrl_dt) != float(env_cfg.ctrl_dt):
            raise ArgumentError(f"policy {p.name}: its env steps every {p.env_cfg.ctrl_dt} s, "
                                f"the sweep every {env_cfg.ctrl_dt} s (evaluate policies of "
                                "one control rate together)")
    try:
        mesh = parallel.make_mesh(num_devices, jax.local_devices())
    except ValueError as e:  # e.g. more devices than this process has
        raise ArgumentError(f"--num-devices: {e}") from None
    slot_kinds = slot_kinds_of(env_cfg)
    batch = make_batch(scenarios, trials, ablation_runs, seed, slot_kinds,
                       float(env_cfg.ctrl_dt), max_steps) if scenarios else None
    layouts_np = jax.device_get(batch.layouts) if batch else None

    results, trajs = {}, {}
    for p in policies:
        results[p.name] = {}
        if p.kind == "mjx" and joystick_trials > 0:
            m = run_joystick(p, joystick_trials, seed, seconds=joystick_seconds, log=log,
                             mesh=mesh)
            results[p.name]["joystick"] = {
                "summary": summarize_joystick(m),
                "trials": [{k: (int(m[k][i]) if k == "tracked_steps" else _num(m[k][i]))
                            for k in JOYSTICK_METRICS} for i in range(joystick_trials)]}
        if batch is None:
            continue
        traj, m = run_policy(p, batch, goal_speed=goal_speed, env_cfg=env_cfg, log=log,
                             mesh=mesh)
        trajs[p.name] = traj
        per = {}
        for s in scenarios:
            sl = batch.slices[s]
            ms = {k: np.asarray(v)[sl] for k, v in m.items()}
            per[s] = {"summary": summarize(ms),
                      "trials": [{k: _num(ms[k][i]) for k in metrics_lib.METRIC_NAMES}
                                 for i in range(sl.stop - sl.start)]}
        results[p.name].update(per)

    out = {
        "settings": {"seed": seed, "trials": trials, "ablation_runs": ablation_runs,
                     "goal_speed": goal_speed, "ctrl_dt": float(env_cfg.ctrl_dt),
                     "max_steps": batch.limit_steps if batch else {},
                     "scenarios": list(scenarios),
                     "joystick_trials": int(joystick_trials),
                     # the length that ran: whole control steps (joystick_batch)
                     "joystick_time_s": joystick_steps(joystick_seconds, env_cfg.ctrl_dt)
                     * float(env_cfg.ctrl_dt),
                     "joystick_settle_s": JOYSTICK_SETTLE_S,
                     "unsafe_distance": metrics_lib.UNSAFE_DISTANCE,
                     "comfort_distance": metrics_lib.COMFORT_DISTANCE},
        "policies": {p.name: {"kind": p.kind, "source": p.source,
                              **({"planner": p.planner} if p.planner else {})}
                     for p in policies},
        "scenarios": {s: {"title": scen.SCENARIO_TITLES[s],
                          "time_limit_s": batch.limit_steps[s] * float(env_cfg.ctrl_dt),
                          "layouts": [_layout_record(_index(layouts_np, i))
                                      for i in range(batch.slices[s].start,
                                                     batch.slices[s].stop)]}
                      for s in scenarios} if batch else {},
        "results": results,
    }
    table = markdown_tables(out)
    out["markdown"] = table
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
        from shc.agents.checkpoint import atomic_write

        text = json.dumps(out, indent=1)  # fails before a file is touched
        atomic_write(os.path.join(out_dir, "results.json"), text)
        atomic_write(os.path.join(out_dir, "results.md"), table)
        for old in glob.glob(os.path.join(out_dir, "trajectories_*.png")):
            os.remove(old)  # an earlier run's plots of other scenarios
        out["plots"] = plot_trajectories(out_dir, batch, layouts_np, trajs,
                                         [p.name for p in policies],
                                         goal_radius=float(env_cfg.goal_radius),
                                         num_trials=plot_trials,
                                         dt=float(env_cfg.ctrl_dt)) if batch else []
    return out


def _pct(x):
    return "n/a" if x is None else f"{100.0 * x:.0f}%"


def _sec(d):
    if d is None or d.get("mean") is None:
        return "n/a"
    return f"{d['mean']:.2f} ± {d['std']:.2f} s"


def _val(d, fmt="{:.2f}"):
    return "n/a" if d is None or d.get("mean") is None else fmt.format(d["mean"])


# What the paper reports (its Table III: success over 30 trials per scenario; Table II:
# seconds in unsafe / uncomfortable space on the 6 m course, 10 runs), printed beside ours.
PAPER_METHODS = ("PPO-RewardShaping", "P3O", "P3O-CBF")
PAPER_SUCCESS = {"suspended": (0.20, 0.90, 0.83), "narrow": (0.0, 0.33, 0.60),
                 "cluttered": (0.93, 1.0, 1.0), "dynamic": (0.56, 0.70, 0.86)}
PAPER_ABLATION_S = {"PPO-RewardShaping": (1.7, 3.4), "P3O": (1.2, 3.1), "P3O-CBF": (0.8, 2.2)}


def markdown_tables(out: dict) -> str:
    """The paper's tables (success rates; ablation unsafe / uncomfortable times), with
    the paper's own numbers beside ours (columns / rows marked "paper"), plus a
    details table."""
    res, pols = out["results"], list(out["results"])
    scs = out["settings"]["scenarios"]
    lines = []
    main = [s for s in scs if s != "ablation"]
    if main:
        n = out["settings"]["trials"]
        paper = [f"paper: {m}" for m in PAPER_METHODS]
        lines += [f"### Success rates (%) across evaluation scenarios ({n} trials each; "
                  "the paper: 30)", "",
                  "| Scenario | " + " | ".join(pols + paper) + " |",
                  "|---|" + "---|" * (len(pols) + len(paper))]
        for s in main:
            lines.append(f"| {scen.SCENARIO_TITLES[s]} | " + " | ".join(
                [_pct(res[p][s]["summary"]["success_rate"]) for p in pols]
                + [_pct(x) for x in PAPER_SUCCESS[s]]) + " |")
        lines.append("")
    if "ablation" in scs:
        n = out["settings"]["ablation_runs"]
        lines += [f"### Safety and comfort violation times on the ablation course "
                  f"({n} runs, mean ± std per run; the paper: 10 runs, means)", "",
                  "| Policy | Time in Unsafe Space (D_obs < 0.6 m) | Time in Uncomfortable "
                  "Space (0.6 <= D_obs < 1.2 m) | Success |", "|---|---|---|---|"]
        for p in pols:
            sm = res[p]["ablation"]["summary"]
            lines.append(f"| {p} | {_sec(sm['time_unsafe'])} | {_sec(sm['time_uncomfortable'])}"
                         f" | {_pct(sm['success_rate'])} |")
        for m, (unsafe, uncomf) in PAPER_ABLATION_S.items():
            lines.append(f"| paper: {m} | {unsafe:.1f} s | {uncomf:.1f} s | n/a |")
        lines += ["", "Times count until a run ends: a collision or fall ends it early, so "
                  "compare them with its success (the paper does not say how it counts "
                  "failed runs); ± is the population std over the runs.", ""]
    joy = [p for p in pols if "joystick" in res[p]]
    if joy:
        st = out["settings"]
        lines += [f"### Gait: flat-ground joystick episodes ({st['joystick_trials']} x "
                  f"{st['joystick_time_s']:g} s, commands resampled by the env; tracking "
                  f"errors leave out {st['joystick_settle_s']:.1f} s after each command "
                  "change)", "",
                  "| Policy | Falls | Time walked s | Lin. vel. error m/s | "
                  "Yaw-rate error rad/s | Mean commanded speed m/s |", "|---|---|---|---|---|---|"]
        for p in joy:
            sm = res[p]["joystick"]["summary"]
            lines.append(f"| {p} | {_pct(sm['fall_rate'])} | {_val(sm['episode_time'], '{:.1f}')}"
                         f" | {_val(sm['lin_vel_error'])} | {_val(sm['yaw_rate_error'])} | "
                         f"{_val(sm['command_speed'])} |")
        lines.append("")
        for p in joy:  # which commands the falls came under
            falls = [t for t in res[p]["joystick"]["trials"] if t["fall"]]
            if falls:
                cmds = ", ".join(f"({t['end_cmd_x']:+.2f}, {t['end_cmd_y']:+.2f}, "
                                 f"{t['end_cmd_yaw']:+.2f})" for t in falls)
                lines += [f"{p}: commands (vx m/s, vy m/s, yaw rate rad/s) at the falls: "
                          f"{cmds}", ""]
    if not scs:
        return "\n".join(lines) + "\n"
    lines += ["### Details (means over trials; time to goal over successful trials)", "",
              "| Scenario | Policy | Success | Collision | Fall | Timeout | Unsafe s | "
              "Uncomf. s | Min D_obs m | Time to goal s | Path m | Speed m/s | "
              "Approach mean/max m/s | Accel RMS | Jerk RMS |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in scs:
        for p in pols:
            sm = res[p][s]["summary"]
            am, ax = sm["approach_speed_mean"], sm["approach_speed_max"]
            lines.append(
                f"| {s} | {p} | {_pct(sm['success_rate'])} | {_pct(sm['collision_rate'])} | "
                f"{_pct(sm['fall_rate'])} | {_pct(sm['timeout_rate'])} | "
                f"{_val(sm['time_unsafe'])} | {_val(sm['time_uncomfortable'])} | "
                f"{_val(sm['min_d_obs'])} | {_val(sm['time_to_goal'], '{:.1f}')} | "
                f"{_val(sm['path_length'])} | {_val(sm['mean_speed'])} | "
                f"{_val(am)}/{_val(ax)} | {_val(sm['accel_rms'], '{:.1f}')} | "
                f"{_val(sm['jerk_rms'], '{:.0f}')} |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------- plots
def draw_obstacles(ax, layout, time_limit: float | None = None) -> None:
    """Footprints of a layout's active obstacles (one trial, numpy) on ``ax``: boxes as
    rotated rectangles, round shapes as circles; suspended ones (bottom above 5 cm)
    hatched with a dashed edge; people with their heading and (dotted) track."""
    from matplotlib import patches

    o = layout.obstacles
    for i in np.flatnonzero(np.asarray(o.active)):
        kind, pos, size = int(o.kind[i]), np.asarray(o.pos[i]), np.asarray(o.size[i])
        human = bool(o.human[i])
        if kind == obs_lib.BOX:
            bottom = pos[2] - size[2]
        elif kind in (obs_lib.CAPSULE, obs_lib.CYLINDER):
            bottom = pos[2] - size[1] - (size[0] if kind == obs_lib.CAPSULE else 0.0)
        else:
            bottom = pos[2] - size[0]
        hanging = bottom > 0.05
        style = dict(facecolor="tab:red" if human else "0.55", alpha=0.5 if hanging else 0.8,
                     edgecolor="k", linewidth=0.8, hatch="//" if hanging else None,
                     linestyle="--" if hanging else "-")
        if kind == obs_lib.BOX:
            c, s = math.cos(float(o.yaw[i])), math.sin(float(o.yaw[i]))
            corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * size[:2]
            pts = corners @ np.array([[c, s], [-s, c]]) + pos[:2]
            ax.add_patch(patches.Polygon(pts, closed=True, **style))
        else:
            ax.add_patch(patches.Circle(pos[:2], size[0], **style))
        v = np.asarray(o.vel[i])[:2]
        if np.linalg.norm(v) > 1e-3:
            ax.arrow(pos[0], pos[1], v[0], v[1], width=0.02, color="tab:red",
                     length_includes_head=True)
            if time_limit:
                end = pos[:2] + v * time_limit
                ax.plot([pos[0], end[0]], [pos[1], end[1]], ":", color="tab:red", lw=0.8)


def plot_trajectories(out_dir: str, batch: Batch, layouts, trajs: dict, policy_names,
                      goal_radius: float = 0.5, num_trials: int = 4,
                      dt: float = 0.02) -> list[str]:
    """One PNG per scenario: the first ``num_trials`` layouts, every policy's path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    files = []
    for s in batch.scenarios:
        sl = batch.slices[s]
        idx = list(range(sl.start, min(sl.stop, sl.start + num_trials)))
        if not idx:
            continue
        fig, axes = plt.subplots(len(idx), 1, figsize=(9, 3.6 * len(idx)), squeeze=False)
        for row, i in enumerate(idx):
            ax = axes[row, 0]
            lay = _index(layouts, i)
            draw_obstacles(ax, lay, time_limit=batch.limit_steps[s] * dt)
            st, g = np.asarray(lay.start), np.asarray(lay.goal)
            ax.plot(st[0], st[1], "ko", ms=6)
            ax.arrow(st[0], st[1], 0.4 * math.cos(st[2]), 0.4 * math.sin(st[2]), width=0.015,
                     color="k")
            ax.add_patch(plt.Circle(g, goal_radius, fill=False, color="g", lw=1.2))
            ax.plot(g[0], g[1], "g*", ms=12)
            for j, name in enumerate(policy_names):
                tr = _index(trajs[name], i)
                alive = np.asarray(tr.alive, bool)
                xy = np.concatenate([st[None, :2], np.asarray(tr.xy)[alive]], 0)
                col = colors[j % len(colors)]
                ax.plot(xy[:, 0], xy[:, 1], "-", color=col, lw=1.8,
                        label=name if row == 0 else None)
                if np.any(np.asarray(tr.collision) & alive):
                    ax.plot(xy[-1, 0], xy[-1, 1], "x", color=col, ms=10, mew=2.5)
            ax.set_aspect("equal")
            ax.set_title(f"{scen.SCENARIO_TITLES[s]} - trial {i - sl.start}", fontsize=9)
            ax.grid(alpha=0.3)
            xs = [st[0], g[0]]
            ax.set_xlim(min(xs) - 1.5, max(xs) + 1.5)
            ax.set_ylim(min(st[1], g[1]) - 2.5, max(st[1], g[1]) + 2.5)
        axes[0, 0].legend(loc="upper left", fontsize=8)
        fig.tight_layout()
        path = os.path.join(out_dir, f"trajectories_{s}.png")
        fig.savefig(path, dpi=90)
        plt.close(fig)
        files.append(path)
    return files


# ------------------------------------------------------------------------------ CLI
def parse_scenarios(spec: str) -> list[str]:
    if spec.strip() == "all":
        return list(scen.SCENARIOS)
    if spec.strip() == "none":
        return []
    names = [s.strip() for s in spec.split(",") if s.strip()]
    if not names:
        raise ArgumentError(f"--scenarios {spec!r} names no scenario (use 'none' for the "
                            "joystick check alone)")
    for s in names:
        scen._check_name(s)  # noqa: SLF001
    return names


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m shc.evaluate",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", action="append", default=[], metavar="[NAME=]DIR",
                    help="policy checkpoint / export / workdir (repeat to compare)")
    ap.add_argument("--policy", action="append", default=[],
                    choices=("scripted",) + scripted.PLANNERS,
                    help="scripted reference(s): 'scripted' = potential_field and blind")
    ap.add_argument("--scenarios", default="all", help="all | none | comma-separated names "
                    f"({', '.join(scen.SCENARIOS)})")
    ap.add_argument("--joystick", type=int, default=0, metavar="N",
                    help="also run N flat-ground joystick episodes per checkpoint policy "
                         f"({scen.JOYSTICK_TIME_S:.0f} s each: falls, velocity tracking)")
    ap.add_argument("--joystick-seconds", type=float, default=None, metavar="S",
                    help=f"length of a joystick episode (default {scen.JOYSTICK_TIME_S:g} s)")
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--ablation-runs", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="eval")
    ap.add_argument("--max-steps", type=int, default=None,
                    help="step limit of every scenario (default: each scenario's time limit)")
    ap.add_argument("--goal-speed", type=float, default=DEFAULT_GOAL_SPEED)
    ap.add_argument("--plot-trials", type=int, default=4)
    ap.add_argument("--num-devices", type=int, default=0,
                    help="devices to split the trials over (default 0: all of this process)")
    return ap


def main(argv: Sequence[str] | None = None) -> dict:
    args = build_parser().parse_args(argv)
    try:  # unknown scenarios; unreadable or non-G1 checkpoints (ArgumentError)
        scenarios = parse_scenarios(args.scenarios)
        policies = [checkpoint_policy(c) for c in args.checkpoint]
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    scripted_names = set()  # --policy scripted --policy blind: blind once; a checkpoint
    for w in args.policy:    # named like a scripted policy still clashes (evaluate says so)
        new = [p for p in scripted_policies(w) if p.name not in scripted_names]
        scripted_names |= {p.name for p in new}
        policies += new
    if not policies:
        raise SystemExit("error: nothing to evaluate: give --checkpoint DIR and/or "
                         "--policy scripted")
    try:
        out = evaluate(policies, scenarios, trials=args.trials,
                       ablation_runs=args.ablation_runs, seed=args.seed,
                       max_steps=args.max_steps, goal_speed=args.goal_speed, out_dir=args.out,
                       plot_trials=args.plot_trials, num_devices=args.num_devices,
                       joystick_trials=args.joystick,
                       joystick_seconds=args.joystick_seconds)
    except ArgumentError as e:
        raise SystemExit(f"error: {e}") from None
    print(out["markdown"])
    print(f"wrote {os.path.join(args.out, 'results.json')}, "
          f"{os.path.join(args.out, 'results.md')} and {len(out.get('plots', []))} plot(s)")
    return out


if __name__ == "__main__":
    main()
