//! A policy (MLP + action head) and its batched calls over flat trajectory batches.
//!
//! The batch format is garage's EpisodeBatch (docs/guide/policy-core.md):
//!
//! | argument  | shape                               | meaning                                   |
//! |-----------|-------------------------------------|-------------------------------------------|
//! | `obs`     | `(N, obs_dim)` f64, C order         | one row per step                          |
//! | `actions` | `(N, act_dim)` f64, or `(N,)` index | the action taken at that step             |
//! | `weights` | `(N,)` f64                          | Ψ_h for that step (return minus baseline) |
//! | `lengths` | `(n_traj,)`, positive, sum `N`      | trajectories stored back to back          |
//! | `v`, θ    | `(d,)` f64                          | flat layout of policy-core.md             |
//!
//! Every public method checks its input and returns [`Error`] instead of panicking.

use crate::error::{check_finite, shape_str, Error, Result};
use crate::mlp::{Mlp, ReverseWeights, ValueSink};
use crate::parallel::{fold_chunks, fold_items, map_chunks, sum_over_chunks};
use crate::policy::{Categorical, Gaussian, Head};
use crate::scratch::Scratch;
use std::ops::Range;

/// A parameter vector in θ's layout, checked once to be finite, so that calls with a stored θ
/// (such as sampling one action) do not scan it again. Build it with [`Policy::params`]; the
/// default is an empty buffer for [`Policy::params_along`] to fill.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Params(Vec<f64>);

impl Params {
    /// The values.
    pub fn as_slice(&self) -> &[f64] {
        &self.0
    }
}

/// An MLP followed by an action distribution. θ holds the MLP's parameters, then the head's.
#[derive(Debug, Clone)]
pub struct Policy<H: Head> {
    pub(crate) mlp: Mlp,
    pub(crate) head: H,
}

/// A Gaussian MLP policy.
pub type GaussianPolicy = Policy<Gaussian>;
/// A categorical MLP policy.
pub type CategoricalPolicy = Policy<Categorical>;

impl GaussianPolicy {
    /// Gaussian policy with layers `[obs_dim, hidden…, act_dim]` and a log-std per action.
    pub fn gaussian(obs_dim: usize, hidden: &[usize], act_dim: usize) -> Result<Self> {
        Policy::with_head(obs_dim, hidden, Gaussian::new(act_dim), act_dim)
    }

    /// Actions μ(s) + e^λ ⊙ z, `(N, act_dim)` row-major, with z standard normal made from
    /// `uniform` draws in [0, 1) (see [`crate::policy::standard_normals`]).
    pub fn sample(
        &self,
        theta: &Params,
        obs: &[f64],
        obs_shape: &[usize],
        uniform: &mut dyn FnMut() -> f64,
    ) -> Result<Vec<f64>> {
        let mut actions = self.output(theta, obs, obs_shape)?;
        let mut noise = vec![0.0; actions.len()];
        crate::policy::standard_normals(uniform, &mut noise);
        let theta = theta.as_slice();
        let k = self.head.out_dim();
        let std: Vec<f64> = theta[theta.len() - k..].iter().map(|l| l.exp()).collect();
        for (row, z) in actions.chunks_exact_mut(k).zip(noise.chunks_exact(k)) {
            for i in 0..k {
                row[i] += std[i] * z[i];
            }
        }
        Ok(actions)
    }
}

impl CategoricalPolicy {
    /// One action per observation, drawn by inverse CDF with one `uniform` draw in [0, 1) each.
    pub fn sample(
        &self,
        theta: &Params,
        obs: &[f64],
        obs_shape: &[usize],
        uniform: &mut dyn FnMut() -> f64,
    ) -> Result<Vec<usize>> {
        let logits = self.output(theta, obs, obs_shape)?;
        let m = self.head.out_dim();
        let mut p = vec![0.0; m];
        Ok(logits
            .chunks_exact(m)
            .map(|row| {
                crate::policy::softmax(row, &mut p);
                crate::policy::inverse_cdf(&p, uniform())
            })
            .collect())
    }

    /// Categorical policy with layers `[obs_dim, hidden…, n_actions]` giving the logits.
    pub fn categorical(obs_dim: usize, hidden: &[usize], n_actions: usize) -> Result<Self> {
        Policy::with_head(obs_dim, hidden, Categorical::new(n_actions), n_actions)
    }

    /// Softmax probabilities `(N, n_actions)`, row-major, for `obs` `(N, obs_dim)`.
    pub fn probs(&self, theta: &Params, obs: &[f64], obs_shape: &[usize]) -> Result<Vec<f64>> {
        let mut probs = self.output(theta, obs, obs_shape)?;
        let m = self.head.out_dim();
        let mut row_probs = vec![0.0; m];
        for row in probs.chunks_exact_mut(m) {
            crate::policy::softmax(row, &mut row_probs);
            row.copy_from_slice(&row_probs);
        }
        Ok(probs)
    }
}

