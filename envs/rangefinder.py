"""The rangefinder: a horizontal ring of rays from the chassis centre (SPEC section 3).

`clearance` is the distance from the chassis outline to the nearest obstacle: along each ray,
the hit distance minus the chassis extent in that direction, minimised over rays. The chassis
touches an obstacle when the clearance falls to zero; the safety constraint of the CMDP is
h(s) = clearance - margin, violated (cost c = 1) when h(s) <= 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.camera import rotate_yaw
from envs.raycast import RayCaster


def chassis_extent(angles: np.ndarray, half_length: float, half_width: float) -> np.ndarray:
    """Distance from the centre of a half_length x half_width rectangle to its edge along each
    body-frame direction `angles`."""
    c, s = np.abs(np.cos(angles)), np.abs(np.sin(angles))
    with np.errstate(divide="ignore"):
        return np.minimum(np.where(c > 0, half_length / c, np.inf),
                          np.where(s > 0, half_width / s, np.inf))


class Rangefinder:
    """`num_rays` evenly spaced horizontal rays against the obstacle geoms."""

    def __init__(self, model: mujoco.MjModel, geom_ids, num_rays: int, max_range: float,
                 half_length: float, half_width: float):
        self.caster = RayCaster(model, geom_ids)
        self.num_rays = int(num_rays)
        self.max_range = float(max_range)
        self.angles = (np.arange(num_rays) * 2 * np.pi / num_rays).astype(np.float32)
        self.directions = np.stack(
            [np.cos(self.angles), np.sin(self.angles), np.zeros_like(self.angles)], -1
        ).astype(np.float32)
        self.extent = chassis_extent(self.angles, half_length, half_width).astype(np.float32)

    def ranges(self, xpos, xmat, position: jax.Array, yaw: jax.Array) -> jax.Array:
        """Hit distance along each ray (num_rays,), capped at `max_range`."""
        dirs = rotate_yaw(jnp.asarray(self.directions), yaw)
        t, _ = self.caster.distance(xpos, xmat, position, dirs)
        return jnp.minimum(t, self.max_range)

    def clearance(self, ranges: jax.Array) -> jax.Array:
        """Distance from the chassis outline to the nearest hit."""
        return jnp.min(ranges - self.extent)
