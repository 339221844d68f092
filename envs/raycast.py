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


def _slab(size, o, d):
    """Ray-box distance by the slab method; o (G,) per axis, d (R, G) or (R, 1) per axis."""
    tn = -INF
    tf = INF
    for i in range(3):
        s = size[:, i]
        inv = 1.0 / jnp.where(jnp.abs(d[i]) < _EPS, _EPS, d[i])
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
    r, h = size[:, 0], size[:, 1]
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
    return _sphere_at(size[:, 0], o, d, 0.0)


def _plane(size, o, d):
    t = -o[2] / jnp.where(jnp.abs(d[2]) < _EPS, -_EPS, d[2])
    hit = (d[2] < -_EPS) & (t >= 0)  # only the front face (+z side) is solid, as in MuJoCo
    for i in range(2):
        s = size[:, i]
        hit &= (s <= 0) | (jnp.abs(o[i] + t * d[i]) <= s)
    return jnp.where(hit, t, INF)


_TESTS = {GEOM_BOX: _slab, GEOM_CAPSULE: _capsule, GEOM_SPHERE: _sphere, GEOM_PLANE: _plane}


def _min_with_index(t, ids):
    """One fused variadic reduction over the geom axis: (min distance, its geom id)."""

    def pick(a, b):
        (ta, ia), (tb, ib) = a, b
        first = ta <= tb
        return jnp.where(first, ta, tb), jnp.where(first, ia, ib)

    t = jnp.broadcast_to(t, (t.shape[0], ids.size))
    idx = jnp.broadcast_to(jnp.asarray(ids, jnp.int32)[None, :], t.shape)
    return jax.lax.reduce((t, idx), (INF, jnp.int32(-1)), pick, (1,))


def _upright_geoms(model: mujoco.MjModel, geom_ids: np.ndarray) -> np.ndarray:
    """Which geoms can never tilt: on static or mocap bodies and rotated about z only (their
    local z axis is world z). The env moves mocap bodies only in position."""
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    body = model.geom_bodyid[geom_ids]
    fixed = (model.body_weldid[body] == 0) | (model.body_mocapid[body] >= 0)
    zz = data.geom_xmat.reshape(-1, 3, 3)[geom_ids, 2, 2]
    return fixed & (np.abs(zz) > 1.0 - 1e-6)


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

    def normal(self, xpos, xmat, points, geom):
        """World-frame outward normal at hit `points` (R, 3) on geoms `geom` (R,)."""
        xpos = jnp.asarray(xpos, jnp.float32)
        xmat = jnp.reshape(jnp.asarray(xmat, jnp.float32), (-1, 3, 3))
        g = jnp.maximum(geom, 0)
        p, m = xpos[g], xmat[g]  # (R, 3), (R, 3, 3)
        local = jnp.einsum("rji,rj->ri", m, points - p)
        size = jnp.asarray(self._size)[g]
        gtype = jnp.asarray(self._type)[g]
        # box: the face whose normalised coordinate is largest
        rel = jnp.abs(local) / jnp.maximum(size, _EPS)
        axis = jnp.argmax(rel, axis=-1)
        n_box = jax.nn.one_hot(axis, 3) * jnp.sign(jnp.take_along_axis(local, axis[:, None], -1))
        # capsule: away from the nearest point of the axis segment
        zc = jnp.clip(local[:, 2], -size[:, 1], size[:, 1])
        n_cap = local - jnp.stack([jnp.zeros_like(zc), jnp.zeros_like(zc), zc], -1)
        n_sph = local
        n_pln = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), local.shape)
        n = jnp.where((gtype == GEOM_BOX)[:, None], n_box,
                      jnp.where((gtype == GEOM_CAPSULE)[:, None], n_cap,
                                jnp.where((gtype == GEOM_SPHERE)[:, None], n_sph, n_pln)))
        n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), _EPS)
        world = jnp.einsum("rij,rj->ri", m, n)
        return jnp.where((geom >= 0)[:, None], world, 0.0)

    def cast(self, xpos, xmat, origin, dirs) -> Hit:
        """Distances, geom ids and normals for R rays from one origin."""
        t, g = self.distance(xpos, xmat, origin, dirs)
        points = origin + jnp.where(jnp.isfinite(t), t, 0.0)[:, None] * dirs
        return Hit(distance=t, geom=g, normal=self.normal(xpos, xmat, points, g))
