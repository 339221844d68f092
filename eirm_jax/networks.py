"""Approximators of the agent (Table II): conv encoder, squashed-Gaussian actor, twin reward
critics and a cost critic (the three critics as one ensemble MLP).

Encoder: three 5x5 convolutions, stride 2, padding 2, with [32, 64, 128] filters and leaky ReLU
on the three stacked RGB frames (as 9 channels), flattened ([20, 16, 128] at 128 x 160), then a
linear projection with layer norm and tanh to the visual latent z (eq. 4). The heads take z
joined with the goal features (Table II's "flattened features" include them) and run the FC
layers [512, 256] with leaky ReLU.

How the encoder learns: from the critic losses only (reward and cost critics), never from the
actor, whose input is stop_gradient(z); the target critics use an EMA copy of the encoder. This
is the SAC-AE / DrQ arrangement (Yarats et al. 2021): letting the actor's gradient into a shared
encoder destabilises pixel-based SAC, and the critic's TD signal is the one that shapes useful
features. The world model also reads stop_gradient(z).

Actor output: tanh-squashed Gaussian on both action dimensions (distrax). The env maps the first
to v = (a + 1) / 2 * 1.2, i.e. a sigmoid of twice the pre-activation, so this is Table II's
"Sigmoid + Tanh" output with an exact log-density.
"""

from __future__ import annotations

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct
from jax.custom_batching import custom_vmap

from eirm_jax import config

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def _conv_params(module: nn.Module, cin: int):
    """nn.Conv's parameters, declared in `module` (a compact one with `kernel_size` and
    `features`): "kernel" (k, k, C_in, C_out) lecun-normal and "bias" zeros, float32."""
    k = module.kernel_size
    kernel = module.param("kernel", nn.initializers.lecun_normal(), (k, k, cin, module.features),
                          jnp.float32)
    bias = module.param("bias", nn.initializers.zeros_init(), (module.features,), jnp.float32)
    return kernel, bias


class PatchConv(nn.Module):
    """`nn.Conv(features, (k, k), strides=(s, s), padding=k // 2)` computed as its patches
    (`lax.conv_general_dilated_patches`, which holds no parameters) times the kernel as one
    matmul: the same parameters ("kernel" (k, k, C_in, C_out) and "bias", initialised as
    nn.Conv's) and the same function. Under a vmap over parameter sets (seeds) the matmul
    batches as one batched GEMM and the patches fold into the batch, where a batched kernel
    makes JAX's rule for `nn.Conv` a grouped convolution (`unrolled_under_vmap`)."""

    features: int
    kernel_size: int
    stride: int = 2
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k, pad, cin = self.kernel_size, self.kernel_size // 2, x.shape[-1]
        kernel, bias = _conv_params(self, cin)
        x, kernel, bias = (a.astype(self.dtype) for a in (x, kernel, bias))
        # (N, H', W', C_in * k * k), the feature axis ordered (C_in, kh, kw); a copy, so the
        # highest precision keeps float32 inputs exact (TF32 would round them)
        patches = jax.lax.conv_general_dilated_patches(
            x, (k, k), (self.stride, self.stride), ((pad, pad), (pad, pad)),
            dimension_numbers=("NHWC", "OIHW", "NHWC"), precision=jax.lax.Precision.HIGHEST)
        weights = jnp.transpose(kernel, (2, 0, 1, 3)).reshape(cin * k * k, self.features)
        return patches @ weights + bias


