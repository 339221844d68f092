"""A picture a person can look at: the fisheye view beside a top-down map of the scene.

    python -m envs.render --scene office --out office.png [--seed 0] [--steps 0]

The map shows every geom's footprint (obstacles the chassis can hit darker than overhanging parts
such as desk tops), the free start and goal points, the start (blue circle), the goal (red star),
the robot's outline, the rangefinder ring and the pedestrians with their lanes.
"""

from __future__ import annotations

import argparse
import sys

import jax
import jax.numpy as jnp
import numpy as np


def draw(env, state, ax_map, ax_cam, trail=None) -> None:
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
    ax_map.plot(*goal, marker="*", ms=16, color="red", zorder=7)
    if trail is not None:
        ax_map.plot(trail[:, 0], trail[:, 1], color="tab:green", lw=1.5, zorder=4)
    x0, x1, y0, y1 = geo.bounds
    ax_map.set_xlim(x0 - 0.2, x1 + 0.2)
    ax_map.set_ylim(y0 - 0.2, y1 + 0.2)
    ax_map.set_aspect("equal")
    ax_map.set_title(f"{env.spec.name}: {env.spec.description}", fontsize=8)
    from matplotlib.lines import Line2D

    handles = [
        Line2D([], [], ls="", marker=".", color="#c3d7f4", label="free start points"),
        Line2D([], [], ls="", marker=".", color="#f4c7c3", label="free goal points"),
        Line2D([], [], ls="", marker="o", mfc="none", color="tab:blue", label="robot (start)"),
        Line2D([], [], ls="", marker="*", color="red", label="goal"),
    ]
    if trail is not None:
        handles.append(Line2D([], [], color="tab:green", label="noisy position"))
    ax_map.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
    if "image" in state.obs:
        ax_cam.imshow(np.asarray(state.obs["image"][-1]))
        ax_cam.set_title(f"fisheye {env.config.fov_deg:.0f} deg, "
                         f"{env.config.image_height}x{env.config.image_width}", fontsize=8)
    ax_cam.axis("off")


def _rot(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


def main(argv=None) -> int:
    import envs

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scene", required=True, help=f"one of {', '.join(envs.registered())}")
    parser.add_argument("--out", required=True, help="PNG file to write")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=0,
                        help="drive forward this many steps before the picture")
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--noise", default="none")
    args = parser.parse_args(argv)
    try:
        env = envs.make(args.scene, image_height=args.height, image_width=args.width,
                        noise=args.noise, pixel_noise_std=0.0)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    state = jax.jit(env.reset)(jax.random.PRNGKey(args.seed))
    step = jax.jit(env.step)
    for _ in range(args.steps):
        state = step(state, jnp.array([0.0, 0.0]))
    fig, (ax_cam, ax_map) = plt.subplots(1, 2, figsize=(12, 4.6),
                                         gridspec_kw={"width_ratios": [1, 1.3]})
    draw(env, state, ax_map, ax_cam)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
