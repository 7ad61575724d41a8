"""A small logger with stable-baselines3's namespaced keys, written to stdout, CSV and TensorBoard.

Keys are recorded for one iteration, then :meth:`Logger.dump` writes them all at once. There is
no global state: each run owns its logger.
"""

from __future__ import annotations

import csv
import os
import socket
import struct
import sys
import time
from pathlib import Path
from typing import Any, BinaryIO, TextIO

from hapg import _core

TENSORBOARD_FLUSH_SECONDS = 5.0


class Logger:
    """Fans each iteration's values out to the enabled outputs.

    ``folder``: where progress.csv (and TensorBoard events, when a writer is installed) go;
    None logs to stdout only. ``verbose``: 1 prints a table per iteration, 0 prints nothing.
    ``keep_rows``: on resume, the number of progress.csv rows to keep (later rows belonged to
    iterations that the checkpoint does not include, and will be written again). Without it,
    or with 0, an existing progress.csv is started afresh.
    """

    def __init__(
        self,
        folder: Path | None,
        verbose: int = 1,
        keep_rows: int | None = None,
        write: Any = None,
    ) -> None:
        self.verbose = verbose
        self.values: dict[str, Any] = {}
        self.rows_written = 0
        self._write = write or (lambda text: print(text, file=sys.stdout))
        self._csv_file: TextIO | None = None
        self._csv: csv.DictWriter[str] | None = None
        self._csv_keys: list[str] | None = None
        self._tensorboard: _TensorBoard | None = None
        self._tensorboard_flushed = 0.0
        self._tensorboard_pending: list[tuple[int, dict[str, float]]] = []
        if folder is None:
            return
        path = folder / "progress.csv"
        lines = path.read_text().splitlines(keepends=True) if path.exists() else []
        self.rows_written = max(0, min(keep_rows or 0, len(lines) - 1))
        if keep_rows and self.rows_written < keep_rows:
            self._write(
                f"hapg: {path} holds {self.rows_written} rows, but the checkpoint was saved "
                f"after {keep_rows}; the rows it lacks are lost, and the log goes on from here"
            )
        if self.rows_written:
            self._csv_keys = lines[0].rstrip("\n").split(",")
            kept = lines[: self.rows_written + 1]  # header + kept rows
        else:
            kept = []  # a log of its own: the first dump writes the header
        if len(kept) < len(lines):
            # Replaced whole (a temp file, then a rename), so that a stop in between never
            # leaves a log with neither its old rows nor its new ones.
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_text("".join(kept))
            tmp.replace(path)
        self._csv_file = path.open("a", newline="")
        self._tensorboard = _tensorboard_writer(folder)

    def record(self, key: str, value: Any) -> None:
        """Set ``key`` for the current iteration."""
        self.values[key] = value

    def dump(self, step: int, show: bool = True) -> None:
        """Write the current iteration's values everywhere (the table only if ``show``), then
        clear them."""
        if self.verbose and show:
            self._write(format_table(self.values))
        if self._csv_file is not None:
            if self._csv is None:
                if self._csv_keys is None:
                    self._csv_keys = list(self.values)
                    self._csv = csv.DictWriter(self._csv_file, fieldnames=self._csv_keys)
                    self._csv.writeheader()
                else:
                    self._csv = csv.DictWriter(self._csv_file, fieldnames=self._csv_keys)
            self._csv.writerow({k: self.values.get(k, "") for k in self._csv_keys or []})
            self._csv_file.flush()
            self.rows_written += 1
        if self._tensorboard is not None:
            scalars = {k: v for k, v in self.values.items() if isinstance(v, (int, float))}
            self._tensorboard_pending.append((step, scalars))
            if len(self._tensorboard_pending) > 1:  # nobody wrote the last one: no idle core
                self.write_pending()
        self.values = {}

    def write_pending(self) -> None:
        """Write the TensorBoard events that :meth:`dump` queued.

        A dump queues its own events and writes any older ones: writing costs a fraction of a
        millisecond per iteration (see :class:`_TensorBoard`), and the training loop calls this
        while the sampler waits for its last worker, when a core is idle. With fewer than two
        workers that moment never comes, and each dump writes the iteration before it.
        :meth:`close` writes what is left.
        """
        if self._tensorboard is None:
            return
        for step, scalars in self._tensorboard_pending:
            self._tensorboard.add_scalars(step, scalars)
        self._tensorboard_pending = []
        # Handed to the OS every few seconds, as fresh as TensorBoard's own reload interval.
        if time.monotonic() - self._tensorboard_flushed > TENSORBOARD_FLUSH_SECONDS:
            self._tensorboard.flush()
            self._tensorboard_flushed = time.monotonic()

    def close(self) -> None:
        """Close the files."""
        if self._csv_file is not None:
            self._csv_file.close()
            self._csv_file = None
        if self._tensorboard is not None:
            self.write_pending()
            self._tensorboard.close()
            self._tensorboard = None


def format_table(values: dict[str, Any]) -> str:
    """stable-baselines3's table: keys grouped by namespace, values right of a bar."""
    rows: list[tuple[str, str]] = []
    last_group = None
    shown = {k: v for k, v in values.items() if v is not None}  # None: not measured this time
    for key in sorted(shown, key=lambda k: (k.split("/")[0], k)):
        group, _, name = key.partition("/")
        if group != last_group:
            rows.append((f"{group}/", ""))
            last_group = group
        rows.append((f"   {name}", _format_value(shown[key])))
    key_width = max(len(k) for k, _ in rows)
    value_width = max(len(v) for _, v in rows)
    line = "-" * (key_width + value_width + 7)
    body = [f"| {k:<{key_width}} | {v:<{value_width}} |" for k, v in rows]
    return "\n".join([line, *body, line])


