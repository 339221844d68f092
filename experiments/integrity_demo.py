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

The pieces (`simulate`, `make_model`, `fit`, `grid_report`, `plot_pl_map`, `plot_split`) are
functions, so experiments/integrity.ipynb uses the same code in a notebook.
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
TRAIN_X = (-3.0, 0.0)  # the training data's x range: the left half of the square


def simulate(rng, n, preset, x_range=TRAIN_X):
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


def make_model(hidden_sizes=(128, 128), batch_size=256) -> EnsembleWorldModel:
    """The demo's ensemble: state [x~, y~, cos, sin], a 1-wide constant latent, action [v, w];
    the monitored components are the position (0, 1)."""
    return EnsembleWorldModel(4, 1, 2, WorldModelConfig(hidden_sizes=tuple(hidden_sizes),
                                                        batch_size=batch_size,
                                                        position_indices=(0, 1)))


def fit(model, state, action, delta, steps, key=jax.random.PRNGKey(0),
        train_key=jax.random.PRNGKey(1)):
    """`steps` bootstrapped train steps (eq. 17), one jitted `lax.scan`; returns (train state,
    per-step metrics)."""
    z = np.zeros((len(state), 1), np.float32)
    ts = model.init_train_state(key)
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
        return jax.lax.scan(body, ts, jax.random.split(key, steps))

    return train(ts, train_key)


def grid_report(model, params, preset, alert_limit, points=121, action=(1.0, 0.0), k=None):
    """The monitor over a points x points grid of the 6 x 6 m square, heading +x, one action:
    (xs, ys, gx, gy, report) with the report's fields shaped (points * points,)."""
    lo, hi = preset.bias_range(random_sign=True)
    bias_var = im.bias_variance(lo[:2], hi[:2])
    k = im.k_conf(0.05) if k is None else k
    xs = np.linspace(-3, 3, points, dtype=np.float32)
    ys = np.linspace(-3, 3, points, dtype=np.float32)
    gx, gy = np.meshgrid(xs, ys)
    grid = np.stack([gx, gy, np.ones_like(gx), np.zeros_like(gx)], -1).reshape(-1, 4)
    act = np.tile(np.array([action], np.float32), (len(grid), 1))
    lat = np.zeros((len(grid), 1), np.float32)
    report = im.monitor(model, params, grid, lat, act, bias_var=bias_var,
                        alert_limit=alert_limit, k_conf=k)
    return xs, ys, gx, gy, report


def plot_pl_map(fig, ax, gx, gy, pl, alert_limit, noise_name):
    """PL over the square, the PL = AL contour and the training region."""
    import matplotlib.pyplot as plt

    mesh = ax.pcolormesh(gx, gy, pl, shading="auto", cmap="viridis")
    fig.colorbar(mesh, ax=ax, label="protection level PL (m)")
    if pl.min() < alert_limit < pl.max():
        ax.contour(gx, gy, pl, levels=[alert_limit], colors="red")
    ax.add_patch(plt.Rectangle((TRAIN_X[0], -3), TRAIN_X[1] - TRAIN_X[0], 6, fill=False,
                               ec="white", ls="--", lw=1.5))
    ax.set_title(f"PL over the state space (v=1, w=0); red: PL = AL = {alert_limit} m;\n"
                 f"dashed: training data ({noise_name} noise)", fontsize=9)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def plot_split(ax, xs, components, alert_limit, k):
    """The three variance components (each (len(xs),)) stacked along a line, with the
    (AL / k_conf)^2 level at which PL = AL."""
    ax.stackplot(xs, *components, labels=["sigma_bias^2 (eq. 21)", "sigma_noise^2 (eq. 22)",
                                          "sigma_epist^2 (eq. 24)"], alpha=0.8)
    ax.axhline(alert_limit ** 2 / float(k) ** 2, color="red", ls="--",
               label="(AL / k_conf)^2: PL = AL")
    ax.axvline(TRAIN_X[1], color="k", lw=0.8, ls=":")
    ax.set_yscale("symlog", linthresh=1e-3)
    ax.set_ylim(0, 2.0 * max(alert_limit ** 2 / float(k) ** 2, float(sum(components).max())))
    ax.set_xlabel("x (m) at y = 0 (training data left of the dotted line)")
    ax.set_ylabel("variance (m^2)")
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title("PL^2 / k_conf^2 = sum of the three components", fontsize=9)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="integrity_demo.png")
    p.add_argument("--noise", default="normal", help="Table I preset for the training data")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--alert-limit", type=float, default=0.5)
    args = p.parse_args(argv)
    preset = noise.preset(args.noise)
    rng = np.random.default_rng(0)
    state, action, delta = simulate(rng, 20000, preset)
    model = make_model()
    ts, metrics = fit(model, state, action, delta, args.steps)
    print(f"final model loss {float(metrics['model/loss'][-100:].mean()):.3f}")

    k = im.k_conf(0.05)
    xs, ys, gx, gy, report = grid_report(model, ts.params, preset, args.alert_limit, k=k)
    pl = np.asarray(report.protection_level).reshape(gx.shape)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 4.8))
    plot_pl_map(fig, ax0, gx, gy, pl, args.alert_limit, args.noise)
    row = gy.shape[0] // 2
    sl = slice(row * len(xs), (row + 1) * len(xs))
    comps = [np.asarray(report.bias_variance)[sl], np.asarray(report.noise_variance)[sl],
             np.asarray(report.epistemic_variance)[sl]]
    plot_split(ax1, xs, comps, args.alert_limit, k)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    inside = pl[:, xs < -0.5].mean()
    outside = pl[:, xs > 1.5].mean()
    print(f"mean PL on the data {inside:.3f} m, off the data {outside:.3f} m; wrote {args.out}")


if __name__ == "__main__":
    main()
