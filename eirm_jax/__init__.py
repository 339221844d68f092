"""eirm_jax: EIRM-RL in JAX.

The integrity monitor is a library in itself::

    from eirm_jax import integrity            # k_conf, bias_variance, ..., eirm_risk, monitor
    from eirm_jax import EnsembleWorldModel   # the vmapped world-model ensemble

Importing this package loads neither MuJoCo nor the environments (`envs`); the training system
(`eirm_jax.train`) does.
"""

from eirm_jax.integrity import (
    K_CONF_95,
    RISK_FORMS,
    IntegrityReport,
    bias_variance,
    dual_update,
    eirm_risk,
    epistemic_variance,
    integrity_risk_probability,
    k_conf,
    monitor,
    noise_variance,
    protection_level,
    shield,
)
from eirm_jax.world_model import (
    EnsembleWorldModel,
    Normalizer,
    Prediction,
    WorldModelBatch,
    WorldModelConfig,
    WorldModelParams,
    WorldModelTrainState,
)

__all__ = [
    "EnsembleWorldModel", "IntegrityReport", "K_CONF_95", "Normalizer", "Prediction",
    "RISK_FORMS", "WorldModelBatch", "WorldModelConfig", "WorldModelParams",
    "WorldModelTrainState", "bias_variance", "dual_update", "eirm_risk", "epistemic_variance",
    "integrity_risk_probability", "k_conf", "monitor", "noise_variance",
    "protection_level", "shield",
]
