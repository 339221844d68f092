"""MPC-CBF, the paper's non-learning baseline (Sec. III-B 5, ref. [10]; SPEC section 7).

Model-predictive control over a unicycle model, x' = x + v cos(theta) dt,
y' = y + v sin(theta) dt, theta' = theta + w dt, minimising goal-tracking error and control
effort over a short horizon, subject to the discrete-time control-barrier condition
h(s_{k+1}) >= (1 - mu) h(s_k) on the rangefinder's clearance. It acts on what the robot senses,
as the learners do: the goal from the noisy goal features (dd, dphi) of the noisy odometry, its
own position from that odometry corrected by the goal marker its camera sees (`GoalSighter`,
`goal_sighting=True`) and by its rangefinder scans matched against the static map
(`ScanMatcher`, `scan_matching=True`), the obstacles from the rangefinder ring (their points in
the body frame at the current step, held fixed over the horizon and re-sensed at every step).

Optimiser: the cross-entropy method over control sequences (a sampling method). Why sampling: the
barrier is a minimum over 64 ray points of a box distance, non-smooth and often active, where a
gradient method needs care at every kink; CEM only evaluates the cost, vectorises over samples,
horizon and obstacle points as array dimensions, and runs under `vmap` over episodes with a fixed
amount of work per step (jit-friendly). Feasibility comes first: a plan that breaks the barrier
condition anywhere on the horizon pays a constant larger than any tracking cost plus a penalty
per unit of violation, so a plan that keeps it always beats one that breaks it, and stopping (a
plan among the fixed candidates) always keeps it. Besides the sampled plans, 25 constant-control
plans (turning in place, arcs, straight lines) are scored at every decision. The first control of
the best plan found runs (receding horizon); the sampling distribution is warm-started from the
previous plan shifted by one step.

Cost: the goal-tracking error summed over the horizon plus a terminal weight, a heading term,
and control effort. The tracking error is, by default (`route=True`), the cost-to-go along a
route: a shortest-path field over a 0.1 m grid of the scene's static map (`RouteMap`, computed
once per episode for its goal), read at the predicted poses placed by the robot's noisy
odometry; the heading term is 1 - cos of the angle to the field's descent direction. This is
the usual pairing of a local MPC-CBF with a global planner, and it gives the controller the
static map, which the learners do not have (NOTES.md). With `route=False` the error is the
straight-line distance and the heading term faces the goal (without it a goal behind the robot
is a local minimum: turning in place does not change the distance); a short horizon then stalls
behind desks and in pockets the robot cannot turn out of (it cannot reverse).

h(s) is the clearance of the chassis rectangle at the predicted pose ("box": the smallest
distance from the rectangle to the sensed obstacle points, minus a safety margin), or of its
circumscribed circle ("circle").

Measured (BENCHMARKS.md): office level 0, 32 episodes, SR 0.53 without the route, 0.94 with it
(margin 0.05 m), no collisions either way; 100 episodes with goal sighting (64 x 80 camera):
SR 0.87 / 0.44 / 0.46 at levels 0 / 1 / 2, against 0.94 / 0.04 / 0.05 on odometry alone; with
scan matching as well, SR 0.89 / 0.91 / 0.89 (0.90 / 0.91 / 0.90 at 128 x 160; paper 0.93 /
0.87 / 0.77).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from eirm_jax.errors import invalid
from envs.nav_env import state_indices
from envs.noise import POSITION


@dataclasses.dataclass(frozen=True)
class MPCCBFConfig:
    """The controller's settings."""

    horizon: int = 12
    """Prediction steps (of the env's control period, 0.1 s)."""
    samples: int = 256
    """Control sequences per CEM iteration."""
    iterations: int = 4
    """CEM iterations per decision."""
    elites: int = 24
    """Sequences the distribution is refitted to."""
    mu: float = 0.3
    """CBF decay rate: h(s_{k+1}) >= (1 - mu) h(s_k), 0 < mu <= 1."""
    margin: float = 0.05
    """Safety margin (m) subtracted from the clearance in h (0.1 left a robot that starts
    close to a desk unable to move: SR 0.81 against 0.94 on 32 office episodes)."""
    footprint: str = "box"
    """The robot's shape in h: "circle", the chassis rectangle's circumscribed circle (turning
    in place never changes h, so a robot that stopped can always turn away: no corner
    deadlocks), or "box", the rectangle itself (tighter; it can wedge itself in a corner)."""
    goal_weight: float = 1.0
    """Weight of the distance to the goal, summed over the horizon."""
    terminal_weight: float = 4.0
    """Extra weight of the distance at the horizon's end (in units of one step's)."""
    heading_weight: float = 1.0
    """Weight of 1 - cos(bearing of the goal from the predicted heading), summed."""
    effort_weight: float = 0.05
    """Weight of the squared controls (normalised to [-1, 1])."""
    barrier_penalty: float = 1e4
    """Cost per unit of barrier violation (and per step with h < 0)."""
    init_std: float = 0.6
    """Initial std of the sampling distribution (normalised controls)."""
    route: bool = True
    """Track the goal along a route: the goal-tracking error is the cost-to-go over a grid of
    the scene's static map (obstacles inflated by the chassis half-width and `route_margin`),
    computed once per episode for its goal, at the robot's noisy odometry pose; the heading term
    follows the route's descent direction. False: the straight-line distance (no map; a short
    horizon then stalls behind obstacles)."""
    route_spacing: float = 0.1
    """Grid spacing of the route map (m)."""
    route_margin: float = 0.04
    """Clearance beyond the chassis half-width that a free route cell needs (m)."""
    route_tight_cost: float = 20.0
    """Cost per metre, relative to a free cell's, of a tight cell: one whose clearance is
    below the free one's but at least the chassis half-width less `route_margin`. Tight
    cells keep narrow passages (where the grid's inflation would close them) on the map at a
    price; cells with less clearance are blocked."""

    goal_sighting: bool = True
    """Localise with the goal marker the camera sees (the learners see it too): the green
    post's pixels give its bearing (their mean azimuth) and its range (from the elevation of
    its top, a known height above the camera), hence where the robot stands, the goal being
    known in the world. The controller then plans from its own position estimate, a small
    filter: dead reckoning with the measured speed and the (noise-free) heading, pulled
    toward each sighting by `sighting_gain` and toward the odometry, less the bias the
    sightings estimate, by `odometry_gain`. Needs the camera (an env with render=True).
    False: the raw odometry (levels 1 and 2, whose bias exceeds the success radius, then
    fail by construction)."""
    sighting_gain: float = 0.5
    """Pull of a sighting on the position estimate, in (0, 1] (1 at the first sighting)."""
    odometry_gain: float = 0.1
    """Pull of the bias-corrected odometry on the position estimate, in [0, 1]."""
    sighting_pixels: int = 3
    """Marker pixels a frame needs to count as a sighting."""
    sighting_range: tuple = (0.7, 6.0)
    """Ranges (m) at which a sighting counts: nearer, the post's top leaves the rows that
    resolve it and its range estimate degrades (measured: bias errors of 1 m and more below
    0.5 m); farther, a pixel spans too much range."""

    scan_matching: bool = True
    """Localise against the static map with the rangefinder ring as well (a likelihood field,
    as AMCL's: the distance from each beam's end point to the nearest static footprint). Two
    parts: a histogram over the odometry's position bias, on a grid inside the bias interval
    the episode's localisation source declares, accumulating every scan's and every goal
    sighting's evidence (the bias is constant over an episode); and a local refinement of the
    position estimate by the scan at each step. False: the marker alone corrects the odometry."""
    scan_spacing: float = 0.2
    """Grid spacing of the bias hypotheses (m)."""
    scan_reach: float = 3.6
    """Half-width of the bias grid (m); the declared interval cuts it further."""
    scan_sigma: float = 0.1
    """Std of a beam end point's distance to the map at the right pose (m): the map's
    resolution and what the 2-D footprints leave out."""
    scan_outlier: float = 0.1
    """Weight of the uniform part of a beam's likelihood (a pedestrian, a mismatch)."""
    scan_beams: float = 4.0
    """Independent beams one scan counts for (the ring's beams are correlated: weighting all
    64 as independent makes the histogram overconfident)."""
    scan_confidence: float = 0.6
    """Posterior mass within 0.5 m of the histogram's mode above which its bias is used."""
    scan_gain: float = 0.5
    """Pull of the local scan refinement on the position estimate, in [0, 1]."""
    scan_window: float = 0.4
    """Half-width of the local refinement's window around the predicted position (m)."""

    def __post_init__(self):
        if not 0 < self.sighting_gain <= 1:
            raise invalid("sighting_gain", self.sighting_gain, "0 < sighting_gain <= 1")
        if not 0 <= self.odometry_gain <= 1:
            raise invalid("odometry_gain", self.odometry_gain, "0 <= odometry_gain <= 1")
        if not 0 <= self.sighting_range[0] < self.sighting_range[1]:
            raise invalid("sighting_range", self.sighting_range, "(near, far) with 0 <= near < far")
        if not 0 <= self.scan_gain <= 1:
            raise invalid("scan_gain", self.scan_gain, "0 <= scan_gain <= 1")
        if not 0 < self.scan_confidence <= 1:
            raise invalid("scan_confidence", self.scan_confidence, "0 < scan_confidence <= 1")
        for f in ("scan_spacing", "scan_reach", "scan_sigma", "scan_beams", "scan_window"):
            if not getattr(self, f) > 0:
                raise invalid(f, getattr(self, f), "> 0")
        if not 0 < self.scan_outlier < 1:
            raise invalid("scan_outlier", self.scan_outlier, "0 < scan_outlier < 1")
        if not isinstance(self.sighting_pixels, int) or self.sighting_pixels <= 0:
            raise invalid("sighting_pixels", self.sighting_pixels, "a positive integer")
        for f in ("horizon", "samples", "iterations", "elites"):
            v = getattr(self, f)
            if not isinstance(v, int) or v <= 0:
                raise invalid(f, v, "a positive integer")
        if self.elites > self.samples:
            raise invalid("elites", self.elites, f"<= samples ({self.samples})")
        if self.samples < 26:
            raise invalid("samples", self.samples, ">= 26 (the mean and 25 primitives)")
        if self.footprint not in ("circle", "box"):
            raise invalid("footprint", self.footprint, "circle or box")
        if not 0 < self.mu <= 1:
            raise invalid("mu", self.mu, "0 < mu <= 1")
        if not self.route_spacing > 0:
            raise invalid("route_spacing", self.route_spacing, "> 0")
        if not self.route_tight_cost >= 1:
            raise invalid("route_tight_cost", self.route_tight_cost, ">= 1")
        for f in ("margin", "goal_weight", "terminal_weight", "heading_weight", "effort_weight",
                  "barrier_penalty", "init_std", "route_margin"):
            if not getattr(self, f) >= 0:
                raise invalid(f, getattr(self, f), ">= 0")


