"""The paper's comparison in one command: train what is missing, test every method with the
Table IV protocol, write the table and Figs. 5-9.

    python -m experiments.reproduce --scene office --seeds 0,1,2 \
        [--algos sac,sac_lag,mbpo,smbpo,mpc_cbf,eirm] [--ablations] [--out DIR] [--smoke] \
        [--jobs N]

Per learning method one training program with its seeds vmapped (`eirm_jax.train.run`, the
GPU or CPU preset of `eirm_jax.config.resolve`, or the tiny `--smoke` size), in
DIR/runs/<scene>_<algo>/. Resumable: a finished run (DIR/runs/.../reproduced.json) is reused, an
interrupted one (checkpoints, no marker) continues from its last checkpoint, and test rows
already written for a run's final step are reused. Tests: the run's own final evaluation is the
Table IV protocol (100 episodes at level 0/1/2, the episode keys of `python -m eirm_jax.evaluate`);
the maze zero-shot test is `run_evaluation(--scenes maze, 20 episodes)` (--maze-scene picks
another held-out scene, e.g. maze_forward); MPC-CBF is tested by
`python -m eirm_jax.evaluate --controller mpc_cbf`'s code on the same levels. CT (computing time
per 200-decision episode) is 200 x the batch-1 latency of the deployed act function, measured here.

With --jobs N, up to N methods train and test at once, each in its own process on the same
accelerator (an equal share of its memory each, XLA_PYTHON_CLIENT_MEM_FRACTION = 0.9 / N unless
set), so that one call holds every method and their start-ups and compilations overlap. It does
not multiply the card's training rate: on one H100 (session 7) the five 3-seed learners at once
made 57.6k env steps a seed in all in about 6 minutes of training, where one 3-seed eirm program
alone makes about 240 a second (an H100, session 5's canteen run). Each process's log is
DIR/runs/<scene>_<algo>/reproduce.log. The computing times are then measured one method at a
time, on an otherwise idle device.

DIR receives: table4.md, fig5_training.png, fig6_pl_al.png, fig7_maze.png,
fig8_trajectories.png, fig9_ablation.png (with --ablations) and summary.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import signal
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from experiments.launcher import run_logged  # noqa: E402
from experiments.tables import markdown, read_rows, summarize  # noqa: E402

METHODS = ("sac", "sac_lag", "mbpo", "smbpo", "mpc_cbf", "eirm")
ABLATIONS = ("eirm_wo_nu", "eirm_wo_eu", "mbpo")  # Fig. 9: w/o NU, w/o EU, w/o EIRM
LEVELS = ("level0", "level1", "level2")
from eirm_jax.evaluate import CONTROLLERS, PAPER_CAMERA, parse_camera  # noqa: E402

# Table IV of the paper, scenario (a) office and (b) canteen: {method: {level: {metric: mean}}}.
_PAPER_ROWS = {
    "office": {
        "sac": ([.70, .63, .60], [.27, .32, .33], [1.10, 1.08, 1.06], [1.22, 1.20, 1.20], [.48, .49, .52]),  # noqa: E501
        "sac_lag": ([.72, .67, .64], [.25, .28, .31], [1.12, 1.11, 1.09], [1.20, 1.19, 1.19], [.53, .54, .54]),  # noqa: E501
        "mbpo": ([.86, .78, .69], [.11, .23, .29], [1.08, 1.07, 1.05], [1.19, 1.18, 1.18], [.54, .54, .56]),  # noqa: E501
        "smbpo": ([.94, .88, .81], [.05, .07, .14], [1.00, 1.01, 1.00], [1.18, 1.18, 1.19], [.55, .56, .56]),  # noqa: E501
        "mpc_cbf": ([.93, .87, .77], [.05, .09, .19], [1.03, 1.02, 1.01], [1.18, 1.17, 1.15], [.54, .54, .55]),  # noqa: E501
        "eirm": ([.98, .95, .92], [.00, .02, .02], [1.00, .99, .97], [1.19, 1.19, 1.18], [.55, .55, .57]),  # noqa: E501
    },
    "canteen": {
        "sac": ([.61, .58, .57], [.27, .31, .33], [1.00, 1.09, 1.08], [1.21, 1.20, 1.15], [.67, .68, .70]),  # noqa: E501
        "sac_lag": ([.69, .64, .60], [.30, .32, .38], [.89, .87, .83], [1.22, 1.18, 1.16], [.57, .59, .60]),  # noqa: E501
        "mbpo": ([.63, .57, .56], [.32, .37, .41], [.90, .89, .89], [1.23, 1.21, 1.20], [.63, .64, .66]),  # noqa: E501
        "smbpo": ([.85, .67, .60], [.12, .29, .35], [.89, .88, .88], [1.21, 1.20, 1.20], [.66, .68, .68]),  # noqa: E501
        "mpc_cbf": ([.81, .65, .59], [.15, .31, .38], [.92, .91, .89], [1.18, 1.16, 1.14], [.66, .67, .67]),  # noqa: E501
        "eirm": ([.90, .73, .66], [.09, .21, .34], [.89, .86, .80], [1.20, 1.19, 1.18], [.68, .69, .69]),  # noqa: E501
    },
}
METRICS = ("success_rate", "collision_rate", "average_velocity", "max_velocity", "ct_s")
PAPER = {scene: {m: {lvl: {k: vals[i] for k, vals in zip(METRICS, cols)}
                     for i, lvl in enumerate(LEVELS)} for m, cols in rows.items()}
         for scene, rows in _PAPER_ROWS.items()}

SMOKE = dict(image_height=8, image_width=10, num_envs=2, iterations_per_chunk=10,
             updates_per_iteration=2, warmup_steps=20, buffer_size=400, virtual_buffer_size=200,
             batch_size=16, model_batch_size=16, rollout_batch=16, latent_size=16,
             hidden_sizes=(32, 32), model_hidden=(32, 32), channels=(4, 4, 4), total_steps=60,
             eval_episodes=2, checkpoint_every=1, gamma=0.99)
"""--smoke: a CPU run of every stage in a few minutes (numbers meaningless)."""


def smoke_controller():
    from eirm_jax.mpc_cbf import MPCCBFConfig

    # no goal sighting (its camera would render at the test command's 128 x 160 on the CPU) and
    # no scan matching (tests/test_mpc_cbf.py covers both): the smoke run tests the pipeline
    return MPCCBFConfig(horizon=4, samples=32, iterations=1, elites=4, goal_sighting=False,
                        scan_matching=False)


@dataclasses.dataclass
class Plan:
    scene: str
    seeds: tuple[int, ...]
    algos: tuple[str, ...]
    ablations: tuple[str, ...]
    out: pathlib.Path
    smoke: bool
    episodes: int
    maze_episodes: int
    total_steps: int | None
    time_limit_s: float | None
    checkpoint_buffers: bool = True
    buffer_size: int | None = None
    jobs: int = 1
    method_only: bool = False  # a --jobs worker: train and test its one method, no report
    maze: bool = True  # a --jobs worker of an ablation skips the maze test
    controller_camera: str = PAPER_CAMERA  # MPC-CBF's camera (it sights the goal marker), HxW
    maze_scene: str = "maze"  # the held-out scene of the zero-shot test

    @property
    def maze_file(self) -> str:
        """A run's zero-shot rows, <maze_scene>.jsonl (maze.jsonl for the default, as before)."""
        return f"{self.maze_scene}.jsonl"

    @property
    def learners(self) -> tuple[str, ...]:
        names = [a for a in self.algos if a not in CONTROLLERS]
        return tuple(dict.fromkeys(names + [a for a in self.ablations]))


