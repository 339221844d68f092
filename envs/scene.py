"""Scenes: an MJCF file plus a small Python description, registered by name.

A `SceneSpec` says which MJCF file to load and what the XML cannot: the alert limit, where starts
and goals may be drawn, how the moving obstacles walk. `SceneGeometry` reads the compiled model
once, on the host, and derives what the environment needs: which geoms the camera and the
rangefinder see, the 2-D footprint of every static obstacle, and the free points where the robot
may start or find its goal. Adding a scene is `envs.register(SceneSpec(...))`; nothing in the
training code names a scene.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import pathlib
from typing import Optional

import mujoco
import numpy as np

from envs.errors import invalid
from envs.raycast import GEOM_BOX, GEOM_CAPSULE, GEOM_PLANE, GEOM_SPHERE, SUPPORTED

Rect = tuple[float, float, float, float]  # xmin, xmax, ymin, ymax

ROBOT_BODY = "robot"
GOAL_BODY = "goal"
MOVER_PREFIX = "mover_"
ROBOT_HEIGHT = 0.245


def xml_dir() -> pathlib.Path:
    """The folder holding the MJCF files: `envs/assets` when installed, `xml/` in a checkout."""
    checkout = pathlib.Path(__file__).resolve().parent.parent / "xml"
    if (checkout / "ugv.xml").is_file():
        return checkout
    installed = importlib.resources.files("envs") / "assets"
    path = pathlib.Path(str(installed))
    if not (path / "ugv.xml").is_file():
        raise FileNotFoundError(
            f"MJCF files not found in {checkout} or {path}; reinstall the package (pip install .)"
        )
    return path


@dataclasses.dataclass(frozen=True)
class MoverSpec:
    """A moving obstacle (a mocap capsule) that walks inside a rectangular lane.

    It keeps a constant speed drawn per episode and turns back at the lane's edges (its walls).
    """

    lane: Rect
    """The rectangle its centre stays in (m)."""
    axis: str = "x"
    """Walking direction: "x" or "y" (along that axis, either way) or "free" (any heading)."""
    speed_range: tuple[float, float] = (0.5, 1.5)
    """Speed ~ U(lo, hi) in m/s, drawn per episode."""
    yield_distance: float = 0.0
    """A pedestrian stops while the robot stands in its way: centre ahead of its own by at most
    this (m) along its heading, and within the two bodies' reach across it (`envs.movers`); it
    walks on once the way is clear. 0: it never stops, and walks through the robot."""

    def __post_init__(self):
        if self.axis not in ("x", "y", "free"):
            raise invalid("MoverSpec.axis", self.axis, "'x', 'y', 'free'")
        x0, x1, y0, y1 = self.lane
        if x0 > x1 or y0 > y1:
            raise invalid("MoverSpec.lane", self.lane, "(xmin, xmax, ymin, ymax)")
        if not 0 <= self.speed_range[0] <= self.speed_range[1]:
            raise invalid("MoverSpec.speed_range", self.speed_range, "0 <= lo <= hi")
        if not (isinstance(self.yield_distance, (int, float)) and self.yield_distance >= 0):
            raise invalid("MoverSpec.yield_distance", self.yield_distance, ">= 0 (metres)")


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """The Python half of a scene."""

    name: str
    """Registry name."""
    xml: str
    """MJCF file name, looked up in `xml_dir()`, or an absolute path."""
    description: str
    alert_limit: Optional[float] = None
    """AL in metres; default from `dynamic` (Table III: 0.5 static, 0.3 dynamic)."""
    dynamic: Optional[bool] = None
    """Whether the scene has moving obstacles; default: whether a mover's speed range reaches
    above 0 (movers of speed 0, walls placed anew each episode, stand still)."""
    training: bool = True
    """False for scenes kept unseen for generalisation tests (maze)."""
    start_region: Optional[Rect] = None
    """Where starts are drawn (free points inside it); None: anywhere free."""
    goal_region: Optional[Rect] = None
    """Where goals are drawn; None: anywhere free."""
    min_start_goal_distance: float = 2.0
    """Default minimum start-goal distance (m); an env override may change it."""
    movers: tuple[MoverSpec, ...] = ()
    """One entry per `mover_<i>` body of the MJCF, in order."""

    def __post_init__(self):
        if self.dynamic is None:
            object.__setattr__(self, "dynamic", any(m.speed_range[1] > 0 for m in self.movers))
        if self.alert_limit is None:
            object.__setattr__(self, "alert_limit", 0.3 if self.dynamic else 0.5)
        if self.alert_limit <= 0:
            raise invalid("SceneSpec.alert_limit", self.alert_limit, "> 0")
        if self.min_start_goal_distance < 0:
            raise invalid("SceneSpec.min_start_goal_distance", self.min_start_goal_distance,
                          ">= 0")

    def xml_path(self) -> pathlib.Path:
        path = pathlib.Path(self.xml)
        return path if path.is_absolute() else xml_dir() / path


def _point_box_distance(points: np.ndarray, centre, half, yaw) -> np.ndarray:
    """Distance from 2-D points (N, 2) to a rotated rectangle (0 inside)."""
    c, s = np.cos(yaw), np.sin(yaw)
    rel = points - centre
    local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], -1)
    outside = np.maximum(np.abs(local) - half, 0.0)
    return np.linalg.norm(outside, axis=-1)


@dataclasses.dataclass(frozen=True)
class Footprint:
    """The 2-D shape an obstacle occupies in the robot's height band (for free-space tests)."""

    kind: str  # "box" or "disc"
    centre: np.ndarray  # (2,)
    half: np.ndarray  # (2,) half sizes for a box; (radius, radius) for a disc
    yaw: float
    geom: int

    def distance(self, points: np.ndarray) -> np.ndarray:
        if self.kind == "box":
            return _point_box_distance(points, self.centre, self.half, self.yaw)
        return np.maximum(np.linalg.norm(points - self.centre, axis=-1) - self.half[0], 0.0)


