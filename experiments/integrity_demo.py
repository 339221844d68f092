"""Integrity monitor demo: fit the ensemble on toy 2-D robot dynamics with Table I noise, then
plot the protection level against the alert limit over the state space.

    python experiments/integrity_demo.py --out integrity_demo.png [--noise normal] [--steps 3000]

The robot drives straight at a random forward speed v for 0.5 s (the action's second, turn-rate
component is an input the model must learn to ignore) over a floor whose wheel slip varies with
position (so the dynamics depend on where the robot is); the model sees its noisy position
and heading (eq. 15 with the chosen preset) and predicts the next noisy position. Training data
cover the left half of a 6 x 6 m square only, so the epistemic term must grow on the right.
Left: PL over the square at v = 1, w = 0, with the training region outlined and the PL = AL
contour. Right: the three variance components stacked along y = 0, with AL^2 / k^2 for scale.
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from eirm_jax import integrity as im  # noqa: E402
from envs import noise  # noqa: E402
from eirm_jax.world_model import EnsembleWorldModel, WorldModelBatch, WorldModelConfig  # noqa: E402

DT = 0.5  # predict half a second ahead, so that the dynamics matter next to the noise


def simulate(rng, n, preset, x_range):
    """(noisy state [x~, y~, cos, sin], action [v, w] in [-1, 1], delta to next noisy state)."""
    x = rng.uniform(*x_range, n)
    y = rng.uniform(-3, 3, n)
    th = rng.uniform(-np.pi, np.pi, n)
    a = rng.uniform(-1, 1, (n, 2))
    v = (a[:, 0] + 1) * 0.6
    # the floor is uneven: wheel slip varies with position, so the dynamics depend on (x, y)
    slip = 1.0 + 0.5 * np.sin(1.5 * x) * np.cos(0.8 * y)
    x1, y1 = x + slip * v * np.cos(th) * DT, y + slip * v * np.sin(th) * DT
    lo, hi = preset.bias_min[:2], preset.bias_max[:2]
    bias = rng.uniform(lo, hi, (n, 2)) * rng.choice([-1, 1], (n, 2))  # per-episode bias
    std = rng.uniform(preset.std_min[:2], preset.std_max[:2], (n, 2))
    noisy0 = np.stack([x, y], -1) + bias + rng.normal(size=(n, 2)) * std
    noisy1 = np.stack([x1, y1], -1) + bias + rng.normal(size=(n, 2)) * std
    state = np.concatenate([noisy0, np.cos(th)[:, None], np.sin(th)[:, None]], -1)
    delta = np.concatenate([noisy1 - noisy0, np.zeros((n, 2))], -1)
    return [arr.astype(np.float32) for arr in (state, a, delta)]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="integrity_demo.png")
    p.add_argument("--noise", default="normal", help="Table I preset for the training data")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--alert-limit", type=float, default=0.5)
    args = p.parse_args(argv)
    preset = noise.preset(args.noise)
    rng = np.random.default_rng(0)
    state, action, delta = simulate(rng, 20000, preset, (-3.0, 0.0))
    z = np.zeros((len(state), 1), np.float32)
    model = EnsembleWorldModel(4, 1, 2, WorldModelConfig(hidden_sizes=(128, 128),
                                                         batch_size=256, position_indices=(0, 1)))
    ts = model.init_train_state(jax.random.PRNGKey(0))
    ts = ts.replace(params=model.update_normalizers(ts.params, state, z, action, delta))
    data = [jnp.asarray(x) for x in (state, z, action, delta)]

    @jax.jit
    def train(ts, key):
        def body(ts, k):
            idx = model.bootstrap_indices(k, len(state))
            s, lat, a, d = (x[idx] for x in data)
            batch = WorldModelBatch(state=s, latent=lat, action=a, delta=d,
                                    cost=jnp.zeros(idx.shape), termination=jnp.zeros(idx.shape),
                                    mask=jnp.ones(idx.shape))
            return model.train_step(ts, batch)
        return jax.lax.scan(body, ts, jax.random.split(key, args.steps))

    ts, metrics = train(ts, jax.random.PRNGKey(1))
    print(f"final model loss {float(metrics['model/loss'][-100:].mean()):.3f}")

    lo, hi = preset.bias_range(random_sign=True)
    bias_var = im.bias_variance(lo[:2], hi[:2])
    k = im.k_conf(0.05)
    xs = np.linspace(-3, 3, 121, dtype=np.float32)
    ys = np.linspace(-3, 3, 121, dtype=np.float32)
    gx, gy = np.meshgrid(xs, ys)
    grid = np.stack([gx, gy, np.ones_like(gx), np.zeros_like(gx)], -1).reshape(-1, 4)
    act = np.tile(np.array([[1.0, 0.0]], np.float32), (len(grid), 1))
    lat = np.zeros((len(grid), 1), np.float32)
    report = im.monitor(model, ts.params, grid, lat, act, bias_var=bias_var,
                        alert_limit=args.alert_limit, k_conf=k)
    pl = np.asarray(report.protection_level).reshape(gx.shape)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 4.8))
    im0 = ax0.pcolormesh(gx, gy, pl, shading="auto", cmap="viridis")
    fig.colorbar(im0, ax=ax0, label="protection level PL (m)")
    ax0.contour(gx, gy, pl, levels=[args.alert_limit], colors="red")
    ax0.add_patch(plt.Rectangle((-3, -3), 3, 6, fill=False, ec="white", ls="--", lw=1.5))
    ax0.set_title(f"PL over the state space (v=1, w=0); red: PL = AL = {args.alert_limit} m;\n"
                  f"dashed: training data ({args.noise} noise)", fontsize=9)
    ax0.set_xlabel("x (m)")
    ax0.set_ylabel("y (m)")
    row = gy.shape[0] // 2
    sl = slice(row * len(xs), (row + 1) * len(xs))
    comps = [np.asarray(report.bias_variance)[sl], np.asarray(report.noise_variance)[sl],
             np.asarray(report.epistemic_variance)[sl]]
    ax1.stackplot(xs, *comps, labels=["sigma_bias^2 (eq. 21)", "sigma_noise^2 (eq. 22)",
                                       "sigma_epist^2 (eq. 24)"], alpha=0.8)
    ax1.axhline(args.alert_limit ** 2 / float(k) ** 2, color="red", ls="--",
                label="(AL / k_conf)^2: PL = AL")
    ax1.axvline(0.0, color="k", lw=0.8, ls=":")
    ax1.set_yscale("symlog", linthresh=1e-3)
    ax1.set_ylim(0, 2.0 * max(args.alert_limit ** 2 / float(k) ** 2, float(sum(comps).max())))
    ax1.set_xlabel("x (m) at y = 0 (training data left of the dotted line)")
    ax1.set_ylabel("variance (m^2)")
    ax1.legend(fontsize=8, loc="upper left")
    ax1.set_title("PL^2 / k_conf^2 = sum of the three components", fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    inside = pl[:, xs < -0.5].mean()
    outside = pl[:, xs > 1.5].mean()
    print(f"mean PL on the data {inside:.3f} m, off the data {outside:.3f} m; wrote {args.out}")


if __name__ == "__main__":
    main()
