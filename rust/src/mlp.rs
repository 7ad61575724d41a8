//! The tanh multilayer perceptron shared by both policies, on a chunk of `n` samples at a time.
//!
//! Samples are columns: a chunk's activations are column-major `(width, n)` buffers, so an
//! observation batch `(N, obs_dim)` in C order is already `(obs_dim, N)` here, with no copy.
//! θ stores each weight matrix `W_l` of shape `(in, out)` in row order, which is the same memory
//! as `W_lᵀ` `(out, in)` in column order; the forward pass is `Z = W_lᵀ A + b_l`.
//!
//! The dual-number passes carry a tangent along `v` beside every value:
//! - a dual activation buffer is `(width, 2n)`: the values in columns `0..n`, the tangents in
//!   `n..2n`, so one GEMM with `W_lᵀ` moves both;
//! - a dual adjoint buffer is `(width, 2n)` the other way round, tangents first, so that the
//!   tangent of `∂/∂W_lᵀ` is the single product `[Ġ | G] · [A | Ȧ]ᵀ = Ġ Aᵀ + G Ȧᵀ`.

use crate::activation::{tanh_fma_in_place, tanh_in_place};
use crate::error::{Error, Result};
use crate::gemm::{gemm, gemm_add_bt, view, view_t, Output, View, FEW};
use crate::scratch::Scratch;
use std::ops::{Deref, DerefMut};

/// Where one layer's parameters sit in θ.
#[derive(Debug, Clone, Copy)]
struct Layer {
    fan_in: usize,
    fan_out: usize,
    /// Offset of `W` (fan_in × fan_out, row order); the bias follows it.
    offset: usize,
}

impl Layer {
    fn weights<'a>(&self, theta: &'a [f64]) -> &'a [f64] {
        &theta[self.offset..self.offset + self.fan_in * self.fan_out]
    }
    fn bias<'a>(&self, theta: &'a [f64]) -> &'a [f64] {
        let start = self.offset + self.fan_in * self.fan_out;
        &theta[start..start + self.fan_out]
    }
    fn num_params(&self) -> usize {
        self.fan_in * self.fan_out + self.fan_out
    }
}

/// Which tanh a forward pass applies to the hidden layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tanh {
    /// [`crate::activation::tanh_in_place`]: every call but the importance-weighted correction's,
    /// whose bits the golden tests hold fixed.
    Stable,
    /// [`crate::activation::tanh_fma_in_place`]: about half the operations, within a few ulp
    /// of the other; for `Policy::importance_terms` and `Policy::log_weights`.
    Fma,
}

/// A tanh MLP with a linear output layer; `sizes = [in, hidden…, out]`.
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Layer>,
    num_params: usize,
}

/// The most parameters a net may have: 2^24, 128 MiB of θ. A batched call keeps up to
/// [`crate::parallel::MAX_GROUPS`] partial sums of that size, and an allocation past the
/// machine's memory is not an error under Linux's overcommit but a kill.
pub const MAX_PARAMS: usize = 1 << 24;

impl Mlp {
    /// Builds the layout for `sizes = [in, hidden…, out]`; every size must be at least 1.
    pub fn new(sizes: &[usize]) -> Result<Self> {
        if sizes.len() < 2 || sizes.contains(&0) {
            return Err(Error::Architecture(format!(
                "layer sizes must all be at least 1, got {sizes:?}"
            )));
        }
        let too_large = || {
            Error::Architecture(format!(
                "layer sizes {sizes:?} are too large (at most {MAX_PARAMS} parameters)"
            ))
        };
        // Far below where any buffer size (at most 2·width·CHUNK per layer) could overflow.
        if sizes.iter().any(|&s| s > 1 << 24) {
            return Err(too_large());
        }
        let mut layers = Vec::with_capacity(sizes.len() - 1);
        let mut offset: usize = 0;
        for pair in sizes.windows(2) {
            let layer = Layer {
                fan_in: pair[0],
                fan_out: pair[1],
                offset,
            };
            offset = offset
                .checked_add(layer.num_params())
                .filter(|&total| total <= MAX_PARAMS)
                .ok_or_else(too_large)?;
            layers.push(layer);
        }
        Ok(Mlp {
            layers,
            num_params: offset,
        })
    }

