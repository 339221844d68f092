"""Several training runs at once on one accelerator, then their tests, packed for the trip home.

    python experiments/concurrent_runs.py --out $OUT/runs --deadline-s 560 \
        --job "eirm::--algo eirm --seeds 0,1,2 --total-steps 96000" \
        --job "sac::--algo sac --seeds 0,1,2 --total-steps 96000" \
        [--maze-episodes 20] [--common "--scene office --eval-episodes 100"] \
        [--pack $OUT/runs.tar.gz --video $OUT]

Each job is `NAME::FLAGS` for `python -m eirm_jax.train` (its --out is OUT/NAME); the jobs share
the GPU (XLA_PYTHON_CLIENT_MEM_FRACTION = 0.9 / jobs each, no preallocation beyond it). After
training, each run's checkpoint is tested zero-shot in the maze (`python -m eirm_jax.evaluate
--scenes maze`). Every run directory, less its checkpoints, goes into OUT.tar.gz, which is
rewritten after each stage, so a call cut short still brings back what finished. A job still
running at --deadline-s is stopped (SIGINT, then SIGKILL). The pack is also rewritten every minute
while jobs run, so a call cut off mid-training still brings back the logs.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shlex
import sys
import tarfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from experiments.launcher import run_logged  # noqa: E402

T0 = time.time()


def pack(out: pathlib.Path, target: pathlib.Path) -> None:
    """Every file under `out` but checkpoints into the tarball `target`, atomically."""
    tmp = target.with_name(target.name + ".tmp")
    with tarfile.open(tmp, "w:gz") as tar:
        for path in sorted(out.rglob("*")):
            if path.is_file() and "checkpoints" not in path.parts:
                tar.add(path, arcname=str(path.relative_to(out.parent)))
    os.replace(tmp, target)


def launch(cmds: dict[str, list[str]], out: pathlib.Path, target: pathlib.Path, env: dict,
           deadline: float, suffix: str, pack_every_s: float = 60.0) -> dict[str, int]:
    """Every command at once (experiments.launcher), each logged to OUT/NAME{suffix}.log, the
    pack rewritten every `pack_every_s` while they run; stopped at `deadline` (seconds after
    this process started). A job the deadline leaves unstarted has no code."""
    last_pack = [time.time()]

    def repack():  # a call cut short still brings back the logs
        if time.time() - last_pack[0] > pack_every_s:
            pack(out, target)
            last_pack[0] = time.time()

    def log(msg):
        print(f"[{time.time() - T0:6.0f} s] {msg}", flush=True)

    jobs = {f"{name}{suffix}": (cmd, out / f"{name}{suffix}.log") for name, cmd in cmds.items()}
    codes = run_logged(jobs, env=env, deadline=T0 + deadline, on_tick=repack, poll_s=2.0, log=log)
    return {name: codes[f"{name}{suffix}"] for name in cmds if f"{name}{suffix}" in codes}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--job", action="append", required=True, help="NAME::train flags")
    ap.add_argument("--common", default="", help="flags added to every job")
    ap.add_argument("--deadline-s", type=float, default=560.0)
    ap.add_argument("--maze-deadline-s", type=float, default=None,
                    help="when the maze tests are stopped (default: --deadline-s + 30)")
    ap.add_argument("--maze-episodes", type=int, default=20)
    ap.add_argument("--maze-scenes", default="maze",
                    help="the held-out scenes of the zero-shot test, comma-separated")
    ap.add_argument("--maze-flags", default="",
                    help="more flags of the maze tests' `eirm_jax.evaluate`, e.g. "
                         "\"--every-checkpoint --noise level0\" (every kept checkpoint tested)")
    ap.add_argument("--pack", default=None,
                    help="where the tarball goes (default OUT.tar.gz); with --out outside the "
                         "folder that comes home, only the pack and --video files travel")
    ap.add_argument("--video", default=None,
                    help="folder for a GIF of level-0 test episodes of each finished run "
                         "(eirm_jax.evaluate --video), made after the maze tests")
    ap.add_argument("--video-episodes", type=int, default=1,
                    help="episodes in each GIF (session 7: one at stride 4 took about a minute "
                         "on an H100)")
    ap.add_argument("--video-stride", type=int, default=4, help="every k-th step is a frame")
    ap.add_argument("--video-scene", default=None,
                    help="the scene the GIF's episodes are played in (default: the run's first "
                         "training scene; a held-out maze films the zero-shot test)")
    ap.add_argument("--video-deadline-s", type=float, default=None,
                    help="when the video jobs are stopped (default: maze deadline + 60)")
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    target = pathlib.Path(args.pack) if args.pack else out.with_name(out.name + ".tar.gz")
    out.mkdir(parents=True, exist_ok=True)
    jobs = dict(j.split("::", 1) for j in args.job)
    env = dict(os.environ, PYTHONUNBUFFERED="1",
               XLA_PYTHON_CLIENT_MEM_FRACTION=f"{0.9 / len(jobs):.2f}")
    train = {name: [sys.executable, "-m", "eirm_jax.train", *shlex.split(args.common),
                    *shlex.split(flags), "--out", str(out / name)]
             for name, flags in jobs.items()}
    codes = launch(train, out, target, env, args.deadline_s, "")
    pack(out, target)
    if args.maze_episodes:
        tests = {name: [sys.executable, "-m", "eirm_jax.evaluate", "--run", str(out / name),
                        "--scenes", args.maze_scenes, "--episodes", str(args.maze_episodes),
                        "--out", str(out / name / "maze.jsonl"), *shlex.split(args.maze_flags)]
                 for name, code in codes.items() if code == 0}
        launch(tests, out, target, env, args.maze_deadline_s or args.deadline_s + 30, "_maze")
        pack(out, target)
    if args.video:
        video_dir = pathlib.Path(args.video)
        video_dir.mkdir(parents=True, exist_ok=True)
        videos = {name: [sys.executable, "-m", "eirm_jax.evaluate", "--run", str(out / name),
                         "--noise", "level0", "--episodes", str(max(2, args.video_episodes)),
                         "--video-episodes", str(args.video_episodes),
                         "--video-stride", str(args.video_stride),
                         "--video", str(video_dir / f"{name}.gif"),
                         "--out", str(out / name / "video_test.jsonl"),
                         *(["--scenes", args.video_scene] if args.video_scene else [])]
                  for name, code in codes.items() if code == 0}
        launch(videos, out, target, env, args.video_deadline_s
               or (args.maze_deadline_s or args.deadline_s + 30) + 60, "_video")
        pack(out, target)
    print(f"\n{'run':>10} {'scene':>8} {'noise':>7} {'seed':>4} {'step':>8}  SR    CR    AV    MV")
    for name in jobs:
        for fname in ("eval.jsonl", "maze.jsonl"):
            f = out / name / fname
            if not f.exists():
                continue
            rows = [json.loads(x) for x in f.read_text().splitlines() if x]
            if fname == "eval.jsonl" and rows:
                rows = [r for r in rows if r["step"] == rows[-1]["step"]]
            for r in rows:
                print(f"{name:>10} {r.get('scene', '-'):>8} {r['noise']:>7} {r['seed']:>4} "
                      f"{r.get('step', '-'):>8}  "
                      f"{r['success_rate']:.2f}  {r['collision_rate']:.2f}  "
                      f"{r['average_velocity']:.2f}  {r['max_velocity']:.2f}")
    print(f"exit codes: {codes}; {time.time() - T0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