impl<H: Head> Policy<H> {
    fn with_head(obs_dim: usize, hidden: &[usize], head: H, out_dim: usize) -> Result<Self> {
        if obs_dim == 0 || out_dim == 0 {
            return Err(Error::Architecture(format!(
                "obs_dim and the action count must be at least 1, got obs_dim={obs_dim}, actions={out_dim}"
            )));
        }
        if hidden.contains(&0) {
            return Err(Error::Architecture(format!(
                "hidden_sizes: every layer needs at least 1 unit, got {hidden:?}"
            )));
        }
        let mut sizes = vec![obs_dim];
        sizes.extend_from_slice(hidden);
        sizes.push(out_dim);
        Ok(Policy {
            mlp: Mlp::new(&sizes)?,
            head,
        })
    }

    /// d, the length of θ.
    pub fn num_params(&self) -> usize {
        self.mlp.num_params() + self.head.num_extra()
    }
    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.mlp.in_dim()
    }
    /// The action distribution.
    pub fn head(&self) -> &H {
        &self.head
    }
    /// Multiply-adds per sample of one forward pass.
    pub fn macs_per_sample(&self) -> usize {
        self.mlp.macs_per_sample()
    }

    /// Checks `values` (named `arg` in errors) as a parameter vector: length d, finite.
    pub fn params(&self, arg: &'static str, values: Vec<f64>) -> Result<Params> {
        self.check_theta(arg, &values)?;
        Ok(Params(values))
    }

    /// `θ + α·v` as a parameter vector, in `buffer`'s allocation: each entry `θ_i + α·v_i`,
    /// the product rounded and then the sum, the operations numpy makes for `theta + alpha *
    /// direction`, so the bits are the same. `theta` and `direction` must have length d, and
    /// the result must be finite.
    pub fn params_along(
        &self,
        theta: &[f64],
        direction: &[f64],
        alpha: f64,
        buffer: Params,
    ) -> Result<Params> {
        self.check_len("theta", theta)?;
        self.check_len("direction", direction)?;
        let mut values = buffer.0;
        values.clear();
        values.extend(theta.iter().zip(direction).map(|(t, v)| t + alpha * v));
        self.params("theta + alpha * direction", values)
    }

    /// Checks that a vector in θ's layout (named `arg`) has length d and is finite.
    pub(crate) fn check_theta(&self, arg: &'static str, theta: &[f64]) -> Result<()> {
        self.check_len(arg, theta)?;
        check_finite(arg, theta)
    }

    pub(crate) fn check_len(&self, arg: &'static str, theta: &[f64]) -> Result<()> {
        if theta.len() != self.num_params() {
            return Err(Error::Shape {
                arg,
                expected: format!("({},)", self.num_params()),
                got: format!("({},)", theta.len()),
            });
        }
        Ok(())
    }

    /// Checks `obs` of shape `obs_shape` against `(N, obs_dim)` and returns N.
    pub fn check_obs(&self, obs: &[f64], obs_shape: &[usize]) -> Result<usize> {
        match obs_shape {
            [n, d] if *d == self.obs_dim() && obs.len() == n * d => {
                check_finite("obs", obs)?;
                Ok(*n)
            }
            _ => Err(Error::Shape {
                arg: "obs",
                expected: format!("(N, {})", self.obs_dim()),
                got: shape_str(obs_shape),
            }),
        }
    }

    pub(crate) fn check_vector(
        arg: &'static str,
        x: &[f64],
        shape: &[usize],
        n: usize,
    ) -> Result<()> {
        if shape != [n] || x.len() != n {
            return Err(Error::Shape {
                arg,
                expected: format!("({n},)"),
                got: shape_str(shape),
            });
        }
        check_finite(arg, x)
    }

    pub(crate) fn split<'a>(&self, theta: &'a [f64]) -> (&'a [f64], &'a [f64]) {
        theta.split_at(self.mlp.num_params())
    }

    pub(crate) fn rows<'a>(&self, obs: &'a [f64], r: &Range<usize>) -> &'a [f64] {
        &obs[r.start * self.obs_dim()..r.end * self.obs_dim()]
    }

    pub(crate) fn acts<'a>(&self, actions: &'a [H::Action], r: &Range<usize>) -> &'a [H::Action] {
        let w = self.head.action_width();
        &actions[r.start * w..r.end * w]
    }

    /// Raw MLP output `(N, out_dim)` row-major (the Gaussian mean, or the logits).
    pub fn output(&self, theta: &Params, obs: &[f64], obs_shape: &[usize]) -> Result<Vec<f64>> {
        self.check_len("theta", theta.as_slice())?;
        let theta = theta.as_slice();
        let n = self.check_obs(obs, obs_shape)?;
        let mut parts = map_chunks(n, |r| {
            let mut outs = self.mlp.forward(theta, self.rows(obs, &r), r.len());
            outs.pop().unwrap_or_default()
        });
        // One chunk (one observation, in the sampling loop): its output is the result.
        Ok(if parts.len() == 1 {
            parts.pop().unwrap_or_default()
        } else {
            parts.concat()
        })
    }

    /// `ℓ_i = log π_θ(a_i | s_i)` for every row.
    pub fn log_prob(
        &self,
        theta: &Params,
        obs: &[f64],
        obs_shape: &[usize],
        actions: &[H::Action],
    ) -> Result<Vec<f64>> {
        self.check_len("theta", theta.as_slice())?;
        let theta = theta.as_slice();
        let n = self.check_obs(obs, obs_shape)?;
        self.head.check_actions(actions, n)?;
        let (theta_mlp, extra) = self.split(theta);
        let parts = map_chunks(n, |r| {
            let outs = self.mlp.forward(theta_mlp, self.rows(obs, &r), r.len());
            let mut lp = vec![0.0; r.len()];
            self.head.log_prob(
                outs.last().expect("an MLP has a layer"),
                extra,
                self.acts(actions, &r),
                &mut lp,
            );
            lp
        });
        Ok(parts.concat())
    }

    /// `g = Σ_i w_i ∇ℓ_i`, shape (d,): eq. (6) of the paper, before the 1/|M|.
    pub fn grad(
        &self,
        theta: &Params,
        obs: &[f64],
        obs_shape: &[usize],
        actions: &[H::Action],
        weights: &[f64],
        weights_shape: &[usize],
    ) -> Result<Vec<f64>> {
        self.check_len("theta", theta.as_slice())?;
        let theta = theta.as_slice();
        let n = self.check_obs(obs, obs_shape)?;
        self.head.check_actions(actions, n)?;
        Self::check_vector("weights", weights, weights_shape, n)?;
        let (theta_mlp, extra) = self.split(theta);
        let theta_rev = self.mlp.reverse_weights(theta_mlp, n);
        let d_mlp = self.mlp.num_params();
        Ok(sum_over_chunks(n, self.num_params(), |r, acc| {
            let x = self.rows(obs, &r);
            let outs = self.mlp.forward(theta_mlp, x, r.len());
            let mut adj = Scratch::zeros(self.head.out_dim() * r.len());
            let (acc_mlp, acc_extra) = acc.split_at_mut(d_mlp);
            self.head.seed(
                outs.last().expect("an MLP has a layer"),
                extra,
                self.acts(actions, &r),
                &weights[r.clone()],
                &mut adj,
                acc_extra,
            );
            self.mlp
                .backward(&theta_rev, x, r.len(), &outs, adj, acc_mlp);
        }))
    }

    /// `Σ_i w_i ∇²ℓ_i v`, shape (d,): the second term of eq. (14) times v, by one dual pass.
    #[allow(clippy::too_many_arguments)]
    pub fn hvp(
        &self,
        theta: &Params,
        obs: &[f64],
        obs_shape: &[usize],
        actions: &[H::Action],
        weights: &[f64],
        weights_shape: &[usize],
        v: &[f64],
    ) -> Result<Vec<f64>> {
        self.check_len("theta", theta.as_slice())?;
        let theta = theta.as_slice();
        self.check_theta("v", v)?;
        let n = self.check_obs(obs, obs_shape)?;
        self.head.check_actions(actions, n)?;
        Self::check_vector("weights", weights, weights_shape, n)?;
        let d = self.num_params();
        let v_rev = self.mlp.reverse_weights(self.split(v).0, n);
        let batch = Batch::new(self, theta, v, &v_rev, obs, actions, n);
        Ok(sum_over_chunks(n, d, |r, hv| {
            let trace = self.dual_forward(theta, v, obs, actions, &r);
            let zeros = vec![0.0; r.len()];
            // Only the tangent, Hv, is wanted.
            let mut sinks = [ValueSink {
                cols: 0..r.len(),
                grad: None,
            }];
            let w = &weights[r.clone()];
            self.dual_backward(&batch, &r, &trace, w, &zeros, &mut sinks, hv);
        }))
    }

    /// `(g, δ)` with `g = Σ_i w_i ∇ℓ_i` and `δ = Σ_τ Δ(θ; τ, v)`, where eq. (15) for one
    /// trajectory reads `Δ(θ; τ, v) = (∇log p(τ; θ)·v) g(θ; τ) + ∇²Φ(θ; τ) v`.
    ///
    /// One dual forward and one dual reverse pass per chunk: the forward pass gives
    /// `t_h = ∇ℓ_h·v` and so `c_τ = Σ_{h∈τ} t_h`; the reverse pass, seeded with
    /// `w_h + ε c_{τ(h)} w_h`, returns `g` as its value and `δ` as its tangent.
    ///
    /// A trajectory that crosses a chunk border has its `c_τ` complete only once all its chunks
    /// are through. Its rows are seeded with `w_h` alone, the value part of their gradient,
    /// `g_τ`, is kept apart, and `c_τ g_τ` is added to `δ` once `c_τ` is known: the same sum,
    /// by linearity of the reverse pass in its seed.
    #[allow(clippy::too_many_arguments)]
    pub fn hapg_terms(
        &self,
        theta: &Params,
        obs: &[f64],
        obs_shape: &[usize],
        actions: &[H::Action],
        weights: &[f64],
        weights_shape: &[usize],
        lengths: &[i64],
        v: &[f64],
    ) -> Result<(Vec<f64>, Vec<f64>)> {
        self.check_len("theta", theta.as_slice())?;
        let theta = theta.as_slice();
        self.check_theta("v", v)?;
        let n = self.check_obs(obs, obs_shape)?;
        self.head.check_actions(actions, n)?;
        Self::check_vector("weights", weights, weights_shape, n)?;
        check_lengths(lengths, n)?;
        let starts = trajectory_starts(lengths);
        let v_rev = self.mlp.reverse_weights(self.split(v).0, n);
        let (g, delta) = self.terms(theta, v, &v_rev, obs, n, actions, weights, &starts, true);
        let g = g.expect("g was wanted");
        // Copies of d values: the buffers, perhaps larger, go back to the thread's spares.
        Ok((g.to_vec(), delta.to_vec()))
    }

    /// `Σ_τ Δ(θ_prev + a_τ v; τ, v)` of eq. (15): each trajectory τ is evaluated at its own
    /// point θ(a_τ) on the segment from `theta_prev` along `v`, the point it was sampled at, so
    /// that each (a_τ, τ) is one of the paper's tuples. `alphas` has one a_τ per trajectory.
    ///
    /// The trajectories are cut into at most [`crate::parallel::MAX_GROUPS`] groups of consecutive trajectories,
    /// by their count alone; each group adds its trajectories' Δ in order, and the groups are
    /// added in order, so the result has the same bits whatever the thread count.
    #[allow(clippy::too_many_arguments)]
    pub fn hapg_correction(
        &self,
        theta_prev: &[f64],
        v: &[f64],
        alphas: &[f64],
        obs: &[f64],
        obs_shape: &[usize],
        actions: &[H::Action],
        weights: &[f64],
        weights_shape: &[usize],
        lengths: &[i64],
    ) -> Result<Vec<f64>> {
        self.check_theta("theta_prev", theta_prev)?;
        self.check_theta("v", v)?;
        let n = self.check_obs(obs, obs_shape)?;
        self.head.check_actions(actions, n)?;
        Self::check_vector("weights", weights, weights_shape, n)?;
        check_lengths(lengths, n)?;
        if alphas.len() != lengths.len() {
            return Err(Error::Shape {
                arg: "alphas",
                expected: format!("({},) (one per trajectory)", lengths.len()),
                got: format!("({},)", alphas.len()),
            });
        }
        check_finite("alphas", alphas)?;
        let starts = trajectory_starts(lengths);
        let d = self.num_params();
        // v's reverse-pass copy is the same for every trajectory: made once, for the longest.
        // (It is read only by chunks of more than FEW rows, so the bits do not depend on it.)
        let longest = lengths.iter().map(|&l| l as usize).max().unwrap_or(0);
        let v_rev = self.mlp.reverse_weights(self.split(v).0, longest);
        let parts = fold_items(
            lengths.len(),
            || Ok(vec![0.0; d]),
            |total: &mut Result<Vec<f64>>, tau| {
                let Ok(sum) = total else { return };
                // θ(a_τ), in a buffer reused from trajectory to trajectory (every entry set).
                let mut theta = Scratch::unset(d);
                for ((x, t), vi) in theta.iter_mut().zip(theta_prev).zip(v) {
                    *x = t + alphas[tau] * vi;
                }
                if let Err(e) = check_finite("theta_prev + alpha * v", &theta) {
                    *total = Err(e);
                    return;
                }
                let rows = starts[tau]..starts[tau + 1];
                let (_, delta) = self.terms(
                    &theta,
                    v,
                    &v_rev,
                    self.rows(obs, &rows),
                    rows.len(),
                    self.acts(actions, &rows),
                    &weights[rows.clone()],
                    &[0, rows.len()],
                    false, // only δ is wanted
                );
                add_into(sum, &delta);
            },
        );
        let mut parts = parts.into_iter();
        let mut total = parts.next().expect("every batch has at least one group")?;
        for part in parts {
            add_into(&mut total, &part?);
        }
        Ok(total)
    }

    /// `(g, δ)` of [`Policy::hapg_terms`] on checked input; `starts` bounds the trajectories.
    /// Without `want_g` there is no g, and the trajectories that lie inside one chunk make no
    /// value products (a trajectory across chunk borders needs its value gradient for δ).
    #[allow(clippy::too_many_arguments)]
    fn terms(
        &self,
        theta: &[f64],
        v: &[f64],
        v_rev: &ReverseWeights<'_>,
        obs: &[f64],
        n: usize,
        actions: &[H::Action],
        weights: &[f64],
        starts: &[usize],
        want_g: bool,
    ) -> (Option<Scratch>, Scratch) {
        let batch = Batch::new(self, theta, v, v_rev, obs, actions, n);
        let parts = fold_chunks(
            n,
            || TermsPart::new(self.num_params(), want_g),
            |part, r| self.hapg_terms_chunk(&batch, weights, starts, r, part),
        );
        // Add up the groups in order, settling the trajectories that crossed group borders.
        let mut parts = parts.into_iter();
        let first = parts.next().expect("every batch has at least one group");
        let mut total = TermsPart {
            g: first.g,
            delta: first.delta,
            open: Vec::new(),
        };
        first
            .open
            .into_iter()
            .for_each(|piece| total.push_piece(piece));
        for part in parts {
            if let (Some(total_g), Some(part_g)) = (total.g.as_deref_mut(), part.g.as_deref()) {
                add_into(total_g, part_g);
            }
            add_into(&mut total.delta, &part.delta);
            part.open
                .into_iter()
                .for_each(|piece| total.push_piece(piece));
        }
        if let Some(last) = total.open.pop() {
            total.settle(last);
        }
        (total.g, total.delta)
    }

    /// One chunk of [`Policy::hapg_terms`]: adds its share into `part`.
    fn hapg_terms_chunk(
        &self,
        batch: &Batch<'_, H::Action>,
        weights: &[f64],
        starts: &[usize],
        r: Range<usize>,
        part: &mut TermsPart,
    ) {
        let trace = self.dual_forward(batch.theta, batch.v, batch.obs, batch.actions, &r);
        let local = |row: usize| row - r.start;
        // The trajectories that meet this chunk, in order.
        let first = starts.partition_point(|&s| s <= r.start) - 1;
        let last = starts.partition_point(|&s| s < r.end) - 1;
        let c_of = |tau: usize| -> f64 {
            let rows = starts[tau].max(r.start)..starts[tau + 1].min(r.end);
            trace.lp_dot[local(rows.start)..local(rows.end)]
                .iter()
                .sum()
        };
        let inside = |tau: usize| starts[tau] >= r.start && starts[tau + 1] <= r.end;
        // Trajectories inside the chunk get the cross term in their tangent seed.
        let mut seed_dot = vec![0.0; r.len()];
        for tau in first..=last {
            if inside(tau) {
                let c = c_of(tau);
                for row in starts[tau]..starts[tau + 1] {
                    seed_dot[local(row)] = c * weights[row];
                }
            }
        }
        // The others (at most the first and the last) keep their value gradient apart.
        let d = self.num_params();
        let mut head = (!inside(first)).then(|| match part.open.pop() {
            Some(piece) if piece.traj == first => piece,
            other => {
                part.open.extend(other);
                // New here: it either began before this group or begins on this chunk's first row.
                Piece {
                    traj: first,
                    c: 0.0,
                    g: Scratch::zeros(d),
                    starts_in_group: starts[first] == r.start,
                }
            }
        });
        let mut tail = (last != first && !inside(last)).then(|| Piece {
            traj: last,
            c: 0.0,
            g: Scratch::zeros(d),
            starts_in_group: true,
        });
        let head_end = if head.is_some() {
            local(starts[first + 1].min(r.end))
        } else {
            0
        };
        let tail_start = if tail.is_some() {
            local(starts[last])
        } else {
            r.len()
        };
        let mut sinks = Vec::with_capacity(3);
        if let Some(piece) = head.as_mut() {
            piece.c += c_of(first);
            sinks.push(ValueSink {
                cols: 0..head_end,
                grad: Some(&mut piece.g),
            });
        }
        if head_end < tail_start {
            // The settled rows' value goes to g, if there is one (hapg_correction has none).
            sinks.push(ValueSink {
                cols: head_end..tail_start,
                grad: part.g.as_deref_mut(),
            });
        }
        if let Some(piece) = tail.as_mut() {
            piece.c += c_of(last);
            sinks.push(ValueSink {
                cols: tail_start..r.len(),
                grad: Some(&mut piece.g),
            });
        }
        self.dual_backward(
            batch,
            &r,
            &trace,
            &weights[r.clone()],
            &seed_dot,
            &mut sinks,
            &mut part.delta,
        );
        drop(sinks);
        if let Some(piece) = head {
            // Complete once its last row is through, if its first row was in this group too.
            if starts[first + 1] <= r.end && piece.starts_in_group {
                part.settle(piece);
            } else {
                part.open.push(piece);
            }
        }
        part.open.extend(tail);
    }

    fn dual_forward(
        &self,
        theta: &[f64],
        v: &[f64],
        obs: &[f64],
        actions: &[H::Action],
        r: &Range<usize>,
    ) -> DualTrace {
        let (theta_mlp, extra) = self.split(theta);
        let (v_mlp, extra_dot) = self.split(v);
        let n = r.len();
        let outs = self
            .mlp
            .dual_forward(theta_mlp, v_mlp, self.rows(obs, r), n);
        let (out, out_dot) = outs
            .last()
            .expect("an MLP has a layer")
            .split_at(self.head.out_dim() * n);
        let mut lp = vec![0.0; n];
        let mut lp_dot = vec![0.0; n];
        self.head.dual_log_prob(
            out,
            out_dot,
            extra,
            extra_dot,
            self.acts(actions, r),
            &mut lp,
            &mut lp_dot,
        );
        DualTrace { outs, lp_dot }
    }

    /// The reverse pass of `f = Σ_j (s_j + ε ṡ_j) ℓ_j(θ + εv)` over the chunk `r`: adds the
    /// tangent of ∂f/∂θ into `grad_dot`, and the value of each column's share into its sink
    /// (none into a sink without a buffer, whose value products are not made).
    #[allow(clippy::too_many_arguments)]
    fn dual_backward(
        &self,
        batch: &Batch<'_, H::Action>,
        r: &Range<usize>,
        trace: &DualTrace,
        s: &[f64],
        s_dot: &[f64],
        sinks: &mut [ValueSink<'_>],
        grad_dot: &mut [f64],
    ) {
        let (_, extra) = self.split(batch.theta);
        let (_, extra_dot) = self.split(batch.v);
        let (n, k, d_mlp) = (r.len(), self.head.out_dim(), self.mlp.num_params());
        let (out, out_dot) = trace
            .outs
            .last()
            .expect("an MLP has a layer")
            .split_at(k * n);
        let actions = self.acts(batch.actions, r);
        let w = self.head.action_width();
        let (tan_mlp, tan_extra) = grad_dot.split_at_mut(d_mlp);
        // The dual adjoint of the output, [tangent | value], seeded sink by sink so that the
        // head's own parameters get each sink's value share too.
        let mut adj = Scratch::zeros(2 * k * n);
        let (adj_tan, adj_val) = adj.split_at_mut(k * n);
        let mut mlp_sinks = Vec::with_capacity(sinks.len());
        let mut unwanted = Vec::new(); // the head's value share for a sink that wants none
        for sink in sinks.iter_mut() {
            let cols = sink.cols.clone();
            let (grad_mlp, grad_extra) = match sink.grad.as_deref_mut() {
                Some(grad) => {
                    let (grad_mlp, grad_extra) = grad.split_at_mut(d_mlp);
                    (Some(grad_mlp), grad_extra)
                }
                None => {
                    unwanted.clear();
                    unwanted.resize(extra.len(), 0.0);
                    (None, &mut unwanted[..])
                }
            };
            let span = cols.start * k..cols.end * k;
            self.head.dual_seed(
                &out[span.clone()],
                &out_dot[span.clone()],
                extra,
                extra_dot,
                &actions[cols.start * w..cols.end * w],
                &s[cols.clone()],
                &s_dot[cols.clone()],
                &mut adj_val[span.clone()],
                &mut adj_tan[span],
                grad_extra,
                tan_extra,
            );
            mlp_sinks.push(ValueSink {
                cols,
                grad: grad_mlp,
            });
        }
        self.mlp.dual_backward(
            &batch.theta_rev,
            batch.v_rev,
            self.rows(batch.obs, r),
            n,
            &trace.outs,
            adj,
            &mut mlp_sinks,
            tan_mlp,
        );
    }
}

