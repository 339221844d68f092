"""A JAX ray caster over the primitive geoms of an MJX model (boxes, capsules, spheres, planes).

Both the fisheye camera and the rangefinder use it. It reads each geom's pose from the MJX data
(`geom_xpos`, `geom_xmat`) and its size from the model, so it sees exactly the geoms MJX
simulates, and agrees with `mujoco.mj_ray` / `mjx.ray` (tests/test_raycast.py). It exists instead
of `mjx.ray` vmapped over pixels because it also returns the surface normal (for shading), takes a
fixed subset of geoms chosen at construction (the robot's own body is never in it), and is written
so that XLA fuses the whole rays x geoms test into one reduction: every quantity is an explicit
(rays, geoms) array of scalars, never a (rays, geoms, 3) array reduced over its last axis, which
XLA would materialise (3.5x slower on CPU, measured). Per-geom quantities that do not depend on
the ray (the origin in each geom's frame) are computed once per geom, not per ray.

Geom subsets are static (NumPy index arrays), so each caster compiles to straight-line code per
geom type.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

# a NumPy scalar: importing envs must not start a JAX backend (a multi-process run calls
# jax.distributed.initialize first)
INF = np.float32(np.inf)
_EPS = 1e-9

GEOM_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
GEOM_SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
GEOM_CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
GEOM_BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
SUPPORTED = {GEOM_PLANE: "plane", GEOM_SPHERE: "sphere", GEOM_CAPSULE: "capsule", GEOM_BOX: "box"}


@struct.dataclass
class Hit:
    """Result of casting R rays: distance (inf when nothing is hit), geom id (-1), normal."""

    distance: jax.Array  # (R,)
    geom: jax.Array  # (R,) int32, MuJoCo geom id
    normal: jax.Array  # (R, 3) world-frame outward unit normal (zeros on a miss)


def _origin_local(xpos, xmat, ids, origin):
    """The ray origin in each geom's frame: three (G,) arrays (one origin for all rays)."""
    rel = origin[None, :] - xpos[ids]  # (G, 3)
    m = xmat[ids]
    return [rel[:, 0] * m[:, 0, i] + rel[:, 1] * m[:, 1, i] + rel[:, 2] * m[:, 2, i]
            for i in range(3)]


def _dirs_local(xmat, ids, dirs):
    """Ray directions in each geom's frame: three (R, G) arrays."""
    m = xmat[ids]
    dx, dy, dz = (dirs[:, k:k + 1] for k in range(3))
    return [dx * m[None, :, 0, i] + dy * m[None, :, 1, i] + dz * m[None, :, 2, i]
            for i in range(3)]


def _dirs_upright(xmat, ids, dirs):
    """Directions in the frames of geoms rotated about z only: x, y are (R, G), z stays (R, 1)."""
    c, s = xmat[ids][:, 0, 0], xmat[ids][:, 1, 0]
    dx, dy, dz = (dirs[:, k:k + 1] for k in range(3))
    return [dx * c[None] + dy * s[None], dy * c[None] - dx * s[None], dz]


def _recip(d):
    """1 / d, with |d| < eps taken as eps (a ray parallel to a slab never crosses it)."""
    return 1.0 / jnp.where(jnp.abs(d) < _EPS, _EPS, d)


def _slab(size, o, d):
    """Ray-box distance by the slab method; half sizes (..., 3) of G boxes ((G, 3), or any
    shape broadcasting against the per-axis arrays), o (G,) per axis, d (R, G) or (R, 1) per
    axis."""
    tn = -INF
    tf = INF
    for i in range(3):
        s = size[..., i]
        inv = _recip(d[i])
        t1 = (-s - o[i]) * inv
        t2 = (s - o[i]) * inv
        tn = jnp.maximum(tn, jnp.minimum(t1, t2))
        tf = jnp.minimum(tf, jnp.maximum(t1, t2))
    hit = (tf >= tn) & (tf >= 0)
    return jnp.where(hit, jnp.where(tn >= 0, tn, tf), INF)


