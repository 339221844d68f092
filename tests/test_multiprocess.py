"""Several processes, one run (issue 13), on CPU processes of this machine.

2 processes with 4 simulated devices each train eirm like one process with one device (same
flags, seed and steps: sharded over processes and devices, the env groups, both replays, the
model's rollouts and the updates compute what an unsharded run computes); a killed process ends
the run within --peer-timeout-s with a message from the survivor; the run then resumes from its
last checkpoint (the newest one damaged first, so that --resume falls back to the one before)
and repeats the killed run's chunk exactly; then one process with one device resumes the
2 x 4-device run's checkpoint (orbax restores it into the one-device layout) and trains on as
the reference does. A process started with other flags, and a run whose processes do not all
come, end every process with a message.

CPU collectives between processes use gloo, jax 0.10's default: nothing to set. Every wait has a
timeout, and every process started here is killed (by its pid) when a test ends. Compilation is
most of the cost: every process here compiles with XLA's backend optimisation off (a quarter
less compile time; all runs compared are compiled alike), and a resumption's process 0 finds its
programs in the persistent cache (JAX writes it from process 0 only).
"""

import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import time

import pytest

REPO = pathlib.Path(__file__).resolve().parent.parent
FLAGS = ["--scene", "office", "--algo", "eirm", "--noise", "high", "--inject", "off",
         "--image-height", "8", "--image-width", "10", "--num-envs", "8",
         "--iterations-per-chunk", "4", "--updates-per-iteration", "2", "--warmup-steps", "8",
         "--buffer-size", "400", "--virtual-buffer-size", "160", "--batch-size", "32",
         "--model-batch-size", "16", "--rollout-batch", "16", "--real-ratio", "0.5",
         "--latent-size", "16", "--hidden-sizes", "32", "32", "--model-hidden", "32", "32",
         "--channels", "4", "4", "4", "--checkpoint-every", "1", "--eval-episodes", "0"]
CHUNK_STEPS = 4 * 8
REFERENCE_CHUNKS = 6
TIMING = ("env_steps_per_s", "wall_s")


def _env(devices):
    cache = os.environ.get("EIRM_JAX_CACHE", "/tmp/eirm-jax-cache")
    return {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO),
            "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices} "
                         "--xla_backend_optimization_level=0 "
                         "--xla_llvm_disable_expensive_passes=true "
                         "--xla_cpu_use_fusion_emitters=false",  # (conftest.py says why)
            # the resumption compiles what the first run compiled: from the persistent cache
            "JAX_COMPILATION_CACHE_DIR": cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "1"}


def _free_port():
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


class Launched:
    """Processes of `python -m eirm_jax.train`, their output in files; all killed at close."""

    def __init__(self, tmp, name):
        self.tmp, self.name, self.procs = tmp, name, []

    def start(self, args, devices):
        i = len(self.procs)
        out = open(self.tmp / f"{self.name}.{i}.out", "w")
        err = open(self.tmp / f"{self.name}.{i}.err", "w")
        self.procs.append(subprocess.Popen([sys.executable, "-m", "eirm_jax.train", *args],
                                           stdout=out, stderr=err, env=_env(devices),
                                           cwd=str(REPO)))

    def processes(self, args, count, devices, own=None):
        """`count` processes of one run; `own` maps a process index to extra flags of its own."""
        port = _free_port()
        for i in range(count):
            extra = (own or {}).get(i, [])
            self.start(args + ["--coordinator", f"localhost:{port}", "--num-processes",
                               str(count), "--process-id", str(i)] + extra, devices)

    def wait(self, i, timeout):
        try:
            return self.procs[i].wait(timeout)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{self.name} process {i} still runs after {timeout} s:\n{self.logs()}")

    def out(self, i):
        """Process i's stdout, less gloo's lines (one per connection). Gloo prints them from
        several C++ threads, unsynchronised, so two can interleave mid-line ("[Gloo] Rank [Gloo]
        Rank 1 is connected ...", then "1 is connected to 1 peer ranks. ..."): every line with a
        piece of one is dropped, and so is a line that is only a number, the tail of a split
        "... Expected number of connected peer ranks is : 7" (seen once under load, session
        11: process 1's stdout was "7\n"; the train CLI never prints a bare number), and so is
        a blank line: two threads' lines written "a", "b", "\n", "\n" leave one (session 20:
        process 1's stdout was "\n"; the train CLI prints no blank line)."""
        text = (self.tmp / f"{self.name}.{i}.out").read_text()
        return "".join(line for line in text.splitlines(True)
                       if "[Gloo]" not in line and "connected peer ranks" not in line
                       and not line.strip().isdigit() and line.strip())

    def err(self, i):
        return (self.tmp / f"{self.name}.{i}.err").read_text()

    def logs(self):
        return "\n".join(f"--- {self.name} {i}: rc {p.poll()}\n{self.out(i)[-1500:]}\n"
                         f"{self.err(i)[-3000:]}" for i, p in enumerate(self.procs))

    def close(self):
        for p in self.procs:
            if p.poll() is None:
                os.kill(p.pid, signal.SIGKILL)
                p.wait()


