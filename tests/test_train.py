"""End-to-end training on CPU: learning beats a random policy, no re-compilation, the CLI writes
its outputs, resume repeats an uninterrupted run, NaN and bad input stop cleanly.

The scene is an easy open layout (a 4 x 4 m room) registered from tests/assets through the public
registry, the way a user adds a scene. One learning run (EIRM: SAC-Lagrangian with the world
model, the monitor and the shield) is the costly part; the CLI tests use its exact config, so
their programs come from the process's program cache or the persistent compilation cache. (SAC
alone trains in tests/test_multiscene.py and tests/test_reproduce.py, unscored: a second
learning run here cost about 150 s of a 2,400-s cold suite on a slowed 2-core CPU, session 23.)
"""

import json
import pathlib
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import noise as noise_lib
from envs.scene import SceneSpec, xml_dir

ASSETS = pathlib.Path(__file__).parent / "assets"
STEPS = 6000
CONFIG = dict(
    scene="open", noise="normal", inject="off", image_height=8, image_width=10, num_envs=4,
    iterations_per_chunk=25, updates_per_iteration=4, warmup_steps=400, buffer_size=8000,
    virtual_buffer_size=2000, batch_size=64, model_batch_size=32, rollout_batch=32,
    latent_size=16, hidden_sizes=(64, 64), model_hidden=(64, 64), channels=(8, 8, 8),
    gamma=0.99, checkpoint_every=100, seed=0,
)
CHUNK_STEPS = CONFIG["iterations_per_chunk"] * CONFIG["num_envs"]


@pytest.fixture(scope="module")
def open_scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("open_scene")
    shutil.copy(xml_dir() / "ugv.xml", d / "ugv.xml")
    shutil.copy(ASSETS / "open.xml", d / "open.xml")
    envs.register(SceneSpec(name="open", xml=str(d / "open.xml"), description="open 4 x 4 m room",
                            alert_limit=0.5, min_start_goal_distance=1.0), overwrite=True)
    return "open"


def _cli_args(**overrides):
    cfg = dict(CONFIG, **overrides)
    args = []
    for k, v in cfg.items():
        flag = "--" + k.replace("_", "-")
        if isinstance(v, bool):
            args.append(flag if v else "--no-" + k.replace("_", "-"))
        elif isinstance(v, tuple):
            args += [flag] + [str(x) for x in v]
        else:
            args += [flag, str(v)]
    return args


@pytest.fixture(scope="module")
def learned(open_scene, tmp_path_factory):
    from eirm_jax.config import TrainConfig
    from eirm_jax.train import run

    cfg = TrainConfig(algo="eirm", total_steps=STEPS, eval_episodes=32,
                      out=str(tmp_path_factory.mktemp("eirm")), **CONFIG)
    return run(cfg, log=lambda m: None)  # the run's summary


def test_learning_beats_random_policy(learned):
    from eirm_jax.config import TrainConfig, resolve
    from eirm_jax.evaluate import make_evaluator, summarize
    from eirm_jax.trainer import Trainer

    # sac's config: an agent without a shield, so that the random policy's actions all run
    cfg, _ = resolve(TrainConfig(algo="sac", total_steps=STEPS, **CONFIG), "cpu")
    trainer = Trainer(cfg)
    evaluate, _ = make_evaluator(trainer, 64, random_policy=True)
    regime = noise_lib.regime_index("normal")
    random_sr = summarize(evaluate(None, None, jax.random.PRNGKey(1), regime)[0])["success_rate"]
    final = learned["final_eval"][0]
    assert final["success_rate"] >= random_sr + 0.3, (final, random_sr)
    assert final["success_rate"] >= 0.5, final


def test_no_recompilation_after_first_chunk(learned):
    assert learned["chunks"] == STEPS // CHUNK_STEPS
    assert learned["chunk_compilations"] == 1


def test_metrics_and_dual_variable(learned):
    need = {"step", "episode_reward", "success_rate", "collision_rate", "pl_mean", "alert_limit",
            "beta", "eirm_mean", "loss_critic", "loss_actor", "loss_alpha", "loss_cost_critic",
            "model_loss", "env_steps_per_s"}
    rows = learned["metrics"]
    assert need <= set(rows[0])
    betas = np.array([r["beta"] for r in rows])
    assert np.all(betas >= 0)
    assert betas[-1] < betas[0]  # the constraint holds in the open room: beta relaxes
    pl = [r["pl_mean"] for r in rows]
    assert all(p > 0 for p in pl) and pl[-1] < pl[0]  # the model grows confident (Fig. 6)
    # (sac logs no PL: tests/test_multiscene.py)