def _quadratic_first(a, b, c):
    """Smallest t >= 0 solving a t^2 + 2 b t + c = 0, inf when none."""
    disc = b * b - a * c
    root = jnp.sqrt(jnp.maximum(disc, 0.0))
    if isinstance(a, (int, float)):  # a unit direction's sphere: no select of constants
        inv_a = 1.0 / max(abs(a), _EPS)  # (Pallas's Triton lowering cannot divide by one)
    else:
        inv_a = 1.0 / jnp.where(jnp.abs(a) < _EPS, _EPS, a)
    t0 = (-b - root) * inv_a
    t1 = (-b + root) * inv_a
    t = jnp.where(t0 >= 0, t0, t1)
    return jnp.where((disc >= 0) & (t >= 0), t, INF)


def _sphere_at(radius, o, d, zc):
    """Rays of unit direction against spheres of `radius` centred at local (0, 0, zc)."""
    oz = o[2] - zc
    b = o[0] * d[0] + o[1] * d[1] + oz * d[2]
    c = o[0] * o[0] + o[1] * o[1] + oz * oz - radius * radius
    return _quadratic_first(1.0, b, c)


def _capsule(size, o, d):
    """Capsules along their local z; o (G,) per axis, d (R, G) or (R, 1) per axis."""
    r, h = size[..., 0], size[..., 1]
    a = d[0] * d[0] + d[1] * d[1]
    b = o[0] * d[0] + o[1] * d[1]
    c = o[0] * o[0] + o[1] * o[1] - r * r
    t = _quadratic_first(a, b, c)
    t = jnp.where(jnp.abs(o[2] + t * d[2]) <= h, t, INF)
    for zc, top in ((h, True), (-h, False)):
        ts = _sphere_at(r, o, d, zc)
        z = o[2] + ts * d[2]
        on_cap = (z >= zc) if top else (z <= zc)
        t = jnp.minimum(t, jnp.where(on_cap, ts, INF))
    return t


def _sphere(size, o, d):
    return _sphere_at(size[..., 0], o, d, 0.0)


def _plane(size, o, d):
    t = -o[2] / jnp.where(jnp.abs(d[2]) < _EPS, -_EPS, d[2])
    hit = (d[2] < -_EPS) & (t >= 0)  # only the front face (+z side) is solid, as in MuJoCo
    for i in range(2):
        s = size[..., i]
        hit &= (s <= 0) | (jnp.abs(o[i] + t * d[i]) <= s)
    return jnp.where(hit, t, INF)


_TESTS = {GEOM_BOX: _slab, GEOM_CAPSULE: _capsule, GEOM_SPHERE: _sphere, GEOM_PLANE: _plane}


def _min_with_index(t, ids):
    """One fused variadic reduction over the last (geom) axis: (min distance, its geom id).
    `ids` broadcasts against `t`: (G,) geom ids for (R, G) or (R, 1) distances, or per-cell
    candidate ids."""

    def pick(a, b):
        (ta, ia), (tb, ib) = a, b
        first = ta <= tb
        return jnp.where(first, ta, tb), jnp.where(first, ia, ib)

    ids = jnp.asarray(ids, jnp.int32)
    shape = jnp.broadcast_shapes(t.shape, ids.shape)
    t, idx = jnp.broadcast_to(t, shape), jnp.broadcast_to(ids, shape)
    return jax.lax.reduce((t, idx), (INF, jnp.int32(-1)), pick, (len(shape) - 1,))


SELECTIONS = ("top_k", "min_passes")
"""How `CulledCaster` picks each cell's nearest candidates: `lax.top_k` (the default; on a GPU it
lowers to a sort, which was 39 % of the culled caster's device time on an H100 in session 6), or
k passes of a min reduction (`_k_smallest`; 7 % slower on the CPU, not yet timed on a GPU)."""


def _k_smallest(key, k: int):
    """The k smallest entries of each row of `key` (..., N), ascending, and their column indices
    (clamped to 0 where fewer than k are finite; the value is then inf): k passes of one min
    reduction each, masking the column each pass took."""
    cols = jnp.arange(key.shape[-1], dtype=jnp.int32)
    values, indices = [], []
    for _ in range(k):
        v, i = _min_with_index(key, cols)
        values.append(v)
        indices.append(jnp.maximum(i, 0))
        key = jnp.where(cols == i[..., None], INF, key)
    return jnp.stack(values, -1), jnp.stack(indices, -1)


