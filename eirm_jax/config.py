"""The training configuration: one frozen, typed dataclass whose field docstrings are the CLI help.

Defaults are the paper's (Tables II-III) at the paper's scale on a GPU. Fields left `None` are
resolved by `resolve(config)` from the scene and the backend: without a GPU the run shrinks to
a CPU preset (small images, few environments, few steps) that does something useful in minutes,
and says so. `validate` refuses bad values with one line naming the field, before anything
compiles; `resolve` and the `Trainer` call it, so a config is checked once it is used (a
TrainConfig itself is plain data: the CLI builds one from the flags, then validates it).
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Optional

from envs import noise as noise_lib
from eirm_jax.algorithms import ALGORITHMS, Algorithm
from eirm_jax.errors import invalid
from eirm_jax.algorithms import NAMES as ALGORITHM_NAMES
from eirm_jax.integrity import RISK_FORMS

ALGOS = ALGORITHM_NAMES  # the table of eirm_jax.algorithms

# What a run shrinks to without a GPU (only fields the user left unset). XLA's CPU convolutions
# make a paper-size update take about 0.4 s on two cores, so the CPU preset is smaller in every
# direction: a few minutes end to end instead of hours.
CPU_PRESET = dict(image_height=16, image_width=20, num_envs=8, total_steps=30_000,
                  iterations_per_chunk=50, channels=(16, 32, 32),
                  latent_size=64, hidden_sizes=(256, 128), model_hidden=(128, 128),
                  encoder_dtype="float32", kernel_size=3, batch_size=64, buffer_size=20_000,
                  warmup_steps=1000, conv_impl="patches", seed_conv="patches")
GPU_PRESET = dict(image_height=128, image_width=160, num_envs=64, total_steps=200_000,
                  iterations_per_chunk=50, channels=(32, 64, 128), latent_size=256,
                  hidden_sizes=(512, 256), model_hidden=(200, 200, 200),
                  encoder_dtype="bfloat16", kernel_size=5, batch_size=256, buffer_size=100_000,
                  warmup_steps=5000, conv_impl="conv", seed_conv="unrolled")
# The shield's fixed fallback actions (TrainConfig.shield_fallbacks), in the policy's [-1, 1]^2
# (v = (a0 + 1) / 2 * 1.2 m/s, w = a1 * 2 rad/s): stop; creep straight ahead at 0.06 m/s; turn
# in place at 1 rad/s to the left and to the right.
CONV_IMPLS = ("conv", "patches")  # TrainConfig.conv_impl (networks.Encoder.conv_impl)
SEED_CONVS = ("unrolled", "patches")  # TrainConfig.seed_conv
SHIELD_FALLBACKS = {"none": (), "brake": ((-1.0, 0.0), (-0.9, 0.0), (-1.0, 0.5), (-1.0, -0.5))}
# Actor-critic updates per env step when --updates-per-iteration is unset (the update-to-data
# ratio; updates_per_iteration = round(num_envs x this)).
UTD = {"cpu": 0.5, "gpu": 0.25}


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """EIRM-RL and its baselines, one trainer with switches (paper Sec. II-D, III-B)."""

    scene: str = "office"
    """Registered scene to train in (envs.registered()), or several, comma-separated
    (office,canteen): one agent and one replay over env groups of each scene (--num-envs split
    evenly), as the paper's maze protocol trains on the static and dynamic scenes together."""
    algo: str = "eirm"
    """sac | sac_lag | mbpo | smbpo | eirm | eirm_wo_nu | eirm_wo_eu (the table of
    eirm_jax/algorithms.py: world model, PL terms, constraint, shield, real/virtual mix)."""
    noise: str = "normal"
    """Training odometry-noise regime (Table I: normal or high, or level0-2) of every episode
    outside the injection window."""
    inject: str = "high"
    """Regime injected into the episodes that start inside --inject-window (paper Fig. 6's noise
    injection interval); "off" for none. --noise high --inject off trains under high always."""
    inject_window: tuple[float, float] = (0.4, 0.6)
    """Start and end of the injection window, as fractions of --total-steps."""
    bias_source: str = "declared"
    """Where eq. 21's bias interval comes from: "declared" (default), the interval the
    localisation source declares with each episode (info["noise_model"]); or a regime name
    (e.g. "high"), a fixed interval assumed for every episode."""
    seed: int = 0
    """Random seed (ignored when --seeds is given)."""
    seeds: Optional[str] = None
    """Comma-separated seeds trained together as one vmapped program, e.g. "0,1,2"."""
    total_steps: Optional[int] = None
    """Environment steps per seed (all environments together); default 200k on a GPU, 30k on
    CPU."""
    num_envs: Optional[int] = None
    """Parallel environments per seed; default 64 on a GPU, 8 on CPU."""
    image_height: Optional[int] = None
    """Camera height H; default 128 on a GPU (paper), 16 on CPU."""
    image_width: Optional[int] = None
    """Camera width W; default 160 on a GPU (paper), 20 on CPU."""
    eval_every: int = 0
    """Run a deterministic evaluation every this many env steps (0: only at the end)."""
    eval_episodes: int = 16
    """Episodes per evaluation and noise regime (run in parallel); 0 disables evaluation."""
    eval_noise: str = "level0,level1,level2"
    """Comma-separated noise regimes every evaluation tests (Table I; one compiled evaluator
    serves them all)."""
    checkpoint_every: int = 10
    """Write a checkpoint every this many chunks (and always at the end)."""
    checkpoint_buffers: bool = True
    """Store the replay buffers in checkpoints (needed to resume; gigabytes at the paper's
    scale). False keeps parameters, optimiser and env states only: evaluable, not resumable."""
    keep_checkpoints: int = 2
    """How many of the newest checkpoints the run keeps on disk; 0 keeps every one (then
    `python -m eirm_jax.evaluate --every-checkpoint` tests each: zero-shot results against
    training steps). Each holds the replay buffers unless --no-checkpoint-buffers."""
    out: Optional[str] = None
    """Output directory; default runs/<scene>-<algo>-s<seed>."""
    resume: bool = False
    """Continue from the latest checkpoint in --out."""
    tensorboard: bool = True
    """Also write TensorBoard events (<out>/tensorboard/seed_<s>/) of every logged scalar."""
    time_limit_s: Optional[float] = None
    """Stop training after the chunk in which this many seconds of the training loop have
    passed, then evaluate and checkpoint as at the end (a wall-clock budget)."""
    devices: Optional[int] = None
    """Devices to shard environments and batches over (default: all of jax.devices(); a
    multi-process run uses every device of every process)."""
    coordinator: Optional[str] = None
    """HOST:PORT where process 0 of a multi-process run hosts JAX's coordination service; with
    --num-processes and --process-id this process is one of several whose devices form one
    mesh (README, "Several hosts"). Unset: a run of one process."""
    num_processes: Optional[int] = None
    """Processes of a multi-process run (with --coordinator)."""
    process_id: Optional[int] = None
    """This process's index in a multi-process run, 0 to --num-processes - 1; process 0 logs
    and writes config.json, metrics, evaluations and plots."""
    peer_timeout_s: float = 60.0
    """Multi-process runs: a process whose heartbeat stands still this long is taken as dead,
    and the others end the run (JAX's coordination service aborts them after twice this)."""
    startup_timeout_s: float = 300.0
    """Multi-process runs: how long the processes wait for each other to connect."""

    # ---------------------------------------------------------------- loop sizes
    iterations_per_chunk: Optional[int] = None
    """Iterations (one vectorised env step plus its updates each) per jitted, scanned chunk."""
    updates_per_iteration: Optional[int] = None
    """Actor-critic gradient updates per iteration; default round(num_envs x UTD), UTD = 0.25
    on a GPU, 0.5 on CPU (updates per env step)."""
    model_updates_per_iteration: int = 1
    """World-model gradient steps per iteration (model-based algorithms)."""
    warmup_steps: Optional[int] = None
    """Env steps with uniformly random actions before the policy acts (and learning starts);
    default from the preset."""

    # ---------------------------------------------------------------- Table III
    actor_lr: float = 1e-3
    """Actor learning rate l_a."""
    critic_lr: float = 1e-3
    """Critic (and encoder) learning rate l_c."""
    model_lr: float = 1e-3
    """World-model learning rate l_w."""
    alpha_lr: float = 1e-3
    """Temperature learning rate."""
    dual_lr: float = 1e-4
    """Dual learning rate l_d for the Lagrange multiplier (eq. 29)."""
    gamma: float = 0.99
    """Discount factor (Table III: 0.999; NOTES.md says why 0.99)."""
    n_step: int = 3
    """Steps of real reward summed before the critic bootstraps (n-step returns, DrQ-v2)."""
    augment_pad: Optional[int] = None
    """DrQ random-shift augmentation of the critic's images: pad and random-crop by this many
    pixels (0: off); default about H / 21 (6 at 128 x 160)."""
    cost_gamma: float = 0.99
    """Discount of the cost critic (the per-step risk constraint, SPEC section 7)."""
    tau: float = 0.005
    """Soft target-update coefficient."""
    batch_size: Optional[int] = None
    """Actor-critic batch size (Table III: 32); default from the preset."""
    model_batch_size: int = 64
    """World-model batch size per member."""
    buffer_size: Optional[int] = None
    """Real replay buffer capacity in transitions, per seed (Table III: 2e4); default from the
    preset."""
    virtual_buffer_size: int = 20_000
    """Virtual replay buffer capacity (transitions)."""
    real_ratio: Optional[float] = None
    """Share of real transitions in each actor-critic batch (model-based algorithms); default 0.5
    for mbpo (MBPO's real/virtual mix, the algorithm's defining part), 1.0 for smbpo and the eirm
    variants, whose world model serves the monitor (NOTES.md: over pixels, a state-only model's
    synthetic transitions make the critic myopic)."""
    rollout_batch: int = 64
    """Real states each iteration branches synthetic rollouts from (eq. 18)."""
    rollout_horizon: int = 1
    """Model rollout length k."""
    beta_init: float = 1.0
    """Initial Lagrange multiplier beta_0."""
    init_alpha: float = 0.1
    """Initial SAC temperature."""
    ensemble_size: int = 5
    """World-model members N."""
    model_hidden: Optional[tuple[int, ...]] = None
    """World-model member widths; default 200-200-200 on a GPU, 128-128 on CPU."""
    model_noise_context: bool = True
    """The world model also reads the noise std the localisation source declares for the
    episode, so its learned variance (eq. 22) follows the active regime rather than the mix of
    regimes in the replay (NOTES.md item 18)."""
    model_target: str = "noisy"
    """World-model target: "noisy" next state (default) or "true" next state (eq. 17 as printed)."""
    model_learn_log_var_bounds: bool = False
    """Learn the world model's log-variance bounds with PETS's penalty, as every run before
    session 31 did (a config.json without this field reads as True). Off: the bounds are fixed;
    learned ones met and crossed over long runs and froze PL above AL (NOTES.md)."""
    model_latent: bool = False
    """Experimental (NOTES.md item 13): the world model also predicts the next visual latent, and
    a synthetic transition bootstraps from the latent predicted for its own action instead of
    the real next frame. Only for a method whose actor-critic batches hold model rollouts
    (mbpo, or --real-ratio below 1)."""
    latent_size: Optional[int] = None
    """Visual latent z size (the encoder's output); default 256 on a GPU, 64 on CPU."""
    range_inputs: int = 0
    """Rangefinder sectors the agent reads beside the camera: 0 (default; the paper's agent sees
    the camera and the goal features only) or a divisor of the ring's 64 rays. Each sector's
    least distance, over 3 m and capped at 1, joins the visual latent z, so the actor, the
    critics and the world model all read it (NOTES.md: the chassis' corners clip wall ends that
    the front camera no longer sees)."""
    hidden_sizes: Optional[tuple[int, ...]] = None
    """Actor and critic FC layers; default [512, 256] on a GPU (Table II), [256, 128] on CPU."""
    channels: Optional[tuple[int, ...]] = None
    """Encoder conv filters, 5x5 stride 2 padding 2; default [32, 64, 128] on a GPU (Table II),
    [16, 32, 32] on CPU."""
    kernel_size: Optional[int] = None
    """Encoder convolution kernel size (Table II: 5); default 5 on a GPU, 3 on CPU (XLA's CPU
    convolutions run 5x faster at 3 x 3)."""
    encoder_dtype: Optional[str] = None
    """Compute dtype of the encoder's convolutions and projection: float32 or bfloat16
    (parameters, gradients, optimiser states and everything after the layer norm stay float32);
    default bfloat16 on a GPU (1.4x the training rate on an H100), float32 on CPU."""
    conv_impl: Optional[str] = None
    """How the encoder computes its convolutions: "conv" (the backend's convolution: cuDNN on
    a GPU) or "patches" (the patches times the kernel as one matmul, networks.PatchConv). The
    same function of the same parameters, so checkpoints move between the two. Default patches
    on CPU (2.4x the updates/s of XLA's CPU convolution at the CPU preset, one seed), conv on a
    GPU."""
    seed_conv: Optional[str] = None
    """How a program of several vmapped seeds runs its encoders' convolutions: "unrolled" (one
    plain convolution per seed, one after another) or "patches" (each convolution as its
    patches times the kernel, batched over the seeds as one batched matmul). The same
    function; experiments/bench_train.py --seed-conv times both. Default patches on CPU (3
    seeds at the CPU preset: 9.7k gradient samples/s, against 3.9k unrolled), unrolled on a
    GPU (until measured there). One seed's program runs `conv_impl`'s convolutions."""
    flat_optimizer: bool = False
    """Run each Adam optimiser over one flat vector of its parameters (optax.flatten): a few large
    elementwise kernels per update in place of several per parameter array, the same arithmetic
    (issue 12's fewer, larger kernels; its rate is measured by experiments/bench_train.py)."""

    # ---------------------------------------------------------------- EIRM (eq. 19-29)
    lam: float = 0.2
    """lambda of eq. 25."""
    epsilon: float = 0.4
    """Safety threshold epsilon_EIRM on the per-step expected risk: the shield's (eq. 25) and,
    unless constraint_epsilon is set, the Lagrangian constraint's (eq. 26, 29)."""
    constraint_epsilon: Optional[float] = None
    """The Lagrangian constraint's threshold alone, E[EIRM] <= this (eq. 26; the dual step of
    eq. 29), with the shield kept at epsilon; default epsilon (the paper: one threshold for
    both). At the paper's 0.4 the constraint rarely binds (beta falls from beta_init over a
    run): a lower value here makes it bind without the shield refusing more actions."""
    eta: float = 0.05
    """Confidence level: k_conf = Phi^-1(1 - eta / 2)."""
    alert_limit: Optional[float] = None
    """AL in metres; default the scene's (0.5 static, 0.3 dynamic)."""
    goal_distance_scale: Optional[float] = None
    """d_max of eq. 7 in metres (goal-distance feature = distance / d_max) for every scene the
    agent trains or is tested in; default the largest diagonal of the training scenes, so that
    office, canteen and a zero-shot maze all read the goal distance on one scale."""
    risk_form: str = "probability"
    """EIRM form: probability (default), ratio (sign-corrected eq. 25) or paper (verbatim)."""
    shield: Optional[bool] = None
    """Runtime shield: execute the best-valued of K sampled actions with EIRM <= epsilon.
    Default on for eirm variants."""
    shield_candidates: int = 8
    """K, candidate actions the shield considers."""
    shield_fallbacks: str = "none"
    """Fixed actions the shield considers beside its K policy samples: "none" (the paper's
    shield) or "brake" (stop, creep straight ahead, turn in place either way: SHIELD_FALLBACKS),
    for states where every sampled action breaks the constraint. Acting only: the critics and
    the world model never train on them unless the shield runs them."""
    train_on_held_out: bool = False
    """Allow training in a scene registered as held out (the maze: zero-shot tests only)."""

    @property
    def eval_levels(self) -> tuple[str, ...]:
        return tuple(v for v in self.eval_noise.split(",") if v)

    @property
    def injecting(self) -> bool:
        return self.inject != "off"

    @property
    def scene_list(self) -> tuple[str, ...]:
        """The training scenes, in env-group order."""
        return tuple(v for v in self.scene.split(",") if v) if isinstance(self.scene, str) else ()

    @property
    def seed_list(self) -> tuple[int, ...]:
        if self.seeds is None:
            return (self.seed,)
        return tuple(int(s) for s in self.seeds.split(","))

    @property
    def method(self) -> Algorithm:
        """The algorithm's row of eirm_jax.algorithms.ALGORITHMS."""
        return ALGORITHMS[self.algo]

    @property
    def model_based(self) -> bool:
        return self.method.world_model

    @property
    def constrained(self) -> bool:
        return self.method.constrained

    @property
    def dual_epsilon(self) -> float:
        """The Lagrangian constraint's threshold: constraint_epsilon, else epsilon."""
        return self.epsilon if self.constraint_epsilon is None else self.constraint_epsilon

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "TrainConfig":
        return cls.from_dict(json.loads(text))

    @classmethod
    def from_dict(cls, raw: dict) -> "TrainConfig":
        """The config of a parsed config.json (lists back to tuples)."""
        raw = dict(raw)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(raw) - known)
        if unknown:
            raise ValueError(f"config.json has unknown fields {unknown}")
        # configs written before these fields existed ran plain convolutions, their seeds
        # unrolled (the same function either way)
        raw.setdefault("seed_conv", "unrolled")
        raw.setdefault("conv_impl", "conv")
        # and learned their world model's log-variance bounds (before session 31): a resumed
        # run goes on as it began
        raw.setdefault("model_learn_log_var_bounds", True)
        for f in dataclasses.fields(cls):
            if isinstance(raw.get(f.name), list):
                raw[f.name] = tuple(raw[f.name])
        return cls(**raw)


