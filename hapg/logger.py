"""A small logger with stable-baselines3's namespaced keys, written to stdout, CSV and TensorBoard.

Keys are recorded for one iteration, then :meth:`Logger.dump` writes them all at once. There is
no global state: each run owns its logger.
"""

from __future__ import annotations

import csv
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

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
        # tensorboardX's flush fsyncs the event file (record_writer.py), which every iteration
        # would pay while the workers wait. Every few seconds is as fresh as TensorBoard's own
        # reload interval.
        if time.monotonic() - self._tensorboard_flushed > TENSORBOARD_FLUSH_SECONDS:
            self._tensorboard.writer.flush()
            self._tensorboard_flushed = time.monotonic()

    def close(self) -> None:
        """Close the files."""
        if self._csv_file is not None:
            self._csv_file.close()
            self._csv_file = None
        if self._tensorboard is not None:
            self.write_pending()
            self._tensorboard.writer.close()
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


@dataclass
class _TensorBoard:
    """A TensorBoard SummaryWriter (tensorboardX's, or PyTorch's) and the Summary protocol
    buffer of its package.

    An iteration's scalars go into one event, a Summary with a value per key, as TensorFlow's
    merged summaries are written; TensorBoard reads each value by its tag, as from an event of
    its own. ``add_scalar`` would write an event per key, each through tensorboardX's
    multiprocessing queue to its writer thread: 98 µs a key here (``python -c "import tempfile,
    timeit, tensorboardX; w = tensorboardX.SummaryWriter(tempfile.mkdtemp());
    print(timeit.timeit(lambda: w.add_scalar('a', 1.0, 0), number=20000) / 20000)"``), so a
    dozen keys took more than a millisecond per iteration, on the critical path of a run with
    ``workers=0``. One event of 14 scalars, its writer thread included, took 0.07-0.17 ms
    against 0.63-1.37 ms for 14 ``add_scalar`` calls, in runs at different times of
    ``python -c "import pathlib, tempfile, time; from hapg.logger import _tensorboard_writer;
    w = _tensorboard_writer(pathlib.Path(tempfile.mkdtemp())); s = {f'k{i}': 1.0 for i in
    range(14)}; t = time.perf_counter(); [w.add_scalars(i, s) for i in range(300)];
    w.writer.close(); print((time.perf_counter() - t) / 300)"`` (and the same with
    ``[w.writer.add_scalar(k, v, i) for i in range(300) for k, v in s.items()]``).
    """

    writer: Any
    summary: Any  # the Summary message class

    def add_scalars(self, step: int, scalars: dict[str, float]) -> None:
        """One event at ``step`` with every scalar of ``scalars``."""
        if not scalars:
            return
        values = [self.summary.Value(tag=k, simple_value=float(v)) for k, v in scalars.items()]
        self.writer.file_writer.add_summary(self.summary(value=values), step)


def _import_tensorboardx_writer() -> Any:
    """tensorboardX's SummaryWriter, imported without importing PyTorch.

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
        from tensorboardX import SummaryWriter
    finally:
        if hide and "torch" in sys.modules and sys.modules["torch"] is None:
            del sys.modules["torch"]
    return SummaryWriter


def _tensorboard_writer(folder: Path) -> _TensorBoard | None:
    """A writer if tensorboardX, or TensorBoard with PyTorch, is installed; else None."""
    import importlib
    import importlib.util

    if importlib.util.find_spec("tensorboardX") is None and (
        importlib.util.find_spec("tensorboard") is None or importlib.util.find_spec("torch") is None
    ):
        return None  # checked first, so that no run pays for importing torch in vain
    try:
        writer_class = _import_tensorboardx_writer()
        from tensorboardX.proto.summary_pb2 import Summary
    except ImportError:
        try:
            writer_class = importlib.import_module("torch.utils.tensorboard").SummaryWriter
            Summary = importlib.import_module("tensorboard.compat.proto.summary_pb2").Summary
        except ImportError:
            return None
    return _TensorBoard(writer_class(log_dir=str(folder / "tensorboard")), Summary)
