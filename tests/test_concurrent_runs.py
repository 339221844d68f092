"""experiments/concurrent_runs.py, the device's launcher: its deadline, its pack, and the command
lines of its stages (training, the maze tests, the GIFs)."""

import sys
import tarfile
import time

from experiments import concurrent_runs as cr


def test_launch_stops_a_job_at_the_deadline_and_pack_leaves_checkpoints_out(tmp_path):
    out = tmp_path / "runs"
    (out / "a" / "checkpoints").mkdir(parents=True)
    (out / "a" / "metrics.jsonl").write_text("{}\n")
    (out / "a" / "checkpoints" / "big.bin").write_bytes(b"x" * 100)
    target = tmp_path / "runs.tar.gz"
    t0 = time.time()
    codes = cr.launch({"quick": [sys.executable, "-c", "print('done')"],
                       "slow": [sys.executable, "-c", "import time; time.sleep(120)"]},
                      out, target, env=None, deadline=time.time() - cr.T0 + 4.0, suffix="_t",
                      pack_every_s=1.0)
    assert codes["quick"] == 0 and codes["slow"] != 0
    assert time.time() - t0 < 40  # stopped at the deadline, not after its 120 s
    assert "done" in (out / "quick_t.log").read_text()
    with tarfile.open(target) as tar:  # packed while the jobs ran
        names = tar.getnames()
    assert "runs/a/metrics.jsonl" in names and not any("checkpoints" in n for n in names)
    # a stage whose deadline has passed (the GIFs after a long training) starts nothing
    late = cr.launch({"gif": [sys.executable, "-c", "print('late')"]}, out, target, env=None,
                     deadline=time.time() - cr.T0 - 1.0, suffix="_v")
    assert late == {} and not (out / "gif_v.log").exists()


def test_the_stages_command_lines(tmp_path, monkeypatch):
    """Training with the common and the job's flags, the maze tests of the runs that finished,
    and a GIF of --video-episodes episodes at --video-stride."""
    calls = []

    def fake_launch(cmds, out, target, env, deadline, suffix, pack_every_s=60.0):
        calls.append((suffix, cmds, env, deadline))
        return {name: 0 if name == "eirm" else 1 for name in cmds}

    monkeypatch.setattr(cr, "launch", fake_launch)
    cr.main(["--out", str(tmp_path / "runs"), "--deadline-s", "100", "--maze-deadline-s", "150",
             "--maze-scenes", "maze,maze_forward", "--video", str(tmp_path / "gif"),
             "--video-episodes", "1", "--video-stride", "4", "--common", "--scene office",
             "--job", "eirm::--algo eirm", "--job", "sac::--algo sac"])
    (s0, train, env, d0), (s1, maze, _, d1), (s2, video, _, d2) = calls
    assert (s0, s1, s2) == ("", "_maze", "_video") and (d0, d1, d2) == (100, 150, 210)
    assert train["sac"][-6:] == ["--scene", "office", "--algo", "sac", "--out",
                                 str(tmp_path / "runs" / "sac")]
    assert env["XLA_PYTHON_CLIENT_MEM_FRACTION"] == "0.45"
    assert list(maze) == ["eirm"] and list(video) == ["eirm"]  # sac's training failed
    assert "maze,maze_forward" in maze["eirm"]
    v = video["eirm"]
    assert v[v.index("--video-episodes") + 1] == "1" and v[v.index("--video-stride") + 1] == "4"
    assert v[v.index("--episodes") + 1] == "2" and "--scenes" not in v  # the run's own scene
    calls.clear()
    cr.main(["--out", str(tmp_path / "runs"), "--deadline-s", "100", "--video",
             str(tmp_path / "gif"), "--video-scene", "maze_forward", "--common", "--scene office",
             "--maze-flags", "--every-checkpoint --noise level0", "--job", "eirm::--algo eirm"])
    v = calls[-1][1]["eirm"]
    assert calls[-1][0] == "_video" and v[v.index("--scenes") + 1] == "maze_forward"
    # --maze-flags reach the maze tests alone (every kept checkpoint tested, at level 0)
    assert calls[-2][0] == "_maze"
    assert calls[-2][1]["eirm"][-3:] == ["--every-checkpoint", "--noise", "level0"]
    assert "--every-checkpoint" not in v and "--every-checkpoint" not in calls[-3][1]["eirm"]
