//! The core's derivatives against central finite differences, and its batching against
//! per-trajectory composition.
//!
//! Tolerances. A central difference with step h has truncation error h²/6·|f'''| and rounding
//! error about ε·|f|/h (ε = 2.2e-16). Every test below uses Richardson's extrapolation
//! D = (4·D(h/2) − D(h))/3 with h = 1e-3, whose truncation error is h⁴/480·|f⁽⁵⁾| ≈
//! 2e-15·|f⁽⁵⁾| and whose rounding error is about 3ε·|f|/h ≈ 7e-13·|f|. The rounding is the
//! larger: f is a sum over the batch's rows (up to 2,705 in the chunked case), so |f| can be
//! thousands of times the derivatives' scale, the larger of 1 and the exact value's size, and
//! the rounding then reaches up to about 1e-9 of that scale. TOL = 1e-8 of it is above that, and
//! far below what a defect moves a derivative by: a wrong or missing term moves it by order one.

use hapg_core::policy::Head;
use hapg_core::{CategoricalPolicy, GaussianPolicy, Policy};

/// SplitMix64, so the tests need no random-number crate.
struct Rng(u64);
impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [-1, 1).
    fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }
    fn vec(&mut self, n: usize, scale: f64) -> Vec<f64> {
        (0..n).map(|_| scale * self.uniform()).collect()
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}

const TOL: f64 = 1e-8;
/// For two computations of the same sums in other orders (a batched call against its
/// definition from separate calls): no truncation, only rounding. Recursive summation of n
/// terms errs by at most (n − 1)·ε·Σ|terms|; here n is at most a few hundred rows, and the
/// terms, of order one to ten, sum to at most a few hundred times the result's scale, so the
/// error stays below about 1e-12 of it. 1e-11 leaves a factor of 10.
const ROUNDING_TOL: f64 = 1e-11;

fn assert_close(what: &str, exact: &[f64], approx: &[f64]) {
    assert_within(what, exact, approx, TOL);
}

fn assert_same_sums(what: &str, exact: &[f64], approx: &[f64]) {
    assert_within(what, exact, approx, ROUNDING_TOL);
}

fn assert_within(what: &str, exact: &[f64], approx: &[f64], tol: f64) {
    let scale = exact.iter().fold(1.0_f64, |m, x| m.max(x.abs()));
    for (i, (e, a)) in exact.iter().zip(approx).enumerate() {
        assert!(
            (e - a).abs() <= tol * scale,
            "{what}[{i}]: exact {e}, other {a}, scale {scale}, tolerance {tol}"
        );
    }
}

/// Richardson-extrapolated central difference of `f` along `u` at `x`.
fn directional<F: Fn(&[f64]) -> Vec<f64>>(f: &F, x: &[f64], u: &[f64]) -> Vec<f64> {
    let central = |h: f64| {
        let plus: Vec<f64> = x.iter().zip(u).map(|(a, b)| a + h * b).collect();
        let minus: Vec<f64> = x.iter().zip(u).map(|(a, b)| a - h * b).collect();
        let (fp, fm) = (f(&plus), f(&minus));
        fp.iter()
            .zip(&fm)
            .map(|(p, m)| (p - m) / (2.0 * h))
            .collect::<Vec<f64>>()
    };
    let (d1, d2) = (central(1e-3), central(5e-4));
    d1.iter()
        .zip(&d2)
        .map(|(a, b)| (4.0 * b - a) / 3.0)
        .collect()
}

fn unit(d: usize, i: usize) -> Vec<f64> {
    let mut e = vec![0.0; d];
    e[i] = 1.0;
    e
}

struct Case<A> {
    theta: Vec<f64>,
    obs: Vec<f64>,
    n: usize,
    actions: Vec<A>,
    weights: Vec<f64>,
    lengths: Vec<i64>,
    v: Vec<f64>,
}

