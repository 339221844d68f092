"""Logged subprocesses with a concurrency bound and an optional deadline: the one launcher of
`experiments.reproduce` (its --jobs workers) and `experiments/concurrent_runs.py` (the device's
training, test and GIF stages).

    codes = run_logged({"eirm": (cmd, log_path), ...}, env=env, max_parallel=2,
                       deadline=time.time() + 500, on_tick=repack, log=print)

Each job's output (stdout and stderr) goes to its log file, which starts with the command line.
At most `max_parallel` jobs run at once (None: all), the rest wait in the given order. A job
still running at `deadline` (an absolute `time.time()`) is sent SIGINT, then SIGKILL after
`grace_s`, and its code is whatever it exited with. If the caller is interrupted (an exception,
a SIGTERM turned into SystemExit), every job still running is terminated before the exception
goes on. Returns each job's exit code; a job never started (the deadline passed first) has
none.
"""

from __future__ import annotations

import pathlib
import shlex
import signal
import subprocess
import time
from typing import Callable, Optional


def run_logged(jobs: dict[str, tuple[list[str], pathlib.Path]], *, env: Optional[dict] = None,
               cwd=None, max_parallel: Optional[int] = None, deadline: Optional[float] = None,
               grace_s: float = 10.0, poll_s: float = 0.5,
               on_tick: Optional[Callable[[], None]] = None, log: Callable[[str], None] = print,
               append: bool = False) -> dict[str, int]:
    if max_parallel is not None and max_parallel < 1:
        raise ValueError(f"max_parallel={max_parallel!r} is invalid; allowed: None or >= 1")
    queue = list(jobs)
    running: dict[str, tuple[subprocess.Popen, object, float]] = {}
    codes: dict[str, int] = {}
    try:
        while queue or running:
            if deadline is not None and time.time() > deadline:
                _stop(running, codes, grace_s, log)
                if queue:
                    log(f"deadline: not started: {', '.join(queue)}")
                break
            while queue and (max_parallel is None or len(running) < max_parallel):
                name = queue.pop(0)
                cmd, path = jobs[name]
                path = pathlib.Path(path)
                path.parent.mkdir(parents=True, exist_ok=True)
                f = open(path, "a" if append else "w")
                f.write("$ " + shlex.join(cmd) + "\n")
                f.flush()  # before the job's own output
                running[name] = (subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT,
                                                  env=env, cwd=cwd), f, time.perf_counter())
                log(f"{name}: started ({path})")
            if on_tick is not None:
                on_tick()
            time.sleep(poll_s)
            for name, (proc, f, t) in list(running.items()):
                if proc.poll() is None:
                    continue
                f.close()
                del running[name]
                codes[name] = proc.returncode
                log(f"{name}: exited with {proc.returncode} after "
                    f"{time.perf_counter() - t:.0f} s")
    finally:
        for proc, f, _ in running.values():  # an interrupted caller: nothing left behind
            proc.terminate()
            proc.wait()
            f.close()
    return codes


def _stop(running, codes, grace_s, log) -> None:
    for name, (proc, _, _) in running.items():
        log(f"deadline: stopping {name}")
        proc.send_signal(signal.SIGINT)
    end = time.time() + grace_s
    while time.time() < end and any(p.poll() is None for p, _, _ in running.values()):
        time.sleep(0.2)
    for name, (proc, f, _) in list(running.items()):
        if proc.poll() is None:
            proc.kill()
        codes[name] = proc.wait()
        f.close()
        del running[name]
