"""Conformance of every registered scene, and the task's behaviour (collision, success, walkers).

Each scene compiles one vmapped auto-reset `reset` and one `step` (batch of 4, small images); the
behaviour tests reuse those compiled functions on edited states, so the file costs six
compilations in all.
"""

import jax
import mujoco
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.nav_env import STATE_SIZE, resolve_camera_method

BATCH = 4
MAX_STEPS = 3


class Compiled:
    """Jitted, vmapped auto-reset `reset` and `step` of one scene; the noise regime of each env's
    episode is a traced argument (default: the env's own, `high`)."""

    def __init__(self, scene, overrides):
        self.env = envs.make(scene, noise="high", max_steps=MAX_STEPS, **overrides)
        self.wrapped = envs.AutoReset(self.env)
        self.traces = {"reset": 0, "step": 0}  # how often jit traced each (compilations)

        def counted(name, fn):
            def traced(*args):
                self.traces[name] += 1
                return fn(*args)
            return traced

        self._reset = jax.jit(jax.vmap(counted("reset", self.wrapped.reset)))
        self._step = jax.jit(jax.vmap(counted("step", self.wrapped.step)))

    def regimes(self, regime=None):
        r = self.env.default_regime if regime is None else regime
        return jnp.broadcast_to(jnp.asarray(r, jnp.int32), (BATCH,))

    def reset(self, keys, regime=None):
        return self._reset(keys, self.regimes(regime))

    def step(self, state, action, regime=None):
        return self._step(state, action, self.regimes(regime))

    def fresh(self, seed=0, regime=None):
        return self.reset(jax.random.split(jax.random.PRNGKey(seed), BATCH), regime)


_CACHE = {}


def compiled(scene, overrides) -> Compiled:
    if scene not in _CACHE:
        _CACHE[scene] = Compiled(scene, overrides)
    return _CACHE[scene]


def _finite(tree):
    for leaf in jax.tree.leaves(tree):
        leaf = np.asarray(leaf)
        if np.issubdtype(leaf.dtype, np.floating):
            assert np.all(np.isfinite(leaf)), "non-finite value"


@pytest.mark.parametrize("scene", envs.registered())
def test_conformance(scene, small_overrides):
    c = compiled(scene, small_overrides)
    h, w = small_overrides["image_height"], small_overrides["image_width"]
    state = c.fresh()
    assert state.obs["image"].shape == (BATCH, 3, h, w, 3)
    assert state.obs["image"].dtype == jnp.uint8
    assert state.obs["state"].shape == (BATCH, STATE_SIZE)
    assert state.obs["state"].dtype == jnp.float32
    rays = c.env.config.num_range_rays
    assert c.env.observation_size == {"image": (3, h, w, 3), "state": (STATE_SIZE,),
                                      "ranges": (rays,)}
    ranges = np.asarray(state.obs["ranges"])  # the rangefinder: clearance comes from it
    assert np.all((ranges > 0) & (ranges <= c.env.config.range_max))
    np.testing.assert_allclose(np.min(ranges - c.env.rangefinder.extent, axis=1),
                               np.asarray(state.metrics["clearance"]), rtol=1e-5, atol=1e-6)
    # a fresh stack repeats its first frame
    img = np.asarray(state.obs["image"])
    assert np.array_equal(img[:, 0], img[:, 1]) and np.array_equal(img[:, 1], img[:, 2])
    assert img.std() > 5.0, "image is (nearly) constant"
    assert np.all(np.asarray(state.done) == 0)
    rng = np.random.default_rng(0)
    seen_first = np.zeros(BATCH, bool)
    for t in range(MAX_STEPS + 2):
        action = jnp.asarray(rng.uniform(-1, 1, (BATCH, 2)), jnp.float32)
        prev = state
        state = c.step(state, action)
        _finite((state.obs["state"], state.reward, state.cost, state.metrics,
                 state.info["true_state"]))
        for key in ("reward", "cost", "done"):
            assert getattr(state, key).shape == (BATCH,)
        assert set(np.unique(np.asarray(state.cost))) <= {0.0, 1.0}
        img = np.asarray(state.obs["image"])
        first = np.asarray(state.info["first"]) > 0
        was_done = np.asarray(prev.done) > 0
        np.testing.assert_array_equal(first, was_done)  # the call after done starts anew
        seen_first |= first
        # frames shift by one between steps of the same episode
        cont = ~first
        np.testing.assert_array_equal(img[cont, :2], np.asarray(prev.obs["image"])[cont, 1:])
        assert np.all(np.asarray(state.info["step"])[first] == 0)
        # an episode ends by success, collision or truncation at MAX_STEPS, never two ways
        done = np.asarray(state.done) > 0
        trunc = np.asarray(state.info["truncation"]) > 0
        term = (np.asarray(state.metrics["success"]) + np.asarray(state.metrics["collision"])) > 0
        np.testing.assert_array_equal(done, trunc | term)
        assert not np.any(trunc & term)
        assert np.all(np.asarray(state.info["step"])[trunc] == MAX_STEPS)
    assert seen_first.all(), "auto-reset never happened within MAX_STEPS + 2 calls"
    # images differ between environments (different poses)
    assert not np.array_equal(img[0, -1], img[1, -1])


