"""One benchmark suite: physics floor, env step (with/without LiDAR), policy, train step.

    python -m bench.run --out DIR [--envs 1024,4096,8192] [--only floor,env,lidar,policy,split,train,brax]
    python -m bench.run --tiny --out /tmp/bench      # CPU smoke (CI)

Every number is measured after a warm-up call, device-synchronized
(``block_until_ready``), as the median of ``--repeats`` timed calls; compile time
is reported separately. Each timed call runs ``--steps`` control steps inside one
``lax.scan`` so host dispatch does not count. Memory: ``XLA GiB`` is what the one
compiled computation needs (XLA's memory analysis: arguments, outputs, temporaries);
``process peak`` is ``device.memory_stats()["peak_bytes_in_use"]`` so far in the
process (GPU only; cumulative, so it never drops from row to row).
Prints one markdown table (last) and writes ``DIR/bench.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import time

import shc  # noqa: F401  (before main's jax.devices(): its CPU XLA flag, shc.xla_cpu)
import jax
import numpy as np


def _mem_gib(compiled):
    """Device memory one compiled computation needs (arguments + outputs + temporaries,
    from XLA's memory analysis), GiB; None where the backend does not say."""
    try:
        m = compiled.memory_analysis()
        b = (m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
             - m.alias_size_in_bytes)
        return round(b / 2**30, 3)
    except Exception:  # noqa: BLE001
        return None


PROFILE_DIR = None  # --profile DIR: every timed row also traces one call under DIR/<row>
PROFILE_ROWS = ""   # --profile-rows REGEX: only the rows whose label matches


def _profile(label, fn, args):
    """One more call of ``fn(*args)`` under ``jax.profiler.trace`` (a TensorBoard /
    Perfetto trace in ``PROFILE_DIR/<label>``), after the timed calls, so the trace
    never touches the numbers. No-op without ``--profile``."""
    if not PROFILE_DIR or (PROFILE_ROWS and not re.search(PROFILE_ROWS, label)):
        return
    slug = re.sub(r"[^A-Za-z0-9]+", "_", label).strip("_")[:80]
    with jax.profiler.trace(os.path.join(PROFILE_DIR, slug), create_perfetto_trace=True):
        jax.block_until_ready(fn(*args))


def _time(fn, args, repeats, label=""):
    """Compile ``fn`` (a ``jax.jit``) for ``args``, run it once, then time ``repeats``
    calls (then, with ``--profile``, trace one more under ``label``). Returns (compile +
    first call s, median call s, XLA memory GiB or None)."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    out = compiled(*args)
    jax.block_until_ready(out)
    compile_s = time.perf_counter() - t0
    fn = compiled
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn(*args)
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t0)
    _profile(label or getattr(fn, "__name__", "call"), fn, args)
    return compile_s, float(np.median(times)), _mem_gib(compiled)


def _row(name, n_envs, steps_per_call, compile_s, call_s, xla_mem_gib=None, extra=None):
    from shc.train import peak_memory_gib
    peak = peak_memory_gib()
    r = dict(name=name, num_envs=n_envs, compile_s=round(compile_s, 2),
             call_s=call_s, env_steps_per_s=n_envs * steps_per_call / call_s,
             peak_mem_gib=None if peak is None else round(peak, 2), xla_mem_gib=xla_mem_gib)
    if extra:
        r.update(extra)
    print(f"  {name:34s} envs={n_envs:5d} compile={compile_s:6.1f}s "
          f"env_steps/s={r['env_steps_per_s']:12,.0f}", flush=True)
    return r


def make_env(lidar_rays: int | None, overrides: dict | None = None):
    """The nav env (no LiDAR, or ``lidar_rays`` rays), with env config ``overrides``
    (``{"sim_dt": 0.005, "iterations": 2}``: keys of ``nav.default_config()``)."""
    from shc.envs import nav
    cfg = nav.default_config()
    for k, v in (overrides or {}).items():
        if k not in cfg:
            raise KeyError(f"env override {k!r}: no field of nav.default_config()")
        cfg[k] = v
    if lidar_rays:
        from shc.lidar import sensor
        cfg.lidar = sensor.default_config()
        cfg.lidar.enabled = True
        cfg.lidar.n_rays = lidar_rays
    return nav.NavEnv(cfg)


def bench_floor(env, n, steps, repeats, name="", overrides=None):
    """mjx.step x substeps of the same scene, nothing else (one row = one control step
    of ``env.n_substeps`` substeps; ``overrides`` only label the row)."""
    from mujoco import mjx
    p = env.default_params()
    states = jax.jit(jax.vmap(env.reset, in_axes=(None, 0)))(
        p, jax.random.split(jax.random.PRNGKey(0), n))
    mx = env.mjx_model

    @jax.jit
    def run(d):
        def ctrl_step(d, _):
            d = jax.lax.scan(lambda d, _: (mjx.step(mx, d), None), d, None,
                             length=env.n_substeps)[0]
            return d, None
        return jax.lax.scan(lambda d, _: (jax.vmap(lambda x: ctrl_step(x, None)[0])(d), None),
                            d, None, length=steps)[0]

    label = "physics floor (mjx.step x substeps)" + (f" [{name}]" if name else "")
    c, t, mem = _time(run, (states.data,), repeats, f"{label} {n}")
    return _row(label, n, steps, c, t, mem,
                extra=dict(overrides=dict(overrides or {}), substeps=int(env.n_substeps)))


def bench_env(env, n, steps, repeats, name):
    p = env.default_params()
    states = jax.jit(jax.vmap(env.reset, in_axes=(None, 0)))(
        p, jax.random.split(jax.random.PRNGKey(0), n))
    vstep = jax.vmap(env.step, in_axes=(None, 0, 0))

    @jax.jit
    def run(s, key):
        def body(s, k):
            a = 0.1 * jax.random.normal(k, (n, env.action_size))
            return vstep(p, s, a), None
        return jax.lax.scan(body, s, jax.random.split(key, steps))[0]

    c, t, mem = _time(run, (states, jax.random.PRNGKey(1)), repeats, f"{name} {n}")
    return _row(name, n, steps, c, t, mem)


def _train_config(variant, n, rays):
    """configs/g1.py:``variant`` at ``n`` envs on one device with ``rays`` LiDAR rays
    (0: LiDAR off). The env is the config's own (``env.kind``: the G1, or the toy env,
    whose fake point cloud is not ray-cast: ``rays`` must then be 0, and it is off)."""
    from configs import g1 as g1_configs
    cfg = g1_configs.get_config(variant)
    toy = cfg.env.get("kind", "g1") == "toy"
    if rays and toy:
        raise ValueError(f"config variant {variant!r} (the toy env) has no ray-cast LiDAR: "
                         "use --train-rays 0")
    with cfg.unlocked():
        cfg.train.num_envs = n
        cfg.train.num_devices = 1  # rows are per device (BENCHMARKS.md), even on multi-GPU hosts
        if toy:
            cfg.env.lidar = False
        elif rays:  # keep the config's grouping (n_rays / obs_points rays per point)
            lc = cfg.env.lidar
            group = int(lc.n_rays) // int(lc.obs_points) if int(lc.obs_points) else 1
            lc.n_rays = rays
            lc.obs_points = rays // group if rays % group == 0 else 0
        else:
            cfg.env.lidar.enabled = False
    return cfg


def parse_overrides(spec: str) -> list[tuple[str, dict]]:
    """``"name:key=value,key=value;name2:..."`` -> [(name, {dotted key: value})].

    Values are parsed as Python literals where they are one (``1``, ``0.5``,
    ``(32, 64)``, ``'drop'``), else kept as strings. The empty string gives []."""
    from configs import parse_value

    out = []
    for item in filter(None, (x.strip() for x in spec.split(";"))):
        if ":" not in item:
            raise SystemExit(f"--train-variants item {item!r} must look like name:key=value,...")
        name, body = item.split(":", 1)
        kv = {}
        pairs, depth, cur = [], 0, ""
        for ch in body:  # split on top-level commas only: "(32, 64)" stays one value
            depth += ch in "([{"
            depth -= ch in ")]}"
            if ch == "," and depth == 0:
                pairs.append(cur)
                cur = ""
            else:
                cur += ch
        pairs.append(cur)
        for pair in filter(None, (x.strip() for x in pairs)):
            if "=" not in pair:
                raise SystemExit(f"--train-variants {name}: {pair!r} is not key=value")
            k, v = pair.split("=", 1)
            kv[k.strip()] = parse_value(v.strip())
        out.append((name.strip(), kv))
    return out


def _apply_overrides(cfg, overrides: dict):
    from configs import set_dotted

    return set_dotted(cfg, overrides)


def bench_train(n, rays, repeats, variant="p3o_cbf", name="", overrides=None):
    """The full training step (rollout + GAE + update) of ``variant``; ``rays=0``: no
    LiDAR (then the policy is an MLP: no point encoder, no GRU). ``overrides``
    (dotted config keys) make the leave-one-out variants of the step's split, e.g.
    ``agent.num_epochs=1`` (the update's share) or ``agent.timeout_bootstrap='drop'``."""
    from shc.agents import learner as learner_lib
    from shc.train import make_env as make_config_env
    cfg = _apply_overrides(_train_config(variant, n, rays), overrides or {})
    env = make_config_env(cfg.env)
    init, train_step = learner_lib.make_train_step(env, cfg)
    t0 = time.perf_counter()
    state = init(jax.random.PRNGKey(0))
    jax.block_until_ready(state)
    init_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    state, m = train_step(state)
    jax.block_until_ready(state)
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, m = train_step(state)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t0)
    steps = int(cfg.train.unroll_length)
    label = f"train step {variant}, LiDAR {rays or 0} rays" + (f" [{name}]" if name else "")
    _profile(f"{label} {n}", lambda s: train_step(s)[0], (state,))
    return _row(label, n, steps, compile_s, float(np.median(times)),
                extra=dict(init_s=round(init_s, 1), overrides=dict(overrides or {}),
                           variant=variant))


