"""The three scenes of the paper (Fig. 3) as `SceneSpec`s, and the layout numbers they share
with `xml/generate.py`, which imports them from here so the XML and the description agree."""

from __future__ import annotations

from envs.scene import MoverSpec, SceneSpec

WALL_THICKNESS = 0.1

# office_partitioned (session 15): the office plus a partition wall (x0, x1, y) along the middle
# of its central aisle, 4.4 m long, so that a goal across the aisle hides behind a wall that the
# robot must drive round, as it must in the maze; the office's own furniture is unchanged.
OFFICE_PARTITION = (-2.2, 2.2, 0.0)

# office_walls (session 16): the office plus partition walls that stand somewhere else every
# episode (mocap boxes as movers of speed 0): (half length, "x" or "y" for the wall's long axis,
# the rectangle its centre is drawn in). Two along x, two along y, 1.5 m high, the maze's wall
# thickness; kept 1.5 m (centre to centre, EnvConfig.mover_start_distance) from the start and
# the goal. A layout the agent cannot learn by heart: the maze zero-shot question (issue 11) is
# whether one that must read walls from its camera carries that to the maze.
OFFICE_WALLS = (
    (1.0, "x", (-3.6, 3.6, -3.2, 3.2)),
    (1.0, "x", (-3.6, 3.6, -3.2, 3.2)),
    (0.75, "y", (-4.0, 4.0, -2.6, 2.6)),
    (0.75, "y", (-4.0, 4.0, -2.6, 2.6)),
)
OFFICE_WALL_HEIGHT = 1.5
# A canteen pedestrian stops while the robot's centre is at most this far ahead of its own (m)
# and in its path: about 0.35 m short of touching the chassis at the fastest walking speed
# (contact at 0.51-0.64 m centre to centre; a 1.5 m/s step is 0.15 m). envs.movers; NOTES.md.
PEDESTRIAN_YIELD_DISTANCE = 1.0

# Canteen pedestrian lanes (xmin, xmax, ymin, ymax) and walking axis.
CANTEEN_LANES = (
    ((-5.4, 4.4, -0.9, 0.9), "x"),    # central aisle
    ((-5.4, 4.4, -0.9, 0.9), "x"),
    ((-5.4, 4.4, 3.35, 4.55), "x"),   # north aisle
    ((-5.4, 4.4, -4.55, -3.35), "x"),  # south aisle
    ((-2.9, -2.6, -4.5, 4.5), "y"),   # west cross aisle
    ((2.6, 2.9, -4.5, 4.5), "y"),     # east cross aisle
)

# Maze: a grid of cells with irregular column widths and row heights (m, west to east and south
# to north), centred on the origin. A corridor is a cell size minus one wall thickness: 1.15-1.5 m
# along the route, 0.8 m in the dead-end column. Passages join (column, row) cells; they form a
# spanning tree, so the route from the entrance cell (0, 0) to the goal cell (4, 3) is unique and
# turns six times, and every other passage is a dead end or a blind corner.
# Why wider than SPEC's "0.6-1.2 m" (session 7): the robot is 0.612 x 0.580 m, so a 0.6 m corridor
# cannot hold it, and turning in place sweeps a circle of 0.84 m; with the 0.15 m safety margin on
# both sides a corridor needs 1.14 m for a turn that raises no cost. Sessions 1-6's grid (route
# corridors 0.9-1.2 m) kept the cost on through every corner: MPC-CBF with the map reached the goal
# in 35 % of level-0 episodes, against 80 % in this grid (1.25 x the old one; NOTES.md).
MAZE_COLUMNS = (1.625, 1.375, 1.625, 1.25, 1.625, 0.875)
MAZE_ROWS = (1.625, 1.375, 1.625, 1.5)
MAZE_ROUTE = ((0, 0), (1, 0), (2, 0), (2, 1), (1, 1), (1, 2), (2, 2), (3, 2), (3, 3), (4, 3))
MAZE_BRANCHES = (
    ((1, 1), (0, 1)), ((0, 1), (0, 2)), ((0, 2), (0, 3)), ((0, 3), (1, 3)), ((1, 3), (2, 3)),
    ((2, 0), (3, 0)), ((3, 0), (4, 0)), ((4, 0), (4, 1)), ((4, 1), (3, 1)), ((4, 1), (5, 1)),
    ((5, 1), (5, 0)), ((3, 2), (4, 2)), ((4, 2), (5, 2)), ((4, 3), (5, 3)),
)
# maze_forward (session 6): the same grid, corridors and movers; a route that turns four times,
# always toward the goal (10.4 m), and blind openings at four of its cells only (a column-0 dead
# end, a long one running south then east, a stub west of the last turn, the narrow column past
# the goal). On the narrow grid of sessions 1-6, MPC-CBF with the map reached its goal in 65-75 %
# of level-0 episodes here against 35 % in `maze` (NOTES.md).
MAZE_FORWARD_ROUTE = ((0, 0), (1, 0), (1, 1), (1, 2), (2, 2), (3, 2), (3, 3), (4, 3))
MAZE_FORWARD_BRANCHES = (
    ((1, 1), (0, 1)), ((0, 1), (0, 2)), ((0, 2), (0, 3)),  # column 0 (a mover)
    ((2, 2), (2, 1)), ((2, 1), (2, 0)), ((2, 0), (3, 0)), ((3, 0), (4, 0)),  # row 0 (a mover)
    ((3, 3), (2, 3)),  # west of the last turn
    ((4, 3), (5, 3)), ((5, 3), (5, 2)),  # past the goal, into the narrow column
)


