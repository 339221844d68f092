"""Writes the scene MJCF files in this folder (office.xml, office_partitioned.xml,
office_walls.xml, canteen.xml, maze.xml, maze_forward.xml).

The scenes are furnished rooms made of many boxes; writing them by hand invites typos, so this
script lays them out and the XML it writes is committed.
`tests/test_package.py::test_generated_xml_is_committed` checks that the committed files match
what this script writes. Run from anywhere:

    python xml/generate.py

Conventions every scene follows (the environment relies on them, see envs/scene.py):
- only boxes, capsules, spheres and planes (MJX 3.17 cannot ray-cast cylinders);
- world geoms have contype 0, conaffinity 1: they touch only the robot's chassis;
- an obstacle part that reaches below the chassis top (0.245 m) reaches down to the floor, so the
  rangefinder ring (0.1 m above the floor) senses everything the chassis can hit; parts higher
  up (desk tops, seats) may overhang;
- `goal` is a mocap body carrying the visible goal post `goal_marker` (no contacts);
- moving obstacles are mocap bodies `mover_<i>` with one capsule each.
"""

from __future__ import annotations

import math
import pathlib
import sys

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from envs.scenes import (  # noqa: E402  (layout numbers shared with the scene descriptions)
    CANTEEN_LANES, MAZE_BRANCHES, MAZE_COLUMNS, MAZE_FORWARD_BRANCHES, MAZE_FORWARD_ROUTE,
    MAZE_ROUTE, MAZE_ROWS, OFFICE_PARTITION, OFFICE_WALL_HEIGHT, OFFICE_WALLS, WALL_THICKNESS,
    maze_grid_lines, maze_mover_lanes,
)

WALL_HEIGHT = 2.0

COLOURS = {
    "wall": "0.86 0.82 0.74 1",
    "wall_alt": "0.62 0.72 0.80 1",
    "desk": "0.62 0.44 0.26 1",
    "panel": "0.45 0.32 0.20 1",
    "chair": "0.15 0.22 0.45 1",
    "chair_back": "0.20 0.28 0.55 1",
    "cabinet": "0.55 0.57 0.60 1",
    "plant": "0.20 0.55 0.25 1",
    "table": "0.92 0.92 0.90 1",
    "bench": "0.55 0.35 0.18 1",
    "counter": "0.70 0.30 0.25 1",
    "pillar": "0.75 0.75 0.78 1",
    "goal": "0.10 0.95 0.20 1",
}
PEDESTRIAN_COLOURS = [
    "0.85 0.20 0.20 1", "0.95 0.60 0.10 1", "0.60 0.20 0.70 1",
    "0.10 0.55 0.75 1", "0.90 0.85 0.15 1", "0.35 0.35 0.35 1",
    "0.80 0.40 0.60 1", "0.25 0.65 0.55 1",
]


def _f(x: float) -> str:
    s = f"{x:.4f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def _v(*xs: float) -> str:
    return " ".join(_f(x) for x in xs)


