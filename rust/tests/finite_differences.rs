//! The core's derivatives against central finite differences, and its batching against
//! per-trajectory composition.
//!
//! Tolerances. A central difference with step h has truncation error h²/6·|f'''| and rounding
//! error about ε·|f|/h (ε = 2.2e-16). Every test below uses Richardson's extrapolation
//! D = (4·D(h/2) − D(h))/3 with h = 1e-3, whose truncation error is O(h⁴) ≈ 1e-12·|f⁽⁵⁾| and
//! whose rounding error is about 3ε·|f|/h ≈ 7e-13·|f|. For the small nets and inputs of order
//! one used here the derivatives are of order one to ten, so an agreement of 1e-8 relative to
//! the larger of 1 and the exact value's size leaves a margin of about 100 over both errors.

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

fn assert_close(what: &str, exact: &[f64], approx: &[f64]) {
    let scale = exact.iter().fold(1.0_f64, |m, x| m.max(x.abs()));
    for (i, (e, a)) in exact.iter().zip(approx).enumerate() {
        assert!(
            (e - a).abs() <= TOL * scale,
            "{what}[{i}]: exact {e}, finite difference {a}, scale {scale}"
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
    assert_close("hapg_terms g", &g, &g2);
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
    assert_close("hapg_terms delta", &expected, &delta);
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
    let (policy, case) = gaussian_case(&mut rng, &[5], n, 150);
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
