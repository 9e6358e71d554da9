"""On-policy learner: one jitted training step = rollout -> GAE -> epochs of minibatch SGD.

Public API::

    learner = make_learner(env, cfg)           # cfg: the full ConfigDict (agent, train)
    learner = make_learner(env, cfg, mesh=shc.parallel.make_mesh(4))   # explicit devices
    state = learner.init(key)                  # TrainState, laid out on learner.mesh
    state, metrics = learner.train_step(state)
    init_fn, train_step = make_train_step(env, cfg)   # the same two functions
    learner.state_shardings(state)             # pytree of NamedSharding (see "Devices")
    learner.shard_state(host_state)            # place a (restored, host) state on the mesh

``train_step`` wraps ``jax.jit(_train_step, donate_argnums=0)`` (the input state is
donated: do not use it after the call); ``train_step.trace_count()`` tells how many
times it was traced (1 after any number of calls with same-typed states, wherever
they were placed: a state not laid out on the mesh is placed first).

Rollout and resets
------------------
The env does not auto-reset. Once per training step the learner builds a *reset
pool*: one fresh ``env.reset`` state per env (vmapped, new keys). During the
``unroll_length`` steps of the rollout, an env whose step reports ``done`` swaps
its state for its pool state (:func:`reset_done_envs`), its GRU carry is zeroed
before its next policy step and its ``first`` flag is set. An env that ends two
episodes within one unroll restarts from the same pool state both times (same
start, same noise); the pool is redrawn every training step, so this only
correlates starts within one unroll.

Time-outs
---------
``agent.timeout_bootstrap = "final_value"`` (default): every rollout step also
evaluates the critics on the step's *final* observation (``next_state.obs``,
before any reset swap) with the post-step GRU carry, and GAE bootstraps
time-outs from that value: ``delta = r + γ V(s_final) - V(s)`` at a time-out,
``delta = r - V(s)`` at a termination (see :func:`shc.agents.losses.gae`).
``"drop"`` is the cheaper Brax-style handling (no extra critic pass): the
time-out transition gets zero advantage and zero loss weight, the steps before
it bootstrap from the last observation they saw, and the unroll end is
bootstrapped by one extra critic pass on the state after the unroll.

Minibatches
-----------
Minibatches split the *envs* (``num_envs / num_minibatches`` envs each), so every
minibatch holds whole ``unroll_length`` sequences. The update re-runs the
network over each sequence from the GRU carry stored at the unroll start
(truncated BPTT over the unroll, no gradient into that carry), zeroing the carry
at the same episode starts as the rollout did.

The envs are grouped in *rows* of ``num_minibatches`` consecutive envs (env
``r * M + c`` is column ``c`` of row ``r``). Every epoch draws an independent
random permutation of the ``M`` columns of every row, and minibatch ``j`` takes
from every row the env in position ``j`` of that row's permutation: each env is in
exactly one minibatch per epoch and every minibatch holds one env of every row.
This assignment does not depend on the number of devices, and since a device's
block of envs is a whole number of rows, a minibatch's envs on a device are
gathered from that device's own envs (no data moves between devices).

Devices
-------
The step runs over a ``jax.sharding.Mesh`` with one axis ``"data"``
(:mod:`shc.parallel`; ``train.num_devices``, 0 = all devices of all processes, or
``make_learner(..., mesh=)``). The rollout state (env states, GRU carries, episode
accumulators), per-env curriculum entries (leaves whose leading axis is
``num_envs``), the reset pool and the rollout / minibatch buffers are split along
the env axis; parameters, optimizer and normalizer state, rng, counters and
Lagrange multipliers are replicated. The step is written for the global batch:
losses are means over the global minibatch, so the gradient XLA computes is the
average over devices (an all-reduce across ``"data"``), and the advantage, cost
and normalizer statistics are global too. One step on N devices equals the step on
one device with the same ``num_envs`` up to float summation order.
``num_envs`` must be divisible by ``num_devices * num_minibatches``.

Advantages and the constraint estimate
--------------------------------------
Reward and cost advantages are normalized with the mean / std of the *whole*
rollout batch (``μ``, ``σ`` of P3O; ``agent.cost_adv_std_min`` optionally floors
the cost ``σ``). ``(1-γ_c) J_Cj`` is estimated by the batch mean per-step cost, so
the P3O violation term and the Lagrange-multiplier update both use
``mean_step_cost_j - (1-γ_c) d_j`` (see :func:`shc.agents.losses.constraint_violation`).
The Lagrange multipliers (``ppo_lag``) are updated once per training step, before
the SGD epochs, by projected gradient ascent with rate ``agent.lagrange_lr``.

Observation normalization uses the statistics from before the step for both the
rollout and the update (so the probability ratio starts at exactly 1); the
statistics are merged with the rollout's observations at the end of the step.

``env.default_params()`` is passed to the jitted step as an argument (not baked in
as constants) and is not part of the TrainState or of checkpoints.

Curriculum hooks (all optional, looked up on the env with ``hasattr``):
``env.init_curriculum(num_envs) -> pytree``; ``env.apply_curriculum(params, cur) ->
params`` (applied to the env params used for this step's resets and steps);
``env.curriculum_axes(params) -> in_axes`` (vmap axes of those params, e.g. a
per-env difficulty; default ``None``: shared); ``env.update_curriculum(cur, done,
env_metrics) -> pytree`` with this unroll's ``done`` [T, B] and per-step env
metrics {name: [T, B]} (inside jit). Without them ``state.curriculum = {}``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from jax.sharding import PartitionSpec as P

from shc import parallel
from shc.agents import losses
from shc.agents import networks as nets_lib
from shc.agents import normalizer as norm_lib
from shc.envs import mirror as mirror_lib

ALGOS = ("p3o", "ppo", "ppo_lag")
TIMEOUT_MODES = ("final_value", "drop")
LR_SCHEDULES = ("constant", "adaptive")
LIDAR_KEYS = ("lidar", "lidar_mask")


@flax.struct.dataclass
class RolloutState:
    """Per-env state carried across training steps (shapes with B = num_envs)."""
    env_state: Any          # env state pytree, leaves [B, ...]
    carry: Any              # GRU carry {"gru": f32 [B, G]} or {}
    first: jax.Array        # f32 [B], 1 where the current obs starts an episode
    ep_return: jax.Array    # f32 [B] running undiscounted episode return
    ep_cost: jax.Array      # f32 [B, m] running undiscounted episode cost
    ep_length: jax.Array    # f32 [B]
    # The GRU carry of the mirrored observations (agent.mirror_coef > 0 with LiDAR): the
    # carry the actor would have after the mirror image of every step so far; None off
    carry_mirror: Any = None


@flax.struct.dataclass
class TrainState:
    params: Any
    opt_state: Any
    normalizer: Any
    rollout: Any            # RolloutState (None only transiently, in checkpoint I/O)
    rng: jax.Array          # uint32 [2]
    train_steps: jax.Array  # i32 []
    env_steps: jax.Array    # u32 [] (wraps after 2^32 env steps; the host loop uses
                            # train_steps * num_envs * unroll_length)
    lagrange: jax.Array     # f32 [m] (PPO-Lagrangian multipliers; unused otherwise)
    curriculum: Any         # env-owned pytree ({} without curriculum hooks)


def reset_done_envs(done: jax.Array, env_state, pool_state):
    """Swap in the pool state for every env whose episode ended.

    Args:
      done: f32/bool [B], nonzero where the env's episode ended at the last step.
      env_state: env state pytree with leaves [B, ...] (after the step).
      pool_state: fresh reset states, same structure and shapes.
    Returns: the env state with ``pool_state[b]`` wherever ``done[b]``.
    """
    d = jnp.asarray(done) > 0

    def sel(fresh, old):
        mask = d.reshape(d.shape + (1,) * (old.ndim - d.ndim))
        return jnp.where(mask, fresh, old)

    return jax.tree.map(sel, pool_state, env_state)


def per_cost(values: Any, default: float, cost_names) -> np.ndarray:
    """Resolve a per-cost setting (mapping name -> value, a sequence, or a scalar) to f32 [m]."""
    m = len(cost_names)
    if values is None:
        return np.full(m, default, np.float32)
    if hasattr(values, "keys"):
        # Names that are not costs of this env (disabled in its config) are ignored.
        return np.array([float(values.get(n, default)) for n in cost_names], np.float32)
    if np.isscalar(values):
        return np.full(m, float(values), np.float32)
    arr = np.asarray(values, np.float32).reshape(-1)
    if arr.size == 1:
        return np.full(m, float(arr[0]), np.float32)
    if arr.size != m:
        raise ValueError(f"per-cost setting {values!r} has {arr.size} entries but the env has "
                         f"{m} costs {tuple(cost_names)}")
    return arr


def _strong(tree):
    """Drop weak types so restored and freshly built states hit the same jit cache entry."""
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.asarray(x).dtype), tree)


def _cfg_get(cfg, key, default):
    return cfg.get(key, default) if hasattr(cfg, "get") else default


@dataclasses.dataclass
class Learner:
    env: Any
    cfg: Any
    networks: nets_lib.Networks
    optimizer: optax.GradientTransformation
    env_params: Any
    cost_names: tuple
    kappa: np.ndarray
    cost_limit: np.ndarray
    init: Callable            # key -> TrainState
    train_step: Callable      # TrainState -> (TrainState, metrics)
    init_rollout: Callable    # (key, curriculum) -> RolloutState
    mesh: Any = None          # jax.sharding.Mesh, axis "data"
    state_shardings: Callable = None   # TrainState (or its shape) -> pytree of shardings

    @property
    def num_devices(self) -> int:
        return parallel.mesh_size(self.mesh)

    def shard_state(self, state):
        """``state`` (numpy or jax arrays, any placement; ``rollout`` may be None) placed
        on this learner's mesh, as ``init`` / ``train_step`` produce it."""
        return parallel.put(state, self.state_shardings(state))

    @property
    def spec(self) -> dict:
        """Static description checked on checkpoint restore."""
        return {
            "observation_spec": {k: [list(s), str(jnp.dtype(d))]
                                 for k, (s, d) in self.networks.observation_spec.items()},
            "action_size": int(self.networks.action_size),
            "cost_names": list(self.cost_names),
        }


