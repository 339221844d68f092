"""The goal-reaching navigation task on an MJX scene (paper Sec. II-B, III-A; SPEC section 3).

`NavEnv.reset(rng) -> State` and `NavEnv.step(state, action) -> State` are pure and jittable;
vmap them over environments. Each step turns the action in [-1, 1]^2 into body-frame commands
v in [0, 1.2] m/s and w in [-2, 2] rad/s, moves the pedestrians, runs the physics for one control
period (0.1 s), then senses: the rangefinder (clearance, collision, cost), the fisheye camera
(last three frames) and the noisy odometry (eq. 15) from which the goal features are computed.

Observation: a dict with
  "image": uint8 (3, H, W, 3), the last three frames, oldest first (eq. 3);
  "state": float32 (8,), the noisy low-dimensional state, laid out as `STATE_FIELDS`;
  "ranges": float32 (num_range_rays,), the rangefinder ring's distances (body-frame angles
  2 pi i / n from the heading, capped at `range_max`), for controllers that plan on them.
`info["true_state"]` is the same vector without noise (a simulator privilege, used as the world
model's target per eq. 17, never as a policy input).

Noise regime. Each episode draws its odometry noise under a regime (a Table I preset, as an index
into `envs.noise.REGIMES`), which is episode state: `reset(rng, regime)` takes it as traced data
(default: `EnvConfig.noise`), so one compiled env serves every regime. With each observation the
localisation source declares its error model, `info["noise_model"]` (`envs.noise.NoiseModel`: the
regime and its bias and std intervals), which is what an integrity monitor may read;
`info["noise"]` holds the realised bias and std, which it may not.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from envs import noise as noise_lib
from envs.camera import CAMERA_METHODS, FisheyeCamera
from envs.fused_camera import compiler_unavailable as fused_compiler_unavailable
from envs.fused_camera import unsupported as fused_unsupported
from envs.errors import invalid
from envs.movers import MoverState, Movers
from envs.rangefinder import Rangefinder
from envs.scene import SceneGeometry, SceneSpec, load_model

STATE_FIELDS = (
    "goal_distance",  # dd = ||p_goal - p~|| / d_max (eq. 7)
    "goal_heading",  # dphi = wrap(atan2(...) - theta) / pi (eq. 8)
    "position_x",  # noisy position (m)
    "position_y",
    "heading_cos",  # heading (the IMU yaw; Table I gives it no noise)
    "heading_sin",
    "linear_velocity",  # noisy forward speed (m/s)
    "angular_velocity",  # noisy yaw rate (rad/s)
)
STATE_SIZE = len(STATE_FIELDS)


def state_indices(*fields: str) -> tuple[int, ...]:
    """Where the named `STATE_FIELDS` sit in the state vector (the one source of the slices)."""
    unknown = [f for f in fields if f not in STATE_FIELDS]
    if unknown:
        raise ValueError(f"unknown state fields {unknown}; allowed: {', '.join(STATE_FIELDS)}")
    return tuple(STATE_FIELDS.index(f) for f in fields)


GOAL_FEATURES = state_indices("goal_distance", "goal_heading")  # the policy's (dd, dphi)
POSITION_INDICES = state_indices("position_x", "position_y")  # the monitored components


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Everything about the task that is not the scene. Override any field in `envs.make`."""

    image_height: int = 128
    """Camera image height H in pixels (paper: 128)."""
    image_width: int = 160
    """Camera image width W in pixels (paper: 160)."""
    fov_deg: float = 210.0
    """Fisheye field of view across the image width, degrees (paper: 210)."""
    render: bool = True
    """Render the camera. False drops "image" from the observation (physics-only runs)."""
    camera_method: str = "auto"
    """How the camera renders (envs.camera.CAMERA_METHODS): "reference" (every ray against every
    geom, exact by construction), "culled" (per-frame culling of the upright boxes,
    envs.raycast.CulledCaster), "fused" (ray tests and shading in one Pallas kernel per block of
    pixels, envs.fused_camera; CUDA GPUs, interpreted on the CPU), or "auto" (the default): culled
    on a CPU backend, where it is 2.4x faster than the reference (307 against 128 frames/s at 64
    envs, 2 cores, office 128 x 160); fused on a CUDA GPU, where it is 7.8x faster than the
    reference (939k against 120k frames/s at 4,096 envs on one H200; the env step 455k against
    87k steps/s; BENCHMARKS.md, issue 12), for every scene whose geoms it renders (upright
    boxes, capsules, spheres, +z planes; all built-in scenes); else the reference path."""
    goal_marker: bool = True
    """Draw the goal as a visible green post, so that vision can correct biased odometry."""
    pixel_noise_std: float = 3.0
    """Std of the additive Gaussian pixel noise, in 0-255 units (paper Sec. II-B)."""
    noise: str = "normal"
    """Default odometry noise regime (Table I): normal, high, level0, level1, level2, none; a
    regime passed to `reset` overrides it per episode."""
    random_bias_sign: bool = True
    """Give the position bias a random sign per axis and episode; False keeps it as printed."""
    max_steps: int = 200
    """Decision steps before truncation."""
    control_dt: float = 0.1
    """Seconds per decision step (paper: 0.1); physics substeps fill it."""
    max_linear_velocity: float = 1.2
    """v at action +1 (m/s); action -1 maps to 0."""
    max_angular_velocity: float = 2.0
    """|w| at action +-1 (rad/s)."""
    num_range_rays: int = 64
    """Rays in the rangefinder ring."""
    range_max: float = 10.0
    """Rangefinder reach (m)."""
    safety_margin: float = 0.15
    """Margin of the state constraint h(s) = clearance - margin (cost c = 1 when h <= 0)."""
    success_radius: float = 0.5
    """Success when the true distance to the goal is at most this (m)."""
    goal_distance_scale: Optional[float] = None
    """d_max of eq. 7 (m): the goal-distance feature is the distance over this. None takes the
    scene's diagonal. An agent keeps one scale for all its scenes (eirm_jax.trainer sets it to
    the largest diagonal of its training scenes), so that in a scene it meets zero-shot one
    feature value still means the distance it trained with."""
    min_start_goal_distance: Optional[float] = None
    """Minimum start-goal distance (m); None takes the scene's default."""
    start_clearance: float = 0.47
    """Minimum distance from a start to static obstacles: the chassis half-diagonal plus 5 cm,
    so that any start heading is collision-free."""
    goal_clearance: float = 0.35
    """Minimum distance from a goal to static obstacles (the chassis fits beside it)."""
    movers_yield: bool = True
    """Movers with a `yield_distance` (the canteen's pedestrians) stop while the robot stands in
    their way; False: every mover keeps walking, through the robot too (SPEC's constant speeds
    taken literally; NOTES.md says why the default is True)."""
    mover_start_distance: float = 1.5
    """Movers (pedestrians, the office_walls partitions) start at least this far (centre to
    centre) from the robot and from the goal where their lane allows."""
    physics_contacts: bool = False
    """Simulate contact forces between chassis and obstacles. Off by default: an episode ends
    at the first collision (detected by the rangefinder), so contact forces would only act in
    the terminating step, and on the GPU they cost more than everything else in a step."""
    progress_weight: float = 20.0
    """a_p of eq. 10."""
    turn_weight: float = 2.0
    """a_c of eq. 11."""
    success_reward: float = 100.0
    """C1 of eq. 12."""
    collision_reward: float = -100.0
    """C2 of eq. 13."""

    def __post_init__(self):
        def need(ok, field, allowed):
            if not ok:
                raise invalid(field, getattr(self, field), allowed)

        for f in ("image_height", "image_width", "max_steps", "num_range_rays"):
            v = getattr(self, f)
            need(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0, f,
                 "a positive integer")
        need(0 < self.fov_deg < 360, "fov_deg", "0 < fov_deg < 360")
        need(self.pixel_noise_std >= 0, "pixel_noise_std", ">= 0")
        need(self.noise in noise_lib.PRESET_NAMES, "noise", ", ".join(noise_lib.PRESET_NAMES))
        for f in ("control_dt", "max_linear_velocity", "max_angular_velocity", "range_max",
                  "success_radius", "start_clearance", "goal_clearance"):
            need(getattr(self, f) > 0, f, "> 0")
        for f in ("safety_margin", "mover_start_distance", "progress_weight", "turn_weight"):
            need(getattr(self, f) >= 0, f, ">= 0")
        need(self.min_start_goal_distance is None or self.min_start_goal_distance >= 0,
             "min_start_goal_distance", "None or >= 0")
        need(self.goal_distance_scale is None or (
            isinstance(self.goal_distance_scale, (int, float, np.floating))
            and not isinstance(self.goal_distance_scale, bool)
            and np.isfinite(self.goal_distance_scale) and self.goal_distance_scale > 0),
            "goal_distance_scale", "None or a finite number > 0 (metres)")
        for f in ("render", "goal_marker", "random_bias_sign", "physics_contacts",
                  "movers_yield"):
            need(isinstance(getattr(self, f), bool), f, "True or False")
        need(self.camera_method in ("auto",) + CAMERA_METHODS, "camera_method",
             ", ".join(("auto",) + CAMERA_METHODS))


