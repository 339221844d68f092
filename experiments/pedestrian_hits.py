"""How often the moving obstacles hit a robot that stands still (NOTES.md, the canteen's
pedestrians): reset `--episodes` episodes of a scene, command zero speed for `--steps` steps,
and count the episodes with a collision and the step of the first.

    python experiments/pedestrian_hits.py --scene canteen --episodes 200 --steps 200 [--no-yield]

`--no-yield` makes every mover walk on through the robot (`EnvConfig.movers_yield=False`, the
behaviour before session 18); by default the canteen's pedestrians stop for it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import envs  # noqa: E402


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default="canteen")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-yield", action="store_true",
                    help="movers walk through the robot (movers_yield=False)")
    args = ap.parse_args(argv)
    env = envs.make(args.scene, render=False, image_height=4, image_width=4,
                    movers_yield=not args.no_yield)
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.episodes)
    state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, jnp.int32(0))
    step = jax.jit(jax.vmap(env.step, in_axes=(0, None)))
    still = jnp.array([-1.0, 0.0])  # the lowest speed command is zero speed
    hit = np.zeros(args.episodes, bool)
    first = np.full(args.episodes, -1)
    for t in range(args.steps):
        state = step(state, still)
        now = np.asarray(state.metrics["collision"]).astype(bool)
        first[now & ~hit] = t
        hit |= now
    row = dict(scene=args.scene, episodes=args.episodes, steps=args.steps,
               movers_yield=not args.no_yield,
               hit_rate=float(hit.mean()),
               median_first_hit_step=float(np.median(first[hit])) if hit.any() else None)
    print(json.dumps(row))
    return row


if __name__ == "__main__":
    main()
