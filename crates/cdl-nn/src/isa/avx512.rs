//! AVX-512 F + VL (with AVX2 + FMA): sixteen-lane pooling registers, gathered and scattered
//! gradient routing, the masked input gradient of all columns, the register-tiled products and
//! Adam's update compiled for sixteen lanes.

use std::arch::x86_64::*;

use super::Simd;
use super::avx2::{self, pool_vectors_from};
use super::registers::{GROUP, LANES_512, Zmm, chunk};
use crate::adam::Coefficients;
use crate::backward::{DX_LANES, ROUTE_SLOTS, RouteTables};
use crate::gemm::Operands;
use crate::pool::{RowInputs, RowOutputs};

/// The token of AVX-512 F + VL with AVX2 + FMA.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Avx512(());

impl Avx512 {
    /// # Safety
    /// The CPU must have AVX2, FMA, AVX-512F and AVX-512VL.
    pub(super) unsafe fn new() -> Self {
        Avx512(())
    }
}

// SAFETY (every `unsafe` block of the impl): an `Avx512` exists only on a CPU with AVX2, FMA,
// AVX-512F and AVX-512VL (`Avx512::new`), which the functions called need; the other
// requirements are those of `Simd`'s methods, passed on.
impl Simd for Avx512 {
    const VECTOR: bool = true;

    /// Groups of four AVX-512 registers, then the AVX2 loop for the rest.
    #[inline(always)]
    fn pool_vectors<const TOP2: bool>(
        self,
        inputs: &RowInputs<'_>,
        f: usize,
        out: &mut RowOutputs<'_>,
    ) -> usize {
        let start = if f >= GROUP * LANES_512 {
            unsafe { pool_vectors_512::<TOP2>(inputs, f, out) }
        } else {
            0
        };
        unsafe { pool_vectors_from::<TOP2>(inputs, f, out, start) }
    }

    #[inline(always)]
    fn route(
        self,
        g: &[f32],
        arg: &[i32],
        tables: &RouteTables,
        s: usize,
        f: usize,
        gw: &mut [f32],
        gb: &mut [f32],
    ) -> bool {
        unsafe { route(g, arg, tables, s, f, gw, gb) };
        true
    }

    #[inline(always)]
    fn dx_columns(
        self,
        g: &[f32],
        arg: &[i32],
        f: usize,
        wf: &[f32],
        starts: &[usize],
        masks: &[u8],
        lanes: &mut [f32],
        dx: &mut [f32],
    ) -> bool {
        unsafe { dx_columns(g, arg, f, wf, starts, masks, lanes, dx) };
        true
    }

    #[inline(always)]
    fn dx_column(
        self,
        gr: &[f32],
        ar: &[i32],
        wf: &[f32],
        starts: &[usize],
        masks: &[[i32; DX_LANES]],
        lanes: &mut [f32],
        dx: &mut [f32],
    ) -> bool {
        unsafe { avx2::dx_column(gr, ar, wf, starts, masks, lanes, dx) };
        true
    }

    #[inline(always)]
    unsafe fn product(self, m: usize, ops: Operands) -> bool {
        unsafe { gemm(m, ops) };
        true
    }

    #[inline(always)]
    fn adam(
        self,
        c: &Coefficients,
        p: &mut [f32],
        g: &[f32],
        m: &mut [f32],
        v: &mut [f32],
    ) -> bool {
        unsafe { adam(c, p, g, m, v) };
        true
    }
}

/// The groups of four AVX-512 registers of a row; returns how many features it pooled.
#[target_feature(enable = "avx512f")]
unsafe fn pool_vectors_512<const TOP2: bool>(
    inputs: &RowInputs<'_>,
    f: usize,
    out: &mut RowOutputs<'_>,
) -> usize {
    let grouped = f / (GROUP * LANES_512) * (GROUP * LANES_512);
    // SAFETY: this function's own target feature, which its caller guarantees.
    unsafe {
        for c in (0..grouped).step_by(GROUP * LANES_512) {
            chunk::<Zmm, GROUP, TOP2>(inputs, c, out);
        }
    }
    grouped
}