class SceneWriter:
    """Collects geoms and bodies and writes one MJCF scene file."""

    def __init__(self, name: str, half_x: float, half_y: float):
        self.name = name
        self.half_x = half_x
        self.half_y = half_y
        self.geoms: list[str] = []
        self.bodies: list[str] = []
        self._count: dict[str, int] = {}

    def _name(self, kind: str) -> str:
        i = self._count.get(kind, 0)
        self._count[kind] = i + 1
        return f"{kind}_{i}"

    def box(self, kind: str, centre, half, colour: str, yaw: float = 0.0) -> None:
        """A box obstacle; `centre` is (x, y, z), `half` the half sizes, `yaw` in radians."""
        quat = ""
        if yaw:
            quat = f' quat="{_v(math.cos(yaw / 2), 0, 0, math.sin(yaw / 2))}"'
        self.geoms.append(
            f'<geom name="{self._name(kind)}" type="box" pos="{_v(*centre)}" size="{_v(*half)}"'
            f'{quat} rgba="{COLOURS.get(colour, colour)}" contype="0" conaffinity="1"/>'
        )

    def floor_box(self, kind: str, x: float, y: float, hx: float, hy: float, height: float,
                  colour: str, yaw: float = 0.0) -> None:
        """A box standing on the floor, `height` tall."""
        self.box(kind, (x, y, height / 2), (hx, hy, height / 2), colour, yaw)

    def pillar(self, kind: str, x: float, y: float, radius: float, height: float,
               colour: str) -> None:
        """A vertical capsule standing on the floor (its lower cap touches the floor)."""
        half_len = max(height / 2 - radius, 0.0)
        self.geoms.append(
            f'<geom name="{self._name(kind)}" type="capsule" pos="{_v(x, y, height / 2)}"'
            f' size="{_v(radius, half_len)}" rgba="{COLOURS.get(colour, colour)}"'
            ' contype="0" conaffinity="1"/>'
        )

    def wall(self, x0: float, y0: float, x1: float, y1: float, colour: str = "wall",
             ends: tuple[float, float] = (1.0, 1.0)) -> None:
        """An axis-aligned wall segment from (x0, y0) to (x1, y1), centred on that line. Each end
        reaches `ends` half thicknesses past its point: 1 covers the junction's square, -1 stops
        at the face of the wall that covers it, 0 ends inside a wall running through the point.
        `maze()` chooses them so that two walls meeting at a junction never have coincident
        faces there (a ray hitting such a face would see two geoms at one distance)."""
        t = WALL_THICKNESS / 2
        if x0 > x1 or y0 > y1:
            x0, y0, x1, y1, ends = x1, y1, x0, y0, ends[::-1]
        lo_off, hi_off = (t * e for e in ends)
        if abs(y1 - y0) < 1e-9:  # horizontal
            lo, hi = x0 - lo_off, x1 + hi_off
            self.floor_box("wall", (lo + hi) / 2, y0, (hi - lo) / 2, t, WALL_HEIGHT, colour)
        elif abs(x1 - x0) < 1e-9:  # vertical
            lo, hi = y0 - lo_off, y1 + hi_off
            self.floor_box("wall", x0, (lo + hi) / 2, t, (hi - lo) / 2, WALL_HEIGHT, colour)
        else:
            raise ValueError("walls are axis-aligned")

    def outer_walls(self) -> None:
        hx, hy = self.half_x, self.half_y
        self.wall(-hx, -hy, hx, -hy)
        self.wall(-hx, hy, hx, hy)
        self.wall(-hx, -hy, -hx, hy)
        self.wall(hx, -hy, hx, hy)

    def movers(self, count: int, radius: float, height: float, start_points) -> None:
        """Mocap capsules (pedestrians / moving obstacles); the env moves them every step."""
        half_len = height / 2 - radius
        start = self._count.get("mover_body", 0)
        for i in range(count):
            x, y = start_points[i]
            colour = PEDESTRIAN_COLOURS[i % len(PEDESTRIAN_COLOURS)]
            n = start + i
            self.bodies.append(
                f'<body name="mover_{n}" mocap="true" pos="{_v(x, y, height / 2)}">'
                f'<geom name="mover_{n}" type="capsule" size="{_v(radius, half_len)}"'
                f' rgba="{colour}" contype="0" conaffinity="1"/></body>'
            )
        self._count["mover_body"] = start + count

    def box_movers(self, walls, height: float) -> None:
        """Mocap boxes standing on the floor, numbered after the movers so far (the env places
        them, as it moves the movers): `walls` (half length, long axis "x" or "y", region)."""
        start = self._count.get("mover_body", 0)
        for i, (half, axis, (x0, x1, y0, y1)) in enumerate(walls):
            hx, hy = (half, WALL_THICKNESS / 2) if axis == "x" else (WALL_THICKNESS / 2, half)
            colour = COLOURS["wall_alt" if i % 2 == 0 else "wall"]
            n = start + i
            centre = _v((x0 + x1) / 2, (y0 + y1) / 2, height / 2)
            self.bodies.append(
                f'<body name="mover_{n}" mocap="true" pos="{centre}">'
                f'<geom name="mover_{n}" type="box" size="{_v(hx, hy, height / 2)}"'
                f' rgba="{colour}" contype="0" conaffinity="1"/></body>'
            )
        self._count["mover_body"] = start + len(walls)

    def xml(self) -> str:
        hx, hy = self.half_x, self.half_y
        lines = [
            "<!-- Generated by xml/generate.py: edit that script, not this file. -->",
            f'<mujoco model="{self.name}">',
            '  <include file="ugv.xml"/>',
            f'  <statistic center="0 0 0.5" extent="{_f(max(hx, hy) * 2)}"/>',
            "  <visual><headlight ambient=\"0.4 0.4 0.4\" diffuse=\"0.6 0.6 0.6\"/></visual>",
            "  <worldbody>",
            '    <light name="sun" pos="0 0 6" dir="0 0 -1" directional="true"/>',
            f'    <geom name="floor" type="plane" size="{_v(hx + 1, hy + 1, 0.1)}"'
            ' material="matte" rgba="0.55 0.55 0.52 1" contype="0" conaffinity="0"/>',
            '    <body name="goal" mocap="true" pos="0 0 0.6">'
            f'<geom name="goal_marker" type="capsule" size="0.06 0.54" rgba="{COLOURS["goal"]}"'
            ' contype="0" conaffinity="0"/></body>',
        ]
        lines += ["    " + b for b in self.bodies]
        lines += ["    " + g for g in self.geoms]
        lines += ["  </worldbody>", "</mujoco>", ""]
        return "\n".join(lines)