@struct.dataclass
class PlanState:
    """The warm start carried between decisions of one episode, and its route map."""

    mean: jax.Array  # (H, 2) the previous plan, shifted
    cost_to_go: jax.Array  # (nx, ny) metres to the episode's goal over the route grid; (1, 1)
    # zeros without a route
    position: jax.Array  # (2,) the controller's position estimate (world, m; goal sighting)
    bias: jax.Array  # (2,) the odometry's position bias, the mean over the sightings (m)
    sightings: jax.Array  # () frames of this episode in which the goal marker was seen
    started: jax.Array  # () whether `position` has been initialised (at the first step)
    log_belief: jax.Array  # (M,) log posterior over the bias grid, up to a constant (scan
    # matching); (1,) zeros without it
    located: jax.Array  # () whether the bias histogram has been confident yet


class GoalSighter:
    """Finds the goal marker (a green post) in the fisheye frame: its bearing and range from
    the camera, by colour, with the camera's geometry (envs.camera's equidistant model)."""

    def __init__(self, env):
        from envs.camera import fisheye_directions, focal_length

        cfg = env.config
        dirs = fisheye_directions(cfg.image_height, cfg.image_width, cfg.fov_deg)
        self.azimuth = jnp.asarray(np.arctan2(dirs[:, 1], dirs[:, 0]), jnp.float32)
        self.elevation = jnp.asarray(np.arcsin(np.clip(dirs[:, 2], -1, 1)), jnp.float32)
        geoms = env.geometry.goal_geoms
        if len(geoms) != 1:
            raise ValueError(f"goal sighting needs one goal-marker geom; the scene has "
                             f"{len(geoms)}")
        radius, half = (float(v) for v in env.mj_model.geom_size[geoms[0], :2])
        self.rgb = np.asarray(env.mj_model.geom_rgba[geoms[0], :3], np.float32)
        # the marker stands on its mocap body, placed at 0.6 m (envs.nav_env), a capsule
        self.height_above_camera = 0.6 + half + radius - float(env.camera_offset[2])
        self.camera_xy = jnp.asarray(env.camera_offset[:2], jnp.float32)
        # the topmost marker pixel's centre lies on average half a pixel below the marker's top
        self.half_pixel = 0.5 / focal_length(cfg.image_width, cfg.fov_deg)

    def sight(self, frame: jax.Array):
        """(seen pixels, bearing (rad, camera frame), range (m)) of the marker in one frame
        (H, W, 3) uint8. A pixel is the marker's when its green exceeds both other channels by
        a factor of 3 and by 30 levels: the marker is (0.10, 0.95, 0.20), the greenest other
        colour of the scenes (0.20, 0.55, 0.25) is 2.2 times greener than it is red."""
        f = frame.reshape(-1, 3).astype(jnp.float32)
        other = jnp.maximum(f[:, 0], f[:, 2])
        mask = (f[:, 1] > 3.0 * other) & (f[:, 1] - other > 30.0)
        count = jnp.sum(mask)
        w = mask.astype(jnp.float32)
        bearing = jnp.arctan2(jnp.sum(w * jnp.sin(self.azimuth)),
                              jnp.sum(w * jnp.cos(self.azimuth)))
        top = jnp.max(jnp.where(mask, self.elevation, -jnp.pi)) + self.half_pixel
        distance = self.height_above_camera / jnp.tan(jnp.clip(top, 1e-2, 1.5))
        return count, bearing, distance