/// [`Coefficients::apply`] compiled for AVX-512F: every element is the same sequence of
/// correctly rounded operations (no fused multiply-add), so the vector width does not change a
/// bit of the result.
#[target_feature(enable = "avx512f")]
unsafe fn adam(c: &Coefficients, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
    c.apply(p, g, m, v)
}

/// Routes the pooled gradient `g` (`[N, F]`) of every column to its arg-max slots (`arg`,
/// `[N, F]`): `gb[slot, e] += g[n, e]` and `gw[row, e] += g[n, e] * value` for the slot's input
/// `(row, value)` in column `n` of `tables`, columns in order, as the scalar loop does (so
/// the sums are the same to the bit). The features `e` of one column go to distinct entries,
/// so 16 of them are one gather, add and scatter; the slot's row and value come from the
/// column's 32-entry tables by a register permute.
#[target_feature(enable = "avx512f")]
unsafe fn route(
    g: &[f32],
    arg: &[i32],
    tables: &RouteTables,
    s: usize,
    f: usize,
    gw: &mut [f32],
    gb: &mut [f32],
) {
    let n = tables.rows.len() / ROUTE_SLOTS;
    assert!(g.len() == n * f && arg.len() == n * f && tables.values.len() == n * ROUTE_SLOTS);
    assert!(s <= ROUTE_SLOTS && gb.len() == s * f && gw.len().is_multiple_of(f.max(1)));
    // `RouteTables::new` checked every row (a multiple of `F`) to be below `limit`.
    assert!(gw.len() == tables.limit && tables.features == f);
    // SAFETY (all blocks): loads and stores of `g`, `arg` and the tables stay in the rows
    // asserted above (the tail's are masked); a lane's slot is checked `< s` before use, so its
    // bias entry `slot * F + e < S * F` and its weight entry `row * F + e < K * F`.
    unsafe {
        let iota = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
        let (fv, sv) = (_mm512_set1_epi32(f as i32), _mm512_set1_epi32(s as i32));
        for col in 0..n {
            let rows = tables.rows.as_ptr().add(col * ROUTE_SLOTS);
            let values = tables.values.as_ptr().add(col * ROUTE_SLOTS);
            let (rows_lo, rows_hi) = (
                _mm512_loadu_si512(rows.cast()),
                _mm512_loadu_si512(rows.add(16).cast()),
            );
            let (values_lo, values_hi) = (_mm512_loadu_ps(values), _mm512_loadu_ps(values.add(16)));
            for e in (0..f).step_by(16) {
                let lanes: __mmask16 = if f - e >= 16 {
                    0xffff
                } else {
                    (1u16 << (f - e)) - 1
                };
                let gr = _mm512_maskz_loadu_ps(lanes, g.as_ptr().add(col * f + e));
                let slot = _mm512_maskz_loadu_epi32(lanes, arg.as_ptr().add(col * f + e));
                assert!(
                    _mm512_mask_cmpge_epu32_mask(lanes, slot, sv) == 0,
                    "arg-max slot out of range"
                );
                let feature = _mm512_add_epi32(iota, _mm512_set1_epi32(e as i32));
                let bias_at = _mm512_add_epi32(_mm512_mullo_epi32(slot, fv), feature);
                let bias =
                    _mm512_mask_i32gather_ps::<4>(_mm512_setzero_ps(), lanes, bias_at, gb.as_ptr());
                _mm512_mask_i32scatter_ps::<4>(
                    gb.as_mut_ptr(),
                    lanes,
                    bias_at,
                    _mm512_add_ps(bias, gr),
                );
                let row = _mm512_permutex2var_epi32(rows_lo, slot, rows_hi);
                let value = _mm512_permutex2var_ps(values_lo, slot, values_hi);
                let weight_at = _mm512_add_epi32(row, feature);
                let weight = _mm512_mask_i32gather_ps::<4>(
                    _mm512_setzero_ps(),
                    lanes,
                    weight_at,
                    gw.as_ptr(),
                );
                let sum = _mm512_add_ps(weight, _mm512_mul_ps(gr, value));
                _mm512_mask_i32scatter_ps::<4>(gw.as_mut_ptr(), lanes, weight_at, sum);
            }
        }
    }
}