# Overrides whose split rows reuse the default config's collected batch (and compile only
# their update): keys of the learning half only, plus the encoder's chunking, dtype and
# implementation, which also touch the rollout's policy forward but are timed for
# the update (their collect is not re-timed; the row says ``reused_default_batch``).
REUSE_BATCH_KEYS = ("agent.num_epochs", "agent.num_minibatches", "agent.network.remat_encoder",
                    "agent.network.value_grad_to_perception", "agent.learning_rate",
                    "agent.max_grad_norm", "agent.value_clip", "agent.lr_schedule",
                    "agent.network.encoder_chunk", "agent.network.encoder_dtype",
                    "agent.network.encoder_impl")


def _reuses_batch(key: str) -> bool:
    return key in REUSE_BATCH_KEYS or key.startswith("agent.network.encoder_kernel.")


def _same_tree(a, b) -> bool:
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    return ta == tb and all(x.shape == y.shape and x.dtype == y.dtype for x, y in zip(la, lb))


def bench_split(n, rays, repeats, variants=(), variant="p3o_cbf", add=None):
    """The training step's two phases timed on their own (``Learner.train_step.collect``:
    pool reset + rollout = physics, LiDAR, policy forward; ``.update``: GAE + epochs x
    minibatches of SGD + normalizer + metrics), for the default config and for each
    ``(name, overrides)`` of ``variants``. A variant whose overrides are all in
    ``REUSE_BATCH_KEYS`` reuses the default's collected batch (and state, when its tree
    is the same) and compiles only its update; any other variant times its own collect
    too. Returns a list of rows (each also passed to ``add`` as soon as it is measured);
    env steps/s of a phase row = batch env steps / phase s."""
    from shc.agents import learner as learner_lib
    from shc.train import make_env as make_config_env
    rows = []
    base = {}
    for vname, ov in [("", {})] + list(variants):
        cfg = _apply_overrides(_train_config(variant, n, rays), ov)
        T = int(cfg.train.unroll_length)
        env = make_config_env(cfg.env)
        tag = f"LiDAR {rays or 0} rays" + (f" [{vname}]" if vname else "")
        reuse = bool(base) and all(_reuses_batch(k) for k in ov)
        lr = learner_lib.make_learner(env, cfg)
        ts = lr.train_step
        if reuse:
            same = _same_tree(jax.eval_shape(lr.init, jax.random.PRNGKey(0)), base["state"])
            state = base["state"] if same else lr.init(jax.random.PRNGKey(0))
            traj, ro, keys = base["batch"]
        else:
            state = lr.init(jax.random.PRNGKey(0))
            c, t, mem = _time(ts.collect, (state, ts.env_params), repeats,
                              f"collect {tag} {n}")
            rows.append(_row(f"collect (rollout) {tag}", n, T, c, t, mem,
                             extra=dict(overrides=dict(ov), phase="collect", variant=variant)))
            if add:
                add(rows[-1])
            traj, ro, keys = ts.collect(state, ts.env_params)
            jax.block_until_ready(traj)
            if not base:
                base.update(state=state, batch=(traj, ro, keys))
        c, t, mem = _time(ts.update, (state, traj, ro, keys), repeats, f"update {tag} {n}")
        rows.append(_row(f"update {tag}", n, T, c, t, mem,
                         extra=dict(overrides=dict(ov), phase="update", variant=variant,
                                    reused_default_batch=reuse)))
        if add:
            add(rows[-1])
    return rows


