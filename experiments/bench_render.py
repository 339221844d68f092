"""The camera alone (issue 12): frames/s of the fisheye camera for many envs, side by side with
its ray caster's distances alone and with `vmap(mjx.ray)` over the same rays, printing ratios.

    python experiments/bench_render.py --scenes office,canteen,maze --num-envs 1024,4096,8192 \
        --sizes 128x160,64x80 [--steps 5] [--mjx-ray-max-envs 1024] [--json out.json]

Per (scene, size, envs): `frames` runs `--steps` frames per env inside one jitted fori_loop,
each frame from a new heading (so XLA cannot hoist the work) and written out (uint8 images,
float32 distances), from random free poses of the scene; "camera" is `FisheyeCamera.render` on
the reference path (`RayCaster`, every ray against every geom, plus colour and shading),
"caster" its distances alone (`RayCaster.distance`), "camera_culled" the culled camera
(`envs.raycast.CulledCaster`: per-frame culling of the upright boxes; the env's default on a
CPU, while on an accelerator it renders on the reference path), "culled_caster" its
distances alone, "culled_caster_min_passes" the same with each cell's candidates chosen by k
min passes instead of `lax.top_k`, "camera_fused" the fused Pallas camera
(`envs.fused_camera.FusedCamera`: per-block azimuth culling, ray tests and shading in one
kernel; blocks of 256 pixels, "camera_fused_b128" / "_b512" / "_b1024" / "_b4096" other
blocks, "camera_fused_brute" without the culling; on the CPU it runs through Pallas's
interpreter), "mjx.ray" `mjx.ray`
vmapped over the same rays and envs against the whole model with the robot's body excluded (MJX
cannot restrict a ray to a geom subset; it tests the robot-free geoms plus the robot's, which
are excluded). mjx.ray materialises rays x geoms per env, so it runs only up to
--mjx-ray-max-envs. Median of --repeats timed calls after a warm-up.

`--isolate-s T` runs each (scene, size, envs, method) in its own process with a wall limit of
T seconds, so a method whose compile stalls (as on one H100 at 4,096 envs in sessions 5-6: XLA's
"Very slow compile" of a reduce fusion) is reported as timed out without taking the others'
rows with it. The stalled one was the reference caster's distances alone ("caster") at 1,024
and 4,096 envs, in XLA's GPU autotuner: with `XLA_FLAGS=--xla_gpu_autotune_level=0` it compiles
in 1.5 s (session 6).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import envs  # noqa: E402
from envs.camera import rotate_yaw  # noqa: E402
from envs.nav_env import mount_position  # noqa: E402
from eirm_jax.errors import names  # noqa: E402
from experiments.profiling import timed  # noqa: E402


def poses(env, n: int, seed: int = 0):
    """n random free poses (x, y, yaw) of the scene (its start points)."""
    rng = np.random.default_rng(seed)
    pts = env.start_points[rng.integers(len(env.start_points), size=n)]
    return jnp.asarray(np.column_stack([pts, rng.uniform(-np.pi, np.pi, n)]), jnp.float32)


METHODS = ("camera", "caster", "camera_culled", "culled_caster", "culled_caster_min_passes",
           "camera_fused", "camera_fused_b128", "camera_fused_b512", "camera_fused_b1024",
           "camera_fused_b4096", "camera_fused_brute", "mjx.ray")


def bench(scene: str, n: int, height: int, width: int, steps: int, repeats: int,
          mjx_ray: bool, only=None, profile_dir=None) -> list[dict]:
    """Rows of every method (or of `only`, a tuple of method names) for one scene, size and env
    count; "vs_camera" is set where the reference camera's row is among them."""
    from mujoco import mjx

    env = envs.make(scene, image_height=height, image_width=width, camera_method="reference")
    cam, off = env.camera, env.camera_offset
    culled = envs.make(scene, image_height=height, image_width=width,
                       camera_method="culled").camera
    data = jax.jit(env.reset)(jax.random.PRNGKey(0)).data  # the scene's geoms (movers at start)
    xpos, xmat = data.geom_xpos, data.geom_xmat
    p = poses(env, n)

    def over_frames(frame):
        # every frame is written out, as the env writes its observation (a camera frame as
        # uint8, distances as float32) into a buffer the loop carries: a sum over each frame
        # instead lets XLA fuse the whole camera into the sum's reduction kernels, which it
        # split in two or three, each recomputing the shading (session 6's H100 profile)
        def materialise(x):
            return jnp.clip(x, 0, 255).astype(jnp.uint8) if x.ndim == 4 else x

        def run(p):
            def views(i):
                yaw = p[:, 2] + 0.01 * i  # a new view every frame
                pos = jax.vmap(lambda x, y, w: mount_position(x, y, w, off))(p[:, 0], p[:, 1],
                                                                             yaw)
                return pos, yaw

            def body(i, acc):
                return jnp.maximum(acc, materialise(jax.vmap(frame)(*views(i))))
            shape = jax.eval_shape(lambda: materialise(jax.vmap(frame)(*views(0))))
            last = jax.lax.fori_loop(0, steps, body, jnp.zeros(shape.shape, shape.dtype))
            return jnp.sum(last.astype(jnp.float32))
        return jax.jit(run)

    dirs0 = jnp.asarray(cam.directions)
    methods = {
        "camera": lambda pos, yaw: cam.render(xpos, xmat, pos, yaw),
        "caster": lambda pos, yaw: jnp.where(jnp.isfinite(d := cam.caster.distance(
            xpos, xmat, pos, rotate_yaw(dirs0, yaw))[0]), d, 0.0),
    }
    if culled.culled is not None:  # images of at least CulledCaster.MIN_RAYS pixels
        methods["camera_culled"] = lambda pos, yaw: culled.render(xpos, xmat, pos, yaw)
        methods["culled_caster"] = lambda pos, yaw: jnp.where(jnp.isfinite(
            d := culled.culled.distance(xpos, xmat, pos, yaw)[0]), d, 0.0)
        from envs.raycast import CulledCaster

        passes = CulledCaster(env.mj_model, cam.caster.geom_ids, cam.directions,
                              float(off[2]), selection="min_passes")
        methods["culled_caster_min_passes"] = lambda pos, yaw: jnp.where(jnp.isfinite(
            d := passes.distance(xpos, xmat, pos, yaw)[0]), d, 0.0)
    from envs.camera import FisheyeCamera

    for name, block, cull in (("camera_fused", 256, True), ("camera_fused_b128", 128, True),
                              ("camera_fused_b512", 512, True), ("camera_fused_b1024", 1024, True),
                              ("camera_fused_b4096", 4096, True),
                              ("camera_fused_brute", 256, False)):
        if name not in (only or ("camera_fused",)):
            continue  # the variants are timed when asked for (--methods, --isolate-s)
        fused = FisheyeCamera(env.mj_model, cam.caster.geom_ids, height, width, cam.fov_deg,
                              method="fused", fused_block=block, fused_cull=cull)
        methods[name] = (lambda f: lambda pos, yaw: f.render(xpos, xmat, pos, yaw))(fused)
    if mjx_ray:
        robot = int(env.geometry.robot_body)

        def ray_frame(pos, yaw):
            dirs = rotate_yaw(dirs0, yaw)
            dist, _ = jax.vmap(lambda v: mjx.ray(env.mjx_model, data, pos, v,
                                                 bodyexclude=robot))(dirs)
            return jnp.where(dist >= 0, dist, 0.0)
        methods["mjx.ray"] = ray_frame
    if only is not None:
        only = _runnable(only, mjx_ray, n)
        missing = [m for m in only if m not in methods]
        if missing:
            raise SystemExit(f"method {missing[0]!r} is not available here (available: "
                             f"{', '.join(methods)})")
        methods = {m: methods[m] for m in only}
    rows = []
    for name, frame in methods.items():
        fn = over_frames(frame)
        t0 = time.perf_counter()
        jax.block_until_ready(fn(p))
        compile_s = time.perf_counter() - t0
        t, _ = timed(fn, p, repeats=repeats)
        rows.append(dict(scene=scene, num_envs=n, height=height, width=width, method=name,
                         frames_per_s=n * steps / t, rays_per_s=n * steps * height * width / t,
                         seconds=t, steps=steps, compile_s=compile_s,
                         geoms=int(cam.caster.num_geoms),
                         device=str(jax.devices()[0].device_kind)))
        if profile_dir:
            from experiments.profiling import profile

            tag = f"{scene}_{height}x{width}_{n}_{name.replace('.', '_')}"
            rows[-1]["profile"], _ = profile(fn, (p,), os.path.join(profile_dir, tag),
                                             hlo_dir=_hlo_dir(profile_dir, only))
    _ratios(rows)
    return rows


