"""MPC-CBF (issue 11): box clearance against NumPy, unicycle predictions against the closed form,
the barrier preferring the plan that keeps away from an obstacle, the CBF condition kept from
the safety boundary, and the test command's refusals. (Its closed-loop success rate is a
benchmark, not a test.)"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from eirm_jax.mpc_cbf import MPCCBF, MPCCBFConfig, box_distance


@pytest.fixture(scope="module")
def ctrl():
    return MPCCBF(envs.make("office", render=False, image_height=4, image_width=4),
                  MPCCBFConfig(horizon=8, samples=64, iterations=3, elites=8, route=False,
                               goal_sighting=False))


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


def _boundary_scan(ctrl, rng):
    """Random rangefinder ranges with h(s_0) = 0 exactly: every ray's point at least the margin
    from the chassis rectangle, one ray's exactly at it (found by bisection along the ray)."""
    angles = np.asarray(ctrl.ray_angles, np.float64)
    mount = np.asarray(ctrl.mount, np.float64)
    target = ctrl.config.margin

    def gap(i, r):
        p = mount + r * np.array([np.cos(angles[i]), np.sin(angles[i])])
        out = np.maximum(np.abs(p) - [ctrl.half_length, ctrl.half_width], 0.0)
        return np.hypot(*out)

    def at_margin(i):
        lo, hi = 0.0, 3.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if gap(i, mid) < target else (lo, mid)
        return hi

    ranges = rng.uniform(0.45, 3.0, angles.size)
    for i in range(angles.size):
        ranges[i] = max(ranges[i], at_margin(i) + 1e-4)
    j = rng.integers(angles.size)
    ranges[j] = at_margin(j)
    return jnp.asarray(ranges, jnp.float32)


def test_cbf_never_drives_a_boundary_state_inside(ctrl):
    """The discrete CBF condition h(s_1) >= (1 - mu) h(s_0) with h(s_0) = 0: on random rangefinder
    scans that put the robot exactly on the safety boundary, the chosen action's predicted next
    pose never has h < 0, whatever the goal."""
    rng = np.random.default_rng(1)
    directions = jnp.stack([jnp.cos(ctrl.ray_angles), jnp.sin(ctrl.ray_angles)], -1)
    act = jax.jit(ctrl.act)
    moved = 0
    for case in range(12):
        ranges = _boundary_scan(ctrl, rng)
        points = ctrl.mount + ranges[:, None] * directions
        valid = ranges < ctrl.max_range
        assert abs(float(ctrl._barrier(jnp.zeros((0, 3)), points, valid)[0])) < 1e-4
        d, phi = rng.uniform(1.0, 6.0), rng.uniform(-np.pi, np.pi)
        state = jnp.zeros(8).at[ctrl.dd].set(d / ctrl.d_max).at[ctrl.dphi].set(phi / np.pi)
        action, _ = act(ctrl.init(), state, ranges, jax.random.PRNGKey(case))
        h = ctrl._barrier(ctrl._rollout(action[None]), points, valid)
        assert float(h[1]) >= -1e-4, (case, float(h[1]), np.asarray(action))
        moved += float(action[0]) > -0.99  # cases where it drove on rather than stopped
    assert moved > 0  # not passed by a controller that only ever stands still


def _dijkstra(free, goal_cell, spacing, factor):
    """NumPy/heapq reference: 8-connected shortest path lengths to `goal_cell` over free cells,
    a step costing its length times the entered cell's factor (the path runs goal to cell)."""
    import heapq

    nx, ny = free.shape
    dist = np.full(free.shape, np.inf)
    dist[goal_cell] = 0.0
    heap = [(0.0, goal_cell)]
    while heap:
        d, (i, j) = heapq.heappop(heap)
        if d > dist[i, j]:
            continue
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                a, b = i + di, j + dj
                if (di or dj) and 0 <= a < nx and 0 <= b < ny and free[a, b]:
                    nd = d + spacing * np.hypot(di, dj) * factor[a, b]
                    if nd < dist[a, b] - 1e-9:
                        dist[a, b] = nd
                        heapq.heappush(heap, (nd, (a, b)))
    return dist


