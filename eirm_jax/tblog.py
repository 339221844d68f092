"""TensorBoard event files beside metrics.jsonl (`--tensorboard`, on by default), written with
tensorboardX (a maintained writer library; no TensorFlow needed).

Layout: <out>/tensorboard/seed_<s>/events.out.tfevents.*, one writer per seed, so that
`tensorboard --logdir runs/` lists every run and seed. Every numeric field of a training row is
a scalar under the name metrics.jsonl uses (`success_rate`, `loss_critic`, ...); evaluation rows
go under `eval/<noise level>/<name>` (`eval/<scene>/<noise level>/<name>` for a run trained on
several scenes). A resumed run purges the events logged after its
checkpoint, as metrics.jsonl drops those rows.
"""

from __future__ import annotations

import math
import pathlib

SKIP = ("step", "seed", "noise", "scene", "algo")


class TensorBoardLog:
    def __init__(self, out: pathlib.Path, seeds, purge_step: int | None = None):
        try:
            from tensorboardX import SummaryWriter
        except ImportError:  # a dependency of the package, but a bare environment may lack it
            raise ValueError("--tensorboard needs tensorboardX (pip install tensorboardX); "
                             "pass --no-tensorboard to train without TensorBoard events") from None

        self.writers = {s: SummaryWriter(str(pathlib.Path(out) / "tensorboard" / f"seed_{s}"),
                                         purge_step=purge_step, flush_secs=30)
                        for s in seeds}

    def rows(self, rows: list[dict], prefix: str = "") -> None:
        for r in rows:
            w = self.writers[r["seed"]]
            tag_prefix = prefix.format(**r)
            for k, v in r.items():
                if k in SKIP or isinstance(v, bool) or not isinstance(v, (int, float)):
                    continue
                if math.isfinite(v):
                    w.add_scalar(tag_prefix + k, v, r["step"])

    def evaluation(self, rows: list[dict]) -> None:
        several = len({r.get("scene") for r in rows}) > 1  # a run trained on several scenes
        self.rows(rows, "eval/{scene}/{noise}/" if several else "eval/{noise}/")

    def close(self) -> None:
        for w in self.writers.values():
            w.close()


def read_scalars(directory: str | pathlib.Path) -> dict[str, list[tuple[int, float]]]:
    """{tag: [(step, value), ...]} of every event file under `directory` (a reader for tests and
    notebooks: TFRecord framing, tensorboardX's Event protos; no TensorBoard install needed)."""
    import struct

    from tensorboardX.proto import event_pb2

    out: dict[str, list[tuple[int, float]]] = {}
    for f in sorted(pathlib.Path(directory).rglob("events.out.tfevents.*")):
        data = f.read_bytes()
        pos = 0
        while pos + 12 <= len(data):
            (length,) = struct.unpack("<Q", data[pos:pos + 8])
            record = data[pos + 12:pos + 12 + length]
            pos += 12 + length + 4  # length, its crc, the record, its crc
            event = event_pb2.Event.FromString(record)
            for v in event.summary.value:
                out.setdefault(v.tag, []).append((event.step, v.simple_value))
    return out


__all__ = ["TensorBoardLog", "read_scalars"]
