//! garage's linear feature baseline, as hapg/baselines.py defines it: the features of a step,
//! the ridge fit of their weights to the Ψ targets, and the predictions; and the discounted
//! sums Ψ is made of ([`reward_to_go`]).
//!
//! Step `h` with observation `o` has the features `φ = [c, c², t, t², t³, 1]`, with
//! `c = clip(o, −10, 10)` and `t = h / 100`. The fit solves `(ΦᵀΦ + λI) w = Φᵀy` by Cholesky,
//! multiplying λ by 10 until the factorization succeeds and `w` is finite, at most `attempts`
//! times. When a batch has fewer rows `N` than features `F` it solves the same system in its
//! dual form, `w = Φᵀ(ΦΦᵀ + λI)⁻¹y` (an identity of the ridge solution), which costs
//! `N²F/2 + N³/6` multiply-adds instead of `F²N/2 + F³/6`: the form of smaller cost runs.

use crate::batch::check_lengths;
use crate::error::{check_finite, Error, Result};
use crate::ridge::{cholesky_solve, cholesky_upper, syrk_upper};
use crate::scratch::Scratch;

/// The steps of a batch the baseline reads: `n` observations of `obs_dim` values (row-major)
/// and each one's step index `h` within its trajectory.
#[derive(Clone, Copy)]
pub struct Steps<'a> {
    /// Row-major `(n, obs_dim)`.
    pub obs: &'a [f64],
    /// Values per observation.
    pub obs_dim: usize,
    /// `h` of each row, `(n,)`.
    pub step_index: &'a [i64],
}

impl Steps<'_> {
    /// Rows.
    pub fn len(&self) -> usize {
        self.step_index.len()
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.step_index.is_empty()
    }

    /// Checks the shapes, and that every observation is finite (a clipped infinity would be a
    /// finite feature, but it means the simulation broke down, so it is refused too).
    fn check(&self) -> Result<()> {
        let n = self.len();
        if self.obs.len() != n * self.obs_dim {
            return Err(Error::Shape {
                arg: "obs",
                expected: format!("({n}, {}) to match step_index", self.obs_dim),
                got: format!("{} values", self.obs.len()),
            });
        }
        if let Some(i) = self.step_index.iter().position(|&h| h < 0) {
            return Err(Error::Value {
                arg: "step_index",
                msg: format!(
                    "entry {i} is {}, expected a step index ≥ 0",
                    self.step_index[i]
                ),
            });
        }
        check_finite("obs", self.obs)
    }

    /// φ of row `k` into `row` (length [`feature_count`]).
    #[inline]
    fn features_into(&self, k: usize, row: &mut [f64]) {
        let d = self.obs_dim;
        let (c, rest) = row.split_at_mut(d);
        let (c2, t) = rest.split_at_mut(d);
        for ((c, c2), o) in c.iter_mut().zip(c2.iter_mut()).zip(&self.obs[k * d..][..d]) {
            *c = o.clamp(-10.0, 10.0);
            *c2 = *c * *c;
        }
        let h = self.step_index[k] as f64 / 100.0;
        t.copy_from_slice(&[h, h * h, h * h * h, 1.0]);
    }
}

/// Features per observation of `obs_dim` values: `2·obs_dim + 4`.
pub fn feature_count(obs_dim: usize) -> usize {
    2 * obs_dim + 4
}

/// Σ x_i y_i in four interleaved chains of plain multiplies and adds (vectorized on every
/// CPU), then the remainder. Not ridge.rs's fused one: outside a function compiled for FMA,
/// `mul_add` is a call to libm's `fma`, and the predictions and Φᵀα run in plain code.
fn dot(x: &[f64], y: &[f64]) -> f64 {
    let mut sums = [0.0f64; 4];
    let (xs, ys) = (x.chunks_exact(4), y.chunks_exact(4));
    let tail: f64 = xs
        .remainder()
        .iter()
        .zip(ys.remainder())
        .fold(0.0, |s, (a, b)| s + a * b);
    for (a, b) in xs.zip(ys) {
        for l in 0..4 {
            sums[l] += a[l] * b[l];
        }
    }
    (sums[0] + sums[1]) + (sums[2] + sums[3]) + tail
}

