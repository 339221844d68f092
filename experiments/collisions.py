"""Where a trained agent collides: for each test episode of a run in a scene, how it ended and,
at a collision, the rangefinder ray with the least clearance (its body-frame angle: 0 ahead,
90 left; the chassis's front corners are near +-45 degrees), the distance to the nearest
moving obstacle, the last actions and the true pose at the end (x, y in m, heading in degrees),
and for a model-based agent the monitor's predicted cost, EIRM and shield overrides of its last
three actions (NOTES.md: the maze's failures).

    python experiments/collisions.py --run DIR --scene maze_forward --episodes 20 [--noise level0]
        [--run-seed S] [--shield-fallbacks brake] [--epsilon 0.3]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))


def main(argv=None) -> list[dict]:
    import envs
    from envs import noise as noise_lib
    from eirm_jax.checkpoint import CheckpointError
    from eirm_jax.config import SHIELD_FALLBACKS, validate
    from eirm_jax.evaluate import load_run_config, policy_params, restore_run

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--scene", default="maze_forward")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--noise", default="level0", choices=noise_lib.PRESET_NAMES)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--run-seed", type=int, default=None,
                    help="which seed of a run of several (vmapped) seeds to test")
    ap.add_argument("--shield-fallbacks", default=None, choices=tuple(SHIELD_FALLBACKS),
                    help="override the run's TrainConfig.shield_fallbacks")
    ap.add_argument("--epsilon", type=float, default=None,
                    help="override the run's shield threshold (TrainConfig.epsilon) at test "
                         "time: a deployment knob, not the trained constraint")
    args = ap.parse_args(argv)
    if args.episodes <= 0:
        raise SystemExit(f"--episodes {args.episodes}: a positive integer is allowed")
    if args.scene not in envs.registered():
        raise SystemExit(f"--scene {args.scene!r}: allowed: {', '.join(envs.registered())}")
    try:
        config = load_run_config(args.run)
        if args.shield_fallbacks is not None:
            config = dataclasses.replace(config, shield_fallbacks=args.shield_fallbacks)
        if args.epsilon is not None:
            config = dataclasses.replace(config, epsilon=args.epsilon)
            validate(config)  # the trainer's own refusal of a bad epsilon
        seeds = config.seed_list
        if len(seeds) > 1 and args.run_seed not in seeds:
            raise SystemExit(f"--run-seed={args.run_seed!r} is invalid for --run {args.run}; "
                             f"allowed: one of its seeds, {', '.join(map(str, seeds))}")
        if len(seeds) == 1 and args.run_seed not in (None, seeds[0]):
            raise SystemExit(f"--run-seed={args.run_seed!r} is invalid for --run {args.run}; "
                             f"allowed: its one seed, {seeds[0]}")
        trainer, state, _, _ = restore_run(args.run, config)
        index = seeds.index(args.run_seed) if args.run_seed is not None else 0
        params, model = policy_params(state, len(seeds), index)
    except (CheckpointError, ValueError) as e:
        raise SystemExit(str(e)) from None
    env = envs.make(args.scene, image_height=config.image_height, image_width=config.image_width,
                    noise=config.noise, goal_distance_scale=trainer.goal_distance_scale)
    extent = jnp.asarray(env.rangefinder.extent)
    e = args.episodes

    def episodes(rng):
        k_reset, k_run = jax.random.split(rng)
        s = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, e),
                                                   jnp.int32(noise_lib.regime_index(args.noise)))

        def body(loop, k):
            s, alive = loop
            a, _, info = trainer.act(params, model, s.obs, k, deterministic=True,
                                     noise_model=s.info["noise_model"])
            n = jax.vmap(env.step)(s, a)
            margin = n.obs["ranges"] - extent
            if env.movers.count:
                mover = jnp.min(jnp.linalg.norm(n.info["movers"].position
                                                - n.metrics["true_position"][:, None], axis=-1), -1)
            else:
                mover = jnp.full(e, jnp.inf)
            rec = dict(alive=alive, collision=n.metrics["collision"], success=n.metrics["success"],
                       ray=jnp.argmin(margin, -1), mover=mover, action=a,
                       pose=jnp.concatenate([n.metrics["true_position"],
                                             n.data.qpos[:, 2:3]], -1))
            if "report" in info:  # the monitor's word on the executed action (model-based)
                rec.update(cost=info["report"].cost, eirm=info["report"].eirm)
            if "shield_override" in info:
                rec.update(override=info["shield_override"])
            return (n, alive & (n.done == 0)), rec
        return jax.lax.scan(body, (s, jnp.ones(e, bool)),
                            jax.random.split(k_run, env.config.max_steps))[1]

    tr = jax.device_get(jax.jit(episodes)(jax.random.PRNGKey(args.seed)))
    rays = int(extent.shape[0])
    rows = []
    for i in range(e):
        t = int(tr["alive"][:, i].sum()) - 1
        end = ("success" if tr["success"][t, i] else
               "collision" if tr["collision"][t, i] else "time-out")
        angle = float(tr["ray"][t, i]) * 360.0 / rays
        rows.append(dict(episode=i, steps=t + 1, end=end,
                         ray_deg=(angle if angle <= 180 else angle - 360) if end == "collision"
                         else None,
                         nearest_mover_m=float(tr["mover"][t, i]),
                         end_pose=[round(float(tr["pose"][t, i, 0]), 2),
                                   round(float(tr["pose"][t, i, 1]), 2),
                                   round(float(np.degrees(tr["pose"][t, i, 2])), 1)],
                         **{f"last_{k}": np.round(tr[k][max(t - 2, 0):t + 1, i], 2).tolist()
                            for k in ("cost", "eirm", "override") if k in tr},
                         last_actions=np.round(tr["action"][max(t - 2, 0):t + 1, i], 2).tolist()))
        print(json.dumps(rows[-1]), flush=True)
    ends = [r["end"] for r in rows]
    corners = sum(1 for r in rows if r["ray_deg"] is not None and 30 <= abs(r["ray_deg"]) <= 60)
    print(f"{args.scene} {args.noise}: {ends.count('success')} successes, "
          f"{ends.count('collision')} collisions ({corners} at a front corner, 30-60 degrees), "
          f"{ends.count('time-out')} time-outs of {e}")
    return rows


if __name__ == "__main__":
    main()
