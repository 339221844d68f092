"""An experiment for issue 11's maze failure: the fisheye camera mounted elsewhere along the
chassis' axis, patched into every env of this process only (SPEC mounts it at the front; no
committed scene or default changes). The corridor hall of experiments/corridors.py is
registered too.

    python experiments/camera_mount.py train --camera-x 0.0 -- --scene corridors,canteen \
        --total-steps 150000 --out /tmp/centre
    python experiments/camera_mount.py evaluate --camera-x 0.0 -- --run /tmp/centre \
        --scenes maze_forward,maze,office --episodes 20

Why: every CPU agent analysed in session 19 ends its maze episodes with a front corner of the
chassis clipping a free wall end while it turns (BENCHMARKS.md). With the camera at the front
(x = 0.306 m, the chassis' front face) that wall end is about 100 degrees off the camera's
axis when the corner meets it, at the edge of the 210-degree view; with the camera at the
chassis' centre (x = 0) the front corners lie 43 degrees off the axis. A run trained with one
mount must be evaluated with the same `--camera-x`.
"""

from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from experiments import corridors  # noqa: E402
from experiments.scene_files import train_or_evaluate  # noqa: E402

def patch(camera_x: float) -> None:
    """Every NavEnv made after this call mounts its camera at body-frame x = `camera_x` (m),
    the height and the lateral offset unchanged; an x off the chassis (its half length read
    from the env's model, xml/ugv.xml) exits with the allowed range."""
    from envs import nav_env

    original = getattr(nav_env.NavEnv.__init__, "original", nav_env.NavEnv.__init__)

    def init(self, *args, **kwargs):
        original(self, *args, **kwargs)
        half_length = self.chassis_half[0]
        if not -half_length <= camera_x <= half_length:
            raise SystemExit(f"--camera-x {camera_x}: {-half_length:g} to {half_length:g} m is "
                             "allowed (on the chassis)")
        offset = np.array(self.camera_offset, dtype=np.float64, copy=True)
        offset[0] = camera_x
        self.camera_offset = offset

    init.original = original
    nav_env.NavEnv.__init__ = init


def main(argv=None) -> int:
    def flags(p):
        p.add_argument("--camera-x", type=float, default=0.0)

    def register(args):
        patch(args.camera_x)
        corridors.register()

    return train_or_evaluate(sys.argv[1:] if argv is None else argv, __doc__.split("\n")[0],
                             flags, register)


if __name__ == "__main__":
    sys.exit(main())
