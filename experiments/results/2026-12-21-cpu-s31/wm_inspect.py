"""The world model of each checkpoint of a run (`python wm_inspect.py RUN`): its log-variance
bounds (normalised), the output normaliser's std, and the mean predicted variance of each state
delta component under the Normal, High, level-1 and level-2 declared contexts (session 31)."""

import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[3]))  # the repository root
import envs  # noqa: E402
from envs import noise as noise_lib  # noqa: E402
from eirm_jax.evaluate import load_run_config, policy_params, restore_checkpoints  # noqa: E402


def main(run):
    config = load_run_config(run)
    seeds = config.seed_list
    for trainer, state, number, _ in restore_checkpoints(run, config, None):
        p, mp = policy_params(state, len(seeds), 0)
        net = mp.networks["params"]
        print("checkpoint", number,
              "min_log_var", np.round(np.asarray(net["min_log_var"]).mean(0), 2),
              "max_log_var", np.round(np.asarray(net["max_log_var"]).mean(0), 2))
        print("  out std", np.round(np.asarray(mp.output_norm.std), 4),
              "count", float(mp.output_norm.count))
        env = envs.make(config.scene_list[0], image_height=config.image_height,
                        image_width=config.image_width, noise=config.noise, render=True,
                        goal_distance_scale=trainer.goal_distance_scale)
        for level in ("normal", "high", "level1", "level2"):
            regime = jnp.int32(noise_lib.regime_index(level))
            keys = jax.random.split(jax.random.PRNGKey(0), 16)
            s = jax.vmap(env.reset, in_axes=(0, None))(keys, regime)
            z = trainer.nets.encode(p.encoder, s.obs["image"], s.obs.get("ranges"))
            ctx = trainer.model_context(s.info["noise_model"])
            pred = trainer.model.predict(mp, s.obs["state"], z, jnp.zeros((16, 2)), ctx)
            var = np.asarray(pred.variance).mean((0, 1))
            print(f"  {level:7s} ctx {np.round(np.asarray(ctx[0]), 3)} pred var {np.round(var, 5)}")


if __name__ == "__main__":
    main(sys.argv[1])