/// The inputs that every chunk of a dual pass reads.
struct Batch<'a, A> {
    theta: &'a [f64],
    v: &'a [f64],
    obs: &'a [f64],
    actions: &'a [A],
    /// [`Mlp::reverse_weights`] of θ_mlp and v_mlp, for the reverse pass. v's is the caller's,
    /// since `hapg_correction` evaluates every trajectory along the same v.
    theta_rev: ReverseWeights<'a>,
    v_rev: &'a ReverseWeights<'a>,
}

impl<'a, A> Batch<'a, A> {
    fn new<H: Head<Action = A>>(
        policy: &Policy<H>,
        theta: &'a [f64],
        v: &'a [f64],
        v_rev: &'a ReverseWeights<'a>,
        obs: &'a [f64],
        actions: &'a [A],
        n: usize,
    ) -> Self {
        let (theta_mlp, _) = policy.split(theta);
        Batch {
            theta,
            v,
            obs,
            actions,
            theta_rev: policy.mlp.reverse_weights(theta_mlp, n),
            v_rev,
        }
    }
}

/// A chunk's dual activations and `t_h = ∇ℓ_h · v`.
struct DualTrace {
    outs: Vec<Scratch>,
    lp_dot: Vec<f64>,
}

/// A trajectory's share of a group of chunks, kept apart until its `c_τ` is complete.
struct Piece {
    traj: usize,
    /// Σ t_h over the rows seen so far.
    c: f64,
    /// Σ w_h ∇ℓ_h over the rows seen so far, in θ's layout.
    g: Scratch,
    /// Whether the trajectory's first row is in this group (then its last row settles it).
    starts_in_group: bool,
}

