"""Replay buffers: frame stacks rebuilt from single frames match the env's stacks; n-step samples
match a plain-Python reference over episode ends and truncations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eirm_jax.replay import RealBuffer, VirtualBuffer

T, E, H, W, S, A = 10, 3, 2, 2, 4, 2


def _simulate(rng, steps):
    """Episodes of random length per env; frame value = unique id of (time, env)."""
    buf = RealBuffer.create(T, E, H, W, S, A)
    ep_step = np.zeros(E, np.int32)
    history = []  # per time: (stack (E,3), ep_step, done)
    stacks = np.zeros((E, 3), np.int64)
    for t in range(steps):
        frame_id = t * E + np.arange(E) + 1
        first = ep_step == 0
        stacks = np.where(first[:, None], frame_id[:, None].repeat(3, 1),
                          np.concatenate([stacks[:, 1:], frame_id[:, None]], 1))
        done_next = rng.random(E) < 0.25
        history.append((stacks.copy(), ep_step.copy(), done_next.copy()))
        frames = np.broadcast_to((frame_id % 256)[:, None, None, None], (E, H, W, 3))
        buf = buf.add(time=t, frame=jnp.asarray(frames, jnp.uint8),
                      state=jnp.full((E, S), t, jnp.float32), true_state=jnp.zeros((E, S)),
                      episode_step=jnp.asarray(ep_step), action=jnp.zeros((E, A)),
                      reward=jnp.full((E,), t, jnp.float32), cost=jnp.zeros(E),
                      risk=jnp.zeros(E), regime=jnp.zeros(E, jnp.int32),
                      collision=jnp.zeros(E), terminal=jnp.zeros(E),
                      valid=jnp.asarray(1.0 - done_next.astype(np.float32)))
        # the step after done is a reset call: next observation starts a new episode
        ep_step = np.where(done_next, 0, ep_step + 1)
    return buf, history


def test_stacks_match_the_env():
    rng = np.random.default_rng(0)
    steps = 23  # wraps the ring twice
    buf, history = _simulate(rng, steps)
    for age in range(1, int(buf.max_age()) + 1):
        t = steps - 1 - age
        row = t % T
        rows = jnp.full((E,), row)
        envs = jnp.arange(E)
        tr = buf.gather(rows, envs, jnp.ones(E))
        stack, _, done = history[t]
        got = np.asarray(tr.image)[:, :, 0, 0, 0]
        np.testing.assert_array_equal(got, stack % 256)
        ok = ~done
        next_stack = history[t + 1][0]
        np.testing.assert_array_equal(np.asarray(tr.next_image)[ok, :, 0, 0, 0],
                                      next_stack[ok] % 256)
        np.testing.assert_array_equal(np.asarray(tr.mask), ok.astype(np.float32))
        np.testing.assert_allclose(np.asarray(tr.next_state)[:, 0], t + 1)


def test_sampling_stays_in_the_window():
    buf, _ = _simulate(np.random.default_rng(1), 17)
    row, env, mask = buf.sample_index(jax.random.PRNGKey(0), 1, 2000)
    age = (int(buf.cursor) - 1 - np.asarray(row)) % T
    assert age.min() >= 1 and age.max() <= int(buf.max_age())
    assert set(np.unique(np.asarray(env))) == set(range(E))
    empty = RealBuffer.create(T, E, H, W, S, A)
    assert float(empty.sample_index(jax.random.PRNGKey(0), 1, 8)[2].sum()) == 0


def test_grouped_sampling_draws_each_group_from_its_envs():
    """With G groups, sample (g, j) reads env g * E / G + env_local, the plain gather's result."""
    buf, _ = _simulate(np.random.default_rng(3), 15)
    buf6 = RealBuffer.create(T, 6, H, W, S, A)  # 6 envs in 3 groups of 2
    for t in range(15):
        buf6 = buf6.add(time=t, frame=jnp.zeros((6, H, W, 3), jnp.uint8),
                        state=jnp.tile(jnp.arange(6.0)[:, None], (1, S)) + 100 * t,
                        true_state=jnp.zeros((6, S)), episode_step=jnp.full(6, t, jnp.int32),
                        action=jnp.zeros((6, A)), reward=jnp.zeros(6), cost=jnp.zeros(6),
                        risk=jnp.zeros(6), regime=jnp.zeros(6, jnp.int32), collision=jnp.zeros(6),
                        terminal=jnp.zeros(6), valid=jnp.ones(6))
    row, env, mask = buf6.sample_index(jax.random.PRNGKey(0), 3, 40)
    tr = buf6.gather_grouped(3, row, env, mask)
    global_env = (np.arange(3)[:, None] * 2 + np.asarray(env)).reshape(-1)
    ref = buf6.gather(row.reshape(-1), jnp.asarray(global_env), mask.reshape(-1))
    np.testing.assert_array_equal(np.asarray(tr.state), np.asarray(ref.state))
    np.testing.assert_array_equal(np.asarray(tr.next_state), np.asarray(ref.next_state))
    got_env = np.asarray(tr.state)[:, 0] % 100
    assert set(got_env[:40]) <= {0, 1} and set(got_env[40:80]) <= {2, 3}


