//! The least-squares algebra of the linear baseline's ridge fit: the upper triangle of
//! `C ± XᵀX` (a packed SYRK), and a blocked Cholesky factorization `A = UᵀU` with its two
//! triangular solves.
//!
//! Everything here runs on one core, without threads: a study runs two jobs on two cores, and
//! each job fits its baseline in its own main process (python.rs releases the GIL around it).
//!
//! Cost, for `X` of `k` rows (samples) and `n` columns (features): the SYRK makes `n²k/2`
//! fused multiply-adds, the Cholesky `n³/6`. For Humanoid's 700 features and 5000 rows that
//! is 1.2·10⁹ and 5.7·10⁷; the SYRK's kernel keeps a tile of `C` in registers while it reads
//! packed panels of `X` from the L1 and L2 caches, so it runs near the core's FMA peak.
//!
//! Bits: every entry of `XᵀX` is a sum over the rows in blocks of [`KC`], each block a chain
//! of fused multiply-adds from zero in increasing row order, added to the entry. The AVX-512,
//! AVX2 and scalar kernels (`f64::mul_add`, the same fused operation) make that same sequence
//! of roundings, whatever their tile's shape, so the result does not depend on the CPU's
//! vector width, nor on anything but the inputs.

use crate::scratch::Scratch;

/// Rows of `X` per packed block: an AVX2 panel (`KC × 8` values, 16 KiB) stays in L1 while
/// the kernel sweeps it. It fixes the order of the sums (see above), so it is the same for
/// every kernel.
pub(crate) const KC: usize = 256;
/// Rows of `C` per pass over the packed block: the panels they read (192 KiB) stay in L2
/// while every column of `C` goes past them. A multiple of every kernel's tile rows and
/// columns, so that the blocks start on a panel.
const MC: usize = 96;
const _: () = assert!(
    MC.is_multiple_of(24) && MC.is_multiple_of(8) && MC.is_multiple_of(6),
    "MC: a multiple of every tile's rows and columns"
);

/// The register-tile kernels, and the tile shape each keeps in registers.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Kernel {
    /// `f64::mul_add` in plain loops, on the AVX2 kernel's tile.
    Scalar,
    /// 8 × 6 tiles: 12 accumulators, which with the two row vectors and one broadcast column
    /// take 15 of the 16 AVX2 registers: more than the 8 chains two FMA pipes of latency 4
    /// need in flight, so a late load does not stall them. (8 × 4 tiles, exactly 8 chains,
    /// ran at 18 GFLOP/s, and 12 × 4, which spills one accumulator, no faster; `cargo test
    /// --release ridge::timing -- --ignored --nocapture`.)
    Avx2,
    /// 24 × 8 tiles: 24 accumulators of 8 lanes, three row vectors and a broadcast, 28 of
    /// the 32 AVX-512 registers; three loads of the rows and eight broadcasts per 24 FMAs. On
    /// a CPU with full-width AVX-512 pipes (AMD Zen 5, Intel's server cores) each instruction
    /// does twice the AVX2 one's work. 8 divides 24, so the tiles' columns are read from the
    /// rows' panels and X is packed once (the 16 × 12 tile this replaced packed it twice).
    Avx512,
}

impl Kernel {
    /// The widest kernel this CPU runs.
    fn best() -> Kernel {
        #[cfg(target_arch = "x86_64")]
        {
            if crate::cpu::has_avx512() {
                return Kernel::Avx512;
            }
            if crate::cpu::has_avx2_fma() {
                return Kernel::Avx2;
            }
        }
        Kernel::Scalar
    }

    /// Whether this CPU runs the kernel.
    fn runs_here(self) -> bool {
        match self {
            Kernel::Scalar => true,
            Kernel::Avx2 => crate::cpu::has_avx2_fma(),
            Kernel::Avx512 => Kernel::best() == Kernel::Avx512,
        }
    }

    /// Every kernel this CPU runs (for the tests, which check that they agree bit for bit).
    #[cfg(test)]
    fn available() -> Vec<Kernel> {
        [Kernel::Scalar, Kernel::Avx2, Kernel::Avx512]
            .into_iter()
            .filter(|k| k.runs_here())
            .collect()
    }

    /// The tile: (rows of `C`, columns of `C`).
    fn tile(self) -> (usize, usize) {
        match self {
            Kernel::Scalar | Kernel::Avx2 => (8, 6),
            Kernel::Avx512 => (24, 8),
        }
    }
}

/// The largest tile of any kernel, for the tile buffer.
const TILE_MAX: usize = 24 * 8;

