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
    return out.returncode == 0 and not last.startswith(str(REPO))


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
    assert str(REPO) not in out.stdout


def test_integrity_does_not_import_mujoco():
    code = ("import sys; import eirm_jax.integrity; "
            "bad = [m for m in ('mujoco', 'envs') if m in sys.modules]; print(bad)")
    out = subprocess.run([sys.executable, "-c", code], cwd=str(REPO), capture_output=True,
                         text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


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
