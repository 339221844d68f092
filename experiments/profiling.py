"""Where a jitted program spends its device time: the top ops of one traced call, each named
back to the source lines it was fused from.

    from experiments.profiling import dump_hlo, profile, timed
    dump_hlo("/tmp/hlo")                      # before the first jax computation of the process
    top, out = profile(fn, args, "/tmp/prof", hlo_dir="/tmp/hlo")
    seconds, out = timed(fn, *args, repeats=5)  # the median wall time of a call

`profile` traces one call of `fn(*args)` under `jax.profiler` with a Perfetto JSON beside the
trace, which plain Python reads (no profiler plugin is needed on the device machine). On a GPU
the spans are the kernels of the device's streams, and a kernel of an XLA fusion carries the
fusion's name (`loop_multiply_fusion_3`, `input_reduce_fusion`); with `hlo_dir` (an XLA dump
written by `dump_hlo`) each top op also gets the source lines of the HLO ops inside that fusion,
read from the dump's after-optimisation text, so a number in a table can be traced to a line
of code. On a CPU the spans are the host threads' XLA ops.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re
import statistics
import time


def timed(fn, *args, repeats: int):
    """(median wall seconds of `repeats` calls of `fn(*args)`, the last call's output), each call
    waited for on the device, after one untimed warm-up call (the benchmarks' timing)."""
    import jax

    out = jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def dump_hlo(directory: str) -> None:
    """Asks XLA to write every compiled module's HLO, as text, to `directory`. Takes effect
    only if called before the process's first jax computation (XLA reads its flags once)."""
    flags = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = f"{flags} --xla_dump_to={directory} --xla_dump_hlo_as_text".strip()


_COMPUTATION = re.compile(r"^(?:ENTRY )?%?([\w.\-]+) .*\{\s*$")
_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = .*?\b(fusion|custom-call)\(")
_CALLS = re.compile(r"\bcalls=%?([\w.\-]+)")
_SOURCE = re.compile(r'source_file="([^"]+)" source_line=(\d+)')  # older XLA metadata
_FRAME = re.compile(r"\bstack_frame_id=(\d+)")  # newer: an index into the module's tables
_TABLE_ROW = re.compile(r'^(\d+) (?:"(.*)"|\{(.*)\})\s*$')


def _frame_tables(text: str) -> dict[int, str]:
    """stack frame id -> "file:line function" of its innermost location, from the FileNames,
    FunctionNames, FileLocations and StackFrames tables at the top of a newer XLA's HLO text."""
    tables: dict[str, dict[int, str]] = {}
    section = None
    for line in text.splitlines():
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            section = line
            tables[section] = {}
            continue
        m = _TABLE_ROW.match(line)
        if section and m:
            tables[section][int(m.group(1))] = m.group(2) if m.group(2) is not None else m.group(3)
        elif section and line.strip() and not m:
            section = None
    field = lambda row, key: int(re.search(rf"\b{key}=(\d+)", row).group(1))  # noqa: E731
    files, funcs = tables.get("FileNames", {}), tables.get("FunctionNames", {})
    locs, frames = tables.get("FileLocations", {}), tables.get("StackFrames", {})
    out = {}
    for fid, row in frames.items():
        loc = locs.get(field(row, "file_location_id"))
        if loc is None:
            continue
        out[fid] = (f"{os.path.basename(files.get(field(loc, 'file_name_id'), '?'))}:"
                    f"{field(loc, 'line')} {funcs.get(field(loc, 'function_name_id'), '')}")
    return out


def _where(line: str, frames: dict[int, str]):
    src = _SOURCE.search(line)
    if src:
        return f"{os.path.basename(src.group(1))}:{src.group(2)}"
    fr = _FRAME.search(line)
    return frames.get(int(fr.group(1))) if fr else None


def fusion_sources(hlo_dir: str, top: int = 4, module: str | None = None
                   ) -> dict[str, list[str]]:
    """{fusion or custom-call name: its `top` source lines "file:line function (ops)"} over the
    after-optimisation modules of an XLA dump; with `module`, only the newest module whose file
    name holds `.{module}.` (XLA names fusions per module, so two modules reuse names, and a
    process that compiles several programs of one name, one per configuration, profiles the one
    it compiled last). A name fused in several modules keeps the lines of all of them."""
    calls: dict[str, set[str]] = collections.defaultdict(set)
    lines: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    own: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    paths = glob.glob(os.path.join(hlo_dir, "*after_optimizations.txt"))
    if module is not None:
        paths = [p for p in paths if f".{module}." in os.path.basename(p)]
        paths = [max(paths, key=os.path.getmtime)] if paths else []
    for path in paths:
        with open(path) as f:
            text = f.read()
        frames = _frame_tables(text)
        current = None
        for line in text.splitlines():
            m = _COMPUTATION.match(line)
            if m and "=" not in line.split("{")[0]:
                current = m.group(1)
                continue
            where = _where(line, frames)
            if where and current is not None:
                lines[current][where] += 1
            inst = _INSTRUCTION.match(line)
            if inst:
                name = inst.group(1)
                c = _CALLS.search(line)
                if c:
                    calls[name].add(c.group(1))
                if where:
                    own[name][where] += 1
    out = {}
    for name in set(calls) | set(own):
        count = collections.Counter(own[name])
        for comp in calls.get(name, ()):
            count.update(lines.get(comp, {}))
        out[name] = [f"{w} ({n})" for w, n in count.most_common(top)]
    return out


def kernel_sources(kernel: str, sources: dict, by_kernel: dict | None = None) -> list[str]:
    """The source lines of the fusion a profiled kernel runs: a GPU kernel carries its fusion's
    HLO name with "." written "_" (`loop_multiply_fusion.3` runs as `loop_multiply_fusion_3`),
    and an exact name is never matched by prefix (`loop_multiply_fusion` is another fusion).
    `by_kernel` is `sources` keyed that way, if the caller has built it already."""
    if kernel in sources:
        return sources[kernel]
    if by_kernel is None:
        by_kernel = {k.replace(".", "_"): v for k, v in sources.items()}
    return by_kernel.get(kernel, [])


def profile(fn, args, logdir: str, top: int = 15, hlo_dir: str | None = None,
            module: str | None = None):
    """One call of `fn(*args)` under the XLA profiler: (summary, fn's output). The summary has
    the device time busy, the launch and op counts, and the `top` ops by total time, each with
    its share and, given `hlo_dir`, the source lines it was fused from (in the dump's modules
    named `module`; default `jit_<fn's name>`, jax's name for a jitted function's module)."""
    import jax

    jax.profiler.start_trace(logdir, create_perfetto_trace=True)
    out = fn(*args)
    jax.block_until_ready(out)
    jax.profiler.stop_trace()
    files = sorted(glob.glob(os.path.join(logdir, "**", "perfetto_trace.json.gz"), recursive=True),
                   key=os.path.getmtime)
    if not files:
        raise FileNotFoundError(f"the profiler wrote no perfetto_trace.json.gz under {logdir}")
    with gzip.open(files[-1], "rt") as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    names = {e["pid"]: e.get("args", {}).get("name", "") for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    device = {pid for pid, n in names.items() if "gpu" in n.lower() or "/device:" in n.lower()}
    spans = [e for e in events if e.get("ph") == "X" and "dur" in e]
    if device:
        spans = [e for e in spans if e["pid"] in device]
    else:  # the CPU: XLA's ops run on host threads beside Python's and the runtime's own spans
        spans = [e for e in spans if not e["name"].startswith(("$", "ThunkExecutor", "Pjit"))]
    total: dict[str, float] = {}
    count: dict[str, int] = {}
    for e in spans:
        total[e["name"]] = total.get(e["name"], 0.0) + float(e["dur"])
        count[e["name"]] = count.get(e["name"], 0) + 1
    busy = sum(total.values())
    ranked = sorted(total, key=total.get, reverse=True)[:top]
    if module is None and getattr(fn, "__name__", None):
        module = f"jit_{fn.__name__}"
    sources = fusion_sources(hlo_dir, module=module) if hlo_dir else {}
    by_kernel = {k.replace(".", "_"): v for k, v in sources.items()}  # see kernel_sources
    rows = []
    for n in ranked:
        row = dict(name=n, total_ms=total[n] / 1e3, calls=count[n],
                   share=total[n] / busy if busy else 0.0)
        if sources:
            row["source"] = kernel_sources(n, sources, by_kernel)
        rows.append(row)
    return dict(trace=files[-1], device_streams=sorted(names[p] for p in device),
                busy_ms=busy / 1e3, ops=len(total), launches=len(spans), top=rows), out


def print_profile(summary: dict, title: str) -> None:
    """The summary of `profile` as a Markdown table."""
    print(f"\n{title}: busy {summary['busy_ms']:.1f} ms on the device over "
          f"{summary['launches']} launches of {summary['ops']} ops")
    print("| op | total (ms) | calls | share | fused from |\n|---|---|---|---|---|")
    for o in summary["top"]:
        print(f"| {o['name'][:60]} | {o['total_ms']:.2f} | {o['calls']} | {o['share']:.1%} | "
              f"{'; '.join(o.get('source', []))} |")