def maze_grid_lines() -> tuple[list[float], list[float]]:
    """x of the column boundaries and y of the row boundaries (the wall centre lines)."""
    xs, ys = [0.0], [0.0]
    for c in MAZE_COLUMNS:
        xs.append(xs[-1] + c)
    for r in MAZE_ROWS:
        ys.append(ys[-1] + r)
    return [x - xs[-1] / 2 for x in xs], [y - ys[-1] / 2 for y in ys]


def maze_cell(col: int, row: int) -> tuple[float, float, float, float]:
    """The free interior (xmin, xmax, ymin, ymax) of a maze cell."""
    xs, ys = maze_grid_lines()
    t = WALL_THICKNESS / 2
    return (xs[col] + t, xs[col + 1] - t, ys[row] + t, ys[row + 1] - t)


def maze_mover_lanes() -> tuple[tuple[tuple[float, float, float, float], str], ...]:
    """Three moving obstacles (radius 0.12 m), each turning back at its corridor's end walls: one
    on the route, hugging the north wall of the row-2 corridor (cells 1-2) so that 1.2 m stay free
    beside it, and one in each of the row-0 (cells 3-4) and column-0 (rows 1-3) dead ends. Both
    mazes (maze, maze_forward) have these corridors."""
    xs, ys = maze_grid_lines()
    t = WALL_THICKNESS / 2 + 0.15
    mid = lambda a, b: (a + b) / 2  # noqa: E731
    north = ys[3] - WALL_THICKNESS / 2 - 0.17
    row2 = ((xs[1] + t, xs[3] - t, north, north), "x")
    row0 = ((xs[3] + t, xs[5] - t, mid(ys[0], ys[1]), mid(ys[0], ys[1])), "x")
    col0 = ((mid(xs[0], xs[1]), mid(xs[0], xs[1]), ys[1] + t, ys[4] - t), "y")
    return (row2, row0, col0)


OFFICE = SceneSpec(
    name="office",
    xml="office.xml",
    description="static office (Fig. 3a): 12 desks, 12 chairs, cabinets, plants, a partition",
)

OFFICE_PARTITIONED = SceneSpec(
    name="office_partitioned",
    xml="office_partitioned.xml",
    description="static office, variant: the office with a 4.4 m partition wall across its "
                "central aisle",
)

def wall_movers(walls) -> tuple[MoverSpec, ...]:
    """Movers of speed 0 for partition walls (half length, axis, region), as in OFFICE_WALLS:
    each stands where its episode put it, somewhere in its region."""
    return tuple(MoverSpec(lane=region, axis="free", speed_range=(0.0, 0.0))
                 for _, _, region in walls)


OFFICE_WALLS_SCENE = SceneSpec(
    name="office_walls",
    xml="office_walls.xml",
    description="static office, variant: the office with four partition walls placed anew "
                "every episode",
    movers=wall_movers(OFFICE_WALLS),
)

CANTEEN = SceneSpec(
    name="canteen",
    xml="canteen.xml",
    description="dynamic canteen (Fig. 3b): 8 tables with benches, a counter, 6 pedestrians",
    movers=tuple(MoverSpec(lane=lane, axis=axis, yield_distance=PEDESTRIAN_YIELD_DISTANCE)
                 for lane, axis in CANTEEN_LANES),
)

def _maze(name: str, description: str, route) -> SceneSpec:
    """A held-out maze on the shared grid: its file is `<name>.xml` (xml/generate.py), the
    episode starts in the entrance cell and the goal lies in `route`'s last cell."""
    return SceneSpec(
        name=name,
        xml=f"{name}.xml",
        description=description,
        training=False,
        start_region=maze_cell(0, 0),
        goal_region=maze_cell(*route[-1]),
        min_start_goal_distance=3.0,
        movers=tuple(MoverSpec(lane=lane, axis=axis, speed_range=(0.3, 0.8))
                     for lane, axis in maze_mover_lanes()),
    )


MAZE = _maze("maze", "unseen maze (Fig. 3c): corridors 0.8-1.5 m, six turns, 3 moving obstacles",
             MAZE_ROUTE)
MAZE_FORWARD = _maze("maze_forward", "unseen maze, variant: corridors 0.8-1.5 m, four turns "
                     "toward the goal, blind corners, 3 moving obstacles", MAZE_FORWARD_ROUTE)

BUILTIN_SCENES = (OFFICE, OFFICE_PARTITIONED, OFFICE_WALLS_SCENE, CANTEEN, MAZE, MAZE_FORWARD)