@struct.dataclass
class State:
    """Environment state, brax / mujoco_playground style."""

    data: mjx.Data
    obs: dict[str, jax.Array]
    reward: jax.Array
    cost: jax.Array
    done: jax.Array
    metrics: dict[str, jax.Array]
    info: dict[str, Any]


def resolve_camera_method(method: str, backend: str | None = None, model=None,
                          geom_ids=None) -> str:
    """The camera method that `EnvConfig.camera_method` names on `backend` (default: JAX's):
    "auto" is "culled" on a CPU, "fused" on a CUDA GPU when the fused camera can render the
    camera's geoms (`envs.fused_camera.unsupported` of `model` and `geom_ids`; every built-in
    scene's can) and this jax can compile it (`envs.fused_camera.compiler_unavailable`), else
    "reference" (see `EnvConfig`)."""
    if method != "auto":
        return method
    backend = backend or jax.default_backend()
    if backend == "cpu":
        return "culled"
    if (backend == "gpu" and model is not None and fused_unsupported(model, geom_ids) is None
            and fused_compiler_unavailable() is None):
        return "fused"
    return "reference"


def _farthest(points: np.ndarray, others: np.ndarray, chunk: int = 2048) -> np.ndarray:
    """For each point, the distance to the farthest of `others` (chunked: both sets are big)."""
    out = np.empty(len(points), np.float32)
    for i in range(0, len(points), chunk):
        d2 = ((points[i:i + chunk, None, :] - others[None]) ** 2).sum(-1)
        out[i:i + chunk] = np.sqrt(d2.max(1))
    return out


