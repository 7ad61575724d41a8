"""The cost of one iteration's TensorBoard event: hapg's own encoding against tensorboardX's
protocol buffer classes, which hapg used before, side by side.

Run (from the repository root)::

    python benchmarks/bench_logger.py

Each way writes an event of 25 scalars (an iteration's keys) to a file in a temporary folder,
with the record framing and CRCs of hapg's writer, in alternated blocks of 1,000 events; it
prints the median time an event of each way and their ratio. tensorboardX must be installed
(it is in the test extras).

Then it times what the run's logger does every 5 seconds (``Logger.write_pending``): a queue of
200 rows of those 25 keys written to progress.csv and TensorBoard at once, ten times after a
first write (the CSV header's), and prints the median time a row.
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

from hapg.logger import Logger, _TensorBoard

sys.modules.setdefault("torch", None)  # type: ignore[arg-type]  # tensorboardX without PyTorch
from tensorboardX.proto.event_pb2 import Event  # noqa: E402
from tensorboardX.proto.summary_pb2 import Summary  # noqa: E402

KEYS = [f"train/k{i}" for i in range(14)] + [f"rollout/r{i}" for i in range(6)]
KEYS += [f"time/t{i}" for i in range(5)]


def with_protobuf(writer: _TensorBoard, step: int, scalars: dict[str, float]) -> None:
    """What hapg's writer did before it encoded events itself."""
    values = [Summary.Value(tag=k, simple_value=float(v)) for k, v in scalars.items()]
    event = Event(wall_time=time.time(), step=step, summary=Summary(value=values))
    writer._write(event.SerializeToString())


def main() -> None:
    writer = _TensorBoard(Path(tempfile.mkdtemp()))
    ways = {
        "hapg's encoding": writer.add_scalars,
        "tensorboardX's classes": lambda step, scalars: with_protobuf(writer, step, scalars),
    }
    times: dict[str, list[float]] = {name: [] for name in ways}
    step = 0
    for _ in range(10):
        for name in ways:
            for _ in range(1000):
                step += 1
                scalars = {k: step * 0.37 + j for j, k in enumerate(KEYS)}
                started = time.perf_counter()
                ways[name](step, scalars)
                times[name].append(time.perf_counter() - started)
    writer.close()
    medians = {name: statistics.median(t) for name, t in times.items()}
    for name, m in medians.items():
        print(f"{name}: {1e6 * m:.1f} µs an event of {len(KEYS)} scalars (median of 10,000)")
    ratio = medians["tensorboardX's classes"] / medians["hapg's encoding"]
    print(f"ratio: {ratio:.2f}")
    print(f"a queue of 200 rows, written at once: {1e6 * queued_row_seconds():.1f} µs a row "
          "(median of 10)")  # fmt: skip


def queued_row_seconds(rows: int = 200) -> float:
    """The time a row of :meth:`Logger.write_pending` writing ``rows`` queued rows."""
    with tempfile.TemporaryDirectory() as folder:
        logger = Logger(Path(folder), verbose=0)
        times = []
        for block in range(11):
            for i in range(rows):
                for j, key in enumerate(KEYS):
                    logger.record(key, (block * rows + i) * 0.37 + j)
                logger.dump(block * rows + i + 1)  # queued: a block takes far less than 5 s
            started = time.perf_counter()
            logger.write_pending()
            if block > 0:  # the first write has the header, and opens the file's pages
                times.append((time.perf_counter() - started) / rows)
        logger.close()
    return statistics.median(times)


if __name__ == "__main__":
    main()
