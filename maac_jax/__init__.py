"""MAAC (Iqbal & Sha, 2019) in JAX: attention critic, multi-agent baseline, soft actor-critic."""
from maac_jax.config import MAACConfig, default_config
from maac_jax.train import TrainState, Trainer, make_train, seed_keys

__all__ = ["MAACConfig", "default_config", "TrainState", "Trainer", "make_train", "seed_keys"]