MIN_BEAMS = 8
"""Beams that must hit something for a scan to count as evidence (scan matching)."""


def _cell_grid(bounds, spacing: float, margin: float = 0.0):
    """A grid of square cells over `bounds` (x0, x1, y0, y1) widened by `margin` on each side:
    (origin (2,), shape (nx, ny), cell centres (nx * ny, 2), x-major)."""
    x0, x1, y0, y1 = bounds
    x0, y0, x1, y1 = x0 - margin, y0 - margin, x1 + margin, y1 + margin
    shape = (int(np.ceil((x1 - x0) / spacing)), int(np.ceil((y1 - y0) / spacing)))
    xs = x0 + (np.arange(shape[0]) + 0.5) * spacing
    ys = y0 + (np.arange(shape[1]) + 0.5) * spacing
    centres = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    return np.array([x0, y0], np.float32), shape, centres


def _cell_of(points, origin, spacing: float, shape):
    """Integer cell indices (..., 2) of world points, clipped to the grid (outside: its edge)."""
    ij = jnp.floor((points - origin) / spacing).astype(jnp.int32)
    return jnp.clip(ij, 0, jnp.array(shape) - 1)


def _offsets(spacing: float, half: float) -> jax.Array:
    """The (M, 2) square grid of 2-D offsets at `spacing` within +-`half`, zero included."""
    g = spacing * np.arange(-int(round(half / spacing)), int(round(half / spacing)) + 1)
    return jnp.asarray(np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2),
                       jnp.float32)