class ChannelPaddedConv(nn.Module):
    """`nn.Conv(features, (k, k), strides=(s, s), padding=k // 2, dtype=dtype)` with the same
    parameters ("kernel" (k, k, C_in, C_out), "bias", initialised as nn.Conv's) and the same
    function, its input channels zero-padded to a multiple of `multiple` (and the kernel's with
    zeros to match) before the convolution. Half-precision tensor-core convolutions want
    C_in % 8 == 0: given the encoder's 9 channels (3 stacked RGB frames), cuDNN pads them itself
    in a kernel of its own, once per convolution of the update (15 % of an update at batch 1,024
    on an H200, session 32); padded here, the zeros are written by the fusion that makes the
    input and no such pass runs. The padded channels add exact zeros."""

    features: int
    kernel_size: int
    stride: int = 2
    dtype: jnp.dtype = jnp.float32
    multiple: int = 8

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        pad, cin = self.kernel_size // 2, x.shape[-1]
        kernel, bias = _conv_params(self, cin)
        extra = -cin % self.multiple
        x = jnp.pad(x.astype(self.dtype), ((0, 0), (0, 0), (0, 0), (0, extra)))
        kernel = jnp.pad(kernel.astype(self.dtype), ((0, 0), (0, 0), (0, extra), (0, 0)))
        y = jax.lax.conv_general_dilated(x, kernel, (self.stride, self.stride),
                                         ((pad, pad), (pad, pad)),
                                         dimension_numbers=("NHWC", "HWIO", "NHWC"))
        return y + bias.astype(self.dtype)


# Encoder's first convolution pads its input channels to this multiple in half precision
# (`ChannelPaddedConv`); 1 turns the padding off (experiments/bench_augment.py compares both)
HALF_PRECISION_CHANNEL_MULTIPLE = 8


SEED_CONVS = ("none", *config.SEED_CONVS)  # Networks.seed_conv; none: one seed's program
RANGE_SCALE = 3.0  # m: a rangefinder sector's feature is min(distance / RANGE_SCALE, 1)


class Encoder(nn.Module):
    channels: tuple[int, ...]
    latent_size: int
    dtype: jnp.dtype = jnp.float32  # compute dtype of the convs and the projection
    kernel_size: int = 5  # Table II: 5 x 5
    conv_impl: str = "conv"  # CONV_IMPLS (config.py): nn.Conv, or PatchConv (the same parameters)

    @nn.compact
    def __call__(self, image: jax.Array) -> jax.Array:
        """image: uint8 (..., 3, H, W, 3), three frames oldest first -> z (..., latent)."""
        if self.conv_impl not in config.CONV_IMPLS:
            raise ValueError(f"Encoder.conv_impl={self.conv_impl!r} is invalid; allowed: "
                             + ", ".join(config.CONV_IMPLS))
        lead = image.shape[:-4]
        x = frames_as_channels(image, self.dtype)
        k = self.kernel_size
        multiple = HALF_PRECISION_CHANNEL_MULTIPLE
        for i, ch in enumerate(self.channels):
            name = f"Conv_{i}"  # nn.Conv's own name in this loop, for every implementation
            if self.conv_impl != "conv":
                conv = PatchConv(ch, k, 2, self.dtype, name=name)
            elif (jnp.dtype(self.dtype).itemsize == 2 and multiple > 1
                  and x.shape[-1] % multiple):
                conv = ChannelPaddedConv(ch, k, 2, self.dtype, multiple, name=name)
            else:
                conv = nn.Conv(ch, (k, k), strides=(2, 2), padding=k // 2, dtype=self.dtype,
                               name=name)
            x = nn.leaky_relu(conv(x))
        x = x.reshape((x.shape[0], -1))
        x = nn.Dense(self.latent_size, dtype=self.dtype)(x).astype(jnp.float32)
        z = nn.tanh(nn.LayerNorm()(x))
        return z.reshape(lead + (self.latent_size,))


def frames_as_channels(image: jax.Array, dtype) -> jax.Array:
    """The encoder's input: uint8 (..., F, H, W, C) frames -> (N, H, W, F * C) in `dtype`,
    scaled to [0, 1], the frames as channels (oldest first)."""
    f, h, w, c = image.shape[-4:]
    x = image.reshape((-1, f, h, w, c)).astype(dtype) / 255.0
    return jnp.moveaxis(x, 1, 3).reshape((-1, h, w, f * c))


class MLP(nn.Module):
    hidden_sizes: tuple[int, ...]
    out_size: int

    @nn.compact
    def __call__(self, x):
        for width in self.hidden_sizes:
            x = nn.leaky_relu(nn.Dense(width)(x))
        return nn.Dense(self.out_size)(x)


