//! AVX2 + FMA: the eight-lane pooling registers and the masked input-gradient column.

use super::Simd;
use super::registers::{GROUP, Ymm, chunk};
use crate::backward::DX_LANES;
use crate::pool::{LANES, RowInputs, RowOutputs};

/// The token of AVX2 + FMA.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Avx2(());

impl Avx2 {
    /// # Safety
    /// The CPU must have AVX2 and FMA.
    pub(super) unsafe fn new() -> Self {
        Avx2(())
    }
}

// SAFETY (every `unsafe` block of the impl): an `Avx2` exists only on a CPU with AVX2 and FMA
// (`Avx2::new`), which the functions called need.
impl Simd for Avx2 {
    const VECTOR: bool = true;

    #[inline(always)]
    fn pool_vectors<const TOP2: bool>(
        self,
        inputs: &RowInputs<'_>,
        f: usize,
        out: &mut RowOutputs<'_>,
    ) -> usize {
        unsafe { pool_vectors_from::<TOP2>(inputs, f, out, 0) }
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
        unsafe { dx_column(gr, ar, wf, starts, masks, lanes, dx) };
        true
    }
}

/// Features `start .. f` of a row rounded down to [`LANES`], in groups of four AVX2 registers
/// then single ones (`start` is where wider registers stopped). Returns how many features the
/// row has pooled (`f` rounded down to [`LANES`]); [`crate::pool::pool_row`] does the tail.
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn pool_vectors_from<const TOP2: bool>(
    inputs: &RowInputs<'_>,
    f: usize,
    out: &mut RowOutputs<'_>,
    start: usize,
) -> usize {
    let grouped = start + (f - start) / (GROUP * LANES) * (GROUP * LANES);
    let vectors = f / LANES * LANES;
    // SAFETY: this function's own target features, which its caller guarantees.
    unsafe {
        for c in (start..grouped).step_by(GROUP * LANES) {
            chunk::<Ymm, GROUP, TOP2>(inputs, c, out);
        }
        for c in (grouped..vectors).step_by(LANES) {
            chunk::<Ymm, 1, TOP2>(inputs, c, out);
        }
    }
    vectors
}

/// One column's input gradient: `dx[c] = sum_e gr[e] * wf[e, c]` over the features `e` whose
/// arg-max slot `ar[e]` holds column `c`, summed in feature order (as the scalar loop does, so
/// the result is the same to the bit). Each slot's sum runs in its own `DX_LANES`-wide
/// accumulator in `lanes` (`[S * DX_LANES]`), whose loads read the lanes `masks[slot]` sets
/// ([`crate::backward::dx_masks`]) from column `starts[slot]` (`wf` is `[F, K + DX_LANES]`, `dx` is `[K]`; the
/// action slot's mask is empty). A fixed-width masked step per feature replaces the scalar
/// loop's inner loop of 1 to 5 columns, whose length the branch predictor cannot know.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn dx_column(
    gr: &[f32],
    ar: &[i32],
    wf: &[f32],
    starts: &[usize],
    masks: &[[i32; DX_LANES]],
    lanes: &mut [f32],
    dx: &mut [f32],
) {
    use std::arch::x86_64::*;
    let s = masks.len();
    let k = dx.len();
    let kp = k + DX_LANES;
    assert!(lanes.len() == s * DX_LANES && starts.len() == s && ar.len() == gr.len());
    assert!(wf.len() == gr.len() * kp && starts.iter().all(|&start| start <= k));
    // SAFETY (all blocks): accumulators lie within `lanes` (`slot < s` is asserted); a masked
    // load or store touches only the slot's own columns, `starts[slot] .. starts[slot] +
    // width` with `width <= DX_LANES` columns within the slot (and `wf`'s rows have
    // `DX_LANES` floats of padding).
    unsafe {
        let zero = _mm256_setzero_ps();
        for slot in 0..s {
            _mm256_storeu_ps(lanes.as_mut_ptr().add(slot * DX_LANES), zero);
        }
        for (e, (&g, &slot)) in gr.iter().zip(ar).enumerate() {
            let slot = slot as usize;
            assert!(slot < s);
            let acc = lanes.as_mut_ptr().add(slot * DX_LANES);
            let mask = _mm256_loadu_si256(masks[slot].as_ptr().cast());
            let w = _mm256_maskload_ps(wf.as_ptr().add(e * kp + starts[slot]), mask);
            let sum = _mm256_add_ps(_mm256_loadu_ps(acc), _mm256_mul_ps(_mm256_set1_ps(g), w));
            _mm256_storeu_ps(acc, sum);
        }
        for (slot, (&start, mask)) in starts.iter().zip(masks).enumerate() {
            let mask = _mm256_loadu_si256(mask.as_ptr().cast());
            let acc = _mm256_loadu_ps(lanes.as_ptr().add(slot * DX_LANES));
            _mm256_maskstore_ps(dx.as_mut_ptr().add(start), mask, acc);
        }
    }
}
