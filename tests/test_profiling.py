"""experiments/profiling.py reads XLA's HLO dump back to source lines: both metadata forms
(older `source_file`/`source_line`, newer `stack_frame_id` into the module's tables), and a GPU
kernel's name (`_3`) matched to its fusion (`.3`), never to a fusion whose name is a prefix."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.profiling import fusion_sources, kernel_sources  # noqa: E402

NEW = '''HloModule jit_chunk, is_scheduled=true

FileNames
1 "/w/eirm_jax/networks.py"
2 "/w/eirm_jax/replay.py"

FunctionNames
1 "random_shift"
2 "RealBuffer._stack"

FileLocations
1 {file_name_id=1 function_name_id=1 line=167 end_line=167 column=4 end_column=10}
2 {file_name_id=2 function_name_id=2 line=129 end_line=129 column=4 end_column=10}

StackFrames
1 {file_location_id=1 parent_frame_id=1}
2 {file_location_id=2 parent_frame_id=2}

%fused_multiply (p: u32[4]) -> u32[4] {
  %p = u32[4]{0} parameter(0)
  ROOT %x = u32[4]{0} xor(%p, %p), metadata={op_name="xor" stack_frame_id=2}
}

%fused_multiply.3 (p: u32[4]) -> u32[4] {
  %p = u32[4]{0} parameter(0)
  %a = u32[4]{0} add(%p, %p), metadata={op_name="add" stack_frame_id=1}
  ROOT %b = u32[4]{0} xor(%a, %p), metadata={op_name="xor" stack_frame_id=1}
}

ENTRY %main (arg: u32[4]) -> u32[4] {
  %arg = u32[4]{0} parameter(0)
  %loop_multiply_fusion = u32[4]{0} fusion(%arg), kind=kLoop, calls=%fused_multiply
  ROOT %loop_multiply_fusion.3 = u32[4] fusion(%loop_multiply_fusion), calls=%fused_multiply.3
}
'''

OLD = '''HloModule jit_run

%fused_reduce (p: f32[8]) -> f32[] {
  %p = f32[8]{0} parameter(0)
  ROOT %r = f32[] reduce(%p), metadata={source_file="/w/envs/raycast.py" source_line=404}
}

ENTRY %main (arg: f32[8]) -> f32[] {
  %arg = f32[8]{0} parameter(0)
  ROOT %input_reduce_fusion.1 = f32[] fusion(%arg), kind=kInput, calls=%fused_reduce
}
'''


def test_fusion_sources_and_kernel_names(tmp_path):
    (tmp_path / "module_0001.jit_chunk.sm_9.0a_gpu_after_optimizations.txt").write_text(NEW)
    (tmp_path / "module_0002.jit_run.sm_9.0a_gpu_after_optimizations.txt").write_text(OLD)
    sources = fusion_sources(str(tmp_path), module="jit_chunk")
    assert sources["loop_multiply_fusion.3"] == ["networks.py:167 random_shift (2)"]
    assert sources["loop_multiply_fusion"] == ["replay.py:129 RealBuffer._stack (1)"]
    assert "input_reduce_fusion.1" not in sources  # another module's
    # the GPU kernel of fusion `.3` is `_3`, and it is not the unsuffixed fusion
    assert kernel_sources("loop_multiply_fusion_3", sources) == sources["loop_multiply_fusion.3"]
    assert kernel_sources("loop_multiply_fusion", sources) == sources["loop_multiply_fusion"]
    assert kernel_sources("loop_multiply_fusion_7", sources) == []
    old = fusion_sources(str(tmp_path), module="jit_run")
    assert kernel_sources("input_reduce_fusion_1", old) == ["raycast.py:404 (1)"]


def test_bench_train_reads_every_cost_analysis_form_and_none():
    """XLA's cost analysis comes as a dict, a list of one dict, or None (jax 0.11 on CUDA for a
    lowered program, session 14): the benchmark's FLOP count reads each, and None (or a negative
    count, XLA's "unknown") gives None, never an exception that loses the measured row."""
    from experiments.bench_train import _flops

    assert _flops({"flops": 12.0, "bytes accessed": 3.0}) == 12.0
    assert _flops([{"flops": 5}]) == 5.0
    for unknown in (None, [], {}, {"flops": -1.0}, [None]):
        assert _flops(unknown) is None, unknown


