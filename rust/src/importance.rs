//! The importance-weighted (IS) correction of the variance-reduced family (docs/algorithms.md).
//!
//! A batch τ_1..τ_B is sampled at the policy's θ; θ' (`theta_anchor`) is the anchor, θ_{t−1} or
//! a snapshot. With ℓ_h(θ) = log π_θ(a_h | s_h), and per step a reward term u_h, a baseline b_h
//! and one discount κ:
//!
//! | quantity                | formula                                                    |
//! |-------------------------|------------------------------------------------------------|
//! | plain weight            | Ψ_h = Σ_{i≥h, i∈τ} κ^{i−h} u_i − b_h                        |
//! | trajectory log-weight   | log ω_j = Σ_{h∈τ_j} [ℓ_h(θ') − ℓ_h(θ)]                      |
//! | per-decision log-weight | log ω_{j,1:h} = Σ_{i≤h, i∈τ_j} [ℓ_i(θ') − ℓ_i(θ)]           |
//! | trajectory Ψ̃            | Ψ̃_h = ω_j Ψ_h                                               |
//! | per-decision Ψ̃          | Ψ̃_h = Σ_{i≥h, i∈τ_j} κ^{i−h} ω_{j,1:i} u_i − ω_{j,1:h} b_h  |
//! | the sums                | g = Σ_j Σ_h Ψ_h ∇ℓ_h(θ),  a = Σ_j Σ_h Ψ̃_h ∇ℓ_h(θ')          |
//!
//! ω = p(τ | θ') / p(τ | θ) makes a trajectory drawn at θ count as one drawn at θ', so
//! E_θ[a / B] = ∇J(θ') for either weighting. In the per-decision (G(PO)MDP) form each reward
//! u_i, a function of the trajectory up to step i, carries the ratio of that prefix, and the
//! baseline term b_h the ratio up to h: weighting Ψ_h as a whole by ω_{1:h} would be biased,
//! since Ψ_h holds rewards after h. The correction of the family is (g − a) / B.
//!
//! Two options, both off by default because each biases the estimator: `clip = (lo, hi)` clips
//! every ω (ω_j or ω_{j,1:h}) to [lo, hi] before use, and `self_normalize` (trajectory weights
//! only) divides every clipped ω_j by their batch mean. The log-weights returned are log ω as
//! defined above, before either option. Weights stay logarithms until they are used: a
//! log-weight of 800 comes back as 800, and its ω, which overflows to inf, makes the sums
//! non-finite for the caller to see (nothing is clamped). Self-normalization scales every
//! weight by e^{−m}, with m the largest clipped log-weight seen so far (log-sum-exp style), and
//! divides by the scaled mean at the end, so large weights do not overflow it.
//!
//! # Passes
//!
//! Two forward and two reverse passes per row, with no pass repeated: the batch is cut into
//! blocks of whole trajectories (consecutive ones together up to [`BLOCK`] rows, a longer one
//! alone), by the lengths alone. Each block runs, chunk by chunk of [`CHUNK`] rows, a forward
//! pass at θ and the reverse pass at θ seeded with Ψ (which needs no weight), then a forward pass
//! at θ' whose activations are kept. Every trajectory of the block is then complete, so its
//! weights and Ψ̃ are known exactly (clipping included, which is not linear), and the reverse
//! pass at θ' seeded with Ψ̃ runs over the kept activations, last chunk first, since its
//! activations are the likeliest to be still in cache. Only one block's activations at θ' are
//! kept at a time.
//!
//! Both forward passes apply [`crate::activation::tanh_fma_in_place`] ([`Tanh::Fma`]), not the
//! tanh of every other call: about half its operations (tanh was a quarter of this call's time
//! under `perf record`), within 3 ulp of the standard library's over a dense sweep, against
//! 2 ulp for the other. So g matches `Policy::grad` with Ψ to rounding, not to the bit, and
//! log ω matches `log_prob`'s differences to rounding; at θ' = θ, a is still g to the bit, since
//! the passes at θ and θ' are the same operations.
//!
//! Blocks are folded in at most [`crate::parallel::MAX_GROUPS`] groups of consecutive blocks
//! (by their count), and a batch of fewer than [`SERIAL_BLOCKS`] blocks also spreads each
//! block's chunks over groups; every cut depends on the lengths alone and partial sums are added
//! in order, so the result has the same bits whatever the thread count.

