//! The registers of the explicit pooling loop (AVX2 and AVX-512): the running max, arg-max
//! and second largest stay in registers (the portable loop's arrays end up in memory), several
//! registers at a time.

use std::arch::x86_64::*;

use crate::pool::{LANES, RowInputs, RowOutputs, Source};

/// Registers pooled together, so consecutive slots' compare-and-select chains overlap.
pub(super) const GROUP: usize = 4;

/// Lanes of an AVX-512 register.
pub(super) const LANES_512: usize = 16;

/// One instruction set's registers and the operations the pooling chunk needs: `Vf` holds
/// features, `Vi` slot indices. `update` folds the features `v` of slot `slot` into the
/// running max `mo`, arg-max `ma` and (with `TOP2`) second largest `ms`: strict `>`, so
/// ties keep the earlier slot and NaN never wins.
pub(super) trait Registers {
    type Vf: Copy;
    type Vi: Copy;
    const LANES: usize;
    unsafe fn splat(x: f32) -> Self::Vf;
    unsafe fn splat_slot(slot: i32) -> Self::Vi;
    unsafe fn load(p: *const f32) -> Self::Vf;
    unsafe fn mul_add(b: Self::Vf, x: Self::Vf, w: Self::Vf) -> Self::Vf;
    unsafe fn update<const TOP2: bool>(
        v: Self::Vf,
        slot: Self::Vi,
        mo: &mut Self::Vf,
        ma: &mut Self::Vi,
        ms: &mut Self::Vf,
    );
    unsafe fn store(p: *mut f32, v: Self::Vf);
    unsafe fn store_slots(p: *mut i32, v: Self::Vi);
}

/// AVX2's registers: eight lanes, slot indices kept as floats' bits.
pub(super) struct Ymm;
/// AVX-512's registers: sixteen lanes, comparisons into mask registers.
pub(super) struct Zmm;

