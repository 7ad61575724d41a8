//! The matrix products of the MLP passes: column-major views of slices, and one [`gemm`].
//!
//! [`gemm`] picks a kernel by shape:
//! - one column (a sample through a layer while sampling): [`gemv`];
//! - a handful of columns, or an inner dimension of a handful: [`gemm_few`];
//! - everything else, which is every chunk of a batched call: the register-blocked kernels
//!   below, which never copy (pack) their operands.
//!
//! The blocked kernels compute every entry of `a · b` as one sum over the inner index in
//! increasing order, with fused multiply-adds from zero, and then store it or add it to `c`.
//! The AVX-512 kernel and the AVX2 one make that same sequence of roundings, so on every x86-64
//! CPU with FMA a product has the same bits whichever of them runs. Other CPUs (aarch64, or
//! x86-64 without FMA) run matrixmultiply's kernels instead, see [`fallback`]: their results
//! agree within rounding, not bit for bit. [`gemv`] and [`gemm_few`] round differently again
//! (one fuses only where the CPU has FMA, the other never fuses), so a product's bits depend
//! on its shape and the CPU, never on the thread count.
//!
//! Why not a packing GEMM (matrixmultiply, which hapg used before): the products here are
//! small (a chunk of 128 samples against a layer of at most a few hundred units), and packing
//! both operands before each one cost about a third as much as the multiply-adds themselves
//! (`perf record python benchmarks/time_terms.py walker2d 5000 4` on the core before commit
//! 34855df: 20 % of the time in packing, 45 % in the kernel). The blocked kernels read the operands where they are instead.

/// A read-only column-major matrix in a slice, with any strides (a transposed view has row
/// stride > 1 and column stride 1).
#[derive(Clone, Copy)]
pub(crate) struct View<'a> {
    pub(crate) data: &'a [f64],
    pub(crate) rows: usize,
    pub(crate) cols: usize,
    pub(crate) row_stride: usize,
    pub(crate) col_stride: usize,
}

/// Whether `data` holds a `(rows, cols)` matrix.
fn fits(data: &[f64], rows: usize, cols: usize) -> bool {
    rows.checked_mul(cols)
        .is_some_and(|size| data.len() >= size)
}

/// Column-major `(rows, cols)` view of `data`.
pub(crate) fn view(data: &[f64], rows: usize, cols: usize) -> View<'_> {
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
pub(crate) fn view_t(data: &[f64], rows: usize, cols: usize) -> View<'_> {
    assert!(fits(data, rows, cols), "view larger than its buffer");
    View {
        data,
        rows: cols,
        cols: rows,
        row_stride: rows,
        col_stride: 1,
    }
}

/// Whether a product overwrites its output or adds to it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Output {
    /// `c = a · b`
    Set,
    /// `c += a · b`
    Add,
}

/// `c = a · b` or `c += a · b`, with `c` column-major `(a.rows, b.cols)`.
pub(crate) fn gemm(c: &mut [f64], a: &View<'_>, b: &View<'_>, out: Output) {
    assert!(
        a.cols == b.rows && c.len() >= a.rows * b.cols,
        "gemm: shapes do not match"
    );
    if a.rows == 0 || b.cols == 0 {
        return;
    }
    if a.cols == 0 {
        // An empty sum: the kernels below assume at least one column of `a`.
        if out == Output::Set {
            c[..a.rows * b.cols].fill(0.0);
        }
        return;
    }
    if b.cols == 1 && a.row_stride == 1 && out == Output::Set {
        // One sample through a layer (the sampling loop).
        gemv(c, a, b);
        return;
    }
    if b.cols <= FEW || (a.cols <= FEW && a.row_stride == 1) {
        // A product with a handful of samples (or a tiny inner dimension): too small for the
        // blocked kernels' tiles.
        gemm_few(c, a, b, out);
        return;
    }
    blocked(c, a, b, out);
}