def policy_loop(n, rays, steps, variant="p3o_cbf"):
    """The jitted loop that :func:`bench_policy` times and its arguments.

    ``steps`` actor-critic forward passes (normalizer, point encoder, GRU, MLP heads)
    in one ``lax.scan``, on random observations of the env's spec. Each step's
    observation depends on the previous step's outputs (a vanishing offset), and every
    output (actor and critics) feeds the next: with a fixed observation XLA hoists the
    work that depends on it alone (the whole MLP policy, or the point encoder) out of
    the loop and drops the unused heads, so the rate grew with ``steps`` (rows measured
    before 2026-12-18 over-state it).
    Returns: (run, (params, obs, carry))."""
    from shc.agents import learner as learner_lib
    from shc.train import make_env as make_config_env
    jnp = jax.numpy
    cfg = _train_config(variant, n, rays)
    env = make_config_env(cfg.env)
    lr = learner_lib.make_learner(env, cfg)
    nets = lr.networks
    params = nets.init(jax.random.PRNGKey(0))
    spec = nets.observation_spec
    k = jax.random.PRNGKey(1)
    obs = {}
    for name, (shape, dtype) in spec.items():
        k, sub = jax.random.split(k)
        if jnp.dtype(dtype) == jnp.bool_:
            obs[name] = jax.random.bernoulli(sub, 0.7, (n, *shape))
        else:
            obs[name] = jax.random.normal(sub, (n, *shape), dtype)
    carry = nets.init_carry((n,))

    @jax.jit
    def run(params, obs, carry):
        def body(state, _):
            c, acc = state
            # 1e-30 * acc is ~0 but a data dependency: nothing can be hoisted
            x = {k: v + (1e-30 * acc).astype(v.dtype) if jnp.issubdtype(v.dtype, jnp.floating)
                 else v for k, v in obs.items()}
            out, c = nets.apply_step(params, x, c, jnp.zeros((n,)))
            acc = sum(jnp.mean(v.astype(jnp.float32)) for v in jax.tree.leaves(out))
            return (c, acc), acc
        return jax.lax.scan(body, (carry, jnp.zeros(())), None, length=steps)

    return run, (params, obs, carry)


