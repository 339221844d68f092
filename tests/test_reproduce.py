"""`python -m experiments.reproduce --smoke` end to end on CPU (issue 11): it trains what is
missing (seeds vmapped), continues an interrupted run from its checkpoint, tests every method
(MPC-CBF included) with the Table IV protocol and the maze zero-shot, writes every output, and a
second call reuses everything. Its own file, so that the test suite's two workers share the load.
"""

import json
import shutil

from experiments.reproduce import SMOKE, _measure_ct, _same_camera, main, parse, run_config

FILES = ["table4.md", "fig5_training.png", "fig6_pl_al.png", "fig7_maze.png",
         "fig8_trajectories.png", "fig9_ablation.png", "summary.json"]


def test_reproduce_smoke_trains_resumes_tests_and_reuses(tmp_path):
    out = tmp_path / "repro"
    args = ["--smoke", "--scene", "office", "--seeds", "0", "--algos", "eirm,mpc_cbf",
            "--ablations", "sac", "--out", str(out)]
    assert main(args) == 0
    for f in FILES:
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    summary = json.loads((out / "summary.json").read_text())
    steps = SMOKE["total_steps"]
    assert {a: r["final_step"] for a, r in summary["runs"].items()} == {"eirm": steps,
                                                                        "sac": steps}
    assert not summary["runs"]["eirm"]["resumed"]
    assert summary["runs"]["eirm"]["device"] == summary["device"] == summary["ct_devices"]["eirm"]
    table = (out / "table4.md").read_text()
    for method in ("eirm", "mpc_cbf", "sac"):
        for level in ("level0", "level1", "level2"):
            assert f"| {method} | {level} | 1 |" in table, (method, level)
    assert "[paper 0.98]" in table  # eirm's office level-0 SR beside ours
    mpc = [json.loads(x) for x in (out / "runs" / "office_mpc_cbf" / "eval.jsonl").read_text()
           .splitlines()]  # the controller's rows are a trained run's test rows
    eirm = [json.loads(x) for x in (out / "runs" / "office_eirm" / "eval.jsonl").read_text()
            .splitlines()]
    assert [(r["algo"], r["noise"], r["seed"]) for r in mpc] == [
        ("mpc_cbf", lv, 0) for lv in ("level0", "level1", "level2")]
    assert set(eirm[0]) <= set(mpc[0])
    # the rows name the camera MPC-CBF sighted with; another --controller-camera tests again
    assert {r["camera"] for r in mpc} == {"128x160"} and _same_camera(parse(args), mpc)
    assert not _same_camera(parse(args + ["--controller-camera", "32x40"]), mpc)
    assert main(args + ["--controller-camera", "32"]) == 2
    calls = [json.loads(x) for x in (out / "calls.jsonl").read_text().splitlines()]
    assert [c["report"] for c in calls] == [True]  # (a refused command line starts no call)
    assert set(summary["maze"]) == {"eirm", "mpc_cbf"}
    assert len(summary["ablation_reward_ratios"]["sac"]) == 5
    # CT of the deployed step (eirm_jax.deploy, what an accelerator times) from the same run
    assert 0 < _measure_ct(parse(args), "eirm", deployed=True) < 60

    # an interrupted run: its marker and last checkpoint gone, it continues from the one before
    run = out / "runs" / "office_eirm"
    (run / "reproduced.json").unlink()
    checkpoints = sorted((p for p in (run / "checkpoints").iterdir() if p.name.isdigit()),
                         key=lambda p: int(p.name))
    shutil.rmtree(checkpoints[-1])
    stamps = {p: p.stat().st_mtime_ns for p in (out / "runs" / "office_sac").rglob("*.jsonl")}
    assert main(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"]["eirm"]["resumed"] and summary["runs"]["eirm"]["final_step"] == steps
    # the time over every call: the ledger's, and the chunks' of the resumed run's both calls
    assert summary["calls"] == 2
    assert summary["wall_s_all_calls"] >= summary["wall_s"] + calls[0]["wall_s"]
    metrics = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert summary["runs"]["eirm"]["train_chunks_s"] == sum(r["wall_s"] for r in metrics)
    assert sorted({r["step"] for r in metrics}) == list(range(steps // 3, steps + 1, steps // 3))
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps  # the finished run was reused
    assert main(args[:-1] + [str(out), "--algos", "moon"]) == 2

    fresh = run_config(parse(["--smoke", "--scene", "office", "--seeds", "0,1",
                              "--out", str(tmp_path / "new")]), "smbpo")
    assert (fresh.algo, fresh.seed_list, fresh.resume, fresh.image_height) == (
        "smbpo", (0, 1), False, 8)

    # without buffers, an interrupted run cannot resume: it is moved aside and starts again
    light = parse(["--smoke", "--scene", "office", "--seeds", "0", "--no-checkpoint-buffers",
                   "--out", str(tmp_path / "light")])
    run = tmp_path / "light" / "runs" / "office_eirm"
    stored = run_config(light, "eirm").to_json()
    (run / "checkpoints" / "3").mkdir(parents=True)
    (run / "config.json").write_text(stored)
    again = run_config(light, "eirm")
    assert not again.resume and not again.checkpoint_buffers
    assert (tmp_path / "light" / "runs" / "office_eirm.interrupted" / "checkpoints").is_dir()
    assert not run.exists()


def test_jobs_workers_round_trip_run_at_most_n_at_once_and_name_failures(tmp_path, monkeypatch):
    import dataclasses
    import sys

    import experiments.reproduce as rp

    plan = parse(["--smoke", "--seeds", "0,2", "--algos", "sac,mpc_cbf", "--ablations",
                  "eirm_wo_nu", "--jobs", "2", "--total-steps", "90", "--buffer-size", "300",
                  "--no-checkpoint-buffers", "--maze-scene", "maze_forward", "--out",
                  str(tmp_path)])
    assert run_config(plan, "sac").buffer_size == 300
    assert (plan.maze_scene, plan.maze_file) == ("maze_forward", "maze_forward.jsonl")
    assert parse(["--smoke"]).maze_file == "maze.jsonl"  # the default's file, as before
    # only a held-out scene can be the zero-shot test's
    assert main(["--smoke", "--maze-scene", "office", "--out", str(tmp_path)]) == 2
    # a worker's command line is the plan of its one method, nothing dropped
    for algo, maze in (("sac", True), ("eirm_wo_nu", False)):
        cmd = rp.worker_command(plan, algo)
        assert cmd[:3] == [sys.executable, "-m", "experiments.reproduce"]
        child = parse(cmd[3:])
        assert child == dataclasses.replace(plan, algos=(algo,), ablations=(), jobs=1,
                                            method_only=True, maze=maze)
    assert main(["--method-only", "--smoke", "--algos", "sac,eirm", "--out", str(tmp_path)]) == 2

    # the scheduler, with workers that record when they ran: never more than --jobs at once,
    # each method once, the memory share set, and a failed method named with its log
    def fake(plan, algo):
        code = 3 if algo == "mpc_cbf" else 0
        return [sys.executable, "-c",
                "import os, sys, time; t = time.time(); time.sleep(0.6); "
                f"open({str(tmp_path / algo)!r}, 'w').write(f'{{t}} {{time.time()}} ' + "
                f"os.environ['XLA_PYTHON_CLIENT_MEM_FRACTION']); sys.exit({code})"]

    monkeypatch.setattr(rp, "worker_command", fake)
    monkeypatch.delenv("XLA_PYTHON_CLIENT_MEM_FRACTION", raising=False)
    try:
        rp.run_workers(plan, log=lambda m: None)
        raise AssertionError("a failed worker must raise")
    except rp.MethodFailed as e:
        assert "mpc_cbf failed" in str(e) and "office_mpc_cbf/reproduce.log" in str(e)
        assert "sac" not in str(e).split(";")[0]
    spans = {a: (tmp_path / a).read_text().split() for a in ("sac", "mpc_cbf", "eirm_wo_nu")}
    assert {s[2] for s in spans.values()} == {"0.45"}
    times = sorted((float(s[0]), float(s[1])) for s in spans.values())
    for t in (start for start, _ in times):  # workers alive at each start
        assert sum(a <= t < b for a, b in times) <= 2
    assert times[2][0] >= min(times[0][1], times[1][1])  # the third waited for a free slot
