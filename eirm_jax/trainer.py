"""The training program: Algorithm 1 as pure functions, iterations scanned in chunks.

`Trainer(config)` builds the env, networks, world model and optimisers from a resolved
`TrainConfig`; `init(rng) -> TrainState` and `chunk(state) -> (state, metrics)` are pure and
jittable (and vmappable over seeds, purejaxrl style). One iteration is:

  1. act in the vectorised env with the noisy observation (random actions during warm-up; the
     EIRM shield picks among K candidates when on), step every env once; episodes that start
     now draw the noise regime of the training schedule (`--noise`, with `--inject` inside
     `--inject-window`), and the monitor reads each episode's declared noise model;
  2. write the row to the real buffer, with the executed action's constraint signal (EIRM for
     the eirm family and smbpo, the env cost for sac_lag);
  3. world model (model-based algos): merge the new transitions into the normalisers, then
     gradient steps on per-member bootstrap batches (eq. 17);
  4. synthetic transitions from a random member, k-step rollouts under the policy (eq. 18) into
     the virtual buffer;
  5. `updates_per_iteration` actor-critic updates on real/virtual mixes (n-step real samples,
     random-shift augmented images): twin reward critics, the cost critic on the stored risk
     signal, the actor on the Lagrangian (eq. 27), the temperature;
  6. the dual step on beta (eq. 29) from the executed actions' per-step risk.

No Python loop runs over environments, members or batch elements: they are vmap axes or array
dimensions. The host (eirm_jax.train) only logs, evaluates and checkpoints between chunks.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import json
import math
from typing import Any, Optional

import numpy as np

import jax
import jax.numpy as jnp
import optax
from flax import struct

import envs
from envs.nav_env import reached_goal, state_indices, task_reward
from eirm_jax import integrity as im
from eirm_jax import losses
from envs import noise as noise_lib
from eirm_jax.config import SHIELD_FALLBACKS, TrainConfig, validate
from eirm_jax.networks import (COST_MEMBER, REWARD_MEMBERS, AgentParams, apply_members,
                               make_networks, random_shift)
from eirm_jax.replay import PER_ENV_FIELDS, RealBuffer, Transitions, VirtualBuffer, concat
from eirm_jax.world_model import (
    EnsembleWorldModel,
    WorldModelBatch,
    WorldModelConfig,
    WorldModelTrainState,
)

ACTION_SIZE = 2
# The world model's context: the declared noise std of x, y, v, w (envs.noise.NoiseModel, the
# midpoint of each interval) over the largest std of Table I, so that it lies in [0, 1].
CONTEXT_SIZE = 4
CONTEXT_SCALE = 0.5
(GOAL_DISTANCE,) = state_indices("goal_distance")


@struct.dataclass
class TrainState:
    params: AgentParams
    critic_opt: Any
    actor_opt: Any
    alpha_opt: Any
    model: Optional[WorldModelTrainState]
    beta: jax.Array
    env: envs.State
    real: RealBuffer
    virtual: Optional[VirtualBuffer]
    episode_return: jax.Array  # (E,) return so far of each env's running episode
    rng: jax.Array
    iteration: jax.Array  # int32, iterations done


def gradient_step(objective, params, tx: optax.GradientTransformation, opt_state):
    """Loss -> gradients -> one optimiser step, written once (brax's gradient_update_fn).

    `objective(params) -> (loss, aux)`; returns (new params, new optimiser state, (loss, aux))."""
    (loss, aux), grads = jax.value_and_grad(objective, has_aux=True)(params)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, (loss, aux)


class Trainer:
    """Everything static about one training run; all state lives in `TrainState`."""

    def __init__(self, config: TrainConfig):
        unresolved = [f for f in ("num_envs", "image_height", "image_width", "total_steps",
                                  "updates_per_iteration", "iterations_per_chunk", "channels",
                                  "latent_size", "hidden_sizes", "model_hidden", "alert_limit",
                                  "shield", "encoder_dtype", "real_ratio", "batch_size",
                                  "buffer_size", "warmup_steps", "augment_pad", "kernel_size",
                                  "seed_conv", "conv_impl")
                      if getattr(config, f) is None]
        if unresolved:
            raise ValueError(f"Trainer needs a resolved config (eirm_jax.config.resolve); "
                             f"unset: {unresolved}")
        validate(config)
        self.config = c = config
        self.traces = collections.Counter()  # how often each jitted entry point was traced
        self.evaluators: dict = {}  # test loops made by evaluate.make_evaluator, reused
        # eq. 7's d_max: one scale for every scene this agent trains or is tested in
        self.goal_distance_scale = (c.goal_distance_scale if c.goal_distance_scale is not None
                                    else max(envs.scene_diagonal(n) for n in c.scene_list))
        self.scene_envs = [envs.make(name, image_height=c.image_height,
                                     image_width=c.image_width, noise=c.noise,
                                     goal_distance_scale=self.goal_distance_scale)
                           for name in c.scene_list]
        self.num_envs = c.num_envs
        # one scene: a vmap of AutoReset over the envs; several: an env group per scene
        # (envs.SceneGroups), each its own vmap, as their MJX data differ in shape
        sizes = [c.num_envs // len(self.scene_envs)] * len(self.scene_envs)
        self.env = envs.AutoReset(self.scene_envs[0])
        self.vec = None if len(sizes) == 1 else envs.SceneGroups(self.scene_envs, sizes)
        self.base_env = self.scene_envs[0]  # what the scenes share: the task config, regimes
        self.state_size = envs.STATE_SIZE
        # several seeds are one vmapped program: their encoders' convolutions run as
        # --seed-conv says (eirm_jax.networks.Networks.encode), not as grouped convolutions
        self.nets = make_networks(c.channels, c.latent_size, c.hidden_sizes, ACTION_SIZE,
                                  state_indices=envs.nav_env.GOAL_FEATURES,
                                  encoder_dtype=c.encoder_dtype, kernel_size=c.kernel_size,
                                  seed_conv=c.seed_conv if len(c.seed_list) > 1 else "none",
                                  conv_impl=c.conv_impl, range_sectors=c.range_inputs)
        # the rangefinder ring the replay keeps where the agent reads it (--range-inputs)
        self.range_size = self.base_env.config.num_range_rays if c.range_inputs else 0
        self.target_entropy = -float(ACTION_SIZE)
        adam = ((lambda lr: optax.flatten(optax.adam(lr))) if c.flat_optimizer
                else optax.adam)  # --flat-optimizer: one flat vector per optimiser
        self.critic_tx = adam(c.critic_lr)
        self.actor_tx = adam(c.actor_lr)
        self.alpha_tx = adam(c.alpha_lr)
        self.rows = c.buffer_size // c.num_envs
        if self.rows < 8 + c.n_step:
            raise ValueError(f"--buffer-size={c.buffer_size} is invalid for "
                             f"--num-envs={c.num_envs} and --n-step={c.n_step}; allowed: at "
                             f"least {(8 + c.n_step) * c.num_envs} ({8 + c.n_step} rows per env)")
        self.model: Optional[EnsembleWorldModel] = None
        # --model-latent: the model predicts the next visual latent too, so that a synthetic
        # transition's bootstrap sees its synthetic action (NOTES.md item 13; validate() refuses
        # it where no rollouts reach the actor-critic)
        self.predict_latent = bool(c.model_latent)
        if c.model_based:
            self.model = EnsembleWorldModel(
                self.state_size, self.nets.latent_size, ACTION_SIZE,
                WorldModelConfig(ensemble_size=c.ensemble_size, hidden_sizes=c.model_hidden,
                                 learning_rate=c.model_lr, batch_size=c.model_batch_size,
                                 position_indices=envs.nav_env.POSITION_INDICES,
                                 target=c.model_target,
                                 learn_log_var_bounds=c.model_learn_log_var_bounds),
                context_size=CONTEXT_SIZE if c.model_noise_context else 0,
                predict_latent=self.predict_latent)
        self.regimes = self.base_env.regimes  # regime index -> declared noise model
        # the training noise schedule: regimes as indices (episode state, see envs.noise)
        self.base_regime = noise_lib.regime_index(c.noise)
        self.inject_regime = noise_lib.regime_index(c.inject) if c.injecting else self.base_regime
        # the monitor's terms per algorithm (SPEC section 6-7)
        method = c.method  # the algorithm's row of eirm_jax.algorithms
        self.use_bias = method.bias_term
        self.assumed_bias_var = None  # eq. 21 from a fixed interval (--bias-source <regime>)
        if c.bias_source != "declared":
            lo, hi = noise_lib.preset(c.bias_source).bias_range(
                self.base_env.config.random_bias_sign)
            pos = noise_lib.POSITION
            self.assumed_bias_var = float(im.bias_variance(lo[pos], hi[pos]))
        self.use_noise = method.noise_term
        self.use_epistemic = method.epistemic_term
        self.k_conf = float(im.k_conf(c.eta))
        self.n_real = (c.batch_size if not c.model_based
                       else max(1, round(c.batch_size * c.real_ratio)))
        self.n_virtual = c.batch_size - self.n_real
        # replay is sampled in env groups (see eirm_jax.replay): every sampled batch size must
        # split evenly over them, and a device count must divide their number
        sizes = [self.num_envs, self.n_real]
        if c.model_based:
            sizes += [c.rollout_batch, c.ensemble_size * c.model_batch_size]
            sizes += [self.n_virtual] if self.n_virtual else []
        self.groups = math.gcd(*sizes)

    # ------------------------------------------------------------------ init
    def init(self, rng: jax.Array) -> TrainState:
        c = self.config
        k_env, k_net, k_model, rng = jax.random.split(rng, 4)
        env_state = self.reset_envs(jax.random.split(k_env, self.num_envs))
        obs = env_state.obs
        params = self.nets.init(k_net, obs["image"][:1], obs["state"][:1], c.init_alpha,
                                obs["ranges"][:1])
        critic_params = (params.encoder, params.critic)
        real = RealBuffer.create(self.rows, self.num_envs, c.image_height, c.image_width,
                                 self.state_size, ACTION_SIZE, self.range_size)
        model = virtual = None
        if self.model is not None:
            model = self.model.init_train_state(k_model)
            virtual = VirtualBuffer.create(c.virtual_buffer_size, self.groups, self.state_size,
                                           ACTION_SIZE,
                                           self.nets.latent_size if self.predict_latent
                                           else 0)
        return TrainState(
            params=params, critic_opt=self.critic_tx.init(critic_params),
            actor_opt=self.actor_tx.init(params.actor),
            alpha_opt=self.alpha_tx.init(params.log_alpha),
            model=model, beta=jnp.float32(c.beta_init if c.constrained else 0.0), env=env_state,
            real=real, virtual=virtual, episode_return=jnp.zeros(self.num_envs), rng=rng,
            iteration=jnp.int32(0))

    # ------------------------------------------------------------------ the envs
    def reset_envs(self, keys: jax.Array):
        """The batch of `num_envs` envs (an `envs.State`, or an `envs.GroupedState` of one
        group per scene), every episode under the base regime."""
        if self.vec is not None:
            return self.vec.reset(keys)
        return jax.vmap(self.env.reset)(keys)

    def step_envs(self, env_state, action: jax.Array, regime):
        """Steps every env (auto-resetting finished ones, new episodes under `regime`)."""
        if self.vec is not None:
            return self.vec.step(env_state, action, regime)
        return jax.vmap(self.env.step, in_axes=(0, 0, None))(env_state, action, regime)

    # ------------------------------------------------------------------ the monitor
    def bias_variance(self, noise_model) -> jax.Array:
        """sigma_bias^2 of eq. 21 over the monitored position components, per episode: from the
        interval the localisation source declares (`noise_model`, an `envs.noise.NoiseModel`
        with leading env axes), or the fixed assumed one (--bias-source <regime>); 0 for
        algorithms without the bias term."""
        if not self.use_bias:
            return jnp.float32(0.0)
        if self.assumed_bias_var is not None:
            return jnp.float32(self.assumed_bias_var)
        if noise_model is None:
            raise ValueError("the monitor reads the declared noise model (--bias-source "
                             "declared) but none was given")
        pos = noise_lib.POSITION
        return im.bias_variance(noise_model.bias_low[..., pos], noise_model.bias_high[..., pos])

    def model_context(self, noise_model) -> Optional[jax.Array]:
        """The world model's context from the declared noise model (None without one)."""
        if not self.model.context_size:
            return None
        return (noise_model.std_low + noise_model.std_high) / (2.0 * CONTEXT_SCALE)

    def report(self, model_params, state, z, action, noise_model) -> im.IntegrityReport:
        """PL and EIRM of (state, action) under the algorithm's monitor (model-based only), with
        the episode's declared noise model (eq. 21's interval, the model's context)."""
        c = self.config
        return im.monitor(self.model, model_params, state, z, action,
                          bias_var=self.bias_variance(noise_model),
                          alert_limit=c.alert_limit, lam=c.lam, risk_form=c.risk_form,
                          k_conf=self.k_conf, use_noise=self.use_noise,
                          use_epistemic=self.use_epistemic,
                          context=self.model_context(noise_model))

    def eirm_from_pl(self, pl, cost):
        """EIRM (eq. 25, the configured form) of given PL and cost c_t."""
        c = self.config
        return im.eirm_risk(pl, cost, c.alert_limit, c.lam, c.risk_form, self.k_conf)

    # ------------------------------------------------------------------ acting
    def act(self, params: AgentParams, model_params, obs, rng, deterministic: bool,
            explore_uniform=None, noise_model=None):
        """Actions for a batch of observations (E, ...); returns (action, z, info dict), where
        z is the visual latent and info holds the monitor's report of the executed action
        (model-based algorithms) and the shield's choices. `noise_model` is the error model the
        localisation source declares with the observation (`info["noise_model"]`), which the
        monitor's eq. 21 reads (--bias-source declared).

        With the shield (SPEC section 6) the agent draws K candidates; the default one (a
        policy sample, or the mean when deterministic) runs if its EIRM <= epsilon, else the
        best-valued candidate within the constraint, else the least risky one.
        """
        c = self.config
        z = self.nets.encode(params.encoder, obs["image"], obs.get("ranges"))
        feats = self.nets.features(z, obs["state"])
        dist = self.nets.policy(params.actor, feats)
        k_sample, k_cand, k_uniform = jax.random.split(rng, 3)
        default = self.nets.mean_action(params.actor, feats) if deterministic else dist.sample(
            seed=k_sample)
        if explore_uniform is not None:
            uniform = jax.random.uniform(k_uniform, default.shape, minval=-1.0, maxval=1.0)
            default = jnp.where(explore_uniform[:, None], uniform, default)
        info = {}
        if self.model is not None and noise_model is None:
            raise ValueError("Trainer.act needs the declared noise model of the observation "
                             "(info['noise_model']) for the monitor")
        if c.shield:
            k = c.shield_candidates
            samples = dist.sample(seed=k_cand, sample_shape=(k - 1,))  # (K-1, E, A)
            fixed = jnp.asarray(SHIELD_FALLBACKS[c.shield_fallbacks], default.dtype).reshape(
                -1, 1, default.shape[-1])  # (F, 1, A): the fallbacks, for every env
            fixed = jnp.broadcast_to(fixed, (fixed.shape[0],) + default.shape)
            cands = jnp.concatenate([default[None], samples, fixed], 0).swapaxes(0, 1)  # E, K+F, A
            per_env = lambda x: x[:, None]  # noqa: E731  (E, ...) -> (E, 1, ...), against cands
            rep = self.report(model_params, per_env(obs["state"]), per_env(z), cands,
                              jax.tree.map(per_env, noise_model))  # (E, K+F)
            q = jnp.min(apply_members(  # the reward twins alone
                self.nets.critic, params.critic, REWARD_MEMBERS,
                jnp.broadcast_to(feats[:, None], cands.shape[:2] + feats.shape[-1:]), cands),
                axis=0)
            choice, infeasible = im.shield(rep.eirm, q, c.epsilon)
            if explore_uniform is not None:
                choice = jnp.where(explore_uniform, 0, choice)
            action = jnp.take_along_axis(cands, choice[:, None, None], 1)[:, 0]
            chosen = jax.tree.map(lambda x: jnp.take_along_axis(x, choice[:, None], 1)[:, 0], rep)
            info.update(report=chosen, shield_override=(choice != 0).astype(jnp.float32),
                        shield_infeasible=infeasible.astype(jnp.float32))
        else:
            action = default
            if self.model is not None:
                info["report"] = self.report(model_params, obs["state"], z, action, noise_model)
        return action, z, info

    def test_action(self, params: AgentParams, model_params, obs, noise_model, rng):
        """The test protocol's action (E, A) alone: `act` with the actor's mean and, for the
        eirm family, the monitor and shield over the candidates. The deployed step
        (`eirm_jax.deploy`), reproduce's CT and the act benchmarks time it; `evaluate` calls
        `act` itself, as it also logs the monitor's report."""
        return self.act(params, model_params, obs, rng, deterministic=True,
                        noise_model=noise_model)[0]

    # ------------------------------------------------------------------ world model
    def _model_batch(self, ts: TrainState, rng) -> WorldModelBatch:
        m = self.model.config
        n, b = m.ensemble_size, m.batch_size
        t = ts.real.sample(rng, n * b, self.groups)  # bootstrap: with replacement, per member
        z = jax.lax.stop_gradient(self.nets.encode(ts.params.encoder, t.image, t.ranges))
        target = t.next_state if m.target == "noisy" else t.next_true_state
        next_z = (jax.lax.stop_gradient(self.nets.encode(ts.params.encoder, t.next_image,
                                                         t.next_ranges))
                  if self.predict_latent else None)
        batch = WorldModelBatch(state=t.state, latent=z, action=t.action,
                                delta=target - t.state, cost=t.cost, termination=t.collision,
                                mask=t.mask,
                                context=self.model_context(self.regimes.model(t.regime)),
                                next_latent=next_z)
        return jax.tree.map(lambda x: x.reshape((n, b) + x.shape[1:]), batch)

    def _train_model(self, ts: TrainState, rng):
        def body(mts, k):
            return self.model.train_step(mts, self._model_batch(ts.replace(model=mts), k))
        mts, metrics = jax.lax.scan(body, ts.model,
                                    jax.random.split(rng, self.config.model_updates_per_iteration))
        return mts, jax.tree.map(jnp.mean, metrics)

    def _rollouts(self, ts: TrainState, rng) -> VirtualBuffer:
        """Synthetic transitions (eq. 18) branched from real states into the virtual buffer.

        The visual latent and the image pair stay those of the real source transition over the
        short horizon; the model predicts the low-dimensional state, cost and termination. With
        --model-latent it also predicts the next latent, which a synthetic sample's target reads
        instead of the real next image (its input image stays the source's, exact at the default
        horizon of 1).

        Two consequences are handled here. (1) A source whose real step ended the episode (a
        collision or a success) has for its next image the terminal frame, which no real
        transition ever bootstraps from; a synthetic step from it is kept only where the model
        also ends it (no bootstrap). (2) Success is judged on the true distance to the goal, as
        in the env: with the noisy-state model target the true next state is estimated by taking
        the source's noise offset back out (under `high` noise the bias alone moves the noisy
        goal distance by up to 2 m, which would hand out the success reward in the wrong place).
        """
        c = self.config
        cfg = self.base_env.config
        k_idx, k_roll = jax.random.split(rng)
        g = self.groups
        row, env, mask = ts.real.sample_index(k_idx, g, c.rollout_batch // g)  # (G, R / G)
        t = ts.real.gather_grouped(g, row, env, mask)  # flat (R, ...)
        z = jax.lax.stop_gradient(self.nets.encode(ts.params.encoder, t.image, t.ranges))
        offset = t.state - t.true_state  # the source step's noise
        source_ended = t.terminal  # (1) above
        mparams = ts.model.params
        noise_model = self.regimes.model(t.regime)  # the source episodes' declared noise
        d_max = self.goal_distance_scale  # eq. 7's, one for all the agent's scenes

        context = self.model_context(noise_model)
        dd = GOAL_DISTANCE

        def policy(k, s, latent):
            return self.nets.policy(ts.params.actor, self.nets.features(latent, s)).sample(seed=k)

        # out["next_state"] is s~ + the predicted delta: the next noisy state (target "noisy";
        # its true counterpart estimated with the source's offset) or the next true state
        # (target "true"), which gets the source's noise back for the agent's (model's) input
        noisy_target = self.model.config.target == "noisy"
        next_input = None if noisy_target else (lambda out, s: out["next_state"] + offset)
        traj = self.model.rollout(mparams, k_roll, t.state, z, policy, c.rollout_horizon,
                                  context=context, next_input=next_input)  # (h, R, ...)
        s, a = traj["state"], traj["action"]
        if noisy_target:
            nxt = traj["next_state"]
            nxt_true = nxt - offset
        else:
            nxt_true = traj["next_state"]
            nxt = nxt_true + offset
        s_true = jnp.concatenate([t.true_state[None], nxt_true[:-1]], 0)
        dd_now = s[..., dd] if noisy_target else s_true[..., dd]
        mean_next_dd = s[..., dd] + traj["mean_delta"][..., dd]
        termination, cost_p = traj["termination"], traj["cost_probability"]
        cmd = jax.vmap(jax.vmap(self.base_env.commands))(a)
        # the env's own success rule and reward (envs.nav_env), on the model's prediction
        success = reached_goal(cfg, nxt_true[..., dd] * d_max, termination > 0.5)
        reward, _ = task_reward(cfg, dd_now * d_max, mean_next_dd * d_max, cmd, success,
                                termination)
        terminal = jnp.maximum(success.astype(jnp.float32), termination)
        # a step is live until a predicted termination; a source that ended its episode keeps
        # only the steps the model ends too ((1) above)
        alive = t.mask * jnp.cumprod(jnp.concatenate(
            [jnp.ones_like(terminal[:1]), 1.0 - terminal[:-1]], 0), axis=0)
        keep = alive * jnp.where(source_ended > 0, terminal, 1.0)
        if c.method.constraint == "risk":  # with the predicted cost as its c_t
            pl = jax.vmap(lambda si, ai: self.report(mparams, si, z, ai, noise_model)
                          .protection_level)(s, a)
            risk = self.eirm_from_pl(pl, cost_p)
        else:
            risk = cost_p
        latent = {"next_latent": traj["next_latent"]} if self.predict_latent else {}
        traj = dict(state=s, true_state=s_true, action=a, reward=reward, cost=cost_p, risk=risk,
                    collision=termination, next_state=nxt, next_true_state=nxt_true,
                    terminal=terminal, alive=keep, **latent)
        h = c.rollout_horizon
        per = c.rollout_batch // g

        def grouped(x):  # (h, R, ...) -> (G, h * R / G, ...)
            x = x.reshape((h, g, per) + x.shape[2:])
            return jnp.moveaxis(x, 1, 0).reshape((g, h * per) + x.shape[3:])

        traj = jax.tree.map(grouped, traj)
        usable = traj.pop("alive") > 0
        tile = lambda x: jnp.tile(x, (1, h))  # noqa: E731  (G, R / G) -> (G, h * R / G)
        # a step after a predicted termination, or from an invalid source, is never sampled
        time = jnp.where(usable, tile(ts.real.time[row]), -(2 ** 30))
        return ts.virtual.add(row=tile(row), env=tile(env), time=time, **traj)

    # ------------------------------------------------------------------ actor-critic
    def _sample_batch(self, ts: TrainState, rng) -> Transitions:
        k_real, k_virt = jax.random.split(rng)
        c = self.config
        real = ts.real.sample(k_real, self.n_real, self.groups, c.n_step, c.gamma, c.cost_gamma)
        if self.n_virtual == 0:
            return real
        virtual = ts.virtual.sample(k_virt, self.n_virtual, ts.real, ts.iteration)
        if virtual.next_latent is not None:  # real samples bootstrap from their next image
            real = real.replace(next_latent=jnp.zeros(
                (self.n_real,) + virtual.next_latent.shape[1:], virtual.next_latent.dtype))
        return concat(real, virtual)

    def _update(self, ts: TrainState, rng):
        """One SAC-Lagrangian update (critics with encoder, actor, temperature, targets)."""
        c = self.config
        nets = self.nets
        k_batch, k_next, k_pi, k_aug, k_aug_next = jax.random.split(rng, 5)
        batch = self._sample_batch(ts, k_batch)
        p = ts.params
        alpha = jnp.exp(p.log_alpha)
        # DrQ: independent random shifts of the observation and the bootstrap observation
        image = random_shift(k_aug, batch.image, c.augment_pad)
        next_image = random_shift(k_aug_next, batch.next_image, c.augment_pad)

        # targets, with the EMA encoder, bootstrapped `steps` real steps ahead; a synthetic
        # sample of a latent-predicting model from the latent the model predicts for its action
        z_next = nets.encode(p.target_encoder, next_image, batch.next_ranges)
        if batch.next_latent is not None:
            z_next = jnp.where(batch.virtual[:, None] > 0, batch.next_latent, z_next)
        f_next = nets.features(z_next, batch.next_state)
        next_dist = nets.policy(p.actor, f_next)
        a_next, logp_next = next_dist.sample_and_log_prob(seed=k_next)
        # the three target critics in one pass: (Q_1', Q_2', Q_c')
        q3_next = nets.critic.apply(p.target_critic, f_next, a_next)
        q_next = jnp.min(q3_next[REWARD_MEMBERS], 0)
        y = losses.soft_td_target(batch.reward, batch.terminal, q_next, logp_next, alpha, c.gamma,
                                  batch.steps)
        qc_next = q3_next[COST_MEMBER]
        y_c = losses.cost_td_target(batch.risk, batch.terminal, qc_next, c.cost_gamma,
                                    failure=batch.collision * batch.terminal, steps=batch.steps)

        def critic_objective(trainable):
            # the encoder and the three critics (one ensemble) under one loss; an unconstrained
            # algorithm leaves the cost member untrained (its gradient is zero)
            enc, critic = trainable
            z = nets.encode(enc, image, batch.ranges)
            f = nets.features(z, batch.state)
            q3 = nets.critic.apply(critic, f, batch.action)
            q = q3[REWARD_MEMBERS]
            loss = losses.critic_loss(q, y, batch.mask)
            c_loss = (losses.cost_critic_loss(q3[COST_MEMBER], y_c, batch.mask) if c.constrained
                      else 0.0)
            return loss + c_loss, (z, q, loss, c_loss)

        (encoder, critic), critic_opt, (_, (z, q, q_loss, c_loss)) = gradient_step(
            critic_objective, (p.encoder, p.critic), self.critic_tx, ts.critic_opt)

        feats = nets.features(jax.lax.stop_gradient(z), batch.state)  # the actor never trains z

        def actor_objective(actor):
            dist = nets.policy(actor, feats)
            a, logp = dist.sample_and_log_prob(seed=k_pi)
            q3_pi = nets.critic.apply(critic, feats, a)
            q_pi, qc_pi = jnp.min(q3_pi[REWARD_MEMBERS], 0), q3_pi[COST_MEMBER]
            return losses.actor_loss(logp, q_pi, qc_pi, alpha, ts.beta, batch.mask), logp

        actor, actor_opt, (a_loss, logp) = gradient_step(actor_objective, p.actor,
                                                         self.actor_tx, ts.actor_opt)

        def alpha_objective(log_alpha):
            return losses.alpha_loss(log_alpha, logp, self.target_entropy, batch.mask), None

        log_alpha, alpha_opt, (al_loss, _) = gradient_step(alpha_objective, p.log_alpha,
                                                           self.alpha_tx, ts.alpha_opt)

        ema = lambda new, old: optax.incremental_update(new, old, c.tau)  # noqa: E731
        params = AgentParams(
            encoder=encoder, actor=actor, critic=critic,
            target_encoder=ema(encoder, p.target_encoder),
            target_critic=ema(critic, p.target_critic),
            log_alpha=log_alpha)
        metrics = {"loss/critic": q_loss, "loss/cost_critic": c_loss, "loss/actor": a_loss,
                   "loss/alpha": al_loss, "alpha": alpha, "q_mean": losses.masked_mean(
                       jnp.mean(q, 0), batch.mask),
                   "entropy": -losses.masked_mean(logp, batch.mask),
                   "risk_batch_mean": losses.masked_mean(batch.risk, batch.mask)}
        return ts.replace(params=params, critic_opt=critic_opt, actor_opt=actor_opt,
                          alpha_opt=alpha_opt), metrics

    # ------------------------------------------------------------------ one iteration
    def scheduled_regime(self, iteration) -> jax.Array:
        """Noise regime of the episodes that start at `iteration`: --inject inside
        --inject-window (fractions of --total-steps), --noise elsewhere (paper Fig. 6)."""
        c = self.config
        if not c.injecting:
            return jnp.int32(self.base_regime)
        progress = iteration.astype(jnp.float32) * self.num_envs / c.total_steps
        inside = (progress >= c.inject_window[0]) & (progress < c.inject_window[1])
        return jnp.where(inside, self.inject_regime, self.base_regime).astype(jnp.int32)

    def iteration(self, ts: TrainState, _=None):
        c = self.config
        rng, k_act, k_model, k_roll, k_upd = jax.random.split(ts.rng, 5)
        obs = ts.env.obs
        warm = ts.iteration * self.num_envs < c.warmup_steps
        mparams = ts.model.params if ts.model is not None else None
        noise_model = ts.env.info["noise_model"]
        action, z, info = self.act(ts.params, mparams, obs, k_act, deterministic=False,
                                   explore_uniform=jnp.broadcast_to(warm, (self.num_envs,)),
                                   noise_model=noise_model)
        regime = self.scheduled_regime(ts.iteration)
        new_env = self.step_envs(ts.env, action, regime)
        valid = 1.0 - new_env.info["first"]
        terminal = new_env.done * (1.0 - new_env.info["truncation"])
        # the executed action's constraint signal: EIRM of its PL with the observed cost as c_t
        # (eirm family, smbpo), else the env cost; stored, as a reward is, for the cost critic
        if c.model_based:
            rep = info["report"]
            step_eirm = self.eirm_from_pl(rep.protection_level, new_env.cost)
        # "env_cost" (sac_lag) stores c; unconstrained algorithms store it and never read it
        step_risk = step_eirm if c.method.constraint == "risk" else new_env.cost
        real = ts.real.add(
            time=ts.iteration, frame=obs["image"][:, -1], state=obs["state"],
            true_state=ts.env.info["true_state"], episode_step=ts.env.info["step"],
            action=action, reward=new_env.reward, cost=new_env.cost, risk=step_risk,
            regime=noise_model.regime, collision=new_env.metrics["collision"], terminal=terminal,
            valid=valid, ranges=obs["ranges"] if self.range_size else None)
        ret = ts.episode_return + new_env.reward * valid
        finished = new_env.done * valid
        metrics = {
            "episodes": jnp.sum(finished),
            "episode_return_sum": jnp.sum(ret * finished),
            "successes": jnp.sum(new_env.metrics["success"] * finished),
            "collisions": jnp.sum(new_env.metrics["collision"] * finished),
            "env_cost": losses.masked_mean(new_env.cost, valid),
            "injected": jnp.mean((noise_model.regime == self.inject_regime).astype(jnp.float32)
                                 ) if c.injecting else jnp.float32(0.0),
        }
        ts = ts.replace(env=new_env, real=real, episode_return=ret * (1.0 - new_env.done),
                        rng=rng)

        # on-policy per-step risk of the executed actions: the dual step's E[EIRM] (eq. 29);
        # the means skip the auto-reset calls (their action is ignored)
        if c.model_based:
            metrics.update(pl_mean=losses.masked_mean(rep.protection_level, valid),
                           alert_rate=losses.masked_mean(rep.alert.astype(jnp.float32), valid),
                           eirm_mean=losses.masked_mean(step_eirm, valid),
                           predicted_cost=losses.masked_mean(rep.cost, valid))
            if c.shield:
                metrics.update(shield_override=losses.masked_mean(info["shield_override"], valid),
                               shield_infeasible=losses.masked_mean(info["shield_infeasible"],
                                                                    valid))

        if self.model is not None:
            target = (new_env.obs["state"] if c.model_target == "noisy"
                      else new_env.info["true_state"])
            mp = self.model.update_normalizers(ts.model.params, obs["state"], z, action,
                                               target - obs["state"], valid)
            ts = ts.replace(model=ts.model.replace(params=mp))
            mts, model_metrics = self._train_model(ts, k_model)
            ts = ts.replace(model=mts)
            metrics.update(model_metrics)
            if self.n_virtual:  # synthetic transitions only where the batches use them
                ts = ts.replace(virtual=self._rollouts(ts, k_roll))

        learning = ~warm

        def learn(ts):
            ts, m = jax.lax.scan(self._update, ts,
                                 jax.random.split(k_upd, c.updates_per_iteration))
            m = jax.tree.map(jnp.mean, m)
            beta = ts.beta
            if c.constrained:
                beta = im.dual_update(beta, losses.masked_mean(step_risk, valid),
                                      c.dual_epsilon, c.dual_lr)
            return ts.replace(beta=beta), m

        # jitted, so that `skip` (which needs the metrics' shapes) and `cond` share one trace
        learn = jax.jit(learn)

        def skip(ts):
            shapes = jax.eval_shape(learn, ts)[1]
            return ts, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

        ts, learn_metrics = jax.lax.cond(learning, learn, skip, ts)
        metrics.update(learn_metrics)
        metrics.update(beta=ts.beta, learning=learning.astype(jnp.float32))
        return ts.replace(iteration=ts.iteration + 1), metrics

    def partition_specs(self, state_shapes, seed_axis: bool = False):
        """Where each leaf of a `TrainState` lives on a ("data",) mesh: environments, the real
        buffer's env axis and the virtual buffer's group axis are split; parameters, optimiser
        states, beta, RNG and counters are replicated (gradients are averaged by the compiler)."""
        from jax.sharding import PartitionSpec as P

        def spec(path, leaf):
            names = [getattr(k, "name", getattr(k, "key", None)) for k in path]
            lead = (None,) if seed_axis else ()
            if names[0] in ("env", "episode_return"):
                axis = 0
            elif names[0] == "real" and names[1] in PER_ENV_FIELDS:
                axis = 1
            elif names[0] == "virtual" and names[1] not in ("cursor", "count"):
                axis = 0
            else:
                return P()
            parts = [None] * (leaf.ndim - len(lead))
            parts[axis] = "data"
            return P(*lead, *parts)

        return jax.tree_util.tree_map_with_path(spec, state_shapes)

    def chunk(self, ts: TrainState):
        """`iterations_per_chunk` iterations in one `lax.scan`; per-iteration metrics stacked."""
        self.traces["chunk"] += 1  # runs once per trace: counts the chunk's compilations
        return jax.lax.scan(self.iteration, ts, None, length=self.config.iterations_per_chunk)


def build(trainer, seeds, devices: Optional[int] = None):
    """Jitted `init(keys)` and `chunk(state)` over a ("data",) mesh of `devices` devices (default
    all), with the state's shardings. The program is the same for any number of devices. In a
    multi-process run (eirm_jax.distributed) `jax.devices()` lists the devices of every process
    and the mesh spans them all; each process holds the environments and replay shards of its
    own devices."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    available = jax.devices()
    n = devices or len(available)
    if n > len(available):
        raise ValueError(f"--devices={n} is invalid; allowed: 1 to {len(available)} "
                         f"(the devices jax sees: {len(available)})")
    if jax.process_count() > 1 and n != len(available):
        raise ValueError(f"--devices={n} is invalid; allowed: {len(available)}, every device of "
                         f"the {jax.process_count()} processes (a multi-process mesh spans them "
                         "all)")
    if trainer.groups % n:
        raise ValueError(
            f"--devices={n} is invalid; allowed: a divisor of {trainer.groups}, the replay group "
            "count gcd(num_envs, real/virtual batch, rollout batch, ensemble batch)")
    if trainer.vec is not None and min(trainer.vec.sizes) % n:
        raise ValueError(
            f"--devices={n} is invalid; allowed: a divisor of {min(trainer.vec.sizes)}, the envs "
            f"of each scene's group ({len(trainer.vec.sizes)} scenes share --num-envs="
            f"{trainer.num_envs})")
    mesh = Mesh(np.array(available[:n]), ("data",))
    multi = len(seeds) > 1
    init_fn = jax.vmap(trainer.init) if multi else trainer.init
    chunk_fn = jax.vmap(trainer.chunk) if multi else trainer.chunk
    if n > 1:  # traced in the mesh, so that the fused camera renders each device's own envs
        init_fn, chunk_fn = _in_mesh(init_fn, mesh), _in_mesh(chunk_fn, mesh)
    keys = jax.numpy.stack([jax.random.PRNGKey(s) for s in seeds])
    keys = keys if multi else keys[0]
    specs = trainer.partition_specs(jax.eval_shape(init_fn, keys), seed_axis=multi)
    shardings = jax.tree.map(lambda sp: NamedSharding(mesh, sp), specs)
    replicated = NamedSharding(mesh, PartitionSpec())
    init = jax.jit(init_fn, out_shardings=shardings)
    chunk = jax.jit(chunk_fn, in_shardings=(shardings,), out_shardings=(shardings, replicated),
                    donate_argnums=0)
    return init, chunk, keys, mesh


def _in_mesh(fn, mesh):
    """`fn` traced inside `mesh`'s abstract mesh (what `envs.fused_camera.sharded` reads)."""
    @functools.wraps(fn)
    def traced(*args):
        with jax.sharding.use_abstract_mesh(mesh.abstract_mesh):
            return fn(*args)
    return traced


RUN_ONLY_FIELDS = frozenset({
    "out", "resume", "checkpoint_every", "checkpoint_buffers", "keep_checkpoints", "tensorboard",
    "time_limit_s",
    "eval_every", "eval_episodes", "eval_noise", "peer_timeout_s", "startup_timeout_s"})
"""Config fields that change what a run does with its programs, never the programs themselves
(total_steps too, unless a noise injection window is set in fractions of it)."""

_PROGRAMS: "collections.OrderedDict[tuple, tuple]" = collections.OrderedDict()
_KEEP_PROGRAMS = 4


def programs(config: TrainConfig, devices: Optional[int] = None):
    """`(trainer, (init, chunk, keys, mesh))` for a resolved config: a `Trainer` and its `build`,
    shared by every run of this process whose config differs only in `RUN_ONLY_FIELDS`, so that
    a resumed run, a second run or a test of a run just trained (the CLI, a notebook, the
    reproduction) reuses the compiled programs instead of tracing and compiling them again. The
    persistent compilation cache does not cover that reliably: XLA's module for the same program
    can differ between two traces of one process (jax numbers its private functions in order of
    creation), and then misses the cache. The newest few configs are kept; a multi-process run
    is never cached (its programs are compiled ahead, with barriers)."""
    fields = dataclasses.asdict(config)
    for name in RUN_ONLY_FIELDS:
        fields.pop(name, None)
    if not config.injecting:
        fields.pop("total_steps", None)
    key = (json.dumps(fields, sort_keys=True, default=str), devices or len(jax.devices()),
           jax.process_count())
    if key in _PROGRAMS:
        _PROGRAMS.move_to_end(key)
        return _PROGRAMS[key]
    trainer = Trainer(config)
    built = (trainer, build(trainer, config.seed_list, devices))
    if jax.process_count() == 1:
        _PROGRAMS[key] = built
        while len(_PROGRAMS) > _KEEP_PROGRAMS:
            _PROGRAMS.popitem(last=False)
    return built