/// `C[i, j] ±= Σ_k X[k, i] X[k, j]` for `i ≤ j < n`, subtracting when `subtract`.
///
/// `C` is column-major with leading dimension `ldc`; entries below its diagonal are neither
/// read nor written. `X` has `rows` rows of `n` values, which `fill_row(k, row)` writes into
/// `row` when the SYRK asks for row `k` (each row is asked for once, in increasing order).
pub(crate) fn syrk_upper(
    c: &mut [f64],
    ldc: usize,
    n: usize,
    rows: usize,
    subtract: bool,
    fill_row: impl FnMut(usize, &mut [f64]),
) {
    let kernel = Kernel::best();
    #[cfg(target_arch = "x86_64")]
    if kernel == Kernel::Avx512 {
        // SAFETY: Kernel::best found AVX-512F, AVX2, FMA and F16C.
        return unsafe { syrk_upper_avx512(c, ldc, n, rows, subtract, fill_row) };
    }
    syrk_upper_with(kernel, c, ldc, n, rows, subtract, fill_row);
}

/// [`syrk_upper_with`] and its AVX-512 kernel, with the packing and the tile sums compiled for
/// AVX-512F too. They are element-wise, so their bits are the same. They weigh most in the
/// Cholesky's trailing updates, SYRKs of only [`NB`] rows, where each tile sum is added for
/// 64 multiply-adds an entry rather than thousands.
///
/// # Safety
/// The CPU must support AVX-512F, AVX2, FMA and F16C (which rustc takes avx512f to imply).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn syrk_upper_avx512(
    c: &mut [f64],
    ldc: usize,
    n: usize,
    rows: usize,
    subtract: bool,
    fill_row: impl FnMut(usize, &mut [f64]),
) {
    syrk_upper_with(Kernel::Avx512, c, ldc, n, rows, subtract, fill_row);
}

/// [`syrk_upper`] with the given kernel, which the CPU must support.
#[inline(always)]
fn syrk_upper_with(
    kernel: Kernel,
    c: &mut [f64],
    ldc: usize,
    n: usize,
    rows: usize,
    subtract: bool,
    mut fill_row: impl FnMut(usize, &mut [f64]),
) {
    assert!(
        kernel.runs_here(),
        "syrk: this CPU does not run the {kernel:?} kernel"
    );
    assert!(
        ldc >= n && (n == 0 || c.len() >= (n - 1) * ldc + n),
        "syrk: C is too small"
    );
    if n == 0 || rows == 0 {
        return;
    }
    let (mr, nr) = kernel.tile();
    // X's rows are packed per block in panels of mr columns for the tiles' rows: panel p
    // holds X[k0 + k, p·mr + r] at (p·kc + k)·mr + r, with zeros past column n. When nr
    // divides mr, a tile's columns are read from those panels too, nr of a panel's mr at
    // stride mr; otherwise X is packed a second time, in panels of nr columns.
    let shared = mr % nr == 0;
    let width = n.div_ceil(mr) * mr;
    let width_b = if shared { 0 } else { n.div_ceil(nr) * nr };
    let block_rows = KC.min(rows);
    // Every packed entry that a kernel reads is set first, in the block that reads it.
    let mut packed_a = Scratch::unset(width * block_rows);
    let mut packed_b = Scratch::unset(width_b * block_rows);
    let mut row = Scratch::zeros(width.max(width_b)); // past n: zeros, the padding
    let mut tile = [0.0; TILE_MAX];
    let tile = &mut tile[..mr * nr];
    for k0 in (0..rows).step_by(KC) {
        let kc = KC.min(rows - k0);
        for k in 0..kc {
            fill_row(k0 + k, &mut row[..n]);
            for (p, values) in row[..width].chunks_exact(mr).enumerate() {
                packed_a[(p * kc + k) * mr..][..mr].copy_from_slice(values);
            }
            for (p, values) in row[..width_b].chunks_exact(nr).enumerate() {
                packed_b[(p * kc + k) * nr..][..nr].copy_from_slice(values);
            }
        }
        for i_block in (0..n).step_by(MC) {
            let i_end = (i_block + MC).min(n);
            // Column tiles with an entry on or above the diagonal for some row of the block.
            for j0 in (i_block / nr * nr..n).step_by(nr) {
                // The tile's columns: entry (k, j) at b[k·ldb + j].
                let (b, ldb) = if shared {
                    let start = (j0 / mr) * kc * mr + j0 % mr;
                    (&packed_a[start..start + (kc - 1) * mr + nr], mr)
                } else {
                    (&packed_b[(j0 / nr) * kc * nr..][..kc * nr], nr)
                };
                for i0 in (i_block..i_end.min(j0 + nr)).step_by(mr) {
                    let a = &packed_a[(i0 / mr) * kc * mr..][..kc * mr];
                    // A tile inside C and wholly above its diagonal (its last row before its
                    // first column) is added to C from the registers, a column's mr entries
                    // at a time; the others go through `tile`, entry by entry.
                    let inside = i0 + mr <= j0 + 1 && j0 + nr <= n;
                    let onto = if inside && kernel != Kernel::Scalar {
                        let last = i0 + mr - 1 + (j0 + nr - 1) * ldc;
                        assert!(last < c.len(), "syrk: a tile outside C");
                        Some(Onto {
                            c: c[i0 + j0 * ldc..].as_mut_ptr(),
                            ldc,
                            subtract,
                        })
                    } else {
                        None
                    };
                    match kernel {
                        Kernel::Scalar => scalar_kernel(kc, mr, nr, a, b, ldb, tile),
                        // SAFETY: the assertion above checked that the CPU runs the kernel;
                        // `a` and `tile` hold kc·mr and mr·nr values, `b` (kc − 1)·ldb + nr,
                        // and an `onto` tile's mr × nr entries at ldc apart are inside C
                        // (asserted).
                        #[cfg(target_arch = "x86_64")]
                        Kernel::Avx2 => unsafe { avx2::kernel(kc, a, b, ldb, tile, onto) },
                        #[cfg(target_arch = "x86_64")]
                        Kernel::Avx512 => unsafe { avx512::kernel(kc, a, b, ldb, tile, onto) },
                        #[cfg(not(target_arch = "x86_64"))]
                        _ => unreachable!("only the scalar kernel exists off x86-64"),
                    }
                    if onto.is_none() {
                        add_tile(c, ldc, n, i0, j0, mr, tile, subtract);
                    }
                }
            }
        }
    }
}