use crate::batch::{add_into, check_lengths, trajectory_starts, Params, Policy};
use crate::error::{Error, Result};
use crate::mlp::{ReverseWeights, Tanh};
use crate::parallel::{fold_items, map_tasks, split_even, CHUNK, MAX_GROUPS};
use crate::policy::Head;
use crate::scratch::Scratch;
use std::ops::Range;

/// Rows up to which consecutive whole trajectories share a block.
pub const BLOCK: usize = 4 * CHUNK;
/// Batches of at least this many blocks run each block on one thread; smaller ones also spread
/// a block's chunks over the threads.
pub const SERIAL_BLOCKS: usize = 4;

/// How the importance weights are formed and used (all off: trajectory weights, as defined).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Weighting {
    /// Per-decision weights ω_{j,1:h} instead of one ω_j per trajectory.
    pub per_decision: bool,
    /// Clip every ω to `[lo, hi]` before use (biased).
    pub clip: Option<(f64, f64)>,
    /// Divide every (clipped) ω_j by their batch mean (trajectory weights only; biased).
    pub self_normalize: bool,
}

impl Weighting {
    /// Checks the options: `0 ≤ lo ≤ hi`, `lo` finite, and no self-normalization per decision.
    pub fn check(&self) -> Result<()> {
        if let Some((lo, hi)) = self.clip {
            if !(lo >= 0.0 && lo <= hi && lo.is_finite()) {
                return Err(Error::Value {
                    arg: "clip",
                    msg: format!(
                        "expected (lo, hi) with 0 <= lo <= hi and lo finite, got ({lo}, {hi})"
                    ),
                });
            }
        }
        if self.self_normalize && matches!(self.clip, Some((_, hi)) if hi <= 0.0) {
            return Err(Error::Value {
                arg: "clip",
                msg: "hi must be above 0 with self_normalize (every weight would be 0, and \
                      their mean too)"
                    .to_string(),
            });
        }
        if self.self_normalize && self.per_decision {
            return Err(Error::Value {
                arg: "self_normalize",
                msg: "is defined for trajectory weights only, not with per_decision=True \
                      (per-decision weights have no common batch mean)"
                    .to_string(),
            });
        }
        Ok(())
    }

    /// ω clipped to `[lo, hi]`; NaN stays NaN.
    fn clip(&self, w: f64) -> f64 {
        match self.clip {
            Some((lo, _)) if w < lo => lo,
            Some((_, hi)) if w > hi => hi,
            _ => w,
        }
    }

    /// log ω clipped to `[log lo, log hi]`; NaN stays NaN.
    fn clip_log(&self, log_w: f64) -> f64 {
        match self.clip {
            Some((lo, _)) if log_w < lo.ln() => lo.ln(),
            Some((_, hi)) if log_w > hi.ln() => hi.ln(),
            _ => log_w,
        }
    }
}

/// What [`Policy::importance_terms`] returns.
#[derive(Debug, Clone, PartialEq)]
pub struct ImportanceTerms {
    /// g = Σ_h Ψ_h ∇ℓ_h(θ), shape (d,).
    pub g: Vec<f64>,
    /// a = Σ_h Ψ̃_h ∇ℓ_h(θ'), shape (d,).
    pub a: Vec<f64>,
    /// log ω_j, (n_traj,); or log ω_{j,1:h}, (N,), with per-decision weights.
    pub log_weights: Vec<f64>,
}

/// The per-step inputs of Ψ, checked.
#[derive(Clone, Copy)]
struct Steps<'a> {
    rewards: &'a [f64],
    baseline: &'a [f64],
    discount: f64,
}

/// Consecutive whole trajectories: rows and trajectory indices.
struct Block {
    rows: Range<usize>,
    trajs: Range<usize>,
}

/// The blocks of a batch whose trajectory τ has rows `starts[τ]..starts[τ + 1]`.
fn blocks(starts: &[usize]) -> Vec<Block> {
    let mut out: Vec<Block> = Vec::new();
    for tau in 0..starts.len().saturating_sub(1) {
        let end = starts[tau + 1];
        match out.last_mut() {
            Some(block) if end - block.rows.start <= BLOCK => {
                block.rows.end = end;
                block.trajs.end = tau + 1;
            }
            _ => out.push(Block {
                rows: starts[tau]..end,
                trajs: tau..tau + 1,
            }),
        }
    }
    out
}