def _upright_geoms(model: mujoco.MjModel, geom_ids: np.ndarray) -> np.ndarray:
    """Which geoms can never tilt: on static or mocap bodies and rotated about z only (their
    local z axis is world z). The env moves mocap bodies only in position."""
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    body = model.geom_bodyid[geom_ids]
    fixed = (model.body_weldid[body] == 0) | (model.body_mocapid[body] >= 0)
    zz = data.geom_xmat.reshape(-1, 3, 3)[geom_ids, 2, 2]
    return fixed & (np.abs(zz) > 1.0 - 1e-6)


def _local_normal(local, size, gtype):
    """Unit outward normal, in the geom frame, at geom-frame points `local` (three (R,) arrays)
    on geoms of half sizes `size` (three (R,) arrays) and types `gtype` (R,): a box's face whose
    normalised coordinate is largest, a capsule's away from its axis segment, a sphere's from
    its centre, a plane's +z."""
    rel_n = [jnp.abs(local[i]) / jnp.maximum(size[i], _EPS) for i in range(3)]
    ax0 = (rel_n[0] >= rel_n[1]) & (rel_n[0] >= rel_n[2])
    ax1 = ~ax0 & (rel_n[1] >= rel_n[2])
    ax2 = ~ax0 & ~ax1
    n_box = [jnp.where(a, jnp.sign(local[i]), 0.0) for i, a in enumerate((ax0, ax1, ax2))]
    zc = jnp.clip(local[2], -size[1], size[1])
    n_cap = [local[0], local[1], local[2] - zc]
    is_box, is_cap = gtype == GEOM_BOX, gtype == GEOM_CAPSULE
    is_sph = gtype == GEOM_SPHERE
    n = [jnp.where(is_box, n_box[i], jnp.where(is_cap, n_cap[i], jnp.where(
        is_sph, local[i], 1.0 if i == 2 else 0.0))) for i in range(3)]
    norm = jnp.maximum(jnp.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]), _EPS)
    return [x / norm for x in n]