def test_virtual_buffer_masks_overwritten_sources():
    buf, _ = _simulate(np.random.default_rng(2), 12)
    vb = VirtualBuffer.create(6, 1, S, A)
    now = 11
    rows = jnp.array([[(now - 2) % T, (now - 9) % T]])  # ages 2 (fresh) and 9 (too old)
    g = lambda x: x[None]  # noqa: E731  one group
    vb = vb.add(row=rows, env=jnp.array([[0, 1]]), time=jnp.array([[now - 2, now - 9]]),
                state=g(jnp.zeros((2, S))), true_state=g(jnp.zeros((2, S))),
                action=g(jnp.zeros((2, A))), reward=g(jnp.array([1.0, 2.0])), cost=g(jnp.zeros(2)),
                risk=g(jnp.zeros(2)), collision=g(jnp.zeros(2)), next_state=g(jnp.zeros((2, S))),
                next_true_state=g(jnp.zeros((2, S))), terminal=g(jnp.zeros(2)))
    tr = vb.sample(jax.random.PRNGKey(0), 400, buf, now)
    reward, mask = np.asarray(tr.reward), np.asarray(tr.mask)
    assert set(np.unique(reward)) == {1.0, 2.0}  # only the two written entries are drawn
    assert np.all(mask[reward == 1.0] == 1) and np.all(mask[reward == 2.0] == 0)
    assert np.all(np.asarray(tr.virtual) == 1)