    /// Number of MLP parameters (weights and biases of every layer).
    pub fn num_params(&self) -> usize {
        self.num_params
    }
    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.layers[0].fan_in
    }
    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.layers[self.layers.len() - 1].fan_out
    }
    /// Multiply-adds per sample of one forward pass (for FLOP counts in benchmarks).
    pub fn macs_per_sample(&self) -> usize {
        self.layers.iter().map(|l| l.fan_in * l.fan_out).sum()
    }

    /// Forward pass on `x` `(in, n)`. Returns each layer's output, `(fan_out, n)`:
    /// tanh for hidden layers, linear for the last one.
    pub fn forward(&self, theta: &[f64], x: &[f64], n: usize) -> Vec<Vec<f64>> {
        self.forward_with(theta, x, n, |len| vec![0.0; len], Tanh::Stable)
    }

    /// [`Mlp::forward`] into buffers from the per-thread spares (the same values, to the bit,
    /// with [`Tanh::Stable`]): for the calls that keep a chunk's activations until its reverse
    /// pass. `tanh` picks the hidden layers' tanh.
    pub fn forward_scratch(&self, theta: &[f64], x: &[f64], n: usize, tanh: Tanh) -> Vec<Scratch> {
        // Every entry is set by the product.
        self.forward_with(theta, x, n, Scratch::unset, tanh)
    }

    fn forward_with<B: DerefMut<Target = [f64]>>(
        &self,
        theta: &[f64],
        x: &[f64],
        n: usize,
        buffer: impl Fn(usize) -> B,
        tanh: Tanh,
    ) -> Vec<B> {
        let mut outs: Vec<B> = Vec::with_capacity(self.layers.len());
        for (l, layer) in self.layers.iter().enumerate() {
            let input = if l == 0 { x } else { &outs[l - 1][..] };
            let mut z = buffer(layer.fan_out * n);
            let wt = view(layer.weights(theta), layer.fan_out, layer.fan_in);
            gemm(&mut z, &wt, &view(input, layer.fan_in, n), Output::Set);
            add_bias(&mut z, layer.bias(theta));
            if l + 1 < self.layers.len() {
                match tanh {
                    Tanh::Stable => tanh_in_place(&mut z),
                    Tanh::Fma => tanh_fma_in_place(&mut z),
                }
            }
            outs.push(z);
        }
        outs
    }

    /// θ_mlp's weight matrices as the reverse passes of a call on `n` samples read them.
    ///
    /// The reverse passes multiply by `W_l`, and θ holds `W_l` in row order. For calls with
    /// chunks that the blocked products take, θ_mlp is copied once per call with each `W_l`
    /// after the first (which no reverse pass multiplies by) in column order, since those products read their left operand by columns and would
    /// otherwise copy it for every chunk (4 % of a Walker2d-net `hapg_terms` at N = 5000 under
    /// `perf record` of `benchmarks/time_terms.py`, before the copy existed). A chunk of a
    /// handful of samples (a small call, or the last chunk of a larger one) reads θ in place,
    /// as it did before the copy existed, so that its products, and their bits, do not depend
    /// on the rest of the call.
    pub fn reverse_weights<'a>(&self, theta: &'a [f64], n: usize) -> ReverseWeights<'a> {
        let copy = (n > FEW && self.layers.len() > 1).then(|| {
            // Only the entries of the weights after the first layer's are set, and only they
            // are read (`ReverseWeights::w`): the reverse passes take no gradient with respect
            // to the observations, so they never multiply by W_0, most of a net's weights.
            let mut out = Scratch::unset(self.num_params);
            for layer in self.layers.iter().skip(1) {
                let (fi, fo) = (layer.fan_in, layer.fan_out);
                let w = layer.weights(theta);
                let w_rev = &mut out[layer.offset..layer.offset + fi * fo];
                for (o, column) in w_rev.chunks_exact_mut(fi).enumerate() {
                    for (i, x) in column.iter_mut().enumerate() {
                        *x = w[i * fo + o];
                    }
                }
            }
            out
        });
        ReverseWeights { theta, copy }
    }

    /// Reverse pass. `outs` comes from [`Mlp::forward`]; `adj_out` `(out, n)` holds ∂f/∂(output)
    /// and is consumed. Adds ∂f/∂θ_mlp into `grad`. `theta_rev` is [`Mlp::reverse_weights`] of θ_mlp.
    pub fn backward<B: Deref<Target = [f64]>>(
        &self,
        theta_rev: &ReverseWeights<'_>,
        x: &[f64],
        n: usize,
        outs: &[B],
        adj_out: Scratch,
        grad: &mut [f64],
    ) {
        let mut adj = adj_out;
        for (l, layer) in self.layers.iter().enumerate().rev() {
            let (fi, fo) = (layer.fan_in, layer.fan_out);
            let input = if l == 0 { x } else { &outs[l - 1][..] };
            let (gw, gb) =
                grad[layer.offset..layer.offset + layer.num_params()].split_at_mut(fi * fo);
            // ∂/∂W_lᵀ += G Aᵀ
            gemm_add_bt(gw, &adj, fo, input, fi, n);
            add_row_sums(gb, &adj, fo, n);
            if l > 0 {
                // G_A = W_l G, then through tanh: ⊙ (1 − A²). Every entry is set by the product.
                let mut prev = Scratch::unset(fi * n);
                gemm(
                    &mut prev,
                    &theta_rev.w(layer, n),
                    &view(&adj, fo, n),
                    Output::Set,
                );
                tanh_backward(&mut prev, input);
                adj = prev;
            }
        }
    }

    /// Dual forward pass at θ + εv on `x` `(in, n)`. Returns each layer's output as a dual
    /// buffer `(fan_out, 2n)` = `[value | tangent]`.
    pub fn dual_forward(&self, theta: &[f64], v: &[f64], x: &[f64], n: usize) -> Vec<Scratch> {
        let mut outs: Vec<Scratch> = Vec::with_capacity(self.layers.len());
        for (l, layer) in self.layers.iter().enumerate() {
            let (fi, fo) = (layer.fan_in, layer.fan_out);
            // Every entry is set by the products below.
            let mut z = Scratch::unset(fo * 2 * n);
            let wt = view(layer.weights(theta), fo, fi);
            let wt_dot = view(layer.weights(v), fo, fi);
            if l == 0 {
                // The input does not depend on θ: Z = Wᵀx, Ż = Ẇᵀx.
                let (z_val, z_tan) = z.split_at_mut(fo * n);
                gemm(z_val, &wt, &view(x, fi, n), Output::Set);
                gemm(z_tan, &wt_dot, &view(x, fi, n), Output::Set);
            } else {
                // [Z | Ż] = Wᵀ [A | Ȧ], then Ż += Ẇᵀ A.
                let input = &outs[l - 1];
                gemm(&mut z, &wt, &view(input, fi, 2 * n), Output::Set);
                gemm(
                    &mut z[fo * n..],
                    &wt_dot,
                    &view(&input[..fi * n], fi, n),
                    Output::Add,
                );
            }
            let (z_val, z_tan) = z.split_at_mut(fo * n);
            add_bias(z_val, layer.bias(theta));
            add_bias(z_tan, layer.bias(v));
            if l + 1 < self.layers.len() {
                // Y = tanh Z, Ẏ = (1 − Y²) Ż
                tanh_in_place(z_val);
                for (y, y_dot) in z_val.iter().zip(z_tan.iter_mut()) {
                    *y_dot *= 1.0 - y * y;
                }
            }
            outs.push(z);
        }
        outs
    }

    /// Dual reverse pass. `outs` comes from [`Mlp::dual_forward`]; `adj_out` `(out, 2n)` is the
    /// dual adjoint of the output, `[tangent | value]`, and is consumed. Adds the tangent of
    /// ∂f/∂θ_mlp into `grad_dot`, and the value of each sample's share of ∂f/∂θ_mlp into the sink
    /// whose columns hold that sample (the sinks split `0..n` into consecutive ranges); a sink
    /// without a buffer gets no value, and its products are not made.
    /// `theta_rev` and `v_rev` are [`Mlp::reverse_weights`] of θ_mlp and v_mlp.
    #[allow(clippy::too_many_arguments)]
    pub fn dual_backward(
        &self,
        theta_rev: &ReverseWeights<'_>,
        v_rev: &ReverseWeights<'_>,
        x: &[f64],
        n: usize,
        outs: &[Scratch],
        adj_out: Scratch,
        sinks: &mut [ValueSink<'_>],
        grad_dot: &mut [f64],
    ) {
        let mut adj = adj_out;
        for (l, layer) in self.layers.iter().enumerate().rev() {
            let (fi, fo) = (layer.fan_in, layer.fan_out);
            let span = layer.offset..layer.offset + layer.num_params();
            let (gw_dot, gb_dot) = grad_dot[span.clone()].split_at_mut(fi * fo);
            let (adj_tan, adj_val) = adj.split_at(fo * n);
            let input_val = if l == 0 { x } else { &outs[l - 1][..fi * n] };
            // value: G Aᵀ, over each sink's columns (none for a sink whose value is not wanted)
            for sink in sinks.iter_mut() {
                let Some(grad) = sink.grad.as_deref_mut() else {
                    continue;
                };
                let (c0, c1) = (sink.cols.start, sink.cols.end);
                let (gw, gb) = grad[span.clone()].split_at_mut(fi * fo);
                let g_cols = &adj_val[c0 * fo..c1 * fo];
                let a_cols = &input_val[c0 * fi..c1 * fi];
                gemm(
                    gw,
                    &view(g_cols, fo, c1 - c0),
                    &view_t(a_cols, fi, c1 - c0),
                    Output::Add,
                );
                add_row_sums(gb, g_cols, fo, c1 - c0);
            }
            // tangent: Ġ Aᵀ + G Ȧᵀ = [Ġ | G] · [A | Ȧ]ᵀ (Ȧ = 0 for the input layer)
            if l == 0 {
                gemm(
                    gw_dot,
                    &view(adj_tan, fo, n),
                    &view_t(x, fi, n),
                    Output::Add,
                );
            } else {
                let input = &outs[l - 1];
                gemm(
                    gw_dot,
                    &view(&adj, fo, 2 * n),
                    &view_t(input, fi, 2 * n),
                    Output::Add,
                );
            }
            add_row_sums(gb_dot, adj_tan, fo, n);
            if l > 0 {
                let input = &outs[l - 1];
                // [Ġ_A | G_A] = W [Ġ | G], then Ġ_A += Ẇ G.
                // Every entry is set by the first product.
                let mut prev = Scratch::unset(fi * 2 * n);
                let w = theta_rev.w(layer, n);
                gemm(&mut prev, &w, &view(&adj, fo, 2 * n), Output::Set);
                let w_dot = v_rev.w(layer, n);
                gemm(
                    &mut prev[..fi * n],
                    &w_dot,
                    &view(adj_val, fo, n),
                    Output::Add,
                );
                // Through tanh: G_Z = G_A (1 − A²), Ġ_Z = Ġ_A (1 − A²) − 2 G_A A Ȧ.
                let (a_val, a_tan) = input.split_at(fi * n);
                let (p_tan, p_val) = prev.split_at_mut(fi * n);
                for i in 0..fi * n {
                    let (a, a_dot) = (a_val[i], a_tan[i]);
                    let s = 1.0 - a * a;
                    p_tan[i] = p_tan[i] * s - 2.0 * p_val[i] * a * a_dot;
                    p_val[i] *= s;
                }
                adj = prev;
            }
        }
    }
}

