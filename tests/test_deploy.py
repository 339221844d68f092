"""eirm_jax.deploy.DeployedPolicy, the deployed step: the action of Trainer.act's test protocol
(deterministic, the shield over its candidates with the world model's monitor) from the
parameters' pytrees or two raveled vectors, compiled ahead of time; another observation shape is
refused by name."""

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
    raveled = DeployedPolicy(trainer, ts.params, mp, obs, nm, ravel=True)
    assert raveled.flat_params.ndim == raveled.flat_model.ndim == 1
    assert len(jax.tree.leaves(policy.arguments)) == len(jax.tree.leaves((ts.params, mp)))
    reference = jax.jit(lambda p, m, o, n, k: trainer.act(p, m, o, k, deterministic=True,
                                                          noise_model=n)[0])
    for i in range(3):
        k = jax.random.PRNGKey(i)
        want = np.asarray(reference(ts.params, mp, obs, nm, k))
        for step in (policy, raveled):
            got = np.asarray(step(obs, nm, k))
            assert got.shape == (2, 2)
            np.testing.assert_allclose(got, want, atol=1e-5)
    one = jax.tree.map(lambda x: x[:1], obs)
    with pytest.raises(ValueError, match=r"compiled for obs/image \(\(2, 3, 8, 10, 3\), 'uint8'\)"
                                         r".*; got obs/image \(\(1, 3, 8, 10, 3\), 'uint8'\)"):
        policy(one, nm, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="algo 'eirm' monitors with its world model"):
        DeployedPolicy(trainer, ts.params, None, obs, nm)


def test_shield_fallbacks_run_when_every_sampled_action_breaks_the_constraint(monkeypatch):
    """TrainConfig.shield_fallbacks="brake": the shield also weighs SHIELD_FALLBACKS' fixed
    actions, so that when the monitor rates every policy sample above epsilon (forced here) and
    a fallback within it, a fallback runs and the choice is feasible; without them the same
    monitor leaves the least risky sample, flagged infeasible. A bad name is refused by name."""
    import dataclasses

    import jax.numpy as jnp

    from eirm_jax.config import SHIELD_FALLBACKS, validate

    cfg, _ = resolve(TrainConfig(scene="office", algo="eirm", shield_fallbacks="brake", **SIZES),
                     "cpu")
    k = cfg.shield_candidates
    fallbacks = np.asarray(SHIELD_FALLBACKS["brake"], np.float32)
    for name in ("brake", "none"):
        trainer = Trainer(dataclasses.replace(cfg, shield_fallbacks=name))
        ts = jax.jit(trainer.init)(jax.random.PRNGKey(0))
        obs, nm = ts.env.obs, ts.env.info["noise_model"]
        original = trainer.report

        def risky_samples(*args, original=original):
            rep = original(*args)
            index = jnp.arange(rep.eirm.shape[-1])
            return rep.replace(eirm=jnp.broadcast_to(jnp.where(index < k, 0.9, 0.1),
                                                     rep.eirm.shape))

        monkeypatch.setattr(trainer, "report", risky_samples)
        action, _, info = trainer.act(ts.params, ts.model.params, obs, jax.random.PRNGKey(1),
                                      deterministic=True, noise_model=nm)
        action = np.asarray(action)
        is_fallback = np.any(np.all(np.abs(action[:, None] - fallbacks) < 1e-6, -1), -1)
        if name == "brake":
            assert is_fallback.all() and np.all(np.asarray(info["shield_infeasible"]) == 0)
        else:
            assert not is_fallback.any() and np.all(np.asarray(info["shield_infeasible"]) == 1)
        assert np.all(np.asarray(info["shield_override"]) == (1 if name == "brake" else 0))
    with pytest.raises(ValueError,
                       match="--shield-fallbacks='wall' is invalid; allowed: none, brake"):
        validate(dataclasses.replace(cfg, shield_fallbacks="wall"))