def refuse(field: str, value, allowed: str):
    """Raises the one-line ValueError of every refused flag: `--field=value is invalid;
    allowed: ...` (the package's single error form, eirm_jax.errors)."""
    raise invalid(f"--{field.replace('_', '-')}", value, allowed)


def validate(c: TrainConfig) -> None:
    """One-line errors for bad values, before anything compiles."""
    import envs  # the registry (loads MuJoCo); validation needs the scene names

    scenes = c.scene_list
    if (not scenes or any(v not in envs.registered() for v in scenes)
            or len(set(scenes)) != len(scenes)):
        refuse("scene", c.scene, "one registered scene or several distinct ones, "
               "comma-separated, from " + ", ".join(envs.registered()))
    if c.algo not in ALGOS:
        refuse("algo", c.algo, ", ".join(ALGOS))
    if c.noise not in noise_lib.PRESET_NAMES:
        refuse("noise", c.noise, ", ".join(noise_lib.PRESET_NAMES))
    if c.inject != "off" and c.inject not in noise_lib.PRESET_NAMES:
        refuse("inject", c.inject, "off, " + ", ".join(noise_lib.PRESET_NAMES))
    w = c.inject_window
    if (not isinstance(w, tuple) or len(w) != 2 or not all(isinstance(x, (int, float)) for x in w)
            or not 0 <= w[0] <= w[1] <= 1):
        refuse("inject_window", w, "two fractions 0 <= start <= end <= 1")
    levels = [v for v in c.eval_noise.split(",") if v] if isinstance(c.eval_noise, str) else []
    if not levels or any(v not in noise_lib.PRESET_NAMES for v in levels):
        refuse("eval_noise", c.eval_noise,
              "comma-separated regimes from " + ", ".join(noise_lib.PRESET_NAMES))
    if c.bias_source != "declared" and c.bias_source not in noise_lib.PRESET_NAMES:
        refuse("bias_source", c.bias_source, "declared, " + ", ".join(noise_lib.PRESET_NAMES))
    held_out = [v for v in scenes if not envs.scene_spec(v).training]
    if held_out and not c.train_on_held_out:
        refuse("scene", c.scene, "training scenes (" + ", ".join(
            n for n in envs.registered() if envs.scene_spec(n).training)
            + f"); {held_out[0]} is held out for zero-shot tests (--train-on-held-out to insist)")
    if c.risk_form not in RISK_FORMS:
        refuse("risk_form", c.risk_form, ", ".join(RISK_FORMS))
    if c.encoder_dtype not in (None, "float32", "bfloat16"):
        refuse("encoder_dtype", c.encoder_dtype, "float32, bfloat16")
    if c.model_target not in ("noisy", "true"):
        refuse("model_target", c.model_target, "noisy, true")
    if c.seeds is not None:
        try:
            seeds = [int(s) for s in c.seeds.split(",")]
        except ValueError:
            refuse("seeds", c.seeds, "comma-separated integers, e.g. 0,1,2")
        if len(set(seeds)) != len(seeds) or not seeds:
            refuse("seeds", c.seeds, "distinct comma-separated integers")
    _check_processes(c)
    positive = ("total_steps", "num_envs", "image_height", "image_width",
                "checkpoint_every", "iterations_per_chunk", "updates_per_iteration",
                "batch_size", "model_batch_size", "buffer_size", "virtual_buffer_size",
                "rollout_batch", "rollout_horizon", "ensemble_size", "latent_size",
                "shield_candidates", "devices", "n_step", "kernel_size")
    for f in positive:
        v = getattr(c, f)
        if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v <= 0):
            refuse(f, v, "a positive integer")
    if c.num_envs is not None and c.num_envs % len(scenes):
        refuse("num_envs", c.num_envs, f"a multiple of {len(scenes)}, the number of scenes in "
               f"--scene={c.scene} (each scene gets an equal env group)")
    for f in ("eval_every", "eval_episodes", "warmup_steps", "model_updates_per_iteration", "seed",
              "augment_pad", "keep_checkpoints"):
        v = getattr(c, f)
        if v is None and f in ("warmup_steps", "augment_pad"):
            continue
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            refuse(f, v, "an integer >= 0")
    for f in ("actor_lr", "critic_lr", "model_lr", "alpha_lr", "dual_lr", "init_alpha"):
        if not getattr(c, f) > 0:
            refuse(f, getattr(c, f), "> 0")
    for f in ("gamma", "cost_gamma"):
        if not 0 < getattr(c, f) < 1:
            refuse(f, getattr(c, f), "0 < value < 1")
    if not 0 < c.tau <= 1:
        refuse("tau", c.tau, "0 < tau <= 1")
    if not 0 <= c.lam <= 1:
        refuse("lam", c.lam, "0 <= value <= 1")
    if c.real_ratio is not None:
        if not 0 <= c.real_ratio <= 1:
            refuse("real_ratio", c.real_ratio, "0 <= value <= 1")
        if c.method.real_ratio < 1 and c.real_ratio == 1:
            refuse("real_ratio", c.real_ratio,
                   f"< 1 with --algo {c.algo} (it trains on model rollouts)")
    ratio = c.method.real_ratio if c.real_ratio is None else c.real_ratio
    if c.model_latent and not (c.model_based and ratio < 1):
        refuse("model_latent", c.model_latent,
               f"False with --algo {c.algo} at a real ratio of {ratio} (no model rollouts "
               "reach its actor-critic batches)")
    if not 0 < c.eta < 1:
        refuse("eta", c.eta, "0 < eta < 1")
    if c.time_limit_s is not None and not c.time_limit_s > 0:
        refuse("time_limit_s", c.time_limit_s, "> 0")
    if c.alert_limit is not None and not c.alert_limit > 0:
        refuse("alert_limit", c.alert_limit, "> 0")
    if c.goal_distance_scale is not None and not (math.isfinite(c.goal_distance_scale)
                                                  and c.goal_distance_scale > 0):
        refuse("goal_distance_scale", c.goal_distance_scale, "a finite number > 0 (metres)")
    if not 0 <= c.epsilon <= 1:
        refuse("epsilon", c.epsilon, "0 <= epsilon <= 1")
    if c.constraint_epsilon is not None:
        if not 0 <= c.constraint_epsilon <= 1:
            refuse("constraint_epsilon", c.constraint_epsilon,
                   "0 <= value <= 1, or unset (epsilon)")
        if not c.constrained:
            refuse("constraint_epsilon", c.constraint_epsilon, "unset with --algo "
                   f"{c.algo} (it has no constraint); set only with " + ", ".join(
                       a.name for a in ALGORITHMS.values() if a.constrained))
    if c.beta_init < 0:
        refuse("beta_init", c.beta_init, ">= 0")
    if c.ensemble_size < 2:
        refuse("ensemble_size", c.ensemble_size, ">= 2")
    rays = envs.EnvConfig().num_range_rays
    if (not isinstance(c.range_inputs, int) or isinstance(c.range_inputs, bool)
            or c.range_inputs < 0 or (c.range_inputs and rays % c.range_inputs)):
        refuse("range_inputs", c.range_inputs,
               f"0 or a divisor of the rangefinder's {rays} rays ("
               + ", ".join(str(d) for d in range(1, rays + 1) if rays % d == 0) + ")")
    if c.conv_impl not in (None, *CONV_IMPLS):
        refuse("conv_impl", c.conv_impl, ", ".join(CONV_IMPLS))
    if c.seed_conv not in (None, *SEED_CONVS):
        refuse("seed_conv", c.seed_conv, ", ".join(SEED_CONVS))
    if c.shield_fallbacks not in SHIELD_FALLBACKS:
        refuse("shield_fallbacks", c.shield_fallbacks, ", ".join(SHIELD_FALLBACKS))
    if c.shield and not c.method.shield_allowed:
        refuse("shield", c.shield, "only with " + ", ".join(
            a.name for a in ALGORITHMS.values() if a.shield_allowed))
    for f in ("model_hidden", "hidden_sizes", "channels"):
        v = getattr(c, f)
        if v is not None and (not v or any((not isinstance(x, int)) or x <= 0 for x in v)):
            refuse(f, v, "a non-empty tuple of positive integers")