impl Registers for Ymm {
    type Vf = __m256;
    type Vi = __m256;
    const LANES: usize = LANES;
    #[inline(always)]
    unsafe fn splat(x: f32) -> __m256 {
        unsafe { _mm256_set1_ps(x) }
    }
    #[inline(always)]
    unsafe fn splat_slot(slot: i32) -> __m256 {
        unsafe { _mm256_castsi256_ps(_mm256_set1_epi32(slot)) }
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> __m256 {
        unsafe { _mm256_loadu_ps(p) }
    }
    /// `b + x * w` as a multiply then an add, as the portable loop computes it.
    #[inline(always)]
    unsafe fn mul_add(b: __m256, x: __m256, w: __m256) -> __m256 {
        unsafe { _mm256_add_ps(b, _mm256_mul_ps(x, w)) }
    }
    #[inline(always)]
    unsafe fn update<const TOP2: bool>(
        v: __m256,
        slot: __m256,
        mo: &mut __m256,
        ma: &mut __m256,
        ms: &mut __m256,
    ) {
        unsafe {
            let gt = _mm256_cmp_ps::<_CMP_GT_OQ>(v, *mo);
            if TOP2 {
                let loser = _mm256_blendv_ps(v, *mo, gt);
                let better = _mm256_cmp_ps::<_CMP_GT_OQ>(loser, *ms);
                *ms = _mm256_blendv_ps(*ms, loser, better);
            }
            // max_ps(v, mo) is `v > mo ? v : mo`, NaN and ties included.
            *mo = _mm256_max_ps(v, *mo);
            *ma = _mm256_blendv_ps(*ma, slot, gt);
        }
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: __m256) {
        unsafe { _mm256_storeu_ps(p, v) }
    }
    #[inline(always)]
    unsafe fn store_slots(p: *mut i32, v: __m256) {
        unsafe { _mm256_storeu_si256(p.cast(), _mm256_castps_si256(v)) }
    }
}

impl Registers for Zmm {
    type Vf = __m512;
    type Vi = __m512i;
    const LANES: usize = LANES_512;
    #[inline(always)]
    unsafe fn splat(x: f32) -> __m512 {
        unsafe { _mm512_set1_ps(x) }
    }
    #[inline(always)]
    unsafe fn splat_slot(slot: i32) -> __m512i {
        unsafe { _mm512_set1_epi32(slot) }
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> __m512 {
        unsafe { _mm512_loadu_ps(p) }
    }
    #[inline(always)]
    unsafe fn mul_add(b: __m512, x: __m512, w: __m512) -> __m512 {
        unsafe { _mm512_add_ps(b, _mm512_mul_ps(x, w)) }
    }
    /// The comparisons give mask registers; `mask_blend(k, a, b)` is `k ? b : a`.
    #[inline(always)]
    unsafe fn update<const TOP2: bool>(
        v: __m512,
        slot: __m512i,
        mo: &mut __m512,
        ma: &mut __m512i,
        ms: &mut __m512,
    ) {
        unsafe {
            let gt = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(v, *mo);
            if TOP2 {
                let loser = _mm512_mask_blend_ps(gt, v, *mo);
                let better = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(loser, *ms);
                *ms = _mm512_mask_blend_ps(better, *ms, loser);
            }
            *mo = _mm512_mask_blend_ps(gt, *mo, v);
            *ma = _mm512_mask_blend_epi32(gt, *ma, slot);
        }
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: __m512) {
        unsafe { _mm512_storeu_ps(p, v) }
    }
    #[inline(always)]
    unsafe fn store_slots(p: *mut i32, v: __m512i) {
        unsafe { _mm512_storeu_si512(p.cast(), v) }
    }
}

/// `G` registers of features `c .. c + G * I::LANES`: the same result as
/// [`crate::pool::pool_chunk`]. Always inlined into a function compiled for `I`'s target
/// features, which its caller must run on a CPU that has them.
#[inline(always)]
pub(super) unsafe fn chunk<I: Registers, const G: usize, const TOP2: bool>(
    inputs: &RowInputs<'_>,
    c: usize,
    out: &mut RowOutputs<'_>,
) {
    let (buf, layer, active) = (inputs.buf, inputs.layer, inputs.active);
    // SAFETY: the caller runs on a CPU with `I`'s features; every load and store goes
    // through a bounds-checked slice of the needed width.
    unsafe {
        let width = G * I::LANES;
        let mut mo = [I::splat(f32::NEG_INFINITY); G];
        let mut ma = [I::splat_slot(active[0].0); G];
        let mut ms = [I::splat(f32::NEG_INFINITY); G];
        let mut v = [I::splat(0.0); G];
        for &(slot, source) in active {
            let slot_v = I::splat_slot(slot);
            match source {
                Source::Row(off) => {
                    let row = &buf[off + c..off + c + width];
                    for (g, vg) in v.iter_mut().enumerate() {
                        *vg = I::load(row.as_ptr().add(g * I::LANES));
                    }
                }
                Source::Affine {
                    bias,
                    weight,
                    value,
                } => {
                    let b = &layer.b[bias + c..bias + c + width];
                    let w = &layer.w[weight + c..weight + c + width];
                    let x = I::splat(value);
                    for (g, vg) in v.iter_mut().enumerate() {
                        let at = g * I::LANES;
                        *vg =
                            I::mul_add(I::load(b.as_ptr().add(at)), x, I::load(w.as_ptr().add(at)));
                    }
                }
            }
            for g in 0..G {
                I::update::<TOP2>(v[g], slot_v, &mut mo[g], &mut ma[g], &mut ms[g]);
            }
        }
        let (o, a) = (&mut out.max[c..c + width], &mut out.arg[c..c + width]);
        for g in 0..G {
            I::store(o.as_mut_ptr().add(g * I::LANES), mo[g]);
            I::store_slots(a.as_mut_ptr().add(g * I::LANES), ma[g]);
        }
        if TOP2 {
            let second = &mut out.second[c..c + width];
            for (g, msg) in ms.iter().enumerate() {
                I::store(second.as_mut_ptr().add(g * I::LANES), *msg);
            }
        }
    }
}
