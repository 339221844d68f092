"""The fisheye camera as one fused Pallas kernel: ray tests, nearest hit and shading per pixel.

`FisheyeCamera`'s XLA paths (envs.camera) compute a frame in several kernels: the rays x geoms
distance reduction, then the normal and the colour of each pixel from gathers of per-geom rows,
with the (envs x pixels) intermediates in device memory between them. On an H100 the shading and
the gathers cost about three times the distances (BENCHMARKS.md, session 7: the culled caster's
distances alone ran at 325k frames/s, its full frames at 76k). Here one Pallas kernel does all of
it for a block of pixels of one frame in registers and writes only the colours:

- each geom's test is straight-line code specialised at construction: a static box rotated by a
  multiple of 90 degrees about z (the walls and furniture of every built-in scene) is an
  axis-aligned slab in world coordinates, tested with the ray's three reciprocals shared by all
  such boxes (two multiplies, a min and a max per axis); mocap geoms (the movers, the goal post)
  read their pose from a small per-frame table; capsules and spheres take the quadratic;
- the loop over geoms keeps the nearest distance and its geom only; after it, the hit geom's row
  of the table is gathered once per pixel for its normal, colour and the floor's chequer.

Exactly the scenes' geometry is supported: geoms that never tilt (static or mocap, rotated about
z only; `envs.raycast._upright_geoms`) of type box, capsule, sphere, and planes facing +z. Any
other geom raises `ValueError` naming it. The ray tests and the shading are those of
`RayCaster` / `FisheyeCamera._shade` (the reference path), in the same order and with the same
tie rule (the first geom of the reference's order wins), so the frames agree with the reference
to rounding (tests/test_fused_camera.py); at a box's edge the face is chosen by the same rule.

On a CUDA GPU the kernel is compiled by Pallas's Triton backend; on the CPU it runs through
Pallas's interpreter (correct, slow: the tests use it at tiny sizes). Other backends raise.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.raycast import (GEOM_BOX, GEOM_CAPSULE, GEOM_PLANE, GEOM_SPHERE, INF, SUPPORTED, _capsule,
                          _local_normal, _plane, _recip, _slab, _sphere, _upright_geoms)
from envs import noise as noise_lib
from envs.shading import shading, tile_parity

ROW = 16  # floats per geom row of the per-frame table (and the header's length)
# row fields: centre x y z, cos and sin of the yaw, half sizes x y z, type, colour r g b, floor
_CX, _CY, _CZ, _C, _S, _HX, _HY, _HZ, _TYPE, _R, _G, _B, _FLOOR = range(13)
BLOCKS = (64, 128, 256, 512, 1024, 2048, 4096, 8192)


def compiler_unavailable() -> str | None:
    """Why this jax cannot compile the fused kernel for a GPU (None: it can). The kernel is
    compiled by Pallas's Triton backend, which jax 0.11 marks deprecated; a jax without it
    cannot run `camera_method="fused"` on a GPU (`"auto"` then takes the reference camera)."""
    try:
        from jax.experimental.pallas import triton  # noqa: F401
    except ImportError as e:
        return (f"the fused camera needs Pallas's Triton backend, which jax {jax.__version__} "
                f"does not have ({e}); use camera_method='reference' (or a jax that has it)")
    return None


def unsupported(model: mujoco.MjModel, geom_ids) -> str | None:
    """Why the fused camera cannot render these geoms of `model` (a message naming the first
    geom it refuses), or None when it can."""
    geom_ids = np.asarray(sorted(set(int(g) for g in geom_ids)), np.int32)
    if geom_ids.size == 0:
        return "the fused camera needs at least one geom"
    types = np.asarray(model.geom_type[geom_ids], np.int32)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    for g, t, up in zip(geom_ids, types, _upright_geoms(model, geom_ids)):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(g)) or f"#{g}"
        if t not in SUPPORTED:
            return (f"the fused camera supports box, capsule, sphere and plane geoms; geom "
                    f"{name!r} is {mujoco.mjtGeom(t).name}")
        if not up:
            return (f"the fused camera needs geoms that never tilt (static or mocap, rotated "
                    f"about z only); geom {name!r} can tilt: use the reference camera")
        if t == GEOM_PLANE and data.geom_xmat[g][8] < 0:
            return f"plane {name!r} faces down; the fused camera's planes face +z"
    return None


def sharded(call):
    """`call` (a per-frame kernel: arrays in, a tuple of arrays out) such that, under `vmap` over
    frames, the batched kernel runs on each device's own frames when the trace is inside an
    abstract mesh with a "data" axis of several devices (`jax.sharding.use_abstract_mesh`, as
    `eirm_jax.trainer.build` traces a multi-device program) and the frame count divides by it:
    `shard_map` over that axis, every batched argument split, the others replicated. Without
    it jit's partitioner, which has no rule for a Pallas custom call, would gather every env's
    inputs onto every device and render all the frames there. Outside such a mesh (one device,
    the tests, evaluation) it is the plain `vmap` of the kernel."""
    from jax.custom_batching import custom_vmap
    from jax.sharding import PartitionSpec

    fn = custom_vmap(lambda *args: call(*args))

    @fn.def_vmap
    def _batched(axis_size, in_batched, *args):
        run = jax.vmap(call, in_axes=[0 if b else None for b in in_batched])
        mesh = jax.sharding.get_abstract_mesh()
        devices = 1 if mesh.empty else dict(mesh.shape).get("data", 1)
        if devices > 1 and axis_size % devices == 0:
            run = jax.shard_map(  # check_vma off: pallas_call's outputs name no axes
                run, mesh=mesh, out_specs=PartitionSpec("data"), check_vma=False,
                in_specs=tuple(PartitionSpec("data") if b else PartitionSpec()
                               for b in in_batched))
        out = run(*args)
        return out, jax.tree.map(lambda _: True, out)

    return fn


class FusedCamera:
    """Renders frames of R rays (fixed camera-frame directions) as one Pallas kernel.

    Args:
      model: the compiled MjModel; geom_ids: the geoms the camera sees.
      directions: (R, 3) unit ray directions in the camera frame (envs.camera).
      colours: (ngeom, 3) float colours in [0, 255]; background: (3,).
      floor_tile, shading: the reference shading's constants (envs.camera).
      block: pixels per kernel instance, one of `BLOCKS`.
      interpret: run through Pallas's interpreter; None: on the CPU only.
      cull: sort the pixels by azimuth into blocks (each a narrow wedge of directions seen from
        the camera) and skip, per block and frame, every geom whose footprint lies
        outside the block's wedge (the plane is always tested). The skip is uniform over a
        block, so no lane diverges; which geoms each block tests is one bit per geom, computed
        per frame in XLA (`cull_mask`). Exact: a ray can hit a geom only if its azimuth lies in
        the angular interval of the geom's footprint. The colours are permuted back to pixel
        order after the kernel.
    """

    def __init__(self, model: mujoco.MjModel, geom_ids, directions: np.ndarray,
                 colours: np.ndarray, background: np.ndarray, floor_tile: float,
                 block: int = 256, num_warps: int | None = None,
                 interpret: bool | None = None, cull: bool = False):
        if block not in BLOCKS:
            raise ValueError(f"block={block!r} is invalid; allowed: {', '.join(map(str, BLOCKS))}")
        geom_ids = np.asarray(sorted(set(int(g) for g in geom_ids)), np.int32)
        reason = unsupported(model, geom_ids)
        if reason is not None:
            raise ValueError(reason)
        types = np.asarray(model.geom_type[geom_ids], np.int32)
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        self.geom_ids = geom_ids
        self.num_rays = int(directions.shape[0])
        self.block = int(block)
        self.num_warps = num_warps
        self.interpret = interpret
        self._background = tuple(float(x) for x in np.asarray(background, np.float32))
        self._tile = float(floor_tile)
        body = model.geom_bodyid[geom_ids]
        self._static = np.asarray(model.body_mocapid[body] < 0)
        pos = np.asarray(data.geom_xpos[geom_ids], np.float64)
        mat = np.asarray(data.geom_xmat[geom_ids], np.float64)
        size = np.asarray(model.geom_size[geom_ids], np.float64)
        # the static columns of the per-frame table (types, half sizes, colours, floor flag)
        rows = np.zeros((geom_ids.size, ROW), np.float32)
        rows[:, _HX:_HZ + 1] = size
        rows[:, _TYPE] = types
        rows[:, _R:_B + 1] = np.asarray(colours, np.float32)[geom_ids]
        rows[:, _FLOOR] = types == GEOM_PLANE
        self._rows = rows
        # the reference's order (RayCaster.groups: by type, upright first, ascending id), so
        # that ties go the same way
        order = []
        for t in SUPPORTED:
            for j in np.flatnonzero(types == t):
                order.append(int(j))
        self._tests = []  # (kind, compact index j, constants)
        for j in order:
            t, static = int(types[j]), bool(self._static[j])
            c, s = float(mat[j, 0]), float(mat[j, 3])
            hx, hy, hz = (float(x) for x in size[j])
            cx, cy, cz = (float(x) for x in pos[j])
            if t == GEOM_BOX and static and (abs(abs(c) - 1) < 1e-6 or abs(abs(s) - 1) < 1e-6):
                ex, ey = (hx, hy) if abs(abs(c) - 1) < 1e-6 else (hy, hx)
                self._tests.append(("aabb", j, (cx - ex, cx + ex, cy - ey, cy + ey,
                                                cz - hz, cz + hz)))
            elif t == GEOM_BOX:
                self._tests.append(("box", j, (hx, hy, hz)))
            elif t == GEOM_CAPSULE:
                self._tests.append(("capsule", j, (hx, hy)))
            elif t == GEOM_SPHERE:
                self._tests.append(("sphere", j, (hx,)))
            else:
                self._tests.append(("plane", j, (hx, hy)))
        pad = (-self.num_rays) % self.block
        d = np.asarray(directions, np.float32)
        self.cull = bool(cull)
        if self.cull:
            # pixels sorted by camera-frame azimuth; the padding repeats the last ray
            order = np.argsort(np.arctan2(d[:, 1], d[:, 0]), kind="stable").astype(np.int32)
            order = np.concatenate([order, np.repeat(order[-1:], pad)])
            inverse = np.empty(self.num_rays, np.int32)
            inverse[order[::-1]] = np.arange(order.size, dtype=np.int32)[::-1]
            self._inverse = inverse  # pixel -> its slot in the kernel's order
            self._pixel_index = order  # slot -> its pixel (the pixel noise's counter)
            d = d[order]
        else:
            d = np.concatenate([d, np.tile(np.array([[1.0, 0.0, 0.0]], np.float32), (pad, 1))])
            self._pixel_index = np.arange(d.shape[0], dtype=np.int32)
        self._calls = {}
        self._sharded = {}
        self._dirs = d  # (R + pad, 3) camera frame, in the kernel's order
        nblocks = d.shape[0] // self.block
        # every geom but the planes is culled; bit n of a block's mask is the n-th of them in
        # test order
        self._culled = [n for n, (kind, _, _) in enumerate(self._tests) if kind != "plane"]
        self._bit = {n: b for b, n in enumerate(self._culled)}
        words = max(1, -(-len(self._culled) // 32))
        self.mask_words = 1 << (words - 1).bit_length()  # a power of two, as Triton wants
        j = np.asarray([self._tests[n][1] for n in self._culled], np.int64)
        self._cull_ids = geom_ids[j]  # MuJoCo ids, to index geom_xpos / geom_xmat
        # footprints, a little enlarged: a box's half sizes (its exact footprint is culled, so
        # a long wall is tested only by the blocks that look at it), the radius of a capsule
        # or sphere
        self._cull_box = types[j] == GEOM_BOX
        self._cull_half = (np.where(self._cull_box[:, None], size[j, :2], size[j, :1])
                           * 1.001 + 1e-4).astype(np.float32)
        # each block's wedge: the mid direction and half width of its rays' azimuths (the
        # smaller of the plain and the shifted-by-2 pi intervals: a block may straddle +-pi),
        # with a margin; a block whose half width reaches pi / 4 (a small image in large
        # blocks) tests every geom
        az = np.arctan2(d[:, 1], d[:, 0]).reshape(nblocks, self.block).astype(np.float64)
        lo, hi = az.min(1), az.max(1)
        shifted = np.where(az < 0, az + 2 * np.pi, az)
        wrap = (shifted.max(1) - shifted.min(1)) < (hi - lo)
        lo = np.where(wrap, shifted.min(1), lo)
        hi = np.where(wrap, shifted.max(1), hi)
        mid, half = (lo + hi) / 2, (hi - lo) / 2 + 1e-3
        self._wedge = np.stack([mid, half, (half >= np.pi / 4).astype(np.float64)],
                               1).astype(np.float32)

    # ------------------------------------------------------------------ the per-frame table
    def table(self, xpos: jax.Array, xmat: jax.Array, position: jax.Array, yaw: jax.Array
              ) -> jax.Array:
        """The kernel's input for one frame: a header (camera position, cos and sin of its yaw)
        and one row per geom (its centre and yaw from MJX's `geom_xpos` / `geom_xmat`, with
        the static columns), flattened."""
        xpos = jnp.asarray(xpos, jnp.float32)[self.geom_ids]
        xmat = jnp.reshape(jnp.asarray(xmat, jnp.float32), (-1, 9))[self.geom_ids]
        rows = jnp.asarray(self._rows)
        rows = rows.at[:, _CX:_CZ + 1].set(xpos)
        rows = rows.at[:, _C].set(xmat[:, 0]).at[:, _S].set(xmat[:, 3])
        position = jnp.asarray(position, jnp.float32)
        header = jnp.concatenate([position, jnp.stack([jnp.cos(yaw), jnp.sin(yaw)]),
                                  jnp.zeros(ROW - 5, jnp.float32)])
        return jnp.concatenate([header, rows.reshape(-1)])

    def cull_mask(self, xpos: jax.Array, xmat: jax.Array, position: jax.Array, yaw: jax.Array
                  ) -> jax.Array:
        """(blocks x mask_words,) int32: bit b of word b // 32 of a block's words is set when the
        b-th culled geom's footprint (a box's rectangle, a capsule's or sphere's circle), seen
        from the camera at `position` heading `yaw`, overlaps the block's wedge of azimuths, or
        holds the camera."""
        ids = jnp.asarray(self._cull_ids)
        centre = jnp.asarray(xpos, jnp.float32)[ids, :2]
        m = jnp.reshape(jnp.asarray(xmat, jnp.float32), (-1, 9))[ids]
        c, s = m[:, 0], m[:, 3]  # each geom's yaw (upright)
        hx, hy = jnp.asarray(self._cull_half[:, 0]), jnp.asarray(self._cull_half[:, -1])
        rx, ry = centre[:, 0] - position[0], centre[:, 1] - position[1]  # camera -> centre
        dist = jnp.sqrt(rx * rx + ry * ry)
        # a box: the angles of its four corners about the direction to its centre (the camera
        # outside the rectangle sees it under less than pi); a circle: +- asin(r / d)
        spans = []
        for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
            px = rx + sx * hx * c - sy * hy * s
            py = ry + sx * hx * s + sy * hy * c
            spans.append(jnp.arctan2(rx * py - ry * px, rx * px + ry * py))
        box_lo = jnp.minimum(jnp.minimum(spans[0], spans[1]), jnp.minimum(spans[2], spans[3]))
        box_hi = jnp.maximum(jnp.maximum(spans[0], spans[1]), jnp.maximum(spans[2], spans[3]))
        circle = jnp.arcsin(jnp.minimum(hx / jnp.maximum(dist, 1e-9), 1.0))
        box = jnp.asarray(self._cull_box)
        lo = jnp.where(box, box_lo, -circle)
        hi = jnp.where(box, box_hi, circle)
        lx, ly = -rx * c - ry * s, rx * s - ry * c  # the camera in the geom's frame
        inside = jnp.where(box, (jnp.abs(lx) <= hx) & (jnp.abs(ly) <= hy), dist <= hx)
        phi = jnp.arctan2(ry, rx) - yaw  # the centre's azimuth in the camera frame
        w = jnp.asarray(self._wedge)
        gap = jnp.mod(w[:, 0:1] - phi[None] + np.pi, 2 * np.pi) - np.pi  # (blocks, geoms)
        half = w[:, 1:2]
        on = (((gap + half >= lo[None] - 1e-4) & (gap - half <= hi[None] + 1e-4))
              | inside[None] | (w[:, 2:3] > 0.5))
        nb, ng = on.shape
        bits = jnp.zeros((nb, self.mask_words * 32), jnp.uint32).at[:, :ng].set(
            on.astype(jnp.uint32))
        bits = bits.reshape(nb, self.mask_words, 32) << jnp.arange(32, dtype=jnp.uint32)
        words = jnp.sum(bits, axis=-1, dtype=jnp.uint32)  # distinct bits: the sum is the OR
        return jax.lax.bitcast_convert_type(words, jnp.int32).reshape(-1)

    # ------------------------------------------------------------------ the kernel
    def _kernel(self, tab_ref, ux_ref, uy_ref, uz_ref, *refs, noise_std=None):
        """One block of pixels. Outputs: the float colours r, g, b (and the hit distance and
        geom for `cast`); or, with `noise_std` (the uint8 frame: `render_uint8`), the colours
        with the pixel noise added, quantised and packed r | g << 8 | b << 16 in one int32,
        the noise read from the frame's two key words and each slot's pixel index."""
        if self.cull:
            mask_ref, refs = refs[0], refs[1:]
        if noise_std is not None:
            key_ref, pix_ref, out_ref = refs
            hit_refs = []
        else:
            r_ref, g_ref, b_ref, *hit_refs = refs
        ox, oy, oz, cyaw, syaw = (tab_ref[i] for i in range(5))
        ux, uy, dz = ux_ref[...], uy_ref[...], uz_ref[...]
        dx = cyaw * ux - syaw * uy
        dy = syaw * ux + cyaw * uy
        ix, iy, iz = _recip(dx), _recip(dy), _recip(dz)
        best = (jnp.full(dx.shape, INF, jnp.float32), jnp.full(dx.shape, -1, jnp.int32))

        def load(j, field):
            return tab_ref[ROW * (j + 1) + field]

        def test(kind, k, scalars):
            """The distances of this block's rays to one geom (inf: missed)."""
            if kind == "aabb":  # static box, axis-aligned in the world: shared reciprocals
                x0, x1, y0, y1, z0, z1 = k
                tn, tf = -INF, INF
                for lo, hi, o, inv in ((x0, x1, ox, ix), (y0, y1, oy, iy), (z0, z1, oz, iz)):
                    t1 = (lo - o) * inv
                    t2 = (hi - o) * inv
                    tn = jnp.maximum(tn, jnp.minimum(t1, t2))
                    tf = jnp.minimum(tf, jnp.maximum(t1, t2))
                return jnp.where((tf >= tn) & (tf >= 0), jnp.where(tn >= 0, tn, tf), INF)
            # the reference's own tests (envs.raycast), on one geom of static half sizes `k`
            rx, ry, rz, c, s = scalars
            size = np.asarray(k, np.float32)
            if kind in ("box", "plane"):  # upright: the local frame is the yaw
                lo = (rx * c + ry * s, ry * c - rx * s, rz)
                ld = (dx * c + dy * s, dy * c - dx * s, dz)
                return (_slab if kind == "box" else _plane)(size, lo, ld)
            # capsule, sphere: symmetric about the vertical axis, world x, y as local
            return (_capsule if kind == "capsule" else _sphere)(size, (rx, ry, rz), (dx, dy, dz))

        for n, (kind, j, k) in enumerate(self._tests):
            scalars = None
            if kind != "aabb":  # the pose of a geom that may move, read before any branch
                scalars = (ox - load(j, _CX), oy - load(j, _CY), oz - load(j, _CZ),
                           load(j, _C), load(j, _S))

            def update(carry, kind=kind, j=j, k=k, scalars=scalars):
                t = test(kind, k, scalars)
                closer = t < carry[0]
                return jnp.where(closer, t, carry[0]), jnp.where(closer, j, carry[1])

            if self.cull and kind != "plane":
                word, bit = divmod(self._bit[n], 32)
                on = (jax.lax.shift_right_logical(mask_ref[word], jnp.int32(bit)) & 1) != 0
                best = jax.lax.cond(on, update, lambda carry: carry, best)
            else:
                best = update(best)
        best_t, best_j = best

        # shading (FisheyeCamera._shade): the hit geom's row, gathered once per pixel
        found = best_t < INF
        t = jnp.where(found, best_t, 0.0)
        jj = jnp.maximum(best_j, 0)

        def row(field):
            return tab_ref[ROW * (jj + 1) + field]

        px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
        c, s = row(_C), row(_S)
        rx, ry, rz = px - row(_CX), py - row(_CY), pz - row(_CZ)
        lx, ly, lz = rx * c + ry * s, ry * c - rx * s, rz
        n = _local_normal((lx, ly, lz), (row(_HX), row(_HY), row(_HZ)), row(_TYPE))
        ldx, ldy = dx * c + dy * s, dy * c - dx * s  # |n . d| in the geom frame
        facing = jnp.abs(n[0] * ldx + n[1] * ldy + n[2] * dz)
        light = shading(facing, t, row(_FLOOR) > 0.5, tile_parity(px, py, self._tile))
        colours = [jnp.where(found, row(field) * light, bg)
                   for field, bg in zip((_R, _G, _B), self._background)]
        if noise_std is not None:
            if noise_std > 0:
                z = noise_lib.pixel_normals(key_ref[0], key_ref[1], pix_ref[...])
                colours = [x + np.float32(noise_std) * zc for x, zc in zip(colours, z)]
            q = [noise_lib.quantise(x) for x in colours]
            out_ref[...] = q[0] | (q[1] << 8) | (q[2] << 16)
            return
        for ref, x in zip((r_ref, g_ref, b_ref), colours):
            ref[...] = x
        if hit_refs:
            hit_refs[0][...] = best_t
            hit_refs[1][...] = best_j

    def _call(self, variant):
        """The pallas_call of `variant`: ("colours", with_hits) or ("uint8", noise std)."""
        if variant in self._calls:
            return self._calls[variant]
        from jax.experimental import pallas as pl

        backend = jax.default_backend()
        interpret = (backend == "cpu") if self.interpret is None else self.interpret
        if not interpret and backend != "gpu":
            raise ValueError(f"the fused camera compiles for CUDA GPUs (Pallas Triton) or runs "
                             f"interpreted on the CPU; backend {backend!r} is not supported: "
                             f"use the reference camera")
        params = None
        if not interpret:  # Triton's parameters name the backend (not Mosaic GPU's, which
            reason = compiler_unavailable()  # some jax versions default to)
            if reason is not None:
                raise ValueError(reason)
            from jax.experimental.pallas import triton as plgpu
            params = plgpu.CompilerParams(num_warps=self.num_warps)
        n = self._dirs.shape[0]
        width = ROW * (self.geom_ids.size + 1)
        lane = pl.BlockSpec((self.block,), lambda i: (i,))
        specs = [pl.BlockSpec((width,), lambda i: (0,)), lane, lane, lane]
        if self.cull:  # each block's mask words
            specs.append(pl.BlockSpec((self.mask_words,), lambda i: (i,)))
        kind, arg = variant
        kernel = self._kernel
        if kind == "uint8":  # the frame's two key words, each slot's pixel index
            specs += [pl.BlockSpec((2,), lambda i: (0,)), lane]
            outs = [jax.ShapeDtypeStruct((n,), jnp.int32)]
            kernel = functools.partial(self._kernel, noise_std=float(arg))
        else:
            outs = [jax.ShapeDtypeStruct((n,), jnp.float32)] * 3
            if arg:
                outs += [jax.ShapeDtypeStruct((n,), jnp.float32),
                         jax.ShapeDtypeStruct((n,), jnp.int32)]
        self._calls[variant] = pl.pallas_call(
            kernel, out_shape=tuple(outs), grid=(n // self.block,),
            in_specs=specs, out_specs=tuple([lane] * len(outs)), interpret=interpret,
            compiler_params=params, name="fused_fisheye")
        return self._calls[variant]

    def _args(self, xpos, xmat, position, yaw):
        d = jnp.asarray(self._dirs)
        args = [self.table(xpos, xmat, position, yaw), d[:, 0], d[:, 1], d[:, 2]]
        if self.cull:
            args.append(self.cull_mask(xpos, xmat, jnp.asarray(position, jnp.float32), yaw))
        return args

    def _pixel_order(self, x):
        """A kernel output (slots,) back in pixel order (R,)."""
        if self.cull:
            return x[jnp.asarray(self._inverse)]
        return x[:self.num_rays]

    def _invoke(self, variant, *args):
        """The kernel of `variant` on `args`, split over the devices under `vmap` (`sharded`)."""
        if variant not in self._sharded:
            self._sharded[variant] = sharded(self._call(variant))
        return self._sharded[variant](*args)

    def _run(self, with_hits, xpos, xmat, position, yaw):
        outs = self._invoke(("colours", with_hits), *self._args(xpos, xmat, position, yaw))
        return [self._pixel_order(x) for x in outs]

    def render(self, xpos, xmat, position, yaw) -> jax.Array:
        """Colours (R, 3) float32 of one frame, in pixel order."""
        r, g, b = self._run(False, xpos, xmat, position, yaw)
        return jnp.stack([r, g, b], axis=-1)

    def cast(self, xpos, xmat, position, yaw):
        """(colours (R, 3), distance (R,) inf on a miss, MuJoCo geom id (R,) -1 on a miss)."""
        r, g, b, t, j = self._run(True, xpos, xmat, position, yaw)
        geom = jnp.where(j >= 0, jnp.asarray(self.geom_ids)[jnp.maximum(j, 0)], -1)
        return jnp.stack([r, g, b], axis=-1), t, geom

    def render_uint8(self, xpos, xmat, position, yaw, rng: jax.Array, noise_std: float
                     ) -> jax.Array:
        """The observed frame (R, 3) uint8 in pixel order: the colours plus Gaussian pixel noise
        of std `noise_std` (0-255 units), quantised, all in the kernel, which writes 4 bytes a
        pixel instead of 12. The noise is `envs.noise.add_pixel_noise`'s, pixel for pixel (its
        counter-based generator keyed by `rng`), so this equals `add_pixel_noise(rng,
        render(...))` but where a colour lies within rounding of a quantisation boundary."""
        if noise_std < 0:
            raise ValueError(f"noise_std={noise_std!r} is invalid; allowed: >= 0")
        args = self._args(xpos, xmat, position, yaw)
        args += [noise_lib.pixel_noise_key(rng), jnp.asarray(self._pixel_index)]
        packed = self._pixel_order(self._invoke(("uint8", float(noise_std)), *args)[0])
        return jax.lax.bitcast_convert_type(packed, jnp.uint8)[:, :3]