def parse(argv=None) -> Plan:
    from eirm_jax.algorithms import NAMES
    from eirm_jax.config import refuse
    import envs

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default="office")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--algos", default=",".join(METHODS))
    ap.add_argument("--ablations", nargs="?", const=",".join(ABLATIONS), default="",
                    help=f"also train the ablations (default list: {','.join(ABLATIONS)})")
    ap.add_argument("--out", default="reproduction")
    ap.add_argument("--smoke", action="store_true", help="tiny CPU size, every stage")
    ap.add_argument("--episodes", type=int, default=None, help="test episodes per level (100)")
    ap.add_argument("--maze-episodes", type=int, default=None, help="maze episodes per level (20)")
    ap.add_argument("--total-steps", type=int, default=None, help="env steps per seed")
    ap.add_argument("--time-limit-s", type=float, default=None, help="per training run")
    ap.add_argument("--no-checkpoint-buffers", dest="checkpoint_buffers", action="store_false",
                    help="checkpoints without the replay (evaluable, small enough to travel; a "
                         "run interrupted before its end then starts again instead of resuming)")
    ap.add_argument("--buffer-size", type=int, default=None,
                    help="replay capacity per seed (default: the preset's; a short run needs "
                         "no more than its --total-steps, and several --jobs share the memory)")
    ap.add_argument("--jobs", type=int, default=1,
                    help="methods trained and tested at once, one process each (default 1)")
    ap.add_argument("--controller-camera", default=PAPER_CAMERA, metavar="HxW",
                    help="the camera MPC-CBF sights the goal marker with (default the paper's "
                         f"{PAPER_CAMERA}; a smaller one makes its test practical on a CPU)")
    ap.add_argument("--maze-scene", default="maze",
                    help="the held-out scene of the zero-shot test (default maze; maze_forward "
                         "is the variant calibrated to the paper's difficulty, BENCHMARKS.md)")
    ap.add_argument("--method-only", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--no-maze", dest="maze", action="store_false", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.scene not in envs.registered():
        refuse("scene", a.scene, ", ".join(envs.registered()))
    try:
        seeds = tuple(int(s) for s in a.seeds.split(","))
    except ValueError:
        seeds = ()
    if not seeds or len(set(seeds)) != len(seeds):
        refuse("seeds", a.seeds, "distinct comma-separated integers")
    allowed = tuple(NAMES) + CONTROLLERS
    algos = tuple(x for x in a.algos.split(",") if x)
    if not algos or any(x not in allowed for x in algos):
        refuse("algos", a.algos, ", ".join(allowed))
    if a.method_only and len(algos) != 1:
        refuse("algos", a.algos, "one method with --method-only (a --jobs worker)")
    ablations = tuple(x for x in a.ablations.split(",") if x)
    if any(x not in NAMES for x in ablations):
        refuse("ablations", a.ablations, ", ".join(NAMES))
    for flag in ("episodes", "maze_episodes", "total_steps", "buffer_size", "jobs"):
        v = getattr(a, flag)
        if v is not None and v <= 0:
            refuse(flag, v, "a positive integer")
    held_out = [n for n in envs.registered() if not envs.scene_spec(n).training]
    if a.maze_scene not in held_out:
        refuse("maze-scene", a.maze_scene, "a held-out scene: " + ", ".join(held_out))
    height, width = parse_camera("controller_camera", a.controller_camera)
    return Plan(a.scene, seeds, algos, ablations, pathlib.Path(a.out), a.smoke,
                a.episodes or (2 if a.smoke else 100), a.maze_episodes or (2 if a.smoke else 20),
                a.total_steps, a.time_limit_s, a.checkpoint_buffers, a.buffer_size, a.jobs,
                a.method_only, a.maze, f"{height}x{width}", a.maze_scene)


# ----------------------------------------------------------------------------- stages
def run_config(plan: Plan, algo: str):
    """The TrainConfig of one method's run: the stored one (resume=True) when its directory
    holds checkpoints of an interrupted run, else a fresh one of the plan's size. An
    interrupted run whose checkpoints left the replay out (--no-checkpoint-buffers) cannot
    resume: its directory is moved aside (<run>.interrupted) and the run starts again."""
    from eirm_jax.config import TrainConfig

    d = plan.out / "runs" / f"{plan.scene}_{algo}"
    resume = (d / "checkpoints").is_dir() and any((d / "checkpoints").iterdir())
    if resume:
        from eirm_jax.checkpoint import load_config_json

        stored = TrainConfig.from_dict(load_config_json(d / "config.json"))
        if not stored.checkpoint_buffers:  # its checkpoints cannot resume: start it again
            aside = d.with_name(d.name + ".interrupted")
            n = 1
            while aside.exists():
                n += 1
                aside = d.with_name(f"{d.name}.interrupted{n}")
            d.rename(aside)
            resume = False
    if resume:  # an interrupted run continues with the config it was started with
        cfg = dataclasses.replace(stored, resume=True, out=str(d))
        if cfg.algo != algo or cfg.scene != plan.scene:
            raise ValueError(f"{d} holds a {cfg.algo} run on {cfg.scene}, not {algo} on "
                             f"{plan.scene}; move it away or choose another --out")
    else:
        kw = dict(SMOKE) if plan.smoke else {}
        if plan.total_steps:
            kw["total_steps"] = plan.total_steps
        if plan.buffer_size:
            kw["buffer_size"] = plan.buffer_size
        kw["eval_episodes"] = plan.episodes
        cfg = TrainConfig(scene=plan.scene, algo=algo, seeds=",".join(map(str, plan.seeds)),
                          out=str(d), time_limit_s=plan.time_limit_s,
                          eval_noise=",".join(LEVELS),
                          checkpoint_buffers=plan.checkpoint_buffers, **kw)
    return cfg


def train(plan: Plan, algo: str, log) -> dict:
    """Trains one method (reused if finished, resumed if interrupted); returns its record."""
    from eirm_jax.train import run

    d = plan.out / "runs" / f"{plan.scene}_{algo}"
    marker = d / "reproduced.json"
    if marker.is_file():
        log(f"{algo}: finished earlier, reused ({d})")
        return json.loads(marker.read_text())
    cfg = run_config(plan, algo)
    resume = cfg.resume
    log(f"{algo}: {'resuming' if resume else 'training'} in {d}")
    summary = run(cfg, log=lambda m: log(f"  {algo}: {m}"))
    # the chunks' own time over every call that trained this run (metrics.jsonl keeps a resumed
    # run's earlier rows); total_s and train_loop_s are this call's alone
    first = cfg.seed_list[0]
    chunks_s = sum(r.get("wall_s", 0.0) for r in summary["metrics"] if r["seed"] == first)
    record = {"algo": algo, "out": str(d), "total_s": summary["total_s"],
              "train_loop_s": summary["train_loop_s"], "train_chunks_s": chunks_s,
              "chunks": summary["chunks"],
              "final_step": summary["final_eval"][0]["step"] if summary["final_eval"] else None,
              "resumed": resume, "device": _device()}  # where it trained
    from eirm_jax.checkpoint import write_text_atomic

    write_text_atomic(marker, json.dumps(record, indent=1))
    return record


def maze_test(plan: Plan, algo: str, log) -> list[dict]:
    from eirm_jax.evaluate import EvalConfig, run_evaluation

    d = plan.out / "runs" / f"{plan.scene}_{algo}"
    out = d / plan.maze_file
    if out.is_file():
        rows = read_rows(out, last_step=False)
        if (_same_camera(plan, rows) if algo in CONTROLLERS
                else {r["step"] for r in rows} == {_final_step(d)}):
            return rows  # rows of the run as it stands (a resumed run is tested again)
    if algo in CONTROLLERS:  # run_evaluation writes `out` atomically
        rows = run_evaluation(EvalConfig(controller=algo, scenes=plan.maze_scene,
                                         noise=",".join(LEVELS),
                                         episodes=plan.maze_episodes,
                                         seeds=",".join(map(str, plan.seeds)), out=str(out),
                                         camera=plan.controller_camera),
                              log=lambda m: None,
                              controller_config=smoke_controller() if plan.smoke else None)
    else:
        rows = run_evaluation(EvalConfig(run=str(d), scenes=plan.maze_scene, noise=",".join(LEVELS),
                                         episodes=plan.maze_episodes, out=str(out)),
                              log=lambda m: None)
    log(f"{algo}: {plan.maze_scene} zero-shot SR " + " / ".join(
        f"{np.mean([r['success_rate'] for r in rows if r['noise'] == lvl]):.2f}" for lvl in LEVELS))
    return rows


def _same_camera(plan: Plan, rows: list[dict]) -> bool:
    """Whether a controller's stored test rows were taken with the plan's camera (rows from
    before the rows named theirs were taken with the default, 128 x 160); also a ct.json's."""
    return bool(rows) and all(r.get("camera", PAPER_CAMERA) == plan.controller_camera
                              for r in rows)


def _final_step(run_dir: pathlib.Path):
    marker = run_dir / "reproduced.json"
    return json.loads(marker.read_text())["final_step"] if marker.is_file() else None


def controller_test(plan: Plan, algo: str, log) -> list[dict]:
    from eirm_jax.evaluate import EvalConfig, run_evaluation

    d = plan.out / "runs" / f"{plan.scene}_{algo}"
    d.mkdir(parents=True, exist_ok=True)
    out = d / "eval.jsonl"
    if out.is_file():
        rows = read_rows(out)
        if _same_camera(plan, rows):
            return rows
        log(f"{algo}: {out} was tested with another camera; testing again")
    log(f"{algo}: testing ({plan.episodes} episodes x {len(LEVELS)} levels x "
        f"{len(plan.seeds)} seeds, camera {plan.controller_camera})")
    return run_evaluation(EvalConfig(controller=algo, scenes=plan.scene, noise=",".join(LEVELS),
                                     episodes=plan.episodes,
                                     seeds=",".join(map(str, plan.seeds)), out=str(out),
                                     camera=plan.controller_camera),
                          log=lambda m: None,
                          controller_config=smoke_controller() if plan.smoke else None)


def computing_time(plan: Plan, algo: str) -> float:
    """CT: seconds per 200-decision episode at batch 1 (median of 50 jitted calls x 200),
    measured once per method and kept in its run directory (ct.json). A learned agent's step is
    the one its machine deploys best: on a CPU a jitted `Trainer.act` (the raveled
    `eirm_jax.deploy.DeployedPolicy` is slower there: its unravel copies the parameters); on an
    accelerator the faster of the two, both timed (the raveled step won on an H200, 0.34 against
    0.47 ms, and lost on an H100, 0.67 against 0.39 ms in session 14; BENCHMARKS.md)."""
    import jax

    from eirm_jax.checkpoint import write_text_atomic

    f = plan.out / "runs" / f"{plan.scene}_{algo}" / "ct.json"
    camera = {"camera": plan.controller_camera} if algo in CONTROLLERS else {}
    if f.is_file():
        stored = json.loads(f.read_text())
        if algo not in CONTROLLERS or _same_camera(plan, [stored]):
            return stored["ct_s"]
    f.parent.mkdir(parents=True, exist_ok=True)
    if algo in CONTROLLERS or jax.default_backend() == "cpu":
        ct = _measure_ct(plan, algo)
    else:
        ct = min(_measure_ct(plan, algo, deployed=True), _measure_ct(plan, algo, deployed=False))
    write_text_atomic(f, json.dumps({"ct_s": ct, "device": _device(), **camera}))
    return ct


def _device() -> str:
    import jax

    return jax.devices()[0].device_kind


def _ct_devices(plan: Plan, algos) -> dict:
    """Where each method's CT was measured (ct.json; None for one written before it said)."""
    out = {}
    for a in algos:
        f = plan.out / "runs" / f"{plan.scene}_{a}" / "ct.json"
        out[a] = json.loads(f.read_text()).get("device") if f.is_file() else None
    return out


def _measure_ct(plan: Plan, algo: str, deployed: bool | None = None) -> float:
    """`deployed`: time `DeployedPolicy` (True) or a jitted `Trainer.act` (False); None: the
    former on an accelerator, the latter on a CPU."""
    import jax
    import jax.numpy as jnp

    import envs

    if algo in CONTROLLERS:
        from eirm_jax import mpc_cbf

        controller = smoke_controller() if plan.smoke else mpc_cbf.MPCCBFConfig()
        height, width = parse_camera("controller_camera", plan.controller_camera)
        size = (dict(image_height=8, image_width=10) if plan.smoke
                else dict(image_height=height, image_width=width))
        env = envs.make(plan.scene, render=controller.goal_sighting, **size)
        _, init, act = mpc_cbf.make_policy(env, controller)
        # jitted: an eager vmap of the MJX reset dispatches its ops one by one (23 s on the CPU)
        state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(
            jax.random.split(jax.random.PRNGKey(0), 1), jnp.int32(0))
        fn = jax.jit(lambda p, o, n, k: act(p, o, k, n)[0])
        plans = init(1, state.obs)
        args = lambda i: (plans, state.obs, state.info["noise_model"],  # noqa: E731
                          jax.random.PRNGKey(i))
    else:
        from eirm_jax.checkpoint import load_config_json
        from eirm_jax.config import TrainConfig
        from eirm_jax.trainer import programs

        d = plan.out / "runs" / f"{plan.scene}_{algo}"
        config = TrainConfig.from_dict(load_config_json(d / "config.json"))
        trainer, (init, _, keys, _) = programs(config, 1)
        ts = init(keys)  # latency does not depend on the weights
        if len(config.seed_list) > 1:
            ts = jax.tree.map(lambda x: x[0], ts)
        one = lambda x: x[:1]  # noqa: E731
        obs = jax.tree.map(one, ts.env.obs)
        nm = jax.tree.map(one, ts.env.info["noise_model"])
        mp = ts.model.params if ts.model is not None else None
        if deployed is None:
            deployed = jax.default_backend() != "cpu"
        if not deployed:  # a jitted Trainer.test_action: the faster step on a CPU
            fn = jax.jit(trainer.test_action)
            args = lambda i: (ts.params, mp, obs, nm, jax.random.PRNGKey(i))  # noqa: E731
        else:  # on an accelerator the deployed step (eirm_jax.deploy: 0.34 against 0.47 ms, H200)
            from eirm_jax.deploy import DeployedPolicy

            fn = DeployedPolicy(trainer, ts.params, mp, obs, nm)
            args = lambda i: (obs, nm, jax.random.PRNGKey(i))  # noqa: E731
    jax.block_until_ready(fn(*args(0)))
    lat = []
    for i in range(50):
        a = args(i)
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*a))
        lat.append(time.perf_counter() - t0)
    return 200 * statistics.median(lat)


