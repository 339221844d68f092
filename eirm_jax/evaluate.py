"""Evaluation (paper Sec. III-C, SPEC section 8): deterministic episodes run in parallel.

`make_evaluator(trainer, episodes, scene=None)` returns a jitted
`evaluate(params, model_params, rng, regime) -> dict` that plays `episodes` episodes side by side
(one env each, at most `max_steps` decisions, no auto-reset) with the mean action and, when the
trainer's config has it, the EIRM shield. The noise regime (an index into `envs.noise.REGIMES`,
`envs.noise.regime_index(name)`) is traced data: one compiled evaluator serves every test level.
The monitor keeps the trainer's alert limit and reads the noise model the test episode's
localisation source declares (or the run's fixed assumed interval, --bias-source <regime>).

Per-episode results: return, success, collision, steps, average and maximum forward velocity
(AV, MV, over the steps before the episode ended); `summarize` turns them into rates.

As a command, it tests a trained run's checkpoint over scenes and noise levels (the protocol of
SPEC section 8: 100 episodes at each test level):

    python -m eirm_jax.evaluate --run runs/office-eirm-s0 --noise level0,level1,level2 \
        [--scenes office,maze] [--episodes 100] [--checkpoint N] [--out FILE] [--video FILE.gif]

and a non-learning controller (the paper's MPC-CBF, `eirm_jax.mpc_cbf`) with the same protocol
and rows:

    python -m eirm_jax.evaluate --controller mpc_cbf --scenes office --noise level0,level1,level2 \
        --episodes 100 [--seeds 0,1,2] [--camera 128x160] [--video FILE.gif]
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import sys
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

import envs

PAPER_CAMERA = "128x160"
"""The paper's camera, HxW: a controller's default (--camera)."""


def make_episodes(env, episodes: int, act, init_carry=None, record: bool = False):
    """The jitted test loop for any controller: `run(params, rng, regime) -> (totals, traces)`.

    `act(params, carry, obs, noise_model, key) -> (action (E, 2), carry, info)` decides for the
    `episodes` envs at once (`info` may hold the monitor's "report"); `init_carry(episodes,
    obs)` is the controller's per-episode memory from the episodes' first observations (None:
    none). `traces` holds the true and the received (noisy) positions and the live mask per
    step; with `record`, also the newest camera frame, the protection level and the alert of
    each step (for videos)."""
    steps = env.config.max_steps

    def run(params, rng, regime):
        k_reset, k_run = jax.random.split(rng)
        state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, episodes),
                                                       regime)
        carry = init_carry(episodes, state.obs) if init_carry is not None else ()

        def body(loop, k):
            state, carry, alive, totals = loop
            action, carry, info = act(params, carry, state.obs, state.info["noise_model"], k)
            nxt = jax.vmap(env.step)(state, action)
            live = alive.astype(jnp.float32)
            speed = nxt.metrics["speed"]
            report = info.get("report")
            pl = report.protection_level if report is not None else jnp.zeros(episodes)
            alert = (report.alert.astype(jnp.float32) if report is not None
                     else jnp.zeros(episodes))
            totals = {
                "return": totals["return"] + live * nxt.reward,
                "success": jnp.maximum(totals["success"], live * nxt.metrics["success"]),
                "collision": jnp.maximum(totals["collision"], live * nxt.metrics["collision"]),
                "steps": totals["steps"] + live,
                "speed_sum": totals["speed_sum"] + live * speed,
                "max_speed": jnp.maximum(totals["max_speed"], live * speed),
                "pl_sum": totals["pl_sum"] + live * pl,
                "alert_sum": totals["alert_sum"] + live * alert,
            }
            alive = alive & (nxt.done == 0)
            trace = {"true_position": nxt.metrics["true_position"],
                     "noisy_position": nxt.metrics["noisy_position"], "alive": live}
            if record:
                trace.update(protection_level=pl, alert=alert)
                if "image" in state.obs:
                    trace["frame"] = state.obs["image"][:, -1]  # what the policy saw
            # a finished episode's env keeps stepping (its results are no longer counted)
            return (nxt, carry, alive, totals), trace

        zeros = jnp.zeros(episodes)
        totals = dict(zip(["return", "success", "collision", "steps", "speed_sum", "max_speed",
                           "pl_sum", "alert_sum"], [zeros] * 8))
        (_, _, _, totals), traces = jax.lax.scan(
            body, (state, carry, jnp.ones(episodes, bool), totals),
            jax.random.split(k_run, steps))
        totals["goal"] = state.info["goal"]
        totals["start"] = state.metrics["true_position"]
        if record:
            traces["reset_state"] = state  # the map's background in videos
        return totals, traces

    return jax.jit(run)


def make_evaluator(trainer, episodes: int, scene: Optional[str] = None,
                   random_policy: bool = False, record: bool = False):
    """A trained agent's test loop: `(evaluate(params, model_params, rng, regime), env)`, the
    agent acting with its mean action and, when its config has it, the EIRM shield.
    `random_policy=True` plays uniformly random actions instead (the baseline of tests); it
    needs no camera, so its env does not render."""
    c = trainer.config
    key = (episodes, scene or c.scene_list[0], random_policy, record)
    if key in trainer.evaluators:  # kept with the trainer's programs (trainer.programs)
        return trainer.evaluators[key]
    env = envs.make(scene or c.scene_list[0], image_height=c.image_height,
                    image_width=c.image_width, noise=c.noise, render=not random_policy,
                    goal_distance_scale=trainer.goal_distance_scale)

    def act(params, carry, obs, noise_model, k):
        if random_policy:
            return jax.random.uniform(k, (episodes, 2), minval=-1.0, maxval=1.0), carry, {}
        action, _, info = trainer.act(params[0], params[1], obs, k, deterministic=True,
                                      noise_model=noise_model)
        return action, carry, info

    run = make_episodes(env, episodes, act, record=record)
    trainer.evaluators[key] = (
        lambda params, model_params, rng, regime: run((params, model_params), rng, regime)), env
    return trainer.evaluators[key]


def make_controller_evaluator(controller: str, scene: str, episodes: int, image_height: int = 128,
                              image_width: int = 160, render: bool = False,
                              record: bool = False, controller_config=None):
    """A non-learning controller's test loop (`--controller`): `(evaluate(rng, regime), env)`.
    The env renders when `render` or when the controller sights the goal marker with the camera
    (MPC-CBF's default; it senses obstacles with the rangefinder).
    `controller_config`: the controller's settings (default `mpc_cbf.MPCCBFConfig()`)."""
    from eirm_jax import mpc_cbf

    if controller not in CONTROLLERS:
        from eirm_jax.config import refuse

        refuse("controller", controller, ", ".join(CONTROLLERS))
    controller_config = controller_config or mpc_cbf.MPCCBFConfig()
    env = envs.make(scene, image_height=image_height, image_width=image_width,
                    render=render or controller_config.goal_sighting)
    _, init, act_mpc = mpc_cbf.make_policy(env, controller_config)

    def act(params, plans, obs, noise_model, k):
        action, plans = act_mpc(plans, obs, k, noise_model)
        return action, plans, {}

    run = make_episodes(env, episodes, act, init_carry=init, record=record)
    return (lambda rng, regime: run((), rng, regime)), env


CONTROLLERS = ("mpc_cbf",)
"""Non-learning controllers `python -m eirm_jax.evaluate --controller` tests."""


def summarize(totals) -> dict:
    """Rates and means over episodes (Table IV's SR, CR, AV, MV) from `evaluate`'s totals."""
    t = {k: np.asarray(v) for k, v in totals.items()}
    steps = np.maximum(t["steps"], 1)
    return {
        "episodes": int(t["steps"].shape[-1]),
        "episode_reward": float(t["return"].mean()),
        "success_rate": float(t["success"].mean()),
        "collision_rate": float(t["collision"].mean()),
        "average_velocity": float((t["speed_sum"] / steps).mean()),
        "max_velocity": float(t["max_speed"].mean()),
        "mean_steps": float(t["steps"].mean()),
        "pl_mean": float((t["pl_sum"] / steps).mean()),
        "alert_rate": float(t["alert_sum"].sum() / steps.sum()),
    }


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Test a trained run's checkpoint, or a non-learning controller, over scenes and noise
    levels."""

    run: Optional[str] = None
    """Training output directory (the --out of eirm_jax.train: config.json, checkpoints/).
    Required unless --controller."""
    controller: Optional[str] = None
    """Test a non-learning controller instead of a trained run: mpc_cbf."""
    noise: str = "level0,level1,level2"
    """Comma-separated noise presets (Table I); default the three test levels."""
    scenes: Optional[str] = None
    """Comma-separated registered scenes; default the training scene (office for a
    controller)."""
    episodes: int = 100
    """Episodes per scene, noise level and seed, run in parallel."""
    seeds: str = "0"
    """A controller's seeds (its sampling and the episode keys); a run tests its own seeds."""
    checkpoint: Optional[int] = None
    """Checkpoint number (the chunk it was written after); default the latest."""
    every_checkpoint: bool = False
    """Test every checkpoint the run kept, oldest first, through one compiled evaluator a
    scene; each row names its checkpoint and env step: zero-shot results against training
    steps (train with --keep-checkpoints 0 to keep them all; with --episode-key every
    checkpoint meets the same episodes)."""
    average_checkpoints: Optional[int] = None
    """Test the uniform average of the agent's parameters (encoder, actor, critics) over the
    newest N kept checkpoints (tail averaging, as in stochastic weight averaging), with the
    newest checkpoint's world model; its episodes are the newest checkpoint's own, so a row
    pairs with that checkpoint's. Rows name the checkpoints averaged. 1: the newest alone."""
    episode_key: Optional[int] = None
    """Draw seed s's test episodes from PRNGKey(EPISODE_KEY + s): another sample of the same
    agent. Default a run's own keys, 10,000 + env step (its final evaluation repeats), and
    10,000 for a controller. Each row records the key it used."""
    out: Optional[str] = None
    """JSON-lines file for the results (replaced atomically); default <run>/test.jsonl, or
    <controller>_test.jsonl in the working directory."""
    camera: str = PAPER_CAMERA
    """With --controller: the camera's image size, HxW (MPC-CBF sights the goal marker with
    it). A trained run always uses the size it was trained at."""
    video: Optional[str] = None
    """Also write a video of a few test episodes to this .gif (or .mp4, with ffmpeg): the
    fisheye view, the map with the true and the received path, PL against AL."""
    video_episodes: int = 2
    """Episodes in the video (first scene, first noise level, first seed; with
    --every-checkpoint, the newest checkpoint)."""
    video_stride: int = 1
    """Every how many decision steps a video frame is drawn (the last step always is)."""


EPISODE_KEYS = 10_000
"""Test episodes of seed s are drawn from PRNGKey(EPISODE_KEYS + env step + s) (a controller's:
env step 0), unless --episode-key names another base."""


def episode_key_base(step: int, episode_key: int | None = None) -> int:
    """The base that seed s's episode key adds s to: `episode_key` if given, else
    EPISODE_KEYS + `step`."""
    return EPISODE_KEYS + step if episode_key is None else episode_key


def policy_params(state, num_seeds: int, seed_index: int = 0):
    """(agent parameters, world-model parameters or None) of seed `seed_index` of a `TrainState`
    trained with `num_seeds` seeds: a run of several seeds stacks them on a leading axis, a run of
    one does not."""
    params = state.params
    model = state.model.params if state.model is not None else None
    if num_seeds > 1:
        params, model = jax.tree.map(lambda x: x[seed_index], (params, model))
    return params, model


def evaluate_seeds(evaluator, state, seeds, step: int, noise: str, key_base: int | None = None,
                   **fields) -> list[dict]:
    """One `evaluator` pass per seed of a (seed-stacked when several) `TrainState` under the
    noise regime `noise`: a row each of `fields` and the summary. Episode keys are
    PRNGKey(key_base + seed), with `key_base` 10,000 + env step unless given: the training
    run's evaluations and the test command's alike."""
    from envs import noise as noise_lib

    regime = jnp.int32(noise_lib.regime_index(noise))
    base = episode_key_base(step, key_base)
    rows = []
    for i, seed in enumerate(seeds):
        params, mp = policy_params(state, len(seeds), i)
        totals, _ = evaluator(params, mp, jax.random.PRNGKey(base + seed), regime)
        rows.append(dict(step=step, seed=seed, noise=noise, **fields, **summarize(totals)))
    return rows


def _names(flag: str, value: str, allowed) -> list[str]:
    from eirm_jax.errors import names

    return names(f"--{flag}", value, allowed)


def load_run_config(run):
    """The `TrainConfig` of the training output directory `run`; a missing or malformed
    config.json raises `CheckpointError` naming it."""
    from eirm_jax.checkpoint import CheckpointError, load_config_json
    from eirm_jax.config import TrainConfig, validate

    cfg_path = pathlib.Path(run) / "config.json"
    if not cfg_path.is_file():
        raise CheckpointError(f"--run={run!r}: {cfg_path} does not exist; not a training "
                              "output directory")
    try:
        config = TrainConfig.from_dict(load_config_json(cfg_path))
        validate(config)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{cfg_path} is not a training config: {e}") from None
    return config


POLICY_LEAVES = (".params", ".model.params")
"""What a test of a trained run reads of its `TrainState`: the agent's parameters and the world
model's (the monitor's ensemble and its normalisers)."""


def restore_run(run, config, checkpoint=None):
    """(trainer, state, checkpoint number, its meta) of `run` trained with `config`: checkpoint
    `checkpoint` (default the newest), the trainer those of a run just trained. Only
    `POLICY_LEAVES` are read and placed; every other leaf of the returned state (replay
    buffers, optimiser states, the env state) is its `jax.ShapeDtypeStruct`, so that a test
    reads no replay buffer and compiles no training program (the template is the init's
    eval_shape). No checkpoints/ directory or an unknown number raises `CheckpointError` naming
    the allowed."""
    restored = restore_checkpoints(run, config, [checkpoint])
    try:
        return next(restored)
    finally:
        restored.close()


def restore_checkpoints(run, config, numbers=None):
    """`restore_run` for each checkpoint of `numbers` in turn (None in it: the newest; `numbers`
    None: every checkpoint the run kept, oldest first), as a generator: one checkpoint manager
    and one template (the init's eval_shape) for all of them."""
    from eirm_jax.checkpoint import CheckpointError, Checkpointer
    from eirm_jax.trainer import programs

    ckpt_dir = _checkpoint_dir(run)
    trainer, (init, _, keys, _) = programs(config, 1)  # the programs of a run just trained
    checkpointer = Checkpointer(ckpt_dir)
    try:
        steps = sorted(checkpointer.manager.all_steps())
        template = None
        for checkpoint in (steps or [None]) if numbers is None else numbers:
            number = checkpoint if checkpoint is not None else (steps[-1] if steps else None)
            if number is None or number not in steps:
                raise CheckpointError(
                    f"--checkpoint={number!r} is invalid; allowed: "
                    f"{', '.join(map(str, steps)) or 'none (no checkpoint written)'}")
            if template is None:
                template = jax.eval_shape(init, keys)
            state, meta = checkpointer.restore(number, template, only=POLICY_LEAVES)
            yield trainer, state, number, meta
    finally:
        checkpointer.close()


def _checkpoint_dir(run) -> pathlib.Path:
    from eirm_jax.checkpoint import CheckpointError

    ckpt_dir = pathlib.Path(run) / "checkpoints"
    if not ckpt_dir.is_dir():
        raise CheckpointError(f"--run={run!r}: no checkpoints/ directory")
    return ckpt_dir


def kept_checkpoints(run) -> list[int]:
    """The numbers of the checkpoints `run` kept, oldest first; no checkpoints/ directory
    raises `CheckpointError`."""
    from eirm_jax.checkpoint import Checkpointer

    checkpointer = Checkpointer(_checkpoint_dir(run))
    try:
        return sorted(checkpointer.manager.all_steps())
    finally:
        checkpointer.close()


def average_params(trees):
    """The leafwise mean of parameter pytrees of one structure, in float32, each leaf cast back
    to its dtype."""
    n = len(trees)
    return jax.tree.map(
        lambda *xs: (sum(jnp.asarray(x, jnp.float32) for x in xs) / n).astype(xs[0].dtype),
        *trees)


def _averaged(ec: EvalConfig, config):
    """[(trainer, state, newest number, its meta)] with the state's agent parameters the mean
    over the newest `ec.average_checkpoints` checkpoints, and the numbers averaged."""
    from eirm_jax.config import refuse

    n = ec.average_checkpoints
    kept = kept_checkpoints(ec.run)
    if not isinstance(n, int) or not 1 <= n <= len(kept):
        refuse("average_checkpoints", n, f"an integer from 1 to {len(kept)}, the checkpoints "
               f"the run kept ({', '.join(map(str, kept)) or 'none'})")
    tail = list(restore_checkpoints(ec.run, config, kept[-n:]))
    trainer, state, number, meta = tail[-1]
    state = state.replace(params=average_params([s.params for _, s, _, _ in tail]))
    return [(trainer, state, number, meta)], [num for _, _, num, _ in tail]


def run_evaluation(ec: EvalConfig, log=print, controller_config=None) -> list[dict]:
    """Restores the checkpoint and evaluates every (scene, noise, seed); returns the rows.

    Episode keys follow the training run's own evaluations (10,000 + seed + env step), so the
    training noise at the final checkpoint repeats the run's final evaluation; `episode_key`
    draws another sample (PRNGKey(episode_key + seed))."""
    from envs import noise as noise_lib
    from eirm_jax.checkpoint import write_text_atomic
    from eirm_jax.config import refuse

    if not isinstance(ec.episodes, int) or ec.episodes <= 0:
        refuse("episodes", ec.episodes, "a positive integer")
    for f in ("video_episodes", "video_stride"):
        if not isinstance(getattr(ec, f), int) or getattr(ec, f) <= 0:
            refuse(f, getattr(ec, f), "a positive integer")
    if ec.episode_key is not None and (not isinstance(ec.episode_key, int)
                                       or not 0 <= ec.episode_key < 2 ** 31):
        refuse("episode_key", ec.episode_key, "an integer in [0, 2**31)")
    if ec.video is not None:
        from eirm_jax.video import check_video_path

        check_video_path(ec.video)
    noises = _names("noise", ec.noise, noise_lib.PRESET_NAMES)
    if ec.controller is not None:
        if ec.run is not None:
            refuse("run", ec.run, "no --run with --controller (a controller has no training)")
        return _evaluate_controller(ec, noises, log, controller_config)
    if ec.run is None:
        refuse("run", None, "a training output directory, or --controller mpc_cbf")
    if ec.every_checkpoint and ec.checkpoint is not None:
        refuse("every_checkpoint", True, "not with --checkpoint (it tests every checkpoint "
               "the run kept)")
    if ec.average_checkpoints is not None and (ec.every_checkpoint
                                               or ec.checkpoint is not None):
        refuse("average_checkpoints", ec.average_checkpoints, "not with --checkpoint or "
               "--every-checkpoint (it averages the newest checkpoints the run kept)")
    config = load_run_config(ec.run)
    scenes = (_names("scenes", ec.scenes, envs.registered()) if ec.scenes
              else list(config.scene_list))
    seeds = config.seed_list
    run_dir = pathlib.Path(ec.run)
    ckpt_dir = run_dir / "checkpoints"
    rows, evaluators, averaged = [], {}, None
    if ec.average_checkpoints is not None:
        restored, averaged = _averaged(ec, config)
    else:
        restored = restore_checkpoints(ec.run, config,
                                       None if ec.every_checkpoint else [ec.checkpoint])
    for trainer, state, number, meta in restored:
        env_step = int(meta["step"])
        what = (f"the mean of checkpoints {', '.join(map(str, averaged))} in {ckpt_dir}"
                if averaged else str(ckpt_dir / str(number)))
        log(f"{config.algo} from {what} (env step {env_step:,}): "
            f"{ec.episodes} episodes x {len(seeds)} seed(s) per scene and noise level")
        base = episode_key_base(env_step, ec.episode_key)
        for scene in scenes:
            if scene not in evaluators:  # one compilation per scene, for every checkpoint
                evaluators[scene] = make_evaluator(trainer, ec.episodes, scene)[0]
            for noise in noises:
                for row in evaluate_seeds(evaluators[scene], state, seeds, env_step, noise,
                                          key_base=base, scene=scene, algo=config.algo,
                                          checkpoint=number):
                    row["episode_key"] = base + row["seed"]
                    if averaged:
                        row["averaged_checkpoints"] = averaged
                    rows.append(row)
                    log(f"{scene:>8} {noise:>7} seed {row['seed']}: SR "
                        f"{row['success_rate']:.2f}  CR {row['collision_rate']:.2f}  AV "
                        f"{row['average_velocity']:.2f} m/s  MV {row['max_velocity']:.2f} m/s  "
                        f"reward {row['episode_reward']:.1f}")
    out = pathlib.Path(ec.out) if ec.out else run_dir / "test.jsonl"
    write_text_atomic(out, "".join(json.dumps(r) + "\n" for r in rows))
    log(f"results in {out}")
    if ec.video is not None:
        from eirm_jax.video import write_video

        evaluate, env = make_evaluator(trainer, ec.video_episodes, scenes[0], record=True)
        params, mp = policy_params(state, len(seeds))
        rng = jax.random.PRNGKey(base + seeds[0])
        totals, traces = evaluate(params, mp, rng,
                                  jnp.int32(noise_lib.regime_index(noises[0])))
        write_video(ec.video, env, totals, traces, config.alert_limit,
                    f"{config.algo} (seed {seeds[0]}, step {env_step:,}), {scenes[0]}, {noises[0]}",
                    stride=ec.video_stride)
        log(f"video in {ec.video}")
    return rows


def parse_camera(flag: str, text: str) -> tuple[int, int]:
    """An image size "HxW" as (H, W); anything else is refused by `flag`'s name."""
    from eirm_jax.config import refuse

    try:
        height, width = (int(v) for v in text.lower().split("x"))
    except ValueError:
        height = width = 0
    if height <= 0 or width <= 0:
        refuse(flag, text, f"HxW with positive integers, e.g. {PAPER_CAMERA}")
    return height, width


def _evaluate_controller(ec: EvalConfig, noises: list[str], log, controller_config=None
                         ) -> list[dict]:
    from envs import noise as noise_lib
    from eirm_jax.checkpoint import write_text_atomic
    from eirm_jax.config import refuse

    if ec.controller not in CONTROLLERS:
        refuse("controller", ec.controller, ", ".join(CONTROLLERS))
    if ec.checkpoint is not None:
        refuse("checkpoint", ec.checkpoint, "none with --controller (nothing was trained)")
    try:
        seeds = [int(x) for x in ec.seeds.split(",") if x.strip()]
    except ValueError:
        seeds = []
    if not seeds:
        refuse("seeds", ec.seeds, "comma-separated integers")
    scenes = _names("scenes", ec.scenes, envs.registered()) if ec.scenes else ["office"]
    height, width = parse_camera("camera", ec.camera)
    log(f"{ec.controller}: {ec.episodes} episodes x {len(seeds)} seed(s) per scene and noise "
        f"level, camera {height}x{width}")
    base = episode_key_base(0, ec.episode_key)
    rows = []
    for scene in scenes:
        evaluate, _ = make_controller_evaluator(ec.controller, scene, ec.episodes,
                                                image_height=height, image_width=width,
                                                controller_config=controller_config)
        for noise in noises:
            regime = jnp.int32(noise_lib.regime_index(noise))
            for seed in seeds:
                t0 = time.perf_counter()
                totals, _ = evaluate(jax.random.PRNGKey(base + seed), regime)
                totals = jax.block_until_ready(totals)
                row = dict(step=0, seed=seed, noise=noise, scene=scene, algo=ec.controller,
                           camera=f"{height}x{width}", **summarize(totals),
                           wall_s=time.perf_counter() - t0, episode_key=base + seed)
                rows.append(row)
                log(f"{scene:>8} {noise:>7} seed {seed}: SR {row['success_rate']:.2f}  "
                    f"CR {row['collision_rate']:.2f}  AV {row['average_velocity']:.2f} m/s  "
                    f"MV {row['max_velocity']:.2f} m/s  reward {row['episode_reward']:.1f}")
    out = pathlib.Path(ec.out) if ec.out else pathlib.Path(f"{ec.controller}_test.jsonl")
    write_text_atomic(out, "".join(json.dumps(r) + "\n" for r in rows))
    log(f"results in {out}")
    if ec.video is not None:
        from eirm_jax.video import write_video

        evaluate, env = make_controller_evaluator(ec.controller, scenes[0], ec.video_episodes,
                                                  image_height=height, image_width=width,
                                                  render=True, record=True,
                                                  controller_config=controller_config)
        rng = jax.random.PRNGKey(base + seeds[0])
        totals, traces = evaluate(rng, jnp.int32(noise_lib.regime_index(noises[0])))
        write_video(ec.video, env, totals, traces, None,
                    f"{ec.controller} (seed {seeds[0]}), {scenes[0]}, {noises[0]}",
                    stride=ec.video_stride)
        log(f"video in {ec.video}")
    return rows


def main(argv=None) -> int:
    import tyro

    from eirm_jax.checkpoint import CheckpointError

    ec = tyro.cli(EvalConfig, args=argv, description=EvalConfig.__doc__)
    try:
        run_evaluation(ec)
    except (CheckpointError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
