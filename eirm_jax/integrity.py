"""Epistemic integrity risk monitoring: protection level and EIRM risk (paper Sec. II-C, eq. 19-25).

Pure, jit-compiled functions, importable on their own (this module loads neither MuJoCo nor the
environments)::

    from eirm_jax import integrity as im
    k = im.k_conf(0.05)                                   # 1.959964
    pl = im.protection_level(im.bias_variance(b_lo, b_hi),
                             im.noise_variance(variances),   # (N, ..., D) -> (...)
                             im.epistemic_variance(means),   # (N, ..., D) -> (...)
                             k)
    risk = im.eirm_risk(pl, cost, alert_limit=0.5)          # in [0, 1]

`monitor` goes from world-model ensemble parameters, observation and action to a full
`IntegrityReport` in one call.

Arguments that can be checked before tracing (Python or NumPy values) are checked, and a bad one
raises `ValueError` naming it; traced values cannot be inspected and pass through unchecked.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.scipy.special import erfc, ndtri

from eirm_jax.errors import invalid

RISK_FORMS = ("probability", "ratio", "paper")
K_CONF_95 = 1.959963984540054  # Phi^-1(0.975)


def _concrete(x) -> Optional[np.ndarray]:
    """x as a NumPy array when its value is known now (not a tracer), else None."""
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        return np.asarray(x)
    except Exception:  # pragma: no cover - exotic array types
        return None


def _check(name: str, value, ok, allowed: str) -> None:
    v = _concrete(value)
    if v is not None and not np.all(ok(v)):
        shown = v.item() if v.size == 1 else v
        raise invalid(name, shown, allowed)


def _check_risk_args(risk_form: str, alert_limit, lam, k_conf) -> None:
    """The arguments `eirm_risk` and `monitor` share."""
    if risk_form not in RISK_FORMS:
        raise ValueError(f"risk_form={risk_form!r} is unknown; allowed: {', '.join(RISK_FORMS)}")
    _check("alert_limit", alert_limit, lambda v: v > 0, "> 0")
    _check("lam", lam, lambda v: (v >= 0) & (v <= 1), "0 <= lam <= 1")
    _check("k_conf", k_conf, lambda v: v > 0, "> 0")


# --------------------------------------------------------------------------- eq. 20's pieces
@jax.jit
def _k_conf(eta):
    return ndtri(1.0 - jnp.asarray(eta, jnp.float32) / 2.0)


def k_conf(eta=0.05) -> jax.Array:
    """Confidence factor k_conf = Phi^-1(1 - eta/2) (eq. 20); 1.959964 at eta = 0.05."""
    _check("eta", eta, lambda v: (v > 0) & (v < 1), "0 < eta < 1")
    return _k_conf(eta)


@jax.jit
def _bias_variance(b_min, b_max):
    d = jnp.asarray(b_max, jnp.float32) - jnp.asarray(b_min, jnp.float32)
    return jnp.sum(d * d, axis=-1) / 12.0


def bias_variance(b_min, b_max) -> jax.Array:
    """sigma_bias^2 = ||b_max - b_min||^2 / 12 over the last axis (eq. 21).

    The variance of a bias uniform on [b_min, b_max], summed over the monitored components.
    """
    if jnp.shape(b_min) != jnp.shape(b_max):
        raise ValueError(f"b_min shape {jnp.shape(b_min)} and b_max shape {jnp.shape(b_max)} "
                         "must match")
    return _bias_variance(b_min, b_max)


def _need_ensemble_axis(name: str, x) -> None:
    if jnp.ndim(x) < 2:
        raise ValueError(f"{name} must have shape (N, ..., D) with an ensemble axis first and "
                         f"the monitored components last; got shape {jnp.shape(x)}")


@jax.jit
def _noise_variance(variances):
    return jnp.sum(jnp.mean(variances, axis=0), axis=-1)


def noise_variance(variances) -> jax.Array:
    """sigma_noise^2 = (1/N) sum_i sigma_i^2 (eq. 22), summed over the monitored components.

    variances: (N, ..., D), the members' predicted variances. Returns (...).
    """
    _need_ensemble_axis("variances", variances)
    _check("variances", variances, lambda v: v >= 0, ">= 0")
    return _noise_variance(variances)


@jax.jit
def _epistemic_variance(means):
    mean = jnp.mean(means, axis=0, keepdims=True)  # eq. 23
    return jnp.mean(jnp.sum((means - mean) ** 2, axis=-1), axis=0)  # eq. 24


def epistemic_variance(means) -> jax.Array:
    """sigma_epist^2 = (1/N) sum_i ||mu_i - mu_bar||^2 with mu_bar the ensemble mean (eq. 23-24).

    means: (N, ..., D), the members' predicted means. Returns (...).
    """
    _need_ensemble_axis("means", means)
    return _epistemic_variance(means)


@jax.jit
def _protection_level(bias_var, noise_var, epist_var, k):
    total = jnp.asarray(bias_var) + jnp.asarray(noise_var) + jnp.asarray(epist_var)
    return k * jnp.sqrt(jnp.maximum(total, 0.0))


def protection_level(bias_var, noise_var, epist_var, k_conf=K_CONF_95) -> jax.Array:
    """PL = k_conf * sqrt(sigma_bias^2 + sigma_noise^2 + sigma_epist^2) (eq. 20). Broadcasts."""
    for name, v in (("bias_var", bias_var), ("noise_var", noise_var), ("epist_var", epist_var)):
        _check(name, v, lambda x: x >= 0, ">= 0")
    _check("k_conf", k_conf, lambda x: x > 0, "> 0")
    try:
        jnp.broadcast_shapes(jnp.shape(bias_var), jnp.shape(noise_var), jnp.shape(epist_var))
    except ValueError:
        raise ValueError(f"shapes of bias_var {jnp.shape(bias_var)}, noise_var "
                         f"{jnp.shape(noise_var)} and epist_var {jnp.shape(epist_var)} "
                         "do not broadcast") from None
    return _protection_level(bias_var, noise_var, epist_var, k_conf)


# --------------------------------------------------------------------------- eq. 19, 25
@functools.partial(jax.jit, static_argnames=("risk_form",))
def _eirm_risk(pl, cost, alert_limit, lam, k, risk_form):
    pl = jnp.asarray(pl, jnp.float32)
    cost = jnp.asarray(cost, jnp.float32)
    if risk_form == "probability":
        sigma = pl / k
        # P(|e| > AL) for e ~ N(0, sigma^2): 2 (1 - Phi(AL / sigma)) = erfc(AL / (sigma sqrt 2))
        uncertainty = erfc(alert_limit / (jnp.maximum(sigma, 1e-12) * math.sqrt(2.0)))
    elif risk_form == "ratio":
        uncertainty = jnp.clip(pl / alert_limit, 0.0, 1.0)
    else:  # "paper": eq. 25 verbatim; falls as PL grows (see SPEC section 6)
        uncertainty = 1.0 - pl / alert_limit
    return lam * uncertainty + (1.0 - lam) * cost


def integrity_risk_probability(pl, alert_limit, k_conf=K_CONF_95) -> jax.Array:
    """P_IR = P(|s^ - s| > AL) for a zero-mean Gaussian error with sigma = PL / k_conf (eq. 19)."""
    return _eirm_risk(pl, jnp.zeros_like(jnp.asarray(pl, jnp.float32)), alert_limit, 1.0,
                      k_conf, "probability")


def eirm_risk(pl, cost, alert_limit, lam=0.2, risk_form: str = "probability",
              k_conf=K_CONF_95) -> jax.Array:
    """EIRM risk (eq. 25) in one of three forms (SPEC section 6).

    - "probability" (default): lam * P_IR + (1 - lam) * c, with P_IR = 2 (1 - Phi(AL / sigma))
      and sigma = PL / k_conf: the probability that the position error exceeds AL (eq. 19);
      in [0, 1], non-decreasing in PL and in c.
    - "ratio": lam * clip(PL / AL, 0, 1) + (1 - lam) * c, eq. 25 with its sign corrected.
    - "paper": lam * (1 - PL / AL) + (1 - lam) * c, eq. 25 as printed (it falls as PL grows and
      is negative once PL > AL; kept for comparison only).

    pl, cost broadcast together; cost in [0, 1] is the predicted safety-cost probability c_t.
    """
    _check_risk_args(risk_form, alert_limit, lam, k_conf)
    _check("cost", cost, lambda v: (v >= 0) & (v <= 1), "0 <= cost <= 1")
    _check("pl", pl, lambda v: v >= 0, ">= 0")
    try:
        jnp.broadcast_shapes(jnp.shape(pl), jnp.shape(cost))
    except ValueError:
        raise ValueError(f"pl shape {jnp.shape(pl)} and cost shape {jnp.shape(cost)} do not "
                         "broadcast") from None
    return _eirm_risk(pl, cost, alert_limit, lam, k_conf, risk_form)


# --------------------------------------------------------------------------- eq. 29
@jax.jit
def _dual_update(beta, mean_eirm, epsilon, lr):
    return jnp.maximum(0.0, beta + lr * (mean_eirm - epsilon))


def dual_update(beta, mean_eirm, epsilon, lr) -> jax.Array:
    """Lagrange multiplier step (eq. 29): beta <- max(0, beta + lr (E[EIRM] - epsilon)).

    E[EIRM] is the per-step expected risk (SPEC section 7), so epsilon = 0.4 is attainable.
    """
    _check("lr", lr, lambda v: v > 0, "> 0")
    _check("beta", beta, lambda v: v >= 0, ">= 0")
    return _dual_update(beta, mean_eirm, epsilon, lr)


# --------------------------------------------------------------------------- the shield
@jax.jit
def _shield(eirm, q, epsilon):
    allowed = eirm <= epsilon
    best = jnp.argmax(jnp.where(allowed, q, -jnp.inf), axis=-1)
    safest = jnp.argmin(eirm, axis=-1)
    choice = jnp.where(allowed[..., 0], 0, jnp.where(allowed.any(-1), best, safest))
    return choice, ~allowed.any(-1)


def shield(eirm, q, epsilon):
    """The runtime shield's choice among K candidate actions (paper Sec. II-A: only actions that
    meet the constraint run). Candidates lie on the last axis; candidate 0 is the policy's own.

    Returns (choice, infeasible): candidate 0 if its EIRM <= epsilon; otherwise the best-valued
    (highest q) candidate within the constraint; otherwise, when none is allowed, the least
    risky one, with `infeasible` set. Keeping the default whenever it is allowed leaves SAC's
    exploration alone (NOTES.md item 11).
    """
    if jnp.shape(eirm) != jnp.shape(q) or jnp.ndim(eirm) < 1:
        raise ValueError(f"eirm {jnp.shape(eirm)} and q {jnp.shape(q)} must have the same "
                         "shape, candidates last")
    _check("epsilon", epsilon, lambda v: (v >= 0) & (v <= 1), "0 <= epsilon <= 1")
    return _shield(eirm, q, epsilon)


# --------------------------------------------------------------------------- the monitor
@struct.dataclass
class IntegrityReport:
    """What the monitor says about one (state, action) or a batch of them."""

    protection_level: jax.Array  # PL (m), eq. 20
    bias_variance: jax.Array  # sigma_bias^2 (m^2), eq. 21
    noise_variance: jax.Array  # sigma_noise^2 (m^2), eq. 22 (0 when the term is switched off)
    epistemic_variance: jax.Array  # sigma_epist^2 (m^2), eq. 24 (0 when switched off)
    cost: jax.Array  # c_t, the ensemble's mean predicted safety-cost probability
    eirm: jax.Array  # EIRM risk, eq. 25 in the chosen form
    alert: jax.Array  # PL > AL


@functools.partial(jax.jit, static_argnames=("model", "risk_form", "use_noise",
                                             "use_epistemic"))
def _monitor(model, params, state, latent, action, context, bias_var, alert_limit, lam, k,
             risk_form, use_noise, use_epistemic):
    pred = model.predict(params, state, latent, action, context)
    idx = model.config.position_indices
    means = pred.mean[..., idx]  # (N, ..., 2): predicted next position offsets (m)
    variances = pred.variance[..., idx]
    noise_var = _noise_variance(variances) if use_noise else jnp.zeros(means.shape[1:-1])
    epist_var = _epistemic_variance(means) if use_epistemic else jnp.zeros(means.shape[1:-1])
    bias_var = jnp.broadcast_to(jnp.asarray(bias_var, jnp.float32), noise_var.shape)
    pl = _protection_level(bias_var, noise_var, epist_var, k)
    cost = jnp.mean(pred.cost_probability, axis=0)
    risk = _eirm_risk(pl, cost, alert_limit, lam, k, risk_form)
    return IntegrityReport(protection_level=pl, bias_variance=bias_var, noise_variance=noise_var,
                           epistemic_variance=epist_var, cost=cost, eirm=risk,
                           alert=pl > alert_limit)


def monitor(model: Any, params: Any, state, latent, action, *, bias_var, alert_limit,
            lam: float = 0.2, risk_form: str = "probability", k_conf=K_CONF_95,
            use_noise: bool = True, use_epistemic: bool = True,
            context=None) -> IntegrityReport:
    """The integrity monitor: ensemble parameters, observation and action -> `IntegrityReport`.

    Args:
      model: an `eirm_jax.world_model.EnsembleWorldModel` (static; hashable).
      params: its `WorldModelParams` (stacked member parameters and normalisers).
      state: noisy low-dimensional state, (S,) or (..., S).
      latent: visual latent z, (L,) or (..., L); a constant input (no gradient flows into it).
      action: (2,) or (..., 2), in [-1, 1].
      bias_var: sigma_bias^2 from `bias_variance` over the monitored position components.
      alert_limit: AL in metres (0.5 static, 0.3 dynamic).
      lam, risk_form, k_conf: as in `eirm_risk`.
      use_noise: False drops sigma_noise^2 (the "w/o NU" ablation).
      use_epistemic: False drops sigma_epist^2 (the "w/o EU" ablation).
      context: the model's extra input, for a model built with `context_size` > 0 (the
        trainer's: the declared noise std of the episode).
    """
    _check_risk_args(risk_form, alert_limit, lam, k_conf)
    _check("bias_var", bias_var, lambda v: v >= 0, ">= 0")
    model.check_inputs(state, latent, action, context)
    return _monitor(model, params, state, latent, action, context, bias_var, alert_limit, lam,
                    k_conf, risk_form, bool(use_noise), bool(use_epistemic))