@pytest.mark.parametrize("scene", ["office", "maze"])
def test_route_cost_to_go_is_the_shortest_path_and_has_no_local_minimum(scene):
    from eirm_jax.mpc_cbf import RouteMap

    env = envs.make(scene, render=False, image_height=4, image_width=4)
    half = env.chassis_half[1]
    route = RouteMap(env.geometry, half + 0.04, 0.2, half - 0.04, 5.0)
    assert np.any(route.factor[route.free] > 1)  # some tight cells
    goal = jnp.asarray(env.goal_points[len(env.goal_points) // 3])
    field = np.asarray(jax.jit(route.cost_to_go)(goal))
    free = route.free.copy()
    gi, gj = (int(x) for x in route.cell(goal))
    free[gi, gj] = True
    ref = _dijkstra(free, (gi, gj), route.spacing, route.factor)
    reach = np.isfinite(ref)
    assert reach.sum() > 0.3 * free.sum()  # most of the free space is connected to the goal
    np.testing.assert_allclose(field[reach], ref[reach], rtol=1e-5, atol=1e-4)
    assert np.all(field[~reach] > field[reach].max())  # blocked or cut off: worse than any path
    # no local minimum but the goal: every other reachable cell has a lower neighbour
    padded = np.pad(field, 1, constant_values=np.inf)
    nbr = np.min([padded[1 + di:1 + di + field.shape[0], 1 + dj:1 + dj + field.shape[1]]
                  for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj], axis=0)
    others = reach.copy()
    others[gi, gj] = False
    assert np.all(nbr[others] < field[others])
    # bilinear lookup at cell centres returns the cell values
    centres = route.origin + (np.argwhere(reach)[:50] + 0.5) * route.spacing
    np.testing.assert_allclose(route.lookup(jnp.asarray(field), jnp.asarray(centres)),
                               field[reach][:50], rtol=1e-5, atol=1e-4)


def test_goal_sighting_measures_the_marker_and_the_odometry_bias():
    """The sighter, on first frames of level-2 episodes (2 m of odometry bias): bearing and
    range of the green post against the true pose, and the bias the controller estimates from
    one sighting against the true one (noisy less true position)."""
    from envs import noise as noise_lib

    env = envs.make("office", image_height=64, image_width=80)
    ctrl = MPCCBF(env, MPCCBFConfig(horizon=4, samples=32, iterations=1, elites=4,
                                    scan_matching=False))
    with pytest.raises(ValueError, match="goal_sighting"):
        MPCCBF(envs.make("office", render=False, image_height=4, image_width=4), MPCCBFConfig())
    states = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(
        jax.random.split(jax.random.PRNGKey(3), 48), jnp.int32(noise_lib.regime_index("level2")))
    frames = states.obs["image"][:, -1]
    count, bearing, distance = jax.vmap(ctrl.sighter.sight)(frames)
    plans = jax.jit(jax.vmap(lambda s, f: ctrl.correct(ctrl.init(s), s, f)))(states.obs["state"],
                                                                          frames)
    true = np.asarray(states.metrics["true_position"])
    goal = np.asarray(states.info["goal"])
    seen = np.asarray(count) >= 3
    near = seen & (np.linalg.norm(goal - true, axis=-1) < 4.0)
    assert near.sum() >= 3, int(seen.sum())
    offset = np.asarray(ctrl.sighter.camera_xy)
    heading = np.arctan2(np.asarray(states.obs["state"][:, ctrl.hs]),
                         np.asarray(states.obs["state"][:, ctrl.hc]))
    c, s_ = np.cos(heading), np.sin(heading)
    cam = true + np.stack([c * offset[0] - s_ * offset[1], s_ * offset[0] + c * offset[1]], -1)
    rel = goal - cam
    want_bearing = np.angle(np.exp(1j * (np.arctan2(rel[:, 1], rel[:, 0]) - heading)))
    got = np.angle(np.exp(1j * (np.asarray(bearing) - want_bearing)))
    assert np.all(np.abs(got[near]) < 0.08), got[near]  # a few pixels of 80 over 210 degrees
    want_range = np.linalg.norm(rel, axis=-1)
    assert np.all(np.abs(np.asarray(distance)[near] - want_range[near])
                  < 0.1 + 0.1 * want_range[near])
    bias = np.asarray(states.metrics["noisy_position"]) - true
    assert np.all(np.abs(bias[near]).max(-1) > 1.0)  # level 2: the bias is large
    err = np.linalg.norm(np.asarray(plans.bias)[near] - bias[near], axis=-1)
    assert np.all(err < 0.5), err  # within the success radius after one sighting
    assert np.all(np.asarray(plans.sightings) == seen)
    assert np.all(np.asarray(plans.bias)[~seen] == 0)  # nothing seen: no correction


def test_scan_matching_finds_the_odometry_bias_and_the_position():
    """Localisation against the map: on level-1 and level-2 episodes (1.5-2 m of bias per axis,
    0.2-0.5 m of per-step noise), standing still at the start, the bias histogram fed ten scans
    puts its mode within two grid cells of the episode's drawn bias, and the position estimate
    (whose start is the odometry, 2-3 m off) near the true position. The likelihood field is
    checked against NumPy: the distance to the nearest footprint at random points."""
    from envs import noise as noise_lib
    from eirm_jax.mpc_cbf import ScanMatcher

    env = envs.make("office", render=False, image_height=4, image_width=4)
    matcher = ScanMatcher(env)
    rng = np.random.default_rng(5)
    x0, x1, y0, y1 = env.geometry.bounds
    pts = rng.uniform([x0, y0], [x1, y1], (300, 2)).astype(np.float32)
    want = np.minimum(env.geometry.clearance(pts), 1.0)
    np.testing.assert_allclose(np.asarray(matcher.distance(jnp.asarray(pts))), want,
                               atol=0.05 * np.sqrt(2) + 1e-5)  # one cell of 0.05 m

    ctrl = MPCCBF(env, MPCCBFConfig(horizon=4, samples=32, iterations=1, elites=4,
                                    goal_sighting=False, route=False))
    step = jax.jit(jax.vmap(lambda s, a: env.step(s, a), in_axes=(0, None)))
    correct = jax.jit(jax.vmap(ctrl.correct))
    for level in ("level1", "level2"):
        states = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(
            jax.random.split(jax.random.PRNGKey(8), 16), jnp.int32(noise_lib.regime_index(level)))
        plans = jax.vmap(lambda s: ctrl.init(s))(states.obs["state"])
        bias = np.asarray(states.info["noise"].bias[:, :2])  # the episode's drawn bias
        for _ in range(10):
            plans = correct(plans, states.obs["state"], None, states.obs["ranges"],
                            states.info["noise_model"])
            states = step(states, jnp.array([-1.0, 0.0]))  # zero speed: it stands still
        mode = np.asarray(ctrl.hypotheses)[np.asarray(jnp.argmax(plans.log_belief, -1))]
        true = np.asarray(states.metrics["true_position"])
        bias_err = np.linalg.norm(mode - bias, axis=-1)
        pos_err = np.linalg.norm(np.asarray(plans.position) - true, axis=-1)
        odo_err = np.linalg.norm(np.asarray(states.metrics["noisy_position"]) - true, axis=-1)
        assert np.mean(bias_err < 0.45) >= 0.8, (level, np.round(bias_err, 2))  # 2 cells
        assert np.median(pos_err) < 0.4 < np.median(odo_err), (level, pos_err, odo_err)


def test_controller_cli_refuses_bad_input(capsys):
    """(The controller's full test run, its rows and table, is exercised by the reproduction
    smoke test in tests/test_train.py.)"""
    from eirm_jax.evaluate import main

    for args, message in [(["--controller", "pid"], "--controller='pid'"),
                          (["--controller", "mpc_cbf", "--run", "x"], "--run='x'"),
                          (["--controller", "mpc_cbf", "--seeds", "a"], "--seeds='a'"),
                          (["--controller", "mpc_cbf", "--checkpoint", "3"], "--checkpoint=3"),
                          (["--controller", "mpc_cbf", "--video", "v.avi"], "--video='v.avi'"),
                          (["--controller", "mpc_cbf", "--camera", "12"], "--camera='12'"),
                          ([], "--run=None")]:
        assert main(args) == 2, args
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
