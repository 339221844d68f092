"""PL's components (eq. 20-24) at test time (`python plcomp.py RUN SCENE LEVEL`): the mean
sigma_bias^2, sigma_noise^2 and sigma_epist^2 of the executed action, and PL, over 16 test
episodes x 60 decisions at every checkpoint of a run, one JSON line per seed (session 31)."""

import json
import pathlib
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[3]))  # the repository root
import envs  # noqa: E402
from envs import noise as noise_lib  # noqa: E402
from eirm_jax.evaluate import load_run_config, policy_params, restore_checkpoints  # noqa: E402

EPISODES, STEPS = 16, 60


def main(run, scene, level):
    config = load_run_config(run)
    seeds = config.seed_list
    regime = jnp.int32(noise_lib.regime_index(level))
    for trainer, state, number, meta in restore_checkpoints(run, config, None):
        env = envs.make(scene, image_height=config.image_height, image_width=config.image_width,
                        noise=config.noise, render=True,
                        goal_distance_scale=trainer.goal_distance_scale)

        @jax.jit
        def go(params, mp, rng):
            k0, k1 = jax.random.split(rng)
            s = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k0, EPISODES), regime)

            def body(s, k):
                a, _, info = trainer.act(params, mp, s.obs, k, deterministic=True,
                                         noise_model=s.info["noise_model"])
                r = info["report"]
                out = (r.bias_variance, r.noise_variance, r.epistemic_variance,
                       r.protection_level)
                return jax.vmap(env.step)(s, a), out
            _, outs = jax.lax.scan(body, s, jax.random.split(k1, STEPS))
            return [o.mean() for o in outs]

        for i, seed in enumerate(seeds):
            p, mp = policy_params(state, len(seeds), i)
            b, n, e, pl = (float(x) for x in go(p, mp, jax.random.PRNGKey(seed)))
            print(json.dumps(dict(checkpoint=number, seed=seed, scene=scene, level=level,
                                  bias_var=b, noise_var=n, epist_var=e, pl=pl)), flush=True)


if __name__ == "__main__":
    main(*sys.argv[1:4])
