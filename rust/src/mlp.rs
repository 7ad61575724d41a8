//! The tanh multilayer perceptron shared by both policies, on a chunk of `n` samples at a time.
//!
//! Samples are columns: a chunk's activations are column-major `(width, n)` buffers, so an
//! observation batch `(N, obs_dim)` in C order is already `(obs_dim, N)` here, with no copy.
//! θ stores each weight matrix `W_l` of shape `(in, out)` in row order, which is the same memory
//! as `W_lᵀ` `(out, in)` in column order; the forward pass is `Z = W_lᵀ A + b_l`.
//!
//! The dual-number passes (design.md §1) carry a tangent along `v` beside every value:
//! - a dual activation buffer is `(width, 2n)`: the values in columns `0..n`, the tangents in
//!   `n..2n`, so one GEMM with `W_lᵀ` moves both;
//! - a dual adjoint buffer is `(width, 2n)` the other way round, tangents first, so that the
//!   tangent of `∂/∂W_lᵀ` is the single product `[Ġ | G] · [A | Ȧ]ᵀ = Ġ Aᵀ + G Ȧᵀ`.

use crate::activation::tanh_in_place;
use crate::error::{Error, Result};

/// A read-only column-major matrix in a slice, with any strides (a transposed view has row
/// stride > 1 and column stride 1).
#[derive(Clone, Copy)]
struct View<'a> {
    data: &'a [f64],
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
}

/// Whether `data` holds a `(rows, cols)` matrix.
fn fits(data: &[f64], rows: usize, cols: usize) -> bool {
    rows.checked_mul(cols)
        .is_some_and(|size| data.len() >= size)
}

/// Column-major `(rows, cols)` view of `data`.
fn view(data: &[f64], rows: usize, cols: usize) -> View<'_> {
    assert!(fits(data, rows, cols), "view larger than its buffer");
    View {
        data,
        rows,
        cols,
        row_stride: 1,
        col_stride: rows,
    }
}

/// View of the transpose of the column-major `(rows, cols)` matrix in `data`: shape `(cols, rows)`.
fn view_t(data: &[f64], rows: usize, cols: usize) -> View<'_> {
    assert!(fits(data, rows, cols), "view larger than its buffer");
    View {
        data,
        rows: cols,
        cols: rows,
        row_stride: rows,
        col_stride: 1,
    }
}

/// `c = alpha · a · b + beta · c`, with `c` column-major `(a.rows, b.cols)`.
///
/// This is matrixmultiply's dgemm, the kernel nalgebra runs for its own dynamic f64 products.
/// hapg calls it directly: nalgebra's fallback for matrices with a side of 5 or less indexes
/// strided (transposed) views out of bounds (nalgebra 0.35, `blas_uninit.rs`, `axcpy_uninit`).
fn gemm(c: &mut [f64], alpha: f64, a: &View<'_>, b: &View<'_>, beta: f64) {
    assert!(
        a.cols == b.rows && c.len() >= a.rows * b.cols,
        "gemm: shapes do not match"
    );
    if a.rows == 0 || b.cols == 0 {
        return;
    }
    if b.cols == 1 && a.row_stride == 1 && beta == 0.0 {
        // One sample through a layer (the sampling loop).
        gemv(c, alpha, a, b);
        return;
    }
    if b.cols <= FEW || (a.cols <= FEW && a.row_stride == 1) {
        // A product with a handful of samples (or a tiny inner dimension): matrixmultiply would
        // first pack all of A, which costs more than the product itself.
        gemm_few(c, alpha, a, b, beta);
        return;
    }
    // SAFETY: the asserts above and in `view`/`view_t` keep every index of the three matrices,
    // (rows − 1)·row_stride + (cols − 1)·col_stride, inside its slice; `c` does not alias `a`
    // or `b` because it is borrowed mutably.
    unsafe {
        matrixmultiply::dgemm(
            a.rows,
            a.cols,
            b.cols,
            alpha,
            a.data.as_ptr(),
            a.row_stride as isize,
            a.col_stride as isize,
            b.data.as_ptr(),
            b.row_stride as isize,
            b.col_stride as isize,
            beta,
            c.as_mut_ptr(),
            1,
            a.rows as isize,
        );
    }
}

