"""An adapter from :class:`shc.envs.nav.NavEnv` to Brax's ``Env``/``State`` API.

So that Brax's own wrappers and trainers (``brax.training.agents.ppo``, the
reference learner of the benchmarks) run the shc environment. The whole NavEnv
state travels as ``pipeline_state`` (Brax's AutoResetWrapper swaps it with the
first state of the episode, as it does for any Brax env); the observation is
the flattened concatenation of ``obs_keys``. Nothing in it is G1-specific: any env of
shc's protocol (``reset(params, key)``, ``step(params, state, action)``,
``observation_spec``, a state with ``obs`` / ``reward`` / ``done`` / ``metrics``) fits,
e.g. :class:`shc.envs.toy.ToyEnv`, on which the tests run Brax's wrappers.

Brax treats ``done`` as termination unless ``info['truncation']`` says
otherwise; its EpisodeWrapper sets that flag for its own time limit only (and
overwrites any the env sets). So give the env a longer ``episode_length`` than the
wrapper's, or its own time-outs arrive as terminations (``bench.run``'s Brax row
does); an episode that reaches the goal is a termination to Brax. Brax's
AutoResetWrapper puts back the first state of the episode, so each env keeps one
layout and one set of randomized physics for the whole run: a throughput
benchmark, not the shc training distribution.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs import base as brax_base

from shc.envs.nav import EnvParams, NavEnv


class BraxNavEnv(brax_base.Env):
    def __init__(self, env: NavEnv, params: EnvParams | None = None,
                 obs_keys: tuple[str, ...] = ("proprio",)):
        missing = [k for k in obs_keys if k not in env.observation_spec]
        if missing:
            raise ValueError(f"obs_keys {missing} not in the env's observation_spec "
                             f"{sorted(env.observation_spec)}")
        self.env = env
        self.params = env.default_params() if params is None else params
        self.obs_keys = tuple(obs_keys)

    def _flat(self, obs: dict) -> jax.Array:
        return jnp.concatenate([jnp.ravel(obs[k]).astype(jnp.float32) for k in self.obs_keys])

    def _wrap(self, s, info=None) -> brax_base.State:
        return brax_base.State(pipeline_state=s, obs=self._flat(s.obs), reward=s.reward,
                               done=s.done, metrics=dict(s.metrics),
                               info={} if info is None else info)

    def reset(self, rng: jax.Array) -> brax_base.State:
        return self._wrap(self.env.reset(self.params, rng))

    def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
        s = self.env.step(self.params, state.pipeline_state, action)
        return self._wrap(s, state.info)

    @property
    def observation_size(self) -> int:
        n = 0
        for k in self.obs_keys:
            shape, _ = self.env.observation_spec[k]
            size = 1
            for d in shape:
                size *= d
            n += size
        return n

    @property
    def action_size(self) -> int:
        return self.env.action_size

    @property
    def backend(self) -> str:
        return "mjx"