def test_cli_outputs_and_resume_matches(open_scene, learned, tmp_path, capsys):
    from eirm_jax.train import TIMING_KEYS, main

    out = tmp_path / "run"
    common = dict(algo="eirm", eval_episodes=0, checkpoint_every=1, out=str(out))
    assert main(_cli_args(total_steps=2 * CHUNK_STEPS, **common)) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["algo"] == "eirm" and cfg["alert_limit"] == 0.5 and cfg["shield"] is True
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [CHUNK_STEPS, 2 * CHUNK_STEPS]
    assert (out / "checkpoints" / "2").is_dir()
    assert (out / "training_curves.png").stat().st_size > 1000
    # a second run into the same directory without --resume is refused; nothing is lost
    assert main(_cli_args(total_steps=3 * CHUNK_STEPS, **common)) == 2
    assert (out / "checkpoints" / "2").is_dir()
    # resumed keeping every checkpoint from here on (the first run kept its newest 2: 1 and 2),
    # into chunk 5, the first with updates (warm-up: 4 chunks)
    assert main(_cli_args(total_steps=5 * CHUNK_STEPS, resume=True, keep_checkpoints=0,
                          **common)) == 0
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    reference = learned["metrics"][:5]
    assert len(rows) == 5
    for got, ref in zip(rows, reference):
        for key in ref:
            if key in TIMING_KEYS:
                continue
            if ref[key] is None or isinstance(ref[key], str):
                assert got[key] == ref[key], key
            else:
                assert got[key] == pytest.approx(ref[key], rel=1e-5, abs=1e-6), key
    assert sorted(int(p.name) for p in (out / "checkpoints").iterdir()) == [1, 2, 3, 4, 5]

    # every kept checkpoint tested, oldest first, through the evaluator the learning run's
    # final evaluation compiled (32 episodes): with --episode-key, the same episodes for each
    from eirm_jax import evaluate

    tested = tmp_path / "every.jsonl"
    assert evaluate.main(["--run", str(out), "--every-checkpoint", "--noise", "normal",
                          "--episodes", "32", "--episode-key", "5", "--out", str(tested)]) == 0
    every = [json.loads(x) for x in tested.read_text().splitlines()]
    assert [(r["checkpoint"], r["step"]) for r in every] == [
        (n, n * CHUNK_STEPS) for n in (1, 2, 3, 4, 5)]
    assert {r["episode_key"] for r in every} == {5}
    one = tmp_path / "one.jsonl"
    assert evaluate.main(["--run", str(out), "--checkpoint", "2", "--noise", "normal",
                          "--episodes", "32", "--episode-key", "5", "--out", str(one)]) == 0
    assert json.loads(one.read_text()) == every[1]  # the checkpoint's own rows, alone or not
    assert evaluate.main(["--run", str(out), "--every-checkpoint", "--checkpoint", "2"]) == 2

    # the agent's parameters averaged over the newest 2 checkpoints, on checkpoint 5's episodes
    # (the newest alone, for 1); refused beyond the kept checkpoints and beside a checkpoint flag
    flags = ["--run", str(out), "--noise", "normal", "--episodes", "32", "--episode-key", "5"]
    for n, name in ((2, "avg2.jsonl"), (1, "avg1.jsonl")):
        assert evaluate.main(flags + ["--average-checkpoints", str(n), "--out",
                                      str(tmp_path / name)]) == 0
    (two,) = [json.loads(x) for x in (tmp_path / "avg2.jsonl").read_text().splitlines()]
    assert (two["averaged_checkpoints"], two["checkpoint"], two["step"]) == (
        [4, 5], 5, 5 * CHUNK_STEPS)
    (alone,) = [json.loads(x) for x in (tmp_path / "avg1.jsonl").read_text().splitlines()]
    assert alone.pop("averaged_checkpoints") == [5] and alone == every[4]
    config = evaluate.load_run_config(str(out))
    [(_, mean, _, _)], _ = evaluate._averaged(
        evaluate.EvalConfig(run=str(out), average_checkpoints=2), config)
    states = [s for _, s, _, _ in evaluate.restore_checkpoints(str(out), config, [4, 5])]
    for got, a, b in zip(*(jax.tree.leaves(t) for t in (mean.params, states[0].params,
                                                         states[1].params))):
        np.testing.assert_allclose(np.asarray(got), (np.asarray(a) + np.asarray(b)) / 2,
                                   rtol=1e-6, atol=1e-7)
    assert any(not np.array_equal(a, b) for a, b in zip(
        jax.tree.leaves(states[0].params), jax.tree.leaves(states[1].params)))  # 4 != 5
    for bad in (["--average-checkpoints", "6"], ["--average-checkpoints", "0"],
                ["--average-checkpoints", "2", "--every-checkpoint"],
                ["--average-checkpoints", "2", "--checkpoint", "3"]):
        assert evaluate.main(["--run", str(out)] + bad) == 2, bad
    assert "--average-checkpoints=6 is invalid; allowed: an integer from 1 to 5" in \
        capsys.readouterr().err