def test_bench_render_methods_flag_keeps_the_order_and_refuses_unknown_names():
    """`bench_render.py --methods` times the named methods in the order given (a scenes sweep
    of three cameras side by side); --only (a child process's flag) is one name; an unknown or
    empty list exits with a message naming the value and the allowed methods."""
    import pytest

    from experiments.bench_render import METHODS, _methods

    assert _methods(None, None) is None
    assert _methods("mjx.ray,camera,camera_fused", None) == ("mjx.ray", "camera", "camera_fused")
    assert _methods("camera,mjx.ray", "camera_fused") == ("camera_fused",)
    for bad in ("camera,fisheye", ","):
        with pytest.raises(SystemExit, match="--methods=.*invalid; allowed: .*camera_fused_brute"):
            _methods(bad, None)
    assert set(_methods(",".join(METHODS), None)) == set(METHODS)


def test_bench_render_skips_mjx_ray_above_its_env_limit_and_keeps_the_others(capsys):
    """Above --mjx-ray-max-envs, `--methods camera,camera_fused,mjx.ray` times the two cameras
    (mjx.ray skipped, and said), not a SystemExit that loses the sweep's larger env counts."""
    from experiments.bench_render import _runnable

    three = ("camera", "camera_fused", "mjx.ray")
    assert _runnable(three, True, 1024) == three
    assert capsys.readouterr().out == ""
    assert _runnable(three, False, 4096) == ("camera", "camera_fused")
    assert "mjx.ray skipped at 4096 envs" in capsys.readouterr().out
    assert _runnable(("camera_fused",), False, 4096) == ("camera_fused",)


def test_the_benchmarks_comma_list_flags_parse_and_refuse_in_one_line(capsys):
    """bench_train --seed-conv and bench_act --conv-impl read comma lists through
    eirm_jax.errors.names_type: a good list comes back in order; a bad or empty one exits
    (argparse, status 2) with one line naming the value and the allowed names."""
    import pytest

    from eirm_jax.errors import names

    assert names("--seed-conv", "patches,unrolled", ("unrolled", "patches")) == [
        "patches", "unrolled"]
    for bad in ("grouped", ",", "patches,fft"):
        with pytest.raises(ValueError, match=f"--seed-conv='{bad}' is invalid; allowed: "
                                             "comma-separated names from unrolled, patches"):
            names("--seed-conv", bad, ("unrolled", "patches"))
    from experiments import bench_act, bench_train

    for module, flag, allowed in ((bench_train, "--seed-conv", "unrolled, patches"),
                                  (bench_act, "--conv-impl", "conv, patches")):
        with pytest.raises(SystemExit) as exit_:
            module.main([flag, "fft"])
        assert exit_.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert err.endswith(f"error: argument {flag}: {flag}='fft' is invalid; allowed: "
                            f"comma-separated names from {allowed}"), err


def test_bench_augment_variants_compute_the_librarys_batch(tmp_path):
    """bench_augment.py's variants (the code before session 32, the shift as index gathers)
    draw the library's images exactly, at a tiny size; an unknown variant is refused."""
    import json

    from experiments import bench_augment

    out = tmp_path / "rows.json"
    bench_augment.main(["--batch", "4", "--height", "6", "--width", "8", "--rows", "8",
                        "--envs", "2", "--pad", "1", "--repeats", "1", "--no-encoder",
                        "--variants", "library,fused_indices,take", "--json", str(out)])
    rows = json.loads(out.read_text())
    assert [r["variant"] for r in rows] == ["library", "fused_indices", "take"]
    assert all(r["equal_to_first"] and r["samples_per_s"] > 0 for r in rows)
    with pytest.raises(SystemExit):
        bench_augment.main(["--variants", "library,nope"])