@pytest.fixture
def launched(tmp_path):
    made = []

    def make(name):
        made.append(Launched(tmp_path, name))
        return made[-1]

    yield make
    for launch in made:
        launch.close()


def _rows(out):
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def _same(a, b, rel):
    """Keys whose values differ between rows `a` and `b` (relative `rel`; 0: exactly)."""
    bad = []
    for key, x in b.items():
        if key in TIMING:
            continue
        y = a.get(key)
        if isinstance(x, float) and isinstance(y, float):
            if abs(x - y) > rel * abs(x) + (1e-7 if rel else 0.0):
                bad.append((key, y, x))
        elif x != y:
            bad.append((key, y, x))
    return bad


def test_two_processes_train_like_one_survive_a_killed_process_and_resume(tmp_path, launched):
    run, reference = tmp_path / "run", tmp_path / "reference"
    one = launched("reference")  # one process, one device
    one.start(FLAGS + ["--total-steps", str(REFERENCE_CHUNKS * CHUNK_STEPS),
                       "--out", str(reference)], devices=1)
    first = launched("first")  # 2 processes, 4 devices each, until process 1 is killed
    first.processes(FLAGS + ["--total-steps", str(100 * CHUNK_STEPS), "--out", str(run),
                             "--peer-timeout-s", "5"], count=2, devices=4)
    deadline = time.monotonic() + 400
    while not (run / "checkpoints" / "2" / "files.json").exists():  # checkpoint 2 complete
        if time.monotonic() > deadline or any(p.poll() is not None for p in first.procs):
            pytest.fail("the 2-process run wrote no second checkpoint:\n" + first.logs())
        time.sleep(0.05)
    os.kill(first.procs[1].pid, signal.SIGKILL)
    killed = time.monotonic()
    assert first.wait(0, timeout=60) == 4, first.logs()  # EXIT_PEER_LOST
    assert time.monotonic() - killed < 25  # --peer-timeout-s 5, no hang
    said = first.err(0).strip().splitlines()[-1]
    assert said.startswith("error: process 0 of 2: process 1 has sent no heartbeat for"), said
    assert f"the last complete checkpoint stays in {run / 'checkpoints'}" in said
    assert "--resume" in said
    before = _rows(run)
    latest = max(int(d.name) for d in (run / "checkpoints").iterdir() if d.name.isdigit())
    assert len(before) >= latest >= 2 and latest + 2 <= REFERENCE_CHUNKS
    # damage the newest checkpoint: one of process 1's array files, cut in half
    victim = max((run / "checkpoints" / str(latest) / "state").glob("ocdbt.process_1/d/*"),
                 key=lambda f: f.stat().st_size)
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])

    second = launched("resumed")
    second.processes(FLAGS + ["--total-steps", str((latest + 1) * CHUNK_STEPS), "--out",
                              str(run), "--peer-timeout-s", "5", "--resume"],
                     count=2, devices=4)
    assert second.wait(0, timeout=300) == 0 and second.wait(1, timeout=60) == 0, second.logs()
    said = second.out(0)
    assert f"checkpoint step {latest} in {run / 'checkpoints'} is damaged" in said
    assert f"resuming from checkpoint step {latest - 1}, the newest intact one" in said
    assert second.out(1) == "" and "steps/s" not in second.err(1)  # process 0 speaks for all
    rows = _rows(run)  # written by process 0 alone: one row per chunk
    assert [r["step"] for r in rows] == [CHUNK_STEPS * (i + 1) for i in range(latest + 1)]
    # the resumed run repeats the killed run's chunk `latest` exactly
    assert _same(rows[latest - 1], before[latest - 1], rel=0) == []
    assert rows[: latest - 1] == before[: latest - 1]

    assert one.wait(0, timeout=300) == 0, one.logs()
    ref = _rows(reference)
    assert len(ref) == REFERENCE_CHUNKS
    for i, row in enumerate(rows):  # 2 x 4 devices = 1 x 1 (up to the order of reductions)
        bad = _same(row, ref[i], rel=1e-4)
        assert bad == [], (i, bad)
    assert any(r["loss_critic"] is not None for r in rows)  # learning happened in the rows
    assert any(r["pl_mean"] is not None for r in rows)  # and the world model's monitor ran

    # the checkpoint moves between layouts: the 2 x 4-device run goes on in one process with
    # one device (orbax reshards it; the programs are the reference's, from the persistent
    # cache), and its next chunk is the reference's
    moved = launched("moved")
    moved.start(FLAGS + ["--total-steps", str((latest + 2) * CHUNK_STEPS), "--out", str(run),
                         "--resume"], devices=1)
    assert moved.wait(0, timeout=300) == 0, moved.logs()
    assert f"resumed from {run / 'checkpoints' / str(latest + 1)}" in moved.out(0), moved.logs()
    rows = _rows(run)
    assert [r["step"] for r in rows] == [CHUNK_STEPS * (i + 1) for i in range(latest + 2)]
    bad = _same(rows[-1], ref[latest + 1], rel=1e-4)
    assert bad == [], bad