def test_state_has_no_weak_types(open_scene):
    """A checkpoint restores strongly typed arrays; a weakly typed leaf in the state would make
    the resumed run compile its chunk again."""
    from eirm_jax.config import TrainConfig, resolve
    from eirm_jax.trainer import Trainer

    cfg, _ = resolve(TrainConfig(algo="eirm", total_steps=STEPS, **CONFIG), "cpu")
    shapes = jax.eval_shape(Trainer(cfg).init, jax.random.PRNGKey(0))
    weak = [jax.tree_util.keystr(p) for p, leaf in jax.tree_util.tree_flatten_with_path(shapes)[0]
            if leaf.weak_type]
    assert weak == []


def test_nan_stops_run_and_keeps_last_checkpoint(open_scene, learned, tmp_path, monkeypatch):
    from eirm_jax.checkpoint import Checkpointer
    from eirm_jax.config import TrainConfig
    from eirm_jax.train import TrainingDiverged, run

    real_get = jax.device_get
    calls = {"n": 0}

    def poisoned(x):
        out = real_get(x)
        if isinstance(out, dict) and "loss/critic" in out:
            calls["n"] += 1
            if calls["n"] == 2:
                out["loss/critic"] = np.array(out["loss/critic"], copy=True)
                out["loss/critic"][7] = np.nan
        return out

    monkeypatch.setattr(jax, "device_get", poisoned)
    cfg = TrainConfig(algo="eirm", total_steps=3 * CHUNK_STEPS, eval_episodes=0, out=str(tmp_path),
                      **dict(CONFIG, checkpoint_every=1))
    with pytest.raises(TrainingDiverged, match=rf"loss/critic became nan at env step "
                                               rf"{CHUNK_STEPS + 8 * CONFIG['num_envs']}"):
        run(cfg, log=lambda m: None)
    assert Checkpointer(tmp_path / "checkpoints").latest_step() == 1


def test_bad_flags_are_refused(open_scene, capsys, tmp_path):
    from eirm_jax.train import main

    cases = [(["--algo", "ppo"], "--algo='ppo'"), (["--scene", "moon"], "--scene='moon'"),
             (["--noise", "loud"], "--noise='loud'"), (["--num-envs", "-2"], "--num-envs=-2"),
             (["--lam", "1.5"], "--lam=1.5"), (["--total-steps", "0"], "--total-steps=0"),
             (["--gamma", "1.0"], "--gamma=1.0"), (["--seeds", "0,x"], "--seeds='0,x'"),
             (["--algo", "sac", "--shield", "True"], "--shield=True"),
             (["--algo", "mbpo", "--real-ratio", "1.0"], "--real-ratio=1.0"),
             (["--algo", "eirm", "--model-latent"], "--model-latent=True"),
             (["--encoder-dtype", "float16"], "--encoder-dtype='float16'"),
             (["--coordinator", "localhost:8476", "--num-processes", "2", "--process-id", "2"],
              "--process-id=2"),
             (["--process-id", "1"], "--coordinator=None")]
    for args, message in cases:
        assert main(args) == 2, args
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
    assert main(["--out", str(tmp_path / "none"), "--resume"]) == 2
    assert "nothing to resume" in capsys.readouterr().err