def bench_policy(n, rays, steps, repeats, variant="p3o_cbf"):
    """The actor-critic forward pass alone: :func:`policy_loop`, timed."""
    run, args = policy_loop(n, rays, steps, variant)
    label = f"policy forward, LiDAR {rays or 0} rays"
    c, t, mem = _time(run, args, repeats, f"{label} {n}")
    return _row(label, n, steps, c, t, mem, extra=dict(variant=variant))


def _shim_device_put_replicated():
    """brax 0.14 still calls ``jax.device_put_replicated``, which jax >= 0.10 removed
    (the call raises AttributeError): put back the documented equivalent, a leading
    device axis that ``pmap`` splits over ``devices``."""
    try:
        jax.device_put_replicated  # noqa: B018 - probe
        return
    except AttributeError:
        pass

    def device_put_replicated(x, devices):
        from jax.sharding import Mesh, NamedSharding, PartitionSpec
        sh = NamedSharding(Mesh(np.array(devices), ("d",)), PartitionSpec("d"))
        n = len(devices)
        return jax.tree.map(
            lambda a: jax.device_put(jax.numpy.stack([jax.numpy.asarray(a)] * n), sh), x)

    jax.device_put_replicated = device_put_replicated


def bench_brax(n, unroll_length=24, num_minibatches=4, epochs=5, steps_per_epoch=5):
    """Brax's own PPO trainer on the shc env without LiDAR (MLP policy, proprio
    observation), same env count, unroll length, minibatches, epochs and MLP widths
    (actor and critic hidden layers, ELU) as the shc config. Brax times every epoch of
    ``steps_per_epoch`` training steps; the first includes compilation, the last of the
    later ones is reported."""
    from brax.training.agents.ppo import train as brax_ppo
    from shc.envs import brax_env, nav
    _shim_device_put_replicated()
    cfg = nav.default_config()
    brax_episode = int(cfg.episode_length)
    cfg.episode_length = brax_episode + 1  # Brax's time limit first: a truncation to it
    env = brax_env.BraxNavEnv(nav.NavEnv(cfg))
    batch = n // num_minibatches
    per_step = batch * num_minibatches * unroll_length
    sps, t_first = [], []
    t0 = time.perf_counter()

    def progress(step, metrics):
        if "training/sps" in metrics:
            sps.append(float(metrics["training/sps"]))
            t_first.append(time.perf_counter() - t0)

    import functools

    from brax.training.agents.ppo import networks as brax_nets
    # Same MLP widths as the shc actor and critics (configs/g1.py), not Brax's defaults.
    cfg_nets = _train_config("p3o_cbf", n, 0).agent.network
    factory = functools.partial(brax_nets.make_ppo_networks,
                                policy_hidden_layer_sizes=tuple(cfg_nets.actor_hidden),
                                value_hidden_layer_sizes=tuple(cfg_nets.critic_hidden),
                                activation=jax.nn.elu)
    brax_ppo.train(env, num_timesteps=3 * steps_per_epoch * per_step, num_envs=n,
                   network_factory=factory,
                   episode_length=brax_episode, unroll_length=unroll_length,
                   batch_size=batch, num_minibatches=num_minibatches,
                   num_updates_per_batch=epochs, normalize_observations=True,
                   num_evals=4, run_evals=False, progress_fn=progress, seed=0)
    if not sps:
        raise RuntimeError("Brax PPO reported no training/sps")
    call_s = steps_per_epoch * per_step / sps[-1]
    return _row("Brax PPO (MLP, no LiDAR)", n, steps_per_epoch * unroll_length,
                t_first[0] if t_first else 0.0, call_s,
                extra=dict(epochs_sps=[round(x) for x in sps]))