def mount_position(x, y, yaw, offset) -> jax.Array:
    """World position of a sensor mounted at body-frame `offset` (z from the floor)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.array([x + c * offset[0] - s * offset[1], y + s * offset[0] + c * offset[1],
                      offset[2]])


def reached_goal(config: "EnvConfig", distance, collision) -> jax.Array:
    """The success rule: within `success_radius` of the goal (true distance) without a
    collision. The env step and the model rollouts both use it."""
    return (distance <= config.success_radius) & ~jnp.asarray(collision, bool)


def task_reward(config: "EnvConfig", prev_distance, distance, command, success, collision):
    """Eq. 10-14: r = a_p (d_{t-1} - d_t) + (v - a_c |w|) + C1 [success] + C2 [collision].

    The one reward of the task, for the env step and the synthetic rollouts alike; `collision`
    may be a probability (a model's expected penalty). Returns (total, terms) with the terms
    keyed as the env's `metrics["reward/<term>"]`."""
    progress = config.progress_weight * (prev_distance - distance)
    control = command[..., 0] - config.turn_weight * jnp.abs(command[..., 1])
    # explicit dtypes: a weakly typed leaf in the state would make a checkpoint-restored
    # state (always strongly typed) compile anew
    r_success = jnp.where(success, config.success_reward, 0.0).astype(jnp.float32)
    r_collision = (jnp.asarray(collision, jnp.float32) * config.collision_reward
                   ).astype(jnp.float32)
    terms = {"progress": progress, "control": control, "success": r_success,
             "collision": r_collision}
    return (progress + control + r_success + r_collision).astype(jnp.float32), terms


def wrap_angle(a: jax.Array) -> jax.Array:
    """Wraps to (-pi, pi]."""
    return jnp.pi - jnp.mod(jnp.pi - a, 2 * jnp.pi)


class NavEnv:
    """One scene, one configuration; build it with `envs.make(name, **overrides)`."""

    def __init__(self, spec: SceneSpec, config: EnvConfig = EnvConfig()):
        self.spec = spec
        self.config = config
        model = load_model(spec)
        if not config.physics_contacts:
            model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
        self.mj_model = model
        self.geometry = geo = SceneGeometry(spec, model)
        # on this process's own device: MJX's default, jax.devices()[0], belongs to process 0
        # of a multi-process run, and other processes cannot close over its arrays
        self.mjx_model = mjx.put_model(model, device=jax.local_devices()[0])
        substeps = config.control_dt / model.opt.timestep
        if abs(substeps - round(substeps)) > 1e-6:
            raise ValueError(f"control_dt={config.control_dt} must be a multiple of the physics "
                             f"timestep {model.opt.timestep}")
        self.substeps = int(round(substeps))
        self.noise = noise_lib.preset(config.noise)
        self.regimes = noise_lib.RegimeTable(config.random_bias_sign)
        self.default_regime = noise_lib.regime_index(config.noise)

        chassis = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "chassis")
        half_length, half_width, half_height = (float(x) for x in model.geom_size[chassis])
        self.chassis_half = (half_length, half_width)
        body_z = float(model.body_pos[geo.robot_body][2])

        def site(name):
            i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
            if i < 0:
                raise ValueError(f"robot MJCF has no site {name!r}")
            p = model.site_pos[i]
            return np.array([p[0], p[1], p[2] + body_z], np.float32)

        self.camera_offset = site("camera")  # body frame, z from the floor
        self.rangefinder_offset = site("rangefinder")

        camera_geoms = geo.camera_geoms
        if not config.goal_marker:
            camera_geoms = np.setdiff1d(camera_geoms, geo.goal_geoms)
        self.camera = (FisheyeCamera(model, camera_geoms, config.image_height, config.image_width,
                                     config.fov_deg, mount_height=float(self.camera_offset[2]),
                                     method=resolve_camera_method(config.camera_method,
                                                                  model=model,
                                                                  geom_ids=camera_geoms))
                       if config.render else None)
        self.rangefinder = Rangefinder(model, geo.obstacle_geoms, config.num_range_rays,
                                       config.range_max, half_length, half_width)
        movers = spec.movers if config.movers_yield else tuple(
            dataclasses.replace(m, yield_distance=0.0) for m in spec.movers)
        # a mover stops when the robot's centre is within both radii of its path (its capsule's
        # radius: one geom a mover, as xml/generate.py writes them)
        if any(m.yield_distance > 0 for m in movers) and len(geo.mover_geoms) != len(movers):
            raise ValueError(f"scene {spec.name!r}: movers with a yield_distance need one geom "
                             f"each; the MJCF has {len(geo.mover_geoms)} for {len(movers)}")
        radii = model.geom_size[geo.mover_geoms, 0] if len(geo.mover_geoms) else 0.0
        self.movers = Movers(movers, reach=float(np.hypot(half_length, half_width)) + radii)

        min_dist = (spec.min_start_goal_distance if config.min_start_goal_distance is None
                    else config.min_start_goal_distance)
        starts = geo.free_points(config.start_clearance, region=spec.start_region)
        goals = geo.free_points(config.goal_clearance, region=spec.goal_region)
        if len(starts) == 0 or len(goals) == 0:
            raise ValueError(f"scene {spec.name!r} has no free start or goal points with "
                             f"start_clearance={config.start_clearance}, "
                             f"goal_clearance={config.goal_clearance}")
        usable = _farthest(starts, goals) >= max(min_dist, config.success_radius)
        if not usable.any():
            raise ValueError(f"min_start_goal_distance={min_dist} is larger than any start-goal "
                             f"distance in scene {spec.name!r}")
        self.start_points = starts[usable]
        self.goal_points = goals
        self.min_start_goal_distance = float(min_dist)
        self.d_max = (geo.diagonal if config.goal_distance_scale is None
                      else float(config.goal_distance_scale))
        self._goal_mocap = geo.goal_mocap
        self._mover_mocap = geo.mover_mocap
        self._mover_z = geo.mover_height

    # ---------------------------------------------------------------- sizes
    @property
    def action_size(self) -> int:
        return 2

    @property
    def observation_size(self) -> dict[str, tuple[int, ...]]:
        obs = jax.eval_shape(self.reset, jax.random.PRNGKey(0)).obs
        return {k: v.shape for k, v in obs.items()}

    # ---------------------------------------------------------------- API
    def reset(self, rng: jax.Array, regime=None) -> State:
        """A new episode; `regime` (int or traced int32, index into `envs.noise.REGIMES`) picks
        its noise regime, default `EnvConfig.noise`."""
        data, info = self._start(rng, regime)
        return self._sense(data, info, None, jnp.bool_(True))

    def step(self, state: State, action: jax.Array) -> State:
        data, info = self._move(state, action)
        return self._sense(data, info, state.obs.get("image"), jnp.bool_(False))

    # ---------------------------------------------------------------- pieces
    def _start(self, rng: jax.Array, regime=None):
        """A new episode up to (not including) sensing: pose, goal, noise, pedestrians."""
        regime = self.default_regime if regime is None else regime
        rng, k_start, k_goal, k_yaw, k_noise, k_movers = jax.random.split(rng, 6)
        starts, goals = jnp.asarray(self.start_points), jnp.asarray(self.goal_points)
        start = starts[jax.random.randint(k_start, (), 0, starts.shape[0])]
        far = jnp.linalg.norm(goals - start, axis=-1) >= max(self.min_start_goal_distance,
                                                             self.config.success_radius)
        goal = goals[jax.random.categorical(k_goal, jnp.where(far, 0.0, -jnp.inf))]
        yaw = jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi)
        movers = self.movers.reset(k_movers, jnp.stack([start, goal]),
                                   self.config.mover_start_distance)
        data = mjx.make_data(self.mjx_model, device=jax.local_devices()[0])  # see put_model
        data = data.replace(qpos=jnp.array([start[0], start[1], yaw]),
                            mocap_pos=self._mocap(data.mocap_pos, goal, movers))
        data = mjx.forward(self.mjx_model, data)
        episode_noise, noise_model = self.regimes.sample(k_noise, regime)
        info = {
            "rng": rng,
            "step": jnp.int32(0),
            "goal": goal,
            "noise": episode_noise,
            "noise_model": noise_model,
            "movers": movers,
            "command": jnp.zeros(2),
            "prev_distance": jnp.linalg.norm(goal - start),
            "truncation": jnp.float32(0.0),
            "true_state": jnp.zeros(STATE_SIZE),
        }
        return data, info

    def _mocap(self, mocap_pos, goal, movers: MoverState):
        mocap_pos = mocap_pos.at[self._goal_mocap].set(jnp.array([goal[0], goal[1], 0.6]))
        if self.movers.count:
            p = jnp.concatenate([movers.position, jnp.asarray(self._mover_z)[:, None]], -1)
            mocap_pos = mocap_pos.at[self._mover_mocap].set(p)
        return mocap_pos

    def commands(self, action: jax.Array) -> jax.Array:
        """Action in [-1, 1]^2 -> body-frame (v, w)."""
        a = jnp.clip(action, -1.0, 1.0)
        v = (a[0] + 1.0) * 0.5 * self.config.max_linear_velocity
        w = a[1] * self.config.max_angular_velocity
        return jnp.stack([v, w])

    def _move(self, state: State, action: jax.Array):
        """Pedestrians and physics for one control period."""
        info = dict(state.info)
        command = self.commands(action)
        movers = self.movers.advance(info["movers"], self.config.control_dt,
                                     robot=state.data.qpos[:2])
        data = state.data.replace(
            ctrl=jnp.array([command[0], 0.0, command[1]]),
            mocap_pos=self._mocap(state.data.mocap_pos, info["goal"], movers),
        )
        data = jax.lax.fori_loop(0, self.substeps, lambda _, d: mjx.step(self.mjx_model, d), data)
        info.update(movers=movers, command=command, step=info["step"] + 1,
                    prev_distance=jnp.linalg.norm(info["goal"] - state.data.qpos[:2]))
        return data, info

    def _sense(self, data: mjx.Data, info: dict, prev_image: Optional[jax.Array],
               fresh: jax.Array) -> State:
        """Sensors, reward, cost and termination at the state `data`."""
        cfg = self.config
        info = dict(info)
        rng, k_odo, k_pix = jax.random.split(info["rng"], 3)
        info["rng"] = rng
        x, y, yaw = data.qpos[0], data.qpos[1], data.qpos[2]
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        position = jnp.stack([x, y])
        v = data.qvel[0] * c + data.qvel[1] * s
        w = data.qvel[2]

        # rangefinder: clearance, collision (eq. 13) and the constraint cost
        rf_pos = mount_position(x, y, yaw, self.rangefinder_offset)
        ranges = self.rangefinder.ranges(data.geom_xpos, data.geom_xmat, rf_pos, yaw)
        clearance = self.rangefinder.clearance(ranges)
        collision = clearance <= 0.0
        if cfg.physics_contacts:
            # MJX 3.17's Data has no public contact field: the JAX backend keeps it in _impl
            collision |= jnp.any(data._impl.contact.dist < 0)
        cost = (clearance - cfg.safety_margin <= 0.0).astype(jnp.float32)

        goal = info["goal"]
        distance = jnp.linalg.norm(goal - position)
        success = reached_goal(cfg, distance, collision)

        # noisy odometry (eq. 15) and the goal features from it (eq. 6-8)
        noisy = noise_lib.add_noise(k_odo, jnp.stack([x, y, v, w]), info["noise"])
        info["true_state"] = self.state_vector(position, yaw, v, w, goal)
        state_vec = self.state_vector(noisy[:2], yaw, noisy[2], noisy[3], goal)

        obs = {"state": state_vec, "ranges": ranges}  # ranges: the rangefinder ring (m)
        if self.camera is not None:
            cam_pos = mount_position(x, y, yaw, self.camera_offset)
            frame = self.camera.observe(data.geom_xpos, data.geom_xmat, cam_pos, yaw, k_pix,
                                        cfg.pixel_noise_std)
            restart = jnp.stack([frame] * 3)
            if prev_image is None:
                obs["image"] = restart
            else:
                shifted = jnp.concatenate([prev_image[1:], frame[None]], 0)
                obs["image"] = jnp.where(fresh, restart, shifted)

        reward, terms = task_reward(cfg, info["prev_distance"], distance, info["command"],
                                    success, collision)  # eq. 10-14

        terminated = success | collision
        truncated = (info["step"] >= cfg.max_steps) & ~terminated
        info["truncation"] = truncated.astype(jnp.float32)
        done = (terminated | truncated).astype(jnp.float32)
        metrics = {
            **{f"reward/{k}": v for k, v in terms.items()},
            "success": success.astype(jnp.float32),
            "collision": collision.astype(jnp.float32),
            "goal_distance": distance,
            "clearance": clearance,
            "speed": v,
            "true_position": position,
            "noisy_position": noisy[:2],
        }
        return State(data=data, obs=obs, reward=reward, cost=cost,
                     done=done, metrics=metrics, info=info)

    def state_vector(self, position, yaw, v, w, goal) -> jax.Array:
        """The 8-vector of `STATE_FIELDS` from a (possibly noisy) pose and velocities."""
        delta = goal - position
        dd = jnp.linalg.norm(delta) / self.d_max
        dphi = wrap_angle(jnp.arctan2(delta[1], delta[0]) - yaw) / jnp.pi
        return jnp.stack([dd, dphi, position[0], position[1], jnp.cos(yaw), jnp.sin(yaw), v, w]
                         ).astype(jnp.float32)