/// `c += a · bᵀ` for column-major `a` `(m, k)` and `b` `(n, k)`, `c` `(m, n)`: the weight
/// gradient `G Aᵀ` of a reverse pass, with the bits of `gemm(c, a, bᵀ, Output::Add)`.
///
/// An `a` of fewer rows than one tile of two vectors (the Walker2d net's 6 action means) fills
/// a third to a quarter of the blocked kernels' tiles, and the product ran at a third of the
/// kernel's peak (7 µs against 3.5 µs for a 6 × 128 by 128 × 64 product, `cargo test --release
/// shape_timing -- --ignored`). There `(b · aᵀ)` goes into a buffer, `(n, m)` with full tiles,
/// and its transpose is added to `c`. Both orders take the blocked kernels (every width is
/// above [`FEW`], and they run only where the CPU has FMA), which give each entry as the same
/// fused chain over `k` from zero, `a_ik b_jk` and `b_jk a_ik` being the same product, then add
/// it to `c` once: the same bits as the direct product. Elsewhere the direct product runs.
pub(crate) fn gemm_add_bt(c: &mut [f64], a: &[f64], m: usize, b: &[f64], n: usize, k: usize) {
    let narrow = m < 8 && m > FEW && n > m && k > FEW && blocked_fma();
    if !narrow {
        gemm(c, &view(a, m, k), &view_t(b, n, k), Output::Add);
        return;
    }
    assert!(c.len() >= m * n, "gemm: shapes do not match");
    let mut t = vec![0.0; n * m];
    gemm(&mut t, &view(b, n, k), &view_t(a, m, k), Output::Set);
    for (j, col) in c[..m * n].chunks_exact_mut(m).enumerate() {
        for (i, x) in col.iter_mut().enumerate() {
            *x += t[j + i * n];
        }
    }
}