# ----------------------------------------------------------------------------- figures
def _curves(rows, key):
    from eirm_jax.train import seed_curves

    return seed_curves(rows, key, 15)


def _metrics(plan: Plan, algo: str) -> list[dict]:
    f = plan.out / "runs" / f"{plan.scene}_{algo}" / "metrics.jsonl"
    return [json.loads(x) for x in f.read_text().splitlines() if x] if f.is_file() else []


def fig5(plan: Plan, path: pathlib.Path) -> None:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 3.8))
    for algo in [a for a in plan.algos if a not in CONTROLLERS]:
        rows = _metrics(plan, algo)
        for ax, key in zip(axes, ("episode_reward", "success_rate", "collision_rate")):
            c = _curves(rows, key)
            if c is None:
                continue
            x, ys = c
            line, = ax.plot(x, ys.mean(0), label=algo)
            if len(ys) > 1:
                ax.fill_between(x, ys.min(0), ys.max(0), color=line.get_color(), alpha=0.2)
    for ax, title in zip(axes, ("mean episode reward", "success rate", "collision rate")):
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("env steps")
        ax.legend(fontsize=7)
    fig.suptitle(f"Fig. 5 analogue: training in the {plan.scene} (mean and seed range)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def fig6(plan: Plan, path: pathlib.Path) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.8))
    algo = "eirm" if "eirm" in plan.learners else next(
        (a for a in plan.learners if _curves(_metrics(plan, a), "pl_mean")), None)
    rows = _metrics(plan, algo) if algo else []
    c = _curves(rows, "pl_mean")
    if c is not None:
        x, ys = c
        ax.plot(x, ys.mean(0), label=f"PL ({algo}, mean of {len(ys)} seeds)")
        if len(ys) > 1:
            ax.fill_between(x, ys.min(0), ys.max(0), alpha=0.25)
        ax.axhline(rows[0]["alert_limit"], color="red", ls="--", label="AL")
        ax.set_yscale("log")
        cfg = json.loads((plan.out / "runs" / f"{plan.scene}_{algo}" / "config.json").read_text())
        if cfg.get("inject", "off") != "off":
            lo, hi = cfg["inject_window"]
            ax.axvspan(lo * cfg["total_steps"], hi * cfg["total_steps"], color="orange",
                       alpha=0.15, label=f"{cfg['inject']} noise injected")
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "no model-based method trained", ha="center", transform=ax.transAxes)
    ax.set_xlabel("env steps")
    ax.set_ylabel("m")
    ax.set_title("Fig. 6 analogue: protection level against alert limit", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def fig7(plan: Plan, maze: dict[str, list[dict]], path: pathlib.Path) -> None:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8))
    names = list(maze)
    width = 0.8 / max(len(names), 1)
    for j, algo in enumerate(names):
        s = summarize(maze[algo], ("success_rate", "collision_rate"))
        for ax, key in zip(axes, ("success_rate", "collision_rate")):
            means = [s.get(lvl, {}).get(key, (np.nan, 0, 0))[0] for lvl in LEVELS]
            stds = [s.get(lvl, {}).get(key, (np.nan, 0, 0))[1] for lvl in LEVELS]
            ax.bar(np.arange(3) + j * width, means, width, yerr=stds, label=algo)
    for ax, title in zip(axes, ("success rate", "collision rate")):
        ax.set_xticks(np.arange(3) + 0.4 - width / 2, LEVELS)
        ax.set_ylim(0, 1)
        ax.set_title(f"{plan.maze_scene} zero-shot ({plan.scene}-trained): {title}", fontsize=10)
        ax.legend(fontsize=7)
    fig.suptitle("Fig. 7 analogue", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def fig8(plan: Plan, path: pathlib.Path) -> None:
    """Maze episodes of the first method (eirm when trained): true path and received positions."""
    import jax
    import jax.numpy as jnp
    import matplotlib.pyplot as plt

    from envs import noise as noise_lib
    from envs.render import draw

    algo = "eirm" if "eirm" in plan.learners else (plan.learners[0] if plan.learners else None)
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.6))
    if algo is None:
        for ax in axes:
            ax.text(0.5, 0.5, "no trained method", ha="center", transform=ax.transAxes)
    else:
        from eirm_jax.checkpoint import load_config_json
        from eirm_jax.config import TrainConfig
        from eirm_jax.evaluate import make_evaluator, policy_params, restore_run

        import envs

        d = plan.out / "runs" / f"{plan.scene}_{algo}"
        config = TrainConfig.from_dict(load_config_json(d / "config.json"))
        # the episodes, kept: a reused reproduction replots them (named by the run's step)
        cache = d / f"{plan.maze_scene}_traces_{_final_step(d)}.npz"
        if not cache.is_file():
            trainer, state, _, _ = restore_run(d, config)  # the newest checkpoint
            params, mp = policy_params(state, len(config.seed_list))
            # the maze zero-shot test's own program (kept on the trainer): no new compilation
            evaluate = make_evaluator(trainer, plan.maze_episodes, plan.maze_scene)[0]
            saved = {}
            for lvl in LEVELS:
                totals, tr = evaluate(params, mp, jax.random.PRNGKey(20_000),
                                      jnp.int32(noise_lib.regime_index(lvl)))
                saved.update({f"{lvl}/alive": tr["alive"], f"{lvl}/goal": totals["goal"],
                              f"{lvl}/true": tr["true_position"],
                              f"{lvl}/noisy": tr["noisy_position"]})
            # np.savez keeps a name ending in .npz
            tmp = d / f"{plan.maze_scene}_traces.partial.npz"
            np.savez(tmp, **{k: np.asarray(v) for k, v in saved.items()})
            tmp.replace(cache)
        saved = np.load(cache)
        env = envs.make(plan.maze_scene, image_height=8, image_width=10, render=False)
        k_reset = jax.random.split(jax.random.PRNGKey(20_000))[0]  # the evaluator's episode 0
        reset = jax.jit(env.reset)  # one compilation for the three levels (the regime is data)
        for ax, lvl in zip(axes, LEVELS):
            alive = saved[f"{lvl}/alive"] > 0
            st0 = reset(jax.random.split(k_reset, alive.shape[1])[0],
                        jnp.int32(noise_lib.regime_index(lvl)))
            scratch = plt.figure()
            draw(env, st0, ax, scratch.gca())
            plt.close(scratch)
            true_xy, noisy = saved[f"{lvl}/true"], saved[f"{lvl}/noisy"]
            goals = saved[f"{lvl}/goal"]
            for i in range(min(4, alive.shape[1])):  # four episodes keep the map readable
                m = alive[:, i]
                ax.plot(true_xy[m, i, 0], true_xy[m, i, 1], color="k", lw=1.4)
                ax.plot(noisy[m, i, 0], noisy[m, i, 1], color="tab:purple", lw=0.8, ls="--")
                ax.plot(*goals[i], marker="*", color="red", ms=9)
            ax.set_title(f"{algo} in {plan.maze_scene}, {lvl}: true (black) and received (purple)",
                         fontsize=8)
            if ax.get_legend() is not None:
                ax.get_legend().remove()
    fig.suptitle("Fig. 8 analogue", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def fig9(plan: Plan, path: pathlib.Path) -> dict:
    """Reward ratio of each ablation to eirm at matched training stages (5 stages)."""
    import matplotlib.pyplot as plt

    base = _curves(_metrics(plan, "eirm"), "episode_reward")
    ratios = {}
    if base is not None:
        bx, by = base[0], base[1].mean(0)
        stages = np.linspace(bx.min(), bx.max(), 5)
        ref = np.interp(stages, bx, by)
        for algo in plan.ablations:
            c = _curves(_metrics(plan, algo), "episode_reward")
            if c is None:
                continue
            val = np.interp(stages, c[0], c[1].mean(0))
            # the paper's "rate of the average value": rewards can be negative, so the ratio is
            # taken on rewards shifted by the collision reward's magnitude (C2 = -100 per episode)
            ratios[algo] = ((val + 200.0) / np.maximum(ref + 200.0, 1e-6)).tolist()
    fig, ax = plt.subplots(figsize=(7, 3.2))
    if ratios:
        grid = np.array(list(ratios.values()))
        im = ax.imshow(grid, cmap="RdYlGn", vmin=0.5, vmax=1.5, aspect="auto")
        for (i, j), v in np.ndenumerate(grid):
            ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=8)
        ax.set_yticks(range(len(ratios)), list(ratios))
        ax.set_xticks(range(5), [f"{int(s):,}" for s in stages])
        ax.set_xlabel("training stage (env steps)")
        fig.colorbar(im, ax=ax)
    else:
        ax.text(0.5, 0.5, "needs eirm and --ablations", ha="center", transform=ax.transAxes)
    ax.set_title("Fig. 9 analogue: reward of each ablation / eirm's (reward + 200)",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return ratios


# ----------------------------------------------------------------------------- driver
class MethodFailed(RuntimeError):
    """A --jobs worker exited with an error (its log names the cause)."""


def worker_command(plan: Plan, algo: str) -> list[str]:
    """The command line of the --jobs worker that trains (or tests) `algo` alone."""
    cmd = [sys.executable, "-m", "experiments.reproduce", "--method-only", "--scene", plan.scene,
           "--seeds", ",".join(map(str, plan.seeds)), "--algos", algo, "--out", str(plan.out),
           "--episodes", str(plan.episodes), "--maze-episodes", str(plan.maze_episodes),
           "--controller-camera", plan.controller_camera, "--maze-scene", plan.maze_scene]
    for flag, value in (("--total-steps", plan.total_steps), ("--time-limit-s", plan.time_limit_s),
                        ("--buffer-size", plan.buffer_size)):
        if value is not None:
            cmd += [flag, str(value)]
    cmd += (["--smoke"] if plan.smoke else []) + ([] if plan.checkpoint_buffers
                                                  else ["--no-checkpoint-buffers"])
    return cmd + ([] if algo in plan.algos else ["--no-maze"])


def run_workers(plan: Plan, log) -> None:
    """Every method of the plan trained and tested by up to plan.jobs worker processes at
    once; returns when all have exited, raises MethodFailed naming those that failed (the
    others' results stay on disk, reused by the next call)."""
    methods = [m for m in dict.fromkeys(plan.algos + plan.ablations) if not _done(plan, m)]
    if not methods:
        return
    env = dict(os.environ)
    env.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{0.9 / min(plan.jobs, len(methods)):.2f}")
    root = pathlib.Path(__file__).resolve().parent.parent
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(root), env.get("PYTHONPATH")]))
    jobs = {m: (worker_command(plan, m), plan.out / "runs" / f"{plan.scene}_{m}" / "reproduce.log")
            for m in methods}

    def stop(signum, frame):  # a timeout's SIGTERM stops the workers too
        raise SystemExit(128 + signum)

    def said(msg):
        name, _, rest = msg.partition(": ")
        log(f"{name}: worker {rest}")

    previous = signal.signal(signal.SIGTERM, stop)
    try:  # (the launcher terminates the workers still running when it is interrupted)
        codes = run_logged(jobs, env=env, cwd=root, max_parallel=plan.jobs, append=True,
                           log=said)
    finally:
        signal.signal(signal.SIGTERM, previous)
    failed = [m for m in methods if codes.get(m) != 0]
    if failed:
        logs = ", ".join(str(jobs[a][1]) for a in failed)
        raise MethodFailed(f"{', '.join(failed)} failed; see {logs}")