def test_n_step_samples_match_a_python_reference():
    """Random episodes with successes, collisions and truncations: reward and risk sums, the
    number of steps, the terminal flag and the bootstrap observation of every sampleable row
    agree with a loop over the same rows written out by hand."""
    rng = np.random.default_rng(4)
    rows, envs, steps, n = 12, 2, 30, 3
    gamma, cost_gamma = 0.9, 0.8
    buf = RealBuffer.create(rows, envs, H, W, S, A)
    log = []  # per time: reward, risk, terminal, collision, valid, episode step
    ep = np.zeros(envs, np.int32)
    pending_reset = np.zeros(envs, bool)
    for t in range(steps):
        valid = ~pending_reset  # a row after done is the auto-reset call
        outcome = rng.random(envs)
        collision = valid & (outcome < 0.1)
        success = valid & (outcome >= 0.1) & (outcome < 0.2)
        truncated = valid & ~collision & ~success & (ep >= 5)
        terminal = collision | success
        reward, risk = rng.normal(size=envs), rng.random(envs)
        log.append(dict(reward=reward, risk=risk, terminal=terminal, collision=collision,
                        valid=valid, ep=ep.copy()))
        buf = buf.add(time=t, frame=jnp.zeros((envs, H, W, 3), jnp.uint8),
                      state=jnp.full((envs, S), t, jnp.float32), true_state=jnp.zeros((envs, S)),
                      episode_step=jnp.asarray(ep), action=jnp.zeros((envs, A)),
                      reward=jnp.asarray(reward, jnp.float32), cost=jnp.zeros(envs),
                      risk=jnp.asarray(risk, jnp.float32), regime=jnp.zeros(envs, jnp.int32),
                      collision=jnp.asarray(collision, jnp.float32),
                      terminal=jnp.asarray(terminal, jnp.float32),
                      valid=jnp.asarray(valid, jnp.float32))
        done = terminal | truncated
        ep = np.where(pending_reset, 0, ep + 1)
        pending_reset = done
    checked = 0
    for age in range(n, int(buf.max_age()) + 1):
        t = steps - 1 - age
        for e in range(envs):
            tr = buf.gather(jnp.array([t % rows]), jnp.array([e]), jnp.ones(1), n, gamma,
                            cost_gamma)
            if not log[t]["valid"][e]:
                assert float(tr.mask[0]) == 0
                continue
            ret = risk = 0.0
            used, term, coll = 0, False, False
            for j in range(n):
                row = log[t + j]
                if j > 0 and not row["valid"][e]:
                    break  # o_{t+j} is the last observation of a truncated episode
                ret += gamma ** j * row["reward"][e]
                risk += cost_gamma ** j * row["risk"][e]
                used += 1
                if row["terminal"][e]:
                    term, coll = True, bool(row["collision"][e])
                    break
            assert float(tr.mask[0]) == 1
            assert float(tr.steps[0]) == used
            assert float(tr.reward[0]) == pytest.approx(ret, rel=1e-5, abs=1e-6)
            assert float(tr.risk[0]) == pytest.approx(risk, rel=1e-5, abs=1e-6)
            assert bool(tr.terminal[0]) == term and bool(tr.collision[0]) == coll
            assert float(tr.next_state[0, 0]) == t + used  # the bootstrap observation's row
            checked += 1
    assert checked > 10


