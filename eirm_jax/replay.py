"""Replay buffers that live on the device as pytrees of fixed-size arrays; sampling runs in jit.

Real buffer. A time-major ring of rows, one row per vectorised env step, one column per env.
Row k holds what was known when the agent acted at observation o_k: the *newest* frame of o_k
(each frame is stored once, not three times), the noisy and true low-dimensional state, how many
steps o_k is into its episode, the action a_k, and the outcome of that action: reward, cost,
collision and whether o_{k+1} is terminal. The stacked images of o_k and o_{k+1} are rebuilt at
sampling time from rows k-2 .. k+1, repeating the first frame of an episode as the env does.
A row becomes sampleable once row k+1 exists; a transition across an episode boundary (the
auto-reset call, see envs.wrappers) is stored with valid = 0 and weighs nothing.

n-step returns. `sample(..., n_step=n, gamma=g, cost_gamma=gc)` returns transitions that run
up to n real steps ahead: `reward` is the discounted sum r_k + g r_{k+1} + ... over the steps
used, `risk` the same sum of the stored per-step constraint signal under gc, `steps` how many
steps were used (fewer than n where the episode ended or was cut off earlier) and `next_*` the
observation the target bootstraps from, o_{k+steps}. A terminal step (success, collision) ends
the sum with `terminal` = 1; a truncation ends it at the truncated episode's last observation,
which is bootstrapped from.

Virtual buffer. Synthetic transitions (eq. 18) keep their own low-dimensional states and point at
the real row they branched from for their images; one whose source row has since been
overwritten is masked out.

All sampled batches carry a 0/1 `mask`; losses are mask-weighted means.

Grouped sampling. The envs are split into G contiguous groups and a batch of B transitions is
drawn as G x (B / G): sample (g, j) comes from an env of group g. Gathers are `vmap`ped over the
group axis, so when the env axis is sharded over D devices (D dividing G) every gather reads only
its own device's memory, and the sampled batch is sharded the same way: the program is written
once, means the same on any number of devices, and communicates only to average gradients. The
virtual buffer is laid out by the same groups, (G, V / G).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transitions:
    """A batch of transitions (leading axis B)."""

    image: jax.Array  # uint8 (B, 3, H, W, 3)
    state: jax.Array  # (B, S) noisy
    true_state: jax.Array  # (B, S)
    action: jax.Array  # (B, A)
    reward: jax.Array  # (B,)
    cost: jax.Array  # (B,) env cost c (real) or predicted cost probability (virtual)
    risk: jax.Array  # (B,) the constraint signal (n-step discounted sum for real samples)
    regime: jax.Array  # int32 (B,) noise regime of the sample's episode
    collision: jax.Array  # (B,) the (last) step used ended in a collision
    steps: jax.Array  # (B,) real steps the sample spans (1 for virtual ones)
    next_image: jax.Array  # uint8 (B, 3, H, W, 3)
    next_state: jax.Array  # (B, S)
    next_true_state: jax.Array  # (B, S)
    terminal: jax.Array  # (B,) 1: no bootstrap (success or collision)
    mask: jax.Array  # (B,) 1: a real, usable sample
    virtual: jax.Array  # (B,) 1 for synthetic transitions
    next_latent: Optional[jax.Array] = None  # (B, L) the model's next visual latent (the
    # synthetic samples of a latent-predicting model; zeros for real ones), else None
    ranges: Optional[jax.Array] = None  # (B, R) the rangefinder ring at o_k, where the agent
    # reads it (TrainConfig.range_inputs), else None
    next_ranges: Optional[jax.Array] = None  # (B, R) the ring at the bootstrap observation


@struct.dataclass
class RealBuffer:
    frames: jax.Array  # uint8 (T, E, H, W, 3)
    state: jax.Array  # (T, E, S)
    true_state: jax.Array  # (T, E, S)
    episode_step: jax.Array  # int32 (T, E)
    action: jax.Array  # (T, E, A)
    reward: jax.Array  # (T, E)
    cost: jax.Array  # (T, E)
    risk: jax.Array  # (T, E) the algorithm's per-step constraint signal of the executed action
    regime: jax.Array  # int32 (T, E) noise regime of the row's episode (envs.noise.REGIMES)
    collision: jax.Array  # (T, E)
    terminal: jax.Array  # (T, E)
    valid: jax.Array  # (T, E)
    time: jax.Array  # int32 (T,) iteration that wrote the row
    cursor: jax.Array  # int32 (), next row to write
    count: jax.Array  # int32 (), rows written so far
    ranges: Optional[jax.Array] = None  # (T, E, R) the rangefinder ring, where the agent reads
    # it (TrainConfig.range_inputs), else None

    @classmethod
    def create(cls, rows: int, envs: int, height: int, width: int, state_size: int,
               action_size: int, range_size: int = 0) -> "RealBuffer":
        """`range_size` > 0: the rows also hold the rangefinder ring of that many rays."""
        if rows < 4:
            raise ValueError(f"a replay buffer of {rows} rows per env is too small; allowed: "
                             "at least 4 (the trainer asks for 8 + n_step)")
        z = lambda *s: jnp.zeros((rows, envs) + s, jnp.float32)  # noqa: E731
        return cls(frames=jnp.zeros((rows, envs, height, width, 3), jnp.uint8),
                   state=z(state_size), true_state=z(state_size),
                   episode_step=jnp.zeros((rows, envs), jnp.int32), action=z(action_size),
                   reward=z(), cost=z(), risk=z(),
                   regime=jnp.zeros((rows, envs), jnp.int32), collision=z(), terminal=z(),
                   valid=z(),
                   time=jnp.full((rows,), -(2 ** 30), jnp.int32), cursor=jnp.int32(0),
                   count=jnp.int32(0), ranges=z(range_size) if range_size else None)

    @property
    def rows(self) -> int:
        return self.frames.shape[0]

    def add(self, time, frame, state, true_state, episode_step, action, reward, cost, risk,
            regime, collision, terminal, valid, ranges=None) -> "RealBuffer":
        """Writes one row (every leaf has a leading env axis); `ranges` where the buffer holds
        them."""
        if (ranges is None) != (self.ranges is None):
            raise ValueError("RealBuffer.add: ranges must be given exactly when the buffer holds "
                             "them (created with range_size > 0)")
        c = self.cursor
        up = lambda buf, x: buf.at[c].set(x.astype(buf.dtype))  # noqa: E731
        return self.replace(
            frames=up(self.frames, frame), state=up(self.state, state),
            true_state=up(self.true_state, true_state),
            episode_step=up(self.episode_step, episode_step), action=up(self.action, action),
            reward=up(self.reward, reward), cost=up(self.cost, cost), risk=up(self.risk, risk),
            regime=up(self.regime, regime), collision=up(self.collision, collision),
            terminal=up(self.terminal, terminal),
            valid=up(self.valid, valid), time=self.time.at[c].set(time),
            cursor=(c + 1) % self.rows, count=self.count + 1,
            ranges=None if ranges is None else up(self.ranges, ranges))

    def max_age(self) -> jax.Array:
        """Oldest sampleable row age: rows k-2 .. k+1 must all still be in the ring."""
        return jnp.minimum(self.count - 1, self.rows - 3)

    def _frame_rows(self, row, episode_step):
        """(B, 3) ring rows of the frames of the observation at `row`: row-2, row-1, row,
        clamped to the episode."""
        return jnp.stack([row - jnp.minimum(2, episode_step), row - jnp.minimum(1, episode_step),
                          row], -1) % self.rows

    def _stack(self, row, env, episode_step):
        """Frames of the observation at `row`: rows row-2, row-1, row clamped to the episode."""
        # materialise the (B, 3) frame indices: they come from the episode-step and n-step
        # gathers, which XLA would otherwise fuse into the per-pixel frame gather and recompute
        # for every pixel (experiments/bench_augment.py)
        idx, env = jax.lax.optimization_barrier((self._frame_rows(row, episode_step), env))
        return self.frames[idx, env[:, None]]  # (B, 3, H, W, 3)

    def gather(self, row, env, mask, n_step: int = 1, gamma: float = 1.0,
               cost_gamma: float = 1.0) -> Transitions:
        """Transitions from rows `row` of envs `env`, spanning up to `n_step` steps (module doc);
        rows row .. row + n_step must have been written."""
        t = self.rows
        ep = self.episode_step[row, env]
        alive = jnp.ones_like(mask)
        ret = risk = steps = terminal = collision = jnp.zeros_like(mask)
        for j in range(n_step):
            r = (row + j) % t
            # row k itself counts if it is valid (that is the mask); a later row that is not
            # valid holds the last observation of an episode that ended before it
            use = alive if j == 0 else alive * self.valid[r, env]
            ret = ret + use * gamma ** j * self.reward[r, env]
            risk = risk + use * cost_gamma ** j * self.risk[r, env]
            steps = steps + use
            terminal = jnp.maximum(terminal, use * self.terminal[r, env])
            collision = jnp.maximum(collision, use * self.collision[r, env])
            alive = use * (1.0 - self.terminal[r, env])
        n = steps.astype(jnp.int32)
        nxt = (row + n) % t
        return Transitions(
            image=self._stack(row, env, ep), state=self.state[row, env],
            true_state=self.true_state[row, env], action=self.action[row, env],
            reward=ret, cost=self.cost[row, env], risk=risk, regime=self.regime[row, env],
            collision=collision, steps=steps,
            next_image=self._stack(nxt, env, ep + n), next_state=self.state[nxt, env],
            next_true_state=self.true_state[nxt, env], terminal=terminal,
            mask=mask * self.valid[row, env], virtual=jnp.zeros_like(mask),
            ranges=None if self.ranges is None else self.ranges[row, env],
            next_ranges=None if self.ranges is None else self.ranges[nxt, env])

    def group_axes(self) -> "RealBuffer":
        """vmap axes of a `grouped` view: the group axis of per-env leaves, none elsewhere."""
        return self.replace(**{f.name: (1 if f.name in PER_ENV_FIELDS
                                        and getattr(self, f.name) is not None else None)
                               for f in dataclasses.fields(self)})

    def grouped(self, groups: int) -> "RealBuffer":
        """A view whose (T, E, ...) leaves are (T, G, E / G, ...)."""
        t, e = self.frames.shape[:2]
        split = lambda x: x.reshape((t, groups, e // groups) + x.shape[2:])  # noqa: E731
        return self.replace(**{f: split(getattr(self, f)) for f in PER_ENV_FIELDS
                               if getattr(self, f) is not None})

    def sample_index(self, rng, groups: int, per_group: int, min_age: int = 1):
        """(row, env-within-group, mask), each (G, per_group), uniform over the rows that have
        `min_age` newer rows after them (an n-step sample needs n)."""
        k_age, k_env = jax.random.split(rng)
        top = self.max_age()
        shape = (groups, per_group)
        age = jax.random.randint(k_age, shape, min_age, jnp.maximum(top, min_age) + 1)
        row = (self.cursor - 1 - age) % self.rows
        env = jax.random.randint(k_env, shape, 0, self.frames.shape[1] // groups)
        mask = jnp.where(top >= min_age, 1.0, 0.0) * jnp.ones(shape)
        # materialise the indices: otherwise XLA fuses the random-bit generator into the frame
        # gather that reads them and recomputes it for every pixel (on an H100 that fusion, with
        # the random shift's, was 21 % of an update; BENCHMARKS.md, session 6)
        row, env = jax.lax.optimization_barrier((row, env))
        return row, env, mask

    def sample(self, rng, size: int, groups: int, n_step: int = 1, gamma: float = 1.0,
               cost_gamma: float = 1.0) -> Transitions:
        """`size` transitions as G groups of size / G; leading axis `size`, group-major."""
        if self.rows < n_step + 4:
            raise ValueError(f"a buffer of {self.rows} rows per env cannot hold {n_step}-step "
                             "samples; raise buffer_size or lower n_step")
        idx = self.sample_index(rng, groups, size // groups, min_age=n_step)
        return self.gather_grouped(groups, *idx, n_step=n_step, gamma=gamma,
                                   cost_gamma=cost_gamma)

    def gather_grouped(self, groups: int, row, env, mask, n_step: int = 1, gamma: float = 1.0,
                       cost_gamma: float = 1.0) -> Transitions:
        """Gathers (G, n) indices group by group and flattens to (G * n,)."""
        view = self.grouped(groups)
        gather = lambda b, r, e, m: b.gather(r, e, m, n_step, gamma, cost_gamma)  # noqa: E731
        out = jax.vmap(gather, in_axes=(self.group_axes(), 0, 0, 0))(view, row, env, mask)
        return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), out)


# RealBuffer leaves with an env axis (axis 1); `time`, `cursor` and `count` have none.
PER_ENV_FIELDS = ("frames", "state", "true_state", "episode_step", "action", "reward", "cost",
                  "risk", "regime", "collision", "terminal", "valid", "ranges")


@struct.dataclass
class VirtualBuffer:
    """Synthetic transitions laid out as (G, V / G): group g holds those branched from env group
    g's real transitions, and `env` is the env's index within its group."""

    row: jax.Array  # int32 (G, n) source real row (for the images)
    env: jax.Array  # int32 (G, n) source env within the group
    time: jax.Array  # int32 (G, n) iteration that wrote the source row
    state: jax.Array  # (G, n, S)
    true_state: jax.Array  # (G, n, S) (model_target="true": the predicted true state)
    action: jax.Array  # (G, n, A)
    reward: jax.Array  # (G, n)
    cost: jax.Array  # (G, n) predicted cost probability
    risk: jax.Array  # (G, n) the constraint signal of the synthetic step
    collision: jax.Array  # (G, n)
    next_state: jax.Array  # (G, n, S)
    next_true_state: jax.Array  # (G, n, S)
    terminal: jax.Array  # (G, n)
    cursor: jax.Array  # int32 (), shared by the groups
    count: jax.Array
    next_latent: Optional[jax.Array] = None  # (G, n, L) the model's predicted next visual
    # latent (a latent-predicting model, `EnsembleWorldModel.predict_latent`), else None

    @classmethod
    def create(cls, size: int, groups: int, state_size: int, action_size: int,
               latent_size: int = 0) -> "VirtualBuffer":
        """`latent_size` > 0: the transitions also hold a predicted next latent."""
        n = max(size // groups, 1)
        z = lambda *s: jnp.zeros((groups, n) + s, jnp.float32)  # noqa: E731
        i = jnp.zeros((groups, n), jnp.int32)
        return cls(row=i, env=i, time=i, state=z(state_size), true_state=z(state_size),
                   action=z(action_size), reward=z(), cost=z(), risk=z(), collision=z(),
                   next_state=z(state_size), next_true_state=z(state_size), terminal=z(),
                   cursor=jnp.int32(0), count=jnp.int32(0),
                   next_latent=z(latent_size) if latent_size else None)

    @property
    def per_group(self) -> int:
        return self.row.shape[1]

    def add(self, **batch) -> "VirtualBuffer":
        """Writes a grouped batch (every leaf (G, n, ...), n <= V / G) at the cursor, wrapping."""
        n = batch["row"].shape[1]
        idx = (self.cursor + jnp.arange(n)) % self.per_group
        new = {k: getattr(self, k).at[:, idx].set(v.astype(getattr(self, k).dtype))
               for k, v in batch.items()}
        return self.replace(**new, cursor=(self.cursor + n) % self.per_group,
                            count=self.count + n)

    def sample(self, rng, size: int, real: RealBuffer, now) -> Transitions:
        """`size` transitions, size / G per group, images from the (grouped) real buffer."""
        groups = self.row.shape[0]
        per = size // groups
        filled = jnp.minimum(self.count, self.per_group)
        i = jax.random.randint(rng, (groups, per), 0, jnp.maximum(filled, 1))
        real_view = real.grouped(groups)

        def one_group(vb, rb, i):
            row, env = vb.row[i], vb.env[i]
            # the source row still holds the frames this transition was made from
            fresh = (now - vb.time[i] <= rb.rows - 4) & (rb.time[row] == vb.time[i])
            mask = jnp.where(filled > 0, 1.0, 0.0) * fresh.astype(jnp.float32)
            ep = rb.episode_step[row, env]
            nxt = (row + 1) % rb.rows
            return Transitions(
                image=rb._stack(row, env, ep), state=vb.state[i], true_state=vb.true_state[i],
                action=vb.action[i], reward=vb.reward[i], cost=vb.cost[i], risk=vb.risk[i],
                regime=rb.regime[row, env],
                collision=vb.collision[i], steps=jnp.ones(i.shape),
                next_image=rb._stack(nxt, env, ep + 1),
                next_state=vb.next_state[i], next_true_state=vb.next_true_state[i],
                terminal=vb.terminal[i], mask=mask, virtual=jnp.ones(i.shape),
                next_latent=None if vb.next_latent is None else vb.next_latent[i],
                # the rangefinder, as the images, of the real rows the transition branched from
                ranges=None if rb.ranges is None else rb.ranges[row, env],
                next_ranges=None if rb.ranges is None else rb.ranges[nxt, env])

        vaxes = self.replace(**{f.name: (None if f.name in ("cursor", "count") else 0)
                                for f in dataclasses.fields(self)})
        out = jax.vmap(one_group, in_axes=(vaxes, real.group_axes(), 0))(self, real_view, i)
        return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), out)


def concat(a: Transitions, b: Transitions) -> Transitions:
    return jax.tree.map(lambda x, y: jnp.concatenate([x, y], 0), a, b)
