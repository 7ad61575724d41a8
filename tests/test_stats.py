"""hapg.stats against hand-computed values and independent definitions; hapg.report end to end.

Tolerances: EPS is float64's machine epsilon (2u, with u = 2⁻⁵³ the unit roundoff). A sum of n
floats, in any order, is within (n − 1)·u·Σ|xᵢ| of the exact sum (Higham, "Accuracy and
Stability of Numerical Algorithms", 2nd ed., §4.2); the bounds below are that one, with the
few extra roundings of a division or an interpolation added and rounded up. Where Hypothesis
may draw subnormal numbers, each rounding can also err by up to ETA = 2⁻¹⁰⁷⁴ in absolute terms
(gradual underflow, Higham §2.1), and the bounds add a multiple of ETA for that.
"""

from __future__ import annotations

import csv
import json
import math
import re
import statistics
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hapg import report, stats
from hapg.report import aggregate, find_runs, metric_rng, summarise, write_report

EPS = float(np.finfo(np.float64).eps)
ETA = float(np.finfo(np.float64).smallest_subnormal)

finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)


# --- iqm ---------------------------------------------------------------------------------------


def test_iqm_hand_values():
    # n = 4: int(0.25·4) = 1 cut from each end, mean of {2, 3}.
    assert stats.iqm([4.0, 1.0, 3.0, 2.0]) == 2.5
    # n = 5: int(1.25) = 1 cut, mean of {2, 3, 4}; the outlier 100 is gone.
    assert stats.iqm([100.0, 1.0, 2.0, 3.0, 4.0]) == 3.0
    # n = 8: 2 cut from each end, mean of {3, 4, 5, 6}.
    assert stats.iqm([8.0, 7.0, 6.0, 5.0, 4.0, 3.0, 2.0, 1.0]) == 4.5
    # n = 3: int(0.75) = 0, nothing cut: the plain mean (13/3, rounded once either way).
    assert stats.iqm([1.0, 2.0, 10.0]) == 13.0 / 3.0
    # n = 7: int(1.75) = 1 cut, mean of the middle 5 = (2+3+4+5+6)/5.
    assert stats.iqm([-50.0, 2.0, 3.0, 4.0, 5.0, 6.0, 50.0]) == 4.0
    # Sums of small integers are exact in float64, so these are exact equalities.


@given(st.lists(finite, min_size=1, max_size=40))
def test_iqm_is_the_mean_of_the_sorted_middle(values):
    n = len(values)
    cut = int(0.25 * n)  # scipy.stats.trim_mean's rule, written independently
    middle = sorted(values)[cut : n - cut]
    expected = statistics.fmean(middle)  # fsum: correctly rounded sum
    # numpy's sum of the m middle values is within (m − 1)·u·Σ|x| of the exact sum and the
    # division adds u; m·EPS·max|x| bounds both (EPS = 2u), and 2·ETA the division's underflow.
    tol = len(middle) * EPS * max(abs(v) for v in middle) + 2 * ETA
    assert abs(stats.iqm(values) - expected) <= tol


