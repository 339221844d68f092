"""The fisheye RGB camera: equidistant projection, rendered by ray casting (SPEC section 3).

Camera frame: optical axis +x (the robot's forward), +y to the left, +z up. Image rows run top to
bottom, columns left to right. The equidistant fisheye maps a pixel at radius r (pixels, from the
image centre to the pixel centre) to the angle theta = r / f from the optical axis, with
f = (W / 2) / (fov / 2), so the field of view `fov_deg` spans the full image width, edge to edge.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.noise import add_pixel_noise
from envs.raycast import GEOM_PLANE, CulledCaster, RayCaster
from envs.shading import shading, tile_parity

BACKGROUND = np.array([196.0, 204.0, 214.0], np.float32)  # ceiling / beyond the walls
FLOOR_TILE = 0.5  # metres; a chequered floor gives vision a sense of motion and distance


def focal_length(width: int, fov_deg: float) -> float:
    """Pixels per radian of the equidistant model, so that `fov_deg` spans `width` pixels."""
    return (width / 2.0) / np.deg2rad(fov_deg / 2.0)


def fisheye_directions(height: int, width: int, fov_deg: float) -> np.ndarray:
    """Unit ray directions (H*W, 3) in the camera frame, row-major, optical axis +x."""
    if height <= 0 or width <= 0:
        raise ValueError(f"image size must be positive, got height={height}, width={width}")
    if not 0 < fov_deg < 360:
        raise ValueError(f"fov_deg={fov_deg} must be in (0, 360)")
    f = focal_length(width, fov_deg)
    v, u = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    x_img = u + 0.5 - width / 2.0  # right
    y_img = v + 0.5 - height / 2.0  # down
    r = np.hypot(x_img, y_img)
    theta = r / f
    phi = np.arctan2(y_img, x_img)
    dirs = np.stack(
        [np.cos(theta), -np.sin(theta) * np.cos(phi), -np.sin(theta) * np.sin(phi)], axis=-1
    )
    return dirs.reshape(-1, 3).astype(np.float32)


def rotate_yaw(vectors: jax.Array, yaw: jax.Array) -> jax.Array:
    """Rotates (..., 3) vectors about +z by `yaw`."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    x, y, z = vectors[..., 0], vectors[..., 1], vectors[..., 2]
    return jnp.stack([c * x - s * y, s * x + c * y, z], axis=-1)


CAMERA_METHODS = ("reference", "culled", "fused")
"""How `FisheyeCamera` renders: "reference" (`RayCaster`: every ray against every geom, then the
shading, in XLA), "culled" (`CulledCaster`: per-frame culling of the upright boxes, then the same
shading) and "fused" (`envs.fused_camera.FusedCamera`: pixels sorted by azimuth into blocks,
each block testing only the geoms whose footprints overlap its wedge, the nearest hit and the
shading in one Pallas kernel; CUDA GPUs, or interpreted on the CPU)."""


class FisheyeCamera:
    """Renders float RGB images in [0, 255] of the geoms `geom_ids` of `model`."""

    def __init__(self, model: mujoco.MjModel, geom_ids, height: int, width: int, fov_deg: float,
                 mount_height: float | None = None, method: str = "reference",
                 fused_block: int | None = None, fused_cull: bool = True):
        """`method`: one of `CAMERA_METHODS`. "culled" needs `mount_height`, the camera's fixed
        height over the floor; images of fewer than `CulledCaster.MIN_RAYS` pixels take the
        reference path even then, since brute force costs less there. `fused_block`: pixels per
        instance of the fused kernel (None: 4,096 on the CPU, whose interpreter runs a block per
        loop iteration and was fastest there at 4,096 (BENCHMARKS.md), 256 elsewhere);
        `fused_cull`: its per-block azimuth culling (exact)."""
        if method not in CAMERA_METHODS:
            raise ValueError(f"method={method!r} is invalid; allowed: {', '.join(CAMERA_METHODS)}")
        if method == "culled" and mount_height is None:
            raise ValueError("method='culled' needs mount_height (the camera's height over the "
                             "floor); allowed without it: reference, fused")
        self.height, self.width, self.fov_deg = int(height), int(width), float(fov_deg)
        self.caster = RayCaster(model, geom_ids)
        self.directions = fisheye_directions(self.height, self.width, self.fov_deg)
        self.colours = np.asarray(model.geom_rgba[:, :3] * 255.0, np.float32)
        self.is_plane = np.asarray(model.geom_type == GEOM_PLANE)
        use = method == "culled" and self.directions.shape[0] >= CulledCaster.MIN_RAYS
        self.culled = (CulledCaster(model, geom_ids, self.directions, float(mount_height))
                       if use else None)
        self.fused = None
        if method == "fused":
            from envs.fused_camera import FusedCamera

            if fused_block is None:
                fused_block = 4096 if jax.default_backend() == "cpu" else 256
            self.fused = FusedCamera(model, geom_ids, self.directions, self.colours, BACKGROUND,
                                     FLOOR_TILE, block=fused_block, cull=fused_cull)
        self.method = method if method != "culled" or use else "reference"

    def render(self, xpos: jax.Array, xmat: jax.Array, position: jax.Array, yaw: jax.Array
               ) -> jax.Array:
        """One frame (H, W, 3) float32 from a camera at `position` (3,) heading `yaw`."""
        if self.fused is not None:
            return self.fused.render(xpos, xmat, position, yaw).reshape(
                self.height, self.width, 3)
        dirs = rotate_yaw(jnp.asarray(self.directions), yaw)
        if self.culled is not None:  # the camera sits at its mount height: culling holds
            t, g = self.culled.distance(xpos, xmat, position, yaw)
        else:
            t, g = self.caster.distance(xpos, xmat, position, dirs)
        return self._shade(xpos, xmat, position, dirs, t, g).reshape(self.height, self.width, 3)

    def observe(self, xpos: jax.Array, xmat: jax.Array, position: jax.Array, yaw: jax.Array,
                rng: jax.Array, noise_std: float) -> jax.Array:
        """The observed frame (H, W, 3) uint8: `render` plus Gaussian pixel noise of std
        `noise_std` (SPEC section 4), quantised (`envs.noise.add_pixel_noise`). The fused
        camera adds the same noise inside its kernel and writes the uint8 frame itself."""
        if self.fused is not None:
            return self.fused.render_uint8(xpos, xmat, position, yaw, rng, noise_std).reshape(
                self.height, self.width, 3)
        return add_pixel_noise(rng, self.render(xpos, xmat, position, yaw), noise_std)

    def _shade(self, xpos, xmat, position, dirs, distance, geom) -> jax.Array:
        """(R, 3) colours of R rays `dirs` (world frame) from `position` that hit `geom` at
        `distance` (inf / -1: nothing)."""
        found = jnp.isfinite(distance)
        t = jnp.where(found, distance, 0.0)
        point = position + t[:, None] * dirs
        normal = self.caster.normal(xpos, xmat, point, geom)
        g = jnp.maximum(geom, 0)
        colour = jnp.asarray(self.colours)[g]
        on_floor = jnp.asarray(self.is_plane)[g]
        parity = tile_parity(point[:, 0], point[:, 1], FLOOR_TILE)
        light = shading(jnp.abs(jnp.sum(normal * dirs, axis=-1)), t, on_floor, parity)
        return jnp.where(found[:, None], colour * light[:, None], jnp.asarray(BACKGROUND))