class RayCaster:
    """Casts rays from one origin against a fixed subset of a model's geoms.

    Args:
      model: the compiled `mujoco.MjModel` (geom types and sizes are read here).
      geom_ids: ids of the geoms the rays may hit. Types other than box, capsule, sphere and
        plane raise `ValueError` (MJX's own ray caster silently skips cylinders).

    Geoms that can never tilt (static or mocap, rotated about z only: every obstacle of the
    built-in scenes) take a cheaper test: their local z is world z, so the z-slab of a box needs
    one division per ray instead of one per ray and geom, and a vertical capsule is
    rotation-invariant about its axis. Other geoms take the general test. Both are exact.
    """

    def __init__(self, model: mujoco.MjModel, geom_ids):
        geom_ids = np.asarray(sorted(set(int(g) for g in geom_ids)), np.int32)
        types = model.geom_type[geom_ids]
        bad = sorted({int(t) for t in types} - set(SUPPORTED))
        if bad:
            names = [mujoco.mjtGeom(t).name for t in bad]
            raise ValueError(f"ray casting supports box, capsule, sphere, plane; got {names}")
        self.geom_ids = geom_ids
        upright = _upright_geoms(model, geom_ids)
        self.groups = []  # (type, upright, ids)
        for t in SUPPORTED:
            for up in (True, False):
                sel = (types == t) & (upright == up)
                if np.any(sel):
                    self.groups.append((t, up and t in (GEOM_BOX, GEOM_CAPSULE), geom_ids[sel]))
        self._size = np.asarray(model.geom_size, np.float32)
        self._type = np.asarray(model.geom_type, np.int32)
        # every geom rotated about z only: normals need a yaw, not a 3 x 3 frame (`normal`)
        self.all_upright = bool(upright.all())

    @property
    def num_geoms(self) -> int:
        return int(self.geom_ids.size)

    def distance(self, xpos: jax.Array, xmat: jax.Array, origin: jax.Array, dirs: jax.Array
                 ) -> tuple[jax.Array, jax.Array]:
        """Nearest hit along each ray: (distance (R,), geom id (R,)); inf / -1 on a miss.

        xpos (ngeom, 3) and xmat (ngeom, 3, 3) or (ngeom, 9) are MJX's `geom_xpos` /
        `geom_xmat`; origin (3,), shared by all rays; dirs (R, 3), unit length.
        """
        dirs = jnp.asarray(dirs, jnp.float32)
        origin = jnp.asarray(origin, jnp.float32)
        xpos = jnp.asarray(xpos, jnp.float32)
        xmat = jnp.reshape(jnp.asarray(xmat, jnp.float32), (-1, 3, 3))
        best_t = jnp.full(dirs.shape[:1], INF)
        best_id = jnp.full(dirs.shape[:1], -1, jnp.int32)
        for gtype, upright, ids in self.groups:
            if upright and gtype == GEOM_CAPSULE:
                # symmetric about its axis: world x, y serve as local x, y
                rel = origin[None, :] - xpos[ids]
                o = [rel[:, 0], rel[:, 1], rel[:, 2]]
                d = [dirs[:, k:k + 1] for k in range(3)]
            else:
                o = _origin_local(xpos, xmat, ids, origin)
                d = (_dirs_upright if upright else _dirs_local)(xmat, ids, dirs)
            t = _TESTS[gtype](jnp.asarray(self._size[ids]), o, d)
            t_min, id_min = _min_with_index(t, ids)
            closer = t_min < best_t
            best_t = jnp.where(closer, t_min, best_t)
            best_id = jnp.where(closer, id_min, best_id)
        return best_t, best_id

    def normal(self, xpos, xmat, points, geom, general: bool = False):
        """World-frame outward normal at hit `points` (R, 3) on geoms `geom` (R,).

        Written as explicit per-component arithmetic on (R,) arrays (as `distance` is): a
        batched 3 x 3 `einsum` per ray would be a separate, unfused kernel. When every geom of
        the caster is upright (rotated about z only, as in the built-in scenes), the geom frame
        is its yaw: one gather of a packed per-geom row (centre, cos, sin, half sizes, type)
        per ray instead of six, and a 2-D rotation each way (`_normal_upright`); `general=True`
        takes the full-frame path regardless (the reference it is tested against)."""
        if self.all_upright and not general:
            return self._normal_upright(xpos, xmat, points, geom)
        xpos = jnp.asarray(xpos, jnp.float32)
        xmat = jnp.reshape(jnp.asarray(xmat, jnp.float32), (-1, 9))
        g = jnp.maximum(geom, 0)
        p, m = xpos[g], xmat[g]  # (R, 3), (R, 9) row-major: m[:, 3 j + i] = R[j, i]
        rel = [points[:, j] - p[:, j] for j in range(3)]
        local = [rel[0] * m[:, i] + rel[1] * m[:, 3 + i] + rel[2] * m[:, 6 + i] for i in range(3)]
        size = jnp.asarray(self._size)[g]
        n = _local_normal(local, [size[:, i] for i in range(3)], jnp.asarray(self._type)[g])
        world = [m[:, 3 * j] * n[0] + m[:, 3 * j + 1] * n[1] + m[:, 3 * j + 2] * n[2]
                 for j in range(3)]
        return jnp.where((geom >= 0)[:, None], jnp.stack(world, -1), 0.0)

    def _normal_upright(self, xpos, xmat, points, geom):
        """`normal` for geoms whose frame is a rotation about world z (see there)."""
        xpos = jnp.asarray(xpos, jnp.float32)
        xmat = jnp.reshape(jnp.asarray(xmat, jnp.float32), (-1, 9))
        # one row per geom: centre (3), cos and sin of its yaw, half sizes (3), type
        table = jnp.concatenate([xpos, xmat[:, 0:1], xmat[:, 3:4], jnp.asarray(self._size),
                                 jnp.asarray(self._type, jnp.float32)[:, None]], axis=1)
        row = table[jnp.maximum(geom, 0)]  # (R, 9)
        c, s = row[:, 3], row[:, 4]
        rx, ry, rz = (points[:, j] - row[:, j] for j in range(3))
        local = [rx * c + ry * s, ry * c - rx * s, rz]  # world -> geom frame
        nx, ny, nz = _local_normal(local, [row[:, 5], row[:, 6], row[:, 7]], row[:, 8])
        world = [nx * c - ny * s, nx * s + ny * c, nz]  # geom -> world frame
        return jnp.where((geom >= 0)[:, None], jnp.stack(world, -1), 0.0)

    def cast(self, xpos, xmat, origin, dirs) -> Hit:
        """Distances, geom ids and normals for R rays from one origin."""
        t, g = self.distance(xpos, xmat, origin, dirs)
        points = origin + jnp.where(jnp.isfinite(t), t, 0.0)[:, None] * dirs
        return Hit(distance=t, geom=g, normal=self.normal(xpos, xmat, points, g))


