"""Auto-reset for vectorised training.

`AutoReset(env).step` ends an episode the EnvPool way: the step that returns `done = 1` carries
the true terminal observation (so a truncated episode can be bootstrapped from it), and the
*next* call starts a new episode instead of stepping, ignoring its action and returning the new
episode's first observation with `info["first"] = 1`. Each call therefore renders exactly one
frame per environment; resetting inside the terminal step would render two (under `vmap` both
branches of a conditional run). A learner must not store the transition whose `next` state has
`info["first"] = 1`: it joins two episodes.

`SceneGroups` steps env groups of several scenes as one batch (training on several scenes).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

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


def _concat(parts):
    return jax.tree.map(lambda *xs: jnp.concatenate(xs, 0), *parts)


@struct.dataclass
class GroupedState:
    """The batched states of env groups of different scenes (`SceneGroups`), one per scene.

    Scenes with different geoms have differently shaped MJX data, so they cannot share one
    vmap; what a learner reads (obs, reward, cost, done, metrics and the info every scene shares
    in shape) is the groups' arrays concatenated along the env axis, in group order. Per-scene
    info (the pedestrians' state, for one) stays in `groups`."""

    groups: tuple

    @property
    def obs(self):
        return _concat([g.obs for g in self.groups])

    @property
    def reward(self):
        return jnp.concatenate([g.reward for g in self.groups])

    @property
    def cost(self):
        return jnp.concatenate([g.cost for g in self.groups])

    @property
    def done(self):
        return jnp.concatenate([g.done for g in self.groups])

    @property
    def metrics(self):
        return _concat([g.metrics for g in self.groups])

    @property
    def info(self):
        def shape(x):
            return jax.tree.map(lambda a: (a.shape[1:], a.dtype), x)

        first = self.groups[0].info
        shared = [k for k in first if all(
            k in g.info and jax.tree.structure(g.info[k]) == jax.tree.structure(first[k])
            and shape(g.info[k]) == shape(first[k]) for g in self.groups)]
        return {k: _concat([g.info[k] for g in self.groups]) for k in shared}


class SceneGroups:
    """Env groups of several scenes stepped as one vectorised env: `reset(keys)` and
    `step(state, actions, regime)` take and return the whole batch (envs `sizes[0]` of the first
    scene, then `sizes[1]` of the second, ...), each group under its own `vmap` of `AutoReset`.
    The scenes must agree in everything the learner sees (observation shapes, the task's
    config); only their geometry differs."""

    def __init__(self, scene_envs, sizes):
        if len(scene_envs) != len(sizes) or not scene_envs or min(sizes) <= 0:
            raise ValueError(f"SceneGroups needs one positive group size per scene; got "
                             f"{len(scene_envs)} scenes and sizes {list(sizes)}")
        self.envs = [e if isinstance(e, AutoReset) else AutoReset(e) for e in scene_envs]
        self.sizes = tuple(int(n) for n in sizes)
        self.offsets = tuple(int(x) for x in np.cumsum((0,) + self.sizes)[:-1])
        shapes = [e.observation_size for e in self.envs]
        if any(s != shapes[0] for s in shapes):
            raise ValueError("the scenes of one run must give observations of one shape; got "
                             + "; ".join(f"{e.spec.name} {s}" for e, s in zip(self.envs, shapes)))

    @property
    def num_envs(self) -> int:
        return sum(self.sizes)

    def _split(self, x):
        return [x[o:o + n] for o, n in zip(self.offsets, self.sizes)]

    def reset(self, keys: jax.Array, regime=None) -> GroupedState:
        return GroupedState(groups=tuple(
            jax.vmap(e.reset, in_axes=(0, None))(k, regime)
            for e, k in zip(self.envs, self._split(keys))))

    def step(self, state: GroupedState, action: jax.Array, regime=None) -> GroupedState:
        return GroupedState(groups=tuple(
            jax.vmap(e.step, in_axes=(0, 0, None))(s, a, regime)
            for e, s, a in zip(self.envs, state.groups, self._split(action))))
