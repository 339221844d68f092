"""Session 32 diagnosis: does the EIRM shield make a trained agent stand still in the maze?
A run's checkpoint tested zero-shot with its config as trained (shield on) and with the shield
off, same episodes (the run's own episode keys), level 0.

    python experiments/results/2026-12-22-cpu-s32/shield_ab.py RUN CHECKPOINT SCENE EPISODES
"""
import dataclasses
import json
import sys

import jax.numpy as jnp

sys.path[:0] = ["."]
from eirm_jax import evaluate  # noqa: E402

run, number, scene, episodes = sys.argv[1], int(sys.argv[2]), sys.argv[3], int(sys.argv[4])
base = evaluate.load_run_config(run)
for shield in (True, False):
    config = dataclasses.replace(base, shield=shield)
    for trainer, state, n, meta in evaluate.restore_checkpoints(run, config, [number]):
        ev = evaluate.make_evaluator(trainer, episodes, scene)[0]
        step = int(meta["step"])
        for row in evaluate.evaluate_seeds(ev, state, config.seed_list, step, "level0",
                                           scene=scene, shield=shield, checkpoint=n, run=run):
            print(json.dumps({k: row[k] for k in ("run", "checkpoint", "step", "scene", "seed",
                                                   "shield", "success_rate", "collision_rate",
                                                   "average_velocity", "episode_reward")
                              if k in row}), flush=True)
