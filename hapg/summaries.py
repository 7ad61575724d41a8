"""Compact summaries of finished runs, from which ``hapg plot`` rebuilds a study's report.

    hapg compare ... --summaries DIR     # one summary per finished job, as it finishes
    hapg plot DIR                        # the report, from the summaries alone

A run folder holds checkpoints, TensorBoard files and a progress.csv of thousands of rows; a
long study's folders do not fit in git and do not survive a lost machine. A summary is one
small JSON file per run (about 6 KB) that keeps what a report needs:

- ``method``: the name the report groups the run under (its method name, or a study's own
  label for one configuration, such as ``svrpg@lr0.0015-rtg``);
- ``config``: every setting of the run (:class:`hapg.config.RunConfig`), seed included, and
  the commit of hapg that ran it;
- ``curve``: the episode return on a fixed probe grid: the first logged point (the initial
  policy's return), then the last value logged at or before each of :data:`CURVE_POINTS`
  evenly spaced probe counts up to the budget (``config.total_steps``), the convention of
  :func:`hapg.stats.align`;
- ``final_return`` (the mean of the returns logged in the last 10 % of the budget, from every
  logged row up to it: :func:`hapg.stats.final_return`), ``num_timesteps``, ``wall_seconds``
  and ``env_seconds``;
- ``estimator``: for each estimator statistic the run logged (:data:`ESTIMATOR_COLUMNS`: the
  estimate's and the correction's norms, the step, the spread of the importance log-weights,
  the diagnostics against fresh gradients) and for ‖ĉ_t‖/‖d_t‖, its median in each tenth of
  the budget, its maximum and its count of values that were not finite; the correction's own
  columns count only the iterations that were not a large batch;
- ``stopped``: None, or the message of the error that stopped the run before its budget (a
  :class:`hapg.TrainingError`, such as an importance log-weight past ``max_log_weight``). A
  stopped run's curve carries its last logged return to the budget, so that it still counts
  at every probe count, and its final return counts that carried return; the report says how
  many runs stopped. A run that stopped before it logged any return has an empty curve and
  no final return: reports leave it out, and its seed is missing from its method's list.

The report reads a summary exactly as it reads a run folder whose progress.csv had only the
curve's rows, so a report rebuilt from summaries is a deterministic function of them.
"""

from __future__ import annotations

import csv
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hapg import stats
from hapg.config import differing_settings, method_name
from hapg.presets import task_name

__all__ = [
    "CURVE_POINTS",
    "FORMAT",
    "STOPPED_NAME",
    "SUMMARY_SUFFIX",
    "progress_column",
    "progress_pairs",
    "read_progress",
    "read_stop",
    "read_summary",
    "summarize_run",
    "summary_path",
    "write_summary",
]

FORMAT = "hapg-run-summary/1"
SUMMARY_SUFFIX = ".summary.json"
CURVE_POINTS = 200
"""Grid points of a summary's curve (the report's own grid has as many)."""
STOPPED_NAME = "stopped.json"
"""The file a study writes into a run folder whose run stopped on an error (hapg.compare)."""

PROBES = "time/system_probes"
RETURN = "rollout/ep_rew_mean"
ELAPSED = "time/time_elapsed"
ENV_SECONDS = "time/env_seconds"
FINAL_FRACTION = 0.1
EPOCH_START = "train/epoch_start"
ESTIMATOR_COLUMNS = (
    "train/grad_norm",
    "train/correction_norm",
    "train/step_length",
    "train/learning_rate",
    "train/log_weight_std",
    "train/log_weight_max_abs",
    "train/estimate_relative_noise",
    "diagnostics/cosine",
    "diagnostics/fresh_half_cosine",
    "diagnostics/relative_error",
    "diagnostics/correction_noise",
)
"""The progress.csv columns a summary keeps statistics of (``estimator`` in the summary)."""
CORRECTION_RATIO = "correction_ratio"
"""‖ĉ_t‖ / ‖d_t‖ of each correction iteration: how much of the estimate the correction moves."""
ESTIMATOR_BINS = 10