def test_a_process_with_other_flags_or_a_missing_process_ends_the_run(tmp_path, launched):
    out = tmp_path / "run"
    mismatch = launched("mismatch")  # process 1 with another --num-envs
    mismatch.processes(FLAGS + ["--total-steps", "64", "--out", str(out)], count=2, devices=4,
                       own={1: ["--num-envs", "4"]})
    alone, port = launched("alone"), _free_port()  # process 0 of 2, and no process 1
    alone.start(FLAGS + ["--total-steps", "64", "--out", str(tmp_path / "alone"),
                         "--coordinator", f"localhost:{port}", "--num-processes", "2",
                         "--process-id", "0", "--startup-timeout-s", "3"], devices=4)
    assert mismatch.wait(1, timeout=120) == 2, mismatch.logs()
    err = mismatch.err(1)
    assert err.count("\n") == 1 and err.startswith(
        "error: process 1 of 2: --process-id=1: this process's flags differ from process 0's "
        "in ['num_envs']"), err
    assert mismatch.wait(0, timeout=60) == 4, mismatch.logs()
    assert mismatch.err(0).strip().splitlines()[-1].startswith(
        "error: process 0 of 2: process 1 failed: --process-id=1: this process's flags differ")
    assert not (out / "checkpoints").exists() or not any((out / "checkpoints").iterdir())
    assert alone.wait(0, timeout=60) == 4, alone.logs()
    assert alone.err(0).strip().splitlines()[-1] == (
        "error: process 0 of 2: not every one of the 2 processes connected to the coordination "
        f"service at localhost:{port} within --startup-timeout-s=3 (start "
        "every process with the same --coordinator and --num-processes and its own "
        "--process-id)")
