"""eirm_jax.deploy.DeployedPolicy, the deployed step: the action of Trainer.act's test protocol
(deterministic, the shield over its candidates with the world model's monitor) from two raveled
parameter vectors, compiled ahead of time; another observation shape is refused by name."""

import jax
import numpy as np
import pytest

from eirm_jax.config import TrainConfig, resolve
from eirm_jax.deploy import DeployedPolicy
from eirm_jax.trainer import Trainer

SIZES = dict(image_height=8, image_width=10, num_envs=2, buffer_size=64, batch_size=8,
             model_batch_size=8, latent_size=8, channels=(4, 4, 4), hidden_sizes=(16,),
             model_hidden=(16,), total_steps=64, eval_episodes=0, out="/tmp/eirm-test-deploy")


def test_deployed_step_acts_as_trainer_act_and_refuses_other_shapes():
    cfg, _ = resolve(TrainConfig(scene="office", algo="eirm", **SIZES), "cpu")
    trainer = Trainer(cfg)
    assert cfg.shield and trainer.model is not None
    ts = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    obs, nm = ts.env.obs, ts.env.info["noise_model"]
    mp = ts.model.params
    policy = DeployedPolicy(trainer, ts.params, mp, obs, nm)
    assert policy.flat_params.ndim == policy.flat_model.ndim == 1
    reference = jax.jit(lambda p, m, o, n, k: trainer.act(p, m, o, k, deterministic=True,
                                                          noise_model=n)[0])
    for i in range(3):
        k = jax.random.PRNGKey(i)
        got, want = np.asarray(policy(obs, nm, k)), np.asarray(reference(ts.params, mp, obs, nm, k))
        assert got.shape == (2, 2)
        np.testing.assert_allclose(got, want, atol=1e-5)
    one = jax.tree.map(lambda x: x[:1], obs)
    with pytest.raises(ValueError, match=r"compiled for obs/image \(\(2, 3, 8, 10, 3\), 'uint8'\)"
                                         r".*; got obs/image \(\(1, 3, 8, 10, 3\), 'uint8'\)"):
        policy(one, nm, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="algo 'eirm' monitors with its world model"):
        DeployedPolicy(trainer, ts.params, None, obs, nm)