def test_damaged_checkpoint_falls_back_to_the_newest_intact_one(open_scene, learned, tmp_path,
                                                               capsys):
    """A truncated array file in the newest checkpoint: --resume says so, moves it aside and
    continues from the one before, exactly; with no intact checkpoint left it stops in one
    line."""
    from eirm_jax.train import TIMING_KEYS, main

    out = tmp_path / "run"
    common = dict(algo="eirm", eval_episodes=0, checkpoint_every=1, out=str(out))
    assert main(_cli_args(total_steps=2 * CHUNK_STEPS, **common)) == 0
    victim = max((f for f in (out / "checkpoints" / "2" / "state").rglob("*") if f.is_file()),
                 key=lambda f: f.stat().st_size)
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    capsys.readouterr()
    assert main(_cli_args(total_steps=3 * CHUNK_STEPS, resume=True, **common)) == 0
    said = capsys.readouterr().out
    name = victim.relative_to(out / "checkpoints" / "2")
    assert f"checkpoint step 2 in {out / 'checkpoints'} is damaged: {name} has" in said
    assert "resuming from checkpoint step 1, the newest intact one" in said
    assert (out / "checkpoints" / "2.damaged").is_dir()
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    reference = learned["metrics"][:3]
    assert [r["step"] for r in rows] == [r["step"] for r in reference]
    for got, ref in zip(rows, reference):
        for key in ref:
            if key not in TIMING_KEYS and isinstance(ref[key], float):
                assert got[key] == pytest.approx(ref[key], rel=1e-5, abs=1e-6), key
    for step in ("2", "3"):  # every checkpoint damaged: nothing to fall back to
        for f in (out / "checkpoints" / step / "state").rglob("*"):
            if f.is_file() and f.stat().st_size > 0:
                f.write_bytes(b"garbage")
    assert main(_cli_args(total_steps=4 * CHUNK_STEPS, resume=True, **common)) == 2
    err = capsys.readouterr().err
    assert "no intact checkpoint" in err and err.count("\n") == 1, err


def test_evaluate_cli_repeats_final_eval_and_tests_noise_levels(open_scene, learned, tmp_path,
                                                              capsys, monkeypatch):
    import collections

    from eirm_jax import trainer as trainer_lib
    from eirm_jax.evaluate import main
    from eirm_jax.trainer import Trainer

    traces = []  # the evaluator's policy is traced once per compilation
    act = Trainer.act
    monkeypatch.setattr(Trainer, "act", lambda self, *a, **k: (traces.append(1),
                                                              act(self, *a, **k))[1])
    # a process that did not train the run: its programs are made afresh
    monkeypatch.setattr(trainer_lib, "_PROGRAMS", collections.OrderedDict())
    run_dir = learned["out"]
    out = tmp_path / "test.jsonl"
    assert main(["--run", run_dir, "--noise", "normal,level2", "--episodes", "32",
                 "--out", str(out)]) == 0
    assert len(traces) == 1  # one compiled evaluator for both noise levels
    assert main(["--run", run_dir, "--noise", "level1", "--episodes", "32",
                 "--out", str(tmp_path / "again.jsonl")]) == 0
    assert len(traces) == 1  # and a second test of the run in this process reuses it
    rows = [json.loads(x) for x in out.read_text().splitlines()]
    assert [(r["scene"], r["noise"]) for r in rows] == [("open", "normal"), ("open", "level2")]
    final = learned["final_eval"][0]  # trained under "normal": the same episodes
    for key in ("success_rate", "collision_rate", "episode_reward", "mean_steps"):
        assert rows[0][key] == pytest.approx(final[key], rel=1e-5), key
    assert rows[0]["step"] == final["step"]
    assert rows[0]["episode_key"] == 10_000 + final["step"] + final["seed"]
    # --episode-key: another sample of the same agent, through the same compiled evaluator
    samples = []
    for name in ("other.jsonl", "other_again.jsonl"):
        assert main(["--run", run_dir, "--noise", "normal", "--episodes", "32",
                     "--episode-key", "7", "--out", str(tmp_path / name)]) == 0
        samples.append(json.loads((tmp_path / name).read_text().splitlines()[0]))
    assert samples[0]["episode_key"] == 7 + samples[0]["seed"]
    assert samples[0]["episode_reward"] != pytest.approx(rows[0]["episode_reward"], rel=1e-6)
    assert samples[0] == samples[1]  # the same key, the same episodes
    assert len(traces) == 1
    capsys.readouterr()
    for args, message in [(["--run", run_dir, "--scenes", "moon"], "--scenes='moon'"),
                          (["--run", run_dir, "--noise", "loud"], "--noise='loud'"),
                          (["--run", run_dir, "--episodes", "0"], "--episodes=0"),
                          (["--run", run_dir, "--checkpoint", "999"], "--checkpoint=999"),
                          (["--run", run_dir, "--episode-key", "-1"], "--episode-key=-1"),
                          (["--run", str(tmp_path / "nothing")], "not a training output")]:
        assert main(args) == 2, args
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err


