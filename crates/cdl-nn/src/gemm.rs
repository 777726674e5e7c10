//! The small dense products of the fused pass: `C = beta * C + A B` with `A` read through
//! explicit (row, column) strides, `B` row-major and `C` row-major.
//!
//! The products here are at most a few hundred rows by 64 - 128 columns, so every operand sits
//! in L1 and packing them into panels (what `matrixmultiply` does on every call, about a third
//! of its time at these shapes) is pure overhead. Where the CPU has AVX-512F, [`gemm`] runs a
//! register-tiled kernel straight off the operands: a tile of `MR` rows by up to four vectors
//! of 16 columns is accumulated over `k` (one broadcast of `A` and one fused multiply-add per
//! vector), and only then added into `C`. Elsewhere it calls `matrixmultiply`. Each element of
//! `C` is one sum over `k` in index order, so the result does not depend on how rows are tiled
//! (and so not on the number of threads).

/// Whether [`gemm`] runs the tiled AVX-512 kernel on this CPU.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
fn tiled_kernel() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `C[m, n] = beta * C + A[m, k] B[k, n]`, with `A(r, q) = a[r * a_strides.0 + q *
/// a_strides.1]`, `B` row-major with row stride `ldb`, `C` row-major with row stride `n`.
/// `beta` must be 0 (`C` is then only written, never read) or 1.
///
/// # Panics
/// If a slice is too short for its shape.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    a_strides: (usize, usize),
    b: &[f32],
    ldb: usize,
    beta: f32,
    c: &mut [f32],
) {
    assert!(c.len() >= m * n);
    assert!(beta == 0.0 || beta == 1.0, "beta must be 0 or 1");
    // SAFETY: `c` holds the `m x n` elements the product reads (with beta 1) and writes.
    unsafe { product(m, k, n, a, a_strides, b, ldb, beta == 1.0, c.as_mut_ptr()) }
}

/// `A[m, k] B[k, n]` (operands as in [`gemm`]) in a new row-major `[m, n]` buffer, written
/// once: no zero-fill before the product.
///
/// # Panics
/// If a slice is too short for its shape.
pub(crate) fn gemm_new(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    a_strides: (usize, usize),
    b: &[f32],
    ldb: usize,
) -> Vec<f32> {
    if k == 0 {
        return vec![0.0; m * n];
    }
    let mut c = Vec::with_capacity(m * n);
    // SAFETY: the buffer has room for `m x n` elements; with `accumulate` false the product
    // only writes them (both kernels write every element of `C` when `k > 0` and never read
    // it: the tiled kernel stores its accumulators, `matrixmultiply` documents that C need not
    // be initialised when beta is 0), so all are initialised before `set_len`.
    unsafe {
        product(m, k, n, a, a_strides, b, ldb, false, c.as_mut_ptr());
        c.set_len(m * n);
    }
    c
}

