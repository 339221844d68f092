"""Several processes, one run (jax.distributed): starting a process of the run, which process
writes, and what a process that dies does to the others.

`connect(config)` starts this process's part of a multi-process run when --coordinator is given:
process 0 hosts JAX's coordination service at HOST:PORT, every process connects to it, and
`jax.devices()` then lists the devices of every process, so the trainer's mesh spans them all
(environments and replay shards stay on the devices that hold them). Without --coordinator the
run is one process and nothing here does anything.

Every process runs the same program: the same chunks, evaluations and orbax checkpoint calls
(each process writes its own shards). Only process 0 (`primary`) prints progress and writes
config.json, metrics.jsonl, eval.jsonl and the plot. A decision that reads a clock
(--time-limit-s) is taken by process 0 and broadcast (`agree`), since the processes' clocks
differ and a process that stops alone would leave the others waiting.

A process that dies must not leave the others waiting in a collective for ever. JAX's
coordination service aborts every process once one stops sending heartbeats (here after twice
--peer-timeout-s), and aborts them at once when process 0, the service's host, dies (JAX's
message: "Terminating process because the JAX distributed service detected fatal errors ...
another task died"). Before that, a watchdog thread in every process gives this run's own
message: each process writes a heartbeat counter into the service's key-value store every
second, and a process that stops with an error posts the error there before it exits. A process
that sees a peer's error, or a peer's counter standing still for --peer-timeout-s, prints which
process and why and ends itself with EXIT_PEER_LOST. A collective whose peer was killed fails at
once, before that timeout: the trainer then waits for the watchdog (`await_lost_peer`) before it
reports the error as this process's own.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import threading
import time
from typing import Optional

EXIT_PEER_LOST = 4
_KEYS = "eirm_jax/"  # the run's keys in the coordination service's key-value store
_ACTIVE: Optional["Processes"] = None  # this process's part of a multi-process run, once started


@dataclasses.dataclass
class Processes:
    """This process's place in the run: index, count, and (several processes) the watchdog."""

    index: int = 0
    count: int = 1
    coordinator: Optional[str] = None
    resume_hint: str = ""
    """Said with every message that ends the run (where the last good checkpoint is)."""
    runs: int = 0
    """Runs started in these processes so far (a resumption may follow a run in the same ones)."""
    wait_s: float = 300.0
    """How long `wait_for_all` waits (--startup-timeout-s)."""
    _watchdog: Optional["_Watchdog"] = None

    @property
    def primary(self) -> bool:
        """Process 0: the one that logs and writes the run's files."""
        return self.index == 0

    @property
    def several(self) -> bool:
        return self.count > 1

    def agree(self, value: int) -> int:
        """Process 0's `value`, on every process (a broadcast; the value itself on one)."""
        if not self.several:
            return value
        import numpy as np
        from jax.experimental import multihost_utils

        return int(multihost_utils.broadcast_one_to_all(np.int32(value)))

    def wait_for_all(self, name: str) -> None:
        """Waits until every process got here (a barrier of the coordination service, which
        waits up to `wait_s`). At their first collective gloo waits only 30 s for the other
        processes (later ones wait as long as it takes), and one process may well compile for
        that much longer than another."""
        if self.several:
            _client().wait_at_barrier(f"{_KEYS}{name}/{self.runs}", int(1000 * self.wait_s))

    def finish(self) -> None:
        """Tells the others this process ended normally (its heartbeats stop on purpose)."""
        if self._watchdog is not None:
            self._watchdog.stop()
            _client().key_value_set(f"{_KEYS}done/{self.index}", "1", allow_overwrite=True)
            self._watchdog = None

    def await_lost_peer(self) -> None:
        """Gives the watchdog its --peer-timeout-s to find a lost peer, for an error of this
        process that a lost peer may have caused: a collective whose peer was killed fails at
        once (gloo: "Connection reset by peer"), before the peer's heartbeat has stood still
        for that long. If a peer is lost, the watchdog ends this process here, with its message
        and EXIT_PEER_LOST; otherwise this returns and the error is this process's own."""
        watchdog = self._watchdog
        if watchdog is not None and watchdog.is_alive():
            watchdog.join(watchdog.timeout_s + 2.5)  # one beat's period and the store's calls

    def abandon(self, message: str, code: int) -> None:
        """Ends this process at once with `message` and exit code `code`, after posting the
        message for the others. No shutdown barrier: a process that waited there would keep
        sending heartbeats while the others wait for it in a collective."""
        sys.stderr.write(f"error: process {self.index} of {self.count}: {message}\n")
        sys.stderr.flush()
        sys.stdout.flush()
        if _ACTIVE is self:  # connected
            try:
                _client().key_value_set(f"{_KEYS}failed/{self.index}",
                                        message.splitlines()[0][:500], allow_overwrite=True)
            except Exception:  # noqa: BLE001 - the service may be gone; JAX tells the others
                pass
        os._exit(code)


def active() -> Optional[Processes]:
    """This process's part of a multi-process run, or None (one process, or not started)."""
    return _ACTIVE


