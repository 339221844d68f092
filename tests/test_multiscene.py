"""Training on several scenes at once (`--scene office,canteen`): env groups of each scene in one
program, one replay and one agent; each group steps exactly as a single-scene env would; the
final evaluation and the test command cover every training scene; the maze takes the policy
zero-shot; bad scene lists are refused in one line."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs

SIZE = dict(image_height=8, image_width=10)


def test_scene_groups_step_each_group_as_its_own_scene():
    # no camera here (the training test below renders): a smaller program to compile
    office = envs.make("office", render=False, **SIZE)
    canteen = envs.make("canteen", render=False, **SIZE)
    vec = envs.SceneGroups([office, canteen], [2, 3])
    keys = jax.random.split(jax.random.PRNGKey(3), 5)
    actions = jax.random.uniform(jax.random.PRNGKey(4), (5, 2), minval=-1, maxval=1)
    sl = slice(2, 5)  # the second group: wrong offsets into keys or actions would show here

    @jax.jit
    def both():  # one compilation: the grouped envs and the canteen's envs alone
        grouped = vec.step(vec.reset(keys), actions, jnp.int32(1))
        single = envs.AutoReset(canteen)
        alone = jax.vmap(single.step, in_axes=(0, 0, None))(jax.vmap(single.reset)(keys[sl]),
                                                            actions[sl], jnp.int32(1))
        return grouped, alone

    state, alone = both()
    np.testing.assert_array_equal(state.groups[1].obs["ranges"], alone.obs["ranges"])
    np.testing.assert_allclose(state.groups[1].obs["state"], alone.obs["state"], rtol=1e-6)
    np.testing.assert_array_equal(state.obs["ranges"][sl], alone.obs["ranges"])
    np.testing.assert_array_equal(state.obs["state"][sl], state.groups[1].obs["state"])
    np.testing.assert_array_equal(state.reward[sl], alone.reward)
    np.testing.assert_array_equal(state.info["true_state"][sl], alone.info["true_state"])
    # the office group is the office's
    np.testing.assert_array_equal(state.groups[0].obs["ranges"], state.obs["ranges"][:2])
    assert state.groups[0].data.geom_xpos.shape[1] == office.mj_model.ngeom
    assert state.groups[1].data.geom_xpos.shape[1] == canteen.mj_model.ngeom
    # the concatenated view has every env; per-scene info (pedestrians) stays in the groups
    assert state.obs["ranges"].shape[0] == 5 and state.done.shape == (5,)
    assert state.info["noise_model"].regime.shape == (5,)
    with pytest.raises(ValueError, match="one positive group size per scene"):
        envs.SceneGroups([office, canteen], [2])


def test_one_agent_trains_on_office_and_canteen_and_is_tested_in_each(tmp_path):
    from eirm_jax.config import TrainConfig
    from eirm_jax.train import run
    from eirm_jax.trainer import Trainer

    cfg = TrainConfig(scene="office,canteen", algo="sac", num_envs=4, total_steps=200,
                      iterations_per_chunk=25, updates_per_iteration=1, warmup_steps=40,
                      batch_size=16, buffer_size=400, latent_size=8, hidden_sizes=(16, 16),
                      channels=(4, 4, 4), eval_episodes=2, eval_noise="level0",
                      tensorboard=False, out=str(tmp_path / "run"), **SIZE)
    summary = run(cfg, log=lambda m: None)
    assert [(r["scene"], r["noise"]) for r in summary["final_eval"]] == [
        ("office", "level0"), ("canteen", "level0")]
    assert summary["chunk_compilations"] == 1
    for r in summary["metrics"]:
        assert np.isfinite(r["loss_critic"]), r
        assert r["pl_mean"] is None and r["eirm_mean"] is None, r  # sac: no model, no PL

    from eirm_jax.config import resolve
    from eirm_jax.evaluate import make_evaluator

    trainer = Trainer(resolve(cfg, "cpu")[0])
    assert trainer.vec.sizes == (2, 2)
    # one eq.-7 d_max for the agent: the larger diagonal (the canteen's), in both env groups,
    # in the synthetic rollouts and in a scene tested zero-shot
    office, canteen = (envs.make(s, **SIZE) for s in ("office", "canteen"))
    assert canteen.d_max > office.d_max  # each scene's own diagonal, when built alone
    assert trainer.goal_distance_scale == canteen.d_max
    assert [e.d_max for e in trainer.scene_envs] == [canteen.d_max] * 2
    maze_env = make_evaluator(trainer, 2, "maze")[1]
    assert maze_env.d_max == canteen.d_max != envs.make("maze", **SIZE).d_max
    assert trainer.config.alert_limit == 0.3  # the stricter of the two scenes' AL


def test_bad_scene_lists_are_refused(capsys, tmp_path):
    from eirm_jax.train import main

    cases = [(["--scene", "office,maze"], "maze is held out"),
             (["--scene", "office,office"], "--scene='office,office'"),
             (["--scene", "office,moon"], "--scene='office,moon'"),
             (["--scene", "office,canteen", "--num-envs", "3"], "--num-envs=3"),
             (["--goal-distance-scale", "0"], "--goal-distance-scale=0.0 is invalid")]
    for args, message in cases:
        assert main(args + ["--out", str(tmp_path / "x")]) == 2, args
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
