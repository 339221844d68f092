"""Table I presets and the eq. 15 sampler: statistics from many draws."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import noise

TABLE_I = {  # (bias_min, bias_max, std_min, std_max) for position, linear, angular
    "normal": [(0, 0, 0.05, 0.05)] * 3,
    "high": [(0, 2, 0.05, 0.5), (0, 1, 0.05, 0.5), (0, 0.5, 0.05, 0.1)],
    "level0": [(0, 0, 0.05, 0.05)] * 3,
    "level1": [(1.5, 1.5, 0.2, 0.2), (0.5, 0.5, 0.1, 0.1), (0.2, 0.2, 0.07, 0.07)],
    "level2": [(2, 2, 0.5, 0.5), (1, 1, 0.5, 0.5), (0.5, 0.5, 0.1, 0.1)],
}


@pytest.mark.parametrize("name", sorted(TABLE_I))
def test_preset_values(name):
    p = noise.preset(name)
    rows = [p.position, p.linear_velocity, p.angular_velocity]
    for row, ref in zip(rows, TABLE_I[name]):
        assert (row.bias_min, row.bias_max, row.std_min, row.std_max) == pytest.approx(ref)


def test_unknown_preset():
    with pytest.raises(ValueError, match="bogus.*normal, high"):
        noise.preset("bogus")


@pytest.mark.parametrize("name", ["high", "level1", "level2", "normal"])
@pytest.mark.parametrize("random_sign", [True, False])
def test_episode_and_step_statistics(name, random_sign):
    p = noise.preset(name)
    n = 20000
    keys = jax.random.split(jax.random.PRNGKey(1), n)
    episodes = jax.vmap(lambda k: noise.sample_episode_noise(k, p, random_sign))(keys)
    bias, std = np.asarray(episodes.bias), np.asarray(episodes.std)
    lo, hi = p.bias_min, p.bias_max
    mag = np.abs(bias) if random_sign else bias
    np.testing.assert_allclose(mag.mean(0), (lo + hi) / 2, atol=0.02)
    np.testing.assert_allclose(mag.std(0), (hi - lo) / np.sqrt(12), atol=0.02)
    np.testing.assert_allclose(std.mean(0), (p.std_min + p.std_max) / 2, atol=0.01)
    assert np.all(std >= p.std_min - 1e-6) and np.all(std <= p.std_max + 1e-6)
    if random_sign and hi[0] > 0:
        assert 0.45 < (bias[:, :2] > 0).mean() < 0.55  # position sign is random per axis
    assert np.all(bias[:, 2:] >= 0)  # velocity biases keep the printed sign
    # per-step noise: residual after removing the bias has the episode's sigma
    values = jnp.ones((n, 4))
    noisy = jax.vmap(noise.add_noise)(jax.random.split(jax.random.PRNGKey(2), n), values,
                                      episodes)
    z = (np.asarray(noisy) - 1.0 - bias) / np.maximum(std, 1e-9)
    np.testing.assert_allclose(z.mean(0), 0.0, atol=0.03)
    np.testing.assert_allclose(z.std(0), 1.0, atol=0.03)
    # eq. 21 sees the range the bias actually lies in
    blo, bhi = p.bias_range(random_sign)
    np.testing.assert_allclose(((bhi - blo) ** 2 / 12)[:2], bias[:, :2].var(0), rtol=0.05,
                               atol=1e-4)


def test_pixel_noise():
    img = jnp.full((64, 64, 3), 100.0)
    out = np.asarray(noise.add_pixel_noise(jax.random.PRNGKey(0), img, 5.0))
    assert out.dtype == np.uint8
    assert abs(out.mean() - 100) < 0.2 and abs(out.std() - 5.0) < 0.2
    assert np.all(np.asarray(noise.add_pixel_noise(jax.random.PRNGKey(0), img, 0.0)) == 100)


def test_pixel_noise_sampler_is_standard_normal():
    """The Box-Muller sampler behind the pixel noise against SciPy's normal: KS test, moments,
    no correlation between the two halves of a pair or between neighbours; odd sizes work."""
    from scipy import stats

    z = np.asarray(noise.standard_normal_pairs(jax.random.PRNGKey(3), (301, 333))).ravel()
    assert z.shape == (301 * 333,) and np.all(np.isfinite(z))
    assert stats.kstest(z, "norm").pvalue > 1e-3
    assert abs(z.mean()) < 0.01 and abs(z.std() - 1.0) < 0.01
    assert abs(stats.kurtosis(z)) < 0.05
    half = z.size // 2
    assert abs(np.corrcoef(z[:half], z[half:2 * half])[0, 1]) < 0.01  # cos and sin halves
    assert abs(np.corrcoef(z[:-1], z[1:])[0, 1]) < 0.01
    other = np.asarray(noise.standard_normal_pairs(jax.random.PRNGKey(4), (301, 333))).ravel()
    assert abs(np.corrcoef(z, other)[0, 1]) < 0.01


def _np_fmix32(x):
    x = x ^ (x >> np.uint32(16))
    x = x * np.uint32(0x85EBCA6B)
    x = x ^ (x >> np.uint32(13))
    x = x * np.uint32(0xC2B2AE35)
    return x ^ (x >> np.uint32(16))


def test_pixel_hash_matches_an_unsigned_numpy_reference_and_is_a_permutation():
    """The int32 hash is MurmurHash3's finaliser twice in unsigned 32-bit arithmetic (NumPy
    reference here); for a fixed key no two counters share a word."""
    k0, k1 = np.uint32(0xDEADBEEF), np.uint32(0x01234567)
    counter = np.arange(200_000, dtype=np.uint32)
    with np.errstate(over="ignore"):
        want = _np_fmix32(_np_fmix32(counter * np.uint32(0x9E3779B9) + k0) ^ k1)
    got = noise.hash_bits(jnp.int32(k0.view(np.int32)), jnp.int32(k1.view(np.int32)),
                          jnp.asarray(counter.view(np.int32)))
    np.testing.assert_array_equal(np.asarray(got).view(np.uint32), want)
    assert np.unique(want).size == counter.size


def test_pixel_noise_generator_is_standard_normal_and_independent():
    """The counter-based pixel normals against SciPy's normal (KS, moments) and free of
    correlation between channels, neighbouring pixels, consecutive frames' keys and envs."""
    from scipy import stats

    h, w = 128, 160
    pixel = jnp.arange(h * w, dtype=jnp.int32)
    keys = jax.vmap(noise.pixel_noise_key)(jax.random.split(jax.random.PRNGKey(5), 4))
    frames = jax.vmap(lambda k: jnp.stack(noise.pixel_normals(k[0], k[1], pixel), -1))(keys)
    z = np.asarray(frames)  # (4 keys, pixels, 3 channels)
    flat = z.ravel()
    assert np.all(np.isfinite(flat))
    assert stats.kstest(flat, "norm").pvalue > 1e-3
    assert abs(flat.mean()) < 0.01 and abs(flat.std() - 1.0) < 0.01
    assert abs(stats.kurtosis(flat)) < 0.05
    for a, b in ((0, 1), (0, 2), (1, 2)):  # channels of one pixel
        assert abs(np.corrcoef(z[..., a].ravel(), z[..., b].ravel())[0, 1]) < 0.01
    assert abs(np.corrcoef(z[:, :-1].ravel(), z[:, 1:].ravel())[0, 1]) < 0.01  # neighbours
    assert abs(np.corrcoef(z[:, :-w].ravel(), z[:, w:].ravel())[0, 1]) < 0.01  # rows
    for i in range(3):  # frames of other keys, pixel for pixel
        assert abs(np.corrcoef(z[i].ravel(), z[i + 1].ravel())[0, 1]) < 0.01
    # keys that differ in one bit of one word still give unrelated frames
    k = np.asarray(keys[0]).copy()
    k1 = k.copy()
    k1[0] ^= 1
    other = np.asarray(jnp.stack(noise.pixel_normals(k1[0], k1[1], pixel), -1))
    assert abs(np.corrcoef(z[0].ravel(), other.ravel())[0, 1]) < 0.01
    assert np.mean(np.isclose(z[0], other)) < 0.01