/// Whether [`blocked`] runs hapg's own FMA kernels on this CPU (not [`fallback`]).
fn blocked_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        crate::cpu::has_avx2_fma()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The blocked kernels' entry: `a` is made column-contiguous, then the widest kernel the CPU
/// runs is called.
fn blocked(c: &mut [f64], a: &View<'_>, b: &View<'_>, out: Output) {
    // Checked here too, not only in `gemm`: the SIMD kernel below reads without bounds checks.
    assert!(
        a.cols == b.rows && a.cols > 0 && c.len() >= a.rows * b.cols,
        "gemm: shapes do not match"
    );
    // The kernels load columns of `a` as vectors. A transposed view (the weights in the reverse
    // pass) is copied first: rows·cols values, against rows·cols·b.cols multiply-adds.
    let copy: Vec<f64>;
    let a = if a.row_stride == 1 {
        *a
    } else {
        copy = (0..a.cols)
            .flat_map(|k| (0..a.rows).map(move |i| (i, k)))
            .map(|(i, k)| a.data[i * a.row_stride + k * a.col_stride])
            .collect();
        view(&copy, a.rows, a.cols)
    };
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::has_avx512() {
        // SAFETY: the CPU supports AVX-512F and what it implies (cpu::has_avx512); `gemm`
        // checked that `c` holds `(a.rows, b.cols)` and the views check their own bounds.
        unsafe { avx512::blocked(c, &a, b, out) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::has_avx2_fma() {
        // SAFETY: the CPU supports AVX2 and FMA, checked just above; the shapes as above.
        unsafe { avx2::blocked(c, &a, b, out) };
        return;
    }
    fallback(c, &a, b, out);
}

/// The product on other CPUs (NEON on aarch64, and x86-64 without FMA): matrixmultiply's
/// packing GEMM, which hapg used everywhere before its own kernels. It picks its own SIMD
/// kernel, so its roundings, while within the usual error bound, are not those of the kernels
/// above. Compiled everywhere so that the unit tests check it on this machine too.
#[cfg_attr(target_arch = "x86_64", allow(dead_code))]
fn fallback(c: &mut [f64], a: &View<'_>, b: &View<'_>, out: Output) {
    let beta = if out == Output::Add { 1.0 } else { 0.0 };
    // SAFETY: `blocked` checked the shapes and `c`'s length; `view`/`view_t` keep every index
    // (rows − 1)·row_stride + (cols − 1)·col_stride inside its slice; `c` is borrowed mutably,
    // so it does not alias `a` or `b`.
    unsafe {
        matrixmultiply::dgemm(
            a.rows,
            a.cols,
            b.cols,
            1.0,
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

/// The AVX2 kernel, for CPUs with AVX2 and FMA but not AVX-512: the AVX-512 kernel's plan with
/// vectors of 4 and 16 registers, so tiles of up to 8 rows by 6 columns, or 4 rows by 12. Rows
/// past the end of a tile are masked off in the last vector of the tile only (AVX2's masked
/// loads cost more than plain ones). On this project's AVX-512 machine, with the AVX-512 branch
/// of `blocked` commented out, `python benchmarks/time_terms.py walker2d 5000` took 8.9–9.4 ms
/// with this kernel against 6.8–7.5 ms with the AVX-512 one, alternated; a plain-Rust kernel
/// compiled for AVX2, which this replaced, took 22.7 ms against 5.5 ms.
///
/// The module mirrors `avx512` line for line (only the intrinsics, the mask type and the tile
/// sizes differ), so that a change to one carries over to the other; the unit test holds both
/// to the same definition, bit for bit.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{Output, View};
    use std::arch::x86_64::*;

    /// Lanes per vector.
    const L: usize = 4;

    /// `c = a · b` or `c += a · b` for an `a` with contiguous columns (`row_stride == 1`).
    ///
    /// # Safety
    /// The CPU must support AVX2 and FMA; the shapes as for `super::avx512::blocked`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn blocked(c: &mut [f64], a: &View<'_>, b: &View<'_>, out: Output) {
        debug_assert!(a.row_stride == 1 && a.cols == b.rows && c.len() >= a.rows * b.cols);
        let (m, n) = (a.rows, b.cols);
        let add = out == Output::Add;
        let c = c.as_mut_ptr();
        let mut r0 = 0;
        while r0 < m {
            let rows = (m - r0).min(2 * L);
            if rows == 2 * L {
                let mask = lane_mask(L);
                let mut j0 = tiles::<2, 6, false>(c, m, r0, 0, n, mask, a, b, add);
                j0 = tiles::<2, 4, false>(c, m, r0, j0, n, mask, a, b, add);
                j0 = tiles::<2, 2, false>(c, m, r0, j0, n, mask, a, b, add);
                tiles::<2, 1, false>(c, m, r0, j0, n, mask, a, b, add);
            } else if rows > L {
                let mask = lane_mask(rows - L);
                let mut j0 = tiles::<2, 6, true>(c, m, r0, 0, n, mask, a, b, add);
                j0 = tiles::<2, 4, true>(c, m, r0, j0, n, mask, a, b, add);
                j0 = tiles::<2, 2, true>(c, m, r0, j0, n, mask, a, b, add);
                tiles::<2, 1, true>(c, m, r0, j0, n, mask, a, b, add);
            } else {
                let mask = lane_mask(rows);
                let mut j0 = tiles::<1, 12, true>(c, m, r0, 0, n, mask, a, b, add);
                j0 = tiles::<1, 4, true>(c, m, r0, j0, n, mask, a, b, add);
                tiles::<1, 1, true>(c, m, r0, j0, n, mask, a, b, add);
            }
            r0 += rows;
        }
    }

    /// The mask of the first `lanes` lanes (1 ≤ lanes ≤ 4): all bits set in each lane kept.
    #[target_feature(enable = "avx2,fma")]
    fn lane_mask(lanes: usize) -> __m256i {
        let lane = |i: usize| if i < lanes { -1i64 } else { 0 };
        _mm256_setr_epi64x(lane(0), lane(1), lane(2), lane(3))
    }

    /// Tiles of V vectors by NR columns of `c`, from column `j0` as far as whole tiles fit;
    /// returns the first column left. With `MASKED`, the last vector's rows follow `last_mask`.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tiles<const V: usize, const NR: usize, const MASKED: bool>(
        c: *mut f64,
        ldc: usize,
        r0: usize,
        mut j0: usize,
        n: usize,
        last_mask: __m256i,
        a: &View<'_>,
        b: &View<'_>,
        add: bool,
    ) -> usize {
        while j0 + NR <= n {
            tile::<V, NR, MASKED>(c, ldc, r0, j0, last_mask, a, b, add);
            j0 += NR;
        }
        j0
    }

    /// One tile: rows `r0..` (V vectors), columns `j0..j0+NR`.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile<const V: usize, const NR: usize, const MASKED: bool>(
        c: *mut f64,
        ldc: usize,
        r0: usize,
        j0: usize,
        last_mask: __m256i,
        a: &View<'_>,
        b: &View<'_>,
        add: bool,
    ) {
        let masked = |v: usize| MASKED && v + 1 == V;
        let load = |p: *const f64, v: usize| {
            if masked(v) {
                // Masked-off lanes are not read, so a tile may end past the matrix.
                _mm256_maskload_pd(p, last_mask)
            } else {
                _mm256_loadu_pd(p)
            }
        };
        let mut acc = [[_mm256_setzero_pd(); V]; NR];
        let a_rows = a.data.as_ptr().add(r0);
        let b_cols = b.data.as_ptr().add(j0 * b.col_stride);
        // The columns of `a` whose V whole vectors lie inside `a.data` (all but the last one or
        // two, for a tile that ends past the rows) are loaded whole: the lanes past the rows
        // hold the next column's first values, which only reach sums that are never stored.
        // AVX2's masked loads are slow: a 6-row by 64 times 64 by 128 product took 7 µs with
        // a masked load in every step, 3-4 µs with whole loads (`shape_timing`). Every stored
        // lane has the same operations either way, so the same bits.
        let whole = if !MASKED {
            a.cols
        } else if a.data.len() >= r0 + V * L {
            ((a.data.len() - r0 - V * L) / a.col_stride + 1).min(a.cols)
        } else {
            0
        };
        let step = |acc: &mut [[__m256d; V]; NR], k: usize, masked_load: bool| {
            let a_col = a_rows.add(k * a.col_stride);
            let mut a_k = [_mm256_setzero_pd(); V];
            for (v, x) in a_k.iter_mut().enumerate() {
                let p = a_col.add(v * L);
                *x = if masked_load {
                    load(p, v)
                } else {
                    _mm256_loadu_pd(p)
                };
            }
            let b_k = b_cols.add(k * b.row_stride);
            for (j, sums) in acc.iter_mut().enumerate() {
                let b_kj = _mm256_set1_pd(*b_k.add(j * b.col_stride));
                for (s, x) in sums.iter_mut().zip(&a_k) {
                    *s = _mm256_fmadd_pd(*x, b_kj, *s);
                }
            }
        };
        for k in 0..whole {
            step(&mut acc, k, false);
        }
        for k in whole..a.cols {
            step(&mut acc, k, true);
        }
        for (j, sums) in acc.iter().enumerate() {
            let c_col = c.add((j0 + j) * ldc + r0);
            for (v, s) in sums.iter().enumerate() {
                let p = c_col.add(v * L);
                let x = if add {
                    _mm256_add_pd(load(p, v), *s)
                } else {
                    *s
                };
                if masked(v) {
                    _mm256_maskstore_pd(p, last_mask, x);
                } else {
                    _mm256_storeu_pd(p, x);
                }
            }
        }
    }
}

/// The AVX-512 kernel: tiles of `c` of up to 16 rows (two vectors of 8) by 12 columns, or of up
/// to 8 rows by 24 columns, whose sums stay in the 32 vector registers over the whole inner
/// dimension. Rows past the end of a tile are masked off, so no shape needs a copy.
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{Output, View};
    use std::arch::x86_64::*;

    /// Lanes per vector.
    const L: usize = 8;

    /// `c = a · b` or `c += a · b` for an `a` with contiguous columns (`row_stride == 1`).
    ///
    /// # Safety
    /// The CPU must support AVX-512F and FMA, `a.row_stride` must be 1, `a.cols == b.rows`,
    /// and `c` must hold `a.rows · b.cols` values; the views' own bounds must hold.
    #[target_feature(enable = "avx512f,fma")]
    pub(super) unsafe fn blocked(c: &mut [f64], a: &View<'_>, b: &View<'_>, out: Output) {
        // Checked here too, not only in `gemm`: the SIMD kernel below reads without bounds checks.
        assert!(
            a.cols == b.rows && a.cols > 0 && c.len() >= a.rows * b.cols,
            "gemm: shapes do not match"
        );
        debug_assert!(a.row_stride == 1 && a.cols == b.rows && c.len() >= a.rows * b.cols);
        let (m, n) = (a.rows, b.cols);
        let add = out == Output::Add;
        let c = c.as_mut_ptr();
        let mut r0 = 0;
        while r0 < m {
            let rows = (m - r0).min(2 * L);
            if rows > L {
                let mask = lane_mask(rows - L);
                let mut j0 = tiles::<2, 12>(c, m, r0, 0, n, mask, a, b, add);
                j0 = tiles::<2, 4>(c, m, r0, j0, n, mask, a, b, add);
                tiles::<2, 1>(c, m, r0, j0, n, mask, a, b, add);
            } else {
                let mask = lane_mask(rows);
                let mut j0 = tiles::<1, 24>(c, m, r0, 0, n, mask, a, b, add);
                j0 = tiles::<1, 8>(c, m, r0, j0, n, mask, a, b, add);
                tiles::<1, 1>(c, m, r0, j0, n, mask, a, b, add);
            }
            r0 += rows;
        }
    }

    /// The mask of the first `lanes` lanes (1 ≤ lanes ≤ 8).
    fn lane_mask(lanes: usize) -> __mmask8 {
        (0xFFu16 >> (L - lanes)) as __mmask8
    }

    /// Tiles of V vectors by NR columns of `c`, from column `j0` as far as whole tiles fit;
    /// returns the first column left.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    unsafe fn tiles<const V: usize, const NR: usize>(
        c: *mut f64,
        ldc: usize,
        r0: usize,
        mut j0: usize,
        n: usize,
        last_mask: __mmask8,
        a: &View<'_>,
        b: &View<'_>,
        add: bool,
    ) -> usize {
        while j0 + NR <= n {
            tile::<V, NR>(c, ldc, r0, j0, last_mask, a, b, add);
            j0 += NR;
        }
        j0
    }

    /// One tile: rows `r0..` (V vectors, the last masked by `last_mask`), columns `j0..j0+NR`.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    unsafe fn tile<const V: usize, const NR: usize>(
        c: *mut f64,
        ldc: usize,
        r0: usize,
        j0: usize,
        last_mask: __mmask8,
        a: &View<'_>,
        b: &View<'_>,
        add: bool,
    ) {
        let mask = |v: usize| if v + 1 == V { last_mask } else { 0xFF };
        let mut acc = [[_mm512_setzero_pd(); V]; NR];
        let a_rows = a.data.as_ptr().add(r0);
        let b_cols = b.data.as_ptr().add(j0 * b.col_stride);
        for k in 0..a.cols {
            let a_col = a_rows.add(k * a.col_stride);
            let mut a_k = [_mm512_setzero_pd(); V];
            for (v, x) in a_k.iter_mut().enumerate() {
                // Masked-off lanes are not read, so a tile may end past the matrix.
                *x = _mm512_maskz_loadu_pd(mask(v), a_col.add(v * L));
            }
            let b_k = b_cols.add(k * b.row_stride);
            for (j, sums) in acc.iter_mut().enumerate() {
                let b_kj = _mm512_set1_pd(*b_k.add(j * b.col_stride));
                for (s, x) in sums.iter_mut().zip(&a_k) {
                    *s = _mm512_fmadd_pd(*x, b_kj, *s);
                }
            }
        }
        for (j, sums) in acc.iter().enumerate() {
            let c_col = c.add((j0 + j) * ldc + r0);
            for (v, s) in sums.iter().enumerate() {
                let p = c_col.add(v * L);
                let x = if add {
                    _mm512_add_pd(_mm512_maskz_loadu_pd(mask(v), p), *s)
                } else {
                    *s
                };
                _mm512_mask_storeu_pd(p, mask(v), x);
            }
        }
    }
}