/// What a group of consecutive chunks adds to `hapg_terms`.
struct TermsPart {
    /// Value gradient of the rows whose trajectory is settled, if it is wanted.
    g: Option<Scratch>,
    /// Tangent: Hv of every row, plus c_τ g_τ of the settled trajectories.
    delta: Scratch,
    /// Unsettled trajectories, in row order.
    open: Vec<Piece>,
}

impl TermsPart {
    fn new(d: usize, want_g: bool) -> Self {
        // Reused buffers: `hapg_correction` makes a part for every trajectory, and fresh
        // ones had their pages faulted in each time.
        TermsPart {
            g: want_g.then(|| Scratch::zeros(d)),
            delta: Scratch::zeros(d),
            open: Vec::new(),
        }
    }

    /// Adds a complete trajectory's `g_τ` to `g` and `c_τ g_τ` to `δ`.
    fn settle(&mut self, piece: Piece) {
        if let Some(g) = self.g.as_deref_mut() {
            add_into(g, &piece.g);
        }
        self.delta
            .iter_mut()
            .zip(piece.g.iter())
            .for_each(|(x, g)| *x += piece.c * g);
    }

    /// Joins `piece` to the open trajectory it continues, settling the one before otherwise.
    fn push_piece(&mut self, piece: Piece) {
        match self.open.pop() {
            Some(mut current) if current.traj == piece.traj => {
                current.c += piece.c;
                add_into(&mut current.g, &piece.g);
                self.open.push(current);
            }
            Some(current) => {
                self.settle(current);
                self.open.push(piece);
            }
            None => self.open.push(piece),
        }
    }
}