fn lengths_for(rng: &mut Rng, n: usize, max_len: usize) -> Vec<i64> {
    let mut lengths = Vec::new();
    let mut left = n;
    while left > 0 {
        let len = 1 + rng.below(max_len.min(left));
        lengths.push(len as i64);
        left -= len;
    }
    lengths
}

fn gaussian_case(
    rng: &mut Rng,
    hidden: &[usize],
    n: usize,
    max_len: usize,
) -> (GaussianPolicy, Case<f64>) {
    let (obs_dim, act_dim) = (3, 2);
    let policy = Policy::gaussian(obs_dim, hidden, act_dim).unwrap();
    let d = policy.num_params();
    let case = Case {
        theta: rng.vec(d, 0.8),
        obs: rng.vec(n * obs_dim, 1.5),
        n,
        actions: rng.vec(n * act_dim, 1.5),
        weights: rng.vec(n, 2.0),
        lengths: lengths_for(rng, n, max_len),
        v: rng.vec(d, 1.0),
    };
    (policy, case)
}

fn categorical_case(
    rng: &mut Rng,
    hidden: &[usize],
    n: usize,
    max_len: usize,
) -> (CategoricalPolicy, Case<usize>) {
    let (obs_dim, n_actions) = (3, 4);
    let policy = Policy::categorical(obs_dim, hidden, n_actions).unwrap();
    let d = policy.num_params();
    let case = Case {
        theta: rng.vec(d, 0.8),
        obs: rng.vec(n * obs_dim, 1.5),
        n,
        actions: (0..n).map(|_| rng.below(n_actions)).collect(),
        weights: rng.vec(n, 2.0),
        lengths: lengths_for(rng, n, max_len),
        v: rng.vec(d, 1.0),
    };
    (policy, case)
}

fn check_derivatives<H: Head>(policy: &Policy<H>, c: &Case<H::Action>) {
    let d = policy.num_params();
    let shape = [c.n, policy.obs_dim()];
    let params = |theta: &[f64]| policy.params("theta", theta.to_vec()).unwrap();
    let theta = params(&c.theta);
    let surrogate = |theta: &[f64]| {
        let lp = policy
            .log_prob(&params(theta), &c.obs, &shape, &c.actions)
            .unwrap();
        vec![lp.iter().zip(&c.weights).map(|(l, w)| l * w).sum::<f64>()]
    };
    let grad = |theta: &[f64]| {
        policy
            .grad(
                &params(theta),
                &c.obs,
                &shape,
                &c.actions,
                &c.weights,
                &[c.n],
            )
            .unwrap()
    };

    let g = grad(&c.theta);
    let fd: Vec<f64> = (0..d)
        .map(|i| directional(&surrogate, &c.theta, &unit(d, i))[0])
        .collect();
    assert_close("grad", &g, &fd);

    let hv = policy
        .hvp(&theta, &c.obs, &shape, &c.actions, &c.weights, &[c.n], &c.v)
        .unwrap();
    assert_close("hvp", &hv, &directional(&grad, &c.theta, &c.v));

    // hapg_terms against its definition built from separate calls, one trajectory at a time:
    // δ = Σ_τ c_τ g_τ + H v with c_τ = Σ_{h∈τ} ∇ℓ_h · v.
    let (g2, delta) = policy
        .hapg_terms(
            &theta,
            &c.obs,
            &shape,
            &c.actions,
            &c.weights,
            &[c.n],
            &c.lengths,
            &c.v,
        )
        .unwrap();
    assert_same_sums("hapg_terms g", &g, &g2);
    let mut expected = hv.clone();
    let mut start = 0;
    let width = policy.head().action_width();
    for &len in &c.lengths {
        let (s, e) = (start, start + len as usize);
        let obs = &c.obs[s * shape[1]..e * shape[1]];
        let acts = &c.actions[s * width..e * width];
        let tshape = [e - s, shape[1]];
        let score = policy
            .grad(&theta, obs, &tshape, acts, &vec![1.0; e - s], &[e - s])
            .unwrap();
        let c_tau: f64 = score.iter().zip(&c.v).map(|(a, b)| a * b).sum();
        let g_tau = policy
            .grad(&theta, obs, &tshape, acts, &c.weights[s..e], &[e - s])
            .unwrap();
        expected
            .iter_mut()
            .zip(&g_tau)
            .for_each(|(x, g)| *x += c_tau * g);
        start = e;
    }
    assert_same_sums("hapg_terms delta", &expected, &delta);
}

