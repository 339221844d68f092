"""Auto-reset for vectorised training.

`AutoReset(env).step` ends an episode the EnvPool way: the step that returns `done = 1` carries
the true terminal observation (so a truncated episode can be bootstrapped from it), and the
*next* call starts a new episode instead of stepping, ignoring its action and returning the new
episode's first observation with `info["first"] = 1`. Each call therefore renders exactly one
frame per environment; resetting inside the terminal step would render two (under `vmap` both
branches of a conditional run). A learner must not store the transition whose `next` state has
`info["first"] = 1`: it joins two episodes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.nav_env import NavEnv, State


class AutoReset:
    """Wraps a `NavEnv`; vmap `reset` and `step` over environments."""

    def __init__(self, env: NavEnv):
        self.env = env

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, rng: jax.Array, regime=None) -> State:
        state = self.env.reset(rng, regime)
        return self._mark(state, jnp.float32(1.0))

    def step(self, state: State, action: jax.Array, regime=None) -> State:
        """One step, or the start of a new episode (under noise `regime`, default the env's)
        where the last call returned done."""
        env = self.env
        needs_reset = state.done > 0
        k_reset, k_keep = jax.random.split(state.info["rng"])
        stepping = state.replace(info={k: v for k, v in state.info.items() if k != "first"})
        moved = env._move(stepping, action)
        started = env._start(k_reset, regime)
        # carry the stepping branch's key forward; the reset branch has its own
        moved[1]["rng"] = k_keep
        data, info = jax.tree.map(lambda a, b: jnp.where(needs_reset, a, b), started, moved)
        new = env._sense(data, info, state.obs.get("image"), needs_reset)
        return self._mark(new, needs_reset.astype(jnp.float32))

    @staticmethod
    def _mark(state: State, first) -> State:
        info = dict(state.info)
        info["first"] = first
        return state.replace(info=info)