def test_the_rangefinder_ring_is_stored_and_sampled_with_its_row():
    """A buffer that holds the ring (`range_size` > 0, for --range-inputs) returns, for every
    sampled transition, the ring of its own row and of the row it bootstraps from, in grouped
    n-step samples and in virtual samples (which take the ring of their source row, as they take
    its images); one that does not hold it refuses a ring, and one that does refuses none."""
    rows, envs, rays, steps, n = 12, 4, 5, 20, 3
    buf = RealBuffer.create(rows, envs, H, W, S, A, range_size=rays)
    rng = np.random.default_rng(7)
    for t in range(steps):
        ident = 100.0 * t + np.arange(envs)  # the row's identity, in the state and the ring
        buf = buf.add(time=t, frame=jnp.zeros((envs, H, W, 3), jnp.uint8),
                      state=jnp.asarray(np.repeat(ident[:, None], S, 1), jnp.float32),
                      true_state=jnp.zeros((envs, S)), episode_step=jnp.full(envs, t),
                      action=jnp.zeros((envs, A)), reward=jnp.zeros(envs), cost=jnp.zeros(envs),
                      risk=jnp.zeros(envs), regime=jnp.zeros(envs, jnp.int32),
                      collision=jnp.zeros(envs),
                      terminal=jnp.asarray(rng.random(envs) < 0.2, jnp.float32),
                      valid=jnp.ones(envs),
                      ranges=jnp.asarray(ident[:, None] + np.arange(rays) / 10.0, jnp.float32))
    tr = buf.sample(jax.random.PRNGKey(1), 64, groups=2, n_step=n)
    ranges, nxt = np.asarray(tr.ranges), np.asarray(tr.next_ranges)
    assert ranges.shape == nxt.shape == (64, rays)
    np.testing.assert_allclose(ranges, np.asarray(tr.state)[:, :1] + np.arange(rays) / 10.0)
    np.testing.assert_allclose(nxt, np.asarray(tr.next_state)[:, :1] + np.arange(rays) / 10.0)
    assert np.any(np.asarray(tr.steps) > 1)  # some bootstrap rows lie several rows ahead

    now = steps - 1
    vb = VirtualBuffer.create(4, 1, S, A)
    vb = vb.add(row=jnp.array([[now % rows - 3]]), env=jnp.array([[2]]),
                time=jnp.array([[now - 3]]), state=jnp.zeros((1, 1, S)),
                true_state=jnp.zeros((1, 1, S)), action=jnp.zeros((1, 1, A)),
                reward=jnp.zeros((1, 1)), cost=jnp.zeros((1, 1)), risk=jnp.zeros((1, 1)),
                collision=jnp.zeros((1, 1)), next_state=jnp.zeros((1, 1, S)),
                next_true_state=jnp.zeros((1, 1, S)), terminal=jnp.zeros((1, 1)))
    vt = vb.sample(jax.random.PRNGKey(2), 8, buf, now)
    source = 100.0 * (now - 3) + 2
    assert np.all(np.asarray(vt.mask) == 1)  # the source row is still in the ring
    ring = np.broadcast_to(np.arange(rays) / 10.0, (8, rays))
    np.testing.assert_allclose(np.asarray(vt.ranges), source + ring)
    np.testing.assert_allclose(np.asarray(vt.next_ranges), source + 100.0 + ring)

    plain = RealBuffer.create(rows, envs, H, W, S, A)
    assert plain.ranges is None and plain.gather(jnp.array([0]), jnp.array([0]),
                                                 jnp.ones(1)).ranges is None
    row = dict(time=0, frame=jnp.zeros((envs, H, W, 3), jnp.uint8), state=jnp.zeros((envs, S)),
               true_state=jnp.zeros((envs, S)), episode_step=jnp.zeros(envs, jnp.int32),
               action=jnp.zeros((envs, A)), reward=jnp.zeros(envs), cost=jnp.zeros(envs),
               risk=jnp.zeros(envs), regime=jnp.zeros(envs, jnp.int32),
               collision=jnp.zeros(envs), terminal=jnp.zeros(envs), valid=jnp.ones(envs))
    with pytest.raises(ValueError, match="ranges must be given exactly when"):
        plain.add(**row, ranges=jnp.zeros((envs, rays)))
    with pytest.raises(ValueError, match="ranges must be given exactly when"):
        buf.add(**row)


def test_random_shift_is_an_edge_padded_crop_per_sample():
    """DrQ's shift against NumPy: each sample's output is np.pad(edge) of its frames cropped at
    one offset in [0, 2 pad]^2, the same for its three frames; offsets differ across samples."""
    from eirm_jax.networks import random_shift

    pad, b, h, w = 2, 16, 7, 9
    images = np.random.default_rng(0).integers(0, 256, (b, 3, h, w, 3)).astype(np.uint8)
    out = np.asarray(random_shift(jax.random.PRNGKey(3), jnp.asarray(images), pad))
    assert out.shape == images.shape and out.dtype == np.uint8
    offsets = []
    for i in range(b):
        padded = np.pad(images[i], ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
        found = [(oy, ox) for oy in range(2 * pad + 1) for ox in range(2 * pad + 1)
                 if np.array_equal(out[i], padded[:, oy:oy + h, ox:ox + w])]
        assert found, f"sample {i} is no edge-padded crop of its frames"
        offsets.append(found[0])
    assert len(set(offsets)) > 3, offsets
    assert np.array_equal(np.asarray(random_shift(jax.random.PRNGKey(3), jnp.asarray(images), 0)),
                          images)