class ScanMatcher:
    """The static map as a likelihood field for the rangefinder ring (the "likelihood field"
    range model of AMCL): a grid of each point's distance to the nearest static footprint,
    capped at `cap`, read at the beams' end points for a hypothesised robot position."""

    def __init__(self, env, spacing: float = 0.05, margin: float = 1.0, cap: float = 1.0):
        self.spacing = float(spacing)
        self.origin, self.shape, centres = _cell_grid(env.geometry.bounds, spacing, margin)
        field = np.minimum(env.geometry.clearance(centres), cap).reshape(self.shape)
        self.field = jnp.asarray(field, jnp.float32)
        angles = np.asarray(env.rangefinder.angles)
        self.directions = jnp.asarray(np.stack([np.cos(angles), np.sin(angles)], -1), jnp.float32)
        self.mount = jnp.asarray(env.rangefinder_offset[:2], jnp.float32)
        self.max_range = env.rangefinder.max_range

    def distance(self, points):
        """The field at world points (..., 2), nearest cell (outside the grid: its edge)."""
        ij = _cell_of(points, self.origin, self.spacing, self.shape)
        return self.field[ij[..., 0], ij[..., 1]]

    def log_likelihood(self, positions, heading, ranges, sigma, outlier):
        """(mean log-likelihood per beam of the scan `ranges` (R,) at each robot position
        (N, 2) with heading `heading`, number of beams that hit something). A beam's
        likelihood is exp(-d^2 / 2 sigma^2) + outlier, d its end point's distance to the map;
        beams at the maximum range (no hit) are left out."""
        valid = ranges < self.max_range
        ends = to_world(self.mount + ranges[:, None] * self.directions, heading)  # (R, 2)
        d = self.distance(positions[:, None, :] + ends[None])  # (N, R)
        ll = jnp.log(jnp.exp(-0.5 * jnp.square(d / sigma)) + outlier)
        beams = jnp.sum(valid)
        return jnp.sum(jnp.where(valid, ll, 0.0), -1) / jnp.maximum(beams, 1), beams


