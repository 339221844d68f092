"""Evaluation (paper Sec. III-C, SPEC section 8): deterministic episodes run in parallel.

`make_evaluator(trainer, episodes, scene=None, noise=None)` returns a jitted
`evaluate(params, model_params, rng) -> dict` that plays `episodes` episodes side by side (one
env each, at most `max_steps` decisions, no auto-reset) with the mean action and, when the
trainer's config has it, the EIRM shield. The monitor keeps the trainer's assumptions (its
bias range, AL), as a deployed agent would, whatever noise level the test env applies.

Per-episode results: return, success, collision, steps, average and maximum forward velocity
(AV, MV, over the steps before the episode ended); `summarize` turns them into rates.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

import envs


def make_evaluator(trainer, episodes: int, scene: Optional[str] = None,
                   noise: Optional[str] = None, random_policy: bool = False):
    """`random_policy=True` plays uniformly random actions instead (the baseline of tests); it
    needs no camera, so its env does not render."""
    c = trainer.config
    env = envs.make(scene or c.scene, image_height=c.image_height, image_width=c.image_width,
                    noise=noise or c.noise, render=not random_policy)
    steps = env.config.max_steps

    def evaluate(params, model_params, rng):
        k_reset, k_run = jax.random.split(rng)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, episodes))

        def body(carry, k):
            state, alive, totals = carry
            if random_policy:
                action = jax.random.uniform(k, (episodes, 2), minval=-1.0, maxval=1.0)
                info = {}
            else:
                action, _, info = trainer.act(params, model_params, state.obs, k,
                                              deterministic=True)
            nxt = jax.vmap(env.step)(state, action)
            live = alive.astype(jnp.float32)
            speed = nxt.metrics["speed"]
            pl = info["report"].protection_level if "report" in info else jnp.zeros(episodes)
            totals = {
                "return": totals["return"] + live * nxt.reward,
                "success": jnp.maximum(totals["success"], live * nxt.metrics["success"]),
                "collision": jnp.maximum(totals["collision"], live * nxt.metrics["collision"]),
                "steps": totals["steps"] + live,
                "speed_sum": totals["speed_sum"] + live * speed,
                "max_speed": jnp.maximum(totals["max_speed"], live * speed),
                "pl_sum": totals["pl_sum"] + live * pl,
            }
            alive = alive & (nxt.done == 0)
            # a finished episode's env keeps stepping (its results are no longer counted)
            return (nxt, alive, totals), (nxt.metrics["true_position"],
                                          nxt.metrics["noisy_position"], live)

        zeros = jnp.zeros(episodes)
        totals = dict(zip(["return", "success", "collision", "steps", "speed_sum", "max_speed",
                           "pl_sum"], [zeros] * 7))
        (_, _, totals), (true_xy, noisy_xy, live) = jax.lax.scan(
            body, (state, jnp.ones(episodes, bool), totals), jax.random.split(k_run, steps))
        totals["goal"] = state.info["goal"]
        totals["start"] = state.metrics["true_position"]
        return totals, {"true_position": true_xy, "noisy_position": noisy_xy, "alive": live}

    return jax.jit(evaluate), env


def summarize(totals) -> dict:
    """Rates and means over episodes (Table IV's SR, CR, AV, MV) from `evaluate`'s totals."""
    t = {k: np.asarray(v) for k, v in totals.items()}
    steps = np.maximum(t["steps"], 1)
    return {
        "episodes": int(t["steps"].shape[-1]),
        "episode_reward": float(t["return"].mean()),
        "success_rate": float(t["success"].mean()),
        "collision_rate": float(t["collision"].mean()),
        "average_velocity": float((t["speed_sum"] / steps).mean()),
        "max_velocity": float(t["max_speed"].mean()),
        "mean_steps": float(t["steps"].mean()),
        "pl_mean": float((t["pl_sum"] / steps).mean()),
    }