/// `y = A · x` for a column-major `A` and a column `x`: one sample through a layer.
///
/// Rows go in blocks of R (64, 32, 16 or 8, the largest that fits) whose sums stay in registers
/// while every column of A streams past once; a ragged end is one more block, overlapping the
/// previous one, of which only the new rows are kept. Narrower outputs (below 8) take a block
/// of their exact width. Each row's sum runs over the columns in order.
fn gemv(y: &mut [f64], a: &View<'_>, x: &View<'_>) {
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
        a: &View<'_>,
        x: &View<'_>,
    ) {
        let mut acc = [0.0f64; R];
        for k in 0..a.cols {
            let xk = x.data[k * x.row_stride];
            let start = k * a.col_stride + r0;
            let col: &[f64; R] = a.data[start..start + R].try_into().expect("R rows");
            axpy::<FMA>(&mut acc, xk, col);
        }
        y[r0 + keep_from..r0 + R].copy_from_slice(&acc[keep_from..]);
    }
    #[inline(always)]
    fn blocks<const R: usize, const FMA: bool>(y: &mut [f64], a: &View<'_>, x: &View<'_>) {
        let m = a.rows;
        let mut r0 = 0;
        while r0 + R <= m {
            block::<R, FMA>(y, r0, 0, a, x);
            r0 += R;
        }
        if r0 < m {
            block::<R, FMA>(y, m - R, R - (m - r0), a, x);
        }
    }
    /// All `m ≤ R` rows in one block, so that A is read once: each column is read as R
    /// entries, the rows past `m` being the next column's first entries, whose sums are dropped.
    /// The last columns, where that would run past A's end, take a plain loop.
    #[inline(always)]
    fn padded<const R: usize, const FMA: bool>(y: &mut [f64], a: &View<'_>, x: &View<'_>) {
        let m = a.rows;
        let mut acc = [0.0f64; R];
        let full = if a.data.len() >= R {
            ((a.data.len() - R) / a.col_stride + 1).min(a.cols)
        } else {
            0
        };
        for k in 0..full {
            let xk = x.data[k * x.row_stride];
            let start = k * a.col_stride;
            let col: &[f64; R] = a.data[start..start + R].try_into().expect("R rows");
            axpy::<FMA>(&mut acc, xk, col);
        }
        for k in full..a.cols {
            let xk = x.data[k * x.row_stride];
            let col = &a.data[k * a.col_stride..k * a.col_stride + m];
            axpy::<FMA>(&mut acc[..m], xk, col);
        }
        y[..m].copy_from_slice(&acc[..m]);
    }
    #[inline(always)]
    fn run<const FMA: bool, const WIDE: bool>(y: &mut [f64], a: &View<'_>, x: &View<'_>) {
        let m = a.rows;
        if WIDE && m > 64 && m <= 128 && !m.is_multiple_of(8) {
            // 32 vector registers hold up to 16 blocks of 8 sums (AVX-512).
            match m.div_ceil(8) {
                9 => return padded::<72, FMA>(y, a, x),
                10 => return padded::<80, FMA>(y, a, x),
                11 => return padded::<88, FMA>(y, a, x),
                12 => return padded::<96, FMA>(y, a, x),
                13 => return padded::<104, FMA>(y, a, x),
                14 => return padded::<112, FMA>(y, a, x),
                15 => return padded::<120, FMA>(y, a, x),
                _ => return padded::<128, FMA>(y, a, x),
            }
        }
        match m {
            64.. => blocks::<64, FMA>(y, a, x),
            32.. => blocks::<32, FMA>(y, a, x),
            16.. => blocks::<16, FMA>(y, a, x),
            8.. => blocks::<8, FMA>(y, a, x),
            7 => block::<7, FMA>(y, 0, 0, a, x),
            6 => block::<6, FMA>(y, 0, 0, a, x),
            5 => block::<5, FMA>(y, 0, 0, a, x),
            4 => block::<4, FMA>(y, 0, 0, a, x),
            3 => block::<3, FMA>(y, 0, 0, a, x),
            2 => block::<2, FMA>(y, 0, 0, a, x),
            _ => block::<1, FMA>(y, 0, 0, a, x),
        }
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,fma")]
    fn run_avx512(y: &mut [f64], a: &View<'_>, x: &View<'_>) {
        run::<true, true>(y, a, x);
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn run_avx2(y: &mut [f64], a: &View<'_>, x: &View<'_>) {
        run::<true, false>(y, a, x);
    }
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::has_avx512() {
        // SAFETY: the CPU supports AVX-512F and what it implies (cpu::has_avx512).
        unsafe { run_avx512(y, a, x) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::has_avx2_fma() {
        // SAFETY: the CPU supports AVX2 and FMA, checked just above.
        unsafe { run_avx2(y, a, x) };
        return;
    }
    run::<false, false>(y, a, x);
}

/// Widths up to this take [`gemm_few`].
pub(crate) const FEW: usize = 4;

/// `c = a · b` or `c += a · b` for a `b` with few columns or an `a` with few columns.
/// A column-major `a` is summed column by column into `c` (`c[:, j] += b[k, j] · a[:, k]`);
/// a row-major `a` (a transposed view) gives each entry as a dot product of a row with a column.
/// Each output's sum runs in a fixed order, and no path uses fused multiply-adds, so this
/// kernel gives the same bits on every machine.
fn gemm_few(c: &mut [f64], a: &View<'_>, b: &View<'_>, out: Output) {
    #[inline(always)]
    fn kernel(c: &mut [f64], a: &View<'_>, b: &View<'_>, out: Output) {
        let m = a.rows;
        for j in 0..b.cols {
            let cj = &mut c[j * m..(j + 1) * m];
            if out == Output::Set {
                cj.fill(0.0);
            }
            let bj = |k: usize| b.data[k * b.row_stride + j * b.col_stride];
            if a.row_stride == 1 {
                let col = |k: usize| &a.data[k * a.col_stride..k * a.col_stride + m];
                // Four columns at a time: `c` is loaded and stored a quarter as often, and the
                // additions run in the same order as one column at a time (same bits).
                let mut k = 0;
                while k + 4 <= a.cols {
                    let (b0, b1, b2, b3) = (bj(k), bj(k + 1), bj(k + 2), bj(k + 3));
                    let (a0, a1, a2, a3) = (col(k), col(k + 1), col(k + 2), col(k + 3));
                    for (i, x) in cj.iter_mut().enumerate() {
                        *x = *x + b0 * a0[i] + b1 * a1[i] + b2 * a2[i] + b3 * a3[i];
                    }
                    k += 4;
                }
                for k in k..a.cols {
                    let bkj = bj(k);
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
                    *x += dot;
                }
            }
        }
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn kernel_avx512(c: &mut [f64], a: &View<'_>, b: &View<'_>, out: Output) {
        kernel(c, a, b, out);
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn kernel_avx2(c: &mut [f64], a: &View<'_>, b: &View<'_>, out: Output) {
        kernel(c, a, b, out);
    }
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::has_avx512() {
        // SAFETY: the CPU supports AVX-512F and what it implies (cpu::has_avx512).
        unsafe { kernel_avx512(c, a, b, out) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, checked just above.
        unsafe { kernel_avx2(c, a, b, out) };
        return;
    }
    kernel(c, a, b, out);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_values::values;

    /// The definition the blocked kernels follow: each entry one fused multiply-add chain over
    /// the inner index in increasing order, from zero, then stored or added.
    fn reference(c: &mut [f64], a: &View<'_>, b: &View<'_>, out: Output) {
        for j in 0..b.cols {
            for i in 0..a.rows {
                let mut sum = 0.0f64;
                for k in 0..a.cols {
                    let aik = a.data[i * a.row_stride + k * a.col_stride];
                    sum = aik.mul_add(b.data[k * b.row_stride + j * b.col_stride], sum);
                }
                let cij = &mut c[j * a.rows + i];
                *cij = if out == Output::Set { sum } else { *cij + sum };
            }
        }
    }

    /// Every shape class of the kernels: full and masked 16-row tiles, 8-row tiles, column
    /// remainders of every size, transposed operands, and both outputs. The AVX-512 and AVX2
    /// kernels must give the reference's bits; matrixmultiply, the other CPUs' kernel, must be
    /// within the rounding bound; none may write past its output.
    #[test]
    fn blocked_kernels_follow_the_reference_bit_for_bit() {
        let mut seed = 1;
        for &m in &[1, 2, 6, 8, 9, 16, 17, 25, 31, 64, 100] {
            for &k in &[1, 5, 17, 64] {
                for &n in &[5, 7, 12, 13, 24, 25, 31, 40] {
                    for a_t in [false, true] {
                        for b_t in [false, true] {
                            for out in [Output::Set, Output::Add] {
                                seed += 1;
                                let a_data = values(m * k, seed);
                                let b_data = values(k * n, seed + 1000);
                                let a = if a_t {
                                    view_t(&a_data, k, m)
                                } else {
                                    view(&a_data, m, k)
                                };
                                let b = if b_t {
                                    view_t(&b_data, n, k)
                                } else {
                                    view(&b_data, k, n)
                                };
                                // 16 values past the output, which no kernel may touch.
                                let start = values(m * n + 16, seed + 2000);
                                let mut expected = start.clone();
                                reference(&mut expected, &a, &b, out);
                                let mut got = start.clone();
                                blocked(&mut got, &a, &b, out);
                                let bits =
                                    |x: &[f64]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                                let case = format!("m={m} k={k} n={n} a_t={a_t} b_t={b_t} {out:?}");
                                assert_eq!(bits(&got), bits(&expected), "{case}");
                                #[cfg(target_arch = "x86_64")]
                                if std::is_x86_feature_detected!("avx2")
                                    && std::is_x86_feature_detected!("fma")
                                {
                                    let a_copy: Vec<f64> = (0..k)
                                        .flat_map(|kk| (0..m).map(move |i| (i, kk)))
                                        .map(|(i, kk)| a.data[i * a.row_stride + kk * a.col_stride])
                                        .collect();
                                    let mut got_avx2 = start.clone();
                                    // SAFETY: the CPU supports AVX2 and FMA, checked above.
                                    unsafe {
                                        avx2::blocked(&mut got_avx2, &view(&a_copy, m, k), &b, out)
                                    };
                                    assert_eq!(bits(&got_avx2), bits(&expected), "avx2 {case}");
                                }
                                // matrixmultiply rounds in its own order: within the bound
                                // |fl(s) − s| ≤ γ_{k+1} (|c| + Σ_k |a_ik b_kj|) for each of the
                                // two results, γ_j = j·u / (1 − j·u), u = 2⁻⁵³ (Higham, §3.1).
                                let mut got_fallback = start.clone();
                                fallback(&mut got_fallback, &a, &b, out);
                                let u = f64::EPSILON / 2.0;
                                let gamma = (k + 1) as f64 * u / (1.0 - (k + 1) as f64 * u);
                                for j in 0..n {
                                    for i in 0..m {
                                        let mut scale = if out == Output::Add {
                                            start[j * m + i].abs()
                                        } else {
                                            0.0
                                        };
                                        for kk in 0..k {
                                            let aik = a.data[i * a.row_stride + kk * a.col_stride];
                                            let bkj = b.data[kk * b.row_stride + j * b.col_stride];
                                            scale += (aik * bkj).abs();
                                        }
                                        let gap =
                                            (got_fallback[j * m + i] - expected[j * m + i]).abs();
                                        assert!(
                                            gap <= 2.0 * gamma * scale,
                                            "fallback {case}: {gap:e}"
                                        );
                                    }
                                }
                                assert_eq!(
                                    bits(&got_fallback[m * n..]),
                                    bits(&start[m * n..]),
                                    "fallback wrote past its output: {case}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    /// `gemm_add_bt` has the bits of the direct product `c += a · bᵀ`, in the narrow case that
    /// it computes transposed (5 to 7 rows) and around it.
    #[test]
    fn gemm_add_bt_has_the_direct_products_bits() {
        let bits = |x: &[f64]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        for m in [1, 4, 5, 6, 7, 8, 9, 17] {
            for n in [1, 3, 5, 6, 17, 64] {
                for k in [1, 4, 5, 13, 128] {
                    let a = values(m * k, 1 + m as u64);
                    let b = values(n * k, 2 + n as u64);
                    let start = values(m * n, 3 + k as u64);
                    let mut expected = start.clone();
                    gemm(
                        &mut expected,
                        &view(&a, m, k),
                        &view_t(&b, n, k),
                        Output::Add,
                    );
                    let mut got = start.clone();
                    gemm_add_bt(&mut got, &a, m, &b, n, k);
                    assert_eq!(bits(&got), bits(&expected), "m={m} n={n} k={k}");
                }
            }
        }
    }

    /// `gemm` leaves the columns of `c` past `a.rows · b.cols` alone (the dual buffers put two
    /// products side by side in one slice).
    #[test]
    fn gemm_writes_only_its_output() {
        let (m, k, n) = (20, 9, 30);
        let a_data = values(m * k, 7);
        let b_data = values(k * n, 8);
        let mut c = vec![5.0; m * n + 33];
        gemm(
            &mut c,
            &view(&a_data, m, k),
            &view(&b_data, k, n),
            Output::Set,
        );
        assert!(c[m * n..].iter().all(|&x| x == 5.0));
    }
}

#[cfg(test)]
mod shape_timing {
    use super::*;
    /// `cargo test --release shape_timing -- --ignored --nocapture`: GFLOP/s per IS shape.
    #[test]
    #[ignore]
    fn time_shapes() {
        let n = 128;
        // (name, m, k, ncols, a transposed, b transposed)
        let shapes = [
            ("fwd L1 64x17 . 17xn", 64, 17, n, false, false),
            ("fwd L2 64x64 . 64xn", 64, 64, n, false, false),
            ("fwd L3 6x64 . 64xn", 6, 64, n, false, false),
            ("fwd L3 padded to 8 rows", 8, 64, n, false, false),
            ("gW3 6xn . nx64", 6, n, 64, false, true),
            ("W3 G3 64x6 . 6xn", 64, 6, n, false, false),
            ("gW2 64xn . nx64", 64, n, 64, false, true),
            ("W2 G2 64x64 . 64xn", 64, 64, n, false, false),
            ("gW1 64xn . nx17", 64, n, 17, false, true),
            ("gW3^T 64xn . nx6", 64, n, 6, false, true),
            ("gW2 k=256", 64, 2 * n, 64, false, true),
            ("fwd L2 n=256", 64, 64, 2 * n, false, false),
        ];
        // Probes: the first layer at θ and θ' as one product X·[W1 | W1'] (128 rows), and the
        // weight gradient G2·A1ᵀ with both operands' columns padded from 64 to 72 values.
        {
            let (a, b) = (vec![0.3; 128 * 17], vec![0.2; 17 * n]);
            let mut c = vec![0.0; 128 * n];
            let reps = 20000;
            let t0 = std::time::Instant::now();
            for _ in 0..reps {
                gemm(&mut c, &view(&a, 128, 17), &view(&b, 17, n), Output::Set);
            }
            let dt = t0.elapsed().as_secs_f64() / reps as f64;
            println!(
                "fused L1 128x17 . 17xn   {:8.3} us (against two 64-row products)",
                dt * 1e6
            );
            let ld = 72;
            let (g, x) = (vec![0.3; ld * n], vec![0.2; ld * n]);
            let mut c = vec![0.0; 64 * 64];
            let av = View {
                data: &g,
                rows: 64,
                cols: n,
                row_stride: 1,
                col_stride: ld,
            };
            let bv = View {
                data: &x,
                rows: n,
                cols: 64,
                row_stride: ld,
                col_stride: 1,
            };
            let t0 = std::time::Instant::now();
            for _ in 0..reps {
                gemm(&mut c, &av, &bv, Output::Add);
            }
            let dt = t0.elapsed().as_secs_f64() / reps as f64;
            println!("gW2 padded to ld 72      {:8.3} us", dt * 1e6);
        }
        for (name, m, k, nc, _at, bt) in shapes {
            let a: Vec<f64> = (0..m * k).map(|i| (i % 7) as f64 * 0.1).collect();
            let b: Vec<f64> = (0..k * nc).map(|i| (i % 5) as f64 * 0.1).collect();
            let mut c = vec![0.0; m * nc];
            let av = view(&a, m, k);
            let bv = if bt {
                view_t(&b, nc, k)
            } else {
                view(&b, k, nc)
            };
            let reps = 20000;
            let t0 = std::time::Instant::now();
            for _ in 0..reps {
                gemm(&mut c, &av, &bv, Output::Add);
            }
            let dt = t0.elapsed().as_secs_f64() / reps as f64;
            println!(
                "{name:24} {:8.3} us  {:6.2} GFLOP/s",
                dt * 1e6,
                2.0 * (m * k * nc) as f64 / dt / 1e9
            );
        }
    }
}