#[test]
fn gaussian_derivatives_match_finite_differences() {
    let mut rng = Rng(1);
    for hidden in [vec![], vec![5], vec![6, 4]] {
        let (policy, case) = gaussian_case(&mut rng, &hidden, 9, 4);
        check_derivatives(&policy, &case);
    }
}

#[test]
fn categorical_derivatives_match_finite_differences() {
    let mut rng = Rng(2);
    for hidden in [vec![], vec![5], vec![6, 4]] {
        let (policy, case) = categorical_case(&mut rng, &hidden, 9, 4);
        check_derivatives(&policy, &case);
    }
}

/// Batches of several chunks, with trajectories that cross chunk borders, still agree with
/// per-trajectory composition; and the result is the same to the bit for 1 and 2 threads.
#[test]
fn multi_chunk_batches_are_exact_and_thread_count_independent() {
    let mut rng = Rng(3);
    // More chunks than groups, so that groups hold several chunks.
    let n = (hapg_core::parallel::MAX_GROUPS + 5) * hapg_core::parallel::CHUNK + 17;
    let (policy, case) = gaussian_case(&mut rng, &[7], n, 600);
    check_derivatives(&policy, &case);
    let shape = [case.n, policy.obs_dim()];
    let theta = policy.params("theta", case.theta.clone()).unwrap();
    let run = || {
        policy
            .hapg_terms(
                &theta,
                &case.obs,
                &shape,
                &case.actions,
                &case.weights,
                &[n],
                &case.lengths,
                &case.v,
            )
            .unwrap()
    };
    hapg_core::parallel::set_num_threads(1);
    let one = run();
    hapg_core::parallel::set_num_threads(2);
    let two = run();
    assert_eq!(one, two);
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    let policy = Policy::gaussian(3, &[4], 2).unwrap();
    let d = policy.num_params();
    let err = policy.params("theta", vec![0.1; d - 1]).unwrap_err();
    assert!(
        err.to_string().starts_with("theta: expected shape"),
        "{err}"
    );
    let mut nan = vec![0.1; d];
    nan[3] = f64::NAN;
    let err = policy.params("theta", nan).unwrap_err();
    assert!(err.to_string().contains("index 3"), "{err}");
    let theta = policy.params("theta", vec![0.1; d]).unwrap();
    let obs = vec![0.0; 6];
    let err = policy
        .log_prob(&theta, &obs, &[3, 2], &[0.0; 4])
        .unwrap_err();
    assert!(
        err.to_string().starts_with("obs: expected shape (N, 3)"),
        "{err}"
    );
    let mut bad = obs.clone();
    bad[4] = f64::NAN;
    let err = policy
        .log_prob(&theta, &bad, &[2, 3], &[0.0; 4])
        .unwrap_err();
    assert!(err.to_string().contains("index 4"), "{err}");
    let v = vec![0.0; d];
    let err = policy
        .hapg_terms(
            &theta,
            &obs,
            &[2, 3],
            &[0.0; 4],
            &[1.0, 1.0],
            &[2],
            &[3],
            &v,
        )
        .unwrap_err();
    assert!(err.to_string().starts_with("lengths:"), "{err}");
    let err = policy
        .hvp(&theta, &obs, &[2, 3], &[0.0; 4], &[1.0, 1.0], &[2], &v[1..])
        .unwrap_err();
    assert!(err.to_string().starts_with("v: expected shape"), "{err}");
    assert!(Policy::gaussian(3, &[0], 2).is_err());
    assert!(Policy::gaussian(1 << 40, &[], 4).is_err());
    // The core checks actions itself, not only the Python bindings.
    let err = policy
        .log_prob(&theta, &obs, &[2, 3], &[0.0; 3])
        .unwrap_err();
    assert!(
        err.to_string()
            .starts_with("actions: expected shape (2, 2)"),
        "{err}"
    );
    let err = policy
        .log_prob(&theta, &obs, &[2, 3], &[0.0, 0.0, f64::NAN, 0.0])
        .unwrap_err();
    assert!(
        err.to_string()
            .starts_with("actions: entries must be finite"),
        "{err}"
    );
    let cat = Policy::categorical(3, &[], 4).unwrap();
    let cat_theta = cat.params("theta", vec![0.0; cat.num_params()]).unwrap();
    let err = cat
        .log_prob(&cat_theta, &obs, &[2, 3], &[0, 4])
        .unwrap_err();
    assert!(err.to_string().contains("entry 1 is 4"), "{err}");
}