def _format_value(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:<8.3g}"
    return str(value)


class _TensorBoard:
    """A TensorBoard event file in ``folder``, written by hapg on the calling thread.

    An event file is a TFRecord file of Event protocol buffers: each record is its length
    (u64, little-endian), the masked CRC-32C of those 8 bytes, the Event, and the Event's
    masked CRC-32C. The first event names the format (``brain.Event:2``). An iteration's scalars
    go into one event, a Summary with a value per key, as TensorFlow's merged summaries are
    written; TensorBoard reads each value by its tag, as from an event of its own.

    Why not tensorboardX's SummaryWriter: it hands each event through a queue to a writer
    thread, which computes the CRCs in Python while it holds the GIL (65 µs for an event of 424
    bytes: ``python -c "import timeit; from tensorboardX.crc32c import crc32c; d = bytes(424);
    print(timeit.timeit(lambda: crc32c(d), number=1000))"``, in ms), so the run's own thread
    waits for it at its next core call. Reacher STORM-PG with ``workers=0`` spent 14.0 % of its
    time outside env stepping with that writer (at 22be61b) and 12.6 % with this one, and
    12.8 % with no TensorBoard at all: medians of three alternated runs of ``python
    benchmarks/profile_iteration.py Reacher-v5 stormpg --step-scale 0.01 --probes 100000``
    (``--no-tensorboard`` for the last). Here the CRCs are the core's, and one event
    of 14 scalars takes 27 µs: ``python -c "import pathlib, tempfile, time; from hapg.logger
    import _tensorboard_writer; w = _tensorboard_writer(pathlib.Path(tempfile.mkdtemp())); s =
    {f'k{i}': 1.0 for i in range(14)}; t = time.perf_counter(); [w.add_scalars(i, s) for i in
    range(300)]; w.close(); print((time.perf_counter() - t) / 300)"``.
    """

    def __init__(self, folder: Path, event: Any, summary: Any) -> None:
        self.event, self.summary = event, summary
        folder.mkdir(parents=True, exist_ok=True)
        # TensorBoard reads every file with "tfevents" in its name, in name order.
        name = f"events.out.tfevents.{int(time.time()):010d}.{socket.gethostname()}.{os.getpid()}"
        self.file: BinaryIO = (folder / name).open("ab")
        if self.file.tell() == 0:
            self._write(event(wall_time=time.time(), file_version="brain.Event:2"))

    def add_scalars(self, step: int, scalars: dict[str, float]) -> None:
        """One event at ``step`` with every scalar of ``scalars``."""
        if not scalars:
            return
        values = [self.summary.Value(tag=k, simple_value=float(v)) for k, v in scalars.items()]
        self._write(
            self.event(wall_time=time.time(), step=step, summary=self.summary(value=values))
        )

    def _write(self, event: Any) -> None:
        data = event.SerializeToString()
        length = struct.pack("<Q", len(data))
        self.file.write(
            length
            + struct.pack("<I", _core.masked_crc32c(length))
            + data
            + struct.pack("<I", _core.masked_crc32c(data))
        )

    def flush(self) -> None:
        """Hand what is written to the OS."""
        self.file.flush()

    def close(self) -> None:
        """Flush and close the file."""
        self.file.close()


def _import_tensorboardx_protos() -> tuple[Any, Any]:
    """tensorboardX's Event and Summary messages, imported without importing PyTorch.

    Where PyTorch is installed, tensorboardX imports it with itself only to name torch.Tensor
    in type hints (tensorboardX/writer.py); hapg logs floats. That import took 2.2 of the 2.2 s
    that ``python -X importtime -c "import tensorboardX"`` reported here, a start-up cost of
    every run. Unless PyTorch is loaded already, ``import torch`` fails for the length of this
    import (a None in sys.modules is how Python marks a module as unimportable); tensorboardX
    then falls back to numpy, and a later ``import torch`` works as usual.
    """
    hide = "torch" not in sys.modules
    if hide:
        sys.modules["torch"] = None  # type: ignore[assignment]
    try:
        from tensorboardX.proto.event_pb2 import Event
        from tensorboardX.proto.summary_pb2 import Summary
    finally:
        if hide and "torch" in sys.modules and sys.modules["torch"] is None:
            del sys.modules["torch"]
    return Event, Summary


def _tensorboard_writer(folder: Path) -> _TensorBoard | None:
    """An event file in ``folder``/tensorboard if tensorboardX or TensorBoard is installed (for
    the protocol buffers' classes); else None."""
    import importlib
    import importlib.util

    if importlib.util.find_spec("tensorboardX") is None and (
        importlib.util.find_spec("tensorboard") is None
    ):
        return None
    try:
        event, summary = _import_tensorboardx_protos()
    except ImportError:
        try:
            event = importlib.import_module("tensorboard.compat.proto.event_pb2").Event
            summary = importlib.import_module("tensorboard.compat.proto.summary_pb2").Summary
        except ImportError:
            return None
    return _TensorBoard(folder / "tensorboard", event, summary)
