"""Synthetic transitions (eq. 18) from hand-made real buffers: a source whose real step ended the
episode yields only transitions the model also ends, and success is judged on the true distance,
not on the noisy one."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eirm_jax.config import TrainConfig, resolve
from eirm_jax.trainer import Trainer

SIZES = dict(image_height=8, image_width=10, num_envs=4, buffer_size=64, virtual_buffer_size=256,
             rollout_batch=64, batch_size=8, model_batch_size=8, latent_size=8, channels=(4, 4, 4),
             hidden_sizes=(16,), model_hidden=(16,), total_steps=64, iterations_per_chunk=2,
             eval_episodes=0, out="/tmp/eirm-test-rollouts")


@pytest.fixture(scope="module")
def setup():
    # with --model-latent, so that one compiled trainer also serves the latent test below, and
    # half of each batch synthetic (mbpo's default tenth is one sample of this tiny batch)
    cfg, _ = resolve(TrainConfig(scene="office", algo="mbpo", noise="high", model_latent=True,
                                 real_ratio=0.5, **SIZES), "cpu")
    trainer = Trainer(cfg)
    assert trainer.n_virtual > 0
    ts = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    return trainer, ts, jax.jit(trainer._rollouts)


def _fill(ts, noisy_distance, true_distance, terminal):
    """Every row valid, one episode per env, the given goal distances and terminal flags."""
    real = ts.real
    t, e = real.valid.shape
    state = real.state.at[..., 0].set(noisy_distance)
    true_state = real.true_state.at[..., 0].set(true_distance)
    return ts.replace(real=real.replace(
        state=state, true_state=true_state, valid=jnp.ones((t, e)),
        terminal=jnp.full((t, e), float(terminal)),
        episode_step=jnp.broadcast_to(jnp.arange(t, dtype=jnp.int32)[:, None], (t, e)),
        time=jnp.arange(t, dtype=jnp.int32), cursor=jnp.int32(0), count=jnp.int32(t)))


def _written(trainer, virtual):
    n = trainer.config.rollout_batch * trainer.config.rollout_horizon // trainer.groups
    take = lambda x: np.asarray(x[:, :n]).reshape(-1)  # noqa: E731
    return take(virtual.time) >= 0, take(virtual.terminal), take(virtual.collision)


def test_ended_sources_keep_only_model_terminated_steps(setup):
    trainer, ts, rollouts = setup
    usable, terminal, _ = _written(trainer, rollouts(_fill(ts, 0.5, 0.5, 1), jax.random.PRNGKey(1)))
    assert 0 < usable.sum() < usable.size  # the untrained model ends some steps, not all
    assert np.all(terminal[usable] == 1)  # none bootstraps from the source's terminal frame
    usable, _, _ = _written(trainer, rollouts(_fill(ts, 0.5, 0.5, 0), jax.random.PRNGKey(1)))
    assert usable.all()  # live sources: every step is kept


def test_success_is_judged_on_the_true_distance(setup):
    trainer, ts, rollouts = setup
    key = jax.random.PRNGKey(2)
    # the model sees the same noisy state (at the goal) in both buffers, so it predicts the same
    # steps; only the true distance differs (at the goal / 0.9 d_max from it)
    _, terminal, collision = _written(trainer, rollouts(_fill(ts, 0.0, 0.0, 0), key))
    at_goal = (terminal == 1) & (collision == 0)
    _, terminal, collision = _written(trainer, rollouts(_fill(ts, 0.0, 0.9, 0), key))
    far = (terminal == 1) & (collision == 0)
    assert at_goal.sum() > 0
    assert np.all(at_goal[far])  # a success far away is one at the goal too ...
    assert far.sum() < at_goal.sum()  # ... but the noise alone no longer hands it out


def test_latent_model_rollouts_carry_a_next_latent_to_the_batch(setup):
    """--model-latent: the virtual buffer holds the model's next latent, the actor-critic batch
    carries it for its synthetic samples (zeros for the real ones), the critic's loss reads it,
    and a model without it leaves the field out."""
    import dataclasses

    trainer, ts, rollouts = setup
    cfg = trainer.config
    assert ts.virtual.next_latent.shape[-1] == cfg.latent_size
    ts = _fill(ts, 0.5, 0.5, 0)
    ts = ts.replace(virtual=rollouts(ts, jax.random.PRNGKey(1)))
    n = cfg.rollout_batch * cfg.rollout_horizon // trainer.groups
    written = np.asarray(ts.virtual.next_latent[:, :n])
    assert np.all(np.abs(written) <= 1) and np.abs(written).sum() > 0  # predicted, in (-1, 1)
    batch = jax.jit(trainer._sample_batch)(ts, jax.random.PRNGKey(2))
    virtual = np.asarray(batch.virtual) > 0
    assert virtual.any() and (~virtual).any()
    assert np.all(np.asarray(batch.next_latent)[~virtual] == 0)
    # the update bootstraps the synthetic samples from it: a changed prediction changes the
    # critic's loss (the real samples' targets do not read it)
    update = jax.jit(trainer._update)
    key = jax.random.PRNGKey(3)
    base = update(ts, key)[1]["loss/critic"]
    moved = ts.replace(virtual=ts.virtual.replace(next_latent=-ts.virtual.next_latent))
    assert np.isfinite(float(base)) and float(update(moved, key)[1]["loss/critic"]) != float(base)
    plain = Trainer(dataclasses.replace(cfg, model_latent=False))
    assert jax.eval_shape(plain.init, jax.random.PRNGKey(0)).virtual.next_latent is None


def test_flat_optimizer_updates_as_the_plain_one(setup):
    """--flat-optimizer (optax.flatten around each Adam): the optimiser states are one vector
    each, and one update from the same state moves every parameter as the per-array Adam does."""
    import dataclasses

    trainer, ts, rollouts = setup
    flat = Trainer(dataclasses.replace(trainer.config, flat_optimizer=True))
    ts = _fill(ts, 0.5, 0.5, 0)
    ts = ts.replace(virtual=rollouts(ts, jax.random.PRNGKey(1)))
    fs = jax.jit(flat.init)(jax.random.PRNGKey(0)).replace(real=ts.real, virtual=ts.virtual,
                                                           model=ts.model)
    leaves = lambda t: jax.tree.leaves(t)  # noqa: E731
    assert len(leaves(fs.critic_opt)) < len(leaves(ts.critic_opt)) / 4  # flat vectors, not trees
    key = jax.random.PRNGKey(3)
    plain_ts, plain_m = jax.jit(trainer._update)(ts, key)
    flat_ts, flat_m = jax.jit(flat._update)(fs, key)
    assert float(flat_m["loss/critic"]) == pytest.approx(float(plain_m["loss/critic"]), rel=1e-6)
    moved = [np.abs(np.asarray(a) - np.asarray(b)).max()
             for a, b in zip(leaves(plain_ts.params), leaves(ts.params))]
    assert max(moved) > 1e-4  # the update moved the parameters ...
    for a, b in zip(leaves(flat_ts.params), leaves(plain_ts.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)  # ... alike
