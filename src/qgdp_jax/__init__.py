"""qgdp-jax: Quantile-Guided Diffusion Policy (qGDP) for offline RL in pure-functional JAX."""

from qgdp_jax.agent import (ActorBatch, ActorState, Agent, AgentState, CriticState, make_agent,
                            make_seeds_train, make_train)
from qgdp_jax.config import ConfigError, QGDPConfig
from qgdp_jax.critic import expectile_loss
from qgdp_jax.data import DataError, Dataset, make_dataset, normalize_rewards, sample_batch
from qgdp_jax.diffusion import make_schedule, vp_betas
from qgdp_jax.labels import exceed_counts, geq_labels, quantile_labels
from qgdp_jax.quantile import pinball_loss, quantile_levels
from qgdp_jax.sampler import cfg_eps, sample_actions

__version__ = "0.1.0"

__all__ = [
    "ActorBatch", "ActorState", "Agent", "AgentState", "ConfigError", "CriticState", "DataError",
    "Dataset", "QGDPConfig", "cfg_eps", "exceed_counts", "expectile_loss", "geq_labels",
    "make_agent", "make_dataset", "make_schedule", "make_seeds_train", "make_train",
    "normalize_rewards", "pinball_loss", "quantile_labels", "quantile_levels", "sample_actions",
    "sample_batch", "vp_betas",
]