def test_add_pixel_noise_rounds_half_up_clips_and_counts_pixels_row_major():
    """Noise-free, the conversion rounds half up and clips; with noise, pixel p of the
    flattened image gets `pixel_normals(key, p)` (what the fused camera's kernel adds)."""
    img = jnp.asarray([[[0.5, 1.49, 254.5], [-3.0, 300.0, 7.5]]], jnp.float32)  # (1, 2, 3)
    np.testing.assert_array_equal(np.asarray(noise.add_pixel_noise(jax.random.PRNGKey(0), img,
                                                                   0.0)),
                                  [[[1, 1, 255], [0, 255, 8]]])
    rng = jax.random.PRNGKey(9)
    frame = jnp.full((3, 4, 3), 100.0)
    out = np.asarray(noise.add_pixel_noise(rng, frame, 3.0)).reshape(-1, 3).astype(np.float64)
    key = noise.pixel_noise_key(rng)
    z = np.stack(noise.pixel_normals(key[0], key[1], jnp.arange(12, dtype=jnp.int32)), -1)
    np.testing.assert_array_equal(out, np.clip(np.floor(100.0 + 3.0 * z + 0.5), 0, 255))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\) RGB images; got shape \(4, 4\)"):
        noise.add_pixel_noise(rng, jnp.zeros((4, 4)), 3.0)