/// The weight matrices `W_l` `(fan_in, fan_out)` for the reverse passes; see
/// [`Mlp::reverse_weights`].
pub struct ReverseWeights<'a> {
    /// θ_mlp, `W_l` in row order.
    theta: &'a [f64],
    /// θ_mlp's layout with every `W_l` but the first in column order, for calls with chunks of
    /// more than [`FEW`] samples; the first layer's weights and the biases are not set (a
    /// reused buffer: a fresh one had its pages faulted in on every call, and
    /// `hapg_correction` makes one a trajectory).
    copy: Option<Scratch>,
}

impl ReverseWeights<'_> {
    /// `W_l` of `layer`, for a chunk of `n` samples. The copy is read only where the blocked
    /// products take the product with `W_l`: more than [`FEW`] samples, and an inner dimension
    /// (`fan_out`) of more than [`FEW`]. Elsewhere θ's own transposed view sends the product to
    /// the same kernel as before the copy existed, so its bits are unchanged.
    fn w(&self, layer: &Layer, n: usize) -> View<'_> {
        debug_assert!(layer.offset > 0, "the first layer's W is not copied");
        let (fi, fo) = (layer.fan_in, layer.fan_out);
        match &self.copy {
            Some(copy) if n > FEW && fo > FEW => view(layer.weights(copy), fi, fo),
            _ => view_t(layer.weights(self.theta), fo, fi),
        }
    }
}

