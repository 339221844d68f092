"""eirm_jax: EIRM-RL in JAX. Importing this package loads neither MuJoCo nor the envs."""
