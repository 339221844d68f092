"""Each loss against a hand-computed value on a tiny batch."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eirm_jax import losses


def test_soft_td_target():
    y = losses.soft_td_target(jnp.array([1.0, 1.0]), jnp.array([0.0, 1.0]), jnp.array([2.0, 2.0]),
                              jnp.array([-1.0, -1.0]), 0.5, 0.9)
    # 1 + 0.9 * (2 - 0.5 * -1) = 3.25; a terminal transition does not bootstrap
    np.testing.assert_allclose(y, [3.25, 1.0])


def test_cost_td_target():
    y = losses.cost_td_target(jnp.array([0.3, 0.3]), jnp.array([0.0, 1.0]), jnp.array([2.0, 2.0]),
                              0.5)
    np.testing.assert_allclose(y, [1.3, 0.3])
    # a collision is an absorbing unsafe state: risk 1 for ever, 0.5 * 1 / (1 - 0.5) = 1 more
    y = losses.cost_td_target(jnp.array([0.3, 0.3]), jnp.array([1.0, 1.0]), jnp.array([2.0, 2.0]),
                              0.5, failure=jnp.array([1.0, 0.0]))
    np.testing.assert_allclose(y, [1.3, 0.3])
    # so crashing never costs less than surviving: with per-step risks in [0, 1] a surviving
    # state's discounted risk is at most 1 / (1 - gamma), and the crash's tail is that bound
    gamma = 0.99
    rng = np.random.default_rng(0)
    risk = rng.random(1000)
    survive_q = rng.random(1000) / (1 - gamma)  # any attainable Q_c of the next state
    crash = losses.cost_td_target(risk, jnp.ones(1000), 0.0, gamma, failure=jnp.ones(1000))
    survive = losses.cost_td_target(risk, jnp.zeros(1000), survive_q, gamma)
    assert np.all(np.asarray(crash) >= np.asarray(survive) - 1e-4)


def test_n_step_targets():
    """n-step forms: the bootstrap (and the crash tail) start gamma ** steps later; steps = 1 is
    the one-step target."""
    r, q = jnp.array([2.0, 2.0]), jnp.array([10.0, 10.0])
    y = losses.soft_td_target(r, jnp.zeros(2), q, jnp.zeros(2), 0.1, 0.9, jnp.array([1.0, 3.0]))
    np.testing.assert_allclose(y, [2 + 0.9 * 10, 2 + 0.9 ** 3 * 10], rtol=1e-6)
    y = losses.cost_td_target(jnp.array([0.5, 0.5]), jnp.array([0.0, 1.0]), q, 0.5,
                              failure=jnp.array([0.0, 1.0]), steps=jnp.array([2.0, 2.0]))
    np.testing.assert_allclose(y, [0.5 + 0.25 * 10, 0.5 + 0.25 * 1 / 0.5], rtol=1e-6)


def test_critic_loss_masks_and_sums_twins():
    q = jnp.array([[1.0, 2.0, 9.0], [0.0, 2.0, 9.0]])  # (2 twins, 3 samples)
    target = jnp.array([1.0, 1.0, 0.0])
    mask = jnp.array([1.0, 1.0, 0.0])  # the third sample weighs nothing
    # sample 0: 0.5 * (0 + 1) = 0.5; sample 1: 0.5 * (1 + 1) = 1.0; mean = 0.75
    assert float(losses.critic_loss(q, target, mask)) == pytest.approx(0.75)
    # no gradient through the target
    g = jax.grad(lambda t: losses.critic_loss(q, t, mask))(target)
    assert np.all(np.asarray(g) == 0)


def test_actor_loss():
    logp = jnp.array([-1.0, -2.0])
    q = jnp.array([3.0, 1.0])
    qc = jnp.array([0.5, 0.1])
    # mean(0.2 * logp - q + 2 * qc) = mean([-0.2 - 3 + 1, -0.4 - 1 + 0.2]) = mean([-2.2, -1.2])
    assert float(losses.actor_loss(logp, q, qc, 0.2, 2.0, jnp.ones(2))) == pytest.approx(-1.7)
    # beta pushes the policy away from costly actions: d loss / d qc = beta / B
    g = jax.grad(lambda c: losses.actor_loss(logp, q, c, 0.2, 2.0, jnp.ones(2)))(qc)
    np.testing.assert_allclose(g, [1.0, 1.0])


def test_alpha_loss_direction():
    target_entropy = -2.0
    # entropy too low (log pi = 1 > -H_target... i.e. log pi + H_target > 0): alpha must grow
    g = jax.grad(losses.alpha_loss)(jnp.log(0.1), jnp.array([3.0]), target_entropy, jnp.ones(1))
    assert float(g) < 0  # gradient descent raises log_alpha
    g = jax.grad(losses.alpha_loss)(jnp.log(0.1), jnp.array([1.0]), target_entropy, jnp.ones(1))
    assert float(g) > 0
    # value: -alpha * (log pi + H_target) = -0.1 * (3 - 2)
    assert float(losses.alpha_loss(jnp.log(0.1), jnp.array([3.0]), target_entropy,
                                   jnp.ones(1))) == pytest.approx(-0.1, rel=1e-5)


def test_critic_ensemble_is_three_independent_mlps():
    """The fused critics (networks.CriticEnsemble): each member is the Table II MLP on
    [features, action] with its own weights (a NumPy reference per member), its output reads
    no other member's weights, and the first two members alone are the twin pair (the shield)."""
    import jax
    from eirm_jax.networks import COST_MEMBER, REWARD_MEMBERS, CriticEnsemble, apply_members

    net = CriticEnsemble((16, 8))
    feats = np.random.default_rng(0).normal(size=(5, 6)).astype(np.float32)
    action = np.random.default_rng(1).uniform(-1, 1, size=(5, 2)).astype(np.float32)
    params = net.init(jax.random.PRNGKey(0), feats, action)
    out = np.asarray(net.apply(params, feats, action))
    assert out.shape == (3, 5)

    def reference(m):
        x = np.concatenate([feats, action], -1)
        for i in range(3):
            x = x @ np.asarray(params["params"][f"kernel_{i}"][m]) + np.asarray(
                params["params"][f"bias_{i}"][m])
            x = np.where(x > 0, x, 0.01 * x) if i < 2 else x
        return x[:, 0]

    for m in range(3):
        np.testing.assert_allclose(out[m], reference(m), rtol=1e-5, atol=1e-5)
    # distinct initial weights per member
    k0 = np.asarray(params["params"]["kernel_0"])
    assert not np.allclose(k0[0], k0[1]) and not np.allclose(k0[0], k0[2])
    # nn.Dense's initial scale per member (lecun normal over the input size, 8 inputs)
    assert 0.5 < k0.std() * np.sqrt(8) < 1.5
    # the cost member's gradient touches only its own weights
    grads = jax.grad(lambda p: net.apply(p, feats, action)[COST_MEMBER].sum())(params)
    for leaf in jax.tree.leaves(grads):
        assert np.all(np.asarray(leaf)[REWARD_MEMBERS] == 0) and np.any(np.asarray(leaf)[2] != 0)
    twins = np.asarray(apply_members(net, params, REWARD_MEMBERS, feats, action))
    np.testing.assert_allclose(twins, out[:2], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(apply_members(net, params, COST_MEMBER, feats, action)),
                               out[2:], rtol=1e-6)
