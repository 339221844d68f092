"""An experiment for issue 11's maze zero-shot: a training hall of corridors whose gaps stand
somewhere else every episode, registered in this process only (no committed scene, so the test
suite and every table stay as they are).

    python experiments/corridors.py train -- --scene corridors,canteen --total-steps 150000 \
        --out /tmp/corridors
    python experiments/corridors.py evaluate -- --run /tmp/corridors \
        --scenes office,maze,maze_forward --episodes 20

The question it asks: is the maze zero-shot failure (SR 0.00-0.05 after every office-and-canteen
run so far, BENCHMARKS.md) a matter of the training scenes, which have no corridors, or of the
agent? The hall is 8 m x 6.4 m, walled, 2 m high walls (the maze's height and colours). Three
partition walls run along x at y = -1.6, 0 and 1.6 m, each `--wall-length` long (default 5.5 m)
on an 8 m line, its centre drawn anew every episode in the middle of the line so that the
`8 - length` metres left open split into a gap at each end (the larger one at least half of
it: 1.25 m by default). The four bands between them are 1.5 m corridors, as wide as the maze's
route (1.15-1.5 m). The robot starts in the southern band and its goal lies in the northern
one, so every episode drives three corridors and turns through three gaps, toward the goal or
away from it as the walls fall. Two small obstacles (the maze's: radius 0.12 m, 0.3-0.8 m/s)
walk the middle bands along their north walls, leaving 1.2 m free beside them. Not the maze:
no vertical walls, no dead ends, no fixed layout, and the two mazes are never trained in. But
corridors the agent must read from its camera, which the office and the canteen do not have.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from envs.scenes import WALL_THICKNESS  # noqa: E402
from experiments.scene_files import (  # noqa: E402
    generator, train_or_evaluate, write_scene)

HALF_X, HALF_Y = 4.0, 3.2
LINES = (-1.6, 0.0, 1.6)
HEIGHT = 2.0  # the maze's wall height (xml/generate.py WALL_HEIGHT)
# the two moving obstacles walk the middle bands hugging their north walls, as the maze's route
# obstacle does (envs.scenes.maze_mover_lanes): 1.2 m stay free beside them. (A first version
# walked the bands' centre lines, leaving 0.6 m either side: in 6 of the 11 collisions of 16
# test episodes an obstacle walked into a robot that had stopped.)
MOVER_RADIUS = 0.12
MOVER_BANDS = tuple(y - WALL_THICKNESS / 2 - 0.17 for y in LINES[1:])


def layout(wall_length: float):
    """The partition walls as (half length, axis, region of the centre): one per line, its
    centre anywhere in the middle `2 * HALF_X - wall_length` metres of the line."""
    slack = 2 * HALF_X - wall_length
    return tuple((wall_length / 2, "x", (-slack / 2, slack / 2, y, y)) for y in LINES)


def register(wall_length: float = 5.5, name: str = "corridors") -> str:
    """Writes the scene's MJCF beside a copy of ugv.xml and registers it; returns its name."""
    import envs
    from envs.scene import MoverSpec, SceneSpec
    from envs.scenes import wall_movers

    if not 2 * HALF_X - 4.0 <= wall_length <= 2 * HALF_X - 1.6:
        raise SystemExit(f"--wall-length {wall_length}: {2 * HALF_X - 4.0:g} to "
                         f"{2 * HALF_X - 1.6:g} m is allowed (the gaps must fit the robot)")
    walls = layout(wall_length)
    w = generator().SceneWriter(name, HALF_X, HALF_Y)
    w.outer_walls()
    w.box_movers(walls, HEIGHT)
    w.movers(len(MOVER_BANDS), MOVER_RADIUS, 0.8, [(0.0, y) for y in MOVER_BANDS])
    path = write_scene(w, name)
    # starts and goals keep 0.55 m from the partition lines (the chassis' half diagonal, 0.42 m,
    # and a little): the walls are movers, which the free-point search does not see
    inner = HALF_X - WALL_THICKNESS / 2
    keep = WALL_THICKNESS / 2 + 0.55
    edge = inner - 0.3  # the obstacles turn back 0.3 m short of the end walls
    envs.register(SceneSpec(
        name=name, xml=path,
        description=f"training hall, experiment: three {wall_length:g} m partition walls whose "
                    "gaps move every episode, two moving obstacles",
        start_region=(-inner, inner, -HALF_Y, LINES[0] - keep),
        goal_region=(-inner, inner, LINES[-1] + keep, HALF_Y),
        min_start_goal_distance=3.0,
        movers=wall_movers(walls) + tuple(
            MoverSpec(lane=(-edge, edge, y, y), axis="x", speed_range=(0.3, 0.8))
            for y in MOVER_BANDS)), overwrite=True)
    return name


def main(argv=None) -> int:
    def flags(p):
        p.add_argument("--wall-length", type=float, default=5.5)

    return train_or_evaluate(sys.argv[1:] if argv is None else argv, __doc__.split("\n")[0],
                             flags, lambda a: register(a.wall_length))


if __name__ == "__main__":
    sys.exit(main())
