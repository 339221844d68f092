"""The world-model ensemble (paper eq. 16-18; SPEC section 5).

N diagonal-Gaussian MLPs whose parameters are stacked on a leading ensemble axis and applied with
`jax.vmap` (never a Python loop over members). Each member maps the noisy low-dimensional state,
the visual latent z (a constant input: no gradient reaches the encoder) and the action to the
mean and bounded log-variance of the next-state delta, a safety-cost logit (eq. 16) and a
failure-termination (collision) logit, MBPO's learned termination function.

- Inputs and deltas are normalised by running statistics of the real buffer (`Normalizer`).
- The log-variance is soft-clamped between fixed bounds (normalised units). PETS's learned
  bounds (Chua et al. 2018) are an option, `learn_log_var_bounds`, off by default: under Adam
  their tightening penalty moves each bound by about the learning rate a step whatever its
  weight, so over a long stretch of one noise regime the two bounds meet, then cross, and the
  variance is one constant under every input and context (session 31, NOTES.md).
- Loss (eq. 17): Gaussian negative log-likelihood of the target delta plus the cost term's
  binary cross-entropy; each member sees its own bootstrap mini-batch (`bootstrap_indices`).
- Synthetic transitions (eq. 18): a random member per sample, k-step rollouts under a given
  policy (`sample_next`, `rollout`).

Context. A model built with `context_size` > 0 also reads a context vector (un-normalised, the
caller scales it): the trainer passes the noise std the localisation source declares for the
episode, so the learned variance follows the sensor's regime instead of averaging over whatever
regimes the replay holds.

Target. `target="noisy"` (default) learns the next *noisy* state from the noisy one: the
per-episode bias cancels in the delta, so the learned variance holds the random noise and the
ensemble spread the epistemic part, and the bias enters the protection level only through eq. 21.
`target="true"` learns the true next state (eq. 17 as printed); then the learned variance absorbs
the bias as well and eq. 20 counts it twice. The trainer supports both.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from eirm_jax.errors import invalid

TARGETS = ("noisy", "true")


@dataclasses.dataclass(frozen=True)
class WorldModelConfig:
    """Hyper-parameters of the ensemble (Table III: lr 1e-3, batch 64)."""

    ensemble_size: int = 5
    """N, the number of members."""
    hidden_sizes: tuple[int, ...] = (200, 200, 200)
    """Hidden layer widths of each member."""
    learning_rate: float = 1e-3
    """Adam learning rate l_w."""
    weight_decay: float = 1e-5
    """Decoupled weight decay."""
    batch_size: int = 64
    """Mini-batch per member and update."""
    min_log_var: float = -10.0
    """Lower log-variance bound (normalised units); the initial value when learned."""
    max_log_var: float = 0.5
    """Upper log-variance bound (normalised units); the initial value when learned."""
    learn_log_var_bounds: bool = False
    """Learn the bounds with PETS's penalty on (max - min). Off: they stay at min_log_var and
    max_log_var (see the module doc for why that is the default)."""
    log_var_bound_weight: float = 0.01
    """Weight of the penalty on (max - min) when the bounds are learned (PETS)."""
    cost_weight: float = 1.0
    """Weight of the safety-cost cross-entropy next to the NLL."""
    position_indices: tuple[int, ...] = (2, 3)
    """Where the position (m) sits in the state vector: the monitored components."""
    target: str = "noisy"
    """"noisy": predict the next noisy state (default); "true": the true next state (eq. 17)."""

    def __post_init__(self):
        def need(ok, field, allowed):
            if not ok:
                raise invalid(field, getattr(self, field), allowed)

        need(isinstance(self.ensemble_size, int) and self.ensemble_size >= 2, "ensemble_size",
             "an integer >= 2 (the epistemic term needs two members)")
        need(len(self.hidden_sizes) > 0 and all(int(h) > 0 for h in self.hidden_sizes),
             "hidden_sizes", "non-empty tuple of positive widths")
        need(self.learning_rate > 0, "learning_rate", "> 0")
        need(self.weight_decay >= 0, "weight_decay", ">= 0")
        need(isinstance(self.batch_size, int) and self.batch_size > 0, "batch_size", "> 0")
        need(self.min_log_var < self.max_log_var, "min_log_var", "< max_log_var")
        need(self.target in TARGETS, "target", ", ".join(TARGETS))
        need(len(self.position_indices) > 0, "position_indices", "non-empty")


@struct.dataclass
class Normalizer:
    """Running mean and standard deviation (parallel-merge update)."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array

    @classmethod
    def create(cls, size: int) -> "Normalizer":
        return cls(mean=jnp.zeros(size), var=jnp.ones(size), count=jnp.zeros(()))

    @property
    def std(self) -> jax.Array:
        return jnp.sqrt(jnp.maximum(self.var, 1e-8))

    def update(self, x: jax.Array, weights: jax.Array | None = None) -> "Normalizer":
        """Merges a batch x (B, D), optionally weighted (0/1 masks), into the statistics."""
        x = x.reshape(-1, x.shape[-1])
        w = jnp.ones(x.shape[0]) if weights is None else weights.reshape(-1).astype(jnp.float32)
        n = jnp.sum(w)
        safe_n = jnp.maximum(n, 1.0)
        mean_b = jnp.sum(w[:, None] * x, 0) / safe_n
        var_b = jnp.sum(w[:, None] * (x - mean_b) ** 2, 0) / safe_n
        total = self.count + n
        safe_total = jnp.maximum(total, 1.0)
        delta = mean_b - self.mean
        mean = self.mean + delta * n / safe_total
        m2 = self.var * self.count + var_b * n + delta ** 2 * self.count * n / safe_total
        var = jnp.where(total > 0, m2 / safe_total, self.var)
        keep = n > 0
        return Normalizer(mean=jnp.where(keep, mean, self.mean), var=jnp.where(keep, var, self.var),
                          count=total)

    def normalize(self, x):
        return (x - self.mean) / self.std


