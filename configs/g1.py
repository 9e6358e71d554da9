"""Training configs: ``get_config(variant)``.

Variants:
  * ``p3o_cbf`` (default): normalized P3O, all costs (LDCBF, distance, joint limit,
    self-collision, and ``failure``, an addition: 1 on a fall or collision, see
    :mod:`shc.envs.rewards`), comfort rewards on -- the paper's method.
  * ``p3o``: P3O with the distance / joint-limit / self-collision / failure costs, no
    CBF cost, no comfort rewards (the paper's "P3O" ablation).
  * ``ppo_shaping``: plain PPO; the env folds proximity penalties into the reward
    (``env.reward_shaping``), no comfort rewards ("PPO-RewardShaping").
  * ``ppo_lag``: like ``p3o_cbf`` but PPO-Lagrangian.
  * ``locomotion``: ``p3o_cbf`` on obstacle-free layouts only (curriculum held at level
    0), half of them joystick episodes: the shared first stage of a staged training;
    the methods' runs then start from it with
    ``--config.train.init_from=runs/locomotion`` (same network; a head whose shape
    differs, and the cost critic's output layer of a source with other cost names,
    e.g. ``p3o``'s 4 costs against ``locomotion``'s, start fresh).
  * ``smoke``: ``p3o_cbf`` with a tiny network, 4 envs and a short unroll; runs the
    real G1 env for a few steps on a CPU in a couple of minutes.
  * ``toy``: P3O on the point-mass CMDP of ``shc.envs.toy`` (no MuJoCo needed).

Use: ``python -m shc.train --config configs/g1.py:p3o_cbf --workdir runs/x
--config.train.num_envs=2048``. The returned config is locked: overrides must name
existing fields.

Per-cost settings (``agent.kappa``, ``agent.cost_limit``) map cost names to values;
costs missing from the mapping use ``agent.default_kappa`` /
``agent.default_cost_limit``, and names the env does not have are ignored. Cost
limits ``d_j`` are in units of the discounted cumulative cost ``J_C``; the learner
compares ``(1 - cost_gamma) d_j`` with the batch mean per-step cost.
"""

from __future__ import annotations

import ml_collections

VARIANTS = ("p3o_cbf", "p3o", "ppo_shaping", "ppo_lag", "locomotion", "smoke", "toy")
G1_COSTS = ("cbf", "distance", "joint_limit", "self_collision", "failure")


def _network(**kw) -> ml_collections.ConfigDict:
    n = ml_collections.ConfigDict()
    n.point_hidden = (32, 64)     # PointNet shared MLP widths (BENCHMARKS.md: the cost)
    n.lidar_embed = 64            # LiDAR embedding (paper: 64-d)
    n.gru_size = 128
    n.actor_hidden = (512, 256, 128)
    n.critic_hidden = (512, 256, 128)
    n.activation = "elu"
    n.init_log_std = 0.0
    n.value_grad_to_perception = True
    n.remat_encoder = True        # recompute point features in backprop (memory)
    n.critic_proprio_frames = 1   # critics: latest proprio frame + privileged (0: history)
    n.encoder_chunk = 512         # LiDAR frames per encoder scan step (memory, see networks)
    n.encoder_dtype = "float32"   # "bfloat16": per-point layers in bf16 (the G1 variants'
                                  # default: update 1.53x, training step 1.33x on an H100)
    n.encoder_impl = "xla"        # "pallas": fused per-point MLP + pooling kernel on GPU
                                  # (shc.agents.fused_pointnet; same parameters, XLA elsewhere)
    # Knobs of the fused kernel (0: the kernel's default), see fused_point_mlp_pool.
    n.encoder_kernel = ml_collections.ConfigDict(dict(
        block_points=0, block_frames=0, bwd_block_frames=0, num_warps=0, num_stages=0,
        bwd_num_warps=0, bwd_num_stages=0))
    n.update(kw)
    return n


