"""The camera's shading, shared by its XLA paths (envs.camera) and its fused kernel
(envs.fused_camera): written with plain jnp ops that Pallas's Triton lowering accepts."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def tile_parity(x: jax.Array, y: jax.Array, tile: float) -> jax.Array:
    """0 or 1: which of the floor's two chequer shades the floor point (x, y) lies on (floors
    and a parity written without `%`, so that the fused kernel's Triton lowering needs none)."""
    s = jnp.floor(x / tile) + jnp.floor(y / tile)
    return s - 2.0 * jnp.floor(s * 0.5)


def shading(facing: jax.Array, distance: jax.Array, on_floor: jax.Array, parity: jax.Array
            ) -> jax.Array:
    """The factor a surface's colour is scaled by: floor tiles 15 % lighter / darker, headlight
    shading (`facing` = |n . d|; faces turned away are darker) and distance falloff."""
    tile = jnp.where(on_floor, 0.85 + 0.3 * parity, 1.0)
    return tile * (0.35 + 0.65 * facing) / (1.0 + (distance / 8.0) ** 2)