/// `hapg_correction` is the sum of one-trajectory `hapg_terms` deltas, each at θ_prev + a_τ v:
/// every trajectory's Δ comes from the same bits either way, so the two differ only in the
/// order of the additions over trajectories, at most 2n·ε·Σ|Δ_τ| apart (Higham §4.2). Its
/// bits do not depend on the thread count.
#[test]
fn hapg_correction_evaluates_each_trajectory_at_its_own_theta() {
    let mut rng = Rng(11);
    let n = 3 * hapg_core::parallel::CHUNK + 40;
    // A second layer wider than FEW, so that the reverse pass reads its weights' copy; fixed
    // lengths, so that some trajectories lie inside a chunk (only δ is wanted of them), some
    // cross chunk borders, one is over a chunk long, and one has no more than FEW rows.
    let (policy, mut case) = gaussian_case(&mut rng, &[8, 7], n, 150);
    case.lengths = vec![2, 141, 3, 130, 60, 88];
    assert_eq!(case.lengths.iter().sum::<i64>() as usize, n);
    let obs_dim = policy.obs_dim();
    let alphas: Vec<f64> = case
        .lengths
        .iter()
        .map(|_| 0.5 + 0.5 * rng.uniform())
        .collect();
    let run = || {
        policy
            .hapg_correction(
                &case.theta,
                &case.v,
                &alphas,
                &case.obs,
                &[n, obs_dim],
                &case.actions,
                &case.weights,
                &[n],
                &case.lengths,
            )
            .unwrap()
    };
    hapg_core::parallel::set_num_threads(1);
    let one = run();
    hapg_core::parallel::set_num_threads(2);
    let two = run();
    assert_eq!(one, two);
    let d = policy.num_params();
    let (mut expected, mut magnitude) = (vec![0.0; d], vec![0.0; d]);
    let mut start = 0;
    for (&len, &alpha) in case.lengths.iter().zip(&alphas) {
        let rows = start..start + len as usize;
        let at: Vec<f64> = case
            .theta
            .iter()
            .zip(&case.v)
            .map(|(t, v)| t + alpha * v)
            .collect();
        let theta = policy.params("theta", at).unwrap();
        let (_, delta) = policy
            .hapg_terms(
                &theta,
                &case.obs[rows.start * obs_dim..rows.end * obs_dim],
                &[rows.len(), obs_dim],
                &case.actions[rows.start * 2..rows.end * 2],
                &case.weights[rows.clone()],
                &[rows.len()],
                &[len],
                &case.v,
            )
            .unwrap();
        for i in 0..d {
            expected[i] += delta[i];
            magnitude[i] += delta[i].abs();
        }
        start = rows.end;
    }
    let bound = 2.0 * case.lengths.len() as f64 * f64::EPSILON;
    for i in 0..d {
        assert!(
            (one[i] - expected[i]).abs() <= bound * magnitude[i],
            "entry {i}: {} vs {}",
            one[i],
            expected[i]
        );
    }
    let err = policy
        .hapg_correction(
            &case.theta,
            &case.v,
            &alphas[1..],
            &case.obs,
            &[n, obs_dim],
            &case.actions,
            &case.weights,
            &[n],
            &case.lengths,
        )
        .unwrap_err();
    assert!(
        err.to_string().starts_with("alphas: expected shape"),
        "{err}"
    );
}