class Actor(nn.Module):
    hidden_sizes: tuple[int, ...]
    action_size: int

    @nn.compact
    def __call__(self, features):
        out = MLP(self.hidden_sizes, 2 * self.action_size)(features)
        mean, log_std = jnp.split(out, 2, axis=-1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (jnp.tanh(log_std) + 1)
        return mean, log_std


class CriticEnsemble(nn.Module):
    """The reward twins (clipped double Q) and the cost critic as one ensemble MLP of
    `members` = 3 heads on the same input: outputs (3, ...) = (Q_1, Q_2, Q_c).

    Each layer is one (members, in, out) kernel, so every layer of the three critics is a single
    batched matmul and the three are differentiated, updated by Adam and averaged into their
    targets as one array each (issue 12: fewer, larger kernels per update). The members stay
    independent functions: member m's output reads only member m's weights. `apply_members`
    applies some members alone (the shield reads the twin pair only)."""

    hidden_sizes: tuple[int, ...]
    members: int = 3

    @nn.compact
    def __call__(self, features, action):
        x = jnp.concatenate([features, action], -1)
        kernel_init = nn.initializers.lecun_normal(batch_axis=(0,))  # nn.Dense's, per member
        sizes = (*self.hidden_sizes, 1)
        for i, width in enumerate(sizes):
            kernel = self.param(f"kernel_{i}", kernel_init, (self.members, x.shape[-1], width))
            bias = self.param(f"bias_{i}", nn.initializers.zeros_init(), (self.members, width))
            # the first layer's input is shared by the members; later ones are per member
            x = jnp.einsum("...i,mio->m...o" if i == 0 else "m...i,mio->m...o", x, kernel)
            x = x + bias.reshape(bias.shape[:1] + (1,) * (x.ndim - 2) + bias.shape[1:])
            if i < len(sizes) - 1:
                x = nn.leaky_relu(x)
        return x[..., 0]


REWARD_MEMBERS = slice(0, 2)  # CriticEnsemble's reward twins
COST_MEMBER = 2  # and its cost critic


def apply_members(critic: CriticEnsemble, critic_params, index, features, action):
    """Some members of a CriticEnsemble alone (index: a slice, or an int kept as an axis of one):
    their parameters sliced out and applied by the same ensemble of that many members."""
    index = slice(index, index + 1) if isinstance(index, int) else index
    sub = jax.tree.map(lambda p: p[index], critic_params)
    size = jax.tree.leaves(sub)[0].shape[0]
    return critic.clone(members=size).apply(sub, features, action)


def unrolled_under_vmap(apply):
    """`apply(params, x)` whose batching over *independent parameter sets* (seeds vmapped as one
    program) is a Python loop of plain calls, one per set, instead of JAX's batching rule.

    The rule turns a convolution whose kernel is batched into a grouped convolution (and its
    weight gradient into a batch-grouped one); measured on CPU, the encoder's gradient for 3
    vmapped seeds took 23 ms against 2.5 ms for one seed and 6.2 ms for the loop, and a 3-seed
    paper-size program on an H200 did not finish its first chunk in 9 minutes. Batching over
    inputs alone (parameters shared) keeps the ordinary rule. Reverse mode recomputes the
    forward pass in the backward one (a custom VJP whose two halves are both loop-batched)."""

    def slices(tree, batched, i):
        return jax.tree.map(lambda leaf, b: leaf[i] if b else leaf, tree, batched)

    def rule(fn):
        def batched_rule(axis_size, in_batched, params, *args):
            p_batched, *a_batched = in_batched
            if not any(jax.tree.leaves(p_batched)):  # shared parameters: the ordinary rule
                axes = [0 if b else None for b in a_batched]
                out = jax.vmap(fn, in_axes=(None, *axes))(params, *args)
            else:
                outs = [fn(slices(params, p_batched, i),
                           *[x[i] if b else x for x, b in zip(args, a_batched)])
                        for i in range(axis_size)]
                out = jax.tree.map(lambda *xs: jnp.stack(xs), *outs)
            return out, jax.tree.map(lambda _: True, out)
        return batched_rule

    @custom_vmap
    def forward(params, x):
        return apply(params, x)

    forward.def_vmap(rule(apply))

    def param_grads(params, x, g):
        return jax.vjp(lambda p: apply(p, x), params)[1](g)[0]

    @custom_vmap
    def backward(params, x, g):
        return param_grads(params, x, g)

    backward.def_vmap(rule(param_grads))

    @jax.custom_vjp
    def f(params, x):
        return forward(params, x)

    def f_fwd(params, x):
        return forward(params, x), (params, x)

    def f_bwd(res, g):
        params, x = res
        return backward(params, x, g), jnp.zeros_like(x)  # no gradient reaches the images

    f.defvjp(f_fwd, f_bwd)
    return f


def random_shift(rng, images: jax.Array, pad: int) -> jax.Array:
    """DrQ's image augmentation (Yarats et al. 2021): pad each sample's frames by `pad` pixels
    (edge values) and crop back at a random offset, the same offset for the frames of a sample.

    images: uint8 (B, F, H, W, C) -> the same shape."""
    if pad == 0:
        return images
    b, f, h, w, c = images.shape
    padded = jnp.pad(images, ((0, 0), (0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    # materialised, so that the crop does not recompute the random bits per pixel
    offset = jax.lax.optimization_barrier(jax.random.randint(rng, (b, 2), 0, 2 * pad + 1))
    crop = lambda img, o: jax.lax.dynamic_slice(img, (0, o[0], o[1], 0), (f, h, w, c))  # noqa: E731
    return jax.vmap(crop)(padded, offset)


def squashed_gaussian(mean, log_std) -> distrax.Distribution:
    base = distrax.MultivariateNormalDiag(mean, jnp.exp(log_std))
    return distrax.Transformed(base, distrax.Block(distrax.Tanh(), ndims=1))


@struct.dataclass
class AgentParams:
    encoder: dict
    actor: dict
    critic: dict  # CriticEnsemble: (Q_1, Q_2, Q_c)
    target_encoder: dict
    target_critic: dict
    log_alpha: jax.Array


class Networks(struct.PyTreeNode):
    """The modules (static) and how features are assembled from an observation."""

    encoder: Encoder = struct.field(pytree_node=False)
    actor: Actor = struct.field(pytree_node=False)
    critic: CriticEnsemble = struct.field(pytree_node=False)
    state_indices: tuple[int, ...] = struct.field(pytree_node=False)
    # how a vmap over seeds (several parameter sets) runs the encoder: SEED_CONVS
    seed_conv: str = struct.field(pytree_node=False, default="none")
    # rangefinder sectors joined to z (TrainConfig.range_inputs; 0: the camera's latent alone),
    # each the least distance of its rays over `range_scale`, capped at 1: what avoidance needs
    # is the near range, which a scale of the rangefinder's 10 m would squeeze into 0 .. 0.1
    range_sectors: int = struct.field(pytree_node=False, default=0)
    range_scale: float = struct.field(pytree_node=False, default=RANGE_SCALE)

    @property
    def latent_size(self) -> int:
        """Size of z: the encoder's latent, and the range sectors when the agent reads them."""
        return self.encoder.latent_size + self.range_sectors

    def range_features(self, ranges) -> jax.Array:
        """(..., R) rangefinder distances (m) -> (..., sectors) in [0, 1]: each sector's least
        distance (R / sectors neighbouring rays) over `range_scale`, capped at 1."""
        r = ranges.shape[-1]
        if r % self.range_sectors:
            raise ValueError(f"range_inputs={self.range_sectors} is invalid for a rangefinder "
                             f"of {r} rays; allowed: a divisor of {r}")
        sectors = ranges.reshape(ranges.shape[:-1] + (self.range_sectors, r // self.range_sectors))
        return jnp.clip(jnp.min(sectors, -1) / self.range_scale, 0.0, 1.0).astype(jnp.float32)

    def encode(self, encoder_params, image, ranges=None) -> jax.Array:
        """z of an observation: the encoder's latent of the images (..., 3, H, W, 3) uint8,
        joined, when the agent reads the rangefinder (`range_sectors` > 0), with its sector
        features of `ranges` (..., R) -> (..., latent_size)."""
        z = self._encode_images(encoder_params, image)
        if not self.range_sectors:
            return z
        if ranges is None:
            raise ValueError(f"the agent reads {self.range_sectors} rangefinder sectors "
                             "(range_inputs) but no ranges were given")
        return jnp.concatenate([z, self.range_features(ranges)], -1)

    def _encode_images(self, encoder_params, image) -> jax.Array:
        """z of the images, (..., 3, H, W, 3) uint8 -> (..., latent). `seed_conv` says how a
        vmap over seeds runs the convolutions: "none", JAX's rule (grouped convolutions; one
        seed's program); "unrolled", one plain encoder per seed (`unrolled_under_vmap`);
        "patches", the encoder's convolutions as patches times kernels (`PatchConv`), which
        batch over seeds as batched matmuls. All three compute the same function of the same
        parameters."""
        if self.seed_conv == "none":
            return self.encoder.apply(encoder_params, image)
        if self.seed_conv == "patches":
            return self.encoder.clone(conv_impl="patches").apply(encoder_params, image)
        if self.seed_conv != "unrolled":
            raise ValueError(f"Networks.seed_conv={self.seed_conv!r} is invalid; allowed: "
                             + ", ".join(SEED_CONVS))
        x = image.astype(self.encoder.dtype)  # the differentiable input of the custom VJP
        return _unrolled_encoders(self.encoder)(encoder_params, x)

    def features(self, z, state):
        """Head input: the visual latent joined with the selected goal features."""
        return jnp.concatenate([z, state[..., self.state_indices]], -1)

    def init(self, rng, image, state, init_alpha: float, ranges=None) -> AgentParams:
        k_enc, k_act, k_cri = jax.random.split(rng, 3)
        enc = self.encoder.init(k_enc, image)
        z = self.encode(enc, image, ranges)
        feats = self.features(z, state)
        action = jnp.zeros(feats.shape[:-1] + (self.actor.action_size,))
        actor = self.actor.init(k_act, feats)
        critic = self.critic.init(k_cri, feats, action)
        return AgentParams(encoder=enc, actor=actor, critic=critic,
                           target_encoder=enc, target_critic=critic,
                           log_alpha=jnp.log(jnp.asarray(init_alpha, jnp.float32)))

    def policy(self, actor_params, feats) -> distrax.Distribution:
        mean, log_std = self.actor.apply(actor_params, feats)
        return squashed_gaussian(mean, log_std)

    def mean_action(self, actor_params, feats):
        mean, _ = self.actor.apply(actor_params, feats)
        return jnp.tanh(mean)


_UNROLLED: dict = {}


def _unrolled_encoders(encoder: Encoder):
    """One `unrolled_under_vmap` wrapper per encoder description (modules are hashable)."""
    if encoder not in _UNROLLED:
        _UNROLLED[encoder] = unrolled_under_vmap(encoder.apply)
    return _UNROLLED[encoder]


def make_networks(channels, latent_size, hidden_sizes, action_size=2,
                  state_indices=(0, 1), encoder_dtype="float32", kernel_size=5,
                  seed_conv="none", conv_impl="conv", range_sectors=0,
                  range_scale=RANGE_SCALE) -> Networks:
    return Networks(encoder=Encoder(tuple(channels), latent_size, jnp.dtype(encoder_dtype),
                                    kernel_size, conv_impl),
                    seed_conv=seed_conv, range_sectors=int(range_sectors),
                    range_scale=float(range_scale),
                    actor=Actor(tuple(hidden_sizes), action_size),
                    critic=CriticEnsemble(tuple(hidden_sizes)),
                    state_indices=tuple(state_indices))