/// [`gemm`] into `c`, accumulating into it or not.
///
/// # Safety
/// `c` must be valid for writes of `m * n` elements (and for reads if `accumulate`).
#[allow(clippy::too_many_arguments)]
unsafe fn product(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    a_strides: (usize, usize),
    b: &[f32],
    ldb: usize,
    accumulate: bool,
    c: *mut f32,
) {
    if m == 0 || n == 0 {
        return;
    }
    let end =
        |rows: usize, cols: usize, (rs, cs): (usize, usize)| (rows - 1) * rs + (cols - 1) * cs + 1;
    if k > 0 {
        assert!(a.len() >= end(m, k, a_strides) && b.len() >= end(k, n, (ldb, 1)));
    }
    #[cfg(target_arch = "x86_64")]
    if tiled_kernel() {
        // SAFETY: the CPU has AVX-512F (checked just above); the assert keeps every element
        // the kernel reads of A and B inside its slice, and the caller vouches for `c`.
        unsafe {
            avx512::gemm(
                m,
                avx512::Operands {
                    k,
                    n,
                    a: a.as_ptr(),
                    a_strides,
                    b: b.as_ptr(),
                    ldb,
                    accumulate,
                    c,
                },
            )
        };
        return;
    }
    // SAFETY: as above; `c` is the caller's unique buffer, so nothing aliases it.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            a_strides.0 as isize,
            a_strides.1 as isize,
            b.as_ptr(),
            ldb as isize,
            1,
            if accumulate { 1.0 } else { 0.0 },
            c,
            n as isize,
            1,
        );
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    const LANES: usize = 16;

    /// The operands of one `m`-row product: the raw parts of the slices [`super::gemm`]
    /// checked; `accumulate` is `beta == 1`.
    #[derive(Clone, Copy)]
    pub(super) struct Operands {
        pub(super) k: usize,
        pub(super) n: usize,
        pub(super) a: *const f32,
        pub(super) a_strides: (usize, usize),
        pub(super) b: *const f32,
        pub(super) ldb: usize,
        pub(super) accumulate: bool,
        pub(super) c: *mut f32,
    }

    /// See [`super::gemm`].
    ///
    /// # Safety
    /// The CPU must have AVX-512F, and the pointers must cover `m` rows of the shapes as
    /// [`super::gemm`] checks.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn gemm(m: usize, ops: Operands) {
        let n = ops.n;
        // SAFETY: this function's own target feature; the column blocks and row tiles below
        // stay inside `m x n`.
        unsafe {
            for col in (0..n).step_by(4 * LANES) {
                let width = (n - col).min(4 * LANES);
                match width.div_ceil(LANES) {
                    4 => rows::<6, 4>(ops, m, col, width),
                    3 => rows::<8, 3>(ops, m, col, width),
                    2 => rows::<12, 2>(ops, m, col, width),
                    _ => rows::<16, 1>(ops, m, col, width),
                }
            }
        }
    }

    /// Rows `0 .. m` of the column block `col .. col + width` (`NV` vectors): tiles of `MR`
    /// rows, then of 4, 2 and 1 for the rest.
    #[inline(always)]
    unsafe fn rows<const MR: usize, const NV: usize>(
        ops: Operands,
        m: usize,
        col: usize,
        width: usize,
    ) {
        let tail = width - (NV - 1) * LANES;
        let mask: __mmask16 = if tail == LANES {
            0xffff
        } else {
            (1u16 << tail) - 1
        };
        let mut row = 0;
        // SAFETY: every tile lies inside rows `0 .. m` and the block's columns.
        unsafe {
            while row + MR <= m {
                tile::<MR, NV>(ops, row, col, mask);
                row += MR;
            }
            while row + 4 <= m {
                tile::<4, NV>(ops, row, col, mask);
                row += 4;
            }
            while row + 2 <= m {
                tile::<2, NV>(ops, row, col, mask);
                row += 2;
            }
            if row < m {
                tile::<1, NV>(ops, row, col, mask);
            }
        }
    }

    /// `C[row .. row + MR, col ..]` over `NV` vectors, the last one under `mask`.
    #[inline(always)]
    unsafe fn tile<const MR: usize, const NV: usize>(
        ops: Operands,
        row: usize,
        col: usize,
        mask: __mmask16,
    ) {
        // SAFETY: the caller keeps the tile inside `C` and `B`'s columns `col .. col + width`
        // (the masked last vector reads and writes only the block's columns).
        unsafe {
            let mut acc = [[_mm512_setzero_ps(); NV]; MR];
            let (ars, acs) = ops.a_strides;
            let a0 = ops.a.add(row * ars);
            for q in 0..ops.k {
                let brow = ops.b.add(q * ops.ldb + col);
                let mut bv = [_mm512_setzero_ps(); NV];
                for (v, bvv) in bv.iter_mut().enumerate() {
                    *bvv = if v + 1 == NV {
                        _mm512_maskz_loadu_ps(mask, brow.add(v * LANES))
                    } else {
                        _mm512_loadu_ps(brow.add(v * LANES))
                    };
                }
                let aq = a0.add(q * acs);
                for (r, acc_r) in acc.iter_mut().enumerate() {
                    let av = _mm512_set1_ps(*aq.add(r * ars));
                    for (acc_rv, &bvv) in acc_r.iter_mut().zip(&bv) {
                        *acc_rv = _mm512_fmadd_ps(av, bvv, *acc_rv);
                    }
                }
            }
            for (r, acc_r) in acc.iter().enumerate() {
                let crow = ops.c.add((row + r) * ops.n + col);
                for (v, &value) in acc_r.iter().enumerate() {
                    let p = crow.add(v * LANES);
                    let lanes = if v + 1 == NV { mask } else { 0xffff };
                    let value = if ops.accumulate {
                        _mm512_add_ps(_mm512_maskz_loadu_ps(lanes, p), value)
                    } else {
                        value
                    };
                    _mm512_mask_storeu_ps(p, lanes, value);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{gemm, gemm_new};

    /// `C = beta * C + A B` in f64, the plain way.
    #[allow(clippy::too_many_arguments)]
    fn reference(
        m: usize,
        k: usize,
        n: usize,
        a: &[f32],
        (ars, acs): (usize, usize),
        b: &[f32],
        ldb: usize,
        beta: f32,
        c: &[f32],
    ) -> Vec<f64> {
        (0..m * n)
            .map(|p| {
                let (r, col) = (p / n, p % n);
                let sum: f64 = (0..k)
                    .map(|q| f64::from(a[r * ars + q * acs]) * f64::from(b[q * ldb + col]))
                    .sum();
                f64::from(beta) * f64::from(c[p]) + sum
            })
            .collect()
    }

    fn values(len: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        (0..len)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
            })
            .collect()
    }

    #[test]
    fn matches_the_plain_product_for_every_shape_and_layout() {
        let sizes = [1usize, 2, 3, 5, 7, 13, 16, 17, 32, 33, 64, 70, 128, 130];
        let mut case = 0u64;
        for &m in &[1usize, 2, 5, 6, 7, 12, 13, 64, 67] {
            for &k in &[0usize, 1, 5, 32, 64] {
                for &n in &sizes {
                    for transposed in [false, true] {
                        for beta in [0.0f32, 1.0] {
                            case += 1;
                            let (a_strides, a_len) = if transposed {
                                ((1, m), k.max(1) * m)
                            } else {
                                ((k, 1), m * k.max(1))
                            };
                            let ldb = n + 3; // a row stride beyond the used columns
                            let a = values(a_len, case);
                            let b = values(k.max(1) * ldb, case + 1000);
                            let c0 = values(m * n, case + 2000);
                            let mut c = c0.clone();
                            gemm(m, k, n, &a, a_strides, &b, ldb, beta, &mut c);
                            let want = reference(m, k, n, &a, a_strides, &b, ldb, beta, &c0);
                            for (p, (&got, &want)) in c.iter().zip(&want).enumerate() {
                                assert!(
                                    (f64::from(got) - want).abs() <= 1e-5 * (1.0 + want.abs()),
                                    "m {m} k {k} n {n} transposed {transposed} beta {beta} \
                                     at {p}: {got} vs {want}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn beta_zero_ignores_what_c_held() {
        let (m, k, n) = (7, 5, 21);
        let a = values(m * k, 1);
        let b = values(k * n, 2);
        let mut clean = vec![0.0f32; m * n];
        let mut dirty = vec![f32::NAN; m * n];
        gemm(m, k, n, &a, (k, 1), &b, n, 0.0, &mut clean);
        gemm(m, k, n, &a, (k, 1), &b, n, 0.0, &mut dirty);
        assert_eq!(clean, dirty);
    }

    #[test]
    fn a_new_product_equals_the_product_into_zeros() {
        // Shapes that take every tile height and a masked last vector, and k = 0.
        for (m, k, n) in [(13, 64, 64), (7, 5, 21), (3, 0, 5), (1, 9, 70)] {
            let a = values(m * k, 5);
            let b = values(k * n, 6);
            let mut into = vec![0.0f32; m * n];
            gemm(m, k, n, &a, (k, 1), &b, n, 0.0, &mut into);
            assert_eq!(
                gemm_new(m, k, n, &a, (k, 1), &b, n),
                into,
                "{m} x {k} x {n}"
            );
        }
    }

    #[test]
    fn tiling_does_not_change_a_row() {
        // Row r of a product is the same bits whether it is computed alone or in a tile: a
        // property of the AVX-512 kernel (`matrixmultiply`, the fallback, promises nothing).
        if !super::tiled_kernel() {
            return;
        }
        let (m, k, n) = (13, 64, 64);
        let a = values(m * k, 3);
        let b = values(k * n, 4);
        let mut all = vec![0.0f32; m * n];
        gemm(m, k, n, &a, (k, 1), &b, n, 0.0, &mut all);
        for r in 0..m {
            let mut one = vec![0.0f32; n];
            gemm(1, k, n, &a[r * k..], (k, 1), &b, n, 0.0, &mut one);
            assert_eq!(one, all[r * n..(r + 1) * n], "row {r}");
        }
    }

    #[test]
    #[should_panic(expected = "beta must be 0 or 1")]
    fn other_betas_are_refused() {
        let mut c = vec![0.0f32; 4];
        gemm(2, 2, 2, &[1.0; 4], (2, 1), &[1.0; 4], 2, 0.5, &mut c);
    }
}