def _agent(cost_names, **kw) -> ml_collections.ConfigDict:
    a = ml_collections.ConfigDict()
    a.algo = "p3o"                # p3o | ppo | ppo_lag
    a.kappa = ml_collections.ConfigDict({n: 1.0 for n in cost_names})
    a.default_kappa = 1.0
    a.cost_limit = ml_collections.ConfigDict({n: 0.0 for n in cost_names})  # paper: d_j = 0
    a.default_cost_limit = 0.0
    a.clip_eps = 0.2
    a.gamma = 0.99
    a.gae_lambda = 0.95
    a.cost_gamma = 0.99
    a.cost_gae_lambda = 0.95
    a.learning_rate = 1e-3
    a.lr_schedule = "adaptive"    # constant | adaptive (KL-adaptive, rsl_rl style)
    a.desired_kl = 0.01
    a.lr_min = 1e-5
    a.lr_max = 1e-2
    a.critic_warmup_steps = 0     # train steps whose updates leave the actor as it is and
                                  # hold the lr (fresh critics after a warm start, e.g.
                                  # from an actor-only export)
    a.entropy_coef = 0.005
    a.value_coef = 1.0
    a.cost_value_coef = 1.0
    a.value_clip = 0.2            # 0 disables value clipping
    a.cost_value_clip = 0.2       # the cost critics' (raw cost units: a return near an
                                  # obstacle reaches ~1 / (1 - cost_gamma), and the clip
                                  # moves a prediction at most this much per train step;
                                  # watch critic/cost_value_ev/<cost>)
    a.max_grad_norm = 1.0
    a.num_epochs = 5
    a.num_minibatches = 4
    a.adv_eps = 1e-8
    a.cost_adv_std_min = 0.0      # floor on σ_C (0: the paper's plain normalization)
    a.mirror_coef = 0.0           # symmetry loss weight (an addition; 0: off): the action
                                  # mean of the mirrored observations against the mirrored
                                  # mean (losses.mirror_loss, shc.envs.mirror)
    a.mirror_stride = 1           # the symmetry loss on every k-th row of envs (1/k of the
                                  # batch; its GPU cost at 1: BENCHMARKS.md, 2026-12-22)
    a.mask_absent_costs = True    # a cost that is 0 in the whole batch gets zero advantages
                                  # (not its critic's noise normalized to unit variance)
    a.timeout_bootstrap = "final_value"   # final_value | drop (Brax-style)
    a.lagrange_lr = 0.05
    a.lagrange_init = 0.0
    a.lagrange_max = 100.0
    a.normalize_obs = True
    a.obs_norm_keys = ("proprio", "privileged")
    a.obs_clip = 5.0
    a.network = _network()
    a.update(kw)
    return a


def _train(**kw) -> ml_collections.ConfigDict:
    t = ml_collections.ConfigDict()
    t.num_envs = 4096
    t.unroll_length = 24
    t.num_train_steps = 10000
    t.seed = 0
    t.log_every = 10              # train steps between progress lines / TensorBoard
    t.eval_every = 0              # train steps between eval-hook calls (0: never)
    t.eval_hook = ""              # "module:function", see shc.train.make_eval_hook
    t.checkpoint_every_minutes = 20.0
    t.keep_checkpoints = 3
    t.checkpoint_env_state = True  # False: small checkpoints, envs re-reset on resume
    t.export_policy = True        # write <workdir>/policy at the end
    t.export_critics = False      # ... with the critics too (the repo's resumable copy
                                  # of a training run, see training/README.md)
    t.init_from = ""              # a new run starts from this run's (or checkpoints folder's)
                                  # latest parameters + normalizer (staged training), or
                                  # from a policy export's (its critics only if exported)
    t.init_continue = False       # with init_from: continue that run (its train-step count,
                                  # learning rate, Lagrange multipliers, curriculum levels;
                                  # an export holds them if written with export_critics);
                                  # Adam's moments and the envs start fresh
    t.init_std_floor = 0.0        # with init_from: raise each action std below this to it
                                  # (the source's exploration noise back up; 0: keep it)
    t.num_devices = 0             # devices of the data-parallel mesh (0: all, of all hosts);
                                  # num_envs is global and must divide by num_devices *
                                  # agent.num_minibatches
    t.update(kw)
    return t