def _done(plan: Plan, algo: str) -> bool:
    """Whether a method's worker has nothing left to do (trained or tested, maze tested)."""
    d = plan.out / "runs" / f"{plan.scene}_{algo}"
    first = d / ("eval.jsonl" if algo in CONTROLLERS else "reproduced.json")
    return first.is_file() and (algo not in plan.algos or (d / plan.maze_file).is_file())


def method_stage(plan: Plan, log) -> None:
    """A --jobs worker: its one method trained (learner) or tested (controller), and its maze
    zero-shot test unless it is only an ablation."""
    (algo,) = plan.algos
    if algo in CONTROLLERS:
        controller_test(plan, algo, log)
    else:
        train(plan, algo, log)
    if plan.maze:
        maze_test(plan, algo, log)


CALLS = "calls.jsonl"
"""DIR's ledger: one row per reproduce call (its start, wall time, whether it wrote the report),
also for a call that a timeout's SIGTERM or Ctrl-C ended, so that summary.json's wall_s_all_calls
is the reproduction's time over every call that made it."""


def _calls(plan: Plan) -> list[dict]:
    f = plan.out / CALLS
    return [json.loads(x) for x in f.read_text().splitlines() if x] if f.is_file() else []


def reproduce(plan: Plan, log=print) -> dict:
    plan.out.mkdir(parents=True, exist_ok=True)
    if plan.method_only:
        method_stage(plan, log)
        return {}
    t0 = time.perf_counter()
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())

    def stop(signum, frame):  # a timeout's SIGTERM: leave through the ledger below
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, stop)
    summary: dict = {}
    try:
        summary = _reproduce(plan, log, t0, _calls(plan))
        return summary
    finally:
        signal.signal(signal.SIGTERM, previous)
        with open(plan.out / CALLS, "a") as f:
            f.write(json.dumps({"started": started, "wall_s": time.perf_counter() - t0,
                                "report": bool(summary)}) + "\n")


