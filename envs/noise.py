"""Sensor-noise model of eq. 15 and the presets of Table I.

A noisy reading is s~ = s + b + e with a per-episode bias b ~ U(b_min, b_max) and per-step
Gaussian noise e ~ N(0, sigma^2), where sigma ~ U(sigma_min, sigma_max) is itself drawn once per
episode (SPEC section 4). The four noisy components, in this order, are::

    NOISE_COMPONENTS = ("position_x", "position_y", "linear_velocity", "angular_velocity")

Position bias is drawn per axis as printed and, by default, given a random sign per axis and
episode (a biased odometry drifts in any direction); `random_sign=False` keeps it positive, as the
table prints it. Velocity biases keep the printed sign.

The regime is per-episode data, not configuration: `RegimeTable` stacks every preset into
NumPy constants, and `RegimeTable.sample(rng, regime)` draws an episode's noise for a *traced*
regime index, so one compiled env serves the training regimes (`normal`, `high`) and the test
levels alike. With each episode the localisation source also declares its error model
(`NoiseModel`: the regime's bias and std intervals), as a GNSS receiver's integrity message or a
SLAM covariance does; the integrity monitor's eq. 21 reads the declared interval.

Everything here is pure and jittable; presets are plain frozen dataclasses whose arrays are
NumPy constants, so they can be closed over by jitted code.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

NOISE_COMPONENTS = ("position_x", "position_y", "linear_velocity", "angular_velocity")
# the position's components in NOISE_COMPONENTS order (the same names as the state's fields)
POSITION = slice(NOISE_COMPONENTS.index("position_x"), NOISE_COMPONENTS.index("position_y") + 1)


@dataclasses.dataclass(frozen=True)
class NoiseRange:
    """Bias and standard-deviation ranges of one sensor quantity (one row of Table I)."""

    bias_min: float
    """Lower end of the uniform per-episode bias."""
    bias_max: float
    """Upper end of the uniform per-episode bias."""
    std_min: float
    """Lower end of the uniform per-episode noise standard deviation."""
    std_max: float
    """Upper end of the uniform per-episode noise standard deviation."""

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not np.isfinite(value):
                raise ValueError(f"{field.name}={value!r} must be finite")
        if self.bias_min > self.bias_max:
            raise ValueError(f"bias_min={self.bias_min} exceeds bias_max={self.bias_max}")
        if self.std_min < 0 or self.std_min > self.std_max:
            raise ValueError(
                f"need 0 <= std_min <= std_max, got std_min={self.std_min}, std_max={self.std_max}"
            )


@dataclasses.dataclass(frozen=True)
class NoisePreset:
    """A named noise setting: one `NoiseRange` per sensor quantity."""

    name: str
    position: NoiseRange
    """Position (m), applied to x and y separately."""
    linear_velocity: NoiseRange
    """Forward speed (m/s)."""
    angular_velocity: NoiseRange
    """Yaw rate (rad/s)."""

    def _rows(self) -> tuple[NoiseRange, ...]:
        return (self.position, self.position, self.linear_velocity, self.angular_velocity)

    @property
    def bias_min(self) -> np.ndarray:
        return np.array([r.bias_min for r in self._rows()], np.float32)

    @property
    def bias_max(self) -> np.ndarray:
        return np.array([r.bias_max for r in self._rows()], np.float32)

    @property
    def std_min(self) -> np.ndarray:
        return np.array([r.std_min for r in self._rows()], np.float32)

    @property
    def std_max(self) -> np.ndarray:
        return np.array([r.std_max for r in self._rows()], np.float32)

    def bias_range(self, random_sign: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """The interval eq. 21 must be given so that ||b_max - b_min||^2 / 12 is the variance of
        the bias actually applied, per component.

        Without a random sign that is [b_min, b_max] as printed. With one, the position bias is
        s * U(b_min, b_max), s = +-1, whose variance E[b^2] = (b_min^2 + b_min b_max + b_max^2)/3
        equals that of U(-c, c) with c^2 = b_min^2 + b_min b_max + b_max^2. For the usual b_min = 0
        (the `high` preset) c = b_max and U(-c, c) is exactly the applied distribution; passing
        the printed [0, b_max] instead would understate the bias variance fourfold.
        """
        lo, hi = self.bias_min.copy(), self.bias_max.copy()
        if random_sign:
            a, b = lo[POSITION], hi[POSITION]
            reach = np.sqrt(a * a + a * b + b * b)
            lo[POSITION], hi[POSITION] = -reach, reach
        return lo, hi


def _row(bias, std) -> NoiseRange:
    bias = (bias, bias) if np.isscalar(bias) else bias
    std = (std, std) if np.isscalar(std) else std
    return NoiseRange(float(bias[0]), float(bias[1]), float(std[0]), float(std[1]))


_PRESETS = {
    # Table I. "normal" is also test level 0.
    "normal": NoisePreset("normal", _row(0.0, 0.05), _row(0.0, 0.05), _row(0.0, 0.05)),
    "high": NoisePreset(
        "high", _row((0.0, 2.0), (0.05, 0.5)), _row((0.0, 1.0), (0.05, 0.5)),
        _row((0.0, 0.5), (0.05, 0.1)),
    ),
    "level1": NoisePreset("level1", _row(1.5, 0.2), _row(0.5, 0.1), _row(0.2, 0.07)),
    "level2": NoisePreset("level2", _row(2.0, 0.5), _row(1.0, 0.5), _row(0.5, 0.1)),
    # Noise-free, for tests and for reading a scene's ground truth.
    "none": NoisePreset("none", _row(0.0, 0.0), _row(0.0, 0.0), _row(0.0, 0.0)),
}
_PRESETS["level0"] = dataclasses.replace(_PRESETS["normal"], name="level0")

PRESET_NAMES = tuple(_PRESETS)
TEST_LEVELS = ("level0", "level1", "level2")
REGIMES = PRESET_NAMES  # a regime index i means the preset REGIMES[i]


def regime_index(name: str) -> int:
    """Index of the preset `name` in `REGIMES` (the traced regime of an episode)."""
    preset(name)  # a clear error for an unknown name
    return REGIMES.index(name)


def preset(name: str) -> NoisePreset:
    """The Table I preset `name`: one of normal, high, level0, level1, level2, none."""
    if name not in _PRESETS:
        raise ValueError(f"unknown noise preset {name!r}; choose one of {', '.join(PRESET_NAMES)}")
    return _PRESETS[name]


@struct.dataclass
class EpisodeNoise:
    """The systematic part of the noise, drawn once per episode."""

    bias: jax.Array  # (4,) in NOISE_COMPONENTS order
    std: jax.Array  # (4,)


@struct.dataclass
class NoiseModel:
    """The error model the localisation source declares for an episode: its regime and the
    intervals its bias and noise std lie in (per component, `NOISE_COMPONENTS` order).

    `bias_low`, `bias_high` bound the bias actually applied, sign randomisation included, in
    the form eq. 21 needs (see `NoisePreset.bias_range`): ||bias_high - bias_low||^2 / 12 is the
    variance of the applied bias."""

    regime: jax.Array  # int32 (), index into REGIMES
    bias_low: jax.Array  # (4,)
    bias_high: jax.Array  # (4,)
    std_low: jax.Array  # (4,)
    std_high: jax.Array  # (4,)


def _draw(rng, bias_min, bias_max, std_min, std_max, random_sign: bool) -> EpisodeNoise:
    k_bias, k_std, k_sign = jax.random.split(rng, 3)
    u = jax.random.uniform(k_bias, (4,))
    bias = bias_min + u * (bias_max - bias_min)
    if random_sign:
        sign = jnp.where(jax.random.bernoulli(k_sign, 0.5, (4,)), 1.0, -1.0)
        sign = sign.at[2:].set(1.0)  # velocity biases keep the printed sign
        bias = bias * sign
    v = jax.random.uniform(k_std, (4,))
    std = std_min + v * (std_max - std_min)
    return EpisodeNoise(bias=bias.astype(jnp.float32), std=std.astype(jnp.float32))


def sample_episode_noise(rng: jax.Array, noise: NoisePreset, random_sign: bool = True
                         ) -> EpisodeNoise:
    """Draws b ~ U(b_min, b_max) and sigma ~ U(sigma_min, sigma_max) for one episode (eq. 15)."""
    return _draw(rng, noise.bias_min, noise.bias_max, noise.std_min, noise.std_max, random_sign)


class RegimeTable:
    """Every preset of `REGIMES` stacked as (R, 4) NumPy constants; a regime is then an index
    (traced data) rather than a static choice."""

    def __init__(self, random_sign: bool = True):
        presets = [preset(n) for n in REGIMES]
        self.random_sign = random_sign
        stack = lambda f: np.stack([f(p) for p in presets])  # noqa: E731
        self.bias_min, self.bias_max = stack(lambda p: p.bias_min), stack(lambda p: p.bias_max)
        self.std_min, self.std_max = stack(lambda p: p.std_min), stack(lambda p: p.std_max)
        ranges = [p.bias_range(random_sign) for p in presets]
        self.declared_low = np.stack([r[0] for r in ranges])
        self.declared_high = np.stack([r[1] for r in ranges])

    def model(self, regime) -> NoiseModel:
        """The declared error model of `regime` (an int or a traced int32 index)."""
        r = jnp.asarray(regime, jnp.int32)
        take = lambda x: jnp.asarray(x)[r]  # noqa: E731
        return NoiseModel(regime=r, bias_low=take(self.declared_low),
                          bias_high=take(self.declared_high), std_low=take(self.std_min),
                          std_high=take(self.std_max))

    def sample(self, rng: jax.Array, regime) -> tuple[EpisodeNoise, NoiseModel]:
        """One episode's noise (eq. 15) under `regime`, and the model the source declares."""
        r = jnp.asarray(regime, jnp.int32)
        take = lambda x: jnp.asarray(x)[r]  # noqa: E731
        episode = _draw(rng, take(self.bias_min), take(self.bias_max), take(self.std_min),
                        take(self.std_max), self.random_sign)
        return episode, self.model(r)