/// Checks λ and the number of attempts.
fn check_regularization(reg_coeff: f64, attempts: usize) -> Result<()> {
    if !(reg_coeff > 0.0 && reg_coeff.is_finite()) {
        return Err(Error::Value {
            arg: "reg_coeff",
            msg: format!("expected a positive finite λ, got {reg_coeff}"),
        });
    }
    if attempts == 0 {
        return Err(Error::Value {
            arg: "attempts",
            msg: "expected at least one attempt".into(),
        });
    }
    Ok(())
}

/// The ridge weights `w` of the features of `steps` fitted to `targets`, or `None` when the
/// system is not positive definite (or `w` not finite) at every λ tried: λ = `reg_coeff`,
/// then ten times as much, `attempts` values in all.
pub fn fit(
    steps: &Steps<'_>,
    targets: &[f64],
    reg_coeff: f64,
    attempts: usize,
) -> Result<Option<Vec<f64>>> {
    steps.check()?;
    let n = steps.len();
    if targets.len() != n {
        return Err(Error::Shape {
            arg: "targets",
            expected: format!("({n},)"),
            got: format!("({},)", targets.len()),
        });
    }
    check_finite("targets", targets)?;
    check_regularization(reg_coeff, attempts)?;
    let f = feature_count(steps.obs_dim);
    let (nf, ff) = (n as f64, f as f64);
    let primal_cost = ff * ff * nf / 2.0 + ff * ff * ff / 6.0;
    let dual_cost = nf * nf * ff / 2.0 + nf * nf * nf / 6.0;
    let regs = (0..attempts).scan(reg_coeff, |reg, _| {
        let this = *reg;
        *reg *= 10.0;
        Some(this)
    });
    if primal_cost <= dual_cost {
        Ok(fit_primal(steps, targets, f, regs))
    } else {
        Ok(fit_dual(steps, targets, f, regs))
    }
}

/// `(ΦᵀΦ + λI) w = Φᵀy`.
fn fit_primal(
    steps: &Steps<'_>,
    targets: &[f64],
    f: usize,
    regs: impl Iterator<Item = f64>,
) -> Option<Vec<f64>> {
    let mut gram = Scratch::zeros(f * f);
    let mut rhs = vec![0.0; f];
    syrk_upper(&mut gram, f, f, steps.len(), false, |k, row| {
        steps.features_into(k, row);
        // Φᵀy on the way, while the row is in cache.
        for (r, x) in rhs.iter_mut().zip(row.iter()) {
            *r += x * targets[k];
        }
    });
    solve_regularized(&gram, f, &rhs, regs, |w| w)
}

/// `w = Φᵀα` with `(ΦΦᵀ + λI) α = y`.
fn fit_dual(
    steps: &Steps<'_>,
    targets: &[f64],
    f: usize,
    regs: impl Iterator<Item = f64>,
) -> Option<Vec<f64>> {
    let n = steps.len();
    // Φᵀ, row-major (f, n): the rows the SYRK of ΦΦᵀ reads, and the rows of w = Φᵀα. Φ's rows
    // are made in tiles and transposed tile by tile (a row-by-row scatter misses the cache on
    // every write).
    const TILE: usize = 32;
    // Every entry of both is set before it is read.
    let mut phi_t = Scratch::unset(f * n);
    let mut tile = Scratch::unset(TILE * f);
    for k0 in (0..n).step_by(TILE) {
        let rows = TILE.min(n - k0);
        for (k, row) in tile.chunks_exact_mut(f).take(rows).enumerate() {
            steps.features_into(k0 + k, row);
        }
        for (j, out) in phi_t.chunks_exact_mut(n).enumerate() {
            for (k, x) in out[k0..k0 + rows].iter_mut().enumerate() {
                *x = tile[k * f + j];
            }
        }
    }
    let mut kernel = Scratch::zeros(n * n);
    syrk_upper(&mut kernel, n, n, f, false, |j, out| {
        out.copy_from_slice(&phi_t[j * n..][..n]);
    });
    solve_regularized(&kernel, n, targets, regs, |alpha| {
        (0..f).map(|j| dot(&phi_t[j * n..][..n], &alpha)).collect()
    })
}

