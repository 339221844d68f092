"""experiments/launcher.py: the concurrency bound, the logs, the deadline, and nothing left running
when the caller is interrupted."""

import sys
import time

import pytest

from experiments.launcher import run_logged

SPAN = ("import sys, time; t = time.time(); time.sleep(0.4); "
        "print(sys.argv[1], t, time.time(), flush=True); sys.exit(int(sys.argv[2]))")


def test_at_most_max_parallel_jobs_run_and_each_is_logged(tmp_path):
    jobs = {n: ([sys.executable, "-c", SPAN, n, code], tmp_path / n / "job.log")
            for n, code in (("a", "0"), ("b", "3"), ("c", "0"))}
    said = []
    codes = run_logged(jobs, max_parallel=2, poll_s=0.05, log=said.append)
    assert codes == {"a": 0, "b": 3, "c": 0}
    spans = {}
    for n, (_, path) in jobs.items():
        text = path.read_text().splitlines()
        assert text[0].startswith("$ ") and SPAN.split(";")[0] in text[0]  # the command first
        name, t0, t1 = text[1].split()
        spans[name] = (float(t0), float(t1))
    # c waits for a slot: it starts after the first of a and b has ended
    assert spans["c"][0] >= min(spans["a"][1], spans["b"][1])
    assert sum(m.startswith("b: exited with 3 after") for m in said) == 1
    with pytest.raises(ValueError, match="max_parallel=0 is invalid"):
        run_logged(jobs, max_parallel=0)


def test_the_deadline_stops_what_runs_and_starts_nothing_more(tmp_path):
    sleeper = [sys.executable, "-c", "import time; time.sleep(60)"]
    jobs = {"long": (sleeper, tmp_path / "long.log"), "later": (sleeper, tmp_path / "later.log")}
    said = []
    t0 = time.time()
    codes = run_logged(jobs, max_parallel=1, deadline=time.time() + 1.0, grace_s=2.0,
                       poll_s=0.05, log=said.append)
    assert time.time() - t0 < 20
    assert codes["long"] != 0 and "later" not in codes
    assert "deadline: stopping long" in said and "deadline: not started: later" in said
    assert not (tmp_path / "later.log").exists()


def test_an_interrupted_caller_leaves_no_job_running(tmp_path):
    marker = tmp_path / "alive"
    body = (f"import time, pathlib; p = pathlib.Path({str(marker)!r})\n"
            "for i in range(200):\n    p.write_text(str(i)); time.sleep(0.05)")
    jobs = {"w": ([sys.executable, "-c", body], tmp_path / "w.log")}

    def interrupt():
        if marker.exists():
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_logged(jobs, poll_s=0.05, on_tick=interrupt)
    seen = marker.read_text()
    time.sleep(0.5)
    assert marker.read_text() == seen  # terminated: it writes no more