def _g1_env(costs, comfort: bool, shaping: bool) -> ml_collections.ConfigDict:
    from shc.envs import nav  # only the G1 variants need MuJoCo

    from shc.lidar import sensor

    env = nav.default_config()
    with env.unlocked():
        env.kind = "g1"
        # The actor sees the Mid-360 point cloud: 4,000 rays per 20 ms step, of which the
        # nearest return of every 4 consecutive rays (1,000 points; BENCHMARKS.md says why).
        env.lidar = sensor.default_config()
        env.lidar.enabled = True
        env.lidar.obs_points = 1000
        env.costs = tuple(costs)
        env.comfort_rewards = bool(comfort)
        env.reward_shaping = bool(shaping)
    return env


def get_config(variant: str | None = None) -> ml_collections.ConfigDict:
    variant = variant or "p3o_cbf"
    if variant not in VARIANTS:
        raise ValueError(f"unknown config variant {variant!r}; choose one of {VARIANTS}")
    c = ml_collections.ConfigDict()
    c.variant = variant
    if variant == "toy":
        from shc.envs import toy

        c.env = toy.default_config()
        names = ("hazard", "wall")
        c.agent = _agent(
            names, learning_rate=3e-3, lr_schedule="constant", num_epochs=4,
            num_minibatches=4, gamma=0.95, cost_gamma=0.95, entropy_coef=0.001,
            cost_adv_std_min=0.05,
            network=_network(point_hidden=(16,), lidar_embed=16, gru_size=16,
                             actor_hidden=(64, 64), critic_hidden=(64, 64),
                             init_log_std=-0.5, remat_encoder=False))
        c.train = _train(num_envs=64, unroll_length=32, num_train_steps=150, log_every=10,
                         checkpoint_every_minutes=5.0)
    else:
        if variant in ("p3o_cbf", "ppo_lag", "smoke", "locomotion"):
            c.env = _g1_env(G1_COSTS, comfort=True, shaping=False)
        elif variant == "p3o":
            c.env = _g1_env(("distance", "joint_limit", "self_collision", "failure"),
                            comfort=False, shaping=False)
        else:  # ppo_shaping: proximity folded into the reward, costs only logged
            c.env = _g1_env(G1_COSTS, comfort=False, shaping=True)
        # Initial action std exp(-0.7) = 0.5, i.e. 0.25 rad of joint-target noise at
        # action_scale 0.5 (unitree_rl_gym's G1: 0.8 x 0.25 = 0.2 rad; std 1 would be 0.5
        # rad on every joint of a robot that falls within 1.2 s under zero actions).
        c.agent = _agent(G1_COSTS, network=_network(encoder_dtype="bfloat16",
                                                    init_log_std=-0.7))
        c.train = _train()
        if variant == "ppo_shaping":
            c.agent.algo = "ppo"
            # The costs are logged only: their critics must not train the perception the
            # actor shares (value_grad_to_perception) or take part in the gradient clip.
            c.agent.cost_value_coef = 0.0
        elif variant == "ppo_lag":
            # Not one of the paper's baselines. With the paper's limits d_j = 0 and costs
            # >= 0 the violation is never negative, so each multiplier only grows (to
            # lagrange_max): give agent.cost_limit.<cost> > 0 for a two-sided Lagrangian.
            c.agent.algo = "ppo_lag"
        elif variant == "locomotion":
            c.env.curriculum.max_level = 0.0
            # Half the episodes are joystick episodes (the other variants: a quarter): the
            # gait check's falls came under backward + sideways commands, which the
            # goal-directed episodes never give (training/README.md, chunk 3).
            c.env.layout.joystick_prob = 0.5
        elif variant == "smoke":
            c.agent.network = _network(point_hidden=(16,), lidar_embed=16, gru_size=16,
                                       actor_hidden=(32,), critic_hidden=(32,),
                                       remat_encoder=False, init_log_std=-0.7)
            c.agent.num_epochs = 1
            c.agent.num_minibatches = 2
            c.train = _train(num_envs=4, unroll_length=4, num_train_steps=3, log_every=1,
                             checkpoint_every_minutes=1.0)
            c.env.lidar.n_rays = 128
            c.env.lidar.obs_points = 32
    c.lock()
    return c