def _edit(state, **info_updates):
    info = dict(state.info)
    info.update(info_updates)
    return state.replace(info=info)


def _place(state, x, y, yaw):
    qpos = state.data.qpos.at[:, 0].set(x).at[:, 1].set(y).at[:, 2].set(yaw)
    qvel = jnp.zeros_like(state.data.qvel)
    return state.replace(data=state.data.replace(qpos=qpos, qvel=qvel))


def test_drive_into_wall(small_overrides):
    """Facing the office's east wall 0.2 m away, full speed ahead: collision, C2, termination."""
    c = compiled("office", small_overrides)
    state = c.fresh(1)
    hl = c.env.chassis_half[0]
    state = _place(state, 4.95 - hl - 0.2, 0.0, 0.0)
    state = _edit(state, goal=jnp.tile(jnp.array([-3.0, 0.0]), (BATCH, 1)))
    full_ahead = jnp.tile(jnp.array([1.0, 0.0]), (BATCH, 1))
    hits = np.zeros(BATCH, bool)
    for _ in range(3):
        state = c.step(state, full_ahead)
        col = np.asarray(state.metrics["collision"]) > 0
        if col.any():
            np.testing.assert_allclose(np.asarray(state.metrics["reward/collision"])[col], -100)
            assert np.all(np.asarray(state.done)[col] == 1)
            assert np.all(np.asarray(state.info["truncation"])[col] == 0)
            assert np.all(np.asarray(state.cost)[col] == 1)
            hits |= col
        if hits.all():
            break
    assert hits.all()


def test_standing_at_goal_succeeds(small_overrides):
    c = compiled("office", small_overrides)
    state = c.fresh(2)
    state = _place(state, 0.0, 0.0, 0.3)
    state = _edit(state, goal=jnp.tile(jnp.array([0.2, 0.1]), (BATCH, 1)))
    stop = jnp.tile(jnp.array([-1.0, 0.0]), (BATCH, 1))  # v = 0, w = 0
    state = c.step(state, stop)
    assert np.all(np.asarray(state.metrics["success"]) == 1)
    np.testing.assert_allclose(np.asarray(state.metrics["reward/success"]), 100.0)
    assert np.all(np.asarray(state.metrics["collision"]) == 0)
    assert np.all(np.asarray(state.done) == 1) and np.all(np.asarray(state.info["truncation"]) == 0)
    np.testing.assert_allclose(np.asarray(state.reward), 100.0, atol=0.05)  # v = w = 0, no progress


def test_noisy_state_features(small_overrides):
    """dd and dphi (eq. 7-8) are computed from the noisy position; true_state from the truth."""
    c = compiled("office", small_overrides)
    state = c.step(c.fresh(3), jnp.zeros((BATCH, 2)))
    s, t = np.asarray(state.obs["state"]), np.asarray(state.info["true_state"])
    goal = np.asarray(state.info["goal"])
    for vec, pos in ((s, s[:, 2:4]), (t, np.asarray(state.metrics["true_position"]))):
        np.testing.assert_allclose(vec[:, 0], np.linalg.norm(goal - pos, axis=1) / c.env.d_max,
                                   rtol=1e-5)
        yaw = np.arctan2(vec[:, 5], vec[:, 4])
        ang = np.arctan2(goal[:, 1] - pos[:, 1], goal[:, 0] - pos[:, 0]) - yaw
        np.testing.assert_allclose(vec[:, 1], np.angle(np.exp(1j * ang)) / np.pi, atol=1e-5)
    np.testing.assert_allclose(s[:, 2:4], np.asarray(state.metrics["noisy_position"]))
    assert np.all(np.abs(s[:, 2:4] - t[:, 2:4]) > 0)  # noise is applied


