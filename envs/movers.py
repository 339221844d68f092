"""Moving obstacles (pedestrians): constant-speed walkers that turn back at their lane's walls.

Each mover walks in a straight line at a speed drawn per episode from its `speed_range`
(U(0.5, 1.5) m/s for the canteen's pedestrians, paper Sec. III-A) and reflects off the edges of
its lane rectangle, the way a person turns at a wall. A mover of speed range (0, 0) stands where
its episode put it: `office_walls`'s partition walls, placed anew every episode. Pure and
jittable; the env writes the positions into the mocap bodies before every physics step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.scene import MoverSpec

_CANDIDATES = 16


@struct.dataclass
class MoverState:
    position: jax.Array  # (M, 2)
    velocity: jax.Array  # (M, 2)


class Movers:
    """The moving obstacles of one scene."""

    def __init__(self, specs: tuple[MoverSpec, ...]):
        self.count = len(specs)
        lanes = np.array([s.lane for s in specs], np.float32).reshape(-1, 4)
        self.lo = np.stack([lanes[:, 0], lanes[:, 2]], -1)  # (M, 2)
        self.hi = np.stack([lanes[:, 1], lanes[:, 3]], -1)
        self.axis = np.array([{"x": 0, "y": 1, "free": 2}[s.axis] for s in specs], np.int32)
        self.speed = np.array([s.speed_range for s in specs], np.float32).reshape(-1, 2)

    def reset(self, rng: jax.Array, avoid: jax.Array, min_distance: float) -> MoverState:
        """Random positions in the lanes (kept `min_distance` from every point of `avoid`, (2,)
        or (P, 2), where the lane allows), speeds and headings."""
        m = self.count
        k_pos, k_speed, k_dir = jax.random.split(rng, 3)
        u = jax.random.uniform(k_pos, (m, _CANDIDATES, 2))
        cand = self.lo[:, None] + u * (self.hi - self.lo)[:, None]  # (M, K, 2)
        avoid = jnp.reshape(avoid, (-1, 2))
        dist = jnp.min(jnp.linalg.norm(cand[:, :, None] - avoid, axis=-1), -1)  # (M, K)
        # the first candidate far enough away, else the farthest one
        score = jnp.where(dist >= min_distance, 1e6 - jnp.arange(_CANDIDATES), dist)
        position = jnp.take_along_axis(cand, jnp.argmax(score, 1)[:, None, None], 1)[:, 0]
        speed = jax.random.uniform(k_speed, (m,), minval=self.speed[:, 0], maxval=self.speed[:, 1])
        angle = jax.random.uniform(k_dir, (m,), maxval=2 * jnp.pi)
        sign = jnp.where(angle < jnp.pi, 1.0, -1.0)
        heading = jnp.where(
            (self.axis == 0)[:, None], jnp.stack([sign, jnp.zeros(m)], -1),
            jnp.where((self.axis == 1)[:, None], jnp.stack([jnp.zeros(m), sign], -1),
                      jnp.stack([jnp.cos(angle), jnp.sin(angle)], -1)))
        return MoverState(position=position, velocity=heading * speed[:, None])

    def advance(self, state: MoverState, dt: float) -> MoverState:
        """Moves every walker for `dt` seconds, reflecting at the lane edges."""
        p = state.position + state.velocity * dt
        v = state.velocity
        over, under = p > self.hi, p < self.lo
        p = jnp.where(over, 2 * self.hi - p, jnp.where(under, 2 * self.lo - p, p))
        v = jnp.where(over & (v > 0) | under & (v < 0), -v, v)
        return MoverState(position=jnp.clip(p, self.lo, self.hi), velocity=v)