pub(crate) fn add_into(total: &mut [f64], part: &[f64]) {
    total.iter_mut().zip(part).for_each(|(t, p)| *t += p);
}

/// `starts[τ]..starts[τ + 1]` are trajectory τ's rows (lengths already checked).
pub(crate) fn trajectory_starts(lengths: &[i64]) -> Vec<usize> {
    let mut starts = Vec::with_capacity(lengths.len() + 1);
    starts.push(0);
    for &len in lengths {
        starts.push(starts[starts.len() - 1] + len as usize);
    }
    starts
}

/// The step `h` of every row within its trajectory, for trajectories of `lengths` laid end to
/// end: `[0, 1, …, l₀ − 1, 0, 1, …]`. A length of 0 adds no rows; a negative one is an error.
pub fn step_index(lengths: &[i64]) -> Result<Vec<i64>> {
    if let Some(i) = lengths.iter().position(|&l| l < 0) {
        return Err(Error::Lengths(format!(
            "entry {i} is {}, a trajectory cannot have fewer than 0 steps",
            lengths[i]
        )));
    }
    let total: i128 = lengths.iter().map(|&l| l as i128).sum();
    let total = usize::try_from(total)
        .ok()
        .filter(|&n| n <= isize::MAX as usize / 8)
        .ok_or_else(|| Error::Lengths(format!("they add up to {total} rows, too many")))?;
    let mut index = Vec::with_capacity(total);
    for &len in lengths {
        index.extend(0..len);
    }
    Ok(index)
}

