"""What the in-process scene experiments (dense_walls.py, corridors.py) share: xml/generate.py
as a module, and an MJCF written beside a copy of ugv.xml in a temporary folder that is
removed when the process exits."""

from __future__ import annotations

import argparse
import atexit
import importlib.util
import os
import shutil
import sys
import tempfile

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))


def generator():
    """xml/generate.py as a module (its folder is not a package)."""
    if "xml_generate" not in sys.modules:
        path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "xml", "generate.py")
        spec = importlib.util.spec_from_file_location("xml_generate", path)
        module = importlib.util.module_from_spec(spec)
        sys.modules["xml_generate"] = module
        spec.loader.exec_module(module)
    return sys.modules["xml_generate"]


def write_scene(writer, name: str) -> str:
    """Writes `writer`'s MJCF (an xml/generate.py SceneWriter) as `<name>.xml` beside a copy of
    ugv.xml in a fresh temporary folder, removed at exit; returns the file's path."""
    from envs.scene import xml_dir

    folder = tempfile.mkdtemp(prefix=f"{name}_")
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    shutil.copy(xml_dir() / "ugv.xml", folder)
    path = os.path.join(folder, f"{name}.xml")
    with open(path, "w") as f:
        f.write(writer.xml())
    return path


def train_or_evaluate(argv, description: str, add_arguments, register) -> int:
    """The experiments' command line: `train|evaluate [own flags] -- [flags of eirm_jax.train or
    eirm_jax.evaluate]`. `add_arguments(parser)` adds the experiment's own flags;
    `register(args)` registers its scene before the run starts."""
    rest = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[:argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=description)
    p.add_argument("command", choices=("train", "evaluate"))
    add_arguments(p)
    args = p.parse_args(own)
    register(args)
    if args.command == "train":
        from eirm_jax.train import main as train

        return train(rest)
    from eirm_jax.evaluate import main as evaluate

    return evaluate(rest)
