"""Backend- and algorithm-dependent defaults, and the bfloat16 encoder against the float32 one."""

import jax
import jax.numpy as jnp
import numpy as np

from eirm_jax.config import ALGOS, TrainConfig, resolve
from eirm_jax.networks import Encoder


def test_resolved_defaults():
    for algo in ALGOS:
        cpu, notes = resolve(TrainConfig(algo=algo), "cpu")
        gpu, _ = resolve(TrainConfig(algo=algo), "gpu")
        assert cpu.encoder_dtype == "float32" and gpu.encoder_dtype == "bfloat16"
        assert (cpu.seed_conv, gpu.seed_conv) == ("patches", "unrolled")
        assert (cpu.conv_impl, gpu.conv_impl) == ("patches", "conv")
        assert any("CPU preset" in n for n in notes)
        # only mbpo trains its actor-critic on model rollouts by default
        assert gpu.real_ratio == (0.9 if algo == "mbpo" else 1.0)
    # what the user sets is kept
    c, _ = resolve(TrainConfig(algo="eirm", real_ratio=0.5, encoder_dtype="float32"), "gpu")
    assert (c.real_ratio, c.encoder_dtype) == (0.5, "float32")


def test_bfloat16_encoder_matches_float32():
    image = jax.random.randint(jax.random.PRNGKey(0), (4, 3, 16, 20, 3), 0, 256).astype(jnp.uint8)
    f32 = Encoder((8, 16, 16), 32, jnp.dtype("float32"))
    bf16 = Encoder((8, 16, 16), 32, jnp.dtype("bfloat16"))
    params = f32.init(jax.random.PRNGKey(1), image)
    assert jax.tree.structure(params) == jax.tree.structure(bf16.init(jax.random.PRNGKey(1), image))
    z32, z16 = f32.apply(params, image), bf16.apply(params, image)
    assert z16.dtype == jnp.float32 and z16.shape == (4, 32)
    err = np.abs(np.asarray(z32) - np.asarray(z16))
    assert err.max() < 0.1 and err.mean() < 0.02, err.max()
    g32 = jax.grad(lambda p: jnp.sum(f32.apply(p, image) ** 2))(params)
    g16 = jax.grad(lambda p: jnp.sum(bf16.apply(p, image) ** 2))(params)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(g16))  # float32 gradients
    a, b = (np.concatenate([np.ravel(x) for x in jax.tree.leaves(g)]) for g in (g32, g16))
    assert np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)) > 0.99


def test_the_algorithm_table_is_the_only_place_that_names_algorithms():
    """Outside eirm_jax/algorithms.py no code compares against an algorithm's name: every
    property (world model, PL terms, constraint, shield, data mix) comes from the table."""
    import ast
    import pathlib

    from eirm_jax.algorithms import ALGORITHMS

    root = pathlib.Path(__file__).resolve().parent.parent / "eirm_jax"
    offenders = []
    for f in sorted(root.glob("*.py")):
        if f.name == "algorithms.py":
            continue
        tree = ast.parse(f.read_text())
        docstrings = {id(n.value) for n in ast.walk(tree) if isinstance(n, ast.Expr)
                      and isinstance(n.value, ast.Constant) and isinstance(n.value.value, str)}
        for node in ast.walk(tree):
            if (isinstance(node, ast.Constant) and node.value in ALGORITHMS
                    and id(node) not in docstrings):
                offenders.append(f"{f.name}:{node.lineno} {node.value!r}")
    # the one exception: the default of TrainConfig.algo
    assert offenders == ["config.py:%d 'eirm'" % _default_line()], offenders


def _default_line():
    import inspect

    from eirm_jax import config

    lines = inspect.getsource(config).splitlines()
    return next(i + 1 for i, line in enumerate(lines) if line.strip() == 'algo: str = "eirm"')


def test_algorithm_table_rows():
    from eirm_jax.algorithms import ALGORITHMS, algorithm

    eirm = algorithm("eirm")
    assert (eirm.world_model, eirm.bias_term, eirm.noise_term, eirm.epistemic_term,
            eirm.constraint, eirm.shield_default) == (True, True, True, True, "risk", True)
    assert not algorithm("eirm_wo_nu").noise_term and not algorithm("eirm_wo_eu").epistemic_term
    assert algorithm("sac_lag").constraint == "env_cost" and not algorithm("sac").constrained
    assert algorithm("mbpo").real_ratio == 0.9 and not algorithm("mbpo").constrained
    smbpo = algorithm("smbpo")
    assert smbpo.epistemic_term and not (smbpo.bias_term or smbpo.noise_term)
    assert smbpo.shield_allowed and not smbpo.shield_default
    assert set(ALGORITHMS) == {"sac", "sac_lag", "mbpo", "smbpo", "eirm", "eirm_wo_nu",
                               "eirm_wo_eu"}
    import pytest
    with pytest.raises(ValueError, match="--algo='ppo'"):
        algorithm("ppo")