def _guard(name, n, fn, *args):
    """Run one measurement; a failure is reported in its row, the rest goes on."""
    try:
        return fn(*args)
    except Exception as e:  # noqa: BLE001 - report and go on with the rest
        import traceback
        traceback.print_exc()
        return dict(name=name, num_envs=n, compile_s=0, env_steps_per_s=0, peak_mem_gib=None,
                    error=repr(e))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--envs", default=None, help="comma list (default 1024,4096,8192)")
    ap.add_argument("--only", default="floor,env,lidar")
    ap.add_argument("--steps", type=int, default=None, help="control steps per call (10)")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per row (3)")
    ap.add_argument("--lidar-rays", default=None, help="env LiDAR rows (1000,4000)")
    ap.add_argument("--train-rays", default=None,
                    help="LiDAR rays for the train / policy rows (0: no LiDAR, MLP policy; "
                         "default 0,4000)")
    ap.add_argument("--train-variants", default="",
                    help="extra train rows: 'name:key=value,...;name2:...' (dotted config "
                         "keys), e.g. 'epochs1:agent.num_epochs=1;drop:agent.timeout_bootstrap=drop'")
    ap.add_argument("--split-variants", default="",
                    help="extra rows of --only split, same syntax as --train-variants; "
                         "variants of update-only keys reuse the default's collected batch")
    ap.add_argument("--floor-variants", default="",
                    help="extra physics-floor rows with env settings, e.g. "
                         "'dt5:sim_dt=0.005;iter2:iterations=2,ls_iterations=4'")
    ap.add_argument("--profile", default="", metavar="DIR",
                    help="also trace one call of every timed row (after its timing) with "
                         "jax.profiler into DIR/<row> (TensorBoard / Perfetto)")
    ap.add_argument("--profile-rows", default="", metavar="REGEX",
                    help="with --profile: trace only the rows whose label matches (a trace "
                         "of one 4-env floor call on the CPU is ~9 MB)")
    ap.add_argument("--variant", default="",
                    help="configs/g1.py variant of the policy, train and split rows (default "
                         "p3o_cbf; the split rows of --tiny: smoke); 'toy' runs them on the "
                         "toy env (no LiDAR: --train-rays 0)")
    ap.add_argument("--tiny", action="store_true",
                    help="CPU smoke: 4 envs, 2 steps, 1 repeat, 64 rays (for the options not "
                         "given); split rows on the smoke config")
    a = ap.parse_args(argv)
    # defaults, or --tiny's for the options not given
    defaults = dict(envs="1024,4096,8192", steps=10, repeats=3, lidar_rays="1000,4000",
                    train_rays="0,4000")
    if a.tiny:
        defaults.update(envs="4", steps=2, repeats=1, lidar_rays="64", train_rays="0,64")
    for k, v in defaults.items():
        if getattr(a, k) is None:
            setattr(a, k, v)
    if a.steps < 1 or a.repeats < 1:
        ap.error(f"--steps and --repeats must be >= 1 (got {a.steps}, {a.repeats})")
    global PROFILE_DIR, PROFILE_ROWS
    PROFILE_DIR = a.profile or None
    PROFILE_ROWS = a.profile_rows
    envs = [int(x) for x in a.envs.split(",")]
    if a.variant:
        from configs import g1 as g1_configs
        if a.variant not in g1_configs.VARIANTS:
            raise SystemExit(f"unknown --variant {a.variant!r}; known: {g1_configs.VARIANTS}")
    variant = a.variant or "p3o_cbf"
    split_variant = a.variant or ("smoke" if a.tiny else "p3o_cbf")
    only = set(a.only.split(","))
    known = {"floor", "env", "lidar", "policy", "split", "train", "brax"}
    if only - known:
        raise SystemExit(f"unknown --only item(s) {sorted(only - known)}; known: {sorted(known)}")
    os.makedirs(a.out, exist_ok=True)
    meta = dict(date=time.strftime("%Y-%m-%d"), device=str(jax.devices()[0].device_kind),
                backend=jax.default_backend(), jax=jax.__version__,
                python=platform.python_version(), steps_per_call=a.steps, repeats=a.repeats)
    try:
        import mujoco
        meta["mujoco"] = mujoco.__version__
    except Exception:  # noqa: BLE001
        pass
    # The device's copy of the tree can carry a stale .git: the caller may name the
    # commit it sent (SHC_COMMIT=<sha> written out on the workstation; a $(git rev-parse)
    # in the command would run against the stale .git). Without SHC_COMMIT, commit_id
    # flags such a tree as <sha>+dirty; a malformed SHC_COMMIT is an error.
    from shc.agents.checkpoint import atomic_write
    from shc.train import commit_id
    meta["commit"] = commit_id()
    rows = []

    def add(row):  # bench.json is rewritten after every row: a killed run keeps its rows
        rows.append(row)
        # replaced whole: a kill mid-write loses nothing
        atomic_write(os.path.join(a.out, "bench.json"),
                     json.dumps(dict(meta=meta, rows=rows), indent=1))

    base = make_env(None)
    lidar_envs = {}
    for n in envs:
        print(f"== {n} envs", flush=True)
        if "floor" in only:
            add(_guard("physics floor", n, bench_floor, base, n, a.steps, a.repeats))
            for vname, ov in parse_overrides(a.floor_variants):
                add(_guard(f"physics floor [{vname}]", n, bench_floor, make_env(None, ov), n,
                           a.steps, a.repeats, vname, ov))
        if "env" in only:
            add(_guard("env step, no LiDAR", n, bench_env, base, n, a.steps, a.repeats,
                       "env step, no LiDAR"))
        if "lidar" in only:
            for r in [int(x) for x in a.lidar_rays.split(",")]:
                if r not in lidar_envs:
                    lidar_envs[r] = make_env(r)
                add(_guard(f"env step, LiDAR {r} rays", n, bench_env, lidar_envs[r], n,
                           a.steps, a.repeats, f"env step, LiDAR {r} rays"))
        if "policy" in only:  # the train config's policy, as --train-rays says
            for r in [int(x) for x in a.train_rays.split(",")]:
                add(_guard(f"policy forward LiDAR {r}", n, bench_policy, n, r,
                           a.steps, a.repeats, variant))
        if "train" in only:
            for r in [int(x) for x in a.train_rays.split(",")]:
                for vname, ov in [("", {})] + parse_overrides(a.train_variants):
                    add(_guard(f"train step LiDAR {r} {vname}".strip(), n, bench_train, n, r,
                               a.repeats, variant, vname, ov))
        if "split" in only:
            for r in [int(x) for x in a.train_rays.split(",")]:
                res = _guard(f"split LiDAR {r}", n, bench_split, n, r, a.repeats,
                             parse_overrides(a.split_variants),
                             split_variant, add)
                if not isinstance(res, list):  # the error row of a failed split
                    add(res)
        if "brax" in only:
            add(_guard("Brax PPO", n, bench_brax, n))
    print(f"\n{meta}")
    print("| measurement | envs | compile s | env steps/s | XLA GiB | process peak GiB |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['name']} | {r['num_envs']} | {r['compile_s']} | "
              f"{r['env_steps_per_s']:,.0f} | {r.get('xla_mem_gib')} | {r['peak_mem_gib']} |")
    failed = [r["name"] for r in rows if "error" in r]
    if failed:
        print(f"{len(failed)} of {len(rows)} rows failed (their 'error' in bench.json): "
              f"{', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
