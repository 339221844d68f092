"""Train EIRM-RL or a baseline: `python -m eirm_jax.train --scene office [--algo eirm] ...`.

The host loop only logs, evaluates and checkpoints; everything else is one jitted chunk of
scanned iterations (eirm_jax.trainer). Outputs in --out:

  config.json            the resolved config
  metrics.jsonl          one JSON object per chunk (and seed): step, episode_reward,
                         success_rate, collision_rate, pl_mean, alert_limit, beta, eirm_mean,
                         the losses, env_steps_per_s, ...
  eval.jsonl             deterministic evaluations (every --eval-every steps and at the end)
  checkpoints/<chunk>/   orbax checkpoints of the whole state, written atomically
  training_curves.png    reward, SR, CR, and PL against AL, when the run ends
  tensorboard/seed_<s>/  TensorBoard events of every metrics.jsonl and eval.jsonl scalar
                         (--no-tensorboard: none; eirm_jax.tblog)

`--resume` continues from the newest intact checkpoint (a damaged one is moved aside, with a
message): parameters, optimiser states, beta, buffers, environment states, RNG and counters, so
that a resumed run repeats an uninterrupted one. A NaN in any loss stops the run naming the step
and the loss; the last good checkpoint stays.

With --coordinator HOST:PORT --num-processes P --process-id I this is one of P processes of one
run (eirm_jax.distributed): the mesh spans every process's devices, process 0 alone logs and
writes the files above, and every process writes its shards of the checkpoints.
"""

from __future__ import annotations

import json
import math
import pathlib
import sys
import time
from typing import Optional

import numpy as np

from eirm_jax.distributed import EXIT_PEER_LOST  # noqa: F401 - another process failed or died

EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 3
# Fields that may differ between a run and its resumption.
RESUMABLE = {"total_steps", "eval_every", "checkpoint_every", "resume", "eval_episodes", "out",
             "tensorboard", "keep_checkpoints",
             "eval_noise", "checkpoint_buffers", "time_limit_s"}
# State leaves a checkpoint leaves out with --checkpoint-buffers False.
BUFFERS = (".real", ".virtual")
TIMING_KEYS = ("env_steps_per_s", "wall_s")
# A multi-process run's launch flags may differ too (orbax reshards onto another process count).
RESUMABLE |= {"coordinator", "num_processes", "process_id", "peer_timeout_s", "startup_timeout_s"}


class TrainingDiverged(RuntimeError):
    pass


def _progress(done: int, total: int, rate: float, row: dict, tty: bool) -> None:
    width = 24
    frac = min(done / max(total, 1), 1.0)
    bar = "#" * int(frac * width) + "." * (width - int(frac * width))
    sr, cr = row.get("success_rate"), row.get("collision_rate")
    stats = (f"SR {sr:.2f} CR {cr:.2f}" if sr is not None else "no episode finished yet")
    line = f"[{bar}] {done:,}/{total:,} steps  {rate:,.0f} steps/s  {stats}"
    if tty:
        sys.stderr.write("\r" + line)
        if done >= total:
            sys.stderr.write("\n")
    else:
        sys.stderr.write(line + "\n")
    sys.stderr.flush()


def _mean(x, where=None) -> Optional[float]:
    x = np.asarray(x, np.float64)
    if where is not None:
        x = x[np.asarray(where) > 0]
    return float(x.mean()) if x.size else None


def chunk_rows(metrics: dict, step: int, seeds, config, wall: float) -> list[dict]:
    """Per-seed log rows from one chunk's stacked per-iteration metrics."""
    rows = []
    n_seeds = len(seeds)
    for i, seed in enumerate(seeds):
        m = {k: (np.asarray(v)[i] if n_seeds > 1 else np.asarray(v)) for k, v in metrics.items()}
        eps = float(m["episodes"].sum())
        learning = m["learning"]
        row = {
            "step": step, "seed": seed, "episodes": int(eps),
            "episode_reward": float(m["episode_return_sum"].sum() / eps) if eps else None,
            "success_rate": float(m["successes"].sum() / eps) if eps else None,
            "collision_rate": float(m["collisions"].sum() / eps) if eps else None,
            "pl_mean": _mean(m["pl_mean"]) if "pl_mean" in m else None,
            "alert_limit": config.alert_limit,
            "alert_rate": _mean(m["alert_rate"]) if "alert_rate" in m else None,
            "beta": float(m["beta"][-1]),
            "eirm_mean": _mean(m["eirm_mean"]) if "eirm_mean" in m else None,
            "env_cost_rate": _mean(m["env_cost"]),
            "injected_share": _mean(m["injected"]),
        }
        for key in sorted(m):
            if key.startswith("loss/") or key in ("alpha", "entropy", "q_mean", "risk_batch_mean"):
                row[key.replace("/", "_")] = _mean(m[key], learning)
            elif key.startswith("model/") or key.startswith("shield_"):
                row[key.replace("/", "_")] = _mean(m[key])
        row["env_steps_per_s"] = (config.iterations_per_chunk * config.num_envs * n_seeds / wall)
        rows.append(row)
    return rows