def test_pedestrians_walk_at_drawn_speeds(small_overrides):
    c = compiled("canteen", small_overrides)
    state = c.fresh(4)
    speed = np.linalg.norm(np.asarray(state.info["movers"].velocity), axis=-1)
    assert np.all((speed >= 0.5) & (speed <= 1.5))
    p0 = np.asarray(state.info["movers"].position)
    stop = jnp.tile(jnp.array([-1.0, 0.0]), (BATCH, 1))
    state = c.step(state, stop)
    p1 = np.asarray(state.info["movers"].position)
    moved = np.linalg.norm(p1 - p0, axis=-1)
    v1 = np.asarray(state.info["movers"].velocity)
    unreflected = np.all(np.sign(v1) == np.sign(np.asarray(c.fresh(4).info["movers"].velocity)), -1)
    np.testing.assert_allclose(moved[unreflected], speed[unreflected] * 0.1, rtol=1e-4)
    # the simulated capsules follow the walkers
    geo = c.env.geometry
    xpos = np.asarray(state.data.geom_xpos)[:, geo.mover_geoms, :2]
    np.testing.assert_allclose(xpos, p1, atol=1e-5)


def test_pedestrians_stop_for_a_robot_in_their_way_and_walk_on():
    """`Movers.blocked` against a NumPy version of its rule on random walkers (the robot's centre
    ahead of a walker's by at most its yield distance along its heading, and within its reach
    across it), then `advance`: a blocked walker keeps its place and velocity for the period,
    every other one walks its speed x dt; a walker without a yield distance never stops."""
    from envs.movers import Movers, MoverState
    from envs.scene import MoverSpec

    rng = np.random.default_rng(0)
    m = 400
    yd = np.where(np.arange(m) % 5 == 0, 0.0, rng.uniform(0.5, 1.5, m))
    specs = tuple(MoverSpec(lane=(-9.0, 9.0, -9.0, 9.0), axis="free", yield_distance=float(d))
                  for d in yd)
    reach = rng.uniform(0.4, 0.8, m)
    movers = Movers(specs, reach=reach)
    pos = rng.uniform(-2.0, 2.0, (m, 2)).astype(np.float32)
    vel = (rng.normal(size=(m, 2)) * rng.uniform(0.5, 1.5, (m, 1))).astype(np.float32)
    robot = np.array([0.3, -0.2], np.float32)
    state = MoverState(position=jnp.asarray(pos), velocity=jnp.asarray(vel))
    # the rule in NumPy
    off = robot - pos
    head = vel / np.linalg.norm(vel, axis=-1, keepdims=True)
    ahead = np.sum(off * head, -1)
    across = np.abs(off[:, 0] * head[:, 1] - off[:, 1] * head[:, 0])
    want = (ahead > 0) & (ahead <= yd) & (across <= reach)
    got = np.asarray(movers.blocked(state, jnp.asarray(robot)))
    np.testing.assert_array_equal(got, want)
    assert 20 < want.sum() < m // 2 and not want[yd == 0].any()
    nxt = movers.advance(state, 0.1, robot=jnp.asarray(robot))
    p1 = np.asarray(nxt.position)
    np.testing.assert_array_equal(p1[want], pos[want])
    np.testing.assert_allclose(p1[~want], pos[~want] + 0.1 * vel[~want], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(nxt.velocity), vel)  # nothing reflected here
    free = movers.advance(state, 0.1)  # no robot given: every walker walks
    np.testing.assert_allclose(np.asarray(free.position), pos + 0.1 * vel, atol=1e-6)
    with pytest.raises(ValueError, match="yield_distance"):
        MoverSpec(lane=(0.0, 1.0, 0.0, 1.0), yield_distance=-0.5)


