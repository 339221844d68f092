"""MPC-CBF, the paper's non-learning baseline (Sec. III-B 5, ref. [10]; SPEC section 7).

Model-predictive control over a unicycle model, x' = x + v cos(theta) dt,
y' = y + v sin(theta) dt, theta' = theta + w dt, minimising goal-tracking error and control
effort over a short horizon, subject to the discrete-time control-barrier condition
h(s_{k+1}) >= (1 - mu) h(s_k) on the rangefinder's clearance. It acts on what the robot senses,
as the learners do: the goal from the noisy goal features (dd, dphi) of the noisy odometry, the
obstacles from the rangefinder ring (their points in the body frame at the current step, held
fixed over the horizon and re-sensed at every step).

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

Cost: distance to the goal summed over the horizon plus a terminal weight, a heading term
1 - cos(bearing of the goal) (without it a goal behind the robot is a local minimum: turning in
place does not change the distance), and control effort.

h(s) is the clearance of the chassis rectangle at the predicted pose ("box": the smallest
distance from the rectangle to the sensed obstacle points, minus a safety margin), or of its
circumscribed circle ("circle").

Known limit (BENCHMARKS.md): a short-horizon planner with no map gets stuck behind the office's
desk legs and in pockets it cannot turn out of (the robot cannot reverse): most failures are
time-outs, not collisions.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from eirm_jax.errors import invalid
from envs.nav_env import state_indices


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
    margin: float = 0.1
    """Safety margin (m) subtracted from the clearance in h."""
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

    def __post_init__(self):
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
        for f in ("margin", "goal_weight", "terminal_weight", "heading_weight", "effort_weight",
                  "barrier_penalty", "init_std"):
            if not getattr(self, f) >= 0:
                raise invalid(f, getattr(self, f), ">= 0")


@struct.dataclass
class PlanState:
    """The warm start carried between decisions of one episode."""

    mean: jax.Array  # (H, 2) the previous plan, shifted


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

    def init(self) -> PlanState:
        return PlanState(mean=jnp.zeros((self.config.horizon, 2)))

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

    def _cost(self, controls, goal, obstacles, valid):
        c = self.config
        poses = self._rollout(controls)
        dist = jnp.linalg.norm(poses[:, :2] - goal, axis=-1)
        tracking = jnp.sum(dist) + c.terminal_weight * dist[-1]
        # facing the goal: a goal behind the robot is a local minimum of distance alone (turning
        # in place does not change it), which this term removes
        bearing = jnp.arctan2(goal[1] - poses[:, 1], goal[0] - poses[:, 0]) - poses[:, 2]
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
        d = state[self.dd] * self.d_max
        phi = state[self.dphi] * jnp.pi
        goal = d * jnp.stack([jnp.cos(phi), jnp.sin(phi)])  # body frame, from noisy odometry
        valid = ranges < self.max_range
        obstacles = self.mount + ranges[:, None] * jnp.stack(
            [jnp.cos(self.ray_angles), jnp.sin(self.ray_angles)], -1)
        cost_fn = jax.vmap(lambda u: self._cost(u, goal, obstacles, valid))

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
        return best[0], PlanState(mean=shifted)


def make_policy(env, config: MPCCBFConfig = MPCCBFConfig()):
    """(controller, init(E) -> plans, act(plans, obs, rng) -> (actions (E, 2), plans)),
    batched over E episodes."""
    ctrl = MPCCBF(env, config)

    def init(episodes: int) -> PlanState:
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (episodes,) + x.shape), ctrl.init())

    def act(plans, obs, rng):
        keys = jax.random.split(rng, obs["state"].shape[0])
        return jax.vmap(ctrl.act)(plans, obs["state"], obs["ranges"], keys)

    return ctrl, init, act


def reset_plans(plans: PlanState, fresh) -> PlanState:
    """Zero the warm start of episodes that just started (`fresh` (E,) bool)."""
    return plans.replace(mean=jnp.where(jnp.asarray(fresh)[:, None, None], 0.0, plans.mean))


__all__ = ["MPCCBF", "MPCCBFConfig", "PlanState", "box_distance", "make_policy", "reset_plans"]