def check_finite(metrics: dict, first_step: int, num_envs: int) -> None:
    for key, value in metrics.items():
        if not (key.startswith("loss/") or key.startswith("model/")):
            continue
        v = np.asarray(value)
        bad = ~np.isfinite(v)
        if bad.any():
            it = int(np.argwhere(bad)[0][-1])
            raise TrainingDiverged(
                f"{key} became {v[np.nonzero(bad)][0]} at env step "
                f"{first_step + (it + 1) * num_envs}"
                "; stopping (the last good checkpoint is kept)")


def seed_curves(rows: list[dict], key: str, points: int):
    """`key` over env steps per seed, each smoothed by a moving average over 1/`points` of its
    rows and cut to the seeds' common length: (steps (n,), values (seeds, n)), or None when no
    row has the key."""
    curves = []
    for seed in sorted({r["seed"] for r in rows}):
        pts = [(r["step"], r[key]) for r in rows if r["seed"] == seed and r.get(key) is not None]
        if not pts:
            continue
        x, y = np.array(pts, float).T
        w = max(1, len(y) // points)
        curves.append((x[w - 1:], np.convolve(y, np.ones(w) / w, mode="valid")))
    if not curves:
        return None
    n = min(len(c[1]) for c in curves)
    return curves[0][0][-n:], np.stack([c[1][-n:] for c in curves])


def plot_curves(rows: list[dict], path: pathlib.Path, title: str,
                window: Optional[tuple[float, float]] = None) -> None:
    """Reward, SR, CR and PL against AL over env steps: the mean over seeds with a band from the
    lowest to the highest seed; `window` (env steps) shades the noise injection interval, as in
    the paper's Fig. 6."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(17, 3.6))
    panels = [("episode_reward", "mean episode reward"), ("success_rate", "success rate"),
              ("collision_rate", "collision rate"), ("pl_mean", "PL (m) against AL")]
    for ax, (key, label) in zip(axes, panels):
        curves = seed_curves(rows, key, 20)
        if curves is not None:
            x, ys = curves
            ax.plot(x, ys.mean(0), label=f"mean of {len(ys)} seed(s)")
            if len(ys) > 1:
                ax.fill_between(x, ys.min(0), ys.max(0), alpha=0.25, label="seed range")
        if key == "pl_mean" and rows:
            ax.axhline(rows[0]["alert_limit"], color="red", ls="--", label="AL")
            if curves:
                ax.set_yscale("log")
        if window is not None and window[1] > window[0]:
            ax.axvspan(*window, color="orange", alpha=0.15, label="noise injection")
        ax.set_xlabel("env steps")
        ax.set_title(label, fontsize=10)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run(config, log=print) -> dict:
    """Trains with a (possibly unresolved) `TrainConfig`; returns a summary dict. With
    --coordinator, this process's part of a multi-process run: every process calls `run`, and
    only process 0 logs (`log`) and writes files."""
    from eirm_jax import distributed

    processes = distributed.connect(config)  # before anything asks JAX for a device
    import jax

    from eirm_jax.checkpoint import CheckpointError, Checkpointer, write_text_atomic
    from eirm_jax.config import resolve
    from eirm_jax.evaluate import evaluate_seeds, load_run_config, make_evaluator
    from eirm_jax.trainer import programs

    primary = processes.primary
    if not primary:
        log = lambda message: None  # noqa: E731 - process 0 speaks for the run
    backend = jax.default_backend()
    config, notes = resolve(config, backend)
    for n in notes:
        log(n)
    out = pathlib.Path(config.out)
    ckpt_dir = out / "checkpoints"
    cfg_path = out / "config.json"
    metrics_path = out / "metrics.jsonl"
    if config.resume:
        if not cfg_path.is_file():
            raise CheckpointError(f"--resume: {cfg_path} does not exist; nothing to resume")
        # read as a test reads a stored run: a field the file predates takes the value that run
        # had (e.g. model_learn_log_var_bounds: True before session 31)
        stored = json.loads(load_run_config(out).to_json())
        mine = json.loads(config.to_json())
        diff = sorted(k for k in set(stored) | set(mine)
                      if k not in RESUMABLE and stored.get(k) != mine.get(k))
        if diff:
            raise CheckpointError(
                f"--resume: this run's config differs from {cfg_path} in "
                + ", ".join(f"{k} (stored {stored.get(k)!r}, given {mine.get(k)!r})"
                            for k in diff)
                + "; pass the same flags as the original run")
    elif ckpt_dir.exists() and any(ckpt_dir.iterdir()):
        raise CheckpointError(f"{out} already holds checkpoints; pass --resume to continue it or "
                              "choose another --out")
    seeds = config.seed_list
    trainer, (init, chunk, keys, mesh) = programs(config, config.devices)
    out.mkdir(parents=True, exist_ok=True)
    if primary:
        write_text_atomic(cfg_path, config.to_json())
    log(f"{config.algo} on {config.scene}: {config.num_envs} envs x {len(seeds)} seed(s), "
        f"{config.image_height}x{config.image_width} images, {config.total_steps:,} env steps, "
        f"backend {backend} ({mesh.devices.size} x {jax.devices()[0].device_kind}"
        + (f" over {processes.count} processes" if processes.several else "") + ")")
    t0 = time.perf_counter()
    if processes.several:
        # Every process compiles at its own pace (a process that finds the program in the
        # persistent cache is much faster), init already holds collectives, and gloo gives a
        # process 30 s to join another's first collective: compile both programs ahead, at once
        # (XLA compiles without the GIL), and meet at a barrier before running anything.
        from concurrent.futures import ThreadPoolExecutor

        lowered = (init.lower(keys), chunk.lower(jax.eval_shape(init, keys)))
        with ThreadPoolExecutor(2) as pool:
            init, chunk = pool.map(lambda program: program.compile(), lowered)
        processes.wait_for_all("compiled")
    state = init(keys)
    checkpointer = Checkpointer(ckpt_dir, max_to_keep=config.keep_checkpoints or None)
    processes.resume_hint = (f"the last complete checkpoint stays in {ckpt_dir}: start every "
                             "process again with --resume")
    steps_per_chunk = config.iterations_per_chunk * config.num_envs
    total_chunks = math.ceil(config.total_steps / steps_per_chunk)
    chunk_index = 0
    rows: list[dict] = []
    if config.resume:
        state, meta, latest = checkpointer.restore_latest(state, need_all=True, log=log)
        chunk_index = int(meta["chunk"])
        if metrics_path.exists():  # drop rows logged after the checkpoint
            kept = [json.loads(line) for line in metrics_path.read_text().splitlines() if line]
            rows = [r for r in kept if r["step"] <= chunk_index * steps_per_chunk]
            if primary:
                write_text_atomic(metrics_path, "".join(json.dumps(r) + "\n" for r in rows))
        log(f"resumed from {ckpt_dir / str(latest)} at env step {chunk_index * steps_per_chunk:,}")
    elif metrics_path.exists() and primary:
        metrics_path.unlink()
    tb = None
    if config.tensorboard and primary:
        from eirm_jax.tblog import TensorBoardLog

        # a resumed run drops the events after its checkpoint, as metrics.jsonl drops rows
        tb = TensorBoardLog(out, seeds, purge_step=chunk_index * steps_per_chunk + 1
                            if config.resume else None)

    evaluators = {}  # one compiled test loop per training scene
    eval_path = out / "eval.jsonl"

    def evaluate(step):
        if config.eval_episodes == 0:
            return None
        for scene in config.scene_list:
            if scene not in evaluators:
                evaluators[scene] = make_evaluator(trainer, config.eval_episodes, scene)[0]
        results = [r for scene in config.scene_list  # every process plays its part
                   for noise in config.eval_levels
                   for r in evaluate_seeds(evaluators[scene], state, seeds, step, noise,
                                           scene=scene)]
        if primary:
            with open(eval_path, "a") as f:
                f.write("".join(json.dumps(r) + "\n" for r in results))
            if tb is not None:
                tb.evaluation(results)
        return results

    tty = sys.stderr.isatty()
    compile_s = None
    last_eval = chunk_index * steps_per_chunk
    t_loop = time.perf_counter()
    while chunk_index < total_chunks:
        t_chunk = time.perf_counter()
        state, metrics = chunk(state)
        metrics = jax.device_get(metrics)
        wall = time.perf_counter() - t_chunk
        if compile_s is None:
            compile_s = wall
        first_step = chunk_index * steps_per_chunk
        chunk_index += 1
        step = chunk_index * steps_per_chunk
        check_finite(metrics, first_step, config.num_envs)
        new_rows = chunk_rows(metrics, step, seeds, config, wall)
        for r in new_rows:
            r["wall_s"] = wall
        rows += new_rows
        if primary:
            with open(metrics_path, "a") as f:
                f.write("".join(json.dumps(r) + "\n" for r in new_rows))
            if tb is not None:
                tb.rows(new_rows)
            _progress(step, total_chunks * steps_per_chunk, new_rows[0]["env_steps_per_s"],
                      new_rows[0], tty)
        # process 0's clock decides for every process: one that stopped alone would leave the
        # others waiting for it
        if (config.time_limit_s is not None and chunk_index < total_chunks
                and processes.agree(time.perf_counter() - t_loop >= config.time_limit_s)):
            log(f"--time-limit-s={config.time_limit_s:g} reached after {step:,} of "
                f"{config.total_steps:,} env steps: evaluating and checkpointing here")
            total_chunks = chunk_index
        if chunk_index % config.checkpoint_every == 0 or chunk_index == total_chunks:
            checkpointer.save(chunk_index, state, {"chunk": chunk_index, "step": step},
                              skip=() if config.checkpoint_buffers else BUFFERS)
        if (config.eval_every and step - last_eval >= config.eval_every
                and chunk_index < total_chunks):
            evaluate(step)
            last_eval = step
    final_eval = evaluate(total_chunks * steps_per_chunk)
    checkpointer.close()
    if tb is not None:
        tb.close()
    processes.finish()
    if rows and primary:
        window = (tuple(f * config.total_steps for f in config.inject_window)
                  if config.injecting else None)
        plot_curves(rows, out / "training_curves.png",
                    f"{config.algo} on {config.scene}, {config.noise} noise"
                    + (f", {config.inject} injected" if window else ""), window)
    summary = {"out": str(out), "chunks": chunk_index, "rows": len(rows), "metrics": rows,
               "train_loop_s": time.perf_counter() - t_loop,
               "chunk_compilations": trainer.traces["chunk"],
               "first_chunk_s": compile_s, "total_s": time.perf_counter() - t0,
               "final_eval": final_eval}
    return summary


def main(argv=None) -> int:
    import tyro

    from eirm_jax import distributed
    from eirm_jax.checkpoint import CheckpointError
    from eirm_jax.config import TrainConfig, validate

    config = tyro.cli(TrainConfig, args=argv, description=__doc__.split("\n")[0])
    try:
        validate(config)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        summary = run(config)
    except (CheckpointError, ValueError) as e:
        return _failed(e, EXIT_BAD_INPUT)
    except TrainingDiverged as e:
        return _failed(e, EXIT_DIVERGED)
    except BaseException as e:
        if distributed.active() is None:
            raise
        if not isinstance(e, KeyboardInterrupt):
            # a collective fails at once when a peer dies: the watchdog names the peer and
            # ends this process with EXIT_PEER_LOST, if that is what happened
            distributed.active().await_lost_peer()
        import traceback

        traceback.print_exc()
        _failed(e, 1)
    if distributed.active() is not None and not distributed.active().primary:
        return 0  # process 0 reports for the run
    fe = summary["final_eval"]
    if fe:
        for r in fe:
            print(f"final evaluation ({r['scene']}, seed {r['seed']}, {r['episodes']} episodes, "
                  f"{r['noise']} noise): SR {r['success_rate']:.2f}  CR {r['collision_rate']:.2f}  "
                  f"reward {r['episode_reward']:.1f}  AV {r['average_velocity']:.2f} m/s")
    print(f"done in {summary['total_s']:.0f} s; outputs in {summary['out']}")
    return 0


def _failed(error: BaseException, code: int) -> int:
    """Reports `error` in one line; in a multi-process run also ends this process at once,
    telling the others (eirm_jax.distributed)."""
    from eirm_jax import distributed

    message = str(error) or type(error).__name__
    if distributed.active() is not None:
        distributed.active().abandon(message, code)
    print(f"error: {message}", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
