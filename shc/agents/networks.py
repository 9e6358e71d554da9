"""Actor-critic networks for LiDAR + proprioception (Flax linen).

Architecture (paper, "Network Inputs and Architecture"):

* **Perception trunk** (only when the observation spec has ``"lidar"``):
  a PointNet-style encoder applied per frame -- a shared MLP over the points,
  then masked max- and mean-pooling over the valid points (``"lidar_mask"``;
  a frame without valid points pools to zeros), then a dense layer to a
  ``lidar_embed``-d (64) embedding (frames are encoded a time step, at most
  ``encoder_chunk`` frames, at a time in a scan, rematerialized with
  ``remat_encoder=True`` -- the G1 config's setting, off by default -- so the
  per-point features never exist for a whole minibatch) -- followed by a GRU (``gru_size``, ~128)
  that runs across env steps. The GRU carry is reset to zeros at every step
  whose ``first`` flag is set (the first observation of an episode).
* **Actor**: ``concat(GRU output, flattened proprio history)`` -> MLP -> mean of
  a diagonal Gaussian over the action dims; a learned, state-independent
  ``log_std`` parameter.
* **Critics**: ``concat(GRU output, the last critic_proprio_frames frames of the
  proprio history (0: all), privileged)`` feeds two separate MLP trunks: a reward
  trunk with one output and a cost trunk with one output head per cost (the cost
  heads share the cost trunk). The perception trunk is shared by actor and critics;
  with
  ``value_grad_to_perception=False`` the critic sees it through
  ``stop_gradient`` (trained by the policy loss only).

Without ``"lidar"`` in the spec there is no encoder and no GRU, and the carry is
an empty dict. All modules work on time-major sequences ``[T, *batch, ...]``;
the single-step use is ``T = 1``. Inputs are expected to be already normalized
(see :mod:`shc.agents.normalizer`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

ACTIVATIONS = {"elu": nn.elu, "relu": nn.relu, "tanh": nn.tanh, "silu": nn.silu,
               "gelu": nn.gelu}

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def _act(name: str) -> Callable:
    if name not in ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r}; choose one of {sorted(ACTIVATIONS)}")
    return ACTIVATIONS[name]


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int
    activation: str = "elu"
    out_scale: float = 1.0

    @nn.compact
    def __call__(self, x):
        act = _act(self.activation)
        for i, w in enumerate(self.hidden):
            x = act(nn.Dense(w, name=f"hidden_{i}")(x))
        init = nn.initializers.variance_scaling(self.out_scale ** 2, "fan_in", "truncated_normal")
        return nn.Dense(self.out, kernel_init=init, name="out")(x)


class _ChunkStep(nn.Module):
    """Scan body: encode one chunk of frames (for :class:`ChunkedPointEncoder`)."""
    hidden: Sequence[int]
    embed: int
    activation: str = "elu"
    dtype: str = "float32"
    impl: str = "xla"
    kernel: tuple = ()

    @nn.compact
    def __call__(self, carry, xs):
        pts, mask = xs
        enc = PointEncoder(self.hidden, self.embed, self.activation, self.dtype, self.impl,
                           self.kernel, name="enc")
        return carry, enc(pts, mask)


class ChunkedPointEncoder(nn.Module):
    """:class:`PointEncoder` over a time-major sequence, a slice of frames at a time
    (``lax.scan``; each step rematerialized when ``remat``, off by default).

    The per-point features of all frames of a minibatch do not fit a GPU
    (24 steps x 1,024 envs x 4,000 points x 192 features is 75 GB in f32); encoding
    one time step's frames (at most ``chunk`` of them) per scan step, each step
    recomputed in backprop, keeps the activation memory at one slice's. A time step
    with more than ``chunk`` frames is split into ``k`` strided slices (frames
    ``j, j + k, j + 2k, ...``), so the batch axis is never cut into blocks: a batch
    sharded over D devices stays sharded the same way and no device needs another's
    frames, provided D divides ``b / k`` (``b`` frames per time step, ``k`` the
    smallest divisor of ``b`` with ``b / k <= chunk``; true for power-of-two env counts
    with ``chunk >= D``; otherwise XLA all-gathers the slices). Same math and same parameters as
    :class:`PointEncoder` (under ``enc``).
    """
    hidden: Sequence[int]
    embed: int
    activation: str = "elu"
    chunk: int = 1024  # most frames per scan step; <= 0: a whole time step per scan step
    remat: bool = True
    dtype: str = "float32"  # per-point layers: "float32" | "bfloat16"
    impl: str = "xla"       # "xla" | "pallas" | "pallas_interpret" (see PointEncoder)
    kernel: tuple = ()      # fused kernel knobs, (name, value) pairs

    @nn.compact
    def __call__(self, points, mask):
        """points f32 [T, *batch, N, 3], mask [T, *batch, N] -> f32 [T, *batch, embed]."""
        lead = points.shape[:-2]
        n, d = points.shape[-2:]
        t = lead[0] if lead else 1
        b = int(np.prod(lead[1:])) if len(lead) > 1 else 1
        k = 1
        fused = _fused_active(self.impl)  # no per-point activations to chunk or recompute
        if not fused and int(self.chunk) > 0 and b > int(self.chunk):
            k = next(q for q in range(-(-b // int(self.chunk)), b + 1) if b % q == 0)

        def split(x):  # [T, b, ...] -> [T * k, b / k, ...], slice j = frames j, j + k, ...
            x = x.reshape((t, b // k, k) + x.shape[2:])
            return jnp.swapaxes(x, 1, 2).reshape((t * k, b // k) + x.shape[3:])

        pts = split(points.reshape((t, b, n, d)))
        msk = split(mask.reshape((t, b, n)))
        body = (nn.remat(_ChunkStep, prevent_cse=False) if self.remat and not fused
                else _ChunkStep)
        scan = nn.scan(body, variable_broadcast="params", split_rngs={"params": False},
                       in_axes=0, out_axes=0, length=t * k)
        _, emb = scan(self.hidden, self.embed, self.activation, self.dtype, self.impl,
                      self.kernel, name="chunks")(None, (pts, msk))
        emb = jnp.swapaxes(emb.reshape((t, k, b // k, -1)), 1, 2)
        return emb.reshape(lead + (-1,))


ENCODER_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


ENCODER_IMPLS = ("xla", "pallas", "pallas_interpret")


def _fused_active(impl: str) -> bool:
    """Whether encoder ``impl`` runs the fused kernel here (``"pallas"``: on a GPU only)."""
    if impl not in ENCODER_IMPLS:
        raise ValueError(f"encoder impl {impl!r}; choose one of {ENCODER_IMPLS}")
    return impl == "pallas_interpret" or (impl == "pallas" and jax.default_backend() == "gpu")


class _DenseParams(nn.Module):
    """The parameters of ``nn.Dense(features)`` (same names, shapes and initializers),
    without applying them: the fused encoder reads them, and checkpoints stay
    interchangeable between encoder implementations."""
    in_features: int
    features: int

    @nn.compact
    def __call__(self):
        k = self.param("kernel", nn.initializers.lecun_normal(),
                       (self.in_features, self.features), jnp.float32)
        b = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        return k, b


class PointEncoder(nn.Module):
    """Per-frame PointNet: points f32 [..., N, 3], mask [..., N] -> f32 [..., embed].

    ``dtype="bfloat16"`` computes the per-point layers (the bulk of the cost) in
    bfloat16 with float32 parameters; pooling sums and the embedding stay float32.
    ``impl`` picks how the per-point layers and the pooling run (same parameter tree;
    the same math in float32): ``"xla"`` (plain JAX), ``"pallas"`` (the fused kernel of
    :mod:`shc.agents.fused_pointnet` on a GPU, where the per-point activations never
    leave the chip; plain JAX on other backends) or ``"pallas_interpret"`` (the
    kernel in Pallas interpret mode on any backend: tests). The fused kernel needs
    the ELU activation. The parameter tree depends on neither ``dtype`` nor ``impl``.

    In bfloat16 the two differ: the XLA path rounds the points themselves (half a
    bfloat16 step: up to 1.6 cm below 8 m, 3.1 cm at 8-16 m, 12.5 cm near 40 m) and
    every layer's inputs to bfloat16, the fused kernel keeps layer 1 and the ELUs in
    float32 (rounding the inputs of layers >= 2); on 8 x 64 points in +-8 m
    their outputs differ by ~3e-3 of their range. A policy trained with ``"pallas"``
    in bfloat16 is evaluated off the GPU by the XLA path, i.e. with slightly other
    numerics (the committed G1 runs trained with ``"xla"``)."""
    hidden: Sequence[int]
    embed: int
    activation: str = "elu"
    dtype: str = "float32"
    impl: str = "xla"
    kernel: tuple = ()  # (name, value) knobs of the fused kernel (block sizes, warps)

    @nn.compact
    def __call__(self, points, mask):
        if self.dtype not in ENCODER_DTYPES:
            raise ValueError(f"encoder dtype {self.dtype!r}; choose one of "
                             f"{sorted(ENCODER_DTYPES)}")
        act = _act(self.activation)
        if _fused_active(self.impl):
            if self.activation != "elu":
                raise ValueError(f"encoder impl {self.impl!r} needs activation 'elu', "
                                 f"not {self.activation!r}")
            from shc.agents import fused_pointnet

            widths = (points.shape[-1],) + tuple(self.hidden)
            layers = [_DenseParams(widths[i], w, name=f"point_{i}")()
                      for i, w in enumerate(self.hidden)]
            lead = points.shape[:-2]
            f = int(np.prod(lead)) if lead else 1
            hmax, hsum, count = fused_pointnet.fused_point_mlp_pool(
                points.reshape((f,) + points.shape[-2:]).astype(jnp.float32),
                mask.reshape((f, mask.shape[-1])), layers, compute_dtype=self.dtype,
                interpret=self.impl == "pallas_interpret", **dict(self.kernel))
            hmean = hsum / jnp.maximum(count, 1.0)[:, None]
            z = jnp.concatenate([hmax, hmean], axis=-1).reshape(lead + (-1,))
            return act(nn.Dense(self.embed, name="embed")(z))
        dt = ENCODER_DTYPES[self.dtype]
        h = points.astype(dt)
        for i, w in enumerate(self.hidden):
            h = act(nn.Dense(w, dtype=dt, param_dtype=jnp.float32, name=f"point_{i}")(h))
        m = mask.astype(bool)[..., None]
        valid = jnp.any(m, axis=-2)
        hmax = jnp.max(jnp.where(m, h, -jnp.inf), axis=-2).astype(jnp.float32)
        hmax = jnp.where(valid, hmax, 0.0)
        count = jnp.sum(m.astype(jnp.float32), axis=-2)
        hmean = (jnp.sum(jnp.where(m, h.astype(jnp.float32), 0.0), axis=-2)
                 / jnp.maximum(count, 1.0))
        z = jnp.concatenate([hmax, hmean], axis=-1)
        return act(nn.Dense(self.embed, name="embed")(z))


def reset_carry(carry, first):
    """Zero the carry where ``first`` is set.

    Args:
      carry: pytree of f32 [*batch, G] leaves.
      first: [*batch] 0/1 (bool or float), 1 where the step starts a new episode.
    """
    f = jnp.asarray(first).astype(bool)
    return jax.tree.map(lambda c: jnp.where(f[..., None], jnp.zeros_like(c), c), carry)


class ResetGRU(nn.Module):
    """One GRU step with episode-start reset: (carry [*b, G], (x [*b, E], first [*b]))."""
    features: int

    @nn.compact
    def __call__(self, carry, inputs):
        x, first = inputs
        carry = reset_carry(carry, first)
        carry, y = nn.GRUCell(self.features, name="cell")(carry, x)
        return carry, y


class ActorCritic(nn.Module):
    action_size: int
    num_costs: int
    has_lidar: bool
    has_privileged: bool
    point_hidden: Sequence[int] = (64, 128)
    lidar_embed: int = 64
    gru_size: int = 128
    actor_hidden: Sequence[int] = (512, 256, 128)
    critic_hidden: Sequence[int] = (512, 256, 128)
    activation: str = "elu"
    init_log_std: float = 0.0
    value_grad_to_perception: bool = True
    remat_encoder: bool = False
    critic_proprio_frames: int = 0  # latest proprio frames the critics see; 0: all
    encoder_chunk: int = 1024  # LiDAR frames encoded per scan step (memory); <= 0: all
    encoder_dtype: str = "float32"  # per-point layers of the encoder: float32 | bfloat16
    encoder_impl: str = "xla"       # xla | pallas (fused kernel on GPU) | pallas_interpret
    encoder_kernel: tuple = ()      # (name, value) knobs of the fused kernel

    @nn.compact
    def __call__(self, obs: Mapping[str, jax.Array], carry, first, critics: bool = True):
        """Run a time-major sequence.

        Args:
          obs: normalized observations, each f32 [T, *batch, *shape].
          carry: {"gru": f32 [*batch, gru_size]} (or {} without LiDAR), the carry
            before the first step of the sequence.
          first: [T, *batch] 0/1, episode-start flags (the carry is zeroed before
            a step whose flag is set).
          critics: False runs the actor only (its parameters suffice: the inference
            export, :data:`ACTOR_PARAMS`).
        Returns:
          (out, carry): out has "mean" f32 [T, *batch, A], "log_std" f32 [A],
          and with ``critics`` "value" f32 [T, *batch], "cost_value" f32
          [T, *batch, m]; carry is the carry after the last step.
        """
        lead = jnp.shape(first)
        proprio_hist = obs["proprio"].astype(jnp.float32)
        proprio = proprio_hist.reshape(lead + (-1,))
        feats = [proprio]
        new_carry = {}
        if self.has_lidar:
            pts = obs["lidar"]
            mask = obs.get("lidar_mask", jnp.ones(pts.shape[:-1], bool))
            emb = ChunkedPointEncoder(tuple(self.point_hidden), self.lidar_embed,
                                      self.activation, chunk=int(self.encoder_chunk),
                                      remat=bool(self.remat_encoder),
                                      dtype=str(self.encoder_dtype),
                                      impl=str(self.encoder_impl),
                                      kernel=tuple(self.encoder_kernel),
                                      name="point_encoder")(pts, mask)
            first = jnp.asarray(first)
            if lead[0] == 1:
                # Single step (rollout, deployment): no scan; same parameter tree.
                c, h = ResetGRU(self.gru_size, name="gru")(carry["gru"], (emb[0], first[0]))
                h = h[None]
            else:
                scan = nn.scan(ResetGRU, variable_broadcast="params",
                               split_rngs={"params": False}, in_axes=0, out_axes=0)
                c, h = scan(self.gru_size, name="gru")(carry["gru"], (emb, first))
            new_carry = {"gru": c}
            perception = h
        else:
            perception = None

        actor_in = jnp.concatenate(([perception] if perception is not None else []) + feats, -1)
        mean = MLP(tuple(self.actor_hidden), self.action_size, self.activation, out_scale=0.01,
                   name="actor")(actor_in)
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std),
                             (self.action_size,))
        log_std = jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)
        if not critics:
            return {"mean": mean, "log_std": log_std}, new_carry

        k = int(self.critic_proprio_frames)
        critic_feats = [proprio_hist[..., -k:, :].reshape(lead + (-1,))] if k > 0 else list(feats)
        if perception is not None:
            p = perception if self.value_grad_to_perception else jax.lax.stop_gradient(perception)
            critic_feats = [p] + critic_feats
        if self.has_privileged:
            critic_feats.append(obs["privileged"].astype(jnp.float32).reshape(lead + (-1,)))
        critic_in = jnp.concatenate(critic_feats, -1)
        value = MLP(tuple(self.critic_hidden), 1, self.activation, name="reward_critic")(critic_in)
        cost_value = MLP(tuple(self.critic_hidden), max(self.num_costs, 1), self.activation,
                         name="cost_critic")(critic_in)[..., : self.num_costs]
        out = {"mean": mean, "log_std": log_std, "value": value[..., 0], "cost_value": cost_value}
        return out, new_carry


# What the actor reads (``critics=False``): the inference export keeps only these.
ACTOR_PARAMS = ("point_encoder", "gru", "actor", "log_std")


def actor_params(params: Mapping[str, Any]) -> dict:
    """The subtrees of ``params`` that the actor reads (:data:`ACTOR_PARAMS`)."""
    return {k: v for k, v in params.items() if k in ACTOR_PARAMS}


def raise_action_std(params: Mapping[str, Any], floor: float) -> tuple[dict, jax.Array]:
    """``params`` with each action std below ``floor`` raised to it (``log_std`` set to
    ``log(floor)`` where it was lower; the rest unchanged), and how many were raised
    (int32 []; jittable). ``train.init_std_floor``: a warm start's exploration noise back
    up (bench.toy_staged). The policy clips ``log_std`` to [LOG_STD_MIN, LOG_STD_MAX], so
    the floor must lie inside (exp(LOG_STD_MIN), exp(LOG_STD_MAX)] to act (then every
    raised entry changes the policy's clipped std too)."""
    if not floor > 0:
        raise ValueError(f"action std floor must be > 0, got {floor}")
    lo_std, hi_std = float(np.exp(LOG_STD_MIN)), float(np.exp(LOG_STD_MAX))
    if not lo_std < floor <= hi_std:
        raise ValueError(f"action std floor {floor:g} is outside the policy's std range "
                         f"({lo_std:.3g}, {hi_std:.3g}] (log_std is clipped to "
                         f"[{LOG_STD_MIN}, {LOG_STD_MAX}])")
    log_std = jnp.asarray(params["log_std"])
    lo = jnp.asarray(np.log(floor), log_std.dtype)
    return dict(params, log_std=jnp.maximum(log_std, lo)), jnp.sum(log_std < lo)


# ----------------------------------------------------------------------------------
# Gaussian policy helpers


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, x: jax.Array) -> jax.Array:
    """Log density of a diagonal Gaussian; mean, x f32 [..., A], log_std f32 [A] -> [...]."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z ** 2 - log_std - 0.5 * np.log(2 * np.pi), axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """Entropy of a diagonal Gaussian with log-std f32 [A] -> f32 []."""
    return jnp.sum(log_std + 0.5 * (1.0 + np.log(2 * np.pi)))


def gaussian_kl(mean_old, log_std_old, mean_new, log_std_new) -> jax.Array:
    """KL(old || new) of diagonal Gaussians, summed over the action dim -> [...]."""
    var_old = jnp.exp(2 * log_std_old)
    var_new = jnp.exp(2 * log_std_new)
    kl = log_std_new - log_std_old + (var_old + (mean_old - mean_new) ** 2) / (2 * var_new) - 0.5
    return jnp.sum(kl, axis=-1)


# ----------------------------------------------------------------------------------
# Factory


@dataclasses.dataclass(frozen=True)
class Networks:
    """Static description + pure functions of the actor-critic (not a pytree)."""
    module: ActorCritic
    observation_spec: Mapping[str, Any]
    action_size: int
    num_costs: int

    @property
    def has_lidar(self) -> bool:
        return self.module.has_lidar

    def init_carry(self, batch_shape: tuple = ()) -> dict:
        """Zero carry with leading dims ``batch_shape`` ({} without LiDAR)."""
        if not self.has_lidar:
            return {}
        return {"gru": jnp.zeros(tuple(batch_shape) + (self.module.gru_size,), jnp.float32)}

    def dummy_obs(self, lead: tuple = (1, 1)) -> dict:
        return {k: jnp.zeros(tuple(lead) + tuple(shape), dtype)
                for k, (shape, dtype) in self.observation_spec.items()}

    def init(self, key: jax.Array):
        """Initial parameters (a pytree of arrays)."""
        obs = self.dummy_obs((2, 1))
        return self.module.init(key, obs, self.init_carry((1,)), jnp.ones((2, 1)))["params"]

    def apply(self, params, obs, carry, first, critics: bool = True):
        """Sequence form, see :meth:`ActorCritic.__call__`."""
        return self.module.apply({"params": params}, obs, carry, first, critics)

    def apply_step(self, params, obs, carry, first, critics: bool = True):
        """One step: obs leaves [*batch, *shape], carry [*batch, G], first [*batch].

        Returns (out, carry) with out leaves of shape [*batch, ...] (log_std [A]).
        """
        obs_t = jax.tree.map(lambda x: x[None], dict(obs))
        out, carry = self.apply(params, obs_t, carry, jnp.asarray(first)[None], critics)
        out = {k: (v if k == "log_std" else v[0]) for k, v in out.items()}
        return out, carry


KERNEL_KNOBS = ("block_points", "block_frames", "bwd_block_frames", "num_warps", "num_stages",
                "bwd_num_warps", "bwd_num_stages")


def _kernel_knobs(knobs) -> tuple:
    """``agent.network.encoder_kernel`` (mapping of fused-kernel knobs; None or 0 values
    keep the kernel's default) -> sorted (name, int) pairs."""
    if not knobs:
        return ()
    items = dict(knobs.items() if hasattr(knobs, "items") else knobs)
    bad = sorted(set(items) - set(KERNEL_KNOBS))
    if bad:
        raise ValueError(f"agent.network.encoder_kernel: unknown knob(s) {bad}; known: "
                         f"{KERNEL_KNOBS}")
    return tuple(sorted((k, int(v)) for k, v in items.items() if v))


def make_networks(observation_spec: Mapping[str, Any], action_size: int, num_costs: int,
                  cfg: Mapping[str, Any]) -> Networks:
    """Build the actor-critic from an observation spec and ``config.agent.network``.

    The LiDAR branch exists iff ``"lidar"`` is in ``observation_spec``; the critics
    read ``"privileged"`` iff it is present. ``"proprio"`` is required.
    """
    if "proprio" not in observation_spec:
        raise ValueError(f"observation_spec needs a 'proprio' entry, got {list(observation_spec)}")
    spec = {k: (tuple(int(d) for d in s), jnp.dtype(t)) for k, (s, t) in observation_spec.items()}
    g = (lambda k, d: cfg.get(k, d)) if hasattr(cfg, "get") else (lambda k, d: d)
    if str(g("encoder_dtype", "float32")) not in ENCODER_DTYPES:
        raise ValueError(f"agent.network.encoder_dtype={g('encoder_dtype', None)!r}; choose "
                         f"one of {sorted(ENCODER_DTYPES)}")
    impl = str(g("encoder_impl", "xla"))
    if impl not in ENCODER_IMPLS:
        raise ValueError(f"agent.network.encoder_impl={impl!r}; choose one of {ENCODER_IMPLS}")
    if impl != "xla" and str(g("activation", "elu")) != "elu":
        raise ValueError(f"agent.network.encoder_impl={impl!r} needs activation 'elu', not "
                         f"{g('activation', None)!r}")
    module = ActorCritic(
        action_size=int(action_size), num_costs=int(num_costs),
        has_lidar="lidar" in spec, has_privileged="privileged" in spec,
        point_hidden=tuple(g("point_hidden", (64, 128))),
        lidar_embed=int(g("lidar_embed", 64)),
        gru_size=int(g("gru_size", 128)),
        actor_hidden=tuple(g("actor_hidden", (512, 256, 128))),
        critic_hidden=tuple(g("critic_hidden", (512, 256, 128))),
        activation=str(g("activation", "elu")),
        init_log_std=float(g("init_log_std", 0.0)),
        value_grad_to_perception=bool(g("value_grad_to_perception", True)),
        remat_encoder=bool(g("remat_encoder", False)),
        critic_proprio_frames=int(g("critic_proprio_frames", 0)),
        encoder_chunk=int(g("encoder_chunk", 1024)),
        encoder_dtype=str(g("encoder_dtype", "float32")),
        encoder_impl=impl,
        encoder_kernel=_kernel_knobs(g("encoder_kernel", None)),
    )
    return Networks(module=module, observation_spec=spec, action_size=int(action_size),
                    num_costs=int(num_costs))