/// Ψ_h = Σ_{i≥h} κ^{i−h} w_i u_i − w_h b_h on each trajectory, by the explicit sums (w = 1 for
/// the plain Ψ).
fn psi_by_definition(lengths: &[i64], u: &[f64], b: &[f64], kappa: f64, w: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; u.len()];
    let mut start = 0;
    for &len in lengths {
        let end = start + len as usize;
        for h in start..end {
            let future: f64 = (h..end)
                .map(|i| kappa.powi((i - h) as i32) * w[i] * u[i])
                .sum();
            out[h] = future - w[h] * b[h];
        }
        start = end;
    }
    out
}

/// `importance_terms` against its definition: log ω from separate `log_prob` calls at θ and θ',
/// Ψ and Ψ̃ by the explicit sums, and g and a against Richardson differences of
/// Σ_h Ψ_h ℓ_h(θ) at θ and of Σ_h Ψ̃_h ℓ_h(x) at x = θ' (Ψ̃ held fixed): within TOL.
fn check_importance<H: Head>(policy: &Policy<H>, c: &Case<H::Action>, per_decision: bool) {
    let d = policy.num_params();
    let shape = [c.n, policy.obs_dim()];
    let params = |theta: &[f64]| policy.params("theta", theta.to_vec()).unwrap();
    let anchor: Vec<f64> = c.theta.iter().zip(&c.v).map(|(t, v)| t + 0.3 * v).collect();
    let rewards = c.weights.clone();
    let baseline: Vec<f64> = c.weights.iter().map(|w| 0.3 * w * w - 0.2).collect();
    let kappa = 0.9;
    let log_prob = |theta: &[f64]| {
        policy
            .log_prob(&params(theta), &c.obs, &shape, &c.actions)
            .unwrap()
    };
    let (lp, lq) = (log_prob(&c.theta), log_prob(&anchor));
    // log ω by its definition, and the weight of each row.
    let (mut log_w, mut w_row) = (Vec::new(), Vec::new());
    let mut start = 0;
    for &len in &c.lengths {
        let end = start + len as usize;
        let mut sum = 0.0;
        for h in start..end {
            sum += lq[h] - lp[h];
            if per_decision {
                log_w.push(sum);
                w_row.push(sum.exp());
            }
        }
        if !per_decision {
            log_w.push(sum);
            w_row.extend(std::iter::repeat_n(sum.exp(), end - start));
        }
        start = end;
    }
    let ones = vec![1.0; c.n];
    let psi = psi_by_definition(&c.lengths, &rewards, &baseline, kappa, &ones);
    let psi_tilde = if per_decision {
        psi_by_definition(&c.lengths, &rewards, &baseline, kappa, &w_row)
    } else {
        psi.iter().zip(&w_row).map(|(p, w)| p * w).collect()
    };
    let weighting = hapg_core::Weighting {
        per_decision,
        ..Default::default()
    };
    let terms = policy
        .importance_terms(
            &params(&c.theta),
            &anchor,
            &c.obs,
            &shape,
            &c.actions,
            &rewards,
            &[c.n],
            &baseline,
            &[c.n],
            &c.lengths,
            kappa,
            weighting,
        )
        .unwrap();
    // The same sums of log-probability differences two ways: no differencing, rounding only.
    assert_same_sums("log weights", &log_w, &terms.log_weights);
    let surrogate = |seeds: &[f64]| {
        let seeds = seeds.to_vec();
        move |theta: &[f64]| vec![log_prob(theta).iter().zip(&seeds).map(|(l, s)| l * s).sum()]
    };
    let fd = |f: &dyn Fn(&[f64]) -> Vec<f64>, at: &[f64]| -> Vec<f64> {
        (0..d)
            .map(|i| directional(&f, at, &unit(d, i))[0])
            .collect()
    };
    assert_close("g", &fd(&surrogate(&psi), &c.theta), &terms.g);
    assert_close("a", &fd(&surrogate(&psi_tilde), &anchor), &terms.a);
    let lw = policy
        .log_weights(
            &params(&c.theta),
            &anchor,
            &c.obs,
            &shape,
            &c.actions,
            &c.lengths,
            per_decision,
        )
        .unwrap();
    assert_eq!(lw, terms.log_weights, "log_weights: the same bits");
}