def _param_labels(params):
    """``"actor"`` for the subtrees the actor reads (its optimizer state), else ``"critic"``."""
    return {k: jax.tree.map(lambda _, k=k: "actor" if k in nets_lib.ACTOR_PARAMS else "critic",
                            v) for k, v in params.items()}


ACTOR_OPT_STATE = "inner_states['actor']"  # keystr of the actor's Adam state in opt_state


def make_optimizer(agent_cfg) -> optax.GradientTransformation:
    """Adam with global-norm clipping (over all parameters); the learning rate is an
    injected hyperparameter (``opt_state.hyperparams["learning_rate"]``) so the
    adaptive-KL schedule can set it.

    The actor's and the critics' parameters have Adam states of their own (same
    learning rate; per-parameter Adam is unchanged by the split, but the step counts
    are separate), so that a critic warm-up (``agent.critic_warmup_steps``) can leave
    the actor's state untouched: its first step afterwards is a first Adam step.
    """
    max_norm = float(_cfg_get(agent_cfg, "max_grad_norm", 1.0))

    def make(learning_rate):
        parts = []
        if max_norm > 0:
            parts.append(optax.clip_by_global_norm(max_norm))
        adam = optax.adam(learning_rate, eps=1e-5)
        parts.append(optax.multi_transform({"actor": adam, "critic": adam}, _param_labels))
        return optax.chain(*parts)

    return optax.inject_hyperparams(make)(learning_rate=float(agent_cfg.learning_rate))


