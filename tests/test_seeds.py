"""Seeds as a vmap axis: a program of two vmapped seeds gives each seed the metrics of its own
single-seed program. With several seeds the encoder runs as a loop of plain convolutions under
vmap (eirm_jax.networks.unrolled_under_vmap); this checks that the loop, its custom VJP and the
rest of the vmapped iteration compute what the single-seed program computes."""

import jax
import numpy as np

from eirm_jax.config import TrainConfig, resolve
from eirm_jax.trainer import build
from eirm_jax.trainer import Trainer

CONFIG = dict(scene="office", algo="eirm", noise="normal", inject="off", image_height=8,
              image_width=10, num_envs=4, iterations_per_chunk=6, updates_per_iteration=2,
              warmup_steps=8, buffer_size=200, batch_size=16, model_batch_size=8,
              rollout_batch=8, latent_size=8, hidden_sizes=(16,), model_hidden=(16,),
              channels=(4, 4, 4), total_steps=24, out="unused")


def _metrics(seeds):
    """Each seed's metrics of one chunk of the program of all `seeds`, vmapped."""
    cfg, _ = resolve(TrainConfig(seeds=",".join(map(str, seeds)), **CONFIG), "cpu")
    trainer = Trainer(cfg)
    assert trainer.nets.unroll_seeds
    init, chunk, keys, _ = build(trainer, seeds, 1)
    _, metrics = chunk(init(keys))
    return {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}


def _single_seed_metrics(seeds):
    """Each seed's metrics of one chunk of the single-seed program (the seed is its key)."""
    cfg, _ = resolve(TrainConfig(**CONFIG), "cpu")
    trainer = Trainer(cfg)
    assert not trainer.nets.unroll_seeds
    init, chunk, _, _ = build(trainer, (0,), 1)  # one compilation serves every seed
    out = []
    for seed in seeds:
        _, metrics = chunk(init(jax.random.PRNGKey(seed)))
        out.append({k: np.asarray(v) for k, v in jax.device_get(metrics).items()})
    assert trainer.traces["chunk"] == 1
    return out


def test_vmapped_seeds_match_single_seed_programs():
    both = _metrics((0, 1))
    for seed, single in enumerate(_single_seed_metrics((0, 1))):
        for key, ref in single.items():
            got = both[key][seed]
            scale = np.abs(ref) + 1e-3
            worst = float(np.max(np.abs(got - ref) / scale))
            assert worst < 1e-3, (seed, key, worst)
    # the two seeds differ: the test compares distinct programs' results
    assert not np.allclose(both["loss/critic"][0], both["loss/critic"][1])