#[test]
fn importance_terms_match_their_definition() {
    let mut rng = Rng(21);
    for hidden in [vec![], vec![5], vec![6, 4]] {
        for per_decision in [false, true] {
            let (policy, case) = gaussian_case(&mut rng, &hidden, 11, 5);
            check_importance(&policy, &case, per_decision);
            let (policy, case) = categorical_case(&mut rng, &hidden, 11, 5);
            check_importance(&policy, &case, per_decision);
        }
    }
}

/// Over batches of many chunks and blocks, `importance_terms` is the sum of its one-trajectory
/// calls (whose weights are the same, so that g and a add up over trajectories; with
/// self-normalization the weights are the batch's, see below), and its bits do not depend on
/// the thread count.
#[test]
fn importance_terms_add_up_over_trajectories_and_ignore_the_thread_count() {
    let mut rng = Rng(23);
    let chunk = hapg_core::parallel::CHUNK;
    for (n, max_len) in [
        (3 * chunk + 40, 3 * chunk + 40),
        (9 * chunk + 5, 400),
        (40 * chunk, 90),
    ] {
        let (policy, case) = gaussian_case(&mut rng, &[7], n, max_len);
        let obs_dim = policy.obs_dim();
        let theta = policy.params("theta", case.theta.clone()).unwrap();
        let anchor: Vec<f64> = case
            .theta
            .iter()
            .zip(&case.v)
            .map(|(t, v)| t + 3e-3 * v)
            .collect();
        let baseline: Vec<f64> = case.weights.iter().map(|w| 0.5 * w).collect();
        let options = [
            hapg_core::Weighting::default(),
            hapg_core::Weighting {
                per_decision: true,
                clip: Some((0.0, 1.01)),
                ..Default::default()
            },
            hapg_core::Weighting {
                self_normalize: true,
                clip: Some((0.5, 2.0)),
                ..Default::default()
            },
        ];
        for weighting in options {
            let call = |rows: std::ops::Range<usize>, lengths: &[i64]| {
                policy
                    .importance_terms(
                        &theta,
                        &anchor,
                        &case.obs[rows.start * obs_dim..rows.end * obs_dim],
                        &[rows.len(), obs_dim],
                        &case.actions[rows.start * 2..rows.end * 2],
                        &case.weights[rows.clone()],
                        &[rows.len()],
                        &baseline[rows.clone()],
                        &[rows.len()],
                        lengths,
                        0.99,
                        weighting,
                    )
                    .unwrap()
            };
            hapg_core::parallel::set_num_threads(1);
            let one = call(0..n, &case.lengths);
            hapg_core::parallel::set_num_threads(2);
            let two = call(0..n, &case.lengths);
            assert_eq!(one, two, "{weighting:?}");
            let d = policy.num_params();
            let (mut g, mut a, mut log_w, mut mass) = (vec![0.0; d], vec![0.0; d], vec![], 0.0);
            let mut start = 0;
            for &len in &case.lengths {
                let rows = start..start + len as usize;
                // One trajectory alone is its own batch mean: self-normalized, its weight is
                // 1; its clipped ω times its plain sum is its share of the batch's sum.
                let alone = call(rows.clone(), &[len]);
                let plain = hapg_core::Weighting {
                    self_normalize: false,
                    ..weighting
                };
                let share = if weighting.self_normalize {
                    let unit = hapg_core::Weighting {
                        clip: Some((1.0, 1.0)),
                        ..plain
                    };
                    let gradient = policy
                        .importance_terms(
                            &theta,
                            &anchor,
                            &case.obs[rows.start * obs_dim..rows.end * obs_dim],
                            &[rows.len(), obs_dim],
                            &case.actions[rows.start * 2..rows.end * 2],
                            &case.weights[rows.clone()],
                            &[rows.len()],
                            &baseline[rows.clone()],
                            &[rows.len()],
                            &[len],
                            0.99,
                            unit,
                        )
                        .unwrap()
                        .a;
                    let w = alone.log_weights[0].exp().clamp(0.5, 2.0);
                    mass += w;
                    gradient.iter().map(|x| w * x).collect()
                } else {
                    alone.a.clone()
                };
                for i in 0..d {
                    g[i] += alone.g[i];
                    a[i] += share[i];
                }
                log_w.extend_from_slice(&alone.log_weights);
                start = rows.end;
            }
            if weighting.self_normalize {
                let mean = mass / case.lengths.len() as f64;
                a.iter_mut().for_each(|x| *x /= mean);
            }
            assert_same_sums("g", &g, &one.g);
            assert_same_sums("a", &a, &one.a);
            assert_same_sums("log weights", &log_w, &one.log_weights);
        }
    }
}

