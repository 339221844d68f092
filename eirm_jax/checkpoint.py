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

Damage. Long runs on shared machines get cut off, and files get truncated or lost afterwards
(a full disk, a copy that stopped). Once a checkpoint is complete, process 0 writes FILES into
its directory: every file of the checkpoint and its size. `restore` first checks that every
file is there with its size (a checkpoint without FILES, written before there was one, must
still have its METADATA files) and refuses a damaged one with a one-line `DamagedCheckpoint`
naming the step and the file; `restore_latest`, the resumption, then moves it aside (to
`<step>.damaged`) and falls back to the newest intact one, saying so. The check reads sizes
only: contents changed in place are found by orbax's own reads (the zstd checksums of its
chunks) and refused as unreadable.

Several processes (eirm_jax.distributed): every process calls `save` and `restore` (orbax writes
and reads each process's own shards, into one directory every process can reach); each array is
restored straight into the sharding of the template's, since no process can hold another's
shards. Process 0 alone writes FILES and judges which checkpoint is intact, and tells the others.
"""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any, Optional

import jax
import numpy as np
import orbax.checkpoint as ocp


FILES = "files.json"  # written last: every file of a complete checkpoint and its size
METADATA = ("_CHECKPOINT_METADATA", "meta/metadata", "state/_METADATA")  # orbax's and the run's


class CheckpointError(RuntimeError):
    """A checkpoint cannot be read or does not fit the run that asks for it."""


class DamagedCheckpoint(CheckpointError):
    """A checkpoint whose files are missing, cut short or unreadable."""


def write_text_atomic(path: pathlib.Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


class Checkpointer:
    def __init__(self, directory: os.PathLike, max_to_keep: Optional[int] = 2):
        """`max_to_keep`: the newest checkpoints kept when one is saved (None: every one)."""
        self.directory = pathlib.Path(directory).absolute()
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                                 enable_async_checkpointing=False),
            # the PyTree handler (the standard one's own format) can read a subset: `only`
            item_handlers={"state": ocp.PyTreeCheckpointHandler(),
                           "meta": ocp.JsonCheckpointHandler()})

    def latest_step(self) -> Optional[int]:
        return self.manager.latest_step()

    def step_dir(self, step: int) -> pathlib.Path:
        return self.directory / str(step)

    def save(self, step: int, state: Any, meta: dict, skip: tuple[str, ...] = ()) -> None:
        """Writes `state` (less the leaves whose path starts with one of `skip`) and `meta`."""
        packed = {k: v for k, v in _pack(state).items() if not k.startswith(tuple(skip))}
        meta = dict(meta, skipped=list(skip))
        self.manager.save(step, args=ocp.args.Composite(
            state=ocp.args.PyTreeSave(packed), meta=ocp.args.JsonSave(meta)))
        self.manager.wait_until_finished()  # every process's shards are written and renamed
        if jax.process_index() == 0:
            d = self.step_dir(step)
            files = {str(f.relative_to(d)): f.stat().st_size for f in sorted(d.rglob("*"))
                     if f.is_file() and f.name != FILES}
            write_text_atomic(d / FILES, json.dumps({"files": files}, indent=0))

    def verify(self, step: int) -> None:
        """Raises `DamagedCheckpoint` unless every file of checkpoint `step` is there with the
        size it was written with."""
        d = self.step_dir(step)
        where = f"checkpoint step {step} in {self.directory} is damaged"
        try:
            files = json.loads((d / FILES).read_text())["files"]
        except FileNotFoundError:
            # written before checkpoints had a record (or cut off just before it): the metadata
            # must be there, and orbax's reads check the rest
            files = {name: None for name in METADATA}
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise DamagedCheckpoint(f"{where}: its {FILES} is unreadable "
                                    f"({type(e).__name__})") from None
        for name, size in files.items():
            f = d / name
            if not f.is_file():
                raise DamagedCheckpoint(f"{where}: {name} is missing")
            if size is not None and f.stat().st_size != size:
                raise DamagedCheckpoint(f"{where}: {name} has {f.stat().st_size} of the "
                                        f"{size} bytes written")

    def restore(self, step: int, like: Any, need_all: bool = False,
                only: Optional[tuple[str, ...]] = None) -> tuple[Any, dict]:
        """Restores into the structure, shapes, dtypes and shardings of `like` (a state or its
        eval_shape). Leaves the checkpoint skipped keep `like`'s values, unless `need_all`
        refuses them. `only` (leaf path prefixes, e.g. `(".params",)`) reads just those leaves;
        every other leaf keeps `like`'s value (an evaluation reads no replay buffer)."""
        self.verify(step)
        where = f"checkpoint step {step} in {self.directory}"
        try:
            meta = self.manager.restore(step, args=ocp.args.Composite(
                meta=ocp.args.JsonRestore()))["meta"]
        except Exception as e:
            raise DamagedCheckpoint(f"{where} is damaged: its metadata is unreadable "
                                    f"({type(e).__name__})") from None
        skipped = tuple(meta.get("skipped", ()))
        if need_all and skipped:
            raise CheckpointError(
                f"{where} was written without {list(skipped)} "
                "(--checkpoint-buffers False): it can be evaluated, not resumed")
        template = {k: v for k, v in _pack(like).items() if not k.startswith(skipped)}
        if only is not None:
            template = {k: v for k, v in template.items() if _under(k, only)}
            if not template:
                raise CheckpointError(f"{where}: the state to restore holds no leaf under "
                                      f"{list(only)}")
        try:
            stored = dict(self.manager.item_metadata(step)["state"].items())  # key: ArrayMetadata
        except Exception as e:
            raise DamagedCheckpoint(f"{where} is damaged: its array metadata is unreadable "
                                    f"({type(e).__name__})") from None
        missing = sorted(set(template) - set(stored))
        wrong = [f"{k}: stored {tuple(stored[k].shape)} {stored[k].dtype}, expected "
                 f"{np.shape(x)} {x.dtype}" for k, x in template.items() if k in stored
                 and (tuple(stored[k].shape) != np.shape(x) or stored[k].dtype != x.dtype)]
        if missing or wrong:
            raise CheckpointError(
                f"{where} does not fit this run's state ("
                + (f"missing {missing[:3]}" if missing else wrong[0]) + "): it was written with "
                "a different config")
        abstract = {k: jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=_sharding(x))
                    for k, x in template.items()}
        try:
            with _quiet_orbax():
                out = self.manager.restore(step, args=ocp.args.Composite(
                    state=ocp.args.PyTreeRestore(
                        abstract, restore_args=ocp.checkpoint_utils.construct_restore_args(
                            abstract), partial_restore=only is not None),
                    meta=ocp.args.JsonRestore()))
        except Exception as e:  # orbax raises many types; name the step and the cause
            cause = str(e).splitlines()[0].split(" See full TensorStore details")[0][:300]
            raise DamagedCheckpoint(f"{where} is damaged: its contents are unreadable "
                                    f"({type(e).__name__}: {cause})") from None
        packed = out["state"]
        # an array restored without a sharding goes where the template's is: orbax attaches a
        # placement of its own, and the jitted chunk would see a new signature and compile again
        placed = {k: v if abstract[k].sharding is not None else _place(np.asarray(v), template[k])
                  for k, v in packed.items()}
        return _unpack(like, placed), dict(out["meta"])

    def restore_latest(self, like: Any, need_all: bool = False, log=print
                       ) -> tuple[Any, dict, int]:
        """Restores the newest intact checkpoint: damaged newer ones are moved aside (to
        `<step>.damaged`) with a message each. Returns the state, its metadata and the step.

        With several processes, process 0 judges the files and every process restores what it
        chose; contents found unreadable only while reading (which may happen on one process
        alone, while the others wait in orbax's barrier) end the run instead, with the
        checkpoint moved aside so that the next --resume falls back."""
        fell_back = False
        while True:
            chosen, damaged = self._newest_intact(log)
            fell_back = fell_back or damaged
            if chosen < 0:
                raise CheckpointError(f"--resume: no intact checkpoint in {self.directory}"
                                      + (" (each one was damaged)" if fell_back else ""))
            if fell_back:
                log(f"resuming from checkpoint step {chosen}, the newest intact one")
            try:
                state, meta = self.restore(chosen, like, need_all)
            except DamagedCheckpoint as e:
                aside = self._set_aside(chosen)
                self.manager.reload()
                if jax.process_count() > 1:
                    raise DamagedCheckpoint(f"{e}; moved it to {aside}: --resume again falls "
                                            "back to an older one") from None
                log(f"{e}; moved it to {aside}")
                fell_back = True
                continue
            return state, meta, chosen

    def _newest_intact(self, log) -> tuple[int, bool]:
        """Process 0 checks the steps newest first and moves the damaged ones aside; returns
        (the newest intact step or -1, whether any was damaged) on every process."""
        chosen, damaged = -1, False
        if jax.process_index() == 0:
            for step in sorted(self.manager.all_steps(), reverse=True):
                try:
                    self.verify(step)
                except DamagedCheckpoint as e:
                    log(f"{e}; moved it to {self._set_aside(step)}")
                    damaged = True
                    continue
                chosen = step
                break
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            chosen, damaged = (int(v) for v in multihost_utils.broadcast_one_to_all(
                np.array([chosen, damaged], np.int32)))
            multihost_utils.sync_global_devices("eirm_jax: checkpoints judged")
        if damaged:
            self.manager.reload()  # the steps moved aside leave its list
        return chosen, bool(damaged)

    def _set_aside(self, step: int) -> str:
        """Moves a damaged step's directory to `<step>.damaged` (kept for a look, ignored by
        orbax); returns the new name."""
        d = self.step_dir(step)
        aside, n = d.with_name(d.name + ".damaged"), 1
        while aside.exists():
            n += 1
            aside = d.with_name(f"{d.name}.damaged{n}")
        try:
            d.rename(aside)
        except FileNotFoundError:  # another process moved it first
            pass
        return aside.name

    def close(self) -> None:
        self.manager.close()


def _sharding(x):
    """The sharding to restore `x`'s leaf into: its own where it is committed to one (always
    in a multi-process run, where every leaf is a global array), else None."""
    committed = getattr(x, "committed", getattr(x, "_committed", False))
    return x.sharding if committed and hasattr(x, "sharding") else None


class _quiet_orbax:
    """Drops the "Exception ignored in <coroutine ...>" reports orbax's unfinished reads print
    when one read fails: the failure itself is raised (and reported in one line)."""

    def __enter__(self):
        import sys

        self.hook = sys.unraisablehook
        sys.unraisablehook = lambda unraisable: None

    def __exit__(self, *exc):
        import gc
        import sys

        gc.collect()  # the abandoned coroutines are reported when collected
        sys.unraisablehook = self.hook


def _under(key: str, prefixes: tuple[str, ...]) -> bool:
    """Whether the leaf path `key` (a `keystr`) lies under one of `prefixes`."""
    return any(key == p or key.startswith(p + ".") or key.startswith(p + "[")
               for p in prefixes)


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