def _runnable(only, mjx_ray: bool, n: int) -> tuple:
    """The methods of `only` that run at `n` envs, in and out of `_isolated`'s child
    processes: mjx.ray is skipped above --mjx-ray-max-envs (said, not an error), so a sweep of
    `--methods camera,camera_fused,mjx.ray` over 1,024 and 4,096 envs times all three at 1,024
    and the two cameras at 4,096 (session 30's scenes sweep lost its 4,096 rows to the error)."""
    if mjx_ray or "mjx.ray" not in only:
        return tuple(only)
    print(f"mjx.ray skipped at {n} envs (above --mjx-ray-max-envs)", flush=True)
    return tuple(m for m in only if m != "mjx.ray")


def _hlo_dir(profile_dir, method):
    """One HLO dump per process (a method of --isolate-s, or the whole run): XLA reuses fusion
    names across modules, and every method's program is a module named jit_run."""
    return os.path.join(profile_dir, "hlo" if method is None else f"hlo_{method}")


def _ratios(rows):
    ref = [r for r in rows if r["method"] == "camera" and r.get("frames_per_s")]
    for r in rows:
        if ref and r.get("frames_per_s"):
            r["vs_camera"] = r["frames_per_s"] / ref[0]["frames_per_s"]


def _isolated(args, scene, size, n, limit_s) -> list[dict]:
    """One child process per method, each under a wall limit."""
    import subprocess

    h, w = (int(v) for v in size.split("x"))
    rows = []
    for method in _runnable(args.methods or METHODS, n <= args.mjx_ray_max_envs, n):
        if method.startswith(("camera_culled", "culled_caster")) and h * w < _min_culled_rays():
            continue
        cmd = [sys.executable, os.path.abspath(__file__), "--scenes", scene, "--sizes", size,
               "--num-envs", str(n), "--steps", str(args.steps), "--repeats", str(args.repeats),
               "--mjx-ray-max-envs", str(args.mjx_ray_max_envs), "--only", method]
        if args.profile:
            cmd += ["--profile", args.profile]
        t0 = time.perf_counter()
        try:
            out = subprocess.run(cmd, capture_output=True, text=True, timeout=limit_s)
        except subprocess.TimeoutExpired:
            rows.append(dict(scene=scene, num_envs=n, height=h, width=w, method=method,
                             timed_out=True, limit_s=limit_s))
            print(json.dumps(rows[-1]), flush=True)
            continue
        got = [json.loads(x) for x in out.stdout.splitlines() if x.startswith("{")]
        if out.returncode != 0 or not got:
            tail = (out.stderr or out.stdout).strip().splitlines()[-3:]
            rows.append(dict(scene=scene, num_envs=n, height=h, width=w, method=method,
                             failed=True, error=" / ".join(tail),
                             seconds_to_fail=time.perf_counter() - t0))
        else:
            rows.extend(got)
        print(json.dumps(rows[-1]), flush=True)
    _ratios(rows)
    return rows


