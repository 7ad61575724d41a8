"""A small logger with stable-baselines3's namespaced keys, written to stdout, CSV and TensorBoard.

Keys are recorded for one iteration, then :meth:`Logger.dump` ends the iteration's row. The
stdout table is printed at once; the rows go to progress.csv and TensorBoard every few seconds
(:data:`WRITE_SECONDS`), before every checkpoint, and when the run ends. There is no global
state: each run owns its logger.
"""

from __future__ import annotations

import csv
import functools
import io
import math
import os
import socket
import struct
import sys
import time
from pathlib import Path
from typing import Any, BinaryIO, TextIO

from hapg import _core

#: How often the rows of finished iterations go to progress.csv and TensorBoard, in seconds:
#: as fresh as TensorBoard's own reload interval. Written one by one, at the end of every
#: iteration, they ran on caches that the env's steps had just filled: on Reacher, a row of
#: STORM-PG's or IS-MBPG's took 137-189 µs so, 0.27-0.38 µs a probe of their 500-probe
#: iterations (`python benchmarks/profile_iteration.py Reacher-v5 stormpg --step-scale 0.01
#: --probes 60000 --write-seconds 0`, and ismbpg; benchmarks/results_study_overhead.txt).
WRITE_SECONDS = 5.0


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
        self._csv_keys: list[str] | None = None
        self._tensorboard: _TensorBoard | None = None
        self._written_at = time.monotonic()
        # The rows dumped but not yet written, for each output: (step, wall time, values).
        self._csv_queue: list[dict[str, Any]] = []
        self._tensorboard_queue: list[tuple[int, float, dict[str, Any]]] = []
        # Set once a write to progress.csv failed: what the file holds is unknown from then on,
        # so no later write (and no checkpoint, which writes first) may count on it.
        self._csv_failed: OSError | None = None
        if folder is None:
            return
        path = folder / "progress.csv"
        lines = path.read_text().splitlines(keepends=True) if path.exists() else []
        self.rows_written = max(0, min(keep_rows or 0, len(lines) - 1))
        if keep_rows and self.rows_written < keep_rows:
            self._write(
                f"hapg: {path} holds {self.rows_written} row{'' if self.rows_written == 1 else 's'}"
                f", but the checkpoint was saved after {keep_rows}; the rows it lacks are "
                "lost, and the log goes on from here"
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
        """End the current iteration's row: print the table (if ``show``), queue the row for
        progress.csv and TensorBoard, and clear the values. Queued rows are written once
        :data:`WRITE_SECONDS` have passed since the last write, or by :meth:`write_pending`."""
        if self.verbose and show:
            self._write(format_table(self.values))
        if self._csv_file is not None:
            self._csv_queue.append(self.values)
            self.rows_written += 1  # what a checkpoint saved now counts as in the log
        if self._tensorboard is not None:
            self._tensorboard_queue.append((step, time.time(), self.values))
        self.values = {}
        if time.monotonic() - self._written_at >= WRITE_SECONDS:
            self.write_pending()

    def write_pending(self) -> None:
        """Write the queued rows to progress.csv and TensorBoard, and hand them to the OS.

        The run calls this before it saves a checkpoint, so that progress.csv holds every row
        the checkpoint counts, and, with two or more workers, while the sampler waits for its
        last one, when a core is idle; :meth:`dump` calls it every :data:`WRITE_SECONDS`, and
        :meth:`close` at the end. A failed write of progress.csv raises, here and at every
        later call: what the file holds is unknown, and no checkpoint may count on it.
        """
        self._written_at = time.monotonic()
        if self._csv_file is not None:
            if self._csv_failed is not None:
                raise OSError(
                    f"progress.csv: an earlier write failed ({self._csv_failed}); the rows "
                    "since the last checkpoint are not all in it"
                ) from self._csv_failed
            if self._csv_queue:
                self._write_csv_rows()
        self._write_tensorboard_rows()

    def _write_tensorboard_rows(self) -> None:
        """The queued rows as events, each stamped with the time it was dumped."""
        if self._tensorboard is None or not self._tensorboard_queue:
            return
        queue, self._tensorboard_queue = self._tensorboard_queue, []
        for step, wall_time, values in queue:
            scalars = {k: v for k, v in values.items() if isinstance(v, (int, float))}
            self._tensorboard.add_scalars(step, scalars, wall_time)
        self._tensorboard.flush()

    def _write_csv_rows(self) -> None:
        """The queued rows, formatted first and handed to the file in one write."""
        assert self._csv_file is not None
        text = io.StringIO()
        # A log of its own is headed by its first row's keys.
        keys = list(self._csv_queue[0]) if self._csv_keys is None else self._csv_keys
        writer = csv.DictWriter(text, fieldnames=keys)
        if self._csv_keys is None:
            writer.writeheader()
            self._csv_keys = keys
        writer.writerows({k: values.get(k, "") for k in keys} for values in self._csv_queue)
        try:
            self._csv_file.write(text.getvalue())
            self._csv_file.flush()
        except OSError as e:
            self._csv_failed = e
            raise
        self._csv_queue = []

    def close(self) -> None:
        """Write the queued rows and close the files (closed even if the write fails). After a
        failed write of progress.csv, which raised when it happened, only TensorBoard's rows
        are written."""
        try:
            if self._csv_failed is None:
                self.write_pending()
            else:
                self._write_tensorboard_rows()
        finally:
            if self._csv_file is not None:
                self._csv_file.close()
                self._csv_file = None
            if self._tensorboard is not None:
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

    hapg encodes the few messages it writes itself (:func:`_event`), so it needs no protocol
    buffer library: a test compares the bytes with tensorboardX's classes'. The CRCs are the
    core's. An event of 25 scalars takes 9–17 µs to write so, and took 25–46 µs with
    tensorboardX's classes, in four runs of ``python benchmarks/bench_logger.py`` (medians;
    benchmarks/results_logger.txt).
    tensorboardX's own SummaryWriter was slower still: it hands each event to a writer thread
    that computes the CRCs in Python while it holds the GIL, and the run's thread waited for it.
    """

    def __init__(self, folder: Path) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        # TensorBoard reads every file with "tfevents" in its name, in name order.
        name = f"events.out.tfevents.{int(time.time()):010d}.{socket.gethostname()}.{os.getpid()}"
        self.file: BinaryIO = (folder / name).open("ab")
        if self.file.tell() == 0:
            self._write(_event(time.time(), 0, file_version="brain.Event:2"))

    def add_scalars(
        self, step: int, scalars: dict[str, float], wall_time: float | None = None
    ) -> None:
        """One event at ``step`` with every scalar of ``scalars``, stamped ``wall_time`` (the
        time the values were logged; by default, now)."""
        if scalars:
            when = time.time() if wall_time is None else wall_time
            self._write(_event(when, step, scalars=scalars))

    def _write(self, event: bytes) -> None:
        length = struct.pack("<Q", len(event))
        self.file.write(
            length
            + struct.pack("<I", _core.masked_crc32c(length))
            + event
            + struct.pack("<I", _core.masked_crc32c(event))
        )

    def flush(self) -> None:
        """Hand what is written to the OS."""
        self.file.flush()

    def close(self) -> None:
        """Flush and close the file."""
        self.file.close()


# Protocol buffer wire types: a varint, 8 fixed bytes, a length-prefixed run, 4 fixed bytes.
_VARINT, _FIXED64, _BYTES, _FIXED32 = 0, 1, 2, 5


def _key(field: int, wire_type: int) -> bytes:
    return _varint(field << 3 | wire_type)


def _varint(n: int) -> bytes:
    """``n`` (≥ 0) as a protocol buffer varint: 7 bits a byte, low bits first."""
    out = bytearray()
    while n > 0x7F:
        out.append(n & 0x7F | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _length_prefixed(field: int, payload: bytes) -> bytes:
    return _key(field, _BYTES) + _varint(len(payload)) + payload


def _event(
    wall_time: float,
    step: int,
    *,
    file_version: str | None = None,
    scalars: dict[str, float] | None = None,
) -> bytes:
    """A serialized ``tensorboard.Event`` (event.proto: wall_time = 1, step = 2, file_version
    = 3, summary = 5) holding ``file_version`` or a Summary (summary.proto: value = 1) with one
    Value (tag = 1, simple_value = 2, a float32) per scalar.

    Fields are written in field order, and a proto3 field at its default (a step of 0, a time
    whose bits are all zero) is left out, as protocol buffer libraries do; ``simple_value``
    belongs to a oneof, so it is written even when it is 0. A scalar outside float32's range
    becomes ±inf, as it does when a library stores it in a float field.
    """
    wall_time_bytes = struct.pack("<d", wall_time)
    out = b"" if wall_time_bytes == bytes(8) else _key(1, _FIXED64) + wall_time_bytes
    if step:
        out += _key(2, _VARINT) + _varint(step)
    if file_version is not None:
        out += _length_prefixed(3, file_version.encode())
    if scalars is not None:
        floats = _float32_bytes(list(scalars.values()))
        summary = b"".join(
            _value_prefix(tag) + floats[4 * i : 4 * i + 4] for i, tag in enumerate(scalars)
        )
        out += _length_prefixed(5, summary)
    return out


@functools.lru_cache(maxsize=4096)
def _value_prefix(tag: str) -> bytes:
    """A Summary's Value field up to its float32: the same for every event with this tag."""
    head = _length_prefixed(1, tag.encode()) + _key(2, _FIXED32)
    return _key(1, _BYTES) + _varint(len(head) + 4) + head


def _float32_bytes(values: list[float]) -> bytes:
    """``values`` as little-endian float32s, each rounded as C's ``(float)x`` rounds it (which
    is what struct does, and a protocol buffer library); one too large for a float32 becomes
    ±inf, where struct would refuse it."""
    try:
        return struct.pack(f"<{len(values)}f", *values)
    except OverflowError:
        return b"".join(_one_float32(v) for v in values)


def _one_float32(value: float) -> bytes:
    try:
        return struct.pack("<f", value)
    except OverflowError:
        return struct.pack("<f", math.copysign(math.inf, value))


def _tensorboard_writer(folder: Path) -> _TensorBoard | None:
    """The run's TensorBoard event file, in ``folder``/tensorboard (a Logger also takes None:
    ``benchmarks/profile_iteration.py --no-tensorboard`` puts in a writer that gives it)."""
    return _TensorBoard(folder / "tensorboard")