def test_iqm_along_an_axis_is_the_iqm_of_each_slice():
    """scipy.stats.trim_mean(x, 0.25, axis) semantics: int(n/4) values cut from each end of
    every slice, checked against a sort-and-slice mean of each slice."""
    rng = np.random.default_rng(3)
    for n in range(1, 13):
        x = rng.standard_cauchy((n, 6))  # heavy tails: trimming matters
        for axis in (0, 1):
            ours = stats.iqm(x, axis=axis)
            m = x.shape[axis]
            middle = np.sort(x, axis=axis).take(range(m // 4, m - m // 4), axis=axis)
            theirs = np.apply_along_axis(statistics.fmean, axis, middle)
            # fmean is correctly rounded; numpy's mean of the k middle values is within
            # k·u·max|middle| of the exact one (u = EPS/2), so k·EPS·max|middle| bounds the gap
            # (the trimmed tails, Cauchy-heavy here, do not enter it).
            k = middle.shape[axis]
            tol = k * EPS * np.abs(middle).max(axis=axis)
            assert np.all(np.abs(ours - theirs) <= tol)


def test_iqm_of_nan_is_nan():
    assert math.isnan(stats.iqm([1.0, 2.0, 3.0, 4.0, np.nan]))
    out = stats.iqm(np.array([[1.0, np.nan], [2.0, 3.0]]), axis=0)
    assert out[0] == 1.5 and math.isnan(out[1])


# --- align and common_grid ---------------------------------------------------------------------


def test_align_steps_and_nan_outside_each_run():
    a = ([10.0, 20.0, 30.0], [1.0, 2.0, 3.0])
    b = ([15.0, 40.0], [5.0, 6.0])
    grid = [0.0, 10.0, 12.0, 20.0, 29.0, 30.0, 35.0, 40.0, 41.0]
    nan = np.nan
    expected = np.array(
        [
            [nan, 1.0, 1.0, 2.0, 2.0, 3.0, nan, nan, nan],
            [nan, nan, nan, 5.0, 5.0, 5.0, 5.0, 6.0, nan],
        ]
    )
    np.testing.assert_array_equal(stats.align([a, b], grid), expected)  # copies: exact


def test_align_takes_the_last_row_of_a_repeated_probe_count():
    out = stats.align([([10.0, 20.0, 20.0, 30.0], [1.0, 2.0, 7.0, 3.0])], [20.0, 25.0])
    np.testing.assert_array_equal(out, [[7.0, 7.0]])


def test_align_rejects_decreasing_probes_and_ragged_curves():
    with pytest.raises(ValueError, match="non-decreasing"):
        stats.align([([10.0, 5.0], [1.0, 2.0])], [7.0])
    with pytest.raises(ValueError, match="same length"):
        stats.align([([10.0, 20.0], [1.0])], [7.0])


@st.composite
def curves(draw, max_runs=5):
    runs = []
    for _ in range(draw(st.integers(1, max_runs))):
        probes = sorted(set(draw(st.lists(st.integers(1, 10_000), min_size=1, max_size=30))))
        values = draw(st.lists(finite, min_size=len(probes), max_size=len(probes)))
        runs.append((np.array(probes, dtype=float), np.array(values)))
    return runs


@given(curves(), st.integers(2, 50))
def test_every_run_covers_the_common_grid(runs, n_points):
    starts = [p[0] for p, _ in runs]
    ends = [p[-1] for p, _ in runs]
    if max(starts) > min(ends):
        with pytest.raises(ValueError, match="no probe range in common"):
            stats.common_grid(runs, n_points)
        return
    grid = stats.common_grid(runs, n_points)
    assert grid[0] == max(starts) and grid[-1] == min(ends) and grid.size == n_points
    assert not np.isnan(stats.align(runs, grid)).any()


@given(curves(max_runs=1))
def test_align_on_a_runs_own_probes_gives_its_values(runs):
    (probes, values) = runs[0]
    np.testing.assert_array_equal(stats.align(runs, probes)[0], values)


def test_common_grid_from_zero_on_request():
    runs = [([10.0, 30.0], [0.0, 1.0]), ([15.0, 40.0], [0.0, 1.0])]
    np.testing.assert_array_equal(stats.common_grid(runs, 3), [15.0, 22.5, 30.0])
    np.testing.assert_array_equal(stats.common_grid(runs, 3, start=0.0), [0.0, 15.0, 30.0])


# --- bootstrap_ci ------------------------------------------------------------------------------


def test_bootstrap_is_deterministic_for_a_seed():
    x = np.random.default_rng(0).normal(size=12)
    first = stats.bootstrap_ci(x, rng=np.random.default_rng(5))
    assert stats.bootstrap_ci(x, rng=np.random.default_rng(5)) == first
    assert stats.bootstrap_ci(x, rng=5) == first  # an int seeds default_rng
    assert stats.bootstrap_ci(x, rng=6) != first


@given(st.lists(st.floats(-1e3, 1e3), min_size=1, max_size=30), st.integers(0, 2**32 - 1))
def test_bootstrap_interval_holds_the_sample_mean(values, seed):
    low, high = stats.bootstrap_ci(values, n_boot=500, rng=seed)
    mean = float(np.mean(values))
    # Each resampled mean is within n·u·max|x| of its exact value (Higham §4.2) and the
    # percentile's interpolation adds a rounding, so 2·n·EPS·max|x| covers every error (plus
    # 4·ETA for the division's and the interpolation's underflow on subnormal data). The
    # containment is not a theorem for every sample, but the resampled means average to the
    # sample mean, and in the most skewed case, one outlier among n, a resample misses the
    # outlier (lands below the mean) with chance (1 − 1/n)ⁿ ∈ [1/4, e⁻¹] and draws it twice
    # or more (lands above) with chance ≥ 1 − 2e⁻¹ ≈ 0.26: far from the 5 % tails.
    tol = 2 * len(values) * EPS * max(abs(v) for v in values) + 4 * ETA
    assert low - tol <= mean <= high + tol
    assert low <= high


def test_bootstrap_over_trailing_axes_is_columnwise():
    x = np.random.default_rng(1).integers(-50, 50, size=(9, 4, 3)).astype(float)
    low, high = stats.bootstrap_ci(x, rng=11)
    assert low.shape == high.shape == (4, 3)
    for i in range(4):
        for j in range(3):
            # Same draws (one call, independent of trailing shape) and integer data whose
            # sums are exact in float64: the same means, the same percentiles, exactly.
            assert (low[i, j], high[i, j]) == stats.bootstrap_ci(x[:, i, j], rng=11)


def test_a_wider_level_gives_a_wider_interval_from_the_same_draws():
    x = np.random.default_rng(2).exponential(size=15)
    low50, high50 = stats.bootstrap_ci(x, confidence=0.5, rng=3)
    low90, high90 = stats.bootstrap_ci(x, confidence=0.9, rng=3)
    assert low90 < low50 < high50 < high90  # percentiles of one array are monotone


def test_bootstrap_of_one_run_or_equal_runs_has_zero_width():
    assert stats.bootstrap_ci([4.25]) == (4.25, 4.25)
    assert stats.bootstrap_ci([0.5] * 7) == (0.5, 0.5)  # a mean of equal dyadic values: exact


def test_bootstrap_coverage_of_a_normal_mean():
    # 1000 independent samples of n = 50 draws from N(3, 2²), each with its own stream: the
    # count of intervals that hold 3 is Binomial(1000, p). For the mean of normal data the
    # percentile interval is close to x̄ ± z₀.₉₅·s·√((n−1)/n)/√n, so p ≈ P(|t₄₉| ≤ 1.628) =
    # 0.890 (Efron and Tibshirani 1993, §13.3: percentile intervals run slightly narrow). We
    # allow 4 binomial standard deviations, √(p(1−p)/1000) = 0.0099, around 0.890: a false
    # failure has probability below 1e-4, and an 80 % or 95 % interval fails.
    n, replications, p = 50, 1000, 0.890
    covered = 0
    for child in np.random.SeedSequence(20211).spawn(replications):
        rng = np.random.default_rng(child)
        low, high = stats.bootstrap_ci(rng.normal(3.0, 2.0, n), n_boot=1000, rng=rng)
        covered += low <= 3.0 <= high
    sigma = math.sqrt(p * (1 - p) / replications)
    assert abs(covered / replications - p) <= 4 * sigma


def test_bootstrap_rejects_bad_arguments():
    with pytest.raises(ValueError, match="confidence"):
        stats.bootstrap_ci([1.0, 2.0], confidence=90)
    with pytest.raises(ValueError, match="at least one run"):
        stats.bootstrap_ci([])


# --- stratified_bootstrap_ci and probability of improvement -----------------------------------


def test_stratified_bootstrap_of_one_task_is_the_plain_bootstrap():
    x = np.random.default_rng(4).normal(size=(10, 5))
    for stat in (np.mean, stats.iqm):
        ours = stats.stratified_bootstrap_ci([x], stat, rng=np.random.default_rng(8))
        plain = stats.bootstrap_ci(x, stat, rng=np.random.default_rng(8))
        # Same draws, same arrays, same arithmetic: exactly equal.
        np.testing.assert_array_equal(ours, plain)


def test_stratified_bootstrap_keeps_each_tasks_share_of_runs():
    zeros, ones = np.zeros(6), np.ones(6)
    # Within-task resampling keeps six 0s and six 1s in every resample: the pooled mean is
    # 0.5 exactly every time.
    assert stats.stratified_bootstrap_ci([zeros, ones], np.mean, rng=1) == (0.5, 0.5)
    # Resampling the pooled runs instead mixes the tasks' shares: a positive width.
    low, high = stats.bootstrap_ci(np.concatenate([zeros, ones]), np.mean, rng=1)
    assert high - low > 0.2


def test_stratified_bootstrap_with_a_constant_task_moves_only_with_the_other_task():
    c, b = 7.0, np.random.default_rng(5).normal(size=5)
    low, high = stats.stratified_bootstrap_ci([np.full(4, c), b], np.mean, rng=9)
    rng = np.random.default_rng(9)
    rng.integers(0, 4, size=(2000, 4))  # the constant task's draws come first
    b_low, b_high = stats.bootstrap_ci(b, np.mean, rng=rng)
    # The pooled mean is (4c + 5·mean(b*))/9, an increasing affine map of b's resampled mean,
    # and percentiles with linear interpolation commute with it. The two sides differ only
    # by roundings: ≤ 9 + 5 additions and a few multiplications and interpolations on values
    # ≤ 7, which 32·EPS·7 bounds.
    tol = 32 * EPS * 7.0
    assert abs(low - (4 * c + 5 * b_low) / 9) <= tol
    assert abs(high - (4 * c + 5 * b_high) / 9) <= tol


def test_probability_of_improvement_by_hand():
    # Task 1: pairs (1,0) win, (1,2) lose, (2,0) win, (2,2) tie: (1 + 0 + 1 + 0.5)/4 = 0.625.
    # Task 2: every x beats every y: 1. Mean over tasks: 0.8125 (dyadic: exact).
    x, y = [[1.0, 2.0], [5.0, 6.0, 7.0]], [[0.0, 2.0], [1.0]]
    assert stats.probability_of_improvement(x, y) == 0.8125
    assert stats.probability_of_improvement(y, x) == 1 - 0.8125  # P(X>Y) + P(Y>X) = 1
    low, high = stats.probability_of_improvement_ci([[5.0, 6.0]], [[1.0, 2.0, 3.0]], rng=0)
    assert (low, high) == (1.0, 1.0)  # every resample: every x beats every y


# --- per-run summaries -------------------------------------------------------------------------


def test_probes_to_threshold():
    probes, values = [10.0, 20.0, 30.0], [0.0, 5.0, 3.0]
    assert stats.probes_to_threshold(probes, values, 5.0) == 20.0  # reaching counts
    assert stats.probes_to_threshold(probes, values, 4.0) == 20.0
    assert stats.probes_to_threshold(probes, values, -1.0) == 10.0
    assert stats.probes_to_threshold(probes, values, 5.5) is None


def test_probes_to_threshold_over_a_trailing_window():
    """One spike does not reach a threshold that the windowed mean does not reach."""
    probes = [10.0, 20.0, 30.0, 40.0, 50.0]
    values = [0.0, 9.0, 0.0, 4.0, 6.0]
    assert stats.probes_to_threshold(probes, values, 5.0) == 20.0  # the spike, unsmoothed
    # Window 15: means over (10], (10, 20], (20, 30], (30, 40], (40, 50] and one point back:
    # 0, 4.5, 4.5, 2, 5 -> the first mean >= 5 is at 50.
    assert stats.probes_to_threshold(probes, values, 5.0, window=15.0) == 50.0
    # Window 100 covers everything so far: running means 0, 4.5, 3, 3.25, 3.8.
    assert stats.probes_to_threshold(probes, values, 3.5, window=100.0) == 20.0
    assert stats.probes_to_threshold(probes, values, 4.6, window=100.0) is None


def test_the_mean_over_the_budget_counts_the_initial_return_before_the_first_step():
    # Budget 1000, grid 5, 10, …, 1000. The first logged point is at 250 (a large first
    # batch), with the initial policy's return −50: the 49 grid points before it count −50 too,
    # as do 250 itself and the 49 points up to 495. Then 30, logged at 500 and never again (a
    # run that stopped): the 101 points from 500 to the budget count it.
    probes, values = np.array([250.0, 500.0]), np.array([-50.0, 30.0])
    expected = (99 * -50.0 + 101 * 30.0) / 200
    assert stats.mean_over_budget(probes, values, 1000.0) == pytest.approx(expected, rel=1e-15)
    # A run logged at every grid point is its plain mean there.
    grid = np.linspace(5.0, 1000.0, 200)
    line = grid / 1000.0
    assert stats.mean_over_budget(grid, line, 1000.0) == pytest.approx(line.mean(), rel=1e-15)
    with pytest.raises(ValueError, match="budget: expected a positive probe count"):
        stats.mean_over_budget(probes, values, 0.0)


def test_final_return_window():
    probes = np.arange(100.0, 1001.0, 100.0)  # 100, 200, …, 1000
    values = np.arange(1.0, 11.0)  # 1, …, 10
    assert stats.final_return(probes, values) == 9.5  # probes ≥ 900: 9 and 10
    assert stats.final_return(probes, values, 0.25) == 9.0  # probes ≥ 750: 8, 9, 10
    assert stats.final_return(probes, values, 1.0) == 5.5  # all
    assert stats.final_return(probes, values, 0.01) == 10.0  # the last row always counts
    with pytest.raises(ValueError, match="fraction"):
        stats.final_return(probes, values, 0.0)


# --- report ------------------------------------------------------------------------------------

ENVS = {"hapg/ContinuousCartPole-v0": "CartPole", "custom/Pendulum-v9": "custom/Pendulum-v9"}


def write_run(folder: Path, env: str, algo: str, seed: int) -> None:
    """A run as hapg train leaves it, with empty cells where the logger leaves them."""
    folder.mkdir(parents=True)
    config = {"config": {"env": env, "algo": algo, "seed": seed, "lr": 0.01}, "git_commit": "x"}
    (folder / "config.json").write_text(json.dumps(config))
    rng = np.random.default_rng([seed, len(algo), len(env)])
    rows = 20 + 4 * seed + (3 if algo == "hapg" else 0)  # every run a different length
    step = 700 if algo == "hapg" else 1000
    speed = 2.0 if algo == "hapg" else 1.0
    header = ["train/grad_norm", "rollout/ep_rew_mean", "time/system_probes"]
    if algo == "hapg":
        header.append("diagnostics/cosine")
    with (folder / "progress.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        for i in range(rows):
            probes = 1000 + step * i
            ret = 10.0 + 50.0 * (1 - math.exp(-speed * probes / 20_000)) + rng.normal()
            row = [
                "" if i % 4 == 1 else f"{rng.uniform():.6f}",  # empty in another column
                "" if i == 5 else repr(ret),  # a row without a return: skipped
                str(probes),
            ]
            if algo == "hapg":
                row.append(f"{np.cos(i / 3 + seed):.6f}" if i % 3 == 0 else "")
            writer.writerow(row)


@pytest.fixture
def study(tmp_path: Path) -> Path:
    root = tmp_path / "study"
    for env in ENVS:
        for algo in ("hapg", "reinforce"):
            for seed in range(3):
                write_run(root / env.replace("/", "_") / f"{algo}-seed{seed}", env, algo, seed)
    (root / "notes").mkdir()  # a folder that is not a run
    (root / "notes" / "config.json").write_text("{}")  # no progress.csv beside it: not a run
    return root


def read_back(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """probes and returns of a run's progress.csv, read independently of hapg.report."""
    with (folder / "progress.csv").open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["rollout/ep_rew_mean"] != ""]
    return (
        np.array([float(r["time/system_probes"]) for r in rows]),
        np.array([float(r["rollout/ep_rew_mean"]) for r in rows]),
    )


def parse_ci(cell: str) -> tuple[float, float, float]:
    m = re.fullmatch(r"(\S+) \[(\S+), (\S+)\]", cell.strip())
    assert m, cell
    return float(m[1]), float(m[2]), float(m[3])


def close(printed: float, exact: float) -> bool:
    # results.md prints 4 significant digits: the rounding is at most half a unit in the 4th
    # digit, 5e-4 of the value's own magnitude.
    return math.isclose(printed, exact, rel_tol=5e-4, abs_tol=0.0)


def test_find_runs_reads_each_rows_pair(study):
    runs = find_runs(study)
    assert len(runs) == 12
    for run in runs:
        probes, returns = read_back(run.folder)
        np.testing.assert_array_equal(run.probes, probes)  # float parsing of the same text
        np.testing.assert_array_equal(run.returns, returns)
        assert (run.cosine is not None) == (run.algo == "hapg")


def test_report_end_to_end(study, tmp_path):
    out = tmp_path / "out"
    paths = write_report(study, out, seed=3)
    names = {p.name for p in paths}
    assert names == {
        "figure-CartPole.png",
        "figure-custom-Pendulum-v9.png",
        "diagnostics-CartPole.png",
        "diagnostics-custom-Pendulum-v9.png",
        "figure-all.png",
        "results.md",
    }
    for path in paths:
        assert path.parent == out and path.stat().st_size > 0
        if path.suffix == ".png":
            assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(out.glob("*.tmp*"))  # temp files were renamed
    text = (out / "results.md").read_text()
    sections = dict(re.findall(r"^## (.+?)\n(.*?)(?=^## |\Z)", text, flags=re.S | re.M))
    assert list(sections) == ["CartPole", "custom/Pendulum-v9", "All tasks"]  # Table 1 first

    finals_by_task: dict[str, dict[str, np.ndarray]] = {}
    for env, task in ENVS.items():
        curves = {
            algo: [read_back(study / env.replace("/", "_") / f"{algo}-seed{s}") for s in range(3)]
            for algo in ("hapg", "reinforce")
        }
        everything = curves["hapg"] + curves["reinforce"]
        budget = min(p[-1] for p, _ in everything)
        section = sections[task]
        assert f"Budget: {budget:,.0f} system probes" in section
        finals = {
            algo: np.array([stats.final_return(p[p <= budget], v[p <= budget]) for p, v in cs])
            for algo, cs in curves.items()
        }
        finals_by_task[task] = finals
        initial = np.mean([v[0] for _, v in everything])
        best = max(f.mean() for f in finals.values())
        threshold = initial + 0.8 * (best - initial)
        shown = float(re.search(r"Threshold: (\S+),", section)[1])
        assert close(shown, threshold)
        rows = {
            cells[0]: cells[1:]
            for line in section.splitlines()
            if line.startswith("| hapg") or line.startswith("| reinforce")
            for cells in [[c.strip() for c in line.strip("|").split("|")]]
        }
        assert list(rows) == ["hapg", "reinforce"]
        for algo, cs in curves.items():
            seeds, final_cell, threshold_cell, auc_cell, iqm_cell = rows[algo]
            assert seeds == "3 (0, 1, 2)"
            final = finals[algo]
            ci = stats.bootstrap_ci(final, rng=metric_rng(3, task, algo, "final"))
            for printed, exact in zip(parse_ci(final_cell), (final.mean(), *ci), strict=True):
                assert close(printed, exact)
            auc = np.array(
                [stats.mean_over_budget(p[p <= budget], v[p <= budget], budget) for p, v in cs]
            )
            ci = stats.bootstrap_ci(auc, rng=metric_rng(3, task, algo, "auc"))
            for printed, exact in zip(parse_ci(auc_cell), (auc.mean(), *ci), strict=True):
                assert close(printed, exact)
            ci = stats.stratified_bootstrap_ci([final], rng=metric_rng(3, task, algo, "iqm"))
            for printed, exact in zip(parse_ci(iqm_cell), (stats.iqm(final), *ci), strict=True):
                assert close(printed, exact)
            window = report.THRESHOLD_WINDOW * budget
            reached = [
                stats.probes_to_threshold(p[p <= budget], v[p <= budget], threshold, window)
                for p, v in cs
            ]
            median = np.median([math.inf if r is None else r for r in reached])
            n_reached = sum(r is not None for r in reached)
            if math.isfinite(median):
                assert threshold_cell == f"{median:,.0f} ({n_reached}/3)"
            else:
                assert threshold_cell == f"not reached ({n_reached}/3)"

    tasks = list(ENVS.values())
    xs = [finals_by_task[t]["hapg"] for t in tasks]
    ys = [finals_by_task[t]["reinforce"] for t in tasks]
    line = next(ln for ln in sections["All tasks"].splitlines() if ln.startswith("| P(hapg"))
    cell = line.strip("|").split("|")[2]
    ci = stats.probability_of_improvement_ci(
        xs, ys, rng=metric_rng(3, "improvement", "hapg", "reinforce")
    )
    value = stats.probability_of_improvement(xs, ys)
    for printed, exact in zip(parse_ci(cell), (value, *ci), strict=True):
        assert close(printed, exact)


def test_report_is_deterministic_and_takes_given_thresholds(study, tmp_path):
    first = write_report(study, tmp_path / "a", n_boot=300, thresholds={"CartPole": 30.0})
    second = write_report(study, tmp_path / "b", n_boot=300, thresholds={"CartPole": 30.0})
    for a, b in zip(first, second, strict=True):
        assert a.read_bytes() == b.read_bytes(), a.name
    text = (tmp_path / "a" / "results.md").read_text()
    assert "Threshold: 30 (given)." in text
    assert (study / "report").exists() is False  # out_dir given: nothing written in the study
    write_report(study, n_boot=50)
    assert (study / "report" / "results.md").exists()


def test_report_errors_name_the_folder(tmp_path, study):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match=re.escape(str(empty))):
        write_report(empty)

    run = study / "custom_Pendulum-v9" / "hapg-seed0"
    config = json.loads((run / "config.json").read_text())
    del config["config"]["seed"]
    (run / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match=re.escape(str(run / "config.json"))):
        find_runs(study)
    config["config"]["seed"] = 0
    (run / "config.json").write_text(json.dumps(config))

    progress = (run / "progress.csv").read_text()
    (run / "progress.csv").write_text(progress.replace("rollout/ep_rew_mean", "rollout/other"))
    with pytest.raises(ValueError, match=re.escape(str(run / "progress.csv")) + ".*no rollout"):
        find_runs(study)
    lines = progress.splitlines()
    cells = lines[3].split(",")  # line 4 of the file, a row with a return
    cells[2] = "abc"  # its time/system_probes
    lines[3] = ",".join(cells)
    (run / "progress.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"line 4.*not a number"):
        find_runs(study)
    (run / "progress.csv").write_text(progress)

    twin = study / "copies" / "hapg-seed0"
    twin.mkdir(parents=True)
    for name in ("config.json", "progress.csv"):
        (twin / name).write_text((run / name).read_text())
    with pytest.raises(ValueError, match="seed 0"):
        find_runs(study)


def test_linked_run_folders_are_found_once(tmp_path):
    """A study may link runs it shares with another study; links are followed, loops are not."""
    from hapg.report import _run_sources

    real = tmp_path / "other" / "run"
    real.mkdir(parents=True)
    (real / "config.json").write_text("{}")
    (real / "progress.csv").write_text("")
    study = tmp_path / "study"
    study.mkdir()
    (study / "linked").symlink_to(real)
    (study / "again").symlink_to(real)
    (study / "loop").symlink_to(study)
    assert len(_run_sources(study)) == 1


# --- against a reference -----------------------------------------------------------------------


def test_probes_ratio_by_hand():
    """A reference that rises linearly to 100 over the grid, an algorithm twice as fast: it
    reaches the reference's final return (100) at half the probes. Identical runs leave the
    bootstrap nothing to vary, so the interval is the point."""
    grid = np.linspace(0.0, 100.0, 101)
    reference = np.tile(grid, (4, 1))
    faster = np.tile(np.minimum(2 * grid, 100.0), (3, 1))
    finals = np.full(4, 100.0)
    ratio, (low, high) = stats.probes_ratio_to_reference(grid, faster, reference, finals)
    assert (ratio, low, high) == (0.5, 0.5, 0.5)
    never = np.tile(grid / 2, (3, 1))
    ratio, (low, high) = stats.probes_ratio_to_reference(grid, never, reference, finals)
    assert ratio == low == high == math.inf
    # A trailing window of 10 probes holds 11 grid points: the reference's mean over its last
    # 11 is 95 at the end, below its own final return of 100, so the ratio has no value; the
    # faster one's reaches 100 once its 11 points are all at 100, at g = 60 (not asserted).
    ratio, _ = stats.probes_ratio_to_reference(grid, faster, reference, finals, window=10.0)
    assert math.isnan(ratio)


def test_probes_ratio_interval_holds_the_point_and_is_reproducible():
    rng = np.random.default_rng(0)
    grid = np.linspace(1.0, 100.0, 100)
    ramp = 100 * (1 - np.exp(-grid / 20))
    reference = ramp + rng.normal(0, 5, size=(10, 100))
    other = 100 * (1 - np.exp(-grid / 8)) + rng.normal(0, 5, size=(10, 100))
    finals = reference[:, -10:].mean(axis=1)
    first = stats.probes_ratio_to_reference(grid, other, reference, finals, 2.0, rng=7)
    ratio, (low, high) = first
    assert low <= ratio <= high < 1.0
    assert stats.probes_ratio_to_reference(grid, other, reference, finals, 2.0, rng=7) == first
    with pytest.raises(ValueError, match="do not match"):
        stats.probes_ratio_to_reference(grid, other[:, :5], reference, finals)


def test_performance_profile_by_hand():
    fractions, (low, high) = stats.performance_profile([[0.0, 1.0], [2.0]], [0.5, 1.5, 3.0])
    np.testing.assert_allclose(fractions, [2 / 3, 1 / 3, 0.0])
    assert np.all(low <= fractions) and np.all(fractions <= high)
    assert low[-1] == high[-1] == 0.0


def test_report_against_a_reference(study, tmp_path):
    out = tmp_path / "out"
    paths = write_report(study, out, seed=3, n_boot=300, reference="reinforce")
    assert {p.name for p in paths} >= {"profiles.png", "results.md"}
    text = (out / "results.md").read_text()
    assert "## Against reinforce" in text
    runs = find_runs(study)
    tasks, comparisons = summarise(runs, seed=3, n_boot=300, reference="reinforce")
    # Only comparisons with the reference, with it second.
    assert {(c.algo, c.other) for c in comparisons} == {("hapg", "reinforce")}
    for t in tasks:
        ref = t.algos["reinforce"]
        # The ratio by hand, with a plain loop over the report's grid: the first grid point at
        # which a mean curve, averaged over the grid points of the trailing 2 % of the grid,
        # reaches the reference's mean final return; hapg's over the reference's.
        g = t.grid
        width = report.THRESHOLD_WINDOW * g[-1]

        def first_reach(curves, target, g=g, width=width):
            mean = curves.mean(axis=0)
            for probes in g:
                trailing = mean[(g >= probes - width * (1 + 1e-12)) & (g <= probes)]
                if trailing.mean() >= target:
                    return probes
            return math.inf

        target = ref.final.mean()
        theirs = first_reach(ref.curves, target)
        assert math.isfinite(theirs)  # the fixture's reference does reach its own final
        assert ref.ratio_to_reference is not None and ref.ratio_to_reference[0] == 1.0
        hapg_ratio = t.algos["hapg"].ratio_to_reference
        assert hapg_ratio is not None and math.isfinite(hapg_ratio[0])
        assert hapg_ratio[0] == first_reach(t.algos["hapg"].curves, target) / theirs
        # Normalized by hand from the runs' own files: R0 the mean first return, R_ref the
        # reference's mean final return over the last 10 % of the task's budget.
        task_runs = [r for r in runs if r.task == t.task]
        r0 = np.mean([read_back(r.folder)[1][0] for r in task_runs])
        end = min(read_back(r.folder)[0][-1] for r in task_runs)

        def final(folder, end=end):
            p, v = read_back(folder)
            p, v = p[p <= end], v[p <= end]
            return v[p >= p[-1] - 0.1 * p[-1]].mean()

        r_ref = np.mean([final(r.folder) for r in task_runs if r.algo == "reinforce"])
        for a in t.algos.values():
            expected = [(final(r.folder) - r0) / (r_ref - r0) for r in a.runs]
            np.testing.assert_allclose(a.normalized, expected, rtol=1e-12)
    [hapg_row] = [g for g in aggregate(tasks, "reinforce", seed=3, n_boot=300) if g.algo == "hapg"]
    pooled = np.concatenate([t.algos["hapg"].normalized for t in tasks])
    assert hapg_row.iqm == stats.iqm(pooled)  # the same values, the same function
    assert hapg_row.ci[0] <= hapg_row.iqm <= hapg_row.ci[1]
    with pytest.raises(ValueError, match="no run is 'ppo'"):
        summarise(runs, reference="ppo")