class _Member(nn.Module):
    """One diagonal-Gaussian MLP with a cost head and soft log-variance bounds."""

    out_size: int
    hidden_sizes: tuple[int, ...]
    min_log_var: float
    max_log_var: float
    latent_out: int = 0  # > 0: a deterministic head for the next visual latent's change
    learn_bounds: bool = False  # the bounds are parameters either way (one checkpoint layout)

    @nn.compact
    def __call__(self, x):
        for width in self.hidden_sizes:
            x = nn.silu(nn.Dense(width)(x))
        dz = (nn.Dense(self.latent_out, name="latent")(x) if self.latent_out
              else jnp.zeros(x.shape[:-1] + (0,), x.dtype))
        mean = nn.Dense(self.out_size)(x)
        raw = nn.Dense(self.out_size)(x)
        logits = nn.Dense(2)(x)  # safety cost c_t and failure termination (collision)
        hi = self.param("max_log_var", nn.initializers.constant(self.max_log_var),
                        (self.out_size,))
        lo = self.param("min_log_var", nn.initializers.constant(self.min_log_var),
                        (self.out_size,))
        if not self.learn_bounds:
            hi, lo = jax.lax.stop_gradient(hi), jax.lax.stop_gradient(lo)
        log_var = hi - jax.nn.softplus(hi - raw)
        log_var = lo + jax.nn.softplus(log_var - lo)
        return mean, log_var, logits, dz


_BOUNDS = ("min_log_var", "max_log_var")


def _decay_mask(networks):
    """True for every member parameter but the log-variance bounds."""
    return jax.tree_util.tree_map_with_path(
        lambda path, _: getattr(path[-1], "key", None) not in _BOUNDS, networks)


@struct.dataclass
class WorldModelParams:
    networks: dict  # member parameters, each leaf with a leading axis of size N
    input_norm: Normalizer  # over concat(state, latent, action)
    output_norm: Normalizer  # over the next-state delta


@struct.dataclass
class Prediction:
    """Per-member predictions in physical units."""

    mean: jax.Array  # (N, ..., S) mean of the next-state delta
    variance: jax.Array  # (N, ..., S)
    cost_probability: jax.Array  # (N, ...) safety cost c_t (eq. 16)
    termination_probability: jax.Array  # (N, ...) the step ends in a collision
    latent_delta: jax.Array  # (N, ..., L) change of the visual latent; L = 0 unless the
    # model predicts latents (`EnsembleWorldModel.predict_latent`)