def desk_cluster(w: SceneWriter, cx: float, cy: float) -> None:
    """Two desks back to back (1.2 x 0.6 m each, top at 0.75 m) with a chair at each."""
    for side in (-1, 1):
        dy = cy + side * 0.3
        w.box("desk", (cx, dy, 0.74), (0.6, 0.3, 0.015), "desk")
        for end in (-1, 1):  # side panels carry the top; they reach the floor
            w.floor_box("desk_panel", cx + end * 0.57, dy, 0.025, 0.27, 0.725, "panel")
        chair_y = cy + side * 0.85
        w.floor_box("chair", cx, chair_y, 0.24, 0.24, 0.48, "chair")
        w.box("chair_back", (cx, chair_y + side * 0.22, 0.75), (0.22, 0.025, 0.27), "chair_back")


def office(name: str = "office", partitioned: bool = False) -> SceneWriter:
    """Static office, 10 x 8 m: six desk clusters (12 desks, 12 chairs), cabinets, plants.
    `partitioned` adds OFFICE_PARTITION, a 1.5 m high partition wall along the central aisle."""
    w = SceneWriter(name, 5.0, 4.0)
    w.outer_walls()
    for cx in (-2.8, 0.0, 2.8):
        for cy in (-2.0, 2.0):
            desk_cluster(w, cx, cy)
    for x, y in ((-4.65, -1.0), (-4.65, 1.0), (4.65, -1.0), (4.65, 1.0)):
        w.floor_box("cabinet", x, y, 0.25, 0.45, 1.2, "cabinet")
    w.floor_box("cabinet", 0.0, 3.7, 0.6, 0.2, 0.9, "cabinet")
    for x, y in ((-4.55, 3.55), (4.55, -3.55)):
        w.pillar("plant", x, y, 0.2, 1.1, "plant")
    w.floor_box("partition", 0.0, -3.45, 0.05, 0.5, 1.5, "wall_alt")
    if partitioned:
        x0, x1, y = OFFICE_PARTITION
        w.floor_box("partition", (x0 + x1) / 2, y, (x1 - x0) / 2, WALL_THICKNESS / 2, 1.5,
                    "wall_alt")
    return w


def office_partitioned() -> SceneWriter:
    return office("office_partitioned", partitioned=True)


def office_walls(name: str = "office_walls", walls=OFFICE_WALLS,
                 height: float = OFFICE_WALL_HEIGHT) -> SceneWriter:
    """The office plus `walls` (default OFFICE_WALLS) of `height`: partition walls that the env
    places anew every episode."""
    w = office(name)
    w.box_movers(walls, height)
    return w