def test_process_flags_are_refused_in_one_line():
    """--coordinator, --num-processes and --process-id come together and fit each other."""
    import pytest

    from eirm_jax.config import validate

    ok = dict(coordinator="node0:8476", num_processes=2, process_id=1)
    validate(TrainConfig(**ok))
    cases = [(dict(coordinator="node0:8476"), "--num-processes=None"),
             (dict(coordinator="node0:8476", num_processes=2), "--process-id=None"),
             (dict(num_processes=2, process_id=0), "--coordinator=None"),
             (dict(process_id=0), "--coordinator=None"),
             (dict(ok, process_id=2), "--process-id=2 is invalid; allowed: 0 to 1"),
             (dict(ok, process_id=-1), "--process-id=-1"),
             (dict(ok, num_processes=0, process_id=0), "--num-processes=0"),
             (dict(ok, coordinator="node0"), "--coordinator='node0'"),
             (dict(ok, coordinator="node0:http"), "--coordinator='node0:http'"),
             (dict(ok, coordinator=":8476"), "--coordinator=':8476'"),
             (dict(ok, peer_timeout_s=0), "--peer-timeout-s=0"),
             (dict(ok, startup_timeout_s=-5.0), "--startup-timeout-s=-5.0")]
    for fields, message in cases:
        with pytest.raises(ValueError) as e:
            validate(TrainConfig(**fields))
        assert message in str(e.value) and "\n" not in str(e.value), (fields, str(e.value))


def test_bad_convolution_choices_are_refused_in_one_line():
    import pytest

    from eirm_jax.config import CONV_IMPLS, SEED_CONVS, validate

    assert SEED_CONVS == ("unrolled", "patches") and CONV_IMPLS == ("conv", "patches")
    validate(TrainConfig(seeds="0,1", seed_conv="patches", conv_impl="conv"))
    # a config.json written before the fields existed: plain convolutions, seeds unrolled
    old = TrainConfig.from_dict({"scene": "office"})
    assert (old.conv_impl, old.seed_conv) == ("conv", "unrolled")
    with pytest.raises(ValueError, match="--seed-conv='grouped'.*allowed: unrolled, patches"):
        validate(TrainConfig(seeds="0,1", seed_conv="grouped"))
    with pytest.raises(ValueError, match="--conv-impl='fft'.*allowed: conv, patches"):
        validate(TrainConfig(conv_impl="fft"))


def test_range_inputs_join_z_as_sector_minima_and_bad_values_are_refused():
    """--range-inputs K: z gains K features, each the least distance of its K-th of the ring
    over 3 m, capped at 1 (a NumPy reference); K must divide the ring's rays; an agent that
    reads the ring refuses an observation without one; an old config.json reads as 0."""
    import pytest

    from eirm_jax.config import validate
    from eirm_jax.networks import RANGE_SCALE, make_networks

    nets = make_networks((4,), 6, (8,), kernel_size=3, range_sectors=4)
    assert nets.latent_size == 10 and RANGE_SCALE == 3.0
    rng = np.random.default_rng(0)
    ranges = rng.uniform(0.1, 10.0, (2, 5, 16)).astype(np.float32)
    want = np.minimum(ranges.reshape(2, 5, 4, 4).min(-1) / 3.0, 1.0)
    np.testing.assert_allclose(np.asarray(nets.range_features(jnp.asarray(ranges))), want,
                               rtol=1e-6)
    image = jnp.zeros((5, 3, 8, 8, 3), jnp.uint8)
    params = nets.init(jax.random.PRNGKey(0), image, jnp.zeros((5, 8)), 0.1, ranges[0])
    z = nets.encode(params.encoder, image, jnp.asarray(ranges[0]))
    assert z.shape == (5, 10)
    np.testing.assert_allclose(np.asarray(z[:, 6:]), want[0], rtol=1e-6)  # after the camera's
    np.testing.assert_array_equal(np.asarray(z[:, :6]),
                                  np.asarray(nets.replace(range_sectors=0).encode(params.encoder,
                                                                                image)))
    with pytest.raises(ValueError, match="reads 4 rangefinder sectors.*no ranges were given"):
        nets.encode(params.encoder, image)
    with pytest.raises(ValueError, match="range_inputs=4 is invalid for a rangefinder of 6 "
                                         "rays; allowed: a divisor of 6"):
        nets.range_features(jnp.ones((6,)))

    validate(TrainConfig(range_inputs=16))
    assert TrainConfig.from_dict({"scene": "office"}).range_inputs == 0
    for bad in (5, -1, 128, True):
        with pytest.raises(ValueError) as e:
            validate(TrainConfig(range_inputs=bad))
        assert (f"--range-inputs={bad!r} is invalid; allowed: 0 or a divisor of the "
                "rangefinder's 64 rays (1, 2, 4, 8, 16, 32, 64)") in str(e.value)


