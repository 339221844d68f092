"""Checkpoints of the whole training state (orbax), written atomically.

Orbax writes each checkpoint into a temporary directory and renames it into place once complete,
so a run killed mid-write leaves the previous checkpoint as the latest one; `latest_step` only
ever sees finished checkpoints. The resolved config is saved as JSON beside them.

The state is stored as a flat dict keyed by each leaf's path. Orbax cannot store zero-size
arrays (MJX's Data has several, e.g. `act` for a model without activations); those carry no
values and are taken from the restoring run's own template.

`save(..., skip=prefixes)` leaves out the leaves under those paths (the replay buffers, which at
the paper's scale are gigabytes) and records them in the checkpoint's metadata: such a
checkpoint restores everything else (an evaluation needs only the parameters) and
`restore(..., need_all=True)`, a resumption, refuses it.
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

    def save(self, step: int, state: Any, meta: dict, skip: tuple[str, ...] = ()) -> None:
        """Writes `state` (less the leaves whose path starts with one of `skip`) and `meta`."""
        packed = {k: v for k, v in _pack(state).items() if not k.startswith(tuple(skip))}
        meta = dict(meta, skipped=list(skip))
        self.manager.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(packed), meta=ocp.args.JsonSave(meta)))
        self.manager.wait_until_finished()

    def restore(self, step: int, like: Any, need_all: bool = False) -> tuple[Any, dict]:
        """Restores into the structure, shapes and dtypes of `like` (a state or its eval_shape).
        Leaves the checkpoint skipped keep `like`'s values, unless `need_all` refuses them."""
        try:
            meta = self.manager.restore(step, args=ocp.args.Composite(
                meta=ocp.args.JsonRestore()))["meta"]
        except Exception as e:
            raise CheckpointError(f"checkpoint {self.directory / str(step)} has no readable "
                                  f"metadata ({type(e).__name__}); it is malformed") from None
        skipped = tuple(meta.get("skipped", ()))
        if need_all and skipped:
            raise CheckpointError(
                f"checkpoint {self.directory / str(step)} was written without {list(skipped)} "
                "(--checkpoint-buffers False): it can be evaluated, not resumed")
        template = {k: v for k, v in _pack(like).items() if not k.startswith(skipped)}
        abstract = {k: jax.ShapeDtypeStruct(np.shape(x), x.dtype) for k, x in template.items()}
        try:
            out = self.manager.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()))
            packed = out["state"]
            missing = sorted(set(template) - set(packed))
            if missing:
                raise KeyError(f"missing {missing[:3]}")
            for k, x in template.items():
                if np.shape(packed[k]) != np.shape(x) or packed[k].dtype != x.dtype:
                    raise ValueError(f"{k}: stored {np.shape(packed[k])} {packed[k].dtype}, "
                                     f"expected {np.shape(x)} {x.dtype}")
        except Exception as e:  # orbax raises many types; name the file and the cause
            raise CheckpointError(
                f"checkpoint {self.directory / str(step)} cannot be restored into this run's "
                f"state ({type(e).__name__}: {str(e).splitlines()[0][:300]}); it is malformed "
                "or was written with a different config") from None
        # put every array where the template's is: orbax attaches a sharding of its own, and the
        # jitted chunk would see a new input signature and compile again
        placed = {k: _place(np.asarray(v), template[k]) for k, v in packed.items()}
        return _unpack(like, placed), dict(out["meta"])

    def close(self) -> None:
        self.manager.close()


def _place(value: np.ndarray, like):
    """`value` on the device the way `like` is: committed to its sharding, or uncommitted."""
    committed = getattr(like, "committed", getattr(like, "_committed", False))
    if committed and hasattr(like, "sharding"):
        return jax.device_put(value, like.sharding)
    return jax.device_put(value)


def _leaves(tree):
    return jax.tree_util.tree_flatten_with_path(tree)


def _pack(tree) -> dict:
    return {jax.tree_util.keystr(path): leaf for path, leaf in _leaves(tree)[0]
            if np.size(leaf) > 0}


def _unpack(like, packed: dict):
    flat, treedef = _leaves(like)
    leaves = []
    for path, leaf in flat:
        key = jax.tree_util.keystr(path)
        leaves.append(packed[key] if key in packed else leaf)
    return jax.tree_util.tree_unflatten(treedef, leaves)


def load_config_json(path: pathlib.Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path} is unreadable: {e}") from None
