"""A pytest plugin that logs every XLA compile of the test processes, per test: where a cold
suite spends its compile time, and whether two tests compile the same program.

    PYTHONPATH=experiments:. python -m pytest -p compile_probe --durations=0
    python experiments/compile_probe.py /tmp/compile_probe.jsonl   # the summary

One JSON row per compile in $COMPILE_PROBE_LOG (default /tmp/compile_probe.jsonl): the test's
node id, the program's name (`jit_chunk`, `jit_run`, ...), a hash of its StableHLO (equal
hashes: the same program), the seconds `compile_or_get_cached` took (a persistent-cache hit
takes about a second) and the worker's pid. Compiles in subprocesses a test starts are not
seen. It wraps a private JAX function (`jax._src.compiler.compile_or_get_cached`, jax 0.10):
a development tool, not part of the package.
"""

import collections
import hashlib
import json
import os
import sys
import time

_current = {"test": None}


def pytest_configure(config):
    from jax._src import compiler

    original = compiler.compile_or_get_cached
    log = open(os.environ.get("COMPILE_PROBE_LOG", "/tmp/compile_probe.jsonl"), "a")

    def logged(backend, computation, *args, **kwargs):
        try:
            name = str(computation.operation.attributes["sym_name"]).strip('"')
            text = computation.operation.get_asm(large_elements_limit=20)
            digest = hashlib.sha1(text.encode()).hexdigest()[:12]
        except Exception:  # noqa: BLE001 - a log line, never a failed test
            name, digest = "?", "?"
        t = time.perf_counter()
        out = original(backend, computation, *args, **kwargs)
        log.write(json.dumps({"test": _current["test"], "name": name, "hash": digest,
                              "s": round(time.perf_counter() - t, 2),
                              "pid": os.getpid()}) + "\n")
        log.flush()
        return out

    compiler.compile_or_get_cached = logged


def pytest_runtest_protocol(item, nextitem):
    _current["test"] = item.nodeid


def summary(path: str, top: int = 25) -> str:
    rows = [json.loads(line) for line in open(path)]
    lines = [f"{len(rows)} compiles, {sum(r['s'] for r in rows):.0f} s"]
    by_file = collections.defaultdict(list)
    for r in rows:
        by_file[(r["test"] or "?").split("::")[0]].append(r)
    lines.append("\nseconds  compiles  file")
    for f, rs in sorted(by_file.items(), key=lambda kv: -sum(r["s"] for r in kv[1])):
        lines.append(f"{sum(r['s'] for r in rs):7.0f}  {len(rs):8d}  {f}")
    seen = collections.Counter(r["hash"] for r in rows if r["s"] > 5)
    lines.append(f"\nprograms over 5 s compiled more than once: "
                 f"{sum(1 for c in seen.values() if c > 1)}")
    lines.append(f"\nthe {top} longest compiles")
    for r in sorted(rows, key=lambda r: -r["s"])[:top]:
        lines.append(f"{r['s']:6.1f}  {r['name']:<20} {r['test']}")
    return "\n".join(lines)


if __name__ == "__main__":
    print(summary(sys.argv[1] if len(sys.argv) > 1 else "/tmp/compile_probe.jsonl"))