/// The chunks of a block's rows, from its first row.
fn block_chunks(rows: &Range<usize>) -> Vec<Range<usize>> {
    (rows.start..rows.end)
        .step_by(CHUNK)
        .map(|s| s..(s + CHUNK).min(rows.end))
        .collect()
}

/// Groups of a block's chunks that run apart, by the batch's block count and the block alone.
fn inner_groups(n_blocks: usize, n_chunks: usize) -> Vec<Range<usize>> {
    let parts = if n_blocks >= SERIAL_BLOCKS {
        1
    } else {
        MAX_GROUPS
    };
    split_even(n_chunks, parts)
}

/// A chunk's activations at θ' (kept for its reverse pass) and its ℓ_h(θ') − ℓ_h(θ).
struct Trace {
    outs: Vec<Scratch>,
    ratio: Vec<f64>,
}

/// The read-only inputs of one call.
struct Call<'a, H: Head> {
    policy: &'a Policy<H>,
    theta: &'a [f64],
    anchor: &'a [f64],
    obs: &'a [f64],
    actions: &'a [H::Action],
    starts: &'a [usize],
    blocks: Vec<Block>,
    weighting: Weighting,
}

/// What a group of consecutive blocks adds up.
struct Part {
    g: Vec<f64>,
    /// Σ Ψ̃_h ∇ℓ_h(θ'), times e^{−shift} when self-normalizing.
    a: Vec<f64>,
    log_weights: Vec<f64>,
    /// Self-normalization: the largest clipped log ω_j so far (−inf before the first).
    shift: f64,
    /// Self-normalization: Σ_j e^{log ω_j − shift} over the clipped weights so far.
    mass: f64,
}

impl<H: Head> Policy<H> {
    /// `(g, a, log ω)` of the importance-weighted correction (see the module documentation):
    /// the batch was sampled at `theta`, and `theta_anchor` is θ'. `rewards` u_h, `baseline`
    /// b_h and `discount` κ give Ψ_h = Σ_{i≥h} κ^{i−h} u_i − b_h within each trajectory.
    #[allow(clippy::too_many_arguments)]
    pub fn importance_terms(
        &self,
        theta: &Params,
        theta_anchor: &[f64],
        obs: &[f64],
        obs_shape: &[usize],
        actions: &[H::Action],
        rewards: &[f64],
        rewards_shape: &[usize],
        baseline: &[f64],
        baseline_shape: &[usize],
        lengths: &[i64],
        discount: f64,
        weighting: Weighting,
    ) -> Result<ImportanceTerms> {
        self.check_len("theta", theta.as_slice())?;
        self.check_theta("theta_anchor", theta_anchor)?;
        let n = self.check_obs(obs, obs_shape)?;
        self.head.check_actions(actions, n)?;
        Self::check_vector("rewards", rewards, rewards_shape, n)?;
        Self::check_vector("baseline", baseline, baseline_shape, n)?;
        check_lengths(lengths, n)?;
        if !discount.is_finite() {
            return Err(Error::Value {
                arg: "discount",
                msg: format!("expected a finite number, got {discount}"),
            });
        }
        weighting.check()?;
        let starts = trajectory_starts(lengths);
        let call = Call::new(self, theta, theta_anchor, obs, actions, &starts, weighting);
        let steps = Steps {
            rewards,
            baseline,
            discount,
        };
        call.terms(steps, n)
    }

    /// The log-weights of [`Policy::importance_terms`] alone, from the two forward passes: log
    /// ω_j (n_traj,), or log ω_{j,1:h} (N,) with `per_decision`. The same bits as there.
    #[allow(clippy::too_many_arguments)]
    pub fn log_weights(
        &self,
        theta: &Params,
        theta_anchor: &[f64],
        obs: &[f64],
        obs_shape: &[usize],
        actions: &[H::Action],
        lengths: &[i64],
        per_decision: bool,
    ) -> Result<Vec<f64>> {
        self.check_len("theta", theta.as_slice())?;
        self.check_theta("theta_anchor", theta_anchor)?;
        let n = self.check_obs(obs, obs_shape)?;
        self.head.check_actions(actions, n)?;
        check_lengths(lengths, n)?;
        let starts = trajectory_starts(lengths);
        let weighting = Weighting {
            per_decision,
            ..Weighting::default()
        };
        let call = Call::new(self, theta, theta_anchor, obs, actions, &starts, weighting);
        Ok(call.log_weights())
    }
}