def test_noise_schedule_injects_inside_the_window(open_scene):
    """Episodes that start inside --inject-window (fractions of --total-steps) draw --inject,
    all others --noise; --inject off keeps --noise throughout."""
    from eirm_jax.config import TrainConfig, resolve
    from eirm_jax.trainer import Trainer

    cfg, _ = resolve(TrainConfig(algo="sac", total_steps=1000, **dict(CONFIG, inject="high")),
                     "cpu")
    trainer = Trainer(cfg)
    normal, high = noise_lib.regime_index("normal"), noise_lib.regime_index("high")
    # 4 envs: iteration i has done 4 i env steps; the window is [400, 600)
    got = {i: int(trainer.scheduled_regime(jnp.int32(i))) for i in (0, 99, 100, 149, 150, 249)}
    assert got == {0: normal, 99: normal, 100: high, 149: high, 150: normal, 249: normal}
    off = Trainer(resolve(TrainConfig(algo="sac", total_steps=1000, **CONFIG),
                          "cpu")[0])
    assert int(off.scheduled_regime(jnp.int32(120))) == normal


def test_time_limit_ends_the_run_with_an_evaluation(open_scene, learned, tmp_path, capsys):
    from eirm_jax.train import main

    out = tmp_path / "run"
    assert main(_cli_args(algo="eirm", eval_episodes=32, eval_noise="level0", out=str(out),
                          total_steps=3 * CHUNK_STEPS, time_limit_s=0.001)) == 0
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [CHUNK_STEPS]
    evals = [json.loads(x) for x in (out / "eval.jsonl").read_text().splitlines()]
    assert [(e["step"], e["noise"]) for e in evals] == [(CHUNK_STEPS, "level0")]
    assert (out / "checkpoints" / "1").is_dir()
    assert "--time-limit-s=0.001 reached" in capsys.readouterr().out


def test_checkpoint_without_buffers_is_evaluable_not_resumable(open_scene, learned, tmp_path,
                                                              capsys):
    from eirm_jax import evaluate
    from eirm_jax.train import main

    out = tmp_path / "run"
    # 32 episodes: the learned fixture's test program, so it comes from the compilation cache
    common = dict(algo="eirm", eval_episodes=32, eval_noise="level0", out=str(out))
    assert main(_cli_args(total_steps=CHUNK_STEPS, checkpoint_buffers=False, **common)) == 0
    capsys.readouterr()
    assert main(_cli_args(total_steps=2 * CHUNK_STEPS, resume=True, **common)) == 2
    err = capsys.readouterr().err
    assert "can be evaluated, not resumed" in err and err.count("\n") == 1
    final = json.loads((out / "eval.jsonl").read_text().splitlines()[-1])
    assert evaluate.main(["--run", str(out), "--noise", "level0", "--episodes", "32"]) == 0
    row = json.loads((out / "test.jsonl").read_text().splitlines()[0])
    assert row["success_rate"] == final["success_rate"]
    assert row["episode_reward"] == pytest.approx(final["episode_reward"], rel=1e-5)