/// Garage's fallback: for each λ of `regs` in turn, solves `(A + λI) x = b` (A's upper
/// triangle, column-major `m × m`) by Cholesky, and returns `weights(x)` as soon as the
/// factorization succeeds and those weights are finite; None if no λ does.
fn solve_regularized(
    a: &[f64],
    m: usize,
    b: &[f64],
    regs: impl Iterator<Item = f64>,
    weights: impl Fn(Vec<f64>) -> Vec<f64>,
) -> Option<Vec<f64>> {
    for reg in regs {
        let mut system = Scratch::unset(m * m);
        system.copy_from_slice(&a[..m * m]);
        for i in 0..m {
            system[i + i * m] += reg;
        }
        if cholesky_upper(&mut system, m) {
            let mut x = b.to_vec();
            cholesky_solve(&system, m, &mut x);
            let w = weights(x);
            if w.iter().all(|v| v.is_finite()) {
                return Some(w);
            }
        }
    }
    None
}

/// `φ(s_h, h)·w` for every row of `steps`.
pub fn predict(steps: &Steps<'_>, weights: &[f64]) -> Result<Vec<f64>> {
    steps.check()?;
    let f = feature_count(steps.obs_dim);
    if weights.len() != f {
        return Err(Error::Shape {
            arg: "weights",
            expected: format!("({f},) for observations of {} values", steps.obs_dim),
            got: format!("({},)", weights.len()),
        });
    }
    check_finite("weights", weights)?;
    let mut row = vec![0.0; f];
    Ok((0..steps.len())
        .map(|k| {
            steps.features_into(k, &mut row);
            dot(&row, weights)
        })
        .collect())
}

