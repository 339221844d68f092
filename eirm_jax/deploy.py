"""The deployed step: a trained agent's action for one observation, compiled ahead of time.

    from eirm_jax.deploy import DeployedPolicy
    policy = DeployedPolicy(trainer, params, model_params, obs, noise_model)
    action = policy(obs, noise_model, rng)          # (E, 2), deterministic (the test protocol)

`Trainer.act` with `deterministic=True` (encoder, actor mean, and for the eirm family the
monitor over the shield's K candidates and the shield's choice), as `python -m eirm_jax.evaluate`
runs it, but with the agent's and the world model's parameters raveled into one vector each
once, at construction, and unraveled inside the compiled program, where the slices fuse. A call
then passes two parameter arrays instead of the pytrees' dozens (71 for eirm). On one H200 that
is 0.34 ms a step against 0.47 ms (BENCHMARKS.md, issue 12: the step is host-bound, 0.145 ms of
device work in 47 kernels). On a CPU the raveled step is slower, since the unravel
copies the parameters there: eirm at 16 x 20 on 2 cores, 2.57 ms against 2.07 ms with the
pytrees (session 9, `experiments/bench_act.py`), so a CPU robot is better served by a jitted
`Trainer.act`. The program is compiled for the shapes
of the example `obs` and `noise_model` given at construction (batch 1 for a robot); another
shape is refused by name.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.flatten_util import ravel_pytree


class DeployedPolicy:
    def __init__(self, trainer, params, model_params, obs, noise_model):
        if trainer.model is not None and model_params is None:
            raise ValueError(f"algo {trainer.config.algo!r} monitors with its world model: "
                             "model_params are needed")
        self.flat_params, unravel_p = ravel_pytree(params)
        self.flat_model, unravel_m = ravel_pytree(model_params)

        def step(fp, fm, o, n, k):
            return trainer.test_action(unravel_p(fp), unravel_m(fm), o, n, k)

        self._signature = _signature(obs, noise_model)
        self._names = _named(obs, noise_model)  # for the error message
        self._step = jax.jit(step).lower(self.flat_params, self.flat_model, obs, noise_model,
                                         jax.random.PRNGKey(0)).compile()

    def __call__(self, obs, noise_model, rng) -> jax.Array:
        if _signature(obs, noise_model) != self._signature:  # a few microseconds
            want, got = self._names, _named(obs, noise_model)
            bad = sorted(k for k in set(got) | set(want) if got.get(k) != want.get(k))
            raise ValueError("the deployed step was compiled for "
                             + ", ".join(f"{k} {want.get(k)}" for k in bad)
                             + "; got " + ", ".join(f"{k} {got.get(k)}" for k in bad))
        return self._step(self.flat_params, self.flat_model, obs, noise_model, rng)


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