def test_canteen_pedestrians_never_walk_into_a_robot_that_stands_still():
    """The canteen with a robot that stands still (zero speed command) for 120 steps: with the
    pedestrians yielding (the default) no episode has a collision; with `movers_yield=False`
    (every walker walks on, through the robot) most of them do (75.5 % of 200 episodes over
    200 steps, NOTES.md)."""
    hits = {}
    for yields in (True, False):
        env = envs.make("canteen", render=False, image_height=4, image_width=4,
                        movers_yield=yields)

        def run(keys):  # reset and the 120 steps: one compilation a walker rule
            state = jax.vmap(env.reset, in_axes=(0, None))(keys, jnp.int32(0))

            def body(s, _):
                s = jax.vmap(env.step, in_axes=(0, None))(s, jnp.array([-1.0, 0.0]))
                return s, s.metrics["collision"]
            return jax.lax.scan(body, state, None, length=120)[1]
        hits[yields] = np.asarray(jax.jit(run)(jax.random.split(jax.random.PRNGKey(3), 24))
                                  ).max(0)
    assert hits[True].sum() == 0, hits
    assert hits[False].mean() >= 0.4, hits


def test_bad_names_and_overrides():
    with pytest.raises(ValueError, match="scene='nope' is invalid.*office"):
        envs.make("nope")
    with pytest.raises(ValueError, match="override='colour' is invalid"):
        envs.make("office", colour="red")
    with pytest.raises(ValueError, match="image_height=0"):
        envs.make("office", image_height=0)
    with pytest.raises(ValueError, match="noise='loud'.*normal"):
        envs.make("office", noise="loud")
    with pytest.raises(ValueError, match="fov_deg=400"):
        envs.make("office", fov_deg=400)
    with pytest.raises(ValueError,
                       match="camera_method=.sometimes.*auto, reference, culled, fused"):
        envs.make("office", camera_method="sometimes")
    with pytest.raises(ValueError, match="movers_yield='yes' is invalid; allowed: True or False"):
        envs.make("canteen", movers_yield="yes", render=False)
    for bad in (0.0, -3.0, float("nan"), True):
        with pytest.raises(ValueError, match=r"goal_distance_scale=.*finite number > 0"):
            envs.make("office", goal_distance_scale=bad, render=False)
    # eq. 7's d_max: the scene's diagonal unless the agent's one scale is given
    assert envs.make("office", render=False).d_max == envs.scene_diagonal("office")
    assert envs.make("office", goal_distance_scale=20, render=False).d_max == 20.0
    # "auto": the culled camera on a CPU backend, the fused one on a CUDA GPU where it can
    # render the scene, else the reference path
    auto = envs.make("office", image_height=64, image_width=80)
    assert auto.camera.method == {"cpu": "culled", "gpu": "fused"}.get(jax.default_backend(),
                                                                      "reference")
    geoms = auto.camera.caster.geom_ids
    assert resolve_camera_method("auto", "cpu", auto.mj_model, geoms) == "culled"
    assert resolve_camera_method("auto", "gpu", auto.mj_model, geoms) == "fused"
    assert resolve_camera_method("auto", "tpu", auto.mj_model, geoms) == "reference"
    assert resolve_camera_method("reference", "gpu", auto.mj_model, geoms) == "reference"
    tilted = mujoco.MjModel.from_xml_string("""
    <mujoco><worldbody>
      <geom type="plane" size="0 0 1"/>
      <geom name="leaning" type="box" pos="1 0 1" size="0.3 0.2 0.4" euler="0.4 0 0"/>
    </worldbody></mujoco>""")
    assert resolve_camera_method("auto", "gpu", tilted, [0, 1]) == "reference"


def test_a_jax_without_pallas_triton_takes_the_reference_camera(monkeypatch):
    """jax 0.11 deprecates Pallas's Triton backend, which compiles the fused camera: without it
    "auto" takes the reference camera on a GPU, and the fused one, asked for by name, refuses to
    compile for the GPU with a message that says why and what to use."""
    import sys

    from envs import fused_camera

    auto = envs.make("office", image_height=8, image_width=10)
    geoms = auto.camera.caster.geom_ids
    import jax.experimental.pallas as pallas

    monkeypatch.setitem(sys.modules, "jax.experimental.pallas.triton", None)  # import fails
    monkeypatch.delattr(pallas, "triton", raising=False)
    assert "Pallas's Triton backend" in fused_camera.compiler_unavailable()
    assert resolve_camera_method("auto", "gpu", auto.mj_model, geoms) == "reference"
    assert resolve_camera_method("auto", "cpu", auto.mj_model, geoms) == "culled"
    fused = envs.make("office", image_height=8, image_width=10, camera_method="fused")
    monkeypatch.setattr(fused_camera.jax, "default_backend", lambda: "gpu")
    with pytest.raises(ValueError, match="Triton backend.*camera_method='reference'"):
        fused.camera.fused._call(("colours", False))
    assert envs.make("office", image_height=64, image_width=80,
                     camera_method="reference").camera.culled is None
    with pytest.raises(ValueError, match="min_start_goal_distance=100"):
        envs.make("office", min_start_goal_distance=100, image_height=4, image_width=4)
    with pytest.raises(ValueError, match="already registered"):
        envs.register(envs.scene_spec("office"))