/// `y = alpha · A · x` for a column-major `A` and a column `x`: one sample through a layer.
///
/// Rows go in blocks of R (64, 32, 16 or 8, the largest that fits) whose sums stay in registers
/// while every column of A streams past once; a ragged end is one more block, overlapping the
/// previous one, of which only the new rows are kept. Narrower outputs (below 8) take a block
/// of their exact width. Each row's sum runs over the columns in order.
fn gemv(y: &mut [f64], alpha: f64, a: &View<'_>, x: &View<'_>) {
    /// `acc += xk · col`, fused where the CPU has FMA.
    #[inline(always)]
    fn axpy<const FMA: bool>(acc: &mut [f64], xk: f64, col: &[f64]) {
        for (s, c) in acc.iter_mut().zip(col) {
            *s = if FMA { xk.mul_add(*c, *s) } else { *s + xk * c };
        }
    }
    #[inline(always)]
    fn block<const R: usize, const FMA: bool>(
        y: &mut [f64],
        r0: usize,
        keep_from: usize,
        alpha: f64,
        a: &View<'_>,
        x: &View<'_>,
    ) {
        let mut acc = [0.0f64; R];
        for k in 0..a.cols {
            let xk = alpha * x.data[k * x.row_stride];
            let start = k * a.col_stride + r0;
            let col: &[f64; R] = a.data[start..start + R].try_into().expect("R rows");
            axpy::<FMA>(&mut acc, xk, col);
        }
        y[r0 + keep_from..r0 + R].copy_from_slice(&acc[keep_from..]);
    }
    #[inline(always)]
    fn blocks<const R: usize, const FMA: bool>(
        y: &mut [f64],
        alpha: f64,
        a: &View<'_>,
        x: &View<'_>,
    ) {
        let m = a.rows;
        let mut r0 = 0;
        while r0 + R <= m {
            block::<R, FMA>(y, r0, 0, alpha, a, x);
            r0 += R;
        }
        if r0 < m {
            block::<R, FMA>(y, m - R, R - (m - r0), alpha, a, x);
        }
    }
    /// All `m ≤ R` rows in one block, so that A is read once: each column is read as R
    /// entries, the rows past `m` being the next column's first entries, whose sums are dropped.
    /// The last columns, where that would run past A's end, take a plain loop.
    #[inline(always)]
    fn padded<const R: usize, const FMA: bool>(
        y: &mut [f64],
        alpha: f64,
        a: &View<'_>,
        x: &View<'_>,
    ) {
        let m = a.rows;
        let mut acc = [0.0f64; R];
        let full = if a.data.len() >= R {
            ((a.data.len() - R) / a.col_stride + 1).min(a.cols)
        } else {
            0
        };
        for k in 0..full {
            let xk = alpha * x.data[k * x.row_stride];
            let start = k * a.col_stride;
            let col: &[f64; R] = a.data[start..start + R].try_into().expect("R rows");
            axpy::<FMA>(&mut acc, xk, col);
        }
        for k in full..a.cols {
            let xk = alpha * x.data[k * x.row_stride];
            let col = &a.data[k * a.col_stride..k * a.col_stride + m];
            axpy::<FMA>(&mut acc[..m], xk, col);
        }
        y[..m].copy_from_slice(&acc[..m]);
    }
    #[inline(always)]
    fn run<const FMA: bool, const WIDE: bool>(
        y: &mut [f64],
        alpha: f64,
        a: &View<'_>,
        x: &View<'_>,
    ) {
        let m = a.rows;
        if WIDE && m > 64 && m <= 128 && !m.is_multiple_of(8) {
            // 32 vector registers hold up to 16 blocks of 8 sums (AVX-512).
            match m.div_ceil(8) {
                9 => return padded::<72, FMA>(y, alpha, a, x),
                10 => return padded::<80, FMA>(y, alpha, a, x),
                11 => return padded::<88, FMA>(y, alpha, a, x),
                12 => return padded::<96, FMA>(y, alpha, a, x),
                13 => return padded::<104, FMA>(y, alpha, a, x),
                14 => return padded::<112, FMA>(y, alpha, a, x),
                15 => return padded::<120, FMA>(y, alpha, a, x),
                _ => return padded::<128, FMA>(y, alpha, a, x),
            }
        }
        match m {
            64.. => blocks::<64, FMA>(y, alpha, a, x),
            32.. => blocks::<32, FMA>(y, alpha, a, x),
            16.. => blocks::<16, FMA>(y, alpha, a, x),
            8.. => blocks::<8, FMA>(y, alpha, a, x),
            7 => block::<7, FMA>(y, 0, 0, alpha, a, x),
            6 => block::<6, FMA>(y, 0, 0, alpha, a, x),
            5 => block::<5, FMA>(y, 0, 0, alpha, a, x),
            4 => block::<4, FMA>(y, 0, 0, alpha, a, x),
            3 => block::<3, FMA>(y, 0, 0, alpha, a, x),
            2 => block::<2, FMA>(y, 0, 0, alpha, a, x),
            _ => block::<1, FMA>(y, 0, 0, alpha, a, x),
        }
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,fma")]
    fn run_avx512(y: &mut [f64], alpha: f64, a: &View<'_>, x: &View<'_>) {
        run::<true, true>(y, alpha, a, x);
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn run_avx2(y: &mut [f64], alpha: f64, a: &View<'_>, x: &View<'_>) {
        run::<true, false>(y, alpha, a, x);
    }
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU supports AVX-512F and FMA, checked just above.
        unsafe { run_avx512(y, alpha, a, x) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU supports AVX2 and FMA, checked just above.
        unsafe { run_avx2(y, alpha, a, x) };
        return;
    }
    run::<false, false>(y, alpha, a, x);
}

/// Widths up to this take [`gemm_few`].
const FEW: usize = 4;

/// `c = alpha · a · b + beta · c` for a `b` with few columns or an `a` with few columns.
/// A column-major `a` is summed column by column into `c` (`c[:, j] += (alpha b[k, j]) a[:, k]`);
/// a row-major `a` (a transposed view) gives each entry as a dot product of a row with a column.
/// Each output's sum runs in a fixed order, and no path uses fused multiply-adds, so this
/// kernel gives the same bits on every machine (matrixmultiply's kernels are picked per CPU).
fn gemm_few(c: &mut [f64], alpha: f64, a: &View<'_>, b: &View<'_>, beta: f64) {
    #[inline(always)]
    fn kernel(c: &mut [f64], alpha: f64, a: &View<'_>, b: &View<'_>, beta: f64) {
        let m = a.rows;
        for j in 0..b.cols {
            let cj = &mut c[j * m..(j + 1) * m];
            if beta == 0.0 {
                cj.fill(0.0);
            } else if beta != 1.0 {
                cj.iter_mut().for_each(|x| *x *= beta);
            }
            let bj = |k: usize| b.data[k * b.row_stride + j * b.col_stride];
            if a.row_stride == 1 {
                let col = |k: usize| &a.data[k * a.col_stride..k * a.col_stride + m];
                // Four columns at a time: `c` is loaded and stored a quarter as often, and the
                // additions run in the same order as one column at a time (same bits).
                let mut k = 0;
                while k + 4 <= a.cols {
                    let (b0, b1, b2, b3) = (
                        alpha * bj(k),
                        alpha * bj(k + 1),
                        alpha * bj(k + 2),
                        alpha * bj(k + 3),
                    );
                    let (a0, a1, a2, a3) = (col(k), col(k + 1), col(k + 2), col(k + 3));
                    for (i, x) in cj.iter_mut().enumerate() {
                        *x = *x + b0 * a0[i] + b1 * a1[i] + b2 * a2[i] + b3 * a3[i];
                    }
                    k += 4;
                }
                for k in k..a.cols {
                    let bkj = alpha * bj(k);
                    cj.iter_mut()
                        .zip(col(k))
                        .for_each(|(x, aik)| *x += bkj * aik);
                }
            } else {
                // Rows of `a` are contiguous (col_stride 1); 8 partial sums keep the lanes busy.
                let bcol: Vec<f64> = (0..a.cols).map(bj).collect();
                for (i, x) in cj.iter_mut().enumerate() {
                    let row = &a.data[i * a.row_stride..i * a.row_stride + a.cols];
                    let mut acc = [0.0; 8];
                    let mut chunks = row.chunks_exact(8).zip(bcol.chunks_exact(8));
                    for (r, q) in &mut chunks {
                        for l in 0..8 {
                            acc[l] += r[l] * q[l];
                        }
                    }
                    let tail = row.len() - row.len() % 8;
                    for k in tail..row.len() {
                        acc[0] += row[k] * bcol[k];
                    }
                    let dot = ((acc[0] + acc[1]) + (acc[2] + acc[3]))
                        + ((acc[4] + acc[5]) + (acc[6] + acc[7]));
                    *x += alpha * dot;
                }
            }
        }
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn kernel_avx512(c: &mut [f64], alpha: f64, a: &View<'_>, b: &View<'_>, beta: f64) {
        kernel(c, alpha, a, b, beta);
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn kernel_avx2(c: &mut [f64], alpha: f64, a: &View<'_>, b: &View<'_>, beta: f64) {
        kernel(c, alpha, a, b, beta);
    }
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU supports AVX-512F, checked just above.
        unsafe { kernel_avx512(c, alpha, a, b, beta) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, checked just above.
        unsafe { kernel_avx2(c, alpha, a, b, beta) };
        return;
    }
    kernel(c, alpha, a, b, beta);
}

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

/// A tanh MLP with a linear output layer; `sizes = [in, hidden…, out]`.
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Layer>,
    num_params: usize,
}

impl Mlp {
    /// Builds the layout for `sizes = [in, hidden…, out]`; every size must be at least 1.
    pub fn new(sizes: &[usize]) -> Result<Self> {
        if sizes.len() < 2 || sizes.contains(&0) {
            return Err(Error::Architecture(format!(
                "layer sizes must all be at least 1, got {sizes:?}"
            )));
        }
        let too_large = || Error::Architecture(format!("layer sizes {sizes:?} are too large"));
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
                .filter(|&total| total <= 1 << 40)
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
        let mut outs: Vec<Vec<f64>> = Vec::with_capacity(self.layers.len());
        for (l, layer) in self.layers.iter().enumerate() {
            let input = if l == 0 { x } else { &outs[l - 1] };
            let mut z = vec![0.0; layer.fan_out * n];
            let wt = view(layer.weights(theta), layer.fan_out, layer.fan_in);
            gemm(&mut z, 1.0, &wt, &view(input, layer.fan_in, n), 0.0);
            add_bias(&mut z, layer.bias(theta));
            if l + 1 < self.layers.len() {
                tanh_in_place(&mut z);
            }
            outs.push(z);
        }
        outs
    }

    /// Reverse pass. `outs` comes from [`Mlp::forward`]; `adj_out` `(out, n)` holds ∂f/∂(output)
    /// and is consumed. Adds ∂f/∂θ_mlp into `grad`.
    pub fn backward(
        &self,
        theta: &[f64],
        x: &[f64],
        n: usize,
        outs: &[Vec<f64>],
        adj_out: Vec<f64>,
        grad: &mut [f64],
    ) {
        let mut adj = adj_out;
        for (l, layer) in self.layers.iter().enumerate().rev() {
            let (fi, fo) = (layer.fan_in, layer.fan_out);
            let input = if l == 0 { x } else { &outs[l - 1] };
            let (gw, gb) =
                grad[layer.offset..layer.offset + layer.num_params()].split_at_mut(fi * fo);
            // ∂/∂W_lᵀ += G Aᵀ
            gemm(gw, 1.0, &view(&adj, fo, n), &view_t(input, fi, n), 1.0);
            add_row_sums(gb, &adj, fo, n);
            if l > 0 {
                // G_A = W_l G, then through tanh: ⊙ (1 − A²)
                let mut prev = vec![0.0; fi * n];
                gemm(
                    &mut prev,
                    1.0,
                    &view_t(layer.weights(theta), fo, fi),
                    &view(&adj, fo, n),
                    0.0,
                );
                for (g, a) in prev.iter_mut().zip(input) {
                    *g *= 1.0 - a * a;
                }
                adj = prev;
            }
        }
    }

    /// Dual forward pass at θ + εv on `x` `(in, n)`. Returns each layer's output as a dual
    /// buffer `(fan_out, 2n)` = `[value | tangent]`.
    pub fn dual_forward(&self, theta: &[f64], v: &[f64], x: &[f64], n: usize) -> Vec<Vec<f64>> {
        let mut outs: Vec<Vec<f64>> = Vec::with_capacity(self.layers.len());
        for (l, layer) in self.layers.iter().enumerate() {
            let (fi, fo) = (layer.fan_in, layer.fan_out);
            let mut z = vec![0.0; fo * 2 * n];
            let wt = view(layer.weights(theta), fo, fi);
            let wt_dot = view(layer.weights(v), fo, fi);
            if l == 0 {
                // The input does not depend on θ: Z = Wᵀx, Ż = Ẇᵀx.
                let (z_val, z_tan) = z.split_at_mut(fo * n);
                gemm(z_val, 1.0, &wt, &view(x, fi, n), 0.0);
                gemm(z_tan, 1.0, &wt_dot, &view(x, fi, n), 0.0);
            } else {
                // [Z | Ż] = Wᵀ [A | Ȧ], then Ż += Ẇᵀ A.
                let input = &outs[l - 1];
                gemm(&mut z, 1.0, &wt, &view(input, fi, 2 * n), 0.0);
                gemm(
                    &mut z[fo * n..],
                    1.0,
                    &wt_dot,
                    &view(&input[..fi * n], fi, n),
                    1.0,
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
    /// whose columns hold that sample (the sinks split `0..n` into consecutive ranges).
    #[allow(clippy::too_many_arguments)]
    pub fn dual_backward(
        &self,
        theta: &[f64],
        v: &[f64],
        x: &[f64],
        n: usize,
        outs: &[Vec<f64>],
        adj_out: Vec<f64>,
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
            // value: G Aᵀ, over each sink's columns
            for sink in sinks.iter_mut() {
                let (c0, c1) = (sink.cols.start, sink.cols.end);
                let (gw, gb) = sink.grad[span.clone()].split_at_mut(fi * fo);
                let g_cols = &adj_val[c0 * fo..c1 * fo];
                let a_cols = &input_val[c0 * fi..c1 * fi];
                gemm(
                    gw,
                    1.0,
                    &view(g_cols, fo, c1 - c0),
                    &view_t(a_cols, fi, c1 - c0),
                    1.0,
                );
                add_row_sums(gb, g_cols, fo, c1 - c0);
            }
            // tangent: Ġ Aᵀ + G Ȧᵀ = [Ġ | G] · [A | Ȧ]ᵀ (Ȧ = 0 for the input layer)
            if l == 0 {
                gemm(gw_dot, 1.0, &view(adj_tan, fo, n), &view_t(x, fi, n), 1.0);
            } else {
                let input = &outs[l - 1];
                gemm(
                    gw_dot,
                    1.0,
                    &view(&adj, fo, 2 * n),
                    &view_t(input, fi, 2 * n),
                    1.0,
                );
            }
            add_row_sums(gb_dot, adj_tan, fo, n);
            if l > 0 {
                let input = &outs[l - 1];
                // [Ġ_A | G_A] = W [Ġ | G], then Ġ_A += Ẇ G.
                let mut prev = vec![0.0; fi * 2 * n];
                let w = view_t(layer.weights(theta), fo, fi);
                gemm(&mut prev, 1.0, &w, &view(&adj, fo, 2 * n), 0.0);
                let w_dot = view_t(layer.weights(v), fo, fi);
                gemm(&mut prev[..fi * n], 1.0, &w_dot, &view(adj_val, fo, n), 1.0);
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

/// Where the dual reverse pass adds the value gradient of the chunk's columns `cols`.
pub struct ValueSink<'a> {
    /// Chunk-local columns (samples) whose gradient goes here.
    pub cols: std::ops::Range<usize>,
    /// A buffer in θ_mlp's layout.
    pub grad: &'a mut [f64],
}

/// Adds `bias` to every column of the column-major `(bias.len(), n)` matrix `z`.
fn add_bias(z: &mut [f64], bias: &[f64]) {
    for col in z.chunks_exact_mut(bias.len()) {
        col.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
    }
}

/// `out[i] += Σ_j m[i, j]` for the column-major `(rows, n)` matrix `m`.
fn add_row_sums(out: &mut [f64], m: &[f64], rows: usize, n: usize) {
    for col in m[..rows * n].chunks_exact(rows) {
        out.iter_mut().zip(col).for_each(|(o, v)| *o += v);
    }
}