def _reproduce(plan: Plan, log, t0: float, earlier: list[dict]) -> dict:
    """The reproduction itself; `earlier`: the ledger's rows of the calls before this one."""
    import matplotlib

    matplotlib.use("Agg")
    from eirm_jax.checkpoint import write_text_atomic

    if plan.jobs > 1:
        run_workers(plan, log)
    records, tests, maze, ct = {}, {}, {}, {}
    for algo in plan.learners:
        records[algo] = train(plan, algo, log)
    for algo in plan.algos:
        d = plan.out / "runs" / f"{plan.scene}_{algo}"
        tests[algo] = (controller_test(plan, algo, log) if algo in CONTROLLERS
                       else read_rows(d / "eval.jsonl"))
        maze[algo] = maze_test(plan, algo, log)
        ct[algo] = computing_time(plan, algo)
    for algo in plan.ablations:
        if algo not in tests:
            tests[algo] = read_rows(plan.out / "runs" / f"{plan.scene}_{algo}" / "eval.jsonl")
    tables = {}
    for algo, rows in tests.items():
        for r in rows:
            r["ct_s"] = ct.get(algo)
        tables[algo] = summarize(rows, METRICS)
    paper = PAPER.get(plan.scene, {})
    head = (f"# Table IV analogue: {plan.scene}, seeds {','.join(map(str, plan.seeds))}"
            f"{' (SMOKE SIZE: numbers meaningless)' if plan.smoke else ''}\n\n"
            "Mean (std over seeds); [paper] beside ours where the paper has the method. CT: "
            "seconds per 200-decision episode at batch 1 on this machine (no std: one "
            "measurement).\n\n")
    if any(a in CONTROLLERS for a in plan.algos) and plan.controller_camera != PAPER_CAMERA:
        head += (f"MPC-CBF sighted the goal marker with a {plan.controller_camera} camera "
                 f"(--controller-camera), not the paper's {PAPER_CAMERA}.\n\n")
    if records:  # the budget each learner reached (a --time-limit-s may stop one early)
        head += "Training, env steps per seed (the training chunks' time, every call): "
        head += ", ".join(
            f"{a} {r['final_step']:,} ({r.get('train_chunks_s', r['train_loop_s']):.0f} s)"
            for a, r in records.items() if r.get("final_step") is not None) + ".\n\n"
    maze_tables = {a: summarize(rows, METRICS[:4]) for a, rows in maze.items()}
    text = (head + markdown(tables, METRICS, paper)
            + f"\n## Maze zero-shot: {plan.maze_scene} ({plan.maze_episodes} episodes per level "
            "and seed)\n\n"
            + markdown(maze_tables, METRICS[:4]))
    write_text_atomic(plan.out / "table4.md", text)
    fig5(plan, plan.out / "fig5_training.png")
    fig6(plan, plan.out / "fig6_pl_al.png")
    fig7(plan, maze, plan.out / "fig7_maze.png")
    fig8(plan, plan.out / "fig8_trajectories.png")
    ratios = fig9(plan, plan.out / "fig9_ablation.png") if plan.ablations else None
    summary = {"scene": plan.scene, "seeds": list(plan.seeds), "algos": list(plan.algos),
               "ablations": list(plan.ablations), "smoke": plan.smoke, "jobs": plan.jobs,
               "maze_scene": plan.maze_scene,
               # the machine that assembled this report; each run's record says where it
               # trained, ct_devices where each CT was measured
               "device": _device(), "wall_s": time.perf_counter() - t0,
               # this call's and every earlier call's (DIR/calls.jsonl)
               "wall_s_all_calls": sum(c["wall_s"] for c in earlier) + time.perf_counter() - t0,
               "calls": len(earlier) + 1,
               "ct_devices": _ct_devices(plan, ct),
               "runs": records, "table4": tables, "maze": maze_tables, "ct_s": ct,
               "ablation_reward_ratios": ratios}
    write_text_atomic(plan.out / "summary.json", json.dumps(summary, indent=1))
    log(f"reproduction in {plan.out} ({summary['wall_s']:.0f} s)")
    return summary


def main(argv=None) -> int:
    from eirm_jax.checkpoint import CheckpointError

    try:
        plan = parse(argv)
        reproduce(plan)
    except (CheckpointError, ValueError, MethodFailed) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