def test_noise_regime_is_episode_state(small_overrides):
    """One compiled env serves every regime: a reset's regime sets the episode's noise and the
    model the localisation source declares; an auto-reset starts the next episode under the
    regime given to that call, while a running episode keeps its own."""
    from envs import noise as noise_lib

    c = compiled("office", small_overrides)
    normal, level2 = noise_lib.regime_index("normal"), noise_lib.regime_index("level2")
    regimes = jnp.array([normal, level2, normal, level2], jnp.int32)
    state = c.fresh(5, regimes)
    nm, realised = state.info["noise_model"], state.info["noise"]
    np.testing.assert_array_equal(np.asarray(nm.regime), np.asarray(regimes))
    bias = np.abs(np.asarray(realised.bias))
    np.testing.assert_allclose(bias[[0, 2]], 0.0)  # Normal: no bias
    np.testing.assert_allclose(bias[[1, 3], :2], 2.0, rtol=1e-6)  # level 2: 2 m per axis
    np.testing.assert_allclose(np.asarray(nm.bias_high)[1, :2], np.sqrt(12.0), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(nm.std_high)[0], 0.05)
    # a running episode ignores the regime of the call; a new one takes it
    high = noise_lib.regime_index("high")
    for _ in range(MAX_STEPS + 2):
        state = c.step(state, jnp.zeros((BATCH, 2)), high)
        first = np.asarray(state.info["first"]) > 0
        got = np.asarray(state.info["noise_model"].regime)
        assert np.all(got[first] == high)
    assert np.all(np.asarray(state.info["noise_model"].regime) == high)  # every env restarted
    assert c.traces == {"reset": 1, "step": 1}


def test_scene_spec_defaults_follow_table_iii():
    """A scene is dynamic when it has movers that move (speed above 0), and its default alert
    limit is Table III's (0.5 m static, 0.3 m dynamic); every registered scene agrees."""
    from envs.scene import MoverSpec, SceneSpec

    for name in envs.registered():
        spec = envs.scene_spec(name)
        assert spec.dynamic == any(m.speed_range[1] > 0 for m in spec.movers)
        assert spec.alert_limit == (0.3 if spec.dynamic else 0.5)
    assert envs.scene_spec("canteen").dynamic and not envs.scene_spec("office_walls").dynamic
    still = SceneSpec(name="x", xml="x.xml", description="")
    moving = SceneSpec(name="y", xml="y.xml", description="",
                       movers=(MoverSpec(lane=(0, 1, 0, 0), axis="x"),))
    standing = SceneSpec(name="v", xml="v.xml", description="",
                         movers=(MoverSpec(lane=(0, 1, 0, 0), speed_range=(0.0, 0.0)),))
    assert (still.dynamic, still.alert_limit) == (False, 0.5)
    assert (moving.dynamic, moving.alert_limit) == (True, 0.3)
    assert (standing.dynamic, standing.alert_limit) == (False, 0.5)
    assert SceneSpec(name="z", xml="z.xml", description="", alert_limit=0.2).alert_limit == 0.2
    with pytest.raises(ValueError, match="SceneSpec.alert_limit=-1 is invalid"):
        SceneSpec(name="w", xml="w.xml", description="", alert_limit=-1)


