"""An experiment for issue 11's maze zero-shot: the office with more and taller partition walls
placed anew every episode, registered in this process only (no committed scene, so the test
suite and every table stay as they are).

    python experiments/dense_walls.py train --walls 8 --height 2.0 -- \
        --scene office_walls8,canteen --total-steps 150000 --out /tmp/walls8
    python experiments/dense_walls.py evaluate --walls 8 --height 2.0 -- --run /tmp/walls8 \
        --scenes office,maze,maze_forward --episodes 20

`office_walls` (the registered scene) has four walls of 1.5 m: two 2 m along x, two 1.5 m along
y. Here `--walls` N (a multiple of 4) repeats that set N / 4 times and `--height` sets their
height (2.0 m is the maze's wall height). The scene is named `office_walls<N>`; a run trained
on it is evaluated by this script, which registers the same scene first.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from experiments.scene_files import (  # noqa: E402
    generator, train_or_evaluate, write_scene)


def register(walls: int, height: float) -> str:
    """Writes the scene's MJCF beside a copy of ugv.xml and registers it; returns its name."""
    import envs
    from envs.scene import SceneSpec
    from envs.scenes import OFFICE_WALLS, wall_movers

    if walls <= 0 or walls % len(OFFICE_WALLS):
        raise SystemExit(f"--walls {walls}: a positive multiple of {len(OFFICE_WALLS)} is allowed")
    if not 0.3 <= height <= 3.0:
        raise SystemExit(f"--height {height}: 0.3 to 3.0 m is allowed")
    layout = OFFICE_WALLS * (walls // len(OFFICE_WALLS))
    name = f"office_walls{walls}"
    path = write_scene(generator().office_walls(name, layout, height), name)
    envs.register(SceneSpec(
        name=name, xml=path,
        description=f"static office, experiment: {walls} partition walls of {height:g} m "
                    "placed anew every episode",
        movers=wall_movers(layout)), overwrite=True)
    return name


def main(argv=None) -> int:
    def flags(p):
        p.add_argument("--walls", type=int, default=8)
        p.add_argument("--height", type=float, default=2.0)

    return train_or_evaluate(sys.argv[1:] if argv is None else argv, __doc__.split("\n")[0],
                             flags, lambda a: register(a.walls, a.height))


if __name__ == "__main__":
    sys.exit(main())