impl<'a, H: Head> Call<'a, H> {
    fn new(
        policy: &'a Policy<H>,
        theta: &'a Params,
        anchor: &'a [f64],
        obs: &'a [f64],
        actions: &'a [H::Action],
        starts: &'a [usize],
        weighting: Weighting,
    ) -> Self {
        Call {
            policy,
            theta: theta.as_slice(),
            anchor,
            obs,
            actions,
            starts,
            blocks: blocks(starts),
            weighting,
        }
    }

    fn n_traj(&self) -> usize {
        self.starts.len() - 1
    }

    /// A chunk's activations and ℓ at `theta`.
    fn forward(&self, theta: &[f64], r: &Range<usize>) -> (Vec<Scratch>, Vec<f64>) {
        let p = self.policy;
        let (theta_mlp, extra) = p.split(theta);
        let outs = p
            .mlp
            .forward_scratch(theta_mlp, p.rows(self.obs, r), r.len(), Tanh::Fma);
        let mut lp = vec![0.0; r.len()];
        p.head.log_prob(
            outs.last().expect("an MLP has a layer"),
            extra,
            p.acts(self.actions, r),
            &mut lp,
        );
        (outs, lp)
    }

    /// The reverse pass of `Σ_h s_h ℓ_h(theta)` over the chunk `r`, added into `grad`.
    fn reverse(
        &self,
        theta: &[f64],
        rev: &ReverseWeights<'_>,
        r: &Range<usize>,
        outs: &[Scratch],
        s: &[f64],
        grad: &mut [f64],
    ) {
        let p = self.policy;
        let (_, extra) = p.split(theta);
        let (grad_mlp, grad_extra) = grad.split_at_mut(p.mlp.num_params());
        let mut adj = Scratch::zeros(p.head.out_dim() * r.len());
        p.head.seed(
            outs.last().expect("an MLP has a layer"),
            extra,
            p.acts(self.actions, r),
            s,
            &mut adj,
            grad_extra,
        );
        p.mlp
            .backward(rev, p.rows(self.obs, r), r.len(), outs, adj, grad_mlp);
    }

    /// ℓ_h(θ') − ℓ_h(θ) over the chunk `r`, with the activations at θ'.
    fn ratio_trace(&self, r: &Range<usize>, (outs_theta, lp): (Vec<Scratch>, Vec<f64>)) -> Trace {
        drop(outs_theta);
        let (outs, lp_anchor) = self.forward(self.anchor, r);
        let ratio = lp_anchor.iter().zip(&lp).map(|(a, b)| a - b).collect();
        Trace { outs, ratio }
    }

    /// log ω_j of the block's trajectories, or log ω_{j,1:h} of its rows, from its rows'
    /// `ratio` ℓ_h(θ') − ℓ_h(θ), added in row order.
    fn block_log_weights(&self, block: &Block, ratio: &[f64]) -> Vec<f64> {
        let at = |h: usize| ratio[h - block.rows.start];
        let trajs = block.trajs.clone();
        if self.weighting.per_decision {
            let mut out = Vec::with_capacity(block.rows.len());
            for tau in trajs {
                let mut sum = 0.0;
                for h in self.starts[tau]..self.starts[tau + 1] {
                    sum += at(h);
                    out.push(sum);
                }
            }
            out
        } else {
            trajs
                .map(|tau| {
                    let mut sum = 0.0;
                    for h in self.starts[tau]..self.starts[tau + 1] {
                        sum += at(h);
                    }
                    sum
                })
                .collect()
        }
    }