class RouteMap:
    """A grid over the scene's static obstacles and the cost-to-go to a goal on it.

    Free cells are those whose centre is at least `radius` from every static footprint
    (`envs.scene.SceneGeometry.clearance`), tight ones at least `tight_radius` (entering one
    costs `tight_cost` per metre), the rest are blocked. The cost-to-go is the 8-connected
    shortest path length from the goal's cell (a step costs its length times the entered
    cell's factor), by repeated relaxation (a fixed number of sweeps, enough for any path on
    the grid), so it has no local minimum but the goal; blocked and cut-off cells take the
    largest finite value plus a penalty, so a predicted pose inside an obstacle costs more than
    any reachable one. `lookup` interpolates it bilinearly at world points."""

    def __init__(self, geometry, radius: float, spacing: float, tight_radius=None,
                 tight_cost: float = 1.0):
        self.spacing = float(spacing)
        self.origin, self.shape, centres = _cell_grid(geometry.bounds, spacing)
        clearance = geometry.clearance(centres).reshape(self.shape)
        tight = radius if tight_radius is None else min(tight_radius, radius)
        self.free = clearance >= tight  # traversable
        self.factor = np.where(clearance >= radius, 1.0, tight_cost).astype(np.float32)
        self.sweeps = 2 * (self.shape[0] + self.shape[1])

    def cell(self, point):
        return _cell_of(point, self.origin, self.spacing, self.shape)

    def cost_to_go(self, goal: jax.Array) -> jax.Array:
        """(nx, ny) path length (m) from each cell to the goal (world (2,))."""
        big = np.float32(1e6)
        free = jnp.asarray(self.free)
        i, j = self.cell(goal)
        seed = jnp.full(self.shape, big).at[i, j].set(0.0)
        free = free.at[i, j].set(True)  # the goal's own cell, whatever its clearance
        s = self.spacing
        steps = [(di, dj, s * float(np.hypot(di, dj))) for di in (-1, 0, 1) for dj in (-1, 0, 1)
                 if (di, dj) != (0, 0)]

        factor = jnp.asarray(self.factor)

        def sweep(_, d):
            padded = jnp.pad(d, 1, constant_values=big)
            best = d
            for di, dj, c in steps:
                nb = jax.lax.dynamic_slice(padded, (1 + di, 1 + dj), self.shape)
                best = jnp.minimum(best, nb + c * factor)
            return jnp.where(free, best, big)

        d = jax.lax.fori_loop(0, self.sweeps, sweep, seed)
        reachable = d < big
        top = jnp.max(jnp.where(reachable, d, 0.0))
        return jnp.where(reachable, d, top + 2.0)

    def lookup(self, field: jax.Array, points: jax.Array) -> jax.Array:
        """Bilinear interpolation of `field` at world points (..., 2)."""
        u = (points - self.origin) / self.spacing - 0.5
        u = jnp.clip(u, 0.0, jnp.array(self.shape, jnp.float32) - 1.001)
        i0 = jnp.floor(u).astype(jnp.int32)
        f = u - i0
        i, j = i0[..., 0], i0[..., 1]
        fx, fy = f[..., 0], f[..., 1]
        return ((1 - fx) * (1 - fy) * field[i, j] + fx * (1 - fy) * field[i + 1, j]
                + (1 - fx) * fy * field[i, j + 1] + fx * fy * field[i + 1, j + 1])


def to_world(v, heading):
    """Body-frame vectors (..., 2) in world axes, for a robot heading `heading` (rad)."""
    c, s = jnp.cos(heading), jnp.sin(heading)
    return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def box_distance(points, half_length: float, half_width: float):
    """Distance from body-frame points (..., 2) to a centred rectangle (0 inside)."""
    outside = jnp.maximum(jnp.abs(points) - jnp.array([half_length, half_width]), 0.0)
    return jnp.linalg.norm(outside, axis=-1)