/// Where a kernel adds its tile straight onto `C`: the tile's first entry, `C`'s leading
/// dimension, and whether it subtracts. Each entry becomes `entry ± sum`, as in [`add_tile`].
#[derive(Clone, Copy)]
struct Onto {
    c: *mut f64,
    ldc: usize,
    subtract: bool,
}

/// Adds (or subtracts) a tile's entries on or above the diagonal and inside `n × n` to `C`;
/// the tile is column-major with `mr` rows.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn add_tile(
    c: &mut [f64],
    ldc: usize,
    n: usize,
    i0: usize,
    j0: usize,
    mr: usize,
    tile: &[f64],
    subtract: bool,
) {
    for (j, sums) in tile.chunks_exact(mr).enumerate() {
        let col = j0 + j;
        if col >= n {
            break;
        }
        let last = (col + 1).min(n); // rows i0..last of this column are on or above the diagonal
        for (i, sum) in (i0..last).zip(sums) {
            let entry = &mut c[i + col * ldc];
            *entry = if subtract { *entry - sum } else { *entry + sum };
        }
    }
}

/// The register tile without SIMD, for CPUs without AVX2 and FMA: the same fused chain.
/// `tile[j·mr + i] = Σ_k a[k·mr + i] · b[k·ldb + j]`.
fn scalar_kernel(
    kc: usize,
    mr: usize,
    nr: usize,
    a: &[f64],
    b: &[f64],
    ldb: usize,
    tile: &mut [f64],
) {
    tile.fill(0.0);
    for k in 0..kc {
        let (a_k, b_k) = (&a[k * mr..][..mr], &b[k * ldb..][..nr]);
        for (sums, b_kj) in tile.chunks_exact_mut(mr).zip(b_k) {
            for (s, a_ki) in sums.iter_mut().zip(a_k) {
                *s = a_ki.mul_add(*b_kj, *s);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::Onto;
    use std::arch::x86_64::*;

    const MR: usize = 8;
    const NR: usize = 6;

    /// `tile[j·MR + i] = Σ_k a[k·MR + i] · b[k·ldb + j]`: an 8 × 6 tile in 12 registers; with
    /// `onto`, the sums are added to (or subtracted from) C there instead.
    ///
    /// # Safety
    /// The CPU must support AVX2 and FMA; `onto`'s MR × NR entries must be inside C.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn kernel(
        kc: usize,
        a: &[f64],
        b: &[f64],
        ldb: usize,
        tile: &mut [f64],
        onto: Option<Onto>,
    ) {
        assert!(a.len() >= kc * MR && b.len() >= (kc - 1) * ldb + NR && tile.len() >= MR * NR);
        let (a, b) = (a.as_ptr(), b.as_ptr());
        let mut acc = [[_mm256_setzero_pd(); 2]; NR];
        for k in 0..kc {
            let a0 = _mm256_loadu_pd(a.add(k * MR));
            let a1 = _mm256_loadu_pd(a.add(k * MR + 4));
            for (j, sums) in acc.iter_mut().enumerate() {
                let b_kj = _mm256_broadcast_sd(&*b.add(k * ldb + j));
                sums[0] = _mm256_fmadd_pd(a0, b_kj, sums[0]);
                sums[1] = _mm256_fmadd_pd(a1, b_kj, sums[1]);
            }
        }
        if let Some(Onto { c, ldc, subtract }) = onto {
            for (j, sums) in acc.iter().enumerate() {
                let column = c.add(j * ldc);
                for (h, sum) in sums.iter().enumerate() {
                    let entries = _mm256_loadu_pd(column.add(4 * h));
                    let updated = if subtract {
                        _mm256_sub_pd(entries, *sum)
                    } else {
                        _mm256_add_pd(entries, *sum)
                    };
                    _mm256_storeu_pd(column.add(4 * h), updated);
                }
            }
            return;
        }
        let out = tile.as_mut_ptr();
        for (j, sums) in acc.iter().enumerate() {
            _mm256_storeu_pd(out.add(j * MR), sums[0]);
            _mm256_storeu_pd(out.add(j * MR + 4), sums[1]);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::Onto;
    use std::arch::x86_64::*;

    const MR: usize = 24;
    const NR: usize = 8;

    /// `tile[j·MR + i] = Σ_k a[k·MR + i] · b[k·ldb + j]`: a 24 × 8 tile in 24 registers; with
    /// `onto`, the sums are added to (or subtracted from) C there instead.
    ///
    /// # Safety
    /// The CPU must support AVX-512F and FMA; `onto`'s MR × NR entries must be inside C.
    #[target_feature(enable = "avx512f,fma")]
    pub(super) unsafe fn kernel(
        kc: usize,
        a: &[f64],
        b: &[f64],
        ldb: usize,
        tile: &mut [f64],
        onto: Option<Onto>,
    ) {
        assert!(a.len() >= kc * MR && b.len() >= (kc - 1) * ldb + NR && tile.len() >= MR * NR);
        let (a, b) = (a.as_ptr(), b.as_ptr());
        let mut acc = [[_mm512_setzero_pd(); 3]; NR];
        for k in 0..kc {
            let rows = [
                _mm512_loadu_pd(a.add(k * MR)),
                _mm512_loadu_pd(a.add(k * MR + 8)),
                _mm512_loadu_pd(a.add(k * MR + 16)),
            ];
            for (j, sums) in acc.iter_mut().enumerate() {
                let b_kj = _mm512_set1_pd(*b.add(k * ldb + j));
                for (sum, x) in sums.iter_mut().zip(rows) {
                    *sum = _mm512_fmadd_pd(x, b_kj, *sum);
                }
            }
        }
        if let Some(Onto { c, ldc, subtract }) = onto {
            for (j, sums) in acc.iter().enumerate() {
                let column = c.add(j * ldc);
                for (h, sum) in sums.iter().enumerate() {
                    let entries = _mm512_loadu_pd(column.add(8 * h));
                    let updated = if subtract {
                        _mm512_sub_pd(entries, *sum)
                    } else {
                        _mm512_add_pd(entries, *sum)
                    };
                    _mm512_storeu_pd(column.add(8 * h), updated);
                }
            }
            return;
        }
        let out = tile.as_mut_ptr();
        for (j, sums) in acc.iter().enumerate() {
            for (h, sum) in sums.iter().enumerate() {
                _mm512_storeu_pd(out.add(j * MR + 8 * h), *sum);
            }
        }
    }
}

/// Σ x_i y_i in four interleaved fused chains (so that the loop runs on vector lanes), then
/// the remainder, in a fixed order.
#[inline(always)]
fn dot(x: &[f64], y: &[f64]) -> f64 {
    let mut sums = [0.0f64; 4];
    let (xs, ys) = (x.chunks_exact(4), y.chunks_exact(4));
    let tail: f64 = xs
        .remainder()
        .iter()
        .zip(ys.remainder())
        .fold(0.0, |s, (a, b)| a.mul_add(*b, s));
    for (a, b) in xs.zip(ys) {
        for l in 0..4 {
            sums[l] = a[l].mul_add(b[l], sums[l]);
        }
    }
    (sums[0] + sums[1]) + (sums[2] + sums[3]) + tail
}

/// Columns per block of [`cholesky_upper`]: the panel solves cost `n²·NB/2` multiply-adds (on
/// vector lanes, along rows), the SYRK updates, near the kernel's peak, take the rest.
const NB: usize = 64;

/// Factors the symmetric matrix held in the upper triangle of `a` (column-major `n × n`) as
/// `UᵀU` with `U` upper triangular, in place; the entries below the diagonal are not used.
///
/// Returns false, leaving `a` part-factored, as soon as a pivot is not positive and finite:
/// the matrix is not numerically positive definite.
pub(crate) fn cholesky_upper(a: &mut [f64], n: usize) -> bool {
    assert!(a.len() >= n * n, "cholesky: the matrix is too small");
    #[cfg(target_arch = "x86_64")]
    if Kernel::best() == Kernel::Avx512 {
        // SAFETY: Kernel::best found AVX-512F, AVX2, FMA and F16C.
        return unsafe { cholesky_upper_avx512(a, n) };
    }
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::has_avx2_fma() {
        // SAFETY: AVX2 and FMA were detected just above.
        return unsafe { cholesky_upper_fma(a, n) };
    }
    cholesky_blocks::<4>(a, n)
}

/// [`cholesky_blocks`] compiled for AVX-512F, its panel's chains 16 entries wide (the four
/// rows' chains take 8 of the 32 registers).
///
/// # Safety
/// The CPU must support AVX-512F, AVX2, FMA and F16C (which rustc takes avx512f to imply).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn cholesky_upper_avx512(a: &mut [f64], n: usize) -> bool {
    cholesky_blocks::<16>(a, n)
}

/// [`cholesky_blocks`] compiled for AVX2 and FMA: the same operations, `mul_add` as one
/// instruction and the dot products on vector lanes; the panel's chains 8 entries wide (8 of
/// the 16 registers).
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn cholesky_upper_fma(a: &mut [f64], n: usize) -> bool {
    cholesky_blocks::<8>(a, n)
}

/// Right-looking blocked Cholesky: for each block of [`NB`] columns, the diagonal block of `U`
/// (by dot products), the panel `U₁₂ = U₁₁⁻ᵀ A₁₂` to its right, and then the trailing matrix
/// less `U₁₂ᵀU₁₂` by [`syrk_upper`]. `W` is the width of the panel solve's chains
/// ([`solve_panel_rows`]), chosen for the build's registers; it does not change the bits.
#[inline(always)]
fn cholesky_blocks<const W: usize>(a: &mut [f64], n: usize) -> bool {
    // The first block's panel is the largest; every entry a block uses is gathered first.
    let mut panel_buffer = Scratch::unset(NB.min(n) * n.saturating_sub(NB));
    let mut negated: Vec<[f64; ROWS_AT_ONCE]> = Vec::new();
    for kb in (0..n).step_by(NB) {
        let nb = NB.min(n - kb);
        let block_end = kb + nb;
        // The diagonal block: U[i, j] = (A[i, j] − Σ_{kb ≤ l < i} U[l, i] U[l, j]) / U[i, i]
        // and U[j, j] = sqrt(A[j, j] − Σ_{kb ≤ l < j} U[l, j]²). Rows above kb were subtracted
        // by the earlier blocks' updates.
        for j in kb..block_end {
            for i in kb..j {
                let s = dot(&a[kb + i * n..i + i * n], &a[kb + j * n..i + j * n]);
                a[i + j * n] = (a[i + j * n] - s) / a[i + i * n];
            }
            let column = &a[kb + j * n..j + j * n];
            let pivot = a[j + j * n] - dot(column, column);
            if !(pivot > 0.0 && pivot.is_finite()) {
                return false;
            }
            a[j + j * n] = pivot.sqrt();
        }
        let rest = n - block_end;
        if rest == 0 {
            break;
        }
        // The panel, row-major (the block's rows l, the columns right of it), so that the
        // substitution runs along contiguous rows and the update reads it while writing the
        // trailing matrix of the same buffer: row_i = (A₁₂ row_i − Σ_{l<i} U[l, i] row_l) / U[i, i].
        // Gathered column by column: each column's nb entries are contiguous in `a`, and
        // the nb rows they go to stay in cache from one column to the next.
        let panel = &mut panel_buffer[..nb * rest];
        for (j, column) in a[block_end * n..].chunks_exact(n).take(rest).enumerate() {
            for (l, x) in column[kb..block_end].iter().enumerate() {
                panel[l * rest + j] = *x;
            }
        }
        // A block with a panel is a full one (only the last can be shorter, and it has no
        // columns to its right), so its rows come in whole groups.
        debug_assert_eq!(nb, NB);
        let block = Diagonal { a, n, kb };
        for i0 in (0..nb).step_by(ROWS_AT_ONCE) {
            solve_panel_rows::<ROWS_AT_ONCE, W>(panel, rest, i0, block, &mut negated);
        }
        for (j, column) in a[block_end * n..]
            .chunks_exact_mut(n)
            .take(rest)
            .enumerate()
        {
            for (l, x) in column[kb..block_end].iter_mut().enumerate() {
                *x = panel[l * rest + j];
            }
        }
        let trailing = &mut a[block_end + block_end * n..];
        syrk_upper(trailing, n, rest, nb, true, |l, row| {
            row.copy_from_slice(&panel[l * rest..(l + 1) * rest]);
        });
    }
    true
}

/// Panel rows solved together by [`solve_panel_rows`]: each row of `U` read serves four.
const ROWS_AT_ONCE: usize = 4;
const _: () = assert!(
    NB.is_multiple_of(ROWS_AT_ONCE),
    "a block's rows come in whole groups"
);

/// The factored diagonal block of [`cholesky_blocks`]: `U[kb + l, kb + i]` and the pivots.
#[derive(Clone, Copy)]
struct Diagonal<'a> {
    a: &'a [f64],
    n: usize,
    kb: usize,
}

impl Diagonal<'_> {
    /// `U[kb + l, kb + i]` for `l < i`: the multipliers of panel row `i`.
    fn column(&self, i: usize) -> &[f64] {
        let (n, kb) = (self.n, self.kb);
        &self.a[kb + (kb + i) * n..kb + i + (kb + i) * n]
    }

    /// `U[kb + i, kb + i]`.
    fn pivot(&self, i: usize) -> f64 {
        self.a[self.kb + i + (self.kb + i) * self.n]
    }
}

/// Rows `i0..i0 + R` of the panel (row-major, `width` entries a row, rows before `i0` solved):
/// each entry `x` of row `i` becomes `(x − Σ_{l<i} U[l, i] · row_l) / U[i, i]`, as the fused
/// chain `x ← x − U[l, i]·y` over `l` in increasing order and then the division.
///
/// The R rows go through the solved rows together, a chunk of `W` entries at a time,
/// with their chains in registers, so that each solved row is loaded once for R rows rather
/// than once a row (the panel is too large for L1, and the solve was bound by those loads).
/// Within the group, each row takes the rows of the group before it from the registers.
/// Every entry sees the same operations in the same order as row by row, so the bits are the
/// same (`cholesky_keeps_its_bits`).
#[inline(always)]
fn solve_panel_rows<const R: usize, const W: usize>(
    panel: &mut [f64],
    width: usize,
    i0: usize,
    u: Diagonal<'_>,
    negated: &mut Vec<[f64; R]>,
) {
    let (solved, group) = panel.split_at_mut(i0 * width);
    let group = &mut group[..R * width];
    // −U[l, i0 + r] for every l < i0 + R, row l holding the R rows' multipliers (0 where l
    // is not before the row: those entries are never used).
    negated.clear();
    negated.extend((0..i0 + R).map(|l| {
        std::array::from_fn(|r| {
            if l < i0 + r {
                -u.column(i0 + r)[l]
            } else {
                0.0
            }
        })
    }));
    let pivots: [f64; R] = std::array::from_fn(|r| u.pivot(i0 + r));
    let full = width - width % W;
    for start in (0..full).step_by(W) {
        solve_chunk::<R, W>(group, solved, width, start, negated, &pivots);
    }
    for start in full..width {
        solve_chunk::<R, 1>(group, solved, width, start, negated, &pivots);
    }
}

/// Entries `start..start + W` of [`solve_panel_rows`]' R rows.
///
/// The chains are indexed (`acc[r][e]`), not borrowed: the compiler then keeps them in
/// registers, and a version that split `acc` into borrowed rows made the Cholesky 3× slower.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
fn solve_chunk<const R: usize, const W: usize>(
    group: &mut [f64],
    solved: &[f64],
    width: usize,
    start: usize,
    negated: &[[f64; R]],
    pivots: &[f64; R],
) {
    let i0 = solved.len() / width;
    let mut acc = [[0.0f64; W]; R];
    for (r, chains) in acc.iter_mut().enumerate() {
        chains.copy_from_slice(&group[r * width + start..][..W]);
    }
    for (row, m) in solved.chunks_exact(width).zip(negated) {
        let y: &[f64; W] = row[start..start + W].try_into().expect("W entries");
        for r in 0..R {
            for e in 0..W {
                acc[r][e] = m[r].mul_add(y[e], acc[r][e]);
            }
        }
    }
    for r in 0..R {
        for q in 0..r {
            let m = negated[i0 + q][r];
            for e in 0..W {
                acc[r][e] = m.mul_add(acc[q][e], acc[r][e]);
            }
        }
        for e in 0..W {
            acc[r][e] /= pivots[r];
        }
    }
    for (r, chains) in acc.iter().enumerate() {
        group[r * width + start..][..W].copy_from_slice(chains);
    }
}

/// Solves `UᵀU x = b` in place, given the factor of [`cholesky_upper`].
pub(crate) fn cholesky_solve(u: &[f64], n: usize, x: &mut [f64]) {
    assert!(
        u.len() >= n * n && x.len() == n,
        "cholesky_solve: shapes do not match"
    );
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::has_avx2_fma() {
        // SAFETY: AVX2 and FMA were detected just above.
        return unsafe { substitutions_fma(u, n, x) };
    }
    substitutions(u, n, x)
}

/// [`substitutions`] compiled for AVX2 and FMA (the same operations).
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn substitutions_fma(u: &[f64], n: usize, x: &mut [f64]) {
    substitutions(u, n, x)
}

/// `Uᵀz = b`, then `Ux = z`.
#[inline(always)]
fn substitutions(u: &[f64], n: usize, x: &mut [f64]) {
    // Uᵀ z = b, forward: z_i = (b_i − Σ_{l<i} U[l, i] z_l) / U[i, i].
    for i in 0..n {
        let s = dot(&u[i * n..i * n + i], &x[..i]);
        x[i] = (x[i] - s) / u[i + i * n];
    }
    // U x = z, backward, a column at a time: x_i = z_i / U[i, i], then z_l −= U[l, i] x_i.
    for i in (0..n).rev() {
        x[i] /= u[i + i * n];
        let xi = x[i];
        for (z, u_li) in x[..i].iter_mut().zip(&u[i * n..i * n + i]) {
            *z = (-u_li).mul_add(xi, *z);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_values::values;

    /// The definition the SYRK follows: per entry, per block of KC rows, a fused chain from
    /// zero, added to (or subtracted from) the entry.
    fn reference(c: &mut [f64], ldc: usize, n: usize, x: &[f64], rows: usize, subtract: bool) {
        for k0 in (0..rows).step_by(KC) {
            for j in 0..n {
                for i in 0..=j {
                    let mut sum = 0.0f64;
                    for k in k0..(k0 + KC).min(rows) {
                        sum = x[k * n + i].mul_add(x[k * n + j], sum);
                    }
                    let e = &mut c[i + j * ldc];
                    *e = if subtract { *e - sum } else { *e + sum };
                }
            }
        }
    }

    #[test]
    fn syrk_has_the_bits_of_its_definition_on_every_kernel() {
        for &(n, rows) in &[
            (1, 1),
            (3, 2),
            (7, 300),
            (8, 256),
            (13, 257),
            (37, 513),
            (100, 40),
            (203, 260),
        ] {
            let x = values(rows * n, (n * 1000 + rows) as u64);
            let ldc = n + 3;
            for subtract in [false, true] {
                let start = values(ldc * n, 7);
                let mut expected = start.clone();
                reference(&mut expected, ldc, n, &x, rows, subtract);
                for kernel in Kernel::available() {
                    let mut c = start.clone();
                    syrk_upper_with(kernel, &mut c, ldc, n, rows, subtract, |k, row| {
                        row.copy_from_slice(&x[k * n..(k + 1) * n])
                    });
                    // Every entry: the upper triangle as defined, the rest untouched.
                    for (i, (got, want)) in c.iter().zip(&expected).enumerate() {
                        assert_eq!(
                            got.to_bits(),
                            want.to_bits(),
                            "n={n} rows={rows} {kernel:?} entry {i}"
                        );
                    }
                }
            }
        }
    }

    /// A = BᵀB/m + I for a random B: symmetric, eigenvalues in [1, (1 + sqrt(n/m))²].
    fn spd(n: usize, seed: u64) -> Vec<f64> {
        let m = 2 * n + 3;
        let b = values(m * n, seed);
        let mut a = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..n {
                let s: f64 = (0..m).map(|k| b[k * n + i] * b[k * n + j]).sum();
                a[i + j * n] = s / m as f64 + if i == j { 1.0 } else { 0.0 };
            }
        }
        a
    }

    /// The factor's bits on a matrix of several blocks, as the Cholesky gave them at commit
    /// 293bba7 (this test, run on that commit's ridge.rs, printed the hash), from every build
    /// of it that this CPU runs: a change of its loops that changes the order of any operation,
    /// and with it the bits of every fit with more than [`NB`] features, fails here.
    #[test]
    fn cholesky_keeps_its_bits() {
        let n = 2 * NB + 37; // two full blocks and a part; panels with and without a tail
        let a = spd(n, 5);
        type Factor = fn(&mut [f64], usize) -> bool;
        let mut builds: Vec<(&str, Factor)> = vec![("portable", cholesky_blocks::<4>)];
        #[cfg(target_arch = "x86_64")]
        {
            if crate::cpu::has_avx2_fma() {
                // SAFETY: AVX2 and FMA were detected just above.
                builds.push(("avx2", |a, n| unsafe { cholesky_upper_fma(a, n) }));
            }
            if Kernel::best() == Kernel::Avx512 {
                // SAFETY: Kernel::best found AVX-512F, AVX2, FMA and F16C.
                builds.push(("avx512", |a, n| unsafe { cholesky_upper_avx512(a, n) }));
            }
        }
        for (build, factor) in builds {
            let mut u = a.clone();
            assert!(factor(&mut u, n), "{build}");
            // FNV-1a over the bits of the upper triangle, column by column.
            let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
            for j in 0..n {
                for i in 0..=j {
                    for byte in u[i + j * n].to_bits().to_le_bytes() {
                        hash = (hash ^ u64::from(byte)).wrapping_mul(0x0100_0000_01b3);
                    }
                }
            }
            assert_eq!(hash, 0x3cec_cf93_a6bc_6e0e, "{build}");
        }
    }

    /// γ_k = k·ε/2 / (1 − k·ε/2), Higham's constant for k roundings (ε/2 the unit roundoff).
    fn gamma(k: usize) -> f64 {
        let ku = k as f64 * f64::EPSILON / 2.0;
        ku / (1.0 - ku)
    }

    #[test]
    fn cholesky_factors_and_solves_within_rounding() {
        // The bounds are Higham's (Accuracy and Stability of Numerical Algorithms, 2nd ed.):
        // Thm 10.3, ÛᵀÛ = A + ΔA with |ΔA| ≤ γ_{n+1}|Ûᵀ||Û|, for any order of the sums (so
        // for the blocked order too); Thm 10.4, the solve is (A + ΔA)x̂ = b with
        // |ΔA| ≤ γ_{3n+1}|Ûᵀ||Û|; and |Ûᵀ||Û| ≤ ‖û_i‖‖û_j‖ entrywise (Cauchy–Schwarz on
        // U's columns).
        for &n in &[1, 2, 5, 63, 64, 65, 130, 201] {
            let a = spd(n, n as u64);
            let mut u = a.clone();
            assert!(cholesky_upper(&mut u, n));
            let norms: Vec<f64> = (0..n)
                .map(|i| (0..=i).map(|l| u[l + i * n].powi(2)).sum::<f64>().sqrt())
                .collect();
            for i in 0..n {
                for j in i..n {
                    // The test's own sum of ÛᵀÛ adds γ_n|Ûᵀ||Û| to the factor's γ_{n+1}.
                    let s: f64 = (0..=i).map(|l| u[l + i * n] * u[l + j * n]).sum();
                    let tol = (gamma(n + 1) + gamma(n)) * norms[i] * norms[j];
                    assert!(
                        (s - a[i + j * n]).abs() <= tol,
                        "n={n} ({i},{j}): {s} vs {}",
                        a[i + j * n]
                    );
                }
            }
            // A x = b for a known x. With b̂ = fl(A x), |b̂ − A x| ≤ γ_n|A||x|, and
            // ‖x̂ − x‖ ≤ ‖A⁻¹‖(‖b̂ − Ax‖ + ‖ΔA‖‖x̂‖) where ‖ΔA‖₂ ≤ ‖ΔA‖_F ≤ γ_{3n+1}Σ‖û_i‖²
            // and ‖A⁻¹‖₂ ≤ 1: A = BᵀB/m + I has no eigenvalue below 1.
            let x_true = values(n, 99);
            let entry = |i: usize, j: usize| a[i.min(j) + i.max(j) * n];
            let mut x: Vec<f64> = (0..n)
                .map(|i| (0..n).map(|j| entry(i, j) * x_true[j]).sum())
                .collect();
            let rhs_error: f64 = (0..n)
                .map(|i| {
                    (0..n)
                        .map(|j| (entry(i, j) * x_true[j]).abs())
                        .sum::<f64>()
                        .powi(2)
                })
                .sum::<f64>()
                .sqrt()
                * gamma(n);
            cholesky_solve(&u, n, &mut x);
            let x_norm = x.iter().map(|v| v * v).sum::<f64>().sqrt();
            let delta_a = gamma(3 * n + 1) * norms.iter().map(|v| v * v).sum::<f64>();
            let error = x
                .iter()
                .zip(&x_true)
                .map(|(g, w)| (g - w).powi(2))
                .sum::<f64>()
                .sqrt();
            assert!(error <= rhs_error + delta_a * x_norm, "n={n}: {error}");
        }
    }

    #[test]
    fn cholesky_refuses_a_matrix_that_is_not_positive_definite() {
        let n = 70;
        let mut a = spd(n, 3);
        a[65 + 65 * n] = -1.0; // a negative pivot in the second block
        assert!(!cholesky_upper(&mut a.clone(), n));
        let mut b = spd(n, 4);
        b[3 + 10 * n] = f64::NAN;
        assert!(!cholesky_upper(&mut b, n));
        let mut zero = vec![0.0; 9];
        assert!(!cholesky_upper(&mut zero, 3));
        a[65 + 65 * n] = f64::INFINITY;
        assert!(!cholesky_upper(&mut a, n));
    }
}

#[cfg(test)]
mod timing {
    use super::*;
    use std::time::Instant;

    /// `cargo test --release ridge::timing -- --ignored --nocapture`: the SYRK on every kernel
    /// this CPU runs, in alternation, and the Cholesky, on the Humanoid baseline's shapes.
    #[test]
    #[ignore]
    fn time_parts() {
        let (n, rows) = (700, 5000);
        let x: Vec<f64> = (0..rows * n)
            .map(|i| ((i * 7919) % 1000) as f64 / 1000.0)
            .collect();
        let mut c = vec![0.0; n * n];
        let kernels: Vec<Kernel> = Kernel::available()
            .into_iter()
            .filter(|k| *k != Kernel::Scalar)
            .collect();
        let mut times = vec![Vec::new(); kernels.len()];
        for _ in 0..7 {
            for (kernel, seconds) in kernels.iter().zip(times.iter_mut()) {
                c.fill(0.0);
                let t = Instant::now();
                syrk_upper_with(*kernel, &mut c, n, n, rows, false, |k, row| {
                    row.copy_from_slice(&x[k * n..(k + 1) * n])
                });
                seconds.push(t.elapsed().as_secs_f64());
            }
        }
        for (kernel, seconds) in kernels.iter().zip(times.iter_mut()) {
            seconds.sort_by(f64::total_cmp);
            let s = seconds[seconds.len() / 2];
            println!(
                "syrk {n}x{rows}, {kernel:?}: median {:.1} ms, {:.1} GFLOP/s",
                s * 1e3,
                (n * n * rows) as f64 / s / 1e9
            );
        }
        for i in 0..n {
            c[i + i * n] += 1.0;
        }
        for _ in 0..3 {
            let mut a = c.clone();
            let t = Instant::now();
            assert!(cholesky_upper(&mut a, n));
            let s = t.elapsed().as_secs_f64();
            println!(
                "cholesky {n}: {:.2} ms, {:.1} GFLOP/s",
                s * 1e3,
                (n * n * n) as f64 / 3.0 / s / 1e9
            );
        }
    }
}
