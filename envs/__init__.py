"""MJX scenes for goal-reaching UGV navigation: registry, environment, camera, rangefinder.

    import envs
    env = envs.make("office", image_height=32, image_width=40, noise="high")
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    state = jax.jit(env.step)(state, jnp.zeros(2))
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io

# mujoco-mjx announces on stdout that its optional Warp backend is missing ("Failed to import
# warp"); the JAX backend used here needs none of it, and a user's first output line should be
# ours. Importing it once here, quietly, caches the module for every later import.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401

from envs.errors import invalid
from envs.nav_env import STATE_FIELDS, STATE_SIZE, EnvConfig, NavEnv, State
from envs.scene import MoverSpec, SceneGeometry, SceneSpec, load_model
from envs.scenes import BUILTIN_SCENES
from envs.wrappers import AutoReset, GroupedState, SceneGroups

_REGISTRY: dict[str, SceneSpec] = {}


def register(spec: SceneSpec, overwrite: bool = False) -> None:
    """Adds a scene to the registry under `spec.name`."""
    if spec.name in _REGISTRY and not overwrite:
        raise ValueError(f"scene {spec.name!r} is already registered")
    _REGISTRY[spec.name] = spec


def registered() -> tuple[str, ...]:
    """Names of the registered scenes."""
    return tuple(_REGISTRY)


def scene_spec(name: str) -> SceneSpec:
    if name not in _REGISTRY:
        raise invalid("scene", name, "a registered scene: " + ", ".join(_REGISTRY))
    return _REGISTRY[name]


def default_config() -> EnvConfig:
    return EnvConfig()


def make_config(**overrides) -> EnvConfig:
    """An `EnvConfig` with `overrides`; unknown names and bad values raise `ValueError`."""
    allowed = {f.name for f in dataclasses.fields(EnvConfig)}
    unknown = sorted(set(overrides) - allowed)
    if unknown:
        raise invalid("override", unknown[0] if len(unknown) == 1 else unknown,
                      "EnvConfig fields: " + ", ".join(sorted(allowed)))
    return dataclasses.replace(EnvConfig(), **overrides)


@functools.lru_cache(maxsize=None)
def _diagonal(spec: SceneSpec) -> float:
    return SceneGeometry(spec, load_model(spec)).diagonal


def scene_diagonal(name: str) -> float:
    """The diagonal (m) of the registered scene `name`'s bounds: its default d_max of eq. 7."""
    return _diagonal(scene_spec(name))


def make(name: str, **overrides) -> NavEnv:
    """Builds the registered scene `name` with `EnvConfig` fields overridden by keyword."""
    spec = scene_spec(name)
    return NavEnv(spec, make_config(**overrides))


for _spec in BUILTIN_SCENES:
    register(_spec)

__all__ = [
    "AutoReset", "EnvConfig", "GroupedState", "MoverSpec", "NavEnv", "STATE_FIELDS", "STATE_SIZE",
    "SceneGroups", "SceneSpec", "State", "default_config", "make", "make_config", "register",
    "registered", "scene_diagonal", "scene_spec",
]