    fn log_weights(&self) -> Vec<f64> {
        let parts = fold_items(self.blocks.len(), Vec::new, |out: &mut Vec<f64>, b| {
            let block = &self.blocks[b];
            let chunks = block_chunks(&block.rows);
            let ratio = |c: usize| {
                let r = &chunks[c];
                self.ratio_trace(r, self.forward(self.theta, r)).ratio
            };
            let ratios: Vec<Vec<f64>> = if inner_groups(self.blocks.len(), chunks.len()).len() == 1
            {
                (0..chunks.len()).map(ratio).collect()
            } else {
                map_tasks(chunks.len(), ratio)
            };
            out.extend(self.block_log_weights(block, &ratios.concat()));
        });
        parts.concat()
    }

    fn terms(&self, steps: Steps<'_>, n: usize) -> Result<ImportanceTerms> {
        let p = self.policy;
        let d = p.num_params();
        let (theta_mlp, _) = p.split(self.theta);
        let (anchor_mlp, _) = p.split(self.anchor);
        let revs = (
            p.mlp.reverse_weights(theta_mlp, n),
            p.mlp.reverse_weights(anchor_mlp, n),
        );
        let parts = fold_items(
            self.blocks.len(),
            || Part {
                g: vec![0.0; d],
                a: vec![0.0; d],
                log_weights: Vec::new(),
                shift: f64::NEG_INFINITY,
                mass: 0.0,
            },
            |part, b| self.block_terms(&self.blocks[b], steps, &revs, part),
        );
        let mut parts = parts.into_iter();
        let first = parts.next().expect("every batch has at least one group");
        let (mut g, mut log_weights) = (first.g, first.log_weights);
        let mut rest = Vec::new();
        for part in parts {
            add_into(&mut g, &part.g);
            log_weights.extend_from_slice(&part.log_weights);
            rest.push((part.a, part.shift, part.mass));
        }
        let mut scaled = vec![(first.a, first.shift, first.mass)];
        scaled.extend(rest);
        let a = if self.weighting.self_normalize {
            self.normalized(scaled, d)?
        } else {
            let mut scaled = scaled.into_iter();
            let (mut a, _, _) = scaled.next().expect("one group at least");
            scaled.for_each(|(part, _, _)| add_into(&mut a, &part));
            a
        };
        Ok(ImportanceTerms { g, a, log_weights })
    }

    /// `B Σ_g e^{shift_g − m} a_g / Σ_g e^{shift_g − m} mass_g`, with m the largest shift: the
    /// self-normalized sum, from each group's sum and weight total scaled by e^{−shift_g}.
    /// Every weight 0 (each log-weight −∞) leaves the normalized weights undefined: an error.
    fn normalized(&self, parts: Vec<(Vec<f64>, f64, f64)>, d: usize) -> Result<Vec<f64>> {
        let b = self.n_traj();
        if b == 0 {
            return Ok(vec![0.0; d]);
        }
        let top = parts
            .iter()
            .map(|&(_, shift, _)| shift)
            .fold(f64::NEG_INFINITY, f64::max);
        if top == f64::NEG_INFINITY {
            return Err(Error::Value {
                arg: "self_normalize",
                msg: "every importance weight of the batch is 0 or NaN (each log-weight is -inf \
                      or NaN), so the normalized weights are undefined"
                    .to_string(),
            });
        }
        let (mut num, mut den) = (vec![0.0; d], 0.0);
        for (a, shift, mass) in &parts {
            let factor = (shift - top).exp();
            num.iter_mut().zip(a).for_each(|(x, y)| *x += factor * y);
            den += factor * mass;
        }
        let scale = b as f64 / den;
        num.iter_mut().for_each(|x| *x *= scale);
        Ok(num)
    }

    /// Ψ_h = Σ_{i≥h} κ^{i−h} u_i − b_h for the block's rows (by Horner's rule from each
    /// trajectory's end).
    fn psi(&self, block: &Block, steps: Steps<'_>) -> Vec<f64> {
        let o = block.rows.start;
        let mut psi = vec![0.0; block.rows.len()];
        for tau in block.trajs.clone() {
            let mut ret = 0.0;
            for h in (self.starts[tau]..self.starts[tau + 1]).rev() {
                ret = steps.rewards[h] + steps.discount * ret;
                psi[h - o] = ret - steps.baseline[h];
            }
        }
        psi
    }