class MPCCBF:
    """The controller for one env's geometry; `act` is pure and vmaps over episodes."""

    def __init__(self, env, config: MPCCBFConfig = MPCCBFConfig()):
        self.env = env
        self.config = config
        cfg = env.config
        self.dt = cfg.control_dt
        self.v_max, self.w_max = cfg.max_linear_velocity, cfg.max_angular_velocity
        self.half_length, self.half_width = env.chassis_half
        self.d_max = env.d_max
        rf = env.rangefinder
        self.ray_angles = jnp.asarray(rf.angles)
        self.max_range = rf.max_range
        self.mount = jnp.asarray(env.rangefinder_offset[:2])
        self.dd, self.dphi = state_indices("goal_distance", "goal_heading")
        self.px, self.py, self.hc, self.hs = state_indices("position_x", "position_y",
                                                           "heading_cos", "heading_sin")
        self.v_index = state_indices("linear_velocity")[0]
        self.sighter = None
        if config.goal_sighting:
            if env.camera is None or not env.config.goal_marker:
                raise ValueError("MPCCBFConfig(goal_sighting=True) needs the camera and the goal "
                                 "marker (an env with render=True, goal_marker=True); "
                                 "goal_sighting=False plans on odometry alone")
            self.sighter = GoalSighter(env)
        self.matcher = None
        if config.scan_matching:
            self.matcher = ScanMatcher(env)
            self.hypotheses = _offsets(config.scan_spacing, config.scan_reach)  # the bias grid
            self.window = _offsets(0.1, config.scan_window)  # the local refinement's
        self.route = (RouteMap(env.geometry, self.half_width + config.route_margin,
                               config.route_spacing, self.half_width - config.route_margin,
                               config.route_tight_cost) if config.route else None)

    def _pose_and_goal(self, state, position=None):
        """The noisy odometry pose (x, y, heading) and the goal in the body frame and the world
        (the goal features are relative to the noisy position, so the world goal is exact).
        With `position`, the pose is there instead, and the body-frame goal follows."""
        d = state[self.dd] * self.d_max
        phi = state[self.dphi] * jnp.pi
        goal = d * jnp.stack([jnp.cos(phi), jnp.sin(phi)])
        heading = jnp.arctan2(state[self.hs], state[self.hc])
        odometry = jnp.stack([state[self.px], state[self.py]])
        world_goal = odometry + to_world(goal, heading)
        if position is None:
            return odometry, heading, goal, world_goal
        return position, heading, to_world(world_goal - position, -heading), world_goal

    def init(self, state=None) -> PlanState:
        """The plan of a new episode; with a route, `state` (the episode's first noisy state)
        gives the goal the cost-to-go is computed for."""
        mean = jnp.zeros((self.config.horizon, 2))
        belief = jnp.zeros(self.hypotheses.shape[:1] if self.matcher is not None else (1,))
        fresh = dict(position=jnp.zeros(2), bias=jnp.zeros(2),
                     sightings=jnp.zeros((), jnp.int32), started=jnp.zeros((), bool),
                     log_belief=belief, located=jnp.zeros((), bool))
        if self.route is None:
            return PlanState(mean=mean, cost_to_go=jnp.zeros((1, 1)), **fresh)
        if state is None:
            raise ValueError("MPC-CBF with a route needs the episode's first state in init")
        goal = self._pose_and_goal(state)[3]
        return PlanState(mean=mean, cost_to_go=self.route.cost_to_go(goal), **fresh)

    @property
    def localises(self) -> bool:
        """Whether the controller keeps its own position estimate (`correct` runs each step)."""
        return self.sighter is not None or self.matcher is not None

    def correct(self, plan: PlanState, state, frame=None, ranges=None, noise_model=None):
        """The plan's position estimate moved to this step, with this frame's sighting of the
        goal marker (`MPCCBFConfig.goal_sighting`; `frame` (H, W, 3)) and this scan's match
        against the map (`MPCCBFConfig.scan_matching`; `ranges` (R,) and the episode's declared
        error model `noise_model`, an `envs.noise.NoiseModel`)."""
        c = self.config
        odometry, heading, _, world_goal = self._pose_and_goal(state)
        # dead reckoning over the last control period, with the measured speed
        moved = plan.position + state[self.v_index] * self.dt * jnp.stack(
            [jnp.cos(heading), jnp.sin(heading)])
        position = jnp.where(plan.started, moved, odometry)
        n, bias, log_belief = plan.sightings, plan.bias, plan.log_belief
        ok = jnp.zeros((), bool)
        gain = jnp.asarray(c.odometry_gain, jnp.float32)
        located = plan.located
        if self.sighter is not None:
            count, bearing, distance = self.sighter.sight(frame)
            seen = distance * jnp.stack([jnp.cos(bearing), jnp.sin(bearing)])  # camera frame
            sighted = world_goal - to_world(self.sighter.camera_xy + seen, heading)
            lo, hi = c.sighting_range
            ok = (count >= c.sighting_pixels) & (distance >= lo) & (distance <= hi)
            n = n + ok.astype(jnp.int32)
            bias = jnp.where(ok, bias + (odometry - sighted - bias) / jnp.maximum(n, 1), bias)
        anchor = jnp.where(n > 0, odometry - bias, odometry)
        if self.matcher is not None:
            std = jnp.max(noise_model.std_high[POSITION])  # the declared per-step noise
            # the bias histogram: each hypothesis b puts the robot at odometry - b, up to the
            # per-step noise, which widens the beams' likelihood
            ll, beams = self.matcher.log_likelihood(
                odometry - self.hypotheses, heading, ranges,
                jnp.sqrt(c.scan_sigma ** 2 + std ** 2), c.scan_outlier)
            log_belief = log_belief + jnp.where(beams >= MIN_BEAMS, c.scan_beams * ll, 0.0)
            if self.sighter is not None:  # a sighting measures the bias directly
                var = std ** 2 + 0.3 ** 2
                d2 = jnp.sum(jnp.square(self.hypotheses - (odometry - sighted)), -1)
                log_belief = log_belief + jnp.where(ok, -0.5 * d2 / var, 0.0)
            half = 0.5 * c.scan_spacing
            inside = jnp.all((self.hypotheses >= noise_model.bias_low[POSITION] - half)
                             & (self.hypotheses <= noise_model.bias_high[POSITION] + half), -1)
            logp = jnp.where(inside, log_belief, -jnp.inf)
            log_belief = log_belief - jnp.max(logp)  # keeps it bounded; the posterior is the same
            p = jax.nn.softmax(logp)
            mode = self.hypotheses[jnp.argmax(logp)]
            near = p * (jnp.linalg.norm(self.hypotheses - mode, axis=-1) <= 0.5)
            mass = jnp.sum(near)
            estimate = near @ self.hypotheses / jnp.maximum(mass, 1e-12)
            confident = mass >= c.scan_confidence
            anchor = jnp.where(confident, odometry - estimate, anchor)
            gain = jnp.where(confident & ~located, 1.0, gain)  # first located: move there
            located = located | confident
        position = position + gain * (anchor - position)
        if self.matcher is not None:
            # the local refinement: the scan's posterior over a window around the prediction
            # (a Gaussian prior of 0.2 m on the prediction's error), its mean
            cand = position + self.window
            ll, beams = self.matcher.log_likelihood(cand, heading, ranges, c.scan_sigma,
                                                    c.scan_outlier)
            prior = -0.5 * jnp.sum(jnp.square(self.window), -1) / 0.2 ** 2
            w = jax.nn.softmax(c.scan_beams * ll + prior)
            refined = w @ cand
            position = jnp.where(beams >= MIN_BEAMS,
                                 position + c.scan_gain * (refined - position), position)
        if self.sighter is not None:
            gain = jnp.where(plan.sightings == 0, 1.0, c.sighting_gain)
            position = jnp.where(ok, position + gain * (sighted - position), position)
        return plan.replace(position=position, bias=bias, sightings=n,
                            started=jnp.ones((), bool), log_belief=log_belief, located=located)

    def _rollout(self, controls):
        """Poses (H, 3) in the current body frame from normalised controls (H, 2)."""
        v = (jnp.clip(controls[:, 0], -1, 1) + 1.0) * 0.5 * self.v_max
        w = jnp.clip(controls[:, 1], -1, 1) * self.w_max

        def step(pose, vw):
            x, y, th = pose
            nxt = jnp.stack([x + vw[0] * jnp.cos(th) * self.dt, y + vw[0] * jnp.sin(th) * self.dt,
                             th + vw[1] * self.dt])
            return nxt, nxt

        _, poses = jax.lax.scan(step, jnp.zeros(3), jnp.stack([v, w], -1))
        return poses

    def _barrier(self, poses, obstacles, valid):
        """h at the current pose and each predicted one: (H + 1,)."""
        poses = jnp.concatenate([jnp.zeros((1, 3)), poses], 0)
        rel = obstacles[None] - poses[:, None, :2]  # (H + 1, R, 2)
        c, s = jnp.cos(poses[:, 2])[:, None], jnp.sin(poses[:, 2])[:, None]
        local = jnp.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]],
                          -1)
        if self.config.footprint == "circle":
            shape = jnp.linalg.norm(local, axis=-1) - jnp.hypot(self.half_length, self.half_width)
        else:
            shape = box_distance(local, self.half_length, self.half_width)
        dist = jnp.where(valid[None], shape, jnp.inf)
        return jnp.minimum(jnp.min(dist, axis=1), self.max_range) - self.config.margin

    def _cost(self, controls, goal, obstacles, valid, route=None):
        """`route`: (cost-to-go field, noisy world position, heading, descent direction in the
        body frame) when tracking along the route map."""
        c = self.config
        poses = self._rollout(controls)
        if route is None:
            dist = jnp.linalg.norm(poses[:, :2] - goal, axis=-1)
            # facing the goal: a goal behind the robot is a local minimum of distance alone
            # (turning in place does not change it), which this term removes
            bearing = jnp.arctan2(goal[1] - poses[:, 1], goal[0] - poses[:, 0]) - poses[:, 2]
        else:
            field, position, heading, descent = route
            dist = self.route.lookup(field, position + to_world(poses[:, :2], heading))
            bearing = descent - poses[:, 2]  # along the route's steepest descent
        tracking = jnp.sum(dist) + c.terminal_weight * dist[-1]
        tracking = tracking + c.heading_weight * jnp.sum(1.0 - jnp.cos(bearing))
        effort = jnp.sum(controls ** 2)
        h = self._barrier(poses, obstacles, valid)
        violation = jnp.maximum((1.0 - c.mu) * h[:-1] - h[1:], 0.0)  # discrete CBF condition
        crash = jnp.maximum(-h[1:], 0.0)  # a collision costs most
        # feasibility first: any plan that keeps the condition beats every plan that breaks it
        broken = jnp.any(violation > 1e-6)
        return (c.goal_weight * tracking + c.effort_weight * effort
                + c.barrier_penalty * (broken + jnp.sum(violation) + 10.0 * jnp.sum(crash)))

    def primitives(self):
        """Constant-control plans (normalised v x w on a 5 x 5 grid) tried at every decision
        besides the sampled ones: turning in place and the arcs that escape a corner are always
        among the candidates."""
        grid = jnp.linspace(-1.0, 1.0, 5)
        vw = jnp.stack(jnp.meshgrid(grid, grid, indexing="ij"), -1).reshape(-1, 2)
        return jnp.broadcast_to(vw[:, None], (vw.shape[0], self.config.horizon, 2))

    def act(self, plan: PlanState, state, ranges, rng):
        """One decision for one episode: (plan, noisy state (S,), ranges (num_rays,), key) ->
        (action in [-1, 1]^2, next plan)."""
        c = self.config
        # the position estimate of the goal sightings, or the noisy odometry without them
        position, heading, goal, _ = self._pose_and_goal(
            state, plan.position if self.localises else None)
        valid = ranges < self.max_range
        obstacles = self.mount + ranges[:, None] * jnp.stack(
            [jnp.cos(self.ray_angles), jnp.sin(self.ray_angles)], -1)
        route = None
        if self.route is not None:
            # the descent direction of the cost-to-go at the current pose (central differences
            # over one grid cell), in the body frame
            e = self.route.spacing
            f = lambda p: self.route.lookup(plan.cost_to_go, p)  # noqa: E731
            ex, ey = jnp.array([e, 0.0]), jnp.array([0.0, e])
            grad = jnp.stack([f(position + ex) - f(position - ex),
                              f(position + ey) - f(position - ey)])
            descent = jnp.arctan2(-grad[1], -grad[0]) - heading
            route = (plan.cost_to_go, position, heading, descent)
        cost_fn = jax.vmap(lambda u: self._cost(u, goal, obstacles, valid, route))

        fixed = self.primitives()

        def cem(carry, k):
            mean, std, best_u, best_cost = carry
            u = jnp.clip(mean + std * jax.random.normal(k, (c.samples,) + mean.shape), -1.0, 1.0)
            u = u.at[0].set(mean)  # the current mean is always a candidate
            u = u.at[1:1 + fixed.shape[0]].set(fixed)
            costs = cost_fn(u)
            order = jnp.argsort(costs)
            elite = u[order[:c.elites]]
            better = costs[order[0]] < best_cost
            best_u = jnp.where(better, u[order[0]], best_u)
            best_cost = jnp.minimum(costs[order[0]], best_cost)
            return (elite.mean(0), elite.std(0) + 1e-3, best_u, best_cost), None

        std = jnp.full_like(plan.mean, c.init_std)
        (_, _, best, _), _ = jax.lax.scan(cem, (plan.mean, std, plan.mean, jnp.inf),
                                          jax.random.split(rng, c.iterations))
        shifted = jnp.concatenate([best[1:], best[-1:]], 0)
        return best[0], plan.replace(mean=shifted)