/// Checks that every trajectory length is positive and that they add up to `n`.
pub fn check_lengths(lengths: &[i64], n: usize) -> Result<()> {
    if let Some(i) = lengths.iter().position(|&l| l <= 0) {
        return Err(Error::Lengths(format!(
            "entry {i} is {}, every trajectory needs at least one step",
            lengths[i]
        )));
    }
    let total: i128 = lengths.iter().map(|&l| l as i128).sum();
    if total != n as i128 {
        return Err(Error::Lengths(format!(
            "they add up to {total}, but the batch has N = {n} rows"
        )));
    }
    Ok(())
}

/// Checks discrete actions against `0..n_actions` and converts them to indices.
pub fn check_discrete_actions(
    actions: &[i64],
    shape: &[usize],
    n: usize,
    n_actions: usize,
) -> Result<Vec<usize>> {
    if shape != [n] {
        return Err(Error::Shape {
            arg: "actions",
            expected: format!("({n},)"),
            got: shape_str(shape),
        });
    }
    actions
        .iter()
        .enumerate()
        .map(|(index, &value)| {
            if value >= 0 && (value as u64) < n_actions as u64 {
                Ok(value as usize)
            } else {
                Err(Error::ActionOutOfRange {
                    index,
                    value,
                    n_actions,
                })
            }
        })
        .collect()
}

