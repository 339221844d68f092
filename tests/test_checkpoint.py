"""Checkpoints that survive damage (issue 13): a checkpoint with a truncated, missing or changed
array file, or without its metadata, is refused in one line naming the step; resuming falls
back to the newest intact one, says so, and moves the damaged one aside. A checkpoint of another
config is refused without a fallback."""

import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eirm_jax.checkpoint import FILES, CheckpointError, Checkpointer, DamagedCheckpoint, _under


def _state(scale):
    # a jitted output, as the trainer's state is: committed to its device
    return jax.jit(lambda s: jax.tree.map(lambda x: x * s, {
        "params": jnp.arange(3000, dtype=jnp.float32), "buffer": {"frames": jnp.ones((40, 50),
                                                                                     jnp.int32)},
        "empty": jnp.zeros((0, 3))}))(scale)


def _biggest(step_dir):
    return max((f for f in (step_dir / "state").rglob("*") if f.is_file()),
               key=lambda f: f.stat().st_size)


def _truncate(d):
    f = _biggest(d)
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])


def _overwrite(d):  # same size, other bytes: found only by reading (orbax's checksums)
    f = _biggest(d)
    f.write_bytes(bytes(f.stat().st_size))


DAMAGE = {
    "truncated array file": (_truncate, "bytes written"),
    "missing array file": (lambda d: _biggest(d).unlink(), "is missing"),
    "overwritten array file": (_overwrite, "contents are unreadable"),
    "no orbax metadata": (lambda d: (d / "_CHECKPOINT_METADATA").unlink(), "_CHECKPOINT_METADATA"),
    "no array metadata": (lambda d: (d / "state" / "_METADATA").unlink(), "_METADATA is missing"),
    "no run metadata": (lambda d: shutil.rmtree(d / "meta"), "meta/"),
    # without the file record (a checkpoint of before), the metadata is still required
    "no record, no metadata": (lambda d: [(d / FILES).unlink(), shutil.rmtree(d / "meta")],
                               "meta/metadata is missing"),
}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("written")
    ck = Checkpointer(root)
    for step in (1, 2):
        ck.save(step, _state(float(step)), {"chunk": step})
    ck.close()
    return root


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_damaged_checkpoint_is_refused_and_resume_falls_back(written, tmp_path, damage, capfd):
    root = tmp_path / "checkpoints"
    shutil.copytree(written, root)
    harm, says = DAMAGE[damage]
    harm(root / "2")
    like = _state(0.0)
    ck = Checkpointer(root)
    capfd.readouterr()
    with pytest.raises(DamagedCheckpoint) as e:
        ck.restore(2, like)
    message = str(e.value)
    assert message.startswith(f"checkpoint step 2 in {root} is damaged") and says in message
    assert "\n" not in message
    logged = []
    state, meta, step = ck.restore_latest(like, need_all=True, log=logged.append)
    assert (step, meta["chunk"]) == (1, 1)
    assert np.array_equal(state["params"], np.arange(3000) * 1.0)
    assert state["params"].sharding == like["params"].sharding
    assert len(logged) == 2 and logged[0].startswith("checkpoint step 2") and \
        logged[0].endswith("moved it to 2.damaged"), logged
    assert logged[1] == "resuming from checkpoint step 1, the newest intact one"
    assert ck.manager.all_steps() == [1] and (root / "2.damaged").is_dir()
    assert "Exception ignored" not in capfd.readouterr().err  # orbax's leftovers stay quiet
    ck.save(2, _state(5.0), {"chunk": 2})  # the run goes on where the damaged one was
    assert ck.restore_latest(like, log=logged.append)[2] == 2
    ck.close()


def test_intact_checkpoint_restores_without_a_message(written, tmp_path):
    root = tmp_path / "checkpoints"
    shutil.copytree(written, root)
    (root / "2" / FILES).unlink()  # as written before checkpoints had a record: still restored
    logged = []
    state, meta, step = Checkpointer(root).restore_latest(_state(0.0), log=logged.append)
    assert (step, logged) == (2, [])
    assert np.array_equal(state["buffer"]["frames"], np.full((40, 50), 2))