class SceneGeometry:
    """Host-side facts about a compiled scene model, read once at environment construction."""

    def __init__(self, spec: SceneSpec, model: mujoco.MjModel):
        self.spec = spec
        self.model = model
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        self.geom_xpos = data.geom_xpos.copy()
        self.geom_xmat = data.geom_xmat.copy().reshape(-1, 3, 3)

        def body_id(name):
            i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
            if i < 0:
                raise ValueError(f"scene {spec.name!r}: MJCF {spec.xml} has no body {name!r}")
            return i

        self.robot_body = body_id(ROBOT_BODY)
        self.goal_body = body_id(GOAL_BODY)
        self.goal_mocap = int(model.body_mocapid[self.goal_body])
        mover_bodies = []
        while True:
            i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY,
                                  f"{MOVER_PREFIX}{len(mover_bodies)}")
            if i < 0:
                break
            mover_bodies.append(i)
        if len(mover_bodies) != len(spec.movers):
            raise ValueError(
                f"scene {spec.name!r}: MJCF has {len(mover_bodies)} mover bodies but the "
                f"description lists {len(spec.movers)} MoverSpec entries")
        self.mover_mocap = np.array([model.body_mocapid[b] for b in mover_bodies], np.int32)
        if np.any(self.mover_mocap < 0) or self.goal_mocap < 0:
            raise ValueError(f"scene {spec.name!r}: goal and mover bodies must be mocap bodies")
        self.mover_height = np.array([model.body_pos[b][2] for b in mover_bodies], np.float32)

        gb = model.geom_bodyid
        self.robot_geoms = np.flatnonzero(gb == self.robot_body)
        self.goal_geoms = np.flatnonzero(gb == self.goal_body)
        self.mover_geoms = np.flatnonzero(np.isin(gb, mover_bodies))
        visible = model.geom_rgba[:, 3] > 0
        not_robot = gb != self.robot_body
        self.camera_geoms = np.flatnonzero(visible & not_robot)
        types = model.geom_type
        unsupported = sorted({mujoco.mjtGeom(int(t)).name for t in types[self.camera_geoms]
                              if int(t) not in SUPPORTED})
        if unsupported:
            raise ValueError(f"scene {spec.name!r} uses unsupported geom types {unsupported}; "
                             "use boxes, capsules, spheres and planes only")
        obstacle = not_robot & (gb != self.goal_body) & (types != GEOM_PLANE)
        self.obstacle_geoms = np.flatnonzero(obstacle)  # what the rangefinder sees
        self.static_obstacle_geoms = np.setdiff1d(self.obstacle_geoms, self.mover_geoms)
        self.footprints = self._footprints()
        self.bounds = self._bounds()
        self.diagonal = float(np.hypot(self.bounds[1] - self.bounds[0],
                                       self.bounds[3] - self.bounds[2]))

    def _footprints(self) -> list[Footprint]:
        """Static obstacles that reach into the robot's height band, as 2-D shapes."""
        m = self.model
        out = []
        for g in self.static_obstacle_geoms:
            t, size = int(m.geom_type[g]), m.geom_size[g]
            pos, mat = self.geom_xpos[g], self.geom_xmat[g]
            if t == GEOM_BOX:
                # extent along world z of the rotated box
                zext = np.abs(mat[2]) @ size
                if pos[2] - zext > ROBOT_HEIGHT:
                    continue
                if abs(mat[2, 2]) < 0.999:
                    raise ValueError(f"geom {g}: only boxes rotated about z are supported")
                yaw = float(np.arctan2(mat[1, 0], mat[0, 0]))
                out.append(Footprint("box", pos[:2].copy(), size[:2].copy(), yaw, int(g)))
            elif t in (GEOM_CAPSULE, GEOM_SPHERE):
                r = size[0]
                half = size[1] if t == GEOM_CAPSULE else 0.0
                if t == GEOM_CAPSULE and abs(mat[2, 2]) < 0.999:
                    raise ValueError(f"geom {g}: capsule obstacles must be vertical")
                if pos[2] - half - r > ROBOT_HEIGHT:
                    continue
                out.append(Footprint("disc", pos[:2].copy(), np.array([r, r]), 0.0, int(g)))
        return out

    def _bounds(self) -> Rect:
        """The axis-aligned extent of all static obstacle footprints (the outer walls)."""
        lo, hi = [], []
        for f in self.footprints:
            if f.kind == "box":
                c, s = abs(np.cos(f.yaw)), abs(np.sin(f.yaw))
                ext = np.array([c * f.half[0] + s * f.half[1], s * f.half[0] + c * f.half[1]])
            else:
                ext = f.half
            lo.append(f.centre - ext)
            hi.append(f.centre + ext)
        lo, hi = np.min(lo, 0), np.max(hi, 0)
        return (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Distance from 2-D points to the nearest static obstacle footprint."""
        d = np.full(points.shape[0], np.inf)
        for f in self.footprints:
            d = np.minimum(d, f.distance(points))
        return d

    def free_points(self, radius: float, spacing: float = 0.1,
                    region: Optional[Rect] = None) -> np.ndarray:
        """Grid points (N, 2) at least `radius` from every static obstacle, inside `region`."""
        x0, x1, y0, y1 = self.bounds if region is None else region
        xs = np.arange(x0 + spacing / 2, x1, spacing)
        ys = np.arange(y0 + spacing / 2, y1, spacing)
        grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
        return grid[self.clearance(grid) >= radius].astype(np.float32)


def load_model(spec: SceneSpec) -> mujoco.MjModel:
    path = spec.xml_path()
    if not path.is_file():
        raise FileNotFoundError(f"scene {spec.name!r}: MJCF file {path} does not exist")
    return mujoco.MjModel.from_xml_path(str(path))