    /// Ψ̃_h for the block's rows from its log-weights; self-normalizing, the weights are scaled
    /// by e^{−part.shift} (updated here, with `part.a` and `part.mass` rescaled to match).
    fn psi_tilde(
        &self,
        block: &Block,
        steps: Steps<'_>,
        psi: &[f64],
        log_w: &[f64],
        part: &mut Part,
    ) -> Vec<f64> {
        let o = block.rows.start;
        let w = &self.weighting;
        let mut out = vec![0.0; block.rows.len()];
        if w.per_decision {
            for tau in block.trajs.clone() {
                let mut ret = 0.0;
                for h in (self.starts[tau]..self.starts[tau + 1]).rev() {
                    let c = w.clip(log_w[h - o].exp());
                    ret = c * steps.rewards[h] + steps.discount * ret;
                    out[h - o] = ret - c * steps.baseline[h];
                }
            }
            return out;
        }
        let weights: Vec<f64> = if w.self_normalize {
            let clipped: Vec<f64> = log_w.iter().map(|&l| w.clip_log(l)).collect();
            let top = clipped.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            if top > part.shift {
                if part.shift > f64::NEG_INFINITY {
                    let factor = (part.shift - top).exp();
                    part.a.iter_mut().for_each(|x| *x *= factor);
                    part.mass *= factor;
                }
                part.shift = top;
            }
            let scaled: Vec<f64> = clipped.iter().map(|l| (l - part.shift).exp()).collect();
            part.mass += scaled.iter().sum::<f64>();
            scaled
        } else {
            log_w.iter().map(|l| w.clip(l.exp())).collect()
        };
        for (tau, c) in block.trajs.clone().zip(weights) {
            for h in self.starts[tau]..self.starts[tau + 1] {
                out[h - o] = c * psi[h - o];
            }
        }
        out
    }

    /// One block of [`Call::terms`], added into `part`.
    fn block_terms(
        &self,
        block: &Block,
        steps: Steps<'_>,
        (theta_rev, anchor_rev): &(ReverseWeights<'_>, ReverseWeights<'_>),
        part: &mut Part,
    ) {
        let d = self.policy.num_params();
        let o = block.rows.start;
        let chunks = block_chunks(&block.rows);
        let groups = inner_groups(self.blocks.len(), chunks.len());
        let psi = self.psi(block, steps);
        let local = |r: &Range<usize>| r.start - o..r.end - o;
        // Forward at θ, reverse at θ seeded with Ψ, forward at θ' (kept).
        let first = |c: usize, g: &mut [f64]| {
            let r = &chunks[c];
            let (outs, lp) = self.forward(self.theta, r);
            self.reverse(self.theta, theta_rev, r, &outs, &psi[local(r)], g);
            self.ratio_trace(r, (outs, lp))
        };
        let traces: Vec<Trace> = if groups.len() == 1 {
            (0..chunks.len()).map(|c| first(c, &mut part.g)).collect()
        } else {
            let results = map_tasks(groups.len(), |k| {
                let mut g = vec![0.0; d];
                let traces: Vec<Trace> = groups[k].clone().map(|c| first(c, &mut g)).collect();
                (g, traces)
            });
            let mut traces = Vec::with_capacity(chunks.len());
            for (g, group) in results {
                add_into(&mut part.g, &g);
                traces.extend(group);
            }
            traces
        };
        let ratio: Vec<f64> = traces
            .iter()
            .flat_map(|t| t.ratio.iter().copied())
            .collect();
        let log_w = self.block_log_weights(block, &ratio);
        let seeds = self.psi_tilde(block, steps, &psi, &log_w, part);
        part.log_weights.extend_from_slice(&log_w);
        // Reverse at θ' seeded with Ψ̃, last chunk first.
        let second = |c: usize, a: &mut [f64]| {
            let r = &chunks[c];
            self.reverse(
                self.anchor,
                anchor_rev,
                r,
                &traces[c].outs,
                &seeds[local(r)],
                a,
            );
        };
        if groups.len() == 1 {
            (0..chunks.len()).rev().for_each(|c| second(c, &mut part.a));
        } else {
            let sums = map_tasks(groups.len(), |k| {
                let mut a = vec![0.0; d];
                groups[k].clone().rev().for_each(|c| second(c, &mut a));
                a
            });
            sums.iter().for_each(|a| add_into(&mut part.a, a));
        }
    }
}
