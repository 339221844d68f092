"""Episode videos (`python -m eirm_jax.evaluate ... --video FILE`): the fisheye view the policy
saw, the map with the true path and the positions the robot received from its noisy
localisation, and the protection level against the alert limit, step by step.

GIF through Pillow (matplotlib's PillowWriter; Pillow comes with matplotlib); MP4 through
ffmpeg when it is installed (refused with a clear message otherwise). The map's background is
the episode's first state (pedestrians are drawn where they started).
"""

from __future__ import annotations

import pathlib

import jax
import numpy as np

FORMATS = (".gif", ".mp4")


def check_video_path(path: str) -> pathlib.Path:
    """Refuses, before any work, a video path this module cannot write."""
    from eirm_jax.config import refuse

    p = pathlib.Path(path)
    if p.suffix.lower() not in FORMATS:
        refuse("video", path, f"a file name ending in {' or '.join(FORMATS)}")
    if p.suffix.lower() == ".mp4":
        from matplotlib import animation

        if not animation.writers.is_available("ffmpeg"):
            refuse("video", path, "a .gif (writing .mp4 needs ffmpeg, which is not installed)")
    if not p.parent.exists():
        refuse("video", path, "a path in an existing directory")
    return p


def write_video(path: str, env, totals, traces, alert_limit, title: str,
                fps: int = 10, stride: int = 1) -> int:
    """Writes the recorded episodes (`make_episodes(..., record=True)` output)
    one after another, a frame every `stride` decision steps and at each episode's last;
    returns the number of frames."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import animation
    from matplotlib.lines import Line2D

    from envs.render import draw

    p = check_video_path(path)
    tr = {k: np.asarray(v) for k, v in traces.items() if k != "reset_state"}
    reset = traces["reset_state"]
    alive = tr["alive"] > 0  # (T, E)
    episodes = alive.shape[1]
    lengths = alive.sum(0).astype(int)
    success = np.asarray(totals["success"]) > 0
    collision = np.asarray(totals["collision"]) > 0
    schedule = [(i, t) for i in range(episodes) for t in range(max(lengths[i], 1))
                if t % stride == 0 or t == max(lengths[i], 1) - 1]

    fig, (ax_cam, ax_map, ax_pl) = plt.subplots(
        1, 3, figsize=(17, 4.6), gridspec_kw={"width_ratios": [1, 1.25, 0.9]})
    # room right of the map for its legends (scene markers, paths), which sit outside its axes
    fig.subplots_adjust(left=0.02, right=0.98, wspace=0.62)
    artists = {}

    def setup(i):
        ax_cam.clear()
        ax_map.clear()
        ax_pl.clear()
        state = jax.tree.map(lambda x: x[i], reset)
        draw(env, state, ax_map, ax_cam)
        artists["true"], = ax_map.plot([], [], color="k", lw=1.6, zorder=8)
        artists["noisy"], = ax_map.plot([], [], color="tab:purple", lw=1.0, ls="--", zorder=8)
        artists["robot"], = ax_map.plot([], [], "o", color="tab:orange", ms=7, zorder=9)
        ax_map.add_artist(ax_map.legend(
            handles=[Line2D([], [], color="k", label="true path"),
                     Line2D([], [], color="tab:purple", ls="--", label="received (noisy)")],
            loc="lower left", bbox_to_anchor=(1.01, 0.0), fontsize=7))
        if "frame" in tr:
            artists["cam"] = ax_cam.imshow(tr["frame"][0, i])
        outcome = "success" if success[i] else "collision" if collision[i] else "time limit"
        ax_cam.set_title(f"episode {i + 1}/{episodes}: {outcome} after {lengths[i]} steps",
                         fontsize=8)
        steps = max(lengths[i], 1)
        ax_pl.set_xlim(0, steps)
        if alert_limit is None:
            ax_pl.text(0.5, 0.5, "no integrity monitor", ha="center", va="center",
                       transform=ax_pl.transAxes)
            artists["pl"] = None
        else:
            pl = tr["protection_level"][:steps, i]
            ax_pl.set_yscale("log")
            lo = min(float(pl.min()), alert_limit) * 0.7
            ax_pl.set_ylim(max(lo, 1e-3), max(float(pl.max()), alert_limit) * 1.4)
            ax_pl.axhline(alert_limit, color="tab:red", ls="--", label=f"AL {alert_limit:g} m")
            artists["pl"], = ax_pl.plot([], [], color="tab:blue", label="PL")
            ax_pl.legend(fontsize=7, loc="upper right")
        ax_pl.set_xlabel("decision step")
        ax_pl.set_ylabel("protection level (m)")
        ax_pl.set_title("protection level against alert limit", fontsize=8)
        fig.suptitle(title, fontsize=9)

    current = [-1]

    def frame(k):
        i, t = schedule[k]
        if i != current[0]:
            setup(i)
            current[0] = i
        upto = slice(0, t + 1)
        true_xy, noisy_xy = tr["true_position"][upto, i], tr["noisy_position"][upto, i]
        artists["true"].set_data(true_xy[:, 0], true_xy[:, 1])
        artists["noisy"].set_data(noisy_xy[:, 0], noisy_xy[:, 1])
        artists["robot"].set_data(true_xy[-1:, 0], true_xy[-1:, 1])
        if "cam" in artists and "frame" in tr:
            artists["cam"].set_data(tr["frame"][t, i])
        if artists.get("pl") is not None:
            artists["pl"].set_data(np.arange(t + 1), tr["protection_level"][upto, i])
        return []

    anim = animation.FuncAnimation(fig, frame, frames=len(schedule), blit=False)
    fps = max(1, round(fps / stride))  # real time whatever the stride
    writer = (animation.PillowWriter(fps=fps) if p.suffix.lower() == ".gif"
              else animation.FFMpegWriter(fps=fps))
    tmp = p.with_name(p.stem + ".partial" + p.suffix)
    anim.save(str(tmp), writer=writer, dpi=72)
    tmp.replace(p)  # a half-written video never takes the name
    plt.close(fig)
    return len(schedule)


__all__ = ["FORMATS", "check_video_path", "write_video"]