@struct.dataclass
class WorldModelBatch:
    """Training data, one bootstrap mini-batch per member: every leaf leads with (N, B)."""

    state: jax.Array  # (N, B, S) noisy state s~_t
    latent: jax.Array  # (N, B, L)
    action: jax.Array  # (N, B, A)
    delta: jax.Array  # (N, B, S) target minus s~_t
    cost: jax.Array  # (N, B) observed cost c_t in {0, 1}
    termination: jax.Array  # (N, B) 1 when the step ended in a collision
    mask: jax.Array  # (N, B) 1 for valid samples
    context: Optional[jax.Array] = None  # (N, B, C) for a model with context_size C > 0
    next_latent: Optional[jax.Array] = None  # (N, B, L) the next image's latent, for a model
    # with predict_latent


@struct.dataclass
class WorldModelTrainState:
    params: WorldModelParams
    opt_state: optax.OptState
    step: jax.Array


@dataclasses.dataclass(frozen=True)
class EnsembleWorldModel:
    """The ensemble; a hashable description (pass it as a static argument), all state in pytrees."""

    state_size: int
    latent_size: int
    action_size: int
    config: WorldModelConfig = WorldModelConfig()
    context_size: int = 0
    """Size of an extra, un-normalised input (0: none); see the module doc."""
    predict_latent: bool = False
    """Also predict the change of the visual latent (a deterministic head per member, trained
    by squared error against the latent of the next image). Synthetic transitions then carry
    a next latent that depends on the synthetic action, for a critic that bootstraps from it
    (mbpo's model rollouts; NOTES.md). The protection level reads the state head only."""

    @property
    def normalized_size(self) -> int:
        return self.state_size + self.latent_size + self.action_size

    @property
    def input_size(self) -> int:
        return self.normalized_size + self.context_size

    @property
    def _net(self) -> _Member:
        c = self.config
        return _Member(self.state_size, tuple(c.hidden_sizes), c.min_log_var, c.max_log_var,
                       latent_out=self.latent_size if self.predict_latent else 0,
                       learn_bounds=c.learn_log_var_bounds)

    @property
    def optimizer(self) -> optax.GradientTransformation:
        c = self.config
        # fixed bounds get no gradient (stop_gradient in _Member) and no weight decay either
        mask = None if c.learn_log_var_bounds else _decay_mask
        return optax.adamw(c.learning_rate, weight_decay=c.weight_decay, mask=mask)

    # ------------------------------------------------------------------ construction
    def init(self, rng: jax.Array) -> WorldModelParams:
        keys = jax.random.split(rng, self.config.ensemble_size)
        dummy = jnp.zeros((1, self.input_size))
        networks = jax.vmap(lambda k: self._net.init(k, dummy))(keys)
        return WorldModelParams(networks=networks,
                                input_norm=Normalizer.create(self.normalized_size),
                                output_norm=Normalizer.create(self.state_size))

    def init_train_state(self, rng: jax.Array) -> WorldModelTrainState:
        params = self.init(rng)
        return WorldModelTrainState(params=params, opt_state=self.optimizer.init(params.networks),
                                    step=jnp.zeros((), jnp.int32))

    def check_inputs(self, state, latent, action, context=None) -> None:
        named = [("state", state, self.state_size), ("latent", latent, self.latent_size),
                 ("action", action, self.action_size)]
        if self.context_size:
            if context is None:
                raise ValueError(f"this model reads a context of size {self.context_size}; "
                                 "pass context=")
            named.append(("context", context, self.context_size))
        elif context is not None:
            raise ValueError("context given to a model built with context_size=0")
        for name, x, size in named:
            shape = jnp.shape(x)
            if len(shape) == 0 or shape[-1] != size:
                raise ValueError(f"{name} must have last dimension {size}; got shape {shape}")
        try:
            jnp.broadcast_shapes(*[jnp.shape(x)[:-1] for _, x, _ in named])
        except ValueError:
            raise ValueError("batch shapes of " + ", ".join(
                f"{n} {jnp.shape(x)}" for n, x, _ in named) + " do not broadcast") from None

    # ------------------------------------------------------------------ prediction
    def _inputs(self, params: WorldModelParams, state, latent, action, context=None):
        parts = [state, jax.lax.stop_gradient(latent), action]
        if self.context_size:
            parts.append(jnp.asarray(context, jnp.float32))
        lead = jnp.broadcast_shapes(*[p.shape[:-1] for p in parts])
        parts = [jnp.broadcast_to(p, lead + p.shape[-1:]) for p in parts]
        x = params.input_norm.normalize(jnp.concatenate(parts[:3], -1))
        return jnp.concatenate([x] + parts[3:], -1)

    def _denormalize(self, params, mean_n, log_var, logits, dz) -> Prediction:
        out = params.output_norm
        p = jax.nn.sigmoid(logits)
        return Prediction(mean=out.mean + mean_n * out.std,
                          variance=jnp.exp(log_var) * out.std ** 2,
                          cost_probability=p[..., 0], termination_probability=p[..., 1],
                          latent_delta=dz)

    def predict(self, params: WorldModelParams, state, latent, action,
                context=None) -> Prediction:
        """All members on the same inputs (..., S), (..., L), (..., A) [, (..., C)] ->
        (N, ..., S)."""
        x = self._inputs(params, state, latent, action, context)
        heads = jax.vmap(self._net.apply, in_axes=(0, None))(params.networks, x)
        return self._denormalize(params, *heads)

    # ------------------------------------------------------------------ learning (eq. 17)
    def loss(self, networks, params: WorldModelParams, batch: WorldModelBatch):
        """Sum over members of the masked Gaussian NLL (eq. 17) + the cross-entropies of the cost
        and termination heads + the log-variance bound penalty."""
        c = self.config
        x = jax.vmap(self._inputs, in_axes=(None, 0, 0, 0, 0))(
            params, batch.state, batch.latent, batch.action, batch.context)  # (N, B, in)
        mean_n, log_var, logit, dz = jax.vmap(self._net.apply)(networks, x)
        y = params.output_norm.normalize(batch.delta)
        w = batch.mask / jnp.maximum(jnp.sum(batch.mask, axis=1, keepdims=True), 1.0)  # (N, B)
        nll = 0.5 * jnp.mean((y - mean_n) ** 2 * jnp.exp(-log_var) + log_var, axis=-1)
        nll = jnp.sum(w * nll, axis=1)  # (N,)
        labels = jnp.stack([batch.cost, batch.termination], -1)
        bce = jnp.sum(w * optax.sigmoid_binary_cross_entropy(logit, labels).sum(-1), axis=1)
        p = networks["params"]
        bounds = (c.log_var_bound_weight * (jnp.sum(p["max_log_var"], -1)
                                            - jnp.sum(p["min_log_var"], -1))
                  if c.learn_log_var_bounds else jnp.zeros(nll.shape))
        total = jnp.sum(nll + c.cost_weight * bce + bounds)
        mse = jnp.sum(w * jnp.mean((y - mean_n) ** 2, -1), axis=1)
        metrics = {"model/nll": jnp.mean(nll), "model/cost_bce": jnp.mean(bce),
                   "model/mse_normalized": jnp.mean(mse)}
        if self.predict_latent:
            if batch.next_latent is None:
                raise ValueError("a model with predict_latent=True trains on next_latent; the "
                                 "batch has none")
            target = jax.lax.stop_gradient(batch.next_latent - batch.latent)
            latent_mse = jnp.sum(w * jnp.mean((dz - target) ** 2, -1), axis=1)  # (N,)
            total = total + jnp.sum(latent_mse)
            metrics["model/latent_mse"] = jnp.mean(latent_mse)
        return total, metrics

    def train_step(self, ts: WorldModelTrainState, batch: WorldModelBatch
                   ) -> tuple[WorldModelTrainState, dict]:
        """One Adam step on every member's own mini-batch (pure; jit it at the call site)."""
        (loss, metrics), grads = jax.value_and_grad(self.loss, has_aux=True)(
            ts.params.networks, ts.params, batch)
        updates, opt_state = self.optimizer.update(grads, ts.opt_state, ts.params.networks)
        networks = optax.apply_updates(ts.params.networks, updates)
        metrics["model/loss"] = loss
        return ts.replace(params=ts.params.replace(networks=networks), opt_state=opt_state,
                          step=ts.step + 1), metrics

    def update_normalizers(self, params: WorldModelParams, state, latent, action, delta,
                           mask=None) -> WorldModelParams:
        """Merges real transitions into the input and output statistics."""
        x = jnp.concatenate([state, latent, action], -1)
        return params.replace(input_norm=params.input_norm.update(x, mask),
                              output_norm=params.output_norm.update(delta, mask))

    def bootstrap_indices(self, rng: jax.Array, size: jax.Array, batch_size: int | None = None
                          ) -> jax.Array:
        """(N, B) indices drawn with replacement from [0, size): one bootstrap batch a member."""
        b = batch_size or self.config.batch_size
        return jax.random.randint(rng, (self.config.ensemble_size, b), 0, jnp.maximum(size, 1))

    # ------------------------------------------------------------------ synthesis (eq. 18)
    def sample_next(self, params: WorldModelParams, rng: jax.Array, state, latent, action,
                    context=None):
        """One synthetic step: a random member per sample draws s^_{t+1} and c_t (eq. 18).

        state (B, S), latent (B, L), action (B, A). Returns a dict with `next_state` (B, S),
        `mean_delta` (B, S) (the chosen member's mean), `cost_probability` (B,), `cost` (B,)
        sampled in {0, 1}, `termination` (B,) sampled in {0, 1}, and `member` (B,).
        """
        k_member, k_eps, k_cost, k_term = jax.random.split(rng, 4)
        pred = self.predict(params, state, latent, action, context)  # (N, B, ...)
        b = state.shape[0]
        member = jax.random.randint(k_member, (b,), 0, self.config.ensemble_size)
        def pick(x):
            return jnp.take_along_axis(x, member[None, :, *([None] * (x.ndim - 2))], 0)[0]

        mean, var, p = pick(pred.mean), pick(pred.variance), pick(pred.cost_probability)
        p_term = pick(pred.termination_probability)
        delta = mean + jnp.sqrt(var) * jax.random.normal(k_eps, mean.shape)
        cost = jax.random.bernoulli(k_cost, p).astype(jnp.float32)
        term = jax.random.bernoulli(k_term, p_term).astype(jnp.float32)
        out = {"next_state": state + delta, "mean_delta": mean, "cost_probability": p,
               "cost": cost, "termination": term, "member": member}
        if self.predict_latent:  # the latent is a tanh output: keep it in (-1, 1)
            out["next_latent"] = jnp.clip(latent + pick(pred.latent_delta), -1.0, 1.0)
        return out

    def rollout(self, params: WorldModelParams, rng: jax.Array, state, latent,
                policy: Callable[[jax.Array, jax.Array, jax.Array], jax.Array], horizon: int,
                context=None, next_input: Optional[Callable] = None):
        """k-step synthetic rollouts from (B, S) start states under `policy(rng, state, latent)`.

        The visual latent (and the context) is held at its start value over the short horizon,
        unless the model predicts latents (`predict_latent`: the latent then steps with the
        state, and `latent`, `next_latent` join the output). Returns a dict of (horizon, B, ...)
        arrays: `state`, `action`, `next_state`, `mean_delta`, `cost_probability`, `cost`,
        `termination`, `member`. `next_input(out, state)` gives the next step's input state from
        a step's output (default `out["next_state"]`; the trainer's true-state target adds the
        source's noise back, since the model reads noisy states).
        """

        def body(carry, k):
            s, lat = carry
            k_pi, k_m = jax.random.split(k)
            a = policy(k_pi, s, lat)
            out = self.sample_next(params, k_m, s, lat, a, context)
            nxt = out["next_state"] if next_input is None else next_input(out, s)
            if self.predict_latent:
                out["latent"] = jnp.broadcast_to(lat, out["next_latent"].shape)
                lat = out["next_latent"]
            return (nxt, lat), dict(out, state=s, action=a)

        _, traj = jax.lax.scan(body, (state, latent), jax.random.split(rng, horizon))
        return traj