def test_bad_ranges():
    with pytest.raises(ValueError, match="bias_min"):
        noise.NoiseRange(1.0, 0.0, 0.1, 0.1)
    with pytest.raises(ValueError, match="std_min"):
        noise.NoiseRange(0.0, 0.0, -0.1, 0.1)


def test_regime_table_draws_each_regime_from_one_compiled_sampler():
    """The regime is traced data: one jitted sampler serves every preset, and per-episode
    statistics match the preset the index names; the declared model is that preset's."""
    table = noise.RegimeTable(random_sign=True)
    n = 20000
    traces = []  # one entry per trace of the sampler (a compilation)

    def counted(k, r):
        traces.append(1)
        return table.sample(k, r)

    sample = jax.jit(jax.vmap(counted, in_axes=(0, None)))
    keys = jax.random.split(jax.random.PRNGKey(3), n)
    for name in ("normal", "high", "level2"):
        r = noise.regime_index(name)
        episode, model = sample(keys, jnp.int32(r))
        p = noise.preset(name)
        bias, std = np.asarray(episode.bias), np.asarray(episode.std)
        np.testing.assert_allclose(np.abs(bias).mean(0), (p.bias_min + p.bias_max) / 2, atol=0.02)
        np.testing.assert_allclose(std.mean(0), (p.std_min + p.std_max) / 2, atol=0.01)
        lo, hi = p.bias_range(True)
        np.testing.assert_allclose(np.asarray(model.bias_low[0]), lo)
        np.testing.assert_allclose(np.asarray(model.bias_high[0]), hi)
        np.testing.assert_allclose(np.asarray(model.std_low[0]), p.std_min)
        np.testing.assert_allclose(np.asarray(model.std_high[0]), p.std_max)
        assert np.all(np.asarray(model.regime) == r)
        # eq. 21 on the declared interval is the variance of the bias actually applied
        np.testing.assert_allclose(((hi - lo) ** 2 / 12)[:2], bias[:, :2].var(0), rtol=0.05,
                                   atol=1e-4)
    assert len(traces) == 1
    with pytest.raises(ValueError, match="loud"):
        noise.regime_index("loud")