/// `G_h = Σ_{i≥h} γ^{i−h} r_i` within each trajectory, by the backward recursion
/// `G_h = r_h + γ G_{h+1}` (plain multiply and add, the same roundings as the Python loop
/// it replaced).
pub fn reward_to_go(rewards: &[f64], lengths: &[i64], gamma: f64) -> Result<Vec<f64>> {
    check_lengths(lengths, rewards.len())?;
    if !(0.0..=1.0).contains(&gamma) {
        return Err(Error::Value {
            arg: "gamma",
            msg: format!("expected a discount in [0, 1], got {gamma}"),
        });
    }
    let mut to_go = vec![0.0; rewards.len()];
    let mut end = rewards.len();
    for &length in lengths.iter().rev() {
        let start = end - length as usize;
        let mut running = 0.0;
        for h in (start..end).rev() {
            running = rewards[h] + gamma * running;
            to_go[h] = running;
        }
        end = start;
    }
    Ok(to_go)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_values::values;

    fn steps_of(obs: &[f64], obs_dim: usize, step_index: &[i64]) -> Steps<'static> {
        Steps {
            obs: Vec::leak(obs.to_vec()),
            obs_dim,
            step_index: Vec::leak(step_index.to_vec()),
        }
    }

    #[test]
    fn the_primal_and_dual_forms_give_the_same_ridge_solution() {
        // 40 rows and 44 features: both forms are near their crossover, and both are solved.
        let (n, d) = (40, 20);
        let obs = values(n * d, 1);
        let step_index: Vec<i64> = (0..n as i64).map(|h| (h * 7) % 100).collect();
        let steps = steps_of(&obs, d, &step_index);
        let targets = values(n, 2);
        let f = feature_count(d);
        let lambda = 1e-2;
        let regs = || [lambda].into_iter();
        let primal = fit_primal(&steps, &targets, f, regs()).unwrap();
        let dual = fit_dual(&steps, &targets, f, regs()).unwrap();
        // Both solve (a PSD matrix + λI) systems, so their eigenvalues lie in [λ, trace]:
        // κ ≤ trace/λ for either, and trace(ΦᵀΦ) = trace(ΦΦᵀ) = Σ φ². A Cholesky solve of an
        // m × m system is good to κ·m·γ_{3m+1} relative (Higham, Thm 10.4 with
        // ‖|Uᵀ||U|‖ ≤ m‖A‖). The two may differ by both errors; the dual's product w = Φᵀα
        // can amplify α's error by ‖Φ‖‖α‖/‖w‖, which this bound does not cover (it is small
        // for this system, whose w is not a near-cancellation).
        let mut row = vec![0.0; f];
        let trace: f64 = (0..n)
            .map(|k| {
                steps.features_into(k, &mut row);
                row.iter().map(|x| x * x).sum::<f64>()
            })
            .sum::<f64>()
            + f as f64 * lambda;
        let kappa = trace / lambda;
        let gamma =
            |m: usize| m as f64 * f64::EPSILON / 2.0 / (1.0 - m as f64 * f64::EPSILON / 2.0);
        let tol = kappa * (f as f64 * gamma(3 * f + 1) + n as f64 * gamma(3 * n + 1));
        assert!(
            tol < 1e-6,
            "the test system should be well enough conditioned: {tol}"
        );
        let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        let diff: Vec<f64> = primal.iter().zip(&dual).map(|(a, b)| a - b).collect();
        assert!(
            norm(&diff) <= tol * norm(&primal),
            "{} vs {} (tolerance {tol})",
            norm(&diff),
            norm(&primal)
        );
    }

    #[test]
    fn a_fit_does_not_depend_on_what_its_reused_buffers_held() {
        // The fit takes its buffers from the thread's spares (crate::scratch). Fill every
        // spare with NaN, of many sizes, and both forms must give the bits of a fit that
        // found none.
        let d = 20;
        let f = feature_count(d);
        for n in [12, 40, 300] {
            let obs = values(n * d, 3);
            let step_index: Vec<i64> = (0..n as i64).map(|h| h % 50).collect();
            let steps = steps_of(&obs, d, &step_index);
            let targets = values(n, 4);
            let run = || {
                let regs = || [1e-5, 1e-4].into_iter();
                (
                    fit_primal(&steps, &targets, f, regs()).unwrap(),
                    fit_dual(&steps, &targets, f, regs()).unwrap(),
                )
            };
            let fresh = run();
            crate::scratch::fill_spares_with_nan(|i| 1 << (i % 18));
            let again = run();
            let bits = |x: &[f64]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&fresh.0), bits(&again.0), "n = {n}: primal");
            assert_eq!(bits(&fresh.1), bits(&again.1), "n = {n}: dual");
        }
    }

    #[test]
    fn a_system_singular_at_every_regularization_has_no_fit() {
        // t = 2³³ at every row: (2¹³⁶ + λ) − (2⁶⁸)² = 0 exactly (see tests/test_sampling.py).
        let steps = steps_of(&[0.0; 16], 1, &[100 << 33; 16]);
        assert_eq!(fit(&steps, &[1.0; 16], 1e-5, 5), Ok(None));
        assert!(fit(&steps, &[1.0; 16], 2f64.powi(90), 1).unwrap().is_some());
    }

    #[test]
    fn reward_to_go_sums_within_each_trajectory() {
        let g = reward_to_go(&[1.0, 2.0, 3.0, 4.0], &[3, 1], 0.5).unwrap();
        assert_eq!(
            g,
            vec![1.0 + 0.5 * (2.0 + 0.5 * 3.0), 2.0 + 0.5 * 3.0, 3.0, 4.0]
        );
        assert!(reward_to_go(&[1.0], &[2], 0.5).is_err());
        assert!(reward_to_go(&[1.0], &[1], 1.5).is_err());
    }
}