def make_policy(env, config: MPCCBFConfig = MPCCBFConfig()):
    """(controller, init(E) -> plans, act(plans, obs, rng) -> (actions (E, 2), plans)),
    batched over E episodes."""
    ctrl = MPCCBF(env, config)

    def init(episodes: int, obs=None) -> PlanState:
        """The episodes' first plans; with a route, from their first observations `obs`."""
        if ctrl.route is None:
            return jax.tree.map(lambda x: jnp.broadcast_to(x, (episodes,) + x.shape), ctrl.init())
        if obs is None:
            raise ValueError("MPC-CBF with a route needs the episodes' first observations")
        return jax.vmap(ctrl.init)(obs["state"])

    def act(plans, obs, rng, noise_model=None):
        """`noise_model`: the episodes' declared error models (`info["noise_model"]`), which
        scan matching needs."""
        keys = jax.random.split(rng, obs["state"].shape[0])
        if ctrl.localises:
            if ctrl.matcher is not None and noise_model is None:
                raise ValueError("MPC-CBF with scan_matching=True needs the episodes' "
                                 "noise_model (info['noise_model']) in act")
            frames = obs["image"][:, -1] if ctrl.sighter is not None else None  # the newest
            plans = jax.vmap(ctrl.correct)(plans, obs["state"], frames, obs["ranges"],
                                           noise_model)
        return jax.vmap(ctrl.act)(plans, obs["state"], obs["ranges"], keys)

    return ctrl, init, act


__all__ = ["GoalSighter", "MPCCBF", "MPCCBFConfig", "PlanState", "RouteMap", "ScanMatcher",
           "box_distance", "make_policy"]
