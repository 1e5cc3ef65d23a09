"""The baselines the paper compares deep MPVIC with, on the same task envs: brax's own SAC
(``sac``) and PETS (``pets``)."""

from mpvic_jax.baselines.pets import PETSConfig, episode_transitions, train_pets
from mpvic_jax.baselines.sac import SACConfig, load_sac_policy, train_sac

__all__ = ["PETSConfig", "SACConfig", "episode_transitions", "load_sac_policy", "train_pets",
           "train_sac"]