/// [`super::avx2::dx_column`] over every column, with AVX-512VL mask registers: `g` and `arg` are
/// `[N, F]`, `wf` is `[F, K + DX_LANES]`, `dx` is `[N, K]`, and `masks[slot]` has the slot's
/// first `width` bits set. The weights are read unmasked (each row of `wf` has `DX_LANES`
/// floats of padding), so the lanes past a slot's width add up values that are never stored.
#[target_feature(enable = "avx512f,avx512vl")]
#[allow(clippy::too_many_arguments)]
unsafe fn dx_columns(
    g: &[f32],
    arg: &[i32],
    f: usize,
    wf: &[f32],
    starts: &[usize],
    masks: &[u8],
    lanes: &mut [f32],
    dx: &mut [f32],
) {
    let s = masks.len();
    assert!(f > 0 && g.len().is_multiple_of(f) && arg.len() == g.len());
    let cols = g.len() / f;
    assert!(cols > 0 && dx.len().is_multiple_of(cols));
    let k = dx.len() / cols;
    let kp = k + DX_LANES;
    assert!(lanes.len() == s * DX_LANES && starts.len() == s && wf.len() == f * kp);
    let width = |m: u8| m.count_ones() as usize;
    assert!(
        masks
            .iter()
            .zip(starts)
            .all(|(&m, &start)| start + width(m) <= k)
    );
    // SAFETY (all blocks): accumulators lie within `lanes` (`slot < s` is asserted); a weight
    // load reads `DX_LANES` floats from column `starts[slot] <= K` of a row of `K + DX_LANES`;
    // a masked store writes only the slot's own `width` columns of its row of `dx` (asserted
    // above).
    unsafe {
        let zero = _mm256_setzero_ps();
        for col in 0..cols {
            for slot in 0..s {
                _mm256_storeu_ps(lanes.as_mut_ptr().add(slot * DX_LANES), zero);
            }
            let (gr, ar) = (&g[col * f..(col + 1) * f], &arg[col * f..(col + 1) * f]);
            for (e, (&g, &slot)) in gr.iter().zip(ar).enumerate() {
                let slot = slot as usize;
                assert!(slot < s);
                let acc = lanes.as_mut_ptr().add(slot * DX_LANES);
                let w = _mm256_loadu_ps(wf.as_ptr().add(e * kp + *starts.get_unchecked(slot)));
                let sum = _mm256_add_ps(_mm256_loadu_ps(acc), _mm256_mul_ps(_mm256_set1_ps(g), w));
                _mm256_storeu_ps(acc, sum);
            }
            let row = dx.as_mut_ptr().add(col * k);
            for (slot, (&start, &mask)) in starts.iter().zip(masks).enumerate() {
                let acc = _mm256_loadu_ps(lanes.as_ptr().add(slot * DX_LANES));
                _mm256_mask_storeu_ps(row.add(start), mask, acc);
            }
        }
    }
}

/// The register-tiled product of [`crate::gemm`]: a tile of `MR` rows by up to four vectors
/// of 16 columns is accumulated over `k` (one broadcast of `A` and one fused multiply-add per
/// vector), and only then added into `C`.
///
/// # Safety
/// The CPU must have AVX-512F, and the pointers must cover `m` rows of the shapes as
/// [`crate::gemm`] checks.
#[target_feature(enable = "avx512f")]
unsafe fn gemm(m: usize, ops: Operands) {
    let n = ops.n;
    // SAFETY: this function's own target feature; the column blocks and row tiles below
    // stay inside `m x n`.
    unsafe {
        for col in (0..n).step_by(4 * LANES_512) {
            let width = (n - col).min(4 * LANES_512);
            match width.div_ceil(LANES_512) {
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
    let tail = width - (NV - 1) * LANES_512;
    let mask: __mmask16 = if tail == LANES_512 {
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
                    _mm512_maskz_loadu_ps(mask, brow.add(v * LANES_512))
                } else {
                    _mm512_loadu_ps(brow.add(v * LANES_512))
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
                let p = crow.add(v * LANES_512);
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