def _check_processes(c: TrainConfig) -> None:
    """--coordinator, --num-processes and --process-id come together, and fit each other."""
    given = [f for f in ("num_processes", "process_id") if getattr(c, f) is not None]
    if c.coordinator is None:
        if given:
            flag = "--" + given[0].replace("_", "-")
            refuse("coordinator", None, f"HOST:PORT of process 0 when {flag} is given")
    else:
        host, _, port = (c.coordinator.rpartition(":") if isinstance(c.coordinator, str)
                         else ("", "", ""))
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            refuse("coordinator", c.coordinator, "HOST:PORT of process 0, e.g. node0:8476")
        for f, what in (("num_processes", "the number of processes, a positive integer"),
                        ("process_id", "this process's index, 0 to --num-processes - 1")):
            if getattr(c, f) is None:
                refuse(f, None, f"{what}, with --coordinator")
    n, i = c.num_processes, c.process_id
    if n is not None and (not isinstance(n, int) or isinstance(n, bool) or n <= 0):
        refuse("num_processes", n, "a positive integer")
    if i is not None and (not isinstance(i, int) or isinstance(i, bool) or not 0 <= i < n):
        refuse("process_id", i, f"0 to {n - 1} (--num-processes={n})")
    for f in ("peer_timeout_s", "startup_timeout_s"):
        v = getattr(c, f)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not v > 0:
            refuse(f, v, "> 0 seconds")


