"""The deployed step: a trained agent's action for one observation, compiled ahead of time.

    from eirm_jax.deploy import DeployedPolicy
    policy = DeployedPolicy(trainer, params, model_params, obs, noise_model)
    action = policy(obs, noise_model, rng)          # (E, 2), deterministic (the test protocol)

`Trainer.act` with `deterministic=True` (encoder, actor mean, and for the eirm family the
monitor over the shield's K candidates and the shield's choice), as `python -m eirm_jax.evaluate`
runs it, with the agent's and the world model's parameters held by the policy and placed on the
device once. The program is compiled for the shapes of the example `obs` and `noise_model` given
at construction (batch 1 for a robot); another shape is refused by name.

`ravel=True` passes the parameters as two raveled vectors instead of their pytrees (71 arrays
for eirm), unraveled inside the program. It was faster on one H200 in session 9 (0.34 against
0.47 ms), but slower in every later row: an H100 0.67 against 0.39 ms (session 14), an H200
0.68 against 0.54 ms (session 19), and this project's 2-core CPU 24.1 against 6.45 ms at
128 x 160 (session 20), where the unravel copies the parameters each call. So the pytrees are
the default (BENCHMARKS.md, issue 12 item 4).
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.flatten_util import ravel_pytree


class DeployedPolicy:
    def __init__(self, trainer, params, model_params, obs, noise_model, ravel: bool = False):
        if trainer.model is not None and model_params is None:
            raise ValueError(f"algo {trainer.config.algo!r} monitors with its world model: "
                             "model_params are needed")
        if ravel:
            self.flat_params, unravel_p = ravel_pytree(params)
            self.flat_model, unravel_m = ravel_pytree(model_params)
            self.arguments = (self.flat_params, self.flat_model)

            def step(fp, fm, o, n, k):
                return trainer.test_action(unravel_p(fp), unravel_m(fm), o, n, k)
        else:
            self.arguments = jax.device_put((params, model_params))

            def step(p, m, o, n, k):
                return trainer.test_action(p, m, o, n, k)

        self._signature = _signature(obs, noise_model)
        self._names = _named(obs, noise_model)  # for the error message
        self._step = jax.jit(step).lower(*self.arguments, obs, noise_model,
                                         jax.random.PRNGKey(0)).compile()

    def __call__(self, obs, noise_model, rng) -> jax.Array:
        if _signature(obs, noise_model) != self._signature:  # a few microseconds
            want, got = self._names, _named(obs, noise_model)
            bad = sorted(k for k in set(got) | set(want) if got.get(k) != want.get(k))
            raise ValueError("the deployed step was compiled for "
                             + ", ".join(f"{k} {want.get(k)}" for k in bad)
                             + "; got " + ", ".join(f"{k} {got.get(k)}" for k in bad))
        return self._step(*self.arguments, obs, noise_model, rng)


def _leaf(leaf) -> tuple:
    return tuple(np.shape(leaf)), str(leaf.dtype if hasattr(leaf, "dtype") else
                                      np.asarray(leaf).dtype)


def _signature(obs, noise_model) -> tuple:
    leaves, tree = jax.tree.flatten((obs, noise_model))
    return tree, tuple(_leaf(x) for x in leaves)


def _named(obs, noise_model) -> dict[str, Any]:
    """'obs/image' -> (shape, dtype) for every leaf of the observation and the noise model."""
    out = {}
    for prefix, tree in (("obs", obs), ("noise_model", noise_model)):
        for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
            name = prefix + "".join(f"/{getattr(k, 'key', getattr(k, 'name', k))}" for k in path)
            out[name] = _leaf(leaf)
    return out