/// Where the dual reverse pass adds the value gradient of the chunk's columns `cols`.
pub struct ValueSink<'a> {
    /// Chunk-local columns (samples) whose gradient goes here.
    pub cols: std::ops::Range<usize>,
    /// A buffer in θ_mlp's layout, or None where the caller wants only the tangent: the value
    /// products are then not made (the tangent does not depend on them): of a whole dual
    /// pass's GEMM multiply-adds, 21 % on the Humanoid net and 12.5 % on Walker2d's.
    pub grad: Option<&'a mut [f64]>,
}

// The elementwise loops of the passes, compiled for AVX2 where the CPU has it: built for the
// baseline x86-64 target they ran two lanes wide, and the reverse pass's `⊙ (1 − A²)` was 5 %
// of a one-thread Walker2d-net `importance_terms` at N = 5000 under `perf record`. Each entry
// is the same operations in the same order at any width (Rust never fuses a product and a
// sum on its own), so every path has the same bits.

/// Runs the loop `$body` (an expression of the arguments) compiled for AVX2 where the CPU
/// has it, and for the baseline target otherwise.
macro_rules! elementwise {
    ($(#[$doc:meta])* fn $name:ident($($arg:ident: $ty:ty),*) $body:block) => {
        $(#[$doc])*
        fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn portable($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2")]
            fn avx2($($arg: $ty),*) {
                portable($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            if std::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2, checked just above.
                unsafe { avx2($($arg),*) };
                return;
            }
            portable($($arg),*)
        }
    };
}

elementwise! {
    /// Adds `bias` to every column of the column-major `(bias.len(), n)` matrix `z`.
    fn add_bias(z: &mut [f64], bias: &[f64]) {
        for col in z.chunks_exact_mut(bias.len()) {
            col.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
        }
    }
}

elementwise! {
    /// `out[i] += Σ_j m[i, j]` for the column-major `(rows, n)` matrix `m`.
    fn add_row_sums(out: &mut [f64], m: &[f64], rows: usize, n: usize) {
        for col in m[..rows * n].chunks_exact(rows) {
            out.iter_mut().zip(col).for_each(|(o, v)| *o += v);
        }
    }
}

elementwise! {
    /// The adjoint through tanh: `g ⊙= 1 − a²`, with `a` the layer's tanh output.
    fn tanh_backward(g: &mut [f64], a: &[f64]) {
        for (g, a) in g.iter_mut().zip(a) {
            *g *= 1.0 - a * a;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(len: usize, seed: u64) -> Vec<f64> {
        (0..len)
            .map(|i| {
                (((i as u64 + 1) * (seed * 2 + 1) * 2_654_435_761) % 2001) as f64 / 1000.0 - 1.0
            })
            .collect()
    }

    /// The column-order copy holds `W_l` itself: the same entries as θ's transposed view, for
    /// every layer a reverse pass multiplies by (all but the first).
    #[test]
    fn reverse_weights_copy_is_w_in_column_order() {
        let mlp = Mlp::new(&[5, 7, 9, 2]).expect("valid sizes");
        let theta = values(mlp.num_params(), 3);
        let rev = mlp.reverse_weights(&theta, 100);
        assert!(rev.copy.is_some());
        for layer in mlp.layers.iter().skip(1) {
            let (copied, in_place) = (rev.w(layer, 100), rev.w(layer, FEW));
            if layer.fan_out > FEW {
                assert_eq!(
                    copied.row_stride, 1,
                    "a chunk over FEW samples reads the copy"
                );
            }
            assert_eq!(
                in_place.col_stride, 1,
                "a chunk of FEW samples reads θ in place"
            );
            for i in 0..layer.fan_in {
                for o in 0..layer.fan_out {
                    let at = |w: &View<'_>| w.data[i * w.row_stride + o * w.col_stride];
                    assert_eq!(at(&copied), at(&in_place));
                    assert_eq!(at(&copied), theta[layer.offset + i * layer.fan_out + o]);
                }
            }
        }
    }

    /// Spare buffers full of NaN from earlier use change no result of the dual passes: every
    /// entry of a buffer handed out by `Scratch::unset` that a pass reads, it has written.
    #[test]
    fn stale_spares_change_nothing() {
        let mlp = Mlp::new(&[4, 9, 6, 3]).expect("valid sizes");
        let d = mlp.num_params();
        let (theta, v) = (values(d, 1), values(d, 2));
        for n in [1, 2, 3, 5, 9, 40] {
            let x = values(4 * n, 5);
            let run = || {
                let outs = mlp.dual_forward(&theta, &v, &x, n);
                let mut adj = Scratch::zeros(2 * 3 * n);
                adj.copy_from_slice(&values(2 * 3 * n, 7));
                let (mut value, mut tangent) = (vec![0.0; d], vec![0.0; d]);
                let mut sinks = [ValueSink {
                    cols: 0..n,
                    grad: Some(&mut value),
                }];
                let (theta_rev, v_rev) =
                    (mlp.reverse_weights(&theta, n), mlp.reverse_weights(&v, n));
                mlp.dual_backward(
                    &theta_rev,
                    &v_rev,
                    &x,
                    n,
                    &outs,
                    adj,
                    &mut sinks,
                    &mut tangent,
                );
                let last: Vec<f64> = outs.last().expect("a layer").to_vec();
                (last, value, tangent)
            };
            // On a new thread, whose list of spares is empty, no stale value can reach the
            // result (here, the NaN buffers of the n before would reach both runs alike).
            let fresh = std::thread::scope(|scope| scope.spawn(run).join().expect("no panic"));
            assert!(
                fresh.2.iter().all(|x| x.is_finite()),
                "n = {n}: a fresh run is finite"
            );
            // Fill this thread's list of spares with NaN buffers of every size.
            crate::scratch::fill_spares_with_nan(|i| 16 * (i + 1) * n);
            let again = run();
            let bits = |x: &[f64]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&fresh.0), bits(&again.0), "n = {n}: output");
            assert_eq!(bits(&fresh.1), bits(&again.1), "n = {n}: value gradient");
            assert_eq!(bits(&fresh.2), bits(&again.2), "n = {n}: tangent");
        }
    }
}
