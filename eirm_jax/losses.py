"""What is learned: SAC with a Lagrangian cost term (paper Sec. II-D, eq. 26-29).

Pure functions on arrays; every mean is weighted by a 0/1 `mask` (replay samples that cross an
episode boundary or point at overwritten frames weigh nothing).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def masked_mean(x, mask):
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def soft_td_target(reward, terminal, next_q_min, next_log_prob, alpha, gamma, steps=1):
    """Soft Bellman target of SAC (Haarnoja et al. 2018, eq. 3; the paper's eq. 1 with the entropy
    bonus): y = r + gamma (1 - d) [min_j Q'_j(s', a') - alpha log pi(a' | s')], a' ~ pi(. | s').

    n-step form (DrQ-v2, Yarats et al. 2022): `reward` is the discounted sum of the `steps`
    rewards the sample spans and the bootstrap is discounted by gamma ** steps."""
    return reward + gamma ** steps * (1.0 - terminal) * (next_q_min - alpha * next_log_prob)


def cost_td_target(risk, terminal, next_cost_q, gamma, failure=0.0, steps=1):
    """Target of the cost critic on the per-step risk (the constraint of eq. 26 in its per-step,
    discounted form): y_c = EIRM(s, a) + gamma_c (1 - d) Q_c'(s', a') + gamma_c f / (1 - gamma_c).

    A collision (`failure` f = 1) ends the episode in an absorbing unsafe state whose risk is 1
    for ever after; without that term a risk floor (the PL term under high noise never drops to
    zero) would make crashing the cheapest way to stop paying risk. A success ends in a safe
    absorbing state (no further risk). n-step form: `risk` sums the `steps` per-step risks
    discounted by gamma_c, and both the bootstrap and the absorbing tail start gamma_c ** steps
    later."""
    g = gamma ** steps
    return risk + g * (1.0 - terminal) * next_cost_q + g * failure / (1.0 - gamma)


def critic_loss(q, target, mask):
    """Squared TD error of the twin critics, q (2, B), summed over the twins."""
    return masked_mean(0.5 * jnp.sum((q - jax.lax.stop_gradient(target)[None]) ** 2, 0), mask)


def cost_critic_loss(qc, target, mask):
    return masked_mean(0.5 * (qc - jax.lax.stop_gradient(target)) ** 2, mask)


def actor_loss(log_prob, q_min, cost_q, alpha, beta, mask):
    """Policy step on the Lagrangian (eq. 27): maximise Q - alpha log pi - beta Q_c.

    beta epsilon_EIRM is constant in the policy and drops out of the gradient."""
    return masked_mean(alpha * log_prob - q_min + beta * cost_q, mask)


def alpha_loss(log_alpha, log_prob, target_entropy, mask):
    """Temperature step (Haarnoja et al. 2018b, eq. 18): -alpha (log pi + H_target)."""
    return masked_mean(-jnp.exp(log_alpha) * jax.lax.stop_gradient(log_prob + target_entropy),
                       mask)