def connect(config) -> Processes:
    """Starts this process's part of the run that `config` describes (--coordinator,
    --num-processes, --process-id); one process when --coordinator is unset. Call it before
    anything asks JAX for a device. Refuses (ValueError) a process whose other flags differ
    from process 0's: their programs would differ, and their collectives would not match."""
    global _ACTIVE
    if config.coordinator is None:
        return Processes()
    me = _ACTIVE
    if me is None:
        me = _initialize(config)
        _ACTIVE = me
    else:  # a further run in the same processes (e.g. a resumption after a run)
        try:
            _client().key_value_delete(f"{_KEYS}done/{me.index}")
        except Exception:  # noqa: BLE001 - never posted
            pass
    me.runs += 1
    me.resume_hint, me.wait_s = "", config.startup_timeout_s
    me._watchdog = _Watchdog(me, config.peer_timeout_s)
    me._watchdog.start()
    _same_flags(me, config)
    return me


def _initialize(config) -> Processes:
    import jax

    # Cross-process collectives on CPU go through gloo (jax 0.10's default; older builds had
    # none). GPUs use NCCL whatever this says.
    if getattr(jax.config, "jax_cpu_collectives_implementation", "gloo") in (None, "", "none"):
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    me = Processes(config.process_id, config.num_processes, config.coordinator)
    # JAX aborts a process whose peers do not all connect within its initialization timeout;
    # this timer says why first
    timer = threading.Timer(config.startup_timeout_s, lambda: me.abandon(
        f"not every one of the {me.count} processes connected to the coordination service at "
        f"{me.coordinator} within --startup-timeout-s={config.startup_timeout_s:g} (start every "
        "process with the same --coordinator and --num-processes and its own --process-id)",
        EXIT_PEER_LOST))
    timer.daemon = True
    timer.start()
    try:
        jax.distributed.initialize(
            coordinator_address=config.coordinator, num_processes=config.num_processes,
            process_id=config.process_id,
            initialization_timeout=int(config.startup_timeout_s) + 30,
            heartbeat_timeout_seconds=int(2 * config.peer_timeout_s) + 1)
    finally:
        timer.cancel()
    return me


# flags that may differ between the processes of one run
_OWN_FLAGS = ("process_id",)


def _same_flags(me: Processes, config) -> None:
    import json

    mine = {k: v for k, v in json.loads(config.to_json()).items() if k not in _OWN_FLAGS}
    key = f"{_KEYS}flags/{me.runs}"
    if me.primary:
        _client().key_value_set(key, json.dumps(mine), allow_overwrite=True)
        return
    theirs = json.loads(_client().blocking_key_value_get(key, int(1000 * config.startup_timeout_s)))
    diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
    if diff:
        raise ValueError(f"--process-id={me.index}: this process's flags differ from process "
                         f"0's in {diff}; start every process with the same flags")


def _client():
    # JAX has no public handle on its coordination service's key-value store; orbax reads the
    # same object for its barriers
    from jax._src import distributed

    return distributed.global_state.client


class _Watchdog(threading.Thread):
    """Heartbeats into the key-value store every second; ends this process when a peer posted
    an error or its heartbeat stood still for `timeout_s`."""

    def __init__(self, me: Processes, timeout_s: float):
        super().__init__(name="eirm-watchdog", daemon=True)
        self.me, self.timeout_s = me, timeout_s
        self._stopped = threading.Event()

    def stop(self) -> None:
        self._stopped.set()
        self.join()

    def run(self) -> None:
        me, client = self.me, _client()
        peers = [j for j in range(me.count) if j != me.index]
        heard = {j: (None, time.monotonic()) for j in peers}  # last heartbeat, when it changed
        beat = 0
        while not self._stopped.is_set():
            try:
                client.key_value_set(f"{_KEYS}beat/{me.index}", str(beat), allow_overwrite=True)
                beats = _by_process(client.key_value_dir_get(f"{_KEYS}beat/"))
                failed = _by_process(client.key_value_dir_get(f"{_KEYS}failed/"))
                done = _by_process(client.key_value_dir_get(f"{_KEYS}done/"))
            except Exception as e:  # noqa: BLE001 - any failure of the service ends the run
                if self._stopped.is_set():
                    return
                self._end(f"lost the coordination service at {me.coordinator} "
                          f"({type(e).__name__}): process 0, its host, has probably died")
                return
            beat += 1
            now = time.monotonic()
            for j in peers:
                if j in failed:
                    self._end(f"process {j} failed: {failed[j]}")
                    return
                if j in done:  # ended its run normally; its heartbeats resume with its next
                    heard[j] = (beats.get(j), now)
                    continue
                if beats.get(j) != heard[j][0]:
                    heard[j] = (beats.get(j), now)
                elif now - heard[j][1] > self.timeout_s:
                    self._end(f"process {j} has sent no heartbeat for {now - heard[j][1]:.0f} s "
                              "(--peer-timeout-s): it was killed, crashed or lost its network")
                    return
            self._stopped.wait(1.0)

    def _end(self, reason: str) -> None:
        hint = f"; {self.me.resume_hint}" if self.me.resume_hint else ""
        self.me.abandon(f"{reason}; ending this process so that the whole run stops{hint}",
                        EXIT_PEER_LOST)


def _by_process(entries) -> dict[int, str]:
    return {int(key.rstrip("/").rsplit("/", 1)[-1]): value for key, value in entries}
