"""Checkpoints of the whole training state (orbax), written atomically.

Orbax writes each checkpoint into a temporary directory and renames it into place once complete,
so a run killed mid-write leaves the previous checkpoint as the latest one; `latest_step` only
ever sees finished checkpoints. The resolved config is saved as JSON beside them.
"""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any, Optional

import jax
import numpy as np
import orbax.checkpoint as ocp


class CheckpointError(RuntimeError):
    """A checkpoint cannot be read or does not fit the run that asks for it."""


def write_text_atomic(path: pathlib.Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


class Checkpointer:
    def __init__(self, directory: os.PathLike, max_to_keep: int = 2):
        self.directory = pathlib.Path(directory).absolute()
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                                 enable_async_checkpointing=False),
            item_names=("state", "meta"))

    def latest_step(self) -> Optional[int]:
        return self.manager.latest_step()

    def save(self, step: int, state: Any, meta: dict) -> None:
        self.manager.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)))
        self.manager.wait_until_finished()

    def restore(self, step: int, like: Any) -> tuple[Any, dict]:
        """Restores into the structure, shapes and dtypes of `like` (a state or its eval_shape)."""
        abstract = jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype) if hasattr(x, "dtype") else x,
            like)
        try:
            out = self.manager.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()))
        except Exception as e:  # orbax raises many types; name the file and the cause
            raise CheckpointError(
                f"checkpoint {self.directory / str(step)} cannot be restored into this run's "
                f"state ({type(e).__name__}: {str(e).splitlines()[0][:300]}); it is malformed "
                "or was written with a different config") from None
        return out["state"], dict(out["meta"])

    def close(self) -> None:
        self.manager.close()


def load_config_json(path: pathlib.Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path} is unreadable: {e}") from None