def _significant(x: float) -> float:
    """x to 10 significant digits: far below any difference a report shows, and short."""
    return float(f"{x:.10g}")


def read_progress(path: Path) -> tuple[list[dict[str, str]], list[str]]:
    """The rows and the column names of a run's progress.csv (the one reader of that file)."""
    try:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            return list(reader), list(reader.fieldnames or [])
    except (OSError, UnicodeDecodeError, csv.Error) as error:
        raise ValueError(f"{path}: not a readable CSV file ({error})") from None


def _number(text: str, path: Path, line: int, column: str, finite: bool = True) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{path}: line {line}, {column}: not a number: {text!r}") from None
    if finite and not math.isfinite(value):
        raise ValueError(f"{path}: line {line}, {column}: not a finite number: {text!r}")
    return value


def progress_column(rows: list[dict[str, str]], name: str, path: Path) -> list[float]:
    """The non-empty cells of one column, as finite numbers (line numbers count the header)."""
    return [
        _number(row[name], path, line, name)
        for line, row in enumerate(rows, start=2)
        if row.get(name) not in ("", None)
    ]


def progress_pairs(
    rows: list[dict[str, str]], x: str, y: str, path: Path, finite: bool = True
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(x, y) of the rows where neither cell is empty, as numbers: finite ones, unless
    ``finite`` is False (a cell that is not a number is an error either way)."""
    xs, ys = [], []
    for line, row in enumerate(rows, start=2):
        a, b = row.get(x), row.get(y)
        if a in ("", None) or b in ("", None):
            continue
        xs.append(_number(a, path, line, x, finite))
        ys.append(_number(b, path, line, y, finite))
    return np.array(xs, dtype=np.float64), np.array(ys, dtype=np.float64)


CORRECTION_ONLY = ("train/correction_norm", "train/log_weight_std", "train/log_weight_max_abs")
"""Columns that describe a correction: read only on iterations that were not a large batch
(there ĉ_t = 0, and no weights were drawn)."""


def _estimator_statistics(
    rows: list[dict[str, str]], columns: list[str], budget: int, path: Path
) -> dict[str, dict[str, Any]]:
    """Over the rows up to ``budget`` (those a summary's curve counts), per column of
    :data:`ESTIMATOR_COLUMNS` the run logged, and for :data:`CORRECTION_RATIO`: the median of
    its finite values in each tenth of the budget (None where there is none), the maximum, and
    how many values were not finite (a logged ``inf``, such as
    ``train/estimate_relative_noise`` of a zero estimate). The correction's columns count only
    the iterations that were not a large batch (:data:`CORRECTION_ONLY`). Line numbers in
    errors are the file's."""
    series: dict[str, tuple[list[float], list[float]]] = {}
    wanted = [c for c in ESTIMATOR_COLUMNS if c in columns]
    for line, row in enumerate(rows, start=2):
        if row.get(PROBES) in ("", None):
            continue
        at = _number(row[PROBES], path, line, PROBES)
        if at > budget:  # the rows a summary counts, as its curve does
            continue
        fresh = row.get(EPOCH_START) == "1"  # logged as int(fresh)
        cells = {
            name: _number(text, path, line, name, finite=False)
            for name in wanted
            if (text := row.get(name)) not in ("", None) and not (fresh and name in CORRECTION_ONLY)
        }
        estimate = cells.get("train/grad_norm", math.nan)
        if "train/correction_norm" in cells and math.isfinite(estimate) and estimate > 0:
            cells[CORRECTION_RATIO] = cells["train/correction_norm"] / estimate
        for name, value in cells.items():
            xs, ys = series.setdefault(name, ([], []))
            xs.append(at)
            ys.append(value)
    statistics = {}
    for name in (*ESTIMATOR_COLUMNS, CORRECTION_RATIO):
        if name not in series:
            continue
        probes, values = (np.array(v, dtype=np.float64) for v in series[name])
        finite = np.isfinite(values)
        probes, values, not_finite = probes[finite], values[finite], int((~finite).sum())
        bins = np.minimum((probes * ESTIMATOR_BINS / budget).astype(np.int64), ESTIMATOR_BINS - 1)
        medians = [
            _significant(float(np.median(values[bins == k]))) if np.any(bins == k) else None
            for k in range(ESTIMATOR_BINS)
        ]
        top = _significant(float(values.max())) if values.size else None
        statistics[name] = {"tenths": medians, "max": top, "not_finite": not_finite}
    return statistics


def read_stop(run_dir: str | Path) -> str | None:
    """The error of a run folder's ``stopped.json`` (None if the run did not stop)."""
    path = Path(run_dir) / STOPPED_NAME
    if not path.exists():
        return None
    try:
        return str(json.loads(path.read_text())["error"])
    except (OSError, json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a stop record ({e})") from None


def summarize_run(
    run_dir: str | Path, method: str | None = None, budget: int | None = None
) -> dict[str, Any]:
    """The summary of the run in ``run_dir`` (a folder ``hapg train`` or ``hapg compare`` wrote).

    ``method`` names the run in reports (default: its method name, as ``hapg compare`` files
    it). ``budget`` is the probes the run was asked for (default: ``total_steps`` of its
    config.json, which keeps the budget the run was started with; a study that extends a run
    passes the new one). The curve and the final return count the rows logged up to the
    budget. A run folder with a ``stopped.json`` is summarized as stopped; one that stopped
    before it logged any return has an empty curve. Raises ValueError naming the file when the
    run's files are missing or malformed, or when it has not reached its budget and did not
    stop.
    """
    folder = Path(run_dir)
    config_path, progress_path = folder / "config.json", folder / "progress.csv"
    try:
        record = json.loads(config_path.read_text())
        config = record["config"]
        env, algo, seed = config["env"], config["algo"], config["seed"]
        budget = int(config["total_steps"] if budget is None else budget)
    except (OSError, json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as error:
        raise ValueError(
            f"{config_path}: expected the config.json of a hapg run ({type(error).__name__}: "
            f"{error})"
        ) from None
    stopped_early = (folder / STOPPED_NAME).exists() and (
        not progress_path.exists() or progress_path.stat().st_size == 0
    )  # stopped before the logger wrote its first row
    rows, columns = ([], [PROBES, RETURN]) if stopped_early else read_progress(progress_path)
    for name in (PROBES, RETURN):
        if name not in columns:
            raise ValueError(f"{progress_path}: no {name} column")
    probes, returns = progress_pairs(rows, PROBES, RETURN, progress_path)
    stopped = read_stop(folder)
    if probes.size == 0 and stopped is None:
        raise ValueError(f"{progress_path}: no row with both {PROBES} and {RETURN}")
    if stopped is None and probes[-1] < budget:
        raise ValueError(
            f"{folder}: the run has {probes[-1]:.0f} of its {budget} probes and did not stop on "
            "an error; finish it (hapg compare resumes) before summarizing it"
        )
    curve_probes: list[float] = []
    curve_returns: list[float] = []
    final = None
    if probes.size:
        # The rows up to the budget (the first one even past it: a first batch larger than
        # the budget); a stopped run's last return is carried to the budget.
        within = probes <= budget
        within[0] = True
        p, r = probes[within], returns[within]
        if stopped is not None and p[-1] < budget:
            p, r = np.append(p, float(budget)), np.append(r, r[-1])
        grid = np.linspace(budget / CURVE_POINTS, budget, CURVE_POINTS)
        grid = grid[grid >= p[0]]
        index = np.searchsorted(p, grid, side="right") - 1  # last value seen (stats.align)
        curve_probes = [float(p[0]), *map(float, grid)]
        curve_returns = [float(r[0]), *map(float, r[index])]
        final = _significant(stats.final_return(p, r, FINAL_FRACTION))
    elapsed = progress_column(rows, ELAPSED, progress_path)
    return {
        "format": FORMAT,
        "run": folder.name,
        "method": method or method_name(algo, config),
        "env": env,
        "algo": algo,
        "seed": seed,
        "budget": budget,
        "num_timesteps": int(probes[-1]) if probes.size else 0,
        "stopped": stopped,
        "final_return": final,
        "wall_seconds": _significant(elapsed[-1]) if elapsed else None,
        "env_seconds": _significant(math.fsum(progress_column(rows, ENV_SECONDS, progress_path))),
        "curve": {
            "probes": [_significant(p) for p in curve_probes],
            "returns": [_significant(r) for r in curve_returns],
        },
        "estimator": _estimator_statistics(rows, columns, budget, progress_path),
        "config": {**config, "total_steps": budget},
        "git_commit": record.get("git_commit"),
    }


def summary_path(out_dir: str | Path, summary: dict[str, Any]) -> Path:
    """Where :func:`write_summary` puts ``summary``: ``<task>-<method>-seed<seed>.summary.json``
    in ``out_dir``, one file per (task, method, seed), the key a report counts a run by."""
    task = task_name(summary["env"]) or summary["env"]
    name = re.sub(r"[^A-Za-z0-9@._=-]+", "_", f"{task}-{summary['method']}-seed{summary['seed']}")
    return Path(out_dir) / f"{name}{SUMMARY_SUFFIX}"


def write_summary(
    run_dir: str | Path,
    out_dir: str | Path,
    method: str | None = None,
    budget: int | None = None,
) -> Path:
    """Write the summary of ``run_dir`` into ``out_dir`` (made if missing); returns its path.

    The file is replaced whole (written to a temporary name, then renamed), so a study
    stopped mid-write never leaves half a summary. A summary already there for the same
    (task, method, seed) but other settings is an error: two studies, or two configurations
    filed under one name, would otherwise replace each other's runs.
    """
    summary = summarize_run(run_dir, method, budget)
    path = summary_path(out_dir, summary)
    if path.exists():
        try:
            existing = json.loads(path.read_text()).get("config")
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
            existing = None
        if not isinstance(existing, dict):
            existing = {}  # a damaged summary of this run: replaced
        mine = json.loads(json.dumps(summary["config"]))  # as it reads back (lists for tuples)
        differ = differing_settings(existing, mine)  # a longer budget is the same run
        if existing and differ:
            raise ValueError(
                f"{path} holds a run of other settings ({', '.join(differ)}); give this study "
                "other --summaries or another method name"
            )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(summary, separators=(",", ":")) + "\n")
    tmp.replace(path)
    return path


def read_summary(path: str | Path) -> dict[str, Any]:
    """A summary file, checked: raises ValueError naming the file and what is wrong."""
    path = Path(path)
    try:
        summary = json.loads(path.read_text())
        if summary.get("format") != FORMAT:
            raise ValueError(f"format is {summary.get('format')!r}, expected {FORMAT!r}")
        curve = summary["curve"]
        probes = np.array(curve["probes"], dtype=np.float64)
        returns = np.array(curve["returns"], dtype=np.float64)
        for key, kind in (("method", str), ("env", str), ("seed", int), ("budget", int)):
            if not isinstance(summary[key], kind) or isinstance(summary[key], bool):
                raise ValueError(f"{key} is {summary[key]!r}, expected {kind.__name__}")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError) as error:
        raise ValueError(f"{path}: not a run summary ({type(error).__name__}: {error})") from None
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(f"{path}: not a run summary ({type(error).__name__}: {error})") from None
    if probes.ndim != 1 or probes.shape != returns.shape:
        raise ValueError(f"{path}: curve.probes and curve.returns must be lists of one length")
    if probes.size == 0 and summary.get("stopped") is None:
        raise ValueError(f"{path}: an empty curve, but the run did not stop")
    if not (np.all(np.isfinite(probes)) and np.all(np.isfinite(returns))):
        raise ValueError(f"{path}: the curve has a value that is not a finite number")
    if np.any(np.diff(probes) < 0):
        raise ValueError(f"{path}: curve.probes decreases")
    summary["curve"] = {"probes": probes, "returns": returns}
    return summary