#[test]
fn importance_bad_input_is_an_error_not_a_panic() {
    let policy = Policy::gaussian(3, &[4], 2).unwrap();
    let d = policy.num_params();
    let theta = policy.params("theta", vec![0.1; d]).unwrap();
    let obs = vec![0.0; 6];
    let u = [1.0, 2.0];
    let call = |anchor: &[f64], u: &[f64], lengths: &[i64], kappa: f64, w: hapg_core::Weighting| {
        policy
            .importance_terms(
                &theta,
                anchor,
                &obs,
                &[2, 3],
                &[0.0; 4],
                u,
                &[u.len()],
                &[0.0, 0.0],
                &[2],
                lengths,
                kappa,
                w,
            )
            .unwrap_err()
            .to_string()
    };
    let ok = hapg_core::Weighting::default();
    let anchor = vec![0.2; d];
    assert!(call(&anchor[1..], &u, &[2], 1.0, ok).starts_with("theta_anchor: expected shape"));
    assert!(call(&anchor, &u[..1], &[2], 1.0, ok).starts_with("rewards: expected shape"));
    assert!(call(&anchor, &[f64::NAN, 0.0], &[2], 1.0, ok).starts_with("rewards: entries"));
    assert!(call(&anchor, &u, &[1], 1.0, ok).starts_with("lengths:"));
    assert!(call(&anchor, &u, &[2], f64::INFINITY, ok).starts_with("discount:"));
    let clip = |lo, hi| hapg_core::Weighting {
        clip: Some((lo, hi)),
        ..ok
    };
    for (lo, hi) in [
        (2.0, 1.0),
        (-1.0, 1.0),
        (f64::NAN, 1.0),
        (1.0, f64::NAN),
        (f64::INFINITY, f64::INFINITY),
    ] {
        assert!(
            call(&anchor, &u, &[2], 1.0, clip(lo, hi)).starts_with("clip:"),
            "{lo} {hi}"
        );
    }
    let both = hapg_core::Weighting {
        per_decision: true,
        self_normalize: true,
        ..ok
    };
    assert!(call(&anchor, &u, &[2], 1.0, both).starts_with("self_normalize:"));
    let err = policy
        .log_weights(&theta, &anchor, &obs, &[2, 3], &[0.0; 4], &[3], false)
        .unwrap_err();
    assert!(err.to_string().starts_with("lengths:"), "{err}");
}
