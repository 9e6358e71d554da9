"""Running observation normalization (parallel Welford / Chan et al. mean-variance).

The normalizer state is a plain pytree (part of the training state and of every
checkpoint)::

    {key: {"mean": f32 [*shape], "var": f32 [*shape], "count": f32 []}}

for each normalized observation key (by default "proprio" and "privileged"; the
LiDAR points and mask are never normalized). Statistics are element-wise over the
observation shape (e.g. per (history frame, feature) of the proprio history).
"""

from __future__ import annotations

from typing import Mapping, Sequence

import jax
import jax.numpy as jnp


def init_normalizer(observation_spec: Mapping, keys: Sequence[str]) -> dict:
    """Identity statistics (mean 0, var 1, count 0) for ``keys`` present in the spec."""
    state = {}
    for k in keys:
        if k not in observation_spec:
            continue
        shape = tuple(observation_spec[k][0])
        state[k] = {"mean": jnp.zeros(shape, jnp.float32), "var": jnp.ones(shape, jnp.float32),
                    "count": jnp.zeros((), jnp.float32)}
    return state


def update_normalizer(state: dict, obs: Mapping, weights: jax.Array | None = None) -> dict:
    """Merge the statistics of a batch into the running statistics.

    Args:
      state: normalizer state (see module doc).
      obs: observation dict; ``obs[k]`` is f32 [*batch, *shape] for each key of ``state``.
      weights: optional f32 [*batch] 0/1 mask of the samples to include (a sample of
        weight 0 does not enter the statistics, even if it is not finite).
    Returns: the updated state (same structure).
    Raises ValueError if ``weights`` is not of the batch shape (no broadcasting).
    """
    new = {}
    for k, s in state.items():
        x = obs[k].astype(jnp.float32)
        nb_dims = x.ndim - s["mean"].ndim
        axes = tuple(range(nb_dims))
        if weights is None:
            w = jnp.ones(x.shape[:nb_dims], jnp.float32)
        else:
            if tuple(weights.shape) != tuple(x.shape[:nb_dims]):
                raise ValueError(f"normalizer weights of shape {tuple(weights.shape)} for "
                                 f"{k!r} of batch shape {tuple(x.shape[:nb_dims])}")
            w = weights.astype(jnp.float32)
            x = jnp.where(w.reshape(w.shape + (1,) * s["mean"].ndim) > 0, x, 0.0)
        wx = w.reshape(w.shape + (1,) * s["mean"].ndim)
        n_b = jnp.sum(w)
        safe_n = jnp.maximum(n_b, 1.0)
        mean_b = jnp.sum(x * wx, axis=axes) / safe_n
        var_b = jnp.sum(wx * (x - mean_b) ** 2, axis=axes) / safe_n
        n_a = s["count"]
        n = n_a + n_b
        frac_b = n_b / jnp.maximum(n, 1.0)
        delta = mean_b - s["mean"]
        mean = s["mean"] + delta * frac_b
        # var = (n_a var_a + n_b var_b)/n + delta^2 n_a n_b / n^2; a fresh state (n_a = 0)
        # takes the batch variance (not a mix with the initial 1.0).
        var = (1.0 - frac_b) * s["var"] + frac_b * var_b + delta ** 2 * frac_b * (1.0 - frac_b)
        keep = n_b > 0
        new[k] = {"mean": jnp.where(keep, mean, s["mean"]), "var": jnp.where(keep, var, s["var"]),
                  "count": n}
    return new


def normalize(state: dict, obs: Mapping, clip: float = 5.0, eps: float = 1e-6) -> dict:
    """Normalize the keys of ``obs`` that ``state`` has; other keys pass through unchanged.

    ``obs[k]`` may have any leading batch dims. With count 0 the statistics are the
    identity (mean 0, var 1), so the first rollout sees raw observations.
    """
    out = dict(obs)
    for k, s in state.items():
        if k not in obs:
            continue
        x = (obs[k].astype(jnp.float32) - s["mean"]) / jnp.sqrt(s["var"] + eps)
        out[k] = jnp.clip(x, -clip, clip) if clip and clip > 0 else x
    return out
