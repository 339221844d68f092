"""Moving obstacles (pedestrians): constant-speed walkers that turn back at their lane's walls.

Each mover walks in a straight line at a speed drawn per episode from its `speed_range`
(U(0.5, 1.5) m/s for the canteen's pedestrians, paper Sec. III-A) and reflects off the edges of
its lane rectangle, the way a person turns at a wall. A mover of speed range (0, 0) stands where
its episode put it: `office_walls`'s partition walls, placed anew every episode. A mover with a
`yield_distance` (the canteen's pedestrians) stops for a control period while the robot stands
in its way, as a person stops for a robot, and walks on at its speed once the way is clear.
Pure and jittable; the env writes the positions into the mocap bodies before every physics step.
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

    def __init__(self, specs: tuple[MoverSpec, ...], reach=0.0):
        """`reach` (scalar or (M,)): how close across its heading (m) the robot's centre must
        be to a mover's path for it to stop: the robot's and the mover's radii together."""
        self.count = len(specs)
        self.yield_distance = np.array([s.yield_distance for s in specs], np.float32)
        self.reach = np.broadcast_to(np.asarray(reach, np.float32), (self.count,)).copy()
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

    def blocked(self, state: MoverState, robot: jax.Array) -> jax.Array:
        """(M,) bool: the movers that the robot at `robot` (2,) stands in the way of: its centre
        ahead of theirs along their heading by at most their yield distance, and within their
        reach across it."""
        offset = robot - state.position  # (M, 2)
        speed = jnp.linalg.norm(state.velocity, axis=-1)
        heading = state.velocity / jnp.maximum(speed, 1e-9)[:, None]
        ahead = jnp.sum(offset * heading, -1)
        across = jnp.abs(offset[:, 0] * heading[:, 1] - offset[:, 1] * heading[:, 0])
        return ((speed > 0) & (ahead > 0) & (ahead <= self.yield_distance)
                & (across <= self.reach))

    def advance(self, state: MoverState, dt: float, robot=None) -> MoverState:
        """Moves every walker for `dt` seconds, reflecting at the lane edges; with `robot` (2,),
        the robot's position, a walker it stands in the way of (`blocked`) waits instead."""
        step = state.velocity * dt
        if robot is not None and self.count and np.any(self.yield_distance > 0):
            step = jnp.where(self.blocked(state, robot)[:, None], 0.0, step)
        p = state.position + step
        v = state.velocity
        over, under = p > self.hi, p < self.lo
        p = jnp.where(over, 2 * self.hi - p, jnp.where(under, 2 * self.lo - p, p))
        v = jnp.where(over & (v > 0) | under & (v < 0), -v, v)
        return MoverState(position=jnp.clip(p, self.lo, self.hi), velocity=v)