/// Checks the shape of continuous actions against `(n, act_dim)`; the policy's calls check
/// their values.
pub fn check_continuous_actions(
    actions: &[f64],
    shape: &[usize],
    n: usize,
    act_dim: usize,
) -> Result<()> {
    if shape != [n, act_dim] || actions.len() != n * act_dim {
        return Err(Error::Shape {
            arg: "actions",
            expected: format!("({n}, {act_dim})"),
            got: shape_str(shape),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_values::values;

    #[test]
    fn step_index_counts_within_each_trajectory() {
        assert_eq!(step_index(&[3, 1, 2]).unwrap(), [0, 1, 2, 0, 0, 1]);
        assert_eq!(step_index(&[2, 0, 1]).unwrap(), [0, 1, 0]); // an empty one adds no rows
        assert!(step_index(&[]).unwrap().is_empty());
        let err = step_index(&[2, -1]).unwrap_err().to_string();
        assert!(err.contains("entry 1 is -1"), "{err}");
        assert!(step_index(&[i64::MAX, i64::MAX]).is_err()); // no allocation of 2^64 rows
    }

    fn bits(x: &[f64]) -> Vec<u64> {
        x.iter().map(|v| v.to_bits()).collect()
    }

    /// Spare buffers full of NaN from earlier use change no bit of `hvp`, `hapg_terms` or
    /// `hapg_correction`: the reused buffers (the reverse pass's copy of the weights, which
    /// leaves the first layer's unset, θ(a) of each trajectory, the groups' parts) are read
    /// only where they were written. A layer after the first is wider than FEW, so that the
    /// copy is read; the lengths put trajectories inside a chunk, across chunk borders, over
    /// several chunks, and at FEW rows or fewer.
    #[test]
    fn stale_spares_change_no_batched_result() {
        let policy = Policy::gaussian(5, &[8, 7], 6).expect("valid sizes");
        let d = policy.num_params();
        let d_mlp = policy.mlp.num_params();
        let theta_values = values(d, 1);
        let theta = policy
            .params("theta", theta_values.clone())
            .expect("finite");
        let v = values(d, 2);
        for lengths in [
            vec![3i64, 130, 4, 300, 9],
            vec![2, 2],
            vec![517],
            vec![60, 70],
        ] {
            let n = lengths.iter().sum::<i64>() as usize;
            let (obs, actions, weights) = (values(5 * n, 3), values(6 * n, 4), values(n, 5));
            let alphas: Vec<f64> = (0..lengths.len()).map(|i| 0.3 + 0.1 * i as f64).collect();
            let run = || {
                crate::parallel::set_caller_only(true); // this thread's spares only
                let hv = policy
                    .hvp(&theta, &obs, &[n, 5], &actions, &weights, &[n], &v)
                    .expect("valid input");
                let (g, delta) = policy
                    .hapg_terms(
                        &theta,
                        &obs,
                        &[n, 5],
                        &actions,
                        &weights,
                        &[n],
                        &lengths,
                        &v,
                    )
                    .expect("valid input");
                let correction = policy
                    .hapg_correction(
                        &theta_values,
                        &v,
                        &alphas,
                        &obs,
                        &[n, 5],
                        &actions,
                        &weights,
                        &[n],
                        &lengths,
                    )
                    .expect("valid input");
                crate::parallel::set_caller_only(false);
                [bits(&hv), bits(&g), bits(&delta), bits(&correction)]
            };
            // On a new thread, whose list of spares is empty, no stale value can reach them.
            let fresh = std::thread::scope(|scope| scope.spawn(run).join().expect("no panic"));
            for part in &fresh {
                assert!(part.iter().all(|b| f64::from_bits(*b).is_finite()));
            }
            let sizes: [&dyn Fn(usize) -> usize; 4] = [
                &|i| d_mlp + i,
                &|i| d + i,
                &|i| 16 * (i + 1) * n.min(128),
                &|i| (i + 1) * d,
            ];
            for size in sizes {
                crate::scratch::fill_spares_with_nan(size);
                assert_eq!(fresh, run(), "lengths {lengths:?}");
            }
        }
    }
}