def test_office_partitioned_puts_a_passable_wall_across_the_line_to_the_goal():
    """What the variant is for: its partition stands across the straight start-goal line in
    about a third of the episodes (start and goal drawn as the env draws them), the office alone
    has no such wall there, and the way round each end of the wall is open to the robot."""
    from envs.scene import SceneGeometry, load_model
    from envs.scenes import OFFICE_PARTITION

    x0, x1, y = OFFICE_PARTITION
    rng = np.random.default_rng(0)

    def blocked_fraction(name):
        spec = envs.scene_spec(name)
        model = load_model(spec)
        geo = SceneGeometry(spec, model)
        cfg = envs.default_config()
        starts = geo.free_points(cfg.start_clearance, region=spec.start_region)
        goals = geo.free_points(cfg.goal_clearance, region=spec.goal_region)
        p = starts[rng.integers(len(starts), size=4000)]
        g = goals[rng.integers(len(goals), size=4000)]
        keep = np.linalg.norm(g - p, axis=1) >= spec.min_start_goal_distance
        p, g = p[keep], g[keep]
        t = np.linspace(0.0, 1.0, 200)[None, :, None]
        seg = p[:, None] + t * (g - p)[:, None]  # points along each straight line
        clear = geo.clearance(seg.reshape(-1, 2)).reshape(seg.shape[:2])
        near_wall = (np.abs(seg[..., 1] - y) < 0.1) & (seg[..., 0] > x0) & (seg[..., 0] < x1)
        return float(np.mean(np.any(near_wall & (clear <= 0.0), axis=1))), geo, model

    frac, geo, model = blocked_fraction("office_partitioned")
    assert 0.25 <= frac <= 0.45, frac
    assert blocked_fraction("office")[0] == 0.0
    half_diagonal = float(np.hypot(*model.geom("chassis").size[:2]))
    ends = np.array([[x0 - 0.55, y], [x1 + 0.55, y]], np.float32)
    assert np.all(geo.clearance(ends) > half_diagonal)  # the robot turns in place there


def test_office_walls_moves_its_partitions_every_episode_and_keeps_the_goal_reachable():
    """What the variant is for: its four partition walls (movers of speed 0) stand somewhere
    else in every episode and never move within one; each stands at least
    `mover_start_distance` (centre to centre) from the start and the goal; they cross the
    straight start-goal line in some episodes, and the goal stays reachable through gaps the
    chassis fits in almost always (grid connectivity over the static and the walls' footprints)."""
    from scipy import ndimage

    from envs.scene import _point_box_distance

    env = envs.AutoReset(envs.make("office_walls", render=False))
    inner = env.env
    geo, n = inner.geometry, 160
    assert len(geo.mover_geoms) == 4 and not inner.spec.dynamic and inner.spec.alert_limit == 0.5

    @jax.jit
    def reset_and_step(keys):  # one compilation
        state = jax.vmap(env.reset)(keys)
        return state, jax.vmap(env.step)(state, jnp.zeros((n, 2)))

    state, stepped = reset_and_step(jax.random.split(jax.random.PRNGKey(1), n))
    walls = np.asarray(state.data.mocap_pos)[:, inner._mover_mocap, :2]  # (n, 4, 2)
    moved = np.asarray(stepped.data.mocap_pos)[:, inner._mover_mocap, :2]
    same_episode = np.asarray(stepped.info["step"]) == 1
    np.testing.assert_array_equal(moved[same_episode], walls[same_episode])  # speed 0
    assert np.all(walls.std(0) > 1.0)  # anywhere in their regions, episode by episode
    start, goal = np.asarray(state.data.qpos[:, :2]), np.asarray(state.info["goal"])
    for p in (start, goal):
        d = np.linalg.norm(walls - p[:, None], axis=-1)
        assert np.mean(d >= inner.config.mover_start_distance - 1e-4) >= 0.99
    half = inner.mj_model.geom_size[geo.mover_geoms][:, :2]
    x0, x1, y0, y1 = geo.bounds
    sp = 0.05
    grid = np.stack(np.meshgrid(np.arange(x0 + sp / 2, x1, sp), np.arange(y0 + sp / 2, y1, sp),
                                indexing="ij"), -1)
    flat = grid.reshape(-1, 2)
    static = geo.clearance(flat)
    fits = inner.chassis_half[1] + 0.02  # the chassis' half width and a little
    t = np.linspace(0.0, 1.0, 200)[:, None]
    crossed, reachable = [], []
    for k in range(n):
        wall_d = np.min([_point_box_distance(flat, walls[k, i], half[i], 0.0)
                         for i in range(4)], 0)
        line = start[k] + t * (goal[k] - start[k])
        crossed.append(min(_point_box_distance(line, walls[k, i], half[i], 0.0).min()
                           for i in range(4)) <= 0)
        label, _ = ndimage.label(((static >= fits) & (wall_d >= fits)).reshape(grid.shape[:2]))
        cell = lambda p: label[int((p[0] - x0) / sp), int((p[1] - y0) / sp)]  # noqa: E731
        reachable.append(cell(start[k]) > 0 and cell(start[k]) == cell(goal[k]))
    assert 0.1 <= np.mean(crossed) <= 0.4, np.mean(crossed)
    assert np.mean(reachable) >= 0.9, np.mean(reachable)