def canteen() -> SceneWriter:
    """Dynamic canteen, 12 x 10 m: eight tables with benches, a counter, pillars, six walkers."""
    w = SceneWriter("canteen", 6.0, 5.0)
    w.outer_walls()
    for cx in (-4.2, -1.3, 1.3, 4.2):
        for cy in (-2.2, 2.2):
            w.box("table", (cx, cy, 0.74), (0.7, 0.4, 0.02), "table")
            for end in (-1, 1):
                w.floor_box("table_leg", cx + end * 0.62, cy, 0.03, 0.3, 0.72, "pillar")
            for side in (-1, 1):
                w.floor_box("bench", cx, cy + side * 0.62, 0.7, 0.14, 0.45, "bench")
    w.floor_box("counter", 5.55, 0.0, 0.35, 2.2, 1.0, "counter")
    for x, y in ((0.0, -2.2), (0.0, 2.2)):
        w.floor_box("pillar", x, y, 0.25, 0.25, WALL_HEIGHT, "pillar")
    starts = [((a + b) / 2 + 0.5 * i, (c + d) / 2)
              for i, ((a, b, c, d), _) in enumerate(CANTEEN_LANES)]
    w.movers(len(CANTEEN_LANES), 0.22, 1.7, starts)
    return w


def maze_passages(route=MAZE_ROUTE, branches=MAZE_BRANCHES) -> set[frozenset]:
    pairs = list(zip(route[:-1], route[1:])) + list(branches)
    return {frozenset(p) for p in pairs}


def maze(name="maze", route=MAZE_ROUTE, branches=MAZE_BRANCHES) -> SceneWriter:
    xs, ys = maze_grid_lines()
    w = SceneWriter(name, xs[-1], ys[-1])
    w.half_x, w.half_y = xs[-1], ys[-1]
    open_ = maze_passages(route, branches)
    ncol, nrow = len(MAZE_COLUMNS), len(MAZE_ROWS)
    colours = ("wall", "wall_alt")
    # closed edges: vertical (i, r) on grid line x_i between cells (i-1, r) and (i, r), horizontal
    # (c, j) on grid line y_j between cells (c, j-1) and (c, j)
    def v_closed(i, r):
        return 0 <= r < nrow and (i in (0, ncol) or frozenset({(i - 1, r), (i, r)}) not in open_)

    def h_closed(c, j):
        return 0 <= c < ncol and (j in (0, nrow) or frozenset({(c, j - 1), (c, j)}) not in open_)

    # At a grid point a wall ending where another runs through ends inside it (0); otherwise a
    # horizontal wall covers the junction's square (1) and a vertical one ending there stops at
    # the horizontal wall's face (-1), or covers the square where no horizontal wall is (1).
    # Runs of closed edges merge into one box each so the scene has few geoms.
    def v_end(i, j):
        if h_closed(i - 1, j) and h_closed(i, j):
            return 0.0
        return -1.0 if h_closed(i - 1, j) or h_closed(i, j) else 1.0

    def h_end(c, j):
        return 0.0 if v_closed(c, j - 1) and v_closed(c, j) else 1.0

    for i in range(ncol + 1):
        run_start = None
        for r in range(nrow + 1):
            closed = v_closed(i, r)
            if closed and run_start is None:
                run_start = r
            if not closed and run_start is not None:
                ends = (v_end(i, run_start), v_end(i, r))
                w.wall(xs[i], ys[run_start], xs[i], ys[r], colours[i % 2], ends)
                run_start = None
    for j in range(nrow + 1):
        run_start = None
        for c in range(ncol + 1):
            closed = h_closed(c, j)
            if closed and run_start is None:
                run_start = c
            if not closed and run_start is not None:
                ends = (h_end(run_start, j), h_end(c, j))
                w.wall(xs[run_start], ys[j], xs[c], ys[j], colours[(j + 1) % 2], ends)
                run_start = None
    lanes = [lane for lane, _ in maze_mover_lanes()]
    w.movers(len(lanes), 0.12, 0.8, [((a + b) / 2, (c + d) / 2) for a, b, c, d in lanes])
    return w


def maze_forward() -> SceneWriter:
    return maze("maze_forward", MAZE_FORWARD_ROUTE, MAZE_FORWARD_BRANCHES)


SCENES = {"office": office, "office_partitioned": office_partitioned,
          "office_walls": office_walls, "canteen": canteen, "maze": maze,
          "maze_forward": maze_forward}


def main() -> None:
    for name, build in SCENES.items():
        path = HERE / f"{name}.xml"
        path.write_text(build().xml())
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
