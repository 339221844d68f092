"""The installed package ships the MJCF files and loads every scene outside the checkout."""

import importlib.util
import os
import pathlib
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parent.parent


def _installed_outside_checkout() -> bool:
    code = "import envs, pathlib, sys; print(pathlib.Path(envs.__file__).resolve())"
    out = subprocess.run([sys.executable, "-c", code], cwd="/", capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": ""})
    # the last line: mujoco-mjx prints its optional-backend probe ("Failed to import warp") first
    last = out.stdout.strip().splitlines()[-1] if out.stdout.strip() else ""
    # a path inside the checkout, by components: a venv at <checkout>-venv is outside it
    return out.returncode == 0 and bool(last) and not _inside_checkout(last)


def _inside_checkout(path: str) -> bool:
    return pathlib.Path(path).resolve().is_relative_to(REPO)


@pytest.mark.skipif(not _installed_outside_checkout(),
                    reason="eirm-jax is not pip-installed (non-editable); CI installs it")
def test_installed_scenes_load():
    code = ("import envs; from envs.scene import xml_dir, load_model; "
            "print(xml_dir()); "
            "[load_model(envs.scene_spec(n)) for n in envs.registered()]; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], cwd="/", capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": ""})
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")
    assert not any(_inside_checkout(line) for line in out.stdout.splitlines()
                   if line.startswith("/")), out.stdout


def _loaded_after(imports: str, prefixes: tuple[str, ...]) -> list[str]:
    """Modules under `prefixes` that a fresh interpreter holds after running `imports`."""
    code = (f"import sys; {imports}; "
            "print(sorted({m.split('.')[0] for m in sys.modules "
            f"if m.startswith({prefixes!r})}}))")
    out = subprocess.run([sys.executable, "-c", code], cwd=str(REPO), capture_output=True,
                         text=True)
    assert out.returncode == 0, out.stderr
    return eval(out.stdout.strip().splitlines()[-1])  # the last line: mjx may print before it


def test_integrity_does_not_import_mujoco():
    assert _loaded_after("import eirm_jax.integrity", ("mujoco", "envs")) == []


def test_generated_xml_is_committed():
    """xml/*.xml are what xml/generate.py writes (the script and the files never drift)."""
    spec = importlib.util.spec_from_file_location("generate", REPO / "xml" / "generate.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    for name, build in gen.SCENES.items():
        assert (REPO / "xml" / f"{name}.xml").read_text() == build().xml(), name


def test_readme_monitor_example_runs():
    text = (REPO / "README.md").read_text()
    block = text.split("## The integrity monitor as a library")[1].split("```python")[1]
    code = block.split("```")[0]
    out = subprocess.run([sys.executable, "-c", code], cwd=str(REPO), capture_output=True,
                         text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("(64,)")


def test_envs_never_import_the_learner():
    """The world (envs) sits below the learner (eirm_jax): importing it loads no eirm_jax."""
    assert _loaded_after("import envs, envs.noise", ("eirm_jax",)) == []
    assert _loaded_after("import envs", ("envs",)) == ["envs"]  # the probe sees what loads


def _imports(path: pathlib.Path, package_names) -> set:
    """Project modules a file imports (at any depth: function-level imports count too)."""
    import ast

    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        else:
            continue
        found |= {n for n in names if n.split(".")[0] in package_names}
    return found


def test_no_import_cycles():
    """Module-level and function-level imports between the project's modules form no cycle
    (train and evaluate, trainer and config, envs and eirm_jax ...)."""
    packages = ("envs", "eirm_jax")
    modules = {}
    for pkg in packages:
        for f in (REPO / pkg).glob("*.py"):
            name = pkg if f.stem == "__init__" else f"{pkg}.{f.stem}"
            modules[name] = f
    graph = {}
    for name, f in modules.items():
        deps = {d if d in modules else d.rsplit(".", 1)[0] for d in _imports(f, packages)}
        # a package's own __init__ is not a dependency of its modules for this check
        graph[name] = {d for d in deps if d in modules and d != name
                       and not (d in packages and name.startswith(d + "."))}
    if "eirm_jax" in graph:  # envs must not reach the learner at all
        assert not any(d.startswith("eirm_jax") for n in graph if n.startswith("envs")
                       for d in graph[n])
    state, stack = {}, []

    def visit(node):
        state[node] = "open"
        stack.append(node)
        for dep in sorted(graph[node]):
            if state.get(dep) == "open":
                cycle = stack[stack.index(dep):] + [dep]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if dep not in state:
                visit(dep)
        stack.pop()
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node)
