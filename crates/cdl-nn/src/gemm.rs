//! The small dense products of the fused pass: `C = beta * C + A B` with `A` read through
//! explicit (row, column) strides, `B` row-major and `C` row-major.
//!
//! The products here are at most a few hundred rows by 64 - 128 columns, so every operand sits
//! in L1 and packing them into panels (what `matrixmultiply` does on every call, about a third
//! of its time at these shapes) is pure overhead. With AVX-512, [`gemm`] runs a register-tiled
//! kernel straight off the operands ([`Simd::product`]); elsewhere it calls `matrixmultiply`. Each element of
//! `C` is one sum over `k` in index order, so the result does not depend on how rows are tiled
//! (and so not on the number of threads).

use crate::error::NnError;
use crate::isa::Simd;
use crate::scratch::{filled, reserved};

/// The operands of one `m`-row product: the raw parts of the slices [`gemm`] checked;
/// `accumulate` is `beta == 1`.
#[derive(Clone, Copy)]
pub(crate) struct Operands {
    pub(crate) k: usize,
    pub(crate) n: usize,
    pub(crate) a: *const f32,
    pub(crate) a_strides: (usize, usize),
    pub(crate) b: *const f32,
    pub(crate) ldb: usize,
    pub(crate) accumulate: bool,
    pub(crate) c: *mut f32,
}

/// `C[m, n] = beta * C + A[m, k] B[k, n]`, with `A(r, q) = a[r * a_strides.0 + q *
/// a_strides.1]`, `B` row-major with row stride `ldb`, `C` row-major with row stride `n`.
/// `beta` must be 0 (`C` is then only written, never read) or 1.
///
/// # Panics
/// If a slice is too short for its shape.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm<I: Simd>(
    isa: I,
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
    unsafe {
        product(
            isa,
            m,
            k,
            n,
            a,
            a_strides,
            b,
            ldb,
            beta == 1.0,
            c.as_mut_ptr(),
        )
    }
}

/// `A[m, k] B[k, n]` (operands as in [`gemm`]) in a new row-major `[m, n]` buffer, written
/// once: no zero-fill before the product. The buffer is allocated fallibly: where it cannot
/// be, the error names it as `what`.
///
/// # Panics
/// If a slice is too short for its shape.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_new<I: Simd>(
    isa: I,
    what: &'static str,
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    a_strides: (usize, usize),
    b: &[f32],
    ldb: usize,
) -> Result<Vec<f32>, NnError> {
    if k == 0 {
        return filled(what, &[m, n], 0.0);
    }
    let mut c = reserved(what, &[m, n])?;
    // SAFETY: the buffer has room for `m x n` elements; with `accumulate` false the product
    // only writes them (both kernels write every element of `C` when `k > 0` and never read
    // it: the tiled kernel stores its accumulators, `matrixmultiply` documents that C need not
    // be initialised when beta is 0), so all are initialised before `set_len`.
    unsafe {
        product(isa, m, k, n, a, a_strides, b, ldb, false, c.as_mut_ptr());
        c.set_len(m * n);
    }
    Ok(c)
}

/// [`gemm`] into `c`, accumulating into it or not.
///
/// # Safety
/// `c` must be valid for writes of `m * n` elements (and for reads if `accumulate`).
#[allow(clippy::too_many_arguments)]
unsafe fn product<I: Simd>(
    isa: I,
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
    let ops = Operands {
        k,
        n,
        a: a.as_ptr(),
        a_strides,
        b: b.as_ptr(),
        ldb,
        accumulate,
        c,
    };
    // SAFETY: the assert keeps every element the kernel reads of A and B inside its slice, and
    // the caller vouches for `c`.
    if unsafe { isa.product(m, ops) } {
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

#[cfg(test)]
mod tests {
    use super::{gemm, gemm_new};
    use crate::isa::{Check, Isa, Scalar, Simd, Stage, check_every_set};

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

    struct PlainProduct;

    impl Check for PlainProduct {
        fn check<I: Simd>(&self, isa: I) {
            matches_the_plain_product(isa)
        }
    }

    #[test]
    fn matches_the_plain_product_for_every_shape_and_layout() {
        check_every_set(PlainProduct);
    }

    fn matches_the_plain_product<I: Simd>(isa: I) {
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
                            gemm(isa, m, k, n, &a, a_strides, &b, ldb, beta, &mut c);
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

    struct BetaZero;

    impl Check for BetaZero {
        fn check<I: Simd>(&self, isa: I) {
            beta_zero_ignores_c(isa)
        }
    }

    #[test]
    fn beta_zero_ignores_what_c_held() {
        check_every_set(BetaZero);
    }

    fn beta_zero_ignores_c<I: Simd>(isa: I) {
        let (m, k, n) = (7, 5, 21);
        let a = values(m * k, 1);
        let b = values(k * n, 2);
        let mut clean = vec![0.0f32; m * n];
        let mut dirty = vec![f32::NAN; m * n];
        gemm(isa, m, k, n, &a, (k, 1), &b, n, 0.0, &mut clean);
        gemm(isa, m, k, n, &a, (k, 1), &b, n, 0.0, &mut dirty);
        assert_eq!(clean, dirty);
    }

    struct NewProduct;

    impl Check for NewProduct {
        fn check<I: Simd>(&self, isa: I) {
            new_product_equals_product_into_zeros(isa)
        }
    }

    #[test]
    fn a_new_product_equals_the_product_into_zeros() {
        check_every_set(NewProduct);
    }

    fn new_product_equals_product_into_zeros<I: Simd>(isa: I) {
        // Shapes that take every tile height and a masked last vector, and k = 0.
        for (m, k, n) in [(13, 64, 64), (7, 5, 21), (3, 0, 5), (1, 9, 70)] {
            let a = values(m * k, 5);
            let b = values(k * n, 6);
            let mut into = vec![0.0f32; m * n];
            gemm(isa, m, k, n, &a, (k, 1), &b, n, 0.0, &mut into);
            assert_eq!(
                gemm_new(isa, "product", m, k, n, &a, (k, 1), &b, n).unwrap(),
                into,
                "{m} x {k} x {n}"
            );
        }
    }

    struct RowByRow;

    impl Stage for RowByRow {
        type Output = ();
        fn run<I: Simd>(self, isa: I) {
            tiling_keeps_rows(isa)
        }
    }

    #[test]
    fn tiling_does_not_change_a_row() {
        // Row r of a product is the same bits whether it is computed alone or in a tile: a
        // property of the AVX-512 kernel (`matrixmultiply`, the fallback, promises nothing).
        if Isa::detect() == Isa::Avx512 {
            Isa::Avx512.run(RowByRow);
        }
    }

    fn tiling_keeps_rows<I: Simd>(isa: I) {
        let (m, k, n) = (13, 64, 64);
        let a = values(m * k, 3);
        let b = values(k * n, 4);
        let mut all = vec![0.0f32; m * n];
        gemm(isa, m, k, n, &a, (k, 1), &b, n, 0.0, &mut all);
        for r in 0..m {
            let mut one = vec![0.0f32; n];
            gemm(isa, 1, k, n, &a[r * k..], (k, 1), &b, n, 0.0, &mut one);
            assert_eq!(one, all[r * n..(r + 1) * n], "row {r}");
        }
    }

    #[test]
    #[should_panic(expected = "beta must be 0 or 1")]
    fn other_betas_are_refused() {
        let mut c = vec![0.0f32; 4];
        gemm(
            Scalar,
            2,
            2,
            2,
            &[1.0; 4],
            (2, 1),
            &[1.0; 4],
            2,
            0.5,
            &mut c,
        );
    }
}