def resolve(c: TrainConfig, backend: str) -> tuple[TrainConfig, list[str]]:
    """Validates `c`, then fills the `None` fields from the scene and the backend; returns
    the resolved config and notes to print."""
    import envs

    validate(c)
    notes = []
    preset = GPU_PRESET if backend != "cpu" else CPU_PRESET
    fills = {k: v for k, v in preset.items() if getattr(c, k) is None}
    if backend == "cpu" and fills:
        notes.append("no GPU found: using the CPU preset "
                     + ", ".join(f"{k}={v}" for k, v in fills.items())
                     + " (set these flags to override; the paper's scale needs a GPU)")
    if c.updates_per_iteration is None:
        envs_n = fills.get("num_envs", c.num_envs)
        fills["updates_per_iteration"] = max(1, round(envs_n * UTD["cpu" if backend == "cpu"
                                                                  else "gpu"]))
    if c.augment_pad is None:
        fills["augment_pad"] = max(1, round(fills.get("image_height", c.image_height) / 21))
    if c.alert_limit is None:
        limits = {v: envs.scene_spec(v).alert_limit for v in c.scene_list}
        fills["alert_limit"] = min(limits.values())
        if len(set(limits.values())) > 1:  # one monitor for the run: the strictest scene's AL
            notes.append(f"--alert-limit unset: using {fills['alert_limit']:g} m, the smallest "
                         "of the scenes' ("
                         + ", ".join(f"{k} {v:g}" for k, v in limits.items()) + ")")
    if c.shield is None:
        fills["shield"] = c.method.shield_default
    if c.real_ratio is None:
        fills["real_ratio"] = c.method.real_ratio
    if c.out is None:
        seeds = c.seeds.replace(",", "-") if c.seeds else str(c.seed)
        fills["out"] = f"runs/{'+'.join(c.scene_list)}-{c.algo}-s{seeds}"
    return dataclasses.replace(c, **fills), notes