class CulledCaster:
    """The camera's ray caster with per-frame culling, exact where its candidate lists hold.

    The scenes are 2.5-D: obstacles are upright boxes on a floor, the camera sits at a fixed
    height. A ray's azimuth (its direction in the floor plane) decides which footprints it can
    cross, and its elevation how far over the floor it travels between the lowest bottom and the
    highest top of those boxes. So the rays are sorted once, at construction, into cells of
    `rays_per_cell` rays (by camera-frame azimuth, then elevation); each cell has a static
    azimuth interval and a static horizontal reach. Per frame, every upright box whose bounding
    circle's angular interval (seen from the camera) overlaps a cell's, and whose nearest point
    is within the cell's reach, is a candidate for that cell; each cell tests its `candidates`
    nearest candidates only (`lax.top_k`), instead of every box. Planes, capsules, spheres,
    tilted geoms and boxes wider than `max_radius` (walls) are tested against every ray, as
    `RayCaster` does. With `capsule_candidates` > 0, upright capsules (the pedestrians, plants)
    form a second pool of which each cell tests that many nearest: on the CPU 1.6x faster
    distances in the canteen (7 capsules), but on an H100 the default camera was 1.5x slower
    with it (canteen 65k against 98k frames/s, office 54k against 76k; BENCHMARKS.md, session
    7), so it is off by default.

    A cell with more candidates than `candidates` drops the farthest ones; `overflow` counts
    such cells, and the exactness test against `mujoco.mj_ray` bounds what they cost (the
    defaults, 32-ray cells in 8 elevation bands with 8 candidates, were chosen on 128 random
    poses a scene at 128 x 160: about 1 % of office cells overflow, and 99.997 % of pixels hit
    the same geom as the reference, the walls being always tested). The
    reference path is `RayCaster` over the same geoms (`FisheyeCamera(..., culling=False)`).
    """

    # below this many rays a frame's brute force costs less than choosing candidates
    MIN_RAYS = 4096

    def __init__(self, model: mujoco.MjModel, geom_ids, dirs: np.ndarray, origin_z: float,
                 rays_per_cell: int = 32, elevation_bands: int = 8, candidates: int = 8,
                 max_radius: float = 1.5, selection: str = "top_k", capsule_candidates: int = 0):
        if selection not in SELECTIONS:
            raise ValueError(f"selection={selection!r} is invalid; allowed: "
                             f"{', '.join(SELECTIONS)}")
        if not isinstance(capsule_candidates, int) or capsule_candidates < 0:
            raise ValueError(f"capsule_candidates={capsule_candidates!r} is invalid; allowed: "
                             "an integer >= 0 (0: capsules tested against every ray)")
        self.selection = selection
        geom_ids = np.asarray(sorted(set(int(g) for g in geom_ids)), np.int32)
        upright = _upright_geoms(model, geom_ids)
        size = np.asarray(model.geom_size[geom_ids], np.float32)
        radius = np.hypot(size[:, 0], size[:, 1])
        box = model.geom_type[geom_ids] == GEOM_BOX
        culled = box & upright & (radius <= max_radius)
        capsule = ((model.geom_type[geom_ids] == GEOM_CAPSULE) & upright
                   & (size[:, 0] <= max_radius) & (capsule_candidates > 0))
        self.culled_ids = geom_ids[culled]
        self.capsule_ids = geom_ids[capsule]
        rest = geom_ids[~culled & ~capsule]
        self.rest = RayCaster(model, rest) if rest.size else None
        self.candidates = int(min(candidates, max(1, self.culled_ids.size)))
        self.capsule_candidates = int(min(capsule_candidates, self.capsule_ids.size))
        self._size = jnp.asarray(size[culled]) if culled.any() else None
        self._radius = np.asarray(radius[culled], np.float32)
        self._capsule_size = np.asarray(size[capsule], np.float32)
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        # the vertical extent of everything culled: box half heights, capsule half length + r
        zc = np.concatenate([data.geom_xpos[self.culled_ids, 2],
                             data.geom_xpos[self.capsule_ids, 2]])
        half = np.concatenate([size[culled, 2], size[capsule, 1] + size[capsule, 0]])
        top = float(np.max(zc + half)) if zc.size else origin_z
        bottom = float(np.min(zc - half)) if zc.size else origin_z

        dirs = np.asarray(dirs, np.float32)
        r = dirs.shape[0]
        azimuth = np.arctan2(dirs[:, 1], dirs[:, 0])
        n_cells = max(1, r // rays_per_cell)
        per = -(-r // n_cells)
        order = np.argsort(azimuth, kind="stable")
        bands = max(1, min(elevation_bands, per))
        # azimuth chunks of bands x per rays, each split into elevation bands of `per` rays
        chunk = per * bands
        perm = []
        for start in range(0, r, chunk):
            idx = order[start:start + chunk]
            idx = idx[np.argsort(dirs[idx, 2], kind="stable")]
            perm.append(idx)
        perm = np.concatenate(perm)
        pad = (-perm.size) % per
        perm = np.concatenate([perm, np.repeat(perm[-1:], pad)])
        self.cells = perm.size // per
        self.per_cell = per
        self.perm = perm.astype(np.int32)  # cell-major ray order -> pixel index
        inverse = np.empty(r, np.int32)
        inverse[self.perm[::-1]] = np.arange(self.perm.size, dtype=np.int32)[::-1]
        self.inverse = inverse  # pixel -> its (first) slot in cell-major order
        cell_dirs = dirs[self.perm].reshape(self.cells, per, 3)
        az = np.arctan2(cell_dirs[..., 1], cell_dirs[..., 0])
        # each cell's azimuth interval as a centre and half-width (the cells of one chunk are
        # contiguous in sorted azimuth; nothing wraps but the chunk holding +-pi, widened)
        lo, hi = az.min(1), az.max(1)
        wraps = (hi - lo) > np.pi
        shifted = np.where(az < 0, az + 2 * np.pi, az)
        lo = np.where(wraps, shifted.min(1), lo)
        hi = np.where(wraps, shifted.max(1), hi)
        self.cell_mid = ((lo + hi) / 2).astype(np.float32)
        self.cell_half = ((hi - lo) / 2).astype(np.float32)
        h = np.hypot(cell_dirs[..., 0], cell_dirs[..., 1])
        dz = cell_dirs[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            reach = np.where(dz > 1e-9, (top - origin_z) * h / dz,
                             np.where(dz < -1e-9, (origin_z - bottom) * h / -dz, np.inf))
        self.cell_reach = np.maximum(np.nan_to_num(reach.max(1), posinf=np.float32(3e38)),
                                     0.0).astype(np.float32)
        self.cell_dirs = cell_dirs

    def _candidates(self, xpos, origin, yaw, ids=None, radius=None, k=None):
        """(cells, k) indices into the pool `ids` (default: the culled boxes, culled_ids, their
        bounding radii and K = candidates), their validity, and the overflow count (cells with
        more candidates than k)."""
        if ids is None:
            ids, radius, k = self.culled_ids, self._radius, self.candidates
        c = xpos[ids]
        rx, ry = c[:, 0] - origin[0], c[:, 1] - origin[1]
        dist = jnp.sqrt(rx * rx + ry * ry)
        rad = jnp.asarray(radius)
        phi = jnp.arctan2(ry, rx) - yaw
        width = jnp.where(dist > rad, jnp.arcsin(jnp.minimum(rad / jnp.maximum(dist, 1e-9), 1.0)),
                          np.float32(np.pi))
        near = jnp.maximum(dist - rad, 0.0)
        gap = phi[None, :] - jnp.asarray(self.cell_mid)[:, None]
        gap = jnp.abs(jnp.pi - jnp.mod(jnp.pi - gap, 2 * jnp.pi))  # |wrap(gap)|
        hit = ((gap <= width[None, :] + jnp.asarray(self.cell_half)[:, None] + 1e-4)
               & (near[None, :] <= jnp.asarray(self.cell_reach)[:, None]))
        key = jnp.where(hit, near[None, :], INF)
        if self.selection == "top_k":
            neg, idx = jax.lax.top_k(-key, k)
            nearest = -neg
        else:
            nearest, idx = _k_smallest(key, k)
        overflow = jnp.sum(jnp.sum(hit, axis=1) > k)
        return idx, jnp.isfinite(nearest), overflow

    def distance(self, xpos, xmat, origin, yaw) -> tuple[jax.Array, jax.Array]:
        """Nearest hit of each camera ray (pixel order) from a camera at `origin` heading
        `yaw`: (distance (R,), geom id (R,))."""
        t, g, _ = self.distance_with_overflow(xpos, xmat, origin, yaw)
        return t, g

    def distance_with_overflow(self, xpos, xmat, origin, yaw):
        """(distance (R,), geom id (R,), overflow count) in pixel order."""
        origin = jnp.asarray(origin, jnp.float32)
        xpos = jnp.asarray(xpos, jnp.float32)
        xmat = jnp.reshape(jnp.asarray(xmat, jnp.float32), (-1, 3, 3))
        cam = jnp.asarray(self.cell_dirs)  # (C, n, 3) camera frame
        cy, sy = jnp.cos(yaw), jnp.sin(yaw)
        dx = cy * cam[..., 0] - sy * cam[..., 1]
        dy = sy * cam[..., 0] + cy * cam[..., 1]
        dz = cam[..., 2]
        best_t = jnp.full(dx.shape, INF)
        best_id = jnp.full(dx.shape, -1, jnp.int32)
        overflow = jnp.int32(0)
        if self.culled_ids.size:
            idx, valid, overflow = self._candidates(xpos, origin, yaw)  # (C, K)
            ids = jnp.asarray(self.culled_ids)[idx]
            centre = xpos[ids]  # (C, K, 3)
            rc, rs = xmat[ids][..., 0, 0], xmat[ids][..., 1, 0]  # rotation about z
            size = self._size[idx]  # (C, K, 3)
            rel = origin - centre
            o = [rel[..., 0] * rc + rel[..., 1] * rs, rel[..., 1] * rc - rel[..., 0] * rs,
                 rel[..., 2]]
            o = [x[:, None, :] for x in o]  # (C, 1, K)
            d = [dx[..., None] * rc[:, None] + dy[..., None] * rs[:, None],
                 dy[..., None] * rc[:, None] - dx[..., None] * rs[:, None], dz[..., None]]
            t = jnp.where(valid[:, None, :], _slab(size[:, None], o, d), INF)  # (C, n, K)
            best_t, best_id = _min_with_index(t, ids[:, None, :])
        if self.capsule_candidates:
            # upright capsules: symmetric about their vertical axis, world x, y serve as local
            idx, valid, over = self._candidates(
                xpos, origin, yaw, self.capsule_ids, self._capsule_size[:, 0],
                self.capsule_candidates)
            overflow = overflow + over
            ids = jnp.asarray(self.capsule_ids)[idx]  # (C, Kc)
            rel = origin - xpos[ids]
            o = [rel[..., i][:, None, :] for i in range(3)]  # (C, 1, Kc)
            d = [dx[..., None], dy[..., None], dz[..., None]]
            size = jnp.asarray(self._capsule_size)[idx][:, None]  # (C, 1, Kc, 3)
            t = jnp.where(valid[:, None, :], _capsule(size, o, d), INF)  # (C, n, Kc)
            cap_t, cap_id = _min_with_index(t, ids[:, None, :])
            closer = cap_t < best_t
            best_t = jnp.where(closer, cap_t, best_t)
            best_id = jnp.where(closer, cap_id, best_id)
        flat_t, flat_id = best_t.reshape(-1), best_id.reshape(-1)
        if self.rest is not None:
            world = jnp.stack([dx, dy, jnp.broadcast_to(dz, dx.shape)], -1).reshape(-1, 3)
            t_rest, id_rest = self.rest.distance(xpos, xmat, origin, world)
            closer = t_rest < flat_t
            flat_t = jnp.where(closer, t_rest, flat_t)
            flat_id = jnp.where(closer, id_rest, flat_id)
        inv = jnp.asarray(self.inverse)
        return flat_t[inv], flat_id[inv], overflow