def test_dense_walls_experiment_registers_its_office_and_refuses_bad_sizes():
    """experiments/dense_walls.py (issue 11's experiment): the office with N partition walls of
    a chosen height, registered in the process; bad --walls / --height are refused by name."""
    from experiments import dense_walls

    name = dense_walls.register(8, 2.0)
    env = envs.make(name, render=False)
    heights = env.mj_model.geom_size[env.geometry.mover_geoms][:, 2] * 2
    assert name == "office_walls8" and len(env.geometry.mover_geoms) == 8
    np.testing.assert_allclose(heights, 2.0)
    assert not env.spec.dynamic
    for bad, flag in (((6, 2.0), "--walls 6"), ((8, 5.0), "--height 5.0")):
        with pytest.raises(SystemExit, match=flag):
            dense_walls.register(*bad)


def test_corridors_experiment_moves_its_gaps_and_keeps_starts_and_goals_off_the_walls():
    """experiments/corridors.py (issue 11's experiment): three partition walls whose centres are
    drawn anew every episode within the middle of their lines, so that one end of each line
    leaves a gap of at least half the line's slack; starts lie south of the first wall and goals
    north of the last, clear of them by more than the chassis' half diagonal; a bad wall length
    is refused by name."""
    from experiments import corridors

    name = corridors.register(5.5)
    env = envs.make(name, render=False)
    n = 64
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), n))
    pos = np.asarray(state.data.mocap_pos)[:, env._mover_mocap, :2]
    walls = pos[:, :3]
    half = env.mj_model.geom_size[env.geometry.mover_geoms[:3]]
    np.testing.assert_allclose(half[:, 0], 2.75)
    np.testing.assert_allclose(walls[..., 1], np.broadcast_to(corridors.LINES, (n, 3)), atol=1e-6)
    assert np.all(np.abs(walls[..., 0]) <= 1.25 + 1e-5) and np.all(walls[..., 0].std(0) > 0.4)
    inner = corridors.HALF_X - 0.05
    gaps = np.stack([walls[..., 0] - 2.75 + inner, inner - walls[..., 0] - 2.75], -1)
    assert np.all(gaps.max(-1) >= 1.15 - 1e-5)  # (8 - 5.5) / 2 less the outer walls' faces
    start, goal = np.asarray(state.data.qpos[:, :2]), np.asarray(state.info["goal"])
    reach = float(np.hypot(*env.chassis_half))
    assert np.all(start[:, 1] < corridors.LINES[0] - 0.05 - reach)
    assert np.all(goal[:, 1] > corridors.LINES[-1] + 0.05 + reach)
    assert env.spec.dynamic and np.all(np.abs(np.asarray(state.info["movers"].velocity[:, 3:]))
                                       .max(-1) >= 0.3 - 1e-5)
    with pytest.raises(SystemExit, match="--wall-length 7.5"):
        corridors.register(7.5)


def test_camera_mount_experiment_moves_the_camera_and_refuses_a_mount_off_the_chassis(
        monkeypatch):
    """experiments/camera_mount.py (issue 11's experiment): envs made after the patch render
    from body-frame x = --camera-x at the same height, a frame that differs from the front
    mount's at the same pose; a mount off the chassis (its half length read from the robot's
    model) is refused by name."""
    from envs import nav_env
    from experiments import camera_mount

    monkeypatch.setattr(nav_env.NavEnv, "__init__", nav_env.NavEnv.__init__)  # undone after
    front = envs.make("office", image_height=12, image_width=16)
    camera_mount.patch(0.0)
    centre = envs.make("office", image_height=12, image_width=16)
    np.testing.assert_allclose(centre.camera_offset, [0.0, front.camera_offset[1],
                                                      front.camera_offset[2]])
    assert front.camera_offset[0] > 0.3
    key = jax.random.PRNGKey(0)
    a = np.asarray(jax.jit(front.reset)(key).obs["image"], np.float32)
    b = np.asarray(jax.jit(centre.reset)(key).obs["image"], np.float32)
    assert np.abs(a - b).mean() > 1.0
    camera_mount.patch(0.5)  # refused where the env reads its chassis: when one is made
    with pytest.raises(SystemExit, match=r"--camera-x 0.5: -0.306 to 0.306 m is allowed"):
        envs.make("office", image_height=12, image_width=16)
