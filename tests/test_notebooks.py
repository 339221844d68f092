"""The notebooks of experiments/ still run: each is executed at a tiny size, in a temporary copy
(the committed file, with its outputs, is never rewritten), and must produce its figures.

A notebook's parameters are its cell tagged `parameters` (the papermill convention); `execute`
inserts a cell of overrides after it, as papermill does, and runs the copy with nbclient in a
fresh kernel whose working directory is the notebook's own folder. To cover another notebook,
add a `Case` to `NOTEBOOKS`: its tiny parameters, how many figures it must draw, and a line of
its output that shows the path under test ran.

The kernel compiles with XLA's backend optimisation off and uses the tests' persistent
compilation cache: tiny sizes make the timings meaningless anyway, and compilation is most of
the cost (issue 11: both notebooks in about a minute on two cores).
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import shutil

import nbformat
import pytest
from nbclient import NotebookClient

EXPERIMENTS = pathlib.Path(__file__).resolve().parents[1] / "experiments"
CELL_TIMEOUT_S = 300


def kernel_env() -> dict[str, str]:
    """The kernel's environment: this process's, CPU only, cheap compilation, shared cache."""
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")
    env["JAX_COMPILATION_CACHE_DIR"] = os.environ.get("EIRM_JAX_CACHE", "/tmp/eirm-jax-cache")
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "1"
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()
    env.setdefault("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    return env


def with_parameters(nb: nbformat.NotebookNode, parameters: dict) -> nbformat.NotebookNode:
    """`nb` with a code cell assigning `parameters` right after its cell tagged `parameters`."""
    tagged = [i for i, c in enumerate(nb.cells) if "parameters" in c.metadata.get("tags", [])]
    if len(tagged) != 1:
        raise ValueError(f"a notebook needs exactly one cell tagged 'parameters', found "
                         f"{len(tagged)}")
    source = "\n".join(f"{k} = {v!r}" for k, v in parameters.items())
    cell = nbformat.v4.new_code_cell(source, metadata={"tags": ["injected-parameters"]})
    nb.cells.insert(tagged[0] + 1, cell)
    return nb


def execute(path: pathlib.Path, parameters: dict, workdir: pathlib.Path,
            env: dict[str, str] | None = None,
            timeout: int = CELL_TIMEOUT_S) -> nbformat.NotebookNode:
    """Runs a copy of the notebook `path` (made in `workdir`) with `parameters` injected, in a
    kernel started in `path`'s folder with `env` (default `kernel_env()`); returns the executed
    notebook, also written to `workdir` for a look after a failure. A failing cell raises
    nbclient's CellExecutionError, naming the cell and the error."""
    copy = workdir / path.name
    shutil.copy(path, copy)
    nb = with_parameters(nbformat.read(copy, as_version=4), parameters)
    client = NotebookClient(nb, timeout=timeout, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}})
    try:
        client.execute(env=kernel_env() if env is None else env)
    finally:
        nbformat.write(nb, workdir / f"executed-{path.name}")
    return nb


def outputs(nb: nbformat.NotebookNode):
    for cell in nb.cells:
        if cell.cell_type == "code":
            yield from cell.get("outputs", [])


def figures(nb: nbformat.NotebookNode) -> int:
    return sum("image/png" in o.get("data", {}) for o in outputs(nb))


def text(nb: nbformat.NotebookNode) -> str:
    parts = []
    for o in outputs(nb):
        if o.get("output_type") == "stream":
            parts.append(o.get("text", ""))
        elif "text/plain" in o.get("data", {}):
            parts.append(o["data"]["text/plain"])
        if "text/markdown" in o.get("data", {}):
            parts.append(o["data"]["text/markdown"])
    return "\n".join(parts)


@dataclasses.dataclass(frozen=True)
class Case:
    notebook: str
    """File name under experiments/."""
    parameters: dict
    """Overrides of the notebook's `parameters` cell that make it tiny; a callable value is
    called with the test's temporary folder (for an output folder, say)."""
    figures: int
    """Figures (image/png outputs) it must draw."""
    expect: str
    """Text its outputs must contain: evidence that the path under test ran."""
    committed_figures: int = 0
    """Figures the committed file must carry (default: `figures`)."""


NOTEBOOKS = {
    "integrity": Case("integrity.ipynb",
                      dict(FIT_STEPS=20, SAMPLES=512, HIDDEN=(16, 16), GRID=21),
                      figures=5, expect="policy's own action kept in"),
    "throughput": Case("throughput.ipynb", dict(REMEASURE=True, SIZE="tiny"),
                       figures=3, expect="re-measured on cpu"),
    # loads the committed CPU smoke reproduction (experiments.reproduce's own run is tested in
    # tests/test_train.py)
    # (committed on the GPU reproduction of session 7, which has Figs. 5-8 only: no ablations)
    "reproduce": Case("reproduce.ipynb", dict(OUT="results/2026-12-13-cpu/reproduce_smoke"),
                      figures=5, expect="reproduction in results/2026-12-13-cpu/reproduce_smoke",
                      committed_figures=4),
}


@pytest.mark.parametrize("name", sorted(NOTEBOOKS))
def test_notebook_runs_and_draws(name, tmp_path):
    case = NOTEBOOKS[name]
    path = EXPERIMENTS / case.notebook
    before = path.read_bytes()
    parameters = {k: v(tmp_path) if callable(v) else v for k, v in case.parameters.items()}
    nb = execute(path, parameters, tmp_path)
    assert path.read_bytes() == before, "the committed notebook was rewritten"
    assert figures(nb) >= case.figures, f"{case.notebook}: {figures(nb)} figures"
    assert case.expect in text(nb), f"{case.notebook}: no {case.expect!r} in its outputs"
    errors = [o for o in outputs(nb) if o.get("output_type") == "error"]
    assert not errors


def test_committed_notebooks_carry_their_figures():
    """On a code host the committed outputs are what a reader sees."""
    for case in NOTEBOOKS.values():
        nb = nbformat.read(EXPERIMENTS / case.notebook, as_version=4)
        assert figures(nb) >= (case.committed_figures or case.figures), (
            f"{case.notebook} was committed without its figures")
        assert all(c.get("execution_count") for c in nb.cells if c.cell_type == "code"), (
            f"{case.notebook} was committed with cells that did not run")