def add_noise(rng: jax.Array, values: jax.Array, episode: EpisodeNoise) -> jax.Array:
    """Returns values + b + e with e ~ N(0, sigma^2) drawn afresh (eq. 15). values: (..., 4)."""
    eps = jax.random.normal(rng, values.shape, values.dtype) * episode.std
    return values + episode.bias + eps


def standard_normal_pairs(rng: jax.Array, shape) -> jax.Array:
    """Standard normal float32 samples of `shape` by the Box-Muller transform of two 16-bit
    uniforms per 32 random bits: half the random bits of `jax.random.normal` and no erfinv
    (1.7x faster on CPU for a 128 x 160 x 3 frame, measured). Exactly Gaussian but for the
    16-bit grid of the uniforms, which bounds |z| by 4.7 (a 2.6e-6 tail, beyond what pixel noise
    of std 3 in 0-255 units can show)."""
    size = int(np.prod(shape))
    bits = jax.random.bits(rng, ((size + 1) // 2,), jnp.uint32)
    z1, z2 = _box_muller(jax.lax.bitcast_convert_type(bits, jnp.int32))
    return jnp.concatenate([z1, z2])[:size].reshape(shape)


# ---------------------------------------------------------------- counter-based pixel noise
# The pixel noise's generator: a keyed hash of (key, counter) in 32-bit integer arithmetic,
# elementwise, so the same function runs in XLA and inside the fused camera's Pallas kernel
# (envs.fused_camera), which then adds the noise and writes uint8 colours itself. Per frame only
# the two key words come from threefry (`pixel_noise_key`); every pixel's words are
# fmix32(fmix32(counter * golden + k0) ^ k1), MurmurHash3's 32-bit finaliser twice. For a fixed
# key this is a bijection of the counter (an odd multiplier, additions, xors and fmix32 are all
# invertible mod 2^32), so no two pixels of a frame share a word; different keys give streams
# that are independent to the tests' resolution (tests/test_noise.py). Signed int32 throughout
# (wrapping multiplies, logical shifts), which Triton and XLA treat alike.
_GOLDEN = np.int32(0x9E3779B9 - (1 << 32))
_FMIX1 = np.int32(0x85EBCA6B - (1 << 32))
_FMIX2 = np.int32(0xC2B2AE35 - (1 << 32))


def _fmix32(x):
    srl = jax.lax.shift_right_logical
    x = x ^ srl(x, np.int32(16))
    x = x * _FMIX1
    x = x ^ srl(x, np.int32(13))
    x = x * _FMIX2
    return x ^ srl(x, np.int32(16))


def hash_bits(k0, k1, counter):
    """32 random bits (as int32) for each int32 `counter`, under the key words (k0, k1)."""
    return _fmix32(_fmix32(counter * _GOLDEN + k0) ^ k1)


def _box_muller(bits):
    """Two standard normals from each int32 word: its 16-bit halves as the two uniforms."""
    srl = jax.lax.shift_right_logical
    u1 = (srl(bits, np.int32(16)).astype(jnp.float32) + 0.5) * np.float32(1.0 / 65536)
    u2 = (bits & np.int32(0xFFFF)).astype(jnp.float32) * np.float32(2.0 * np.pi / 65536)
    r = jnp.sqrt(-2.0 * jnp.log(u1))
    return r * jnp.cos(u2), r * jnp.sin(u2)


def pixel_noise_key(rng: jax.Array) -> jax.Array:
    """The two int32 key words of one frame's pixel noise, drawn from the threefry key `rng`."""
    return jax.lax.bitcast_convert_type(jax.random.bits(rng, (2,), jnp.uint32), jnp.int32)


def pixel_normals(k0, k1, pixel):
    """Three standard normals (the R, G, B channels' noise) for each int32 pixel index, from
    the two hashed words 2 p and 2 p + 1 (the second word's sine is not used)."""
    pixel2 = pixel * np.int32(2)
    zr, zg = _box_muller(hash_bits(k0, k1, pixel2))
    zb, _ = _box_muller(hash_bits(k0, k1, pixel2 + np.int32(1)))
    return zr, zg, zb


def quantise(colour):
    """A float colour in 0-255 units to its uint8 value (rounding half up, then clipping), the
    same in XLA and in the fused kernel, as an int32 in [0, 255]."""
    return jnp.clip(jnp.floor(colour + 0.5), 0.0, 255.0).astype(jnp.int32)


def add_pixel_noise(rng: jax.Array, image: jax.Array, std: float) -> jax.Array:
    """Additive Gaussian pixel noise of std `std` (0-255 units) on a float image (..., 3) in
    [0, 255], by the counter-based generator (`pixel_normals`, pixel p of the flattened image
    counting from 0); returns uint8. The fused camera computes the same in its kernel."""
    if image.shape[-1] != 3:
        raise ValueError(f"add_pixel_noise takes (..., 3) RGB images; got shape {image.shape}")
    if std > 0:
        key = pixel_noise_key(rng)
        pixel = jnp.arange(int(np.prod(image.shape[:-1])), dtype=jnp.int32).reshape(
            image.shape[:-1])
        z = jnp.stack(pixel_normals(key[0], key[1], pixel), -1)
        image = image + np.float32(std) * z.astype(image.dtype)
    return quantise(image).astype(jnp.uint8)
