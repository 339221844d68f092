"""The MPC-CBF draft's pieces (issue 11): box clearance against NumPy, unicycle predictions
against the closed form, and the barrier preferring the plan that keeps away from an obstacle.
(Its closed-loop success rate is a benchmark, not a test.)"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from eirm_jax.mpc_cbf import MPCCBF, MPCCBFConfig, box_distance


@pytest.fixture(scope="module")
def ctrl():
    return MPCCBF(envs.make("office", render=False, image_height=4, image_width=4),
                  MPCCBFConfig(horizon=8, samples=64, iterations=3, elites=8))


def test_box_distance_matches_numpy():
    rng = np.random.default_rng(0)
    p = rng.uniform(-2, 2, (500, 2)).astype(np.float32)
    hl, hw = 0.3, 0.2
    dx, dy = np.maximum(np.abs(p[:, 0]) - hl, 0), np.maximum(np.abs(p[:, 1]) - hw, 0)
    np.testing.assert_allclose(box_distance(jnp.asarray(p), hl, hw), np.hypot(dx, dy),
                               rtol=1e-5, atol=1e-6)


def test_unicycle_rollout_matches_the_closed_form(ctrl):
    u = jnp.tile(jnp.array([[1.0, 0.5]]), (8, 1))  # v = v_max, w = w_max / 2
    poses = np.asarray(ctrl._rollout(u))
    v, w, dt = ctrl.v_max, 0.5 * ctrl.w_max, ctrl.dt
    x = y = th = 0.0
    for k in range(8):
        x, y, th = x + v * np.cos(th) * dt, y + v * np.sin(th) * dt, th + w * dt
        np.testing.assert_allclose(poses[k], [x, y, th], rtol=1e-5, atol=1e-6)


def test_barrier_prefers_the_plan_that_keeps_clear(ctrl):
    # a wall of points 0.8 m ahead; the goal beyond it
    n = ctrl.ray_angles.shape[0]
    ranges = jnp.full((n,), ctrl.max_range)
    ahead = jnp.abs(jnp.angle(jnp.exp(1j * ctrl.ray_angles))) < 0.6
    ranges = jnp.where(ahead, 0.8 / jnp.maximum(jnp.cos(ctrl.ray_angles), 0.3), ranges)
    obstacles = ctrl.mount + ranges[:, None] * jnp.stack(
        [jnp.cos(ctrl.ray_angles), jnp.sin(ctrl.ray_angles)], -1)
    valid = ranges < ctrl.max_range
    goal = jnp.array([3.0, 0.0])
    straight = jnp.tile(jnp.array([[1.0, 0.0]]), (8, 1))
    stop = jnp.tile(jnp.array([[-1.0, 0.0]]), (8, 1))
    cost = jax.jit(lambda u: ctrl._cost(u, goal, obstacles, valid))
    h_straight = ctrl._barrier(ctrl._rollout(straight), obstacles, valid)
    assert float(h_straight[-1]) < 0  # full speed ahead reaches the wall within the horizon
    assert float(cost(straight)) > float(cost(stop))  # so the barrier makes it the worse plan
    # and the controller's first action does not drive on at full speed
    state = jnp.zeros(8).at[0].set(3.0 / ctrl.d_max)  # goal dead ahead, 3 m
    action, _ = jax.jit(ctrl.act)(ctrl.init(), state, ranges, jax.random.PRNGKey(0))
    assert float(action[0]) < 0.5


def test_config_refuses_bad_values():
    with pytest.raises(ValueError, match="mu=0 is invalid"):
        MPCCBFConfig(mu=0)
    with pytest.raises(ValueError, match="elites=300 is invalid"):
        MPCCBFConfig(elites=300)
