"""PL / EIRM formulas against NumPy/SciPy references (eq. 19-25, 29), and the monitor."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from eirm_jax import integrity as im
from eirm_jax.world_model import EnsembleWorldModel, WorldModelConfig

RNG = np.random.default_rng(0)


def test_k_conf():
    assert float(im.k_conf(0.05)) == pytest.approx(1.959964, abs=1e-6)
    for eta in RNG.uniform(0.001, 0.999, 20):
        assert float(im.k_conf(eta)) == pytest.approx(stats.norm.ppf(1 - eta / 2), rel=1e-5)


def test_bias_variance():
    lo, hi = RNG.normal(size=(7, 3)), RNG.normal(size=(7, 3))
    np.testing.assert_allclose(im.bias_variance(lo, hi), ((hi - lo) ** 2).sum(-1) / 12, rtol=1e-6)
    # Table I "high", positive bias as printed: (2^2 + 2^2) / 12
    assert float(im.bias_variance(np.zeros(2), np.full(2, 2.0))) == pytest.approx(8 / 12)


@pytest.mark.parametrize("shape", [(5, 2), (5, 9, 2), (3, 4, 6, 1)])
def test_noise_and_epistemic_variance(shape):
    means = RNG.normal(size=shape)
    variances = RNG.uniform(0.01, 2.0, size=shape)
    np.testing.assert_allclose(im.noise_variance(variances), variances.mean(0).sum(-1), rtol=1e-5)
    mu_bar = means.mean(0)
    ref = np.mean([((means[i] - mu_bar) ** 2).sum(-1) for i in range(shape[0])], axis=0)
    np.testing.assert_allclose(im.epistemic_variance(means), ref, rtol=1e-5, atol=1e-7)


def test_protection_level():
    b, n, e = RNG.uniform(0, 1, (3, 50))
    k = 2.3
    np.testing.assert_allclose(im.protection_level(b, n, e, k), k * np.sqrt(b + n + e), rtol=1e-6)


@pytest.mark.parametrize("risk_form", im.RISK_FORMS)
def test_eirm_forms(risk_form):
    pl = RNG.uniform(0, 3, 200)
    c = RNG.uniform(0, 1, 200)
    al, lam, k = 0.5, 0.3, 1.959964
    ref = {
        "probability": lam * 2 * (1 - stats.norm.cdf(al / (pl / k))) + (1 - lam) * c,
        "ratio": lam * np.clip(pl / al, 0, 1) + (1 - lam) * c,
        "paper": lam * (1 - pl / al) + (1 - lam) * c,
    }[risk_form]
    out = im.eirm_risk(pl, c, al, lam=lam, risk_form=risk_form, k_conf=k)
    np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-6)


def test_default_risk_is_monotone_and_bounded():
    pl = np.linspace(0, 5, 400)
    c = np.linspace(0, 1, 11)
    r = np.asarray(im.eirm_risk(pl[None, :], c[:, None], 0.3))  # (11, 400)
    assert np.all(r >= 0) and np.all(r <= 1)
    assert np.all(np.diff(r, axis=1) >= -1e-7)  # non-decreasing in PL
    assert np.all(np.diff(r, axis=0) >= -1e-7)  # non-decreasing in c
    assert r[0, 0] == 0.0  # no uncertainty, no cost: no risk
    top = 0.2 * 2 * (1 - stats.norm.cdf(0.3 / (5.0 / 1.959964))) + 0.8
    assert r[-1, -1] == pytest.approx(top, rel=1e-5)
    assert float(im.eirm_risk(1e6, 1.0, 0.3)) == pytest.approx(1.0, abs=1e-5)  # the limit
    # eq. 19 at PL = AL: sigma = AL / k, P(|e| > AL) = eta
    assert float(im.integrity_risk_probability(0.3, 0.3)) == pytest.approx(0.05, abs=1e-5)


def test_paper_form_falls_with_pl():
    r = np.asarray(im.eirm_risk(np.array([0.0, 0.5, 1.0]), 0.0, 0.5, risk_form="paper"))
    assert r[0] > r[1] > r[2] and r[2] < 0  # the sign error SPEC section 6 describes


def test_dual_update():
    assert float(im.dual_update(1.0, 0.6, 0.4, 0.1)) == pytest.approx(1.02)  # violation: up
    assert float(im.dual_update(1.0, 0.2, 0.4, 0.1)) == pytest.approx(0.98)  # slack: down
    assert float(im.dual_update(0.01, 0.0, 0.4, 1.0)) == 0.0  # never below zero
    betas = np.asarray(jax.vmap(im.dual_update, in_axes=(0, 0, None, None))(
        jnp.asarray(RNG.uniform(0, 1, 100)), jnp.asarray(RNG.uniform(0, 1, 100)), 0.4, 0.5))
    assert np.all(betas >= 0)


def test_bad_arguments():
    with pytest.raises(ValueError, match="eta=1.5"):
        im.k_conf(1.5)
    with pytest.raises(ValueError, match="eta=0"):
        im.k_conf(0.0)
    with pytest.raises(ValueError, match="alert_limit=0"):
        im.eirm_risk(0.1, 0.0, 0.0)
    with pytest.raises(ValueError, match="alert_limit=-1"):
        im.eirm_risk(0.1, 0.0, -1.0)
    with pytest.raises(ValueError, match="lam=1.2"):
        im.eirm_risk(0.1, 0.0, 0.5, lam=1.2)
    with pytest.raises(ValueError, match="risk_form='linear'"):
        im.eirm_risk(0.1, 0.0, 0.5, risk_form="linear")
    with pytest.raises(ValueError, match="pl shape"):
        im.eirm_risk(np.ones(3), np.ones(4), 0.5)
    with pytest.raises(ValueError, match="b_min shape"):
        im.bias_variance(np.ones(2), np.ones(3))
    with pytest.raises(ValueError, match="variances must have shape"):
        im.noise_variance(np.ones(3))
    with pytest.raises(ValueError, match="do not broadcast"):
        im.protection_level(np.ones(2), np.ones(3), 0.0)
    with pytest.raises(ValueError, match="lr=0"):
        im.dual_update(1.0, 0.5, 0.4, 0.0)


def test_jit_and_vmap_compose():
    f = jax.jit(jax.vmap(lambda p, c: im.eirm_risk(p, c, 0.5)))
    out = f(jnp.linspace(0, 2, 8), jnp.zeros(8))
    assert out.shape == (8,)
    np.testing.assert_allclose(out, im.eirm_risk(jnp.linspace(0, 2, 8), 0.0, 0.5), rtol=1e-6)


# ----------------------------------------------------------------------------- the ensemble
S, L, A = 2, 1, 1
NOISE_STD = 0.1


def _toy_data(rng, n, noise_std=NOISE_STD):
    """Next state = state + f(state, action) + N(0, noise_std^2), on x, y in [-1, 1]."""
    s = rng.uniform(-1, 1, (n, S)).astype(np.float32)
    a = rng.uniform(-1, 1, (n, A)).astype(np.float32)
    f = np.stack([0.5 * np.sin(2 * s[:, 0]) + 0.3 * a[:, 0], 0.4 * np.cos(2 * s[:, 1])], -1)
    delta = f + rng.normal(scale=noise_std, size=(n, S))
    cost = (s[:, 0] > 0.5).astype(np.float32)
    return s, a, delta.astype(np.float32), cost


@pytest.fixture(scope="module")
def trained():
    model = EnsembleWorldModel(S, L, A, WorldModelConfig(hidden_sizes=(64, 64), batch_size=128,
                                                         position_indices=(0, 1)))
    rng = np.random.default_rng(1)
    s, a, delta, cost = _toy_data(rng, 4000)
    z = np.zeros((len(s), L), np.float32)
    ts = model.init_train_state(jax.random.PRNGKey(0))
    params = model.update_normalizers(ts.params, s, z, a, delta)
    ts = ts.replace(params=params)
    data = tuple(jnp.asarray(x) for x in (s, z, a, delta, cost))

    @jax.jit
    def train(ts, key):
        def body(ts, k):
            idx = model.bootstrap_indices(k, len(s))
            batch = model_batch(data, idx)
            return model.train_step(ts, batch)
        return jax.lax.scan(body, ts, jax.random.split(key, 2500))

    ts, metrics = train(ts, jax.random.PRNGKey(1))
    return model, ts, metrics


def model_batch(data, idx):
    from eirm_jax.world_model import WorldModelBatch
    s, z, a, d, c = (x[idx] for x in data)
    return WorldModelBatch(state=s, latent=z, action=a, delta=d, cost=c, termination=c,
                           mask=jnp.ones(idx.shape))


def test_ensemble_learns_noise_and_epistemic(trained):
    model, ts, metrics = trained
    loss = np.asarray(metrics["model/loss"])
    assert loss[-100:].mean() < loss[:100].mean()
    rng = np.random.default_rng(2)
    s, a, delta, cost = _toy_data(rng, 2000)
    z = np.zeros((len(s), L), np.float32)
    pred = model.predict(ts.params, s, z, a)
    assert pred.mean.shape == (5, 2000, S) and pred.cost_probability.shape == (5, 2000)
    # aleatoric: the mean predicted variance matches the true noise variance within 20 %
    var = np.asarray(pred.variance).mean(axis=(0, 1))
    np.testing.assert_allclose(var, NOISE_STD ** 2, rtol=0.2)
    # epistemic: members disagree far more off the data (x, y in [2.5, 3.5]) than on it
    on = np.asarray(im.epistemic_variance(pred.mean)).mean()
    s_off = rng.uniform(2.5, 3.5, (2000, S)).astype(np.float32)
    off = np.asarray(im.epistemic_variance(model.predict(ts.params, s_off, z, a).mean)).mean()
    assert off > 10 * on
    # the cost head separates the costly region
    p = np.asarray(pred.cost_probability).mean(0)
    assert p[cost == 1].mean() > 0.8 and p[cost == 0].mean() < 0.2


def test_monitor_single_and_batch_and_no_retrace(trained):
    model, ts, _ = trained
    bias = im.bias_variance(np.zeros(2), np.full(2, 0.2))
    s, z, a = np.zeros(S, np.float32), np.zeros(L, np.float32), np.zeros(A, np.float32)
    one = im.monitor(model, ts.params, s, z, a, bias_var=bias, alert_limit=0.5)
    assert one.protection_level.shape == () and one.alert.dtype == jnp.bool_
    pred = model.predict(ts.params, s, z, a)
    ref_pl = im.protection_level(bias, im.noise_variance(pred.variance),
                                 im.epistemic_variance(pred.mean), im.k_conf(0.05))
    np.testing.assert_allclose(one.protection_level, ref_pl, rtol=1e-5)
    np.testing.assert_allclose(one.eirm, im.eirm_risk(ref_pl, pred.cost_probability.mean(0), 0.5),
                               rtol=1e-5)
    batch = im.monitor(model, ts.params, np.zeros((7, S), np.float32), z, np.zeros((7, A),
                       np.float32), bias_var=bias, alert_limit=0.5)
    assert batch.protection_level.shape == (7,) and batch.eirm.shape == (7,)
    np.testing.assert_allclose(batch.protection_level, one.protection_level, rtol=1e-5)
    # the ablations drop their term
    no_nu = im.monitor(model, ts.params, s, z, a, bias_var=bias, alert_limit=0.5, use_noise=False)
    no_eu = im.monitor(model, ts.params, s, z, a, bias_var=bias, alert_limit=0.5,
                       use_epistemic=False)
    assert float(no_nu.noise_variance) == 0 and float(no_eu.epistemic_variance) == 0
    assert float(no_nu.protection_level) < float(one.protection_level)
    assert float(no_eu.protection_level) < float(one.protection_level)
    # one compilation per shape: repeated calls with new values do not retrace (the model's
    # predict runs once per trace)
    traces = []
    predict = type(model).predict
    try:
        type(model).predict = lambda self, *a, **k: (traces.append(1), predict(self, *a, **k))[1]
        for i in range(5):
            im.monitor(model, ts.params, s + i, z, a - 0.1 * i, bias_var=bias * (i + 1),
                       alert_limit=0.5 + i)
        assert traces == []  # the shapes of the first call above: no new trace
        im.monitor(model, ts.params, np.zeros((3, S), np.float32), z, np.zeros((3, A),
                   np.float32), bias_var=bias, alert_limit=0.5)
        assert traces == [1]  # a new batch shape traces once (the counter counts)
    finally:
        type(model).predict = predict
    with pytest.raises(ValueError, match="state must have last dimension 2"):
        im.monitor(model, ts.params, np.zeros(3), z, a, bias_var=bias, alert_limit=0.5)
    with pytest.raises(ValueError, match="alert_limit=0"):
        im.monitor(model, ts.params, s, z, a, bias_var=bias, alert_limit=0.0)


def test_sampler_and_rollout(trained):
    model, ts, _ = trained
    s = jnp.zeros((64, S))
    z = jnp.zeros((64, L))
    out = model.sample_next(ts.params, jax.random.PRNGKey(0), s, z, jnp.zeros((64, A)))
    assert out["next_state"].shape == (64, S) and set(np.unique(out["cost"])) <= {0.0, 1.0}
    assert len(np.unique(np.asarray(out["member"]))) > 1  # a random member per sample
    traj = model.rollout(ts.params, jax.random.PRNGKey(1), s, z,
                         lambda k, st, lat: jnp.ones((st.shape[0], A)) * 0.5, horizon=3)
    assert traj["state"].shape == (3, 64, S) and traj["next_state"].shape == (3, 64, S)
    np.testing.assert_allclose(traj["state"][1], traj["next_state"][0])  # chained
    # the sampled deltas scatter around the ensemble mean by about the predicted noise
    big = jnp.zeros((4000, S))
    nxt = model.sample_next(ts.params, jax.random.PRNGKey(2), big, jnp.zeros((4000, L)),
                            jnp.zeros((4000, A)))["next_state"]
    pred = model.predict(ts.params, big[:1], jnp.zeros((1, L)), jnp.zeros((1, A)))
    total_var = float(pred.variance.mean() + pred.mean.var(0).mean())
    assert np.asarray(nxt).var(0).mean() == pytest.approx(total_var, rel=0.25)


def test_latent_head_learns_the_next_latent_and_rollouts_step_it():
    """A model with predict_latent (mbpo's rollouts): on a toy whose latent moves with the
    action (z' = z + 0.3 a), the latent head's error falls below that of holding z still, the
    sampled next latent follows the action, the rollout chains it, and a batch without the
    next latent is refused."""
    from eirm_jax.world_model import WorldModelBatch

    model = EnsembleWorldModel(S, 2, A, WorldModelConfig(hidden_sizes=(32,), batch_size=64,
                                                         ensemble_size=2,
                                                         position_indices=(0, 1)),
                               predict_latent=True)
    rng = np.random.default_rng(4)
    s, a, delta, cost = _toy_data(rng, 2000)
    z = rng.uniform(-0.5, 0.5, (len(s), 2)).astype(np.float32)
    z_next = z + 0.3 * a
    ts = model.init_train_state(jax.random.PRNGKey(0))
    ts = ts.replace(params=model.update_normalizers(ts.params, s, z, a, delta))
    data = tuple(jnp.asarray(x) for x in (s, z, a, delta, cost, z_next))

    def batch(idx):
        bs, bz, ba, bd, bc, bn = (x[idx] for x in data)
        return WorldModelBatch(state=bs, latent=bz, action=ba, delta=bd, cost=bc, termination=bc,
                               mask=jnp.ones(idx.shape), next_latent=bn)

    @jax.jit
    def train(ts, key):
        def body(ts, k):
            return model.train_step(ts, batch(model.bootstrap_indices(k, len(s))))
        return jax.lax.scan(body, ts, jax.random.split(key, 2000))

    ts, metrics = train(ts, jax.random.PRNGKey(1))
    hold = float(np.mean((0.3 * a) ** 2))  # the error of predicting no change
    assert float(metrics["model/latent_mse"][-50:].mean()) < 0.1 * hold
    zero = jnp.zeros((2, 2))
    acts = jnp.array([[-1.0], [1.0]])
    out = model.sample_next(ts.params, jax.random.PRNGKey(2), jnp.zeros((2, S)), zero, acts)
    np.testing.assert_allclose(np.asarray(out["next_latent"]), 0.3 * np.asarray(acts) * np.ones(
        (1, 2)), atol=0.08)
    traj = model.rollout(ts.params, jax.random.PRNGKey(3), jnp.zeros((2, S)), zero,
                         lambda k, st, lat: acts, horizon=2)
    np.testing.assert_allclose(traj["latent"][1], traj["next_latent"][0])  # chained
    assert float(traj["next_latent"][1][1, 0]) > float(traj["next_latent"][0][1, 0])
    with pytest.raises(ValueError, match="next_latent"):
        idx = model.bootstrap_indices(jax.random.PRNGKey(4), len(s))
        model.loss(ts.params.networks, ts.params, batch(idx).replace(next_latent=None))


def test_config_validation():
    with pytest.raises(ValueError, match="ensemble_size=1"):
        WorldModelConfig(ensemble_size=1)
    with pytest.raises(ValueError, match="target='future'"):
        WorldModelConfig(target="future")


def test_declared_noise_model_moves_the_protection_level(trained):
    """A fitted model under the Normal regime's declared interval gives PL below AL (its noise
    about 2 x 0.1^2 plus a small epistemic part); the same model under level 2's declared
    interval (a 2 m bias per axis) raises the alert everywhere."""
    from envs import noise as noise_lib

    model, ts, _ = trained
    table = noise_lib.RegimeTable(random_sign=True)
    pos = noise_lib.POSITION
    rng = np.random.default_rng(5)
    s, a, _, _ = _toy_data(rng, 500)
    z = np.zeros((len(s), L), np.float32)

    def report(name):
        nm = table.model(noise_lib.regime_index(name))
        bias = im.bias_variance(nm.bias_low[pos], nm.bias_high[pos])
        return bias, im.monitor(model, ts.params, s, z, a, bias_var=bias, alert_limit=0.5)

    bias, normal = report("normal")
    assert float(bias) == 0.0  # Table I: no bias under Normal
    pl = np.asarray(normal.protection_level)
    expected = 1.959964 * np.sqrt(2 * NOISE_STD ** 2)  # the noise term alone
    assert np.all(pl < 0.5) and 0.9 * expected < np.median(pl) < 1.5 * expected
    assert not np.asarray(normal.alert).any()
    bias, level2 = report("level2")
    np.testing.assert_allclose(float(bias), 2 * 2.0 ** 2, rtol=1e-5)  # E[b^2] of +-2 m, two axes
    assert np.all(np.asarray(level2.protection_level) > 0.5) and np.asarray(level2.alert).all()
    # the risk follows: P(|e| > AL) is about 0 under Normal and about 1 under level 2
    np.testing.assert_allclose(normal.eirm, 0.8 * np.asarray(normal.cost), atol=1e-3)
    assert np.all(np.asarray(level2.eirm) >= 0.2 * 0.8 + 0.8 * np.asarray(level2.cost) - 1e-6)


def test_shield_choice_rule():
    """Each branch of the shield: the policy's action when allowed, else the best-valued allowed
    candidate, else (none allowed) the least risky one, flagged infeasible."""
    eirm = np.array([[0.1, 0.5, 0.2, 0.3],    # default allowed (even though 2 has a higher q)
                     [0.9, 0.3, 0.35, 0.8],   # default refused: best q among 1, 2
                     [0.9, 0.7, 0.6, 0.8]])   # none allowed: the least risky (2)
    q = np.array([[1.0, 9.0, 5.0, 0.0],
                  [9.0, 1.0, 3.0, 9.0],
                  [9.0, 9.0, 0.0, 9.0]])
    choice, infeasible = im.shield(eirm, q, 0.4)
    np.testing.assert_array_equal(choice, [0, 2, 2])
    np.testing.assert_array_equal(infeasible, [False, False, True])
    # a brute-force reference over random cases
    rng = np.random.default_rng(0)
    e, v = rng.random((200, 8)), rng.normal(size=(200, 8))
    choice, infeasible = im.shield(e, v, 0.3)
    for i in range(200):
        ok = e[i] <= 0.3
        ref = 0 if ok[0] else (int(np.argmax(np.where(ok, v[i], -np.inf))) if ok.any()
                               else int(np.argmin(e[i])))
        assert int(choice[i]) == ref and bool(infeasible[i]) == (not ok.any())
    with pytest.raises(ValueError, match="epsilon=1.5"):
        im.shield(e, v, 1.5)
    with pytest.raises(ValueError, match="same shape"):
        im.shield(e, v[:, :3], 0.3)



def test_learned_variance_follows_the_declared_context_after_a_regime_shift():
    """The training noise schedule in miniature: a long stretch of low-noise data (context 0.1,
    noise std 0.05), then a mixture with high-noise data (context 1.0, std 0.5). The fitted
    variance must still follow the context: about 0.05^2 under the low context and 0.5^2 under
    the high one. (Session 31: with learned log-variance bounds, Adam walked the two bounds onto
    each other during the low-noise stretch, whatever the bound penalty's weight, after which
    the variance was one constant under every context, and the monitor's PL stayed above AL
    under Normal noise for the rest of a run.)"""
    from eirm_jax.world_model import WorldModelBatch

    model = EnsembleWorldModel(S, L, A, WorldModelConfig(hidden_sizes=(64, 64), batch_size=128,
                                                         learning_rate=LR_SHIFT,
                                                         position_indices=(0, 1)),
                               context_size=1)
    rng = np.random.default_rng(11)
    n = 4000

    def regime(std, ctx):  # the toy map plus N(0, std^2), its context
        s, a, delta, _ = _toy_data(rng, n, std)
        return s, a, delta, np.full((n, 1), ctx, np.float32)

    @jax.jit
    def fit(ts, s, a, d, ctx, key):
        z = jnp.zeros((s.shape[0], L))

        def body(ts, k):
            idx = model.bootstrap_indices(k, s.shape[0])
            ones = jnp.ones(idx.shape)
            return model.train_step(ts, WorldModelBatch(
                state=s[idx], latent=z[idx], action=a[idx], delta=d[idx], cost=0 * ones,
                termination=0 * ones, mask=ones, context=ctx[idx]))[0], None
        return jax.lax.scan(body, ts, jax.random.split(key, STEPS_SHIFT))[0]

    z = np.zeros((n, L), np.float32)
    low, high = regime(0.05, 0.1), regime(0.5, 1.0)
    ts = model.init_train_state(jax.random.PRNGKey(3))
    ts = ts.replace(params=model.update_normalizers(ts.params, low[0], z, low[1], low[2]))
    ts = fit(ts, *low, jax.random.PRNGKey(4))
    # then the replay holds both regimes; its normaliser merges the new rows, as training does
    ts = ts.replace(params=model.update_normalizers(ts.params, high[0], z, high[1], high[2]))
    ts = fit(ts, *(np.concatenate(pair) for pair in zip(low, high)), jax.random.PRNGKey(5))
    for (s, a, _, ctx), std in ((low, 0.05), (high, 0.5)):
        var = np.asarray(model.predict(ts.params, s, z, a, ctx).variance).mean()
        assert 0.5 * std ** 2 < var < 2.0 * std ** 2, (std, var)
    # the bounds are fixed: neither the gradient nor the weight decay moved them
    bounds = ts.params.networks["params"]
    np.testing.assert_array_equal(bounds["min_log_var"], -10.0)
    np.testing.assert_array_equal(bounds["max_log_var"], 0.5)


# 10x the default learning rate compresses a run's long low-noise stretch (tens of thousands of
# model updates at 1e-3) into 4,000 updates; with `learn_log_var_bounds=True` this test fails
# (the low context's variance comes out at the mixture's, 0.13 against 0.0025)
LR_SHIFT, STEPS_SHIFT = 1e-2, 4000