def _hold_actor_state(new_state, old_state, on):
    """``new_state`` with the actor's Adam state (count, moments) of ``old_state`` while
    ``on`` is 0 (critic warm-up: Adam would count steps the actor did not take)."""
    def pick(path, n, o):
        if ACTOR_OPT_STATE in jax.tree_util.keystr(path):
            return jnp.where(on > 0, n, o)
        return n
    return jax.tree_util.tree_map_with_path(pick, new_state, old_state)


def make_learner(env, cfg, mesh=None) -> Learner:
    """Build the learner for ``env`` (protocol of :mod:`shc.envs.toy`) and a config with
    ``agent`` and ``train`` sections (see ``configs/g1.py``), over ``mesh`` (default:
    :func:`shc.parallel.make_mesh` of ``train.num_devices``, 0 = all devices)."""
    a, t = cfg.agent, cfg.train
    algo = str(a.algo)
    if algo not in ALGOS:
        raise ValueError(f"agent.algo={algo!r}; expected one of {ALGOS}")
    timeout_mode = str(_cfg_get(a, "timeout_bootstrap", "final_value"))
    if timeout_mode not in TIMEOUT_MODES:
        raise ValueError(f"agent.timeout_bootstrap={timeout_mode!r}; expected one of "
                         f"{TIMEOUT_MODES}")
    B, T = int(t.num_envs), int(t.unroll_length)
    M, E = int(a.num_minibatches), int(a.num_epochs)
    if mesh is None:
        mesh = parallel.make_mesh(int(_cfg_get(t, "num_devices", 0)))
    D = parallel.mesh_size(mesh)
    parallel.check_batch(B, D, M)
    rep_sh = parallel.replicated(mesh)
    env_sh = parallel.data_sharding(mesh)           # [B, ...]
    time_env_sh = parallel.data_sharding(mesh, 1)   # [T, B, ...]

    def on_envs(tree):
        return jax.lax.with_sharding_constraint(tree, env_sh)

    def on_time_envs(tree):
        return jax.lax.with_sharding_constraint(tree, time_env_sh)
    cost_names = tuple(env.cost_names)
    m = len(cost_names)
    spec = dict(env.observation_spec)
    networks = nets_lib.make_networks(spec, env.action_size, m, a.network)
    optimizer = make_optimizer(a)
    kappa = per_cost(_cfg_get(a, "kappa", None), float(_cfg_get(a, "default_kappa", 1.0)),
                     cost_names)
    cost_limit = per_cost(_cfg_get(a, "cost_limit", None),
                          float(_cfg_get(a, "default_cost_limit", 0.0)), cost_names)
    if algo == "ppo":
        kappa = np.zeros_like(kappa)
    gamma, lam = float(a.gamma), float(a.gae_lambda)
    gamma_c = float(_cfg_get(a, "cost_gamma", gamma))
    lam_c = float(_cfg_get(a, "cost_gae_lambda", lam))
    clip_eps = float(a.clip_eps)
    value_clip = float(_cfg_get(a, "value_clip", 0.0))
    # The cost critics' own clip (their returns are in raw cost units; default: as the
    # reward critic's, for configs saved without the key)
    cost_value_clip = float(_cfg_get(a, "cost_value_clip", value_clip))
    ent_coef = float(a.entropy_coef)
    vf_coef = float(_cfg_get(a, "value_coef", 1.0))
    cvf_coef = float(_cfg_get(a, "cost_value_coef", 1.0))
    adv_eps = float(_cfg_get(a, "adv_eps", 1e-8))
    cost_std_min = float(_cfg_get(a, "cost_adv_std_min", 0.0))
    mask_absent = bool(_cfg_get(a, "mask_absent_costs", True))
    # Symmetry loss (losses.mirror_loss): the env's left-right mirror on the actor's inputs
    # and outputs (env.mirror_spec(); shc.envs.mirror), weight agent.mirror_coef
    mirror_coef = float(_cfg_get(a, "mirror_coef", 0.0))
    if mirror_coef < 0.0:
        raise ValueError(f"agent.mirror_coef={mirror_coef} must be >= 0")
    mspec = None
    if mirror_coef > 0.0:
        if not hasattr(env, "mirror_spec"):
            raise ValueError(f"agent.mirror_coef={mirror_coef} needs an env with a left-right "
                             f"mirror (mirror_spec()); {type(env).__name__} has none")
        mspec = env.mirror_spec()
    track_mirror = mspec is not None and networks.has_lidar  # a GRU carry to mirror
    # agent.mirror_stride = k: the loss (and the mirrored carry) on every k-th row of envs
    # only, 1/k of the batch (rows: see "Minibatches"; every minibatch holds one env of
    # every row, so its positions ::k are those rows' envs)
    mirror_stride = _cfg_get(a, "mirror_stride", 1)
    if (not isinstance(mirror_stride, (int, np.integer)) or isinstance(mirror_stride, bool)
            or mirror_stride < 1):
        raise ValueError(f"agent.mirror_stride={mirror_stride!r} must be a whole number >= 1")
    mirror_stride = int(mirror_stride)
    if mspec is not None and (B // M) % (D * mirror_stride):
        raise ValueError(f"agent.mirror_stride={mirror_stride} must divide the rows of envs "
                         f"of every device: num_envs / num_minibatches / devices = "
                         f"{B // M} / {D}")
    lr_schedule = str(_cfg_get(a, "lr_schedule", "constant"))
    if lr_schedule not in LR_SCHEDULES:  # any other string was a constant rate, silently
        raise ValueError(f"agent.lr_schedule={lr_schedule!r}; expected one of {LR_SCHEDULES}")
    desired_kl = float(_cfg_get(a, "desired_kl", 0.01))
    lr_min, lr_max = float(_cfg_get(a, "lr_min", 1e-5)), float(_cfg_get(a, "lr_max", 1e-2))
    # Critic warm-up: for the first ``critic_warmup_steps`` train steps of a run the
    # actor's parameters (networks.ACTOR_PARAMS: encoder, GRU, actor head, log_std) get
    # zero gradients and the KL-adaptive learning rate is held, so fresh critics learn
    # the values of a warm-started actor before it follows their advantages.
    critic_warmup = int(_cfg_get(a, "critic_warmup_steps", 0))
    lag_lr = float(_cfg_get(a, "lagrange_lr", 0.05))
    lag_init = per_cost(_cfg_get(a, "lagrange_init", 0.0), 0.0, cost_names)
    lag_max = float(_cfg_get(a, "lagrange_max", 100.0))
    obs_clip = float(_cfg_get(a, "obs_clip", 5.0))
    norm_keys = tuple(_cfg_get(a, "obs_norm_keys", ("proprio", "privileged")))
    if not bool(_cfg_get(a, "normalize_obs", True)):
        norm_keys = ()
    norm_keys = tuple(k for k in norm_keys if k in spec and k not in LIDAR_KEYS)
    env_params = env.default_params()
    env_params_dev = parallel.put(env_params, rep_sh)
    has_cur = hasattr(env, "init_curriculum")
    kappa_j, limit_j = jnp.asarray(kappa), jnp.asarray(cost_limit)

    def eff_params(p, cur):
        if hasattr(env, "apply_curriculum"):
            return env.apply_curriculum(p, cur)
        return p

    def _axes(p):
        return env.curriculum_axes(p) if hasattr(env, "curriculum_axes") else None

    def v_reset(p, keys):
        return jax.vmap(env.reset, in_axes=(_axes(p), 0))(p, keys)

    def v_step(p, s, a):
        return jax.vmap(env.step, in_axes=(_axes(p), 0, 0))(p, s, a)

    def init_rollout(key, env_params_eff) -> RolloutState:
        env_state = v_reset(env_params_eff, on_envs(jax.random.split(key, B)))
        return on_envs(RolloutState(env_state=env_state, carry=networks.init_carry((B,)),
                                    first=jnp.ones((B,), jnp.float32),
                                    ep_return=jnp.zeros((B,), jnp.float32),
                                    ep_cost=jnp.zeros((B, m), jnp.float32),
                                    ep_length=jnp.zeros((B,), jnp.float32),
                                    carry_mirror=(networks.init_carry((B,)) if track_mirror
                                                  else None)))

    def per_env(x) -> bool:
        return len(x.shape) >= 1 and x.shape[0] == B

    def state_shardings(state):
        """Shardings of a TrainState (or its ``jax.eval_shape``): the rollout and the
        per-env curriculum leaves split along the envs, everything else replicated."""
        other = jax.tree.map(lambda _: rep_sh, state.replace(rollout=None, curriculum=None))
        ro = None
        if state.rollout is not None:
            bad = [jax.tree_util.keystr(p) for p, x in
                   jax.tree_util.tree_flatten_with_path(state.rollout)[0] if not per_env(x)]
            if bad:
                raise ValueError(f"rollout leaves without a leading num_envs={B} axis: "
                                 + ", ".join(bad[:8]))
            ro = jax.tree.map(lambda _: env_sh, state.rollout)
        cur = jax.tree.map(lambda x: env_sh if per_env(x) else rep_sh, state.curriculum)
        return other.replace(rollout=ro, curriculum=cur)

    def _init(key, env_params):
        k_params, k_env, k_rng = jax.random.split(key, 3)
        params = networks.init(k_params)
        cur = env.init_curriculum(B) if has_cur else {}
        state = TrainState(
            params=params, opt_state=optimizer.init(params),
            normalizer=norm_lib.init_normalizer(spec, norm_keys),
            rollout=init_rollout(k_env, eff_params(env_params, cur)),
            rng=k_rng, train_steps=jnp.zeros((), jnp.int32),
            env_steps=jnp.zeros((), jnp.uint32),
            lagrange=jnp.asarray(lag_init, jnp.float32), curriculum=cur)
        state = _strong(state)
        return jax.lax.with_sharding_constraint(state, state_shardings(state))

    init_jit = jax.jit(_init, in_shardings=(rep_sh, rep_sh))

    def init(key) -> TrainState:
        return init_jit(key, env_params_dev)

    init_rollout_jit = jax.jit(lambda key, p, cur: init_rollout(key, eff_params(p, cur)))

    def policy_out(params, normalizer, obs, carry, first):
        obs_n = norm_lib.normalize(normalizer, obs, obs_clip)
        return networks.apply_step(params, obs_n, carry, first)

    def mirrored_obs_n(normalizer, obs):
        # the raw observations mirrored, then normalized as the policy sees them
        return norm_lib.normalize(normalizer, mirror_lib.mirror_obs(mspec, obs), obs_clip)

    def mirror_rows(x):
        """[B, ...] -> [B / k, ...]: the envs of every k-th row (k = mirror_stride)."""
        if mirror_stride == 1:
            return x
        return x.reshape((B // M, M) + x.shape[1:])[::mirror_stride].reshape(
            (B // mirror_stride,) + x.shape[1:])

    def set_mirror_rows(full, sub):
        """``full`` [B, ...] with the envs of every k-th row replaced by ``sub``."""
        if mirror_stride == 1:
            return sub
        rows = full.reshape((B // M, M) + full.shape[1:])
        sub = sub.reshape((B // M // mirror_stride, M) + full.shape[1:])
        return rows.at[::mirror_stride].set(sub).reshape(full.shape)

    # -- rollout ------------------------------------------------------------------
    def rollout(params, normalizer, ro: RolloutState, pool, p_env, key):
        def body(c, k):
            env_state, carry, first, ep_ret, ep_cost, ep_len, carry_m = c
            out, carry_out = policy_out(params, normalizer, env_state.obs, carry, first)
            if track_mirror:  # the actor's GRU along the mirrored episode (actor only;
                # the envs of every mirror_stride-th row, the others' entries kept)
                obs_sub = jax.tree.map(mirror_rows, env_state.obs)
                _, sub_m = networks.apply_step(params, mirrored_obs_n(normalizer, obs_sub),
                                               jax.tree.map(mirror_rows, carry_m),
                                               mirror_rows(first), critics=False)
                carry_m = jax.tree.map(set_mirror_rows, carry_m, sub_m)
            noise = jax.random.normal(k, out["mean"].shape, out["mean"].dtype)
            action = out["mean"] + jnp.exp(out["log_std"]) * noise
            logp = nets_lib.gaussian_log_prob(out["mean"], out["log_std"], action)
            nxt = on_envs(v_step(p_env, env_state, action))
            done = nxt.done.astype(jnp.float32)
            trunc = nxt.truncated.astype(jnp.float32) * done
            reward = nxt.reward.astype(jnp.float32)
            cost = nxt.cost.astype(jnp.float32).reshape(B, m)
            tr = {"obs": env_state.obs, "first": first, "action": action, "logp": logp,
                  "value": out["value"], "cost_value": out["cost_value"], "reward": reward,
                  "cost": cost, "done": done, "truncated": trunc,
                  "metrics": {k_: v.astype(jnp.float32) for k_, v in nxt.metrics.items()}}
            if timeout_mode == "final_value":
                fv, _ = policy_out(params, normalizer, nxt.obs, carry_out,
                                   jnp.zeros((B,), jnp.float32))
                tr["next_value"] = fv["value"]
                tr["next_cost_value"] = fv["cost_value"]
            ep_ret = ep_ret + reward
            ep_cost = ep_cost + cost
            ep_len = ep_len + 1.0
            tr["ep_return"], tr["ep_cost"], tr["ep_length"] = ep_ret, ep_cost, ep_len
            keep = 1.0 - done
            new_c = (reset_done_envs(done, nxt, pool), carry_out, done, ep_ret * keep,
                     ep_cost * keep[:, None], ep_len * keep, carry_m)
            return on_envs(new_c), on_envs(tr)

        c0 = (ro.env_state, ro.carry, ro.first, ro.ep_return, ro.ep_cost, ro.ep_length,
              ro.carry_mirror)
        c, traj = jax.lax.scan(body, on_envs(c0), jax.random.split(key, T))
        traj = on_time_envs(traj)
        new_ro = RolloutState(env_state=c[0], carry=c[1], first=c[2], ep_return=c[3],
                              ep_cost=c[4], ep_length=c[5], carry_mirror=c[6])
        if timeout_mode == "drop":
            boot, _ = policy_out(params, normalizer, new_ro.env_state.obs, new_ro.carry,
                                 new_ro.first)
            traj["next_value"] = jnp.concatenate([traj["value"][1:], boot["value"][None]], 0)
            traj["next_cost_value"] = jnp.concatenate(
                [traj["cost_value"][1:], boot["cost_value"][None]], 0)
        return new_ro, traj

    # -- loss ---------------------------------------------------------------------
    def loss_fn(params, normalizer, mb, stats, lagrange):
        obs_n = norm_lib.normalize(normalizer, mb["obs"], obs_clip)
        out, _ = networks.apply(params, obs_n, mb["carry0"], mb["first"])
        logp = nets_lib.gaussian_log_prob(out["mean"], out["log_std"], mb["action"])
        w = mb["weight"]
        aux = {}
        if algo == "p3o":
            pi_loss, pa = losses.p3o_policy_loss(
                logp, mb["logp"], mb["adv_r"], mb["adv_c"], stats["violation"],
                stats["mu_c"], stats["sigma_c"], kappa_j, clip_eps, w, adv_eps)
            aux["penalty"] = pa["penalty"]
            aux["viol"] = pa["viol"]
        else:
            adv = mb["adv_r"]
            if algo == "ppo_lag":
                adv = losses.lagrangian_advantage(adv, mb["adv_c"], lagrange)
            pi_loss, pa = losses.ppo_policy_loss(logp, mb["logp"], adv, clip_eps, w)
        v_loss = losses.value_loss(out["value"], mb["value"], mb["ret_r"], value_clip, w)
        c_loss = losses.value_loss(out["cost_value"], mb["cost_value"], mb["ret_c"],
                                   cost_value_clip, w, cost_axis=True)
        entropy = nets_lib.gaussian_entropy(out["log_std"])
        total = pi_loss + vf_coef * v_loss + cvf_coef * c_loss - ent_coef * entropy
        if mspec is not None:
            k = mirror_stride  # minibatch positions ::k = the envs of every k-th row
            carry_m = mb["carry0_mirror"] if track_mirror else mb["carry0"]
            out_m, _ = networks.apply(
                params, mirrored_obs_n(normalizer, jax.tree.map(lambda x: x[:, ::k],
                                                                mb["obs"])),
                jax.tree.map(lambda x: x[::k], carry_m), mb["first"][:, ::k], critics=False)
            sym = losses.mirror_loss(out["mean"][:, ::k], out_m["mean"], mspec.action_perm,
                                     mspec.action_sign, w[:, ::k])
            total = total + mirror_coef * sym
            aux["loss/mirror"] = sym
        aux.update({"loss/policy": pi_loss, "loss/value": v_loss, "loss/cost_value": c_loss,
                    "loss/total": total, "train/entropy": entropy,
                    "train/kl": losses.approx_kl(logp, mb["logp"], w),
                    "train/clip_frac": losses.clip_fraction(pa["ratio"], clip_eps, w),
                    "train/action_std": jnp.mean(jnp.exp(out["log_std"]))})
        return total, aux

    grad_fn = jax.grad(loss_fn, has_aux=True)

    def sgd_step(carry, mb):
        params, opt_state = carry[0], carry[1]
        normalizer, stats, lagrange = carry[2], carry[3], carry[4]
        grads, aux = grad_fn(params, normalizer, mb, stats, lagrange)
        if critic_warmup > 0:
            on = stats["actor_on"]
            grads = {k: (jax.tree.map(lambda g: g * on, g_k) if k in nets_lib.ACTOR_PARAMS
                         else g_k) for k, g_k in grads.items()}
        if lr_schedule == "adaptive":
            lr = opt_state.hyperparams["learning_rate"]
            kl = aux["train/kl"]
            lr_new = jnp.where(kl > 2.0 * desired_kl, jnp.maximum(lr / 1.5, lr_min),
                               jnp.where(kl < 0.5 * desired_kl, jnp.minimum(lr * 1.5, lr_max),
                                         lr))
            lr = jnp.where(stats["actor_on"] > 0, lr_new, lr) if critic_warmup > 0 else lr_new
            opt_state = opt_state._replace(
                hyperparams={**opt_state.hyperparams, "learning_rate": lr.astype(jnp.float32)})
        updates, new_opt_state = optimizer.update(grads, opt_state, params)
        if critic_warmup > 0:  # (the actor's updates are 0: zero gradients, zero moments)
            new_opt_state = _hold_actor_state(new_opt_state, opt_state, stats["actor_on"])
        opt_state = new_opt_state
        params = optax.apply_updates(params, updates)
        aux["train/grad_norm"] = jnp.sqrt(sum(jnp.sum(jnp.square(g)) for g in jax.tree.leaves(grads)))
        return (params, opt_state) + tuple(carry[2:]), aux

    # -- minibatch gather, local to every device --------------------------------------
    R = B // M  # rows of M consecutive envs = minibatch size; a device holds R / D rows

    def _local_take(data, carry0, col):
        # On one device: data [T, R_local * M, ...], carry0 [R_local * M, ...],
        # col [R_local] -> the env of every local row that this minibatch takes.
        idx = jnp.arange(col.shape[0], dtype=jnp.int32) * M + col
        return (jax.tree.map(lambda x: jnp.take(x, idx, axis=1), data),
                jax.tree.map(lambda x: jnp.take(x, idx, axis=0), carry0))

    take_minibatch = jax.shard_map(
        _local_take, mesh=mesh, in_specs=(P(None, parallel.DATA_AXIS), P(parallel.DATA_AXIS),
                                          P(parallel.DATA_AXIS)),
        out_specs=(P(None, parallel.DATA_AXIS), P(parallel.DATA_AXIS)))

    # -- full training step -------------------------------------------------------
    traces = [0]

    # The step is two pure phases, ``_collect`` (reset pool + rollout: physics, LiDAR,
    # policy forward) and ``_update`` (GAE, epochs x minibatches of SGD, normalizer,
    # metrics, curriculum); ``_train_step`` is their composition, compiled as one. The
    # benchmark (bench.run ``--only split``) times the two phases on their own.
    def _collect(state: TrainState, env_params):
        """state -> (traj {name: [T, B, ...]}, new RolloutState, key of the update)."""
        rng, k_pool, k_roll, k_perm = jax.random.split(state.rng, 4)
        p_env = eff_params(env_params, state.curriculum)
        pool = on_envs(v_reset(p_env, on_envs(jax.random.split(k_pool, B))))
        new_ro, traj = rollout(state.params, state.normalizer, state.rollout, pool, p_env,
                               k_roll)
        return traj, new_ro, (rng, k_perm)

    def _train_step(state: TrainState, env_params):
        traces[0] += 1
        traj, new_ro, keys = _collect(state, env_params)
        return _update(state, traj, new_ro, keys)

    def _update(state: TrainState, traj, new_ro, keys):
        """The learning half of the step: ``traj`` and ``new_ro`` from ``_collect``."""
        rng, k_perm = keys
        ro0 = state.rollout

        done, trunc = traj["done"], traj["truncated"]
        drop = timeout_mode == "drop"
        adv_r, ret_r = losses.gae(traj["reward"], traj["value"], traj["next_value"], done, trunc,
                                  gamma, lam, drop_truncated=drop)
        adv_c, ret_c = losses.gae(traj["cost"], traj["cost_value"], traj["next_cost_value"],
                                  done, trunc, gamma_c, lam_c, drop_truncated=drop)
        weight = (1.0 - trunc) if drop else jnp.ones_like(done)
        adv_r_n, mu_r, sigma_r = losses.normalize_advantages(adv_r, weight, eps=adv_eps)
        adv_c_n, mu_c, sigma_c = losses.normalize_advantages(adv_c, weight, cost_axis=True,
                                                             eps=adv_eps, std_min=cost_std_min)
        if mask_absent:
            adv_c_n, mu_c = losses.mask_absent_costs(traj["cost"], adv_c_n, mu_c)
        # J_C from every row's cost, time-out rows included (their costs are real; only
        # their advantages are unknown in drop mode, hence weight 0 in the statistics
        # above and in the losses)
        violation = losses.constraint_violation(traj["cost"], limit_j, gamma_c)
        lagrange = state.lagrange
        if algo == "ppo_lag":
            lagrange = losses.lagrange_update(lagrange, violation, lag_lr, lag_max)
        stats = {"violation": violation, "mu_c": mu_c, "sigma_c": sigma_c}
        if critic_warmup > 0:
            stats["actor_on"] = (state.train_steps >= critic_warmup).astype(jnp.float32)

        data = {"obs": traj["obs"], "first": traj["first"], "action": traj["action"],
                "logp": traj["logp"], "value": traj["value"], "cost_value": traj["cost_value"],
                "adv_r": adv_r_n, "adv_c": adv_c_n, "ret_r": ret_r, "ret_c": ret_c,
                "weight": weight}
        data = on_time_envs(data)
        carry0 = on_envs((ro0.carry, ro0.carry_mirror))

        # One flat scan over epochs x minibatches. Row r of the envs is r*M .. r*M+M-1;
        # ``cols[i, r]`` is the column of row r that minibatch i takes (for every epoch,
        # a fresh permutation of the M columns of every row; see "Minibatches").
        cols = jnp.argsort(jax.random.uniform(k_perm, (E, R, M)), axis=-1).astype(jnp.int32)
        cols = jnp.swapaxes(cols, 1, 2).reshape(E * M, R)
        cols = jax.lax.with_sharding_constraint(cols, time_env_sh)

        def minibatch(c, col):
            mb, (mb_carry, mb_carry_m) = take_minibatch(data, carry0, col)
            mb["carry0"] = mb_carry
            if track_mirror:
                mb["carry0_mirror"] = mb_carry_m
            return sgd_step(c, mb)

        c0 = (state.params, state.opt_state, state.normalizer, stats, lagrange)
        c, aux = jax.lax.scan(minibatch, c0, cols)
        params, opt_state = c[0], c[1]

        normalizer = norm_lib.update_normalizer(
            state.normalizer, {k: traj["obs"][k] for k in state.normalizer})

        # -- metrics ---------------------------------------------------------------
        metrics = {}
        for k, v in aux.items():
            if k in ("penalty", "viol"):
                continue
            metrics[k] = jnp.mean(v)
        metrics["train/learning_rate"] = opt_state.hyperparams["learning_rate"]
        if critic_warmup > 0:
            metrics["train/actor_on"] = stats["actor_on"]
        metrics["rollout/reward"] = jnp.mean(traj["reward"])
        metrics["rollout/value"] = jnp.mean(traj["value"])
        metrics["rollout/adv_std"] = sigma_r
        # The critics before this step's update, against the step's GAE returns
        metrics["critic/value_ev"] = losses.explained_variance(traj["value"], ret_r, weight)
        metrics["critic/return_mean"] = losses.wmean(ret_r, weight)
        cost_ev = losses.explained_variance(traj["cost_value"], ret_c, weight, cost_axis=True)
        cost_ret = losses.wmean(ret_c, weight, axis=(0, 1))
        n_ep = jnp.sum(done)
        metrics["episode/count"] = n_ep
        nan = jnp.float32(jnp.nan)

        def ep_mean(x):
            return jnp.where(n_ep > 0, jnp.sum(x * done) / jnp.maximum(n_ep, 1.0), nan)

        metrics["episode/return"] = ep_mean(traj["ep_return"])
        metrics["episode/length"] = ep_mean(traj["ep_length"])
        # episodes that ended bootstrapped (time-out, or the goal reached: the env's
        # ``truncated``), not the time-outs alone (``episode_end/timeout``)
        metrics["episode/timeout_frac"] = ep_mean(trunc)
        for j, name in enumerate(cost_names):
            metrics[f"rollout/cost/{name}"] = jnp.mean(traj["cost"][..., j])
            metrics[f"episode/cost/{name}"] = ep_mean(traj["ep_cost"][..., j])
            metrics[f"constraint/violation/{name}"] = violation[j]
            metrics[f"constraint/cost_adv_mean/{name}"] = mu_c[j]
            metrics[f"constraint/cost_adv_std/{name}"] = sigma_c[j]
            metrics[f"critic/cost_value_ev/{name}"] = cost_ev[j]
            metrics[f"critic/cost_return_mean/{name}"] = cost_ret[j]
            if algo == "p3o":
                metrics[f"p3o/penalty/{name}"] = jnp.mean(aux["penalty"][..., j])
                metrics[f"p3o/viol_term/{name}"] = jnp.mean(aux["viol"][..., j])
                metrics[f"p3o/active_frac/{name}"] = jnp.mean(
                    (aux["viol"][..., j] > 0).astype(jnp.float32) * (kappa_j[j] > 0))
            if algo == "ppo_lag":
                metrics[f"lagrange/{name}"] = lagrange[j]
        for k, v in traj["metrics"].items():
            metrics[f"env/{k}"] = jnp.mean(v)
            metrics[f"episode_end/{k}"] = ep_mean(v)

        curriculum = state.curriculum
        if hasattr(env, "update_curriculum"):
            curriculum = env.update_curriculum(curriculum, done, traj["metrics"])
        if hasattr(env, "curriculum_metrics"):
            metrics.update(env.curriculum_metrics(curriculum))

        new_state = _strong(TrainState(
            params=params, opt_state=opt_state, normalizer=normalizer, rollout=new_ro, rng=rng,
            train_steps=state.train_steps + 1,
            env_steps=state.env_steps + jnp.uint32(B * T), lagrange=lagrange,
            curriculum=curriculum))
        new_state = jax.lax.with_sharding_constraint(new_state, state_shardings(new_state))
        return new_state, jax.lax.with_sharding_constraint(metrics, rep_sh)

    # Input shardings are those of the arguments (train_step below makes sure the state's
    # are state_shardings(state)); output shardings are fixed inside, so a state goes in
    # and out of the step with the same layout (donation reuses its buffers).
    jitted = jax.jit(_train_step, donate_argnums=(0,))
    placement = {}  # treedef -> flat shardings of the step's output state

    def train_step(state: TrainState):
        # A state from ``train_step`` is already in place (a cheap per-leaf check against
        # the shardings of the step's last output); anything else (``init``'s output,
        # host or default-device arrays, e.g. a restore without ``shardings``) is first
        # placed with state_shardings (no copy for leaves already there), so it neither
        # fails nor retraces.
        leaves, treedef = jax.tree.flatten(state)
        want = placement.get(treedef)
        if want is None or not all(getattr(x, "sharding", None) == sh
                                   for x, sh in zip(leaves, want)):
            state = parallel.put(state, state_shardings(state))
        new_state, metrics = jitted(state, env_params_dev)
        if want is None:
            placement[treedef] = [x.sharding for x in jax.tree.leaves(new_state)]
        return new_state, metrics

    train_step.jitted = jitted
    train_step.trace_count = lambda: traces[0]
    # The two phases on their own (benchmarks; same shardings, no donation):
    # collect(state) -> (traj, new_rollout, keys); update(state, traj, new_rollout, keys)
    # -> (state, metrics). update(state, *collect(state)) equals train_step(state).
    train_step.collect = jax.jit(_collect)
    train_step.update = jax.jit(_update)
    train_step.env_params = env_params_dev

    def init_rollout_fn(key, curriculum=None):
        cur = curriculum if curriculum is not None else (env.init_curriculum(B) if has_cur else {})
        return init_rollout_jit(key, env_params_dev, cur)

    return Learner(env=env, cfg=cfg, networks=networks, optimizer=optimizer,
                   env_params=env_params, cost_names=cost_names, kappa=kappa,
                   cost_limit=cost_limit, init=init, train_step=train_step,
                   init_rollout=init_rollout_fn, mesh=mesh, state_shardings=state_shardings)


def make_train_step(env, cfg):
    """``(init_fn(key) -> TrainState, train_step(TrainState) -> (TrainState, metrics))``."""
    learner = make_learner(env, cfg)
    return learner.init, learner.train_step


def make_policy_fn(networks: nets_lib.Networks, obs_clip: float = 5.0):
    """Deterministic policy ``policy(params, carry, obs) -> (action, carry)``.

    ``params = {"params": network params (the actor's suffice), "normalizer": normalizer
    state}``; ``obs`` is a
    single observation dict (or batched, with a carry of matching leading dims). Pass
    ``networks.init_carry()`` at every episode start. Pure and jittable.
    """

    def policy(params, carry, obs):
        obs_n = norm_lib.normalize(params["normalizer"], obs, obs_clip)
        batch = jnp.shape(obs["proprio"])[:-2]
        out, carry = networks.apply_step(params["params"], obs_n, carry,
                                         jnp.zeros(batch, jnp.float32), critics=False)
        return out["mean"], carry

    return policy
