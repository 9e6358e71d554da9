"""Learning side of shc: networks, losses (PPO / normalized P3O / PPO-Lagrangian),
the jitted learner and checkpoints.

``load_policy(checkpoint_dir) -> (policy_fn, params, init_carry)`` is the entry point
for evaluation, notebooks and export; ``make_train_step(env, cfg)`` builds training.
"""

from shc.agents.checkpoint import (CheckpointError, Checkpointer, export_policy, load_networks,
                                   load_policy)
from shc.agents.learner import TrainState, make_learner, make_train_step

__all__ = ["CheckpointError", "Checkpointer", "TrainState", "export_policy", "load_networks",
           "load_policy", "make_learner", "make_train_step"]