def test_evaluate_writes_a_video_of_test_episodes(open_scene, learned, tmp_path):
    from PIL import Image

    from eirm_jax.evaluate import main

    video = tmp_path / "episodes.gif"
    # 32 episodes: the learned run's test program, reused (the video's program is its own)
    assert main(["--run", learned["out"], "--noise", "level2", "--episodes", "32",
                 "--out", str(tmp_path / "t.jsonl"), "--video", str(video),
                 "--video-episodes", "2", "--video-stride", "40"]) == 0
    with Image.open(video) as gif:
        frames = gif.n_frames
        width, height = gif.size
    rows = [json.loads(x) for x in (tmp_path / "t.jsonl").read_text().splitlines()]
    assert frames >= 2 and width > height  # one frame per decision of the two episodes
    assert frames <= 2 * (envs.make("open", image_height=8, image_width=10).config.max_steps
                          // 40 + 1)
    assert rows and not list(tmp_path.glob("*.partial*"))


def test_tensorboard_events_carry_every_logged_scalar(learned):
    from eirm_jax.tblog import read_scalars

    run = pathlib.Path(learned["out"])
    scalars = read_scalars(run / "tensorboard" / "seed_0")
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    for key in ("success_rate", "loss_critic", "pl_mean", "beta", "env_steps_per_s"):
        logged = [(r["step"], r[key]) for r in rows if r.get(key) is not None]
        assert [s for s, _ in scalars[key]] == [s for s, _ in logged], key
        np.testing.assert_allclose([v for _, v in scalars[key]], [v for _, v in logged],
                                   rtol=1e-6, err_msg=key)
    final = learned["final_eval"]
    for r in final:
        (step, value), = scalars[f"eval/{r['noise']}/success_rate"][-1:]
        assert step == r["step"] and value == pytest.approx(r["success_rate"])


def test_runs_that_differ_only_in_run_fields_share_programs(open_scene):
    from eirm_jax.config import TrainConfig, resolve
    from eirm_jax.trainer import programs

    def made(**kw):
        cfg, _ = resolve(TrainConfig(algo="sac", **{**CONFIG, "total_steps": STEPS, **kw}), "cpu")
        return programs(cfg, None)

    first = made(out="/tmp/a", eval_episodes=4)
    assert made(out="/tmp/b", eval_episodes=8, checkpoint_every=3, resume=True,
                total_steps=2 * STEPS) is first  # inject off: total_steps is a run field
    assert made(out="/tmp/a", gamma=0.9)[0] is not first[0]  # a program field
    window = dict(inject="high", inject_window=(0.4, 0.6))  # the window is in total_steps
    assert made(**window)[0] is not made(total_steps=2 * STEPS, **window)[0]


def test_collisions_experiment_reports_each_episode_end_pose_and_monitor(open_scene, learned,
                                                                         capsys):
    """experiments/collisions.py on a trained eirm run: one row per episode, its end named; a
    collision names a ray angle, a time-out or success none; the end pose lies in the scene; the
    monitor's cost and EIRM of the last actions are probabilities; a bad scene is refused."""
    from experiments import collisions

    rows = collisions.main(["--run", learned["out"], "--scene", "open",
                            "--episodes", "6"])
    env = envs.make("open", image_height=8, image_width=10)
    x0, x1, y0, y1 = env.geometry.bounds
    assert len(rows) == 6
    for r in rows:
        assert r["end"] in ("success", "collision", "time-out")
        assert 1 <= r["steps"] <= env.config.max_steps
        assert (r["ray_deg"] is not None) == (r["end"] == "collision")
        if r["ray_deg"] is not None:
            assert -180 <= r["ray_deg"] <= 180
        x, y, _ = r["end_pose"]
        assert x0 <= x <= x1 and y0 <= y <= y1
        assert 1 <= len(r["last_cost"]) <= 3 and len(r["last_eirm"]) == len(r["last_cost"])
        assert all(0 <= v <= 1 for v in r["last_cost"] + r["last_eirm"])
        assert set(r["last_override"]) <= {0.0, 1.0}
    summary = capsys.readouterr().out.strip().splitlines()[-1]
    assert summary.startswith("open level0:") and "of 6" in summary
    with pytest.raises(SystemExit, match="--scene 'nowhere'"):
        collisions.main(["--run", learned["out"], "--scene", "nowhere"])
    with pytest.raises(SystemExit, match="--epsilon=1.5 is invalid; allowed: 0 <= epsilon <= 1"):
        collisions.main(["--run", learned["out"], "--epsilon", "1.5"])


def test_an_agent_that_reads_the_rangefinder_traces_every_step(open_scene):
    """--range-inputs 8, traced only (no compilation): the replay keeps the ring, the world
    model reads z with the 8 sectors, and a chunk (acting, rollouts, model and agent updates)
    keeps the state's shapes (tests/test_config.py checks the sector features z holds)."""
    from eirm_jax.config import TrainConfig, resolve
    from eirm_jax.trainer import Trainer

    cfg, _ = resolve(TrainConfig(algo="eirm", total_steps=STEPS,
                                 **dict(CONFIG, range_inputs=8)), "cpu")
    trainer = Trainer(cfg)
    shapes = jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
    rows = CONFIG["buffer_size"] // CONFIG["num_envs"]
    assert shapes.real.ranges.shape == (rows, CONFIG["num_envs"], 64)
    assert trainer.nets.latent_size == CONFIG["latent_size"] + 8
    assert trainer.model.input_size == (envs.STATE_SIZE + CONFIG["latent_size"] + 8 + 2
                                        + trainer.model.context_size)
    after = jax.eval_shape(lambda ts: trainer.chunk(ts)[0], shapes)
    leaves = lambda t: [(x.shape, x.dtype) for x in jax.tree.leaves(t)]  # noqa: E731
    assert jax.tree.structure(after) == jax.tree.structure(shapes)
    assert leaves(after) == leaves(shapes)