def _min_culled_rays() -> int:
    from envs.raycast import CulledCaster

    return CulledCaster.MIN_RAYS


def _methods(text, only):
    """The methods of --methods (or of --only, one name: the child processes' flag) as a tuple,
    None for the default set; an unknown name exits with the allowed ones."""
    if only is not None:
        return (only,)
    if text is None:
        return None
    try:
        return tuple(names("--methods", text, METHODS))
    except ValueError as e:
        raise SystemExit(str(e)) from None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", default="office,canteen,maze")
    ap.add_argument("--num-envs", default="1024,4096,8192")
    ap.add_argument("--sizes", default="128x160,64x80")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--mjx-ray-max-envs", type=int, default=1024)
    ap.add_argument("--json", default=None)
    ap.add_argument("--isolate-s", type=float, default=0.0,
                    help="run each method in its own process under this wall limit (s)")
    ap.add_argument("--profile", default=None, metavar="DIR",
                    help="also trace one timed call per method under DIR and print its top "
                         "device ops with the source lines they were fused from")
    ap.add_argument("--methods", default=None, metavar="M1,M2",
                    help="time only these methods (comma-separated; default: all but the fused "
                         f"camera's variants); allowed: {', '.join(METHODS)}")
    ap.add_argument("--only", default=None, choices=METHODS, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    args.methods = _methods(args.methods, args.only)
    if args.profile and not args.isolate_s:  # before the first computation of this process
        from experiments.profiling import dump_hlo

        dump_hlo(_hlo_dir(args.profile, args.only))
    rows = []
    for scene in args.scenes.split(","):
        for size in args.sizes.split(","):
            h, w = (int(v) for v in size.split("x"))
            for n in (int(v) for v in args.num_envs.split(",")):
                if args.isolate_s > 0:
                    rows.extend(_isolated(args, scene, size, n, args.isolate_s))
                else:
                    for r in bench(scene, n, h, w, args.steps, args.repeats,
                                   n <= args.mjx_ray_max_envs, args.methods, args.profile):
                        rows.append(r)
                        print(json.dumps(r), flush=True)
                if args.json:
                    with open(args.json, "w") as f:
                        json.dump(rows, f, indent=1)
    print("\n| scene | HxW | envs | method | frames/s | rays/s | vs camera | compile (s) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        head = f"| {r['scene']} | {r['height']}x{r['width']} | {r['num_envs']} | {r['method']} | "
        if "frames_per_s" not in r:
            why = (f"timed out (> {r['limit_s']:.0f} s)" if r.get("timed_out")
                   else f"failed: {r.get('error', '')}")
            print(head + f"{why} | | | |")
            continue
        ratio = f"{r['vs_camera']:.2f}x" if "vs_camera" in r else "-"
        print(head + f"{r['frames_per_s']:,.0f} | {r['rays_per_s']:.3g} | {ratio} | "
              f"{r['compile_s']:.1f} |")
    devices = [r["device"] for r in rows if "device" in r]
    print(f"device: {devices[0] if devices else str(jax.devices()[0].device_kind)}")
    if not args.only:
        from experiments.profiling import print_profile

        for r in rows:
            if "profile" in r:
                print_profile(r["profile"], f"{r['scene']} {r['height']}x{r['width']} "
                              f"{r['num_envs']} envs, {r['method']}, {r['steps']} frames/env")


if __name__ == "__main__":
    main()