def test_constraint_epsilon_sets_the_dual_bound_alone_and_bad_values_are_refused():
    import pytest

    from eirm_jax.config import ALGORITHMS, validate

    paper = TrainConfig(algo="eirm")
    assert paper.constraint_epsilon is None and paper.dual_epsilon == paper.epsilon == 0.4
    tight = TrainConfig(algo="eirm", constraint_epsilon=0.05)
    validate(tight)
    assert tight.dual_epsilon == 0.05 and tight.epsilon == 0.4  # the shield keeps epsilon
    assert TrainConfig(algo="eirm", epsilon=0.3).dual_epsilon == 0.3
    with pytest.raises(ValueError, match=r"--constraint-epsilon=1\.5 is invalid.*0 <= value <= 1"):
        validate(TrainConfig(algo="eirm", constraint_epsilon=1.5))
    unconstrained = [a.name for a in ALGORITHMS.values() if not a.constrained]
    assert "sac" in unconstrained
    with pytest.raises(ValueError, match=r"--constraint-epsilon=0\.1 is invalid.*--algo sac"):
        validate(TrainConfig(algo="sac", constraint_epsilon=0.1))


def test_keep_checkpoints_is_a_count_or_zero_for_all():
    import pytest

    from eirm_jax.config import validate
    from eirm_jax.train import RESUMABLE
    from eirm_jax.trainer import RUN_ONLY_FIELDS

    assert TrainConfig().keep_checkpoints == 2
    validate(TrainConfig(keep_checkpoints=0))  # every checkpoint
    assert "keep_checkpoints" in RESUMABLE and "keep_checkpoints" in RUN_ONLY_FIELDS
    with pytest.raises(ValueError, match=r"--keep-checkpoints=-1 is invalid.*an integer >= 0"):
        validate(TrainConfig(keep_checkpoints=-1))


def test_log_var_bounds_are_fixed_by_default_and_learned_in_configs_written_before():
    """Since session 31 the world model's log-variance bounds are fixed (NOTES.md); a
    config.json written before the field existed trained them, and reads back so, so that
    `--resume` of such a run goes on as it began."""
    import dataclasses

    from eirm_jax.config import resolve
    from eirm_jax.trainer import Trainer

    assert TrainConfig().model_learn_log_var_bounds is False
    assert TrainConfig.from_dict({"scene": "office"}).model_learn_log_var_bounds is True
    new = dataclasses.asdict(TrainConfig())
    assert TrainConfig.from_dict(new).model_learn_log_var_bounds is False
    for learn in (False, True):
        cfg, _ = resolve(TrainConfig(algo="eirm", model_learn_log_var_bounds=learn), "cpu")
        assert Trainer(cfg).model.config.learn_log_var_bounds is learn


def test_resume_of_a_run_that_predates_a_field_names_it_with_both_values(tmp_path):
    """A config.json written before `model_learn_log_var_bounds` existed reads as the learned
    bounds that run had, so resuming it without the flag is refused in one line naming the
    field, the stored value and the given one; nothing is trained or written."""
    import dataclasses
    import json

    import pytest

    from eirm_jax.checkpoint import CheckpointError
    from eirm_jax.config import resolve
    from eirm_jax.train import run

    cfg, _ = resolve(TrainConfig(algo="eirm", out=str(tmp_path)), "cpu")
    old = json.loads(cfg.to_json())
    del old["model_learn_log_var_bounds"]
    (tmp_path / "config.json").write_text(json.dumps(old))
    before = sorted(p.name for p in tmp_path.iterdir())
    resumed = dataclasses.replace(cfg, resume=True)  # today's default: fixed bounds
    with pytest.raises(CheckpointError, match=r"model_learn_log_var_bounds \(stored True, "
                                              r"given False\)"):
        run(resumed, log=lambda m: None)
    assert sorted(p.name for p in tmp_path.iterdir()) == before
