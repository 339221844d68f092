"""A picture a person can look at: the fisheye view beside a top-down map of the scene.

    python -m envs.render --scene office --out docs/office.png [--seed 0] [--pose auto]
    python -m envs.render --scene maze --out maze.png --pose=-1.2,0.3,90   # x (m), y (m), yaw (deg)
    python -m envs.render --scene office --out office.png --pose reset --steps 10

The map shows every geom's footprint (obstacles the chassis can hit darker than overhanging parts
such as desk tops), the free start and goal points, the robot (black outline, blue ring, orange
heading arrow), the goal (red star; the green post in the camera view), the rangefinder ring and
the pedestrians with their lanes. The legend sits outside the map, so nothing covers it.

Where the robot stands (`--pose`):

- `auto` (the default): a pose chosen for the picture, not an episode start. The goal and the
  pedestrians are those of the episode that `--seed` draws. The candidates are the free points of
  the whole scene (a 0.25 m grid at least `start_clearance` from the static obstacles, 0.8 m from
  every pedestrian) times 36 headings. From the camera mount of each candidate a fan of 25
  horizontal rays spans the central 120 degrees of the view; the score is their mean depth, each
  capped at 6 m, so a robot facing a wall at 20 cm scores about 0.2 and one looking down an
  aisle about 6. Only candidates that see the goal post are kept: a ray from the camera to the
  post hits the post first, the post lies within 60 degrees of the heading, and it is 1.5-6 m
  away. The best score wins (ties: the first in grid order, so the choice is deterministic); if
  no candidate sees the goal, the best score alone decides and the command says so. The chosen
  pose is printed as a `--pose` value that reproduces it.
- `reset`: the episode start that `--seed` draws (random position in the start region, random
  heading), as an episode would begin.
- `x,y,yaw`: position in metres, heading in degrees (0 = +x, counter-clockwise). A value that is
  not three numbers, or a position outside the scene or closer than `start_clearance` to a static
  obstacle, is refused with a one-line error naming it (exit status 2). A value starting with a
  minus sign needs the `--pose=...` form.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import jax
import jax.numpy as jnp
import numpy as np

from envs.errors import invalid

FAN_HALF_ANGLE_DEG = 60.0  # the central part of the 210-degree view that the score reads
FAN_RAYS = 25
DEPTH_CAP = 6.0  # m: beyond this a view is "open" whatever its length
HEADINGS = 36
CANDIDATE_SPACING = 0.25  # m
GOAL_DISTANCE = (1.5, 6.0)  # m: the post is seen, neither filling the view nor a few pixels
MOVER_CLEARANCE = 0.8  # m from a pedestrian's centre to the robot's centre


@dataclasses.dataclass(frozen=True)
class ChosenPose:
    """A pose for the picture and why it was chosen."""

    x: float
    y: float
    yaw: float  # radians
    mean_depth: float  # m, over the central fan (capped at DEPTH_CAP)
    goal_in_view: bool

    def as_argument(self) -> str:
        return f"{self.x:.2f},{self.y:.2f},{np.degrees(self.yaw):.0f}"


def parse_pose(text: str, env) -> tuple[float, float, float]:
    """`x,y,yaw` (m, m, degrees) -> (x, y, yaw in radians); ValueError naming `text`."""
    parts = text.split(",")
    try:
        if len(parts) != 3:
            raise ValueError
        x, y, yaw_deg = (float(p) for p in parts)
        if not all(np.isfinite([x, y, yaw_deg])):
            raise ValueError
    except ValueError:
        raise invalid("--pose", text, "auto, reset, or x,y,yaw: three numbers, metres and "
                      "degrees, e.g. 1.5,-2,90") from None
    x0, x1, y0, y1 = env.geometry.bounds
    if not (x0 < x < x1 and y0 < y < y1):
        raise invalid("--pose", text, f"a position inside the scene, x in ({x0:g}, {x1:g}) and "
                      f"y in ({y0:g}, {y1:g})")
    clearance = float(env.geometry.clearance(np.array([[x, y]]))[0])
    if clearance < env.config.start_clearance:
        raise invalid("--pose", text, f"a position at least start_clearance="
                      f"{env.config.start_clearance:g} m from every obstacle (this one is "
                      f"{clearance:.2f} m from one)")
    return x, y, float(np.radians(yaw_deg))


def view_scores(env, state, points: np.ndarray, headings: np.ndarray):
    """For every point (P, 2) and heading (H,): the mean capped depth of the central fan, whether
    the goal post is the first thing on the camera's line to it, its bearing from the optical
    axis (rad) and its distance from the camera (m). Each (P, H)."""
    caster = env.camera.caster if env.camera is not None else None
    if caster is None:
        raise ValueError("view_scores needs an env that renders (render=True)")
    xpos, xmat = state.data.geom_xpos, state.data.geom_xmat
    goal = jnp.asarray(state.info["goal"])
    goal_geoms = jnp.asarray(env.geometry.goal_geoms)
    fan = jnp.radians(jnp.linspace(-FAN_HALF_ANGLE_DEG, FAN_HALF_ANGLE_DEG, FAN_RAYS))
    from envs.nav_env import mount_position, wrap_angle

    def one(point, yaw):
        cam = mount_position(point[0], point[1], yaw, env.camera_offset)
        angles = yaw + fan
        dirs = jnp.stack([jnp.cos(angles), jnp.sin(angles), jnp.zeros_like(angles)], -1)
        to_goal = jnp.array([goal[0] - cam[0], goal[1] - cam[1], 0.0])
        distance = jnp.linalg.norm(to_goal)
        dirs = jnp.concatenate([dirs, (to_goal / distance)[None]], 0)
        t, geom = caster.distance(xpos, xmat, cam, dirs)
        depth = jnp.mean(jnp.minimum(t[:-1], DEPTH_CAP))
        sees_goal = jnp.any(geom[-1] == goal_geoms)
        bearing = wrap_angle(jnp.arctan2(to_goal[1], to_goal[0]) - yaw)
        return depth, sees_goal, bearing, distance

    per_heading = jax.vmap(one, in_axes=(None, 0))
    out = jax.jit(jax.vmap(per_heading, in_axes=(0, None)))(jnp.asarray(points),
                                                             jnp.asarray(headings))
    return tuple(np.asarray(o) for o in out)


def choose_pose(env, state) -> ChosenPose:
    """The free pose whose central view is deepest among those that see the goal post."""
    points = env.geometry.free_points(env.config.start_clearance, spacing=CANDIDATE_SPACING)
    movers = np.asarray(state.info["movers"].position).reshape(-1, 2)
    if len(movers):
        near = np.linalg.norm(points[:, None] - movers[None], axis=-1).min(1)
        points = points[near >= MOVER_CLEARANCE]
    if len(points) == 0:
        raise ValueError(f"scene {env.spec.name!r} has no free point for the robot")
    headings = np.linspace(-np.pi, np.pi, HEADINGS, endpoint=False, dtype=np.float32)
    depth, sees_goal, bearing, distance = view_scores(env, state, points, headings)
    in_view = (sees_goal & (np.abs(bearing) <= np.radians(FAN_HALF_ANGLE_DEG))
               & (distance >= GOAL_DISTANCE[0]) & (distance <= GOAL_DISTANCE[1]))
    score = np.where(in_view, depth, -np.inf) if in_view.any() else depth
    p, h = np.unravel_index(np.argmax(score), score.shape)
    return ChosenPose(float(points[p, 0]), float(points[p, 1]), float(headings[h]),
                      float(depth[p, h]), bool(in_view[p, h]))


def posed_state(env, state, x: float, y: float, yaw: float):
    """`state` (a fresh episode) with the robot moved to (x, y, yaw), sensed anew; the goal, the
    pedestrians and the noise of the episode stay."""
    from mujoco import mjx

    data = state.data.replace(qpos=state.data.qpos.at[:3].set(jnp.array([x, y, yaw])),
                              qvel=jnp.zeros_like(state.data.qvel))
    data = mjx.forward(env.mjx_model, data)
    info = dict(state.info)
    info["prev_distance"] = jnp.linalg.norm(info["goal"] - jnp.array([x, y]))
    return env._sense(data, info, None, jnp.bool_(True))


def draw(env, state, ax_map, ax_cam, trail=None, robot_label="robot (start)") -> None:
    """Draws the map and the newest camera frame of one (unbatched) `state`."""
    import matplotlib.patches as patches

    geo = env.geometry
    m = env.mj_model
    xpos = np.asarray(state.data.geom_xpos)
    xmat = np.asarray(state.data.geom_xmat).reshape(-1, 3, 3)
    hittable = {f.geom for f in geo.footprints}
    for g in geo.camera_geoms:
        if g in geo.goal_geoms or m.geom_type[g] == 0:
            continue
        rgba = m.geom_rgba[g].copy()
        size, pos = m.geom_size[g], xpos[g]
        alpha = 1.0 if (g in hittable or g in geo.mover_geoms) else 0.35
        if m.geom_type[g] == 6:  # box
            yaw = np.arctan2(xmat[g][1, 0], xmat[g][0, 0])
            corner = pos[:2] - _rot(yaw) @ size[:2]
            ax_map.add_patch(patches.Rectangle(corner, 2 * size[0], 2 * size[1],
                                               angle=np.degrees(yaw), color=rgba[:3],
                                               alpha=alpha, lw=0))
        else:
            ax_map.add_patch(patches.Circle(pos[:2], size[0], color=rgba[:3], alpha=alpha, lw=0))
    for mover in env.spec.movers:
        x0, x1, y0, y1 = mover.lane
        ax_map.add_patch(patches.Rectangle((x0, y0), max(x1 - x0, 0.02), max(y1 - y0, 0.02),
                                           fill=False, ls=":", ec="0.4", lw=0.6))
    sp, gp = env.start_points, env.goal_points
    ax_map.scatter(gp[:, 0], gp[:, 1], s=0.3, c="#f4c7c3", zorder=1)
    ax_map.scatter(sp[:, 0], sp[:, 1], s=0.3, c="#c3d7f4", zorder=1)
    x, y, yaw = (float(v) for v in np.asarray(state.data.qpos[:3]))
    hl, hw = env.chassis_half
    corner = np.array([x, y]) - _rot(yaw) @ np.array([hl, hw])
    ax_map.add_patch(patches.Rectangle(corner, 2 * hl, 2 * hw, angle=np.degrees(yaw),
                                       color="k", zorder=5))
    ax_map.arrow(x, y, 0.6 * np.cos(yaw), 0.6 * np.sin(yaw), width=0.05, color="orange", zorder=6)
    ax_map.add_patch(patches.Circle((x, y), 0.35, fill=False, ec="tab:blue", lw=1.5, zorder=6))
    goal = np.asarray(state.info["goal"])
    ax_map.plot(*goal, marker="*", ms=11, color="red", mec="darkred", mew=0.5, zorder=7)
    if trail is not None:
        ax_map.plot(trail[:, 0], trail[:, 1], color="tab:green", lw=1.5, zorder=4)
    x0, x1, y0, y1 = geo.bounds
    ax_map.set_xlim(x0 - 0.2, x1 + 0.2)
    ax_map.set_ylim(y0 - 0.2, y1 + 0.2)
    ax_map.set_aspect("equal")
    ax_map.set_title(f"{env.spec.name}: {env.spec.description}", fontsize=8)
    from matplotlib.lines import Line2D

    handles = [
        Line2D([], [], ls="", marker="o", ms=4, color="#c3d7f4", label="free start points"),
        Line2D([], [], ls="", marker="o", ms=4, color="#f4c7c3", label="free goal points"),
        Line2D([], [], ls="", marker="o", mfc="none", color="tab:blue", label=robot_label),
        Line2D([], [], ls="", marker="*", ms=9, color="red", label="goal (green post)"),
    ]
    walking = [m.speed_range[1] > 0 for m in env.spec.movers]
    if any(walking):
        handles.append(Line2D([], [], ls=":", color="0.4", label="pedestrian lanes"))
    if not all(walking):  # movers of speed 0: office_walls's partitions, placed per episode
        handles.append(Line2D([], [], ls=":", color="0.4", label="wall placement regions"))
    if trail is not None:
        handles.append(Line2D([], [], color="tab:green", label="noisy position"))
    # outside the map, to its right: never under a marker
    ax_map.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7,
                  borderaxespad=0.0)
    if "image" in state.obs:
        ax_cam.imshow(np.asarray(state.obs["image"][-1]))
        ax_cam.set_title(f"fisheye {env.config.fov_deg:.0f} deg, "
                         f"{env.config.image_height}x{env.config.image_width}, from "
                         f"({x:.2f}, {y:.2f}) heading {np.degrees(yaw):.0f} deg", fontsize=8)
    ax_cam.axis("off")


def _rot(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


def main(argv=None) -> int:
    import envs

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scene", required=True, help=f"one of {', '.join(envs.registered())}")
    parser.add_argument("--out", required=True, help="PNG file to write")
    parser.add_argument("--seed", type=int, default=0,
                        help="the episode (goal, pedestrians) the picture shows")
    parser.add_argument("--pose", default="auto",
                        help="auto (a pose that sees the goal and the room; module docstring), "
                             "reset (the episode start), or x,y,yaw in m, m, degrees")
    parser.add_argument("--steps", type=int, default=0,
                        help="drive forward this many steps before the picture")
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--noise", default="none")
    args = parser.parse_args(argv)
    try:
        env = envs.make(args.scene, image_height=args.height, image_width=args.width,
                        noise=args.noise, pixel_noise_std=0.0)
        pose = None
        if args.pose not in ("auto", "reset"):
            pose = parse_pose(args.pose, env)
        if args.steps < 0:
            raise invalid("--steps", args.steps, "0 or more")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    state = jax.jit(env.reset)(jax.random.PRNGKey(args.seed))
    label = "robot (start)"
    if args.pose == "auto":
        chosen = choose_pose(env, state)
        pose = (chosen.x, chosen.y, chosen.yaw)
        seen = "goal post in view" if chosen.goal_in_view else "no free pose sees the goal post"
        print(f"pose (auto): --pose={chosen.as_argument()} (mean depth of the central "
              f"{2 * FAN_HALF_ANGLE_DEG:.0f} deg {chosen.mean_depth:.2f} m, {seen})")
    if pose is not None:
        # jitted: the eager camera render is many times slower than its compilation
        state = jax.jit(lambda s, p: posed_state(env, s, p[0], p[1], p[2]))(
            state, jnp.asarray(pose, jnp.float32))
        label = "robot"
    step = jax.jit(env.step)
    for _ in range(args.steps):
        state = step(state, jnp.array([0.0, 0.0]))
    fig, (ax_cam, ax_map) = plt.subplots(1, 2, figsize=(12, 4.6),
                                         gridspec_kw={"width_ratios": [1, 1.3]})
    draw(env, state, ax_map, ax_cam, robot_label=label)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