def test_no_intact_checkpoint_and_other_configs_are_refused(written, tmp_path):
    root = tmp_path / "checkpoints"
    shutil.copytree(written, root)
    for step in (1, 2):
        _truncate(root / str(step))
    with pytest.raises(CheckpointError, match=r"no intact checkpoint in .*\(each one was dama"):
        Checkpointer(root).restore_latest(_state(0.0), log=lambda m: None)
    # another config's state: refused as such, not taken for damage and not skipped
    other = dict(_state(0.0), params=jnp.zeros(7))
    ck = Checkpointer(written)
    with pytest.raises(CheckpointError) as e:
        ck.restore_latest(other, log=lambda m: None)
    assert not isinstance(e.value, DamagedCheckpoint)
    assert "checkpoint step 2" in str(e.value) and "different config" in str(e.value)
    assert ck.manager.all_steps() == [1, 2]


def test_only_reads_the_leaves_named_and_leaves_the_rest_to_the_template(written):
    """An evaluation's restore (`only`, leaf path prefixes as `jax.tree_util.keystr` writes
    them): the leaves under the prefixes named are read, every other leaf is the template's own
    (here its eval_shape); a leaf named that the checkpoint lacks, or prefixes that name nothing,
    are refused."""
    like = jax.eval_shape(lambda: {**_state(0.0), "params_extra": jnp.zeros(2)})
    assert _under("['params']", ("['params']",)) and _under(".a.b['c']", (".a.b",))
    assert not _under("['params_extra']", ("['params']",)) and not _under(".ab", (".a",))
    ck = Checkpointer(written)
    try:
        state, meta = ck.restore(2, {k: v for k, v in like.items() if k != "params_extra"},
                                 only=("['params']",))
        assert meta["chunk"] == 2
        np.testing.assert_array_equal(np.asarray(state["params"]), 2.0 * np.arange(3000))
        assert state["buffer"]["frames"] is like["buffer"]["frames"]  # not read
        assert isinstance(state["buffer"]["frames"], jax.ShapeDtypeStruct)
        with pytest.raises(CheckpointError, match=r"does not fit .*params_extra"):
            ck.restore(2, like, only=("['params_extra']",))  # named, and not in the checkpoint
        with pytest.raises(CheckpointError, match=r"holds no leaf under \["):
            ck.restore(2, like, only=("['moon']",))
    finally:
        ck.close()


def test_a_checkpoint_of_the_standard_handler_still_restores(tmp_path):
    """Checkpoints written before session 26 (orbax's StandardSave, no file record) restore
    whole, and in part, through today's PyTree handler."""
    import orbax.checkpoint as ocp

    from eirm_jax.checkpoint import _pack

    old = ocp.CheckpointManager(tmp_path, item_handlers={
        "state": ocp.StandardCheckpointHandler(), "meta": ocp.JsonCheckpointHandler()})
    old.save(4, args=ocp.args.Composite(state=ocp.args.StandardSave(_pack(_state(3.0))),
                                        meta=ocp.args.JsonSave({"chunk": 4, "skipped": []})))
    old.wait_until_finished()
    old.close()
    ck = Checkpointer(tmp_path)
    try:
        state, meta = ck.restore(4, _state(0.0))
        assert meta["chunk"] == 4
        np.testing.assert_array_equal(np.asarray(state["params"]), 3.0 * np.arange(3000))
        np.testing.assert_array_equal(np.asarray(state["buffer"]["frames"]), 3)
        part, _ = ck.restore(4, jax.eval_shape(lambda: _state(0.0)), only=("['params']",))
        np.testing.assert_array_equal(np.asarray(part["params"]), 3.0 * np.arange(3000))
    finally:
        ck.close()
