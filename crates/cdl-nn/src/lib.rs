//! Fused kernels for CDL's factored dynamics networks (Wang et al., ICML 2022, Sec. 3.3).
//!
//! For every output variable `j` and input slot `s` (a state variable or the action) a linear
//! feature extractor gives `f_{j,s}(x_s) = b[j, s] + W[j, x_s]` (a `F`-vector). The pooled
//! feature of output `j` is the element-wise max over the slots allowed by a per-sample mask
//! (masked slots count as `-inf`):
//!
//! ```text
//! h[j, n, t] = max_{s : mask[n, j, s]} ( b[j, s, t] + sum_{k in slot s} x[n, k] * w[j, k, t] )
//! ```
//!
//! `x` is `[N, K]`: the encodings of all slots concatenated (one-hot for categorical variables
//! and discrete actions, raw values otherwise); slot `s` owns columns
//! `slot_start[s] .. slot_start[s + 1]`. Materialising all `N x S x J x F` features (the naive
//! tensor formulation) is memory bound; the kernels here compute each feature on the fly from
//! the non-zero inputs, keep only the running max and its arg-max slot, and use the arg-max to
//! route gradients. Work is split over samples (forward, input gradient) or over outputs
//! (weight gradient), so every output element is written by one thread in a fixed order and
//! results are identical for any number of threads.

use rayon::prelude::*;
use thiserror::Error;

mod adam;
mod gemm;
mod update;

pub use adam::{Adam, AdamBuffers};
pub use update::{Dense, FactoredNet, Segments, StepResult, Variable};

/// Errors of the kernels; each message names the argument at fault.
#[derive(Debug, Error, PartialEq)]
pub enum NnError {
    #[error("{name} must have {expected} elements ({shape}), got {got}")]
    Size {
        name: &'static str,
        shape: String,
        expected: usize,
        got: usize,
    },
    #[error("slot_start must start at 0, be non-decreasing and end at K = {k}, got {slot_start:?}")]
    Slots { k: usize, slot_start: Vec<usize> },
    #[error("mask allows no input for sample {sample}, output {output}: at least one is needed")]
    NoActiveInput { sample: usize, output: usize },
    #[error("{name} value {value} at flat position {position} is out of range [0, {limit})")]
    OutOfRange {
        name: &'static str,
        position: usize,
        value: i64,
        limit: usize,
    },
    #[error(
        "{name} value {value} at flat position {position} is not a valid value of its variable"
    )]
    BadValue {
        name: &'static str,
        position: usize,
        value: f32,
    },
    #[error("network does not fit: {message}")]
    Network { message: String },
    #[error("optimizer: {message}")]
    Optimizer { message: String },
    #[error("arg-max index {value} at flat position {position} is not a slot index (< {slots})")]
    BadArg {
        value: i32,
        position: usize,
        slots: usize,
    },
}

/// Weights of `J x S` linear extractors: `w` is `[J, K, F]`, `b` is `[J, S, F]` (row-major).
#[derive(Debug, Clone, Copy)]
pub struct PerInputLinear<'a> {
    pub w: &'a [f32],
    pub b: &'a [f32],
    pub slot_start: &'a [usize],
    pub outputs: usize,
    pub features: usize,
}

/// `(top, arg, second)` of [`PerInputLinear::forward_top2`], each `[J, N, F]`.
pub type Top2 = (Vec<f32>, Vec<i32>, Vec<f32>);

/// Gradients of a [`PerInputLinear`] forward pass.
#[derive(Debug, Clone, PartialEq)]
pub struct Gradients {
    /// `[J, K, F]`.
    pub w: Vec<f32>,
    /// `[J, S, F]`.
    pub b: Vec<f32>,
    /// `[N, K]`; zero in the columns of slots whose input gradient was not requested.
    pub x: Vec<f32>,
}

/// The non-zero inputs of every (sample, slot): `(column, value)` pairs and their offsets.
struct Sparse {
    entries: Vec<(u32, f32)>,
    /// `[N * S + 1]` offsets into `entries`.
    start: Vec<usize>,
    /// `[N * S]`: the common shapes of a slot's input, found once per forward pass.
    kind: Vec<Kind>,
}

/// The shape of one (sample, slot)'s input.
#[derive(Clone, Copy)]
enum Kind {
    /// A single non-zero input equal to 1 (one-hot) in this column.
    OneHot(usize),
    /// A single non-zero input of another value.
    Single(usize, f32),
    /// No or several non-zero inputs.
    General,
}

impl Sparse {
    fn new(x: &[f32], n: usize, slot_start: &[usize]) -> Self {
        let k = *slot_start.last().unwrap_or(&0);
        let slots = slot_start.len() - 1;
        let mut entries = Vec::new();
        let mut start = Vec::with_capacity(n * slots + 1);
        let mut kind = Vec::with_capacity(n * slots);
        start.push(0);
        for row in x.chunks_exact(k.max(1)).take(n) {
            for s in 0..slots {
                let first = entries.len();
                let cols = slot_start[s]..slot_start[s + 1];
                for (col, &v) in cols.clone().zip(&row[cols]) {
                    if v != 0.0 {
                        entries.push((col as u32, v));
                    }
                }
                start.push(entries.len());
                kind.push(match entries[first..] {
                    [(col, 1.0)] => Kind::OneHot(col as usize),
                    [(col, v)] => Kind::Single(col as usize, v),
                    _ => Kind::General,
                });
            }
        }
        Sparse {
            entries,
            start,
            kind,
        }
    }

    fn get(&self, sample: usize, slot: usize, slots: usize) -> &[(u32, f32)] {
        let i = sample * slots + slot;
        &self.entries[self.start[i]..self.start[i + 1]]
    }
}

/// Lanes of one AVX2 register of f32.
const LANES: usize = 8;

/// Where one allowed slot's feature row comes from, for one (output, sample).
#[derive(Clone, Copy)]
enum Source {
    /// A precomputed row of `buf` at this offset (one-hot inputs, general inputs' scratch).
    Row(usize),
    /// `b[bias + t] + value * w[weight + t]`, computed in the pooling loop (one real input).
    Affine {
        bias: usize,
        weight: usize,
        value: f32,
    },
}

/// What one (output, sample) pools: the allowed slots with the source of each one's feature
/// row, in `buf` (table and scratch rows) or computed from the layer's weights.
struct RowInputs<'a> {
    buf: &'a [f32],
    layer: &'a PerInputLinear<'a>,
    active: &'a [(i32, Source)],
}

/// Where one (output, sample)'s pooled row goes, `[F]` each (`second` only with `TOP2`).
struct RowOutputs<'a> {
    max: &'a mut [f32],
    arg: &'a mut [i32],
    second: &'a mut [f32],
}

/// Max (and with `TOP2` the second largest) over the allowed slots of features `c .. c + L`,
/// kept in registers. Ties keep the earlier slot; NaN never wins, so the arg-max then keeps the
/// first allowed slot.
#[inline(always)]
fn pool_chunk<const L: usize, const TOP2: bool>(
    inputs: &RowInputs<'_>,
    c: usize,
    out: &mut RowOutputs<'_>,
) {
    let (buf, layer, active) = (inputs.buf, inputs.layer, inputs.active);
    let mut mo = [f32::NEG_INFINITY; L];
    let mut ma = [active[0].0; L];
    let mut ms = [f32::NEG_INFINITY; L];
    let mut v = [0.0f32; L];
    for &(slot, source) in active {
        match source {
            Source::Row(off) => v.copy_from_slice(&buf[off + c..off + c + L]),
            Source::Affine {
                bias,
                weight,
                value,
            } => {
                let b: &[f32; L] = layer.b[bias + c..bias + c + L].try_into().unwrap();
                let w: &[f32; L] = layer.w[weight + c..weight + c + L].try_into().unwrap();
                for l in 0..L {
                    v[l] = b[l] + value * w[l];
                }
            }
        }
        for l in 0..L {
            let gt = v[l] > mo[l];
            if TOP2 {
                let loser = if gt { mo[l] } else { v[l] };
                ms[l] = if loser > ms[l] { loser } else { ms[l] };
            }
            mo[l] = if gt { v[l] } else { mo[l] };
            ma[l] = if gt { slot } else { ma[l] };
        }
    }
    out.max[c..c + L].copy_from_slice(&mo);
    out.arg[c..c + L].copy_from_slice(&ma);
    if TOP2 {
        out.second[c..c + L].copy_from_slice(&ms);
    }
}

/// [`pool_chunk`] over all `f` features. With `AVX2` (set only where the CPU has it) the full
/// registers go through [`simd::pool_vectors`]; the rest in chunks of [`LANES`], then one by one.
#[inline(always)]
fn pool_row<const AVX2: bool, const TOP2: bool>(
    inputs: &RowInputs<'_>,
    f: usize,
    out: &mut RowOutputs<'_>,
) {
    #[cfg(target_arch = "x86_64")]
    let done = match AVX2 {
        // SAFETY: AVX2 is only set by `Pool::run_avx2`, which runs where the CPU has AVX2.
        true => unsafe { simd::pool_vectors::<TOP2>(inputs, f, out) },
        false => 0,
    };
    #[cfg(not(target_arch = "x86_64"))]
    let done = 0;
    let narrow = done + (f - done) / LANES * LANES;
    for c in (done..narrow).step_by(LANES) {
        pool_chunk::<LANES, TOP2>(inputs, c, out);
    }
    for c in narrow..f {
        pool_chunk::<1, TOP2>(inputs, c, out);
    }
}

/// One forward pass's shared inputs; [`Pool::run`] pools the features of one output.
struct Pool<'a> {
    layer: &'a PerInputLinear<'a>,
    sparse: &'a Sparse,
    mask: &'a [bool],
    n: usize,
}

impl Pool<'_> {
    /// Pool output `jj` for every sample into `out_j`, `arg_j` (and `second_j`), each `[N, F]`.
    fn run(&self, jj: usize, out_j: &mut [f32], arg_j: &mut [i32], second_j: Option<&mut [f32]>) {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports AVX2 and FMA, checked just above.
            return unsafe { self.run_avx2(jj, out_j, arg_j, second_j) };
        }
        self.run_inner::<false>(jj, out_j, arg_j, second_j)
    }

    /// The same loop compiled for AVX2 + FMA (8 lanes instead of SSE2's 4).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run_avx2(
        &self,
        jj: usize,
        out_j: &mut [f32],
        arg_j: &mut [i32],
        second_j: Option<&mut [f32]>,
    ) {
        self.run_inner::<true>(jj, out_j, arg_j, second_j)
    }

    /// The pooling loop; `AVX2` (only set from [`Pool::run_avx2`]) selects the explicit
    /// AVX2 pooling of [`simd::pool_vectors`].
    #[inline(always)]
    fn run_inner<const AVX2: bool>(
        &self,
        jj: usize,
        out_j: &mut [f32],
        arg_j: &mut [i32],
        second_j: Option<&mut [f32]>,
    ) {
        let l = self.layer;
        let (k, s, j, f) = (l.width(), l.slots(), l.outputs, l.features);
        // buf = [table: K x F | scratch: S x F]. The feature of a one-hot input is
        // `b + 1 * w[col]`: precomputed per column in the table (bitwise equal to the general
        // path), it makes the common case a row read. A single real input is `b + v * w[col]`,
        // computed while pooling; other inputs' features are computed per sample into the
        // slot's scratch row.
        let mut buf = vec![0.0f32; (k + s) * f];
        for slot in 0..s {
            let bias = &l.b[(jj * s + slot) * f..][..f];
            for col in l.slot_start[slot]..l.slot_start[slot + 1] {
                let row = &l.w[(jj * k + col) * f..][..f];
                for ((t, &b), &w) in buf[col * f..(col + 1) * f].iter_mut().zip(bias).zip(row) {
                    *t = b + w;
                }
            }
        }
        let mut active: Vec<(i32, Source)> = Vec::with_capacity(s);
        let mut second_j = second_j;
        for sample in 0..self.n {
            let m = &self.mask[(sample * j + jj) * s..(sample * j + jj + 1) * s];
            active.clear();
            let kinds = &self.sparse.kind[sample * s..(sample + 1) * s];
            for (slot, &input) in kinds.iter().enumerate().filter(|&(slot, _)| m[slot]) {
                let source = match input {
                    Kind::OneHot(col) => Source::Row(col * f),
                    Kind::Single(col, value) => Source::Affine {
                        bias: (jj * s + slot) * f,
                        weight: (jj * k + col) * f,
                        value,
                    },
                    Kind::General => {
                        let feat = &mut buf[(k + slot) * f..(k + slot + 1) * f];
                        feat.copy_from_slice(&l.b[(jj * s + slot) * f..][..f]);
                        for &(col, v) in self.sparse.get(sample, slot, s) {
                            let row = &l.w[(jj * k + col as usize) * f..][..f];
                            for (acc, &w) in feat.iter_mut().zip(row) {
                                *acc += v * w;
                            }
                        }
                        Source::Row((k + slot) * f)
                    }
                };
                active.push((slot as i32, source));
            }
            // Validated by the caller: every row allows a slot.
            let rows = sample * f..(sample + 1) * f;
            let inputs = RowInputs {
                buf: &buf,
                layer: l,
                active: &active,
            };
            let mut out = RowOutputs {
                max: &mut out_j[rows.clone()],
                arg: &mut arg_j[rows.clone()],
                second: &mut [],
            };
            match second_j.as_deref_mut() {
                Some(sec) => {
                    out.second = &mut sec[rows];
                    pool_row::<AVX2, true>(&inputs, f, &mut out)
                }
                None => pool_row::<AVX2, false>(&inputs, f, &mut out),
            }
        }
    }
}

/// The pooling loop in explicit SIMD (AVX2, and AVX-512F where the CPU has it): the running
/// max, arg-max and second largest stay in registers (the portable loop's arrays end up in
/// memory), four registers at a time.
#[cfg(target_arch = "x86_64")]
mod simd {
    use super::{LANES, RowInputs, RowOutputs, Source};
    use std::arch::x86_64::*;

    /// Registers pooled together, so consecutive slots' compare-and-select chains overlap.
    const GROUP: usize = 4;

    /// Lanes of an AVX-512 register.
    const LANES_512: usize = 16;

    /// One instruction set's registers and the operations the pooling chunk needs: `Vf` holds
    /// features, `Vi` slot indices. `update` folds the features `v` of slot `slot` into the
    /// running max `mo`, arg-max `ma` and (with `TOP2`) second largest `ms`: strict `>`, so
    /// ties keep the earlier slot and NaN never wins.
    trait Isa {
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

    struct Avx2;
    struct Avx512;

    impl Isa for Avx2 {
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

    impl Isa for Avx512 {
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
    /// [`super::pool_chunk`]. Always inlined into a function compiled for `I`'s target
    /// features, which its caller must run on a CPU that has them.
    #[inline(always)]
    unsafe fn chunk<I: Isa, const G: usize, const TOP2: bool>(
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
                            *vg = I::mul_add(
                                I::load(b.as_ptr().add(at)),
                                x,
                                I::load(w.as_ptr().add(at)),
                            );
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
                chunk::<Avx512, GROUP, TOP2>(inputs, c, out);
            }
        }
        grouped
    }

    /// The full registers of a row: groups of four AVX-512 registers where the CPU has
    /// AVX-512F, then groups of four AVX2 registers, then single ones. Returns how many
    /// features it pooled (`f` rounded down to [`LANES`]); [`super::pool_row`] does the tail.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn pool_vectors<const TOP2: bool>(
        inputs: &RowInputs<'_>,
        f: usize,
        out: &mut RowOutputs<'_>,
    ) -> usize {
        let start = if f >= GROUP * LANES_512 && std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F, checked just above.
            unsafe { pool_vectors_512::<TOP2>(inputs, f, out) }
        } else {
            0
        };
        let grouped = start + (f - start) / (GROUP * LANES) * (GROUP * LANES);
        let vectors = f / LANES * LANES;
        // SAFETY: this function's own target features, which its caller guarantees.
        unsafe {
            for c in (start..grouped).step_by(GROUP * LANES) {
                chunk::<Avx2, GROUP, TOP2>(inputs, c, out);
            }
            for c in (grouped..vectors).step_by(LANES) {
                chunk::<Avx2, 1, TOP2>(inputs, c, out);
            }
        }
        vectors
    }
}

fn check(name: &'static str, shape: String, expected: usize, got: usize) -> Result<(), NnError> {
    if expected == got {
        Ok(())
    } else {
        Err(NnError::Size {
            name,
            shape,
            expected,
            got,
        })
    }
}

impl PerInputLinear<'_> {
    fn slots(&self) -> usize {
        self.slot_start.len().saturating_sub(1)
    }

    fn width(&self) -> usize {
        *self.slot_start.last().unwrap_or(&0)
    }

    fn validate(&self) -> Result<(), NnError> {
        let (k, s, j, f) = (self.width(), self.slots(), self.outputs, self.features);
        let ok = self.slot_start.len() >= 2
            && self.slot_start[0] == 0
            && self.slot_start.windows(2).all(|p| p[0] <= p[1]);
        if !ok {
            return Err(NnError::Slots {
                k,
                slot_start: self.slot_start.to_vec(),
            });
        }
        check(
            "w",
            format!("[J={j}, K={k}, F={f}]"),
            j * k * f,
            self.w.len(),
        )?;
        check(
            "b",
            format!("[J={j}, S={s}, F={f}]"),
            j * s * f,
            self.b.len(),
        )
    }

    /// Pooled features `[J, N, F]` and the arg-max slot of each element `[J, N, F]`.
    ///
    /// `x` is `[N, K]`, `mask` is `[N, J, S]` (true = the slot is used). Ties keep the lowest
    /// slot. Every (sample, output) needs at least one allowed slot.
    pub fn forward(
        &self,
        x: &[f32],
        n: usize,
        mask: &[bool],
    ) -> Result<(Vec<f32>, Vec<i32>), NnError> {
        self.validate()?;
        let (k, s, j, f) = (self.width(), self.slots(), self.outputs, self.features);
        check("x", format!("[N={n}, K={k}]"), n * k, x.len())?;
        check(
            "mask",
            format!("[N={n}, J={j}, S={s}]"),
            n * j * s,
            mask.len(),
        )?;
        for (i, row) in mask.chunks_exact(s.max(1)).enumerate() {
            if !row.iter().any(|&m| m) {
                return Err(NnError::NoActiveInput {
                    sample: i / j,
                    output: i % j,
                });
            }
        }
        let sparse = Sparse::new(x, n, self.slot_start);
        let mut out = vec![0.0f32; n * j * f];
        let mut arg = vec![0i32; n * j * f];
        if n * j * f == 0 {
            return Ok((out, arg));
        }
        let pool = Pool {
            layer: self,
            sparse: &sparse,
            mask,
            n,
        };
        // One thread per output variable: its weights stay in cache across the samples.
        out.par_chunks_mut(n * f)
            .zip(arg.par_chunks_mut(n * f))
            .enumerate()
            .for_each(|(jj, (out_j, arg_j))| pool.run(jj, out_j, arg_j, None));
        Ok((out, arg))
    }

    /// Like [`forward`](Self::forward), plus the second largest feature `[J, N, F]`: the max
    /// over all allowed slots but the arg-max one. From these, the pooled feature with any
    /// single slot dropped is `if arg == s { second } else { top }` (CMI needs all of them).
    /// Every (sample, output) needs at least two allowed slots.
    pub fn forward_top2(&self, x: &[f32], n: usize, mask: &[bool]) -> Result<Top2, NnError> {
        self.validate()?;
        let (k, s, j, f) = (self.width(), self.slots(), self.outputs, self.features);
        check("x", format!("[N={n}, K={k}]"), n * k, x.len())?;
        check(
            "mask",
            format!("[N={n}, J={j}, S={s}]"),
            n * j * s,
            mask.len(),
        )?;
        for (i, row) in mask.chunks_exact(s.max(1)).enumerate() {
            if row.iter().filter(|&&m| m).count() < 2 {
                return Err(NnError::NoActiveInput {
                    sample: i / j,
                    output: i % j,
                });
            }
        }
        let sparse = Sparse::new(x, n, self.slot_start);
        let mut out = vec![0.0f32; n * j * f];
        let mut arg = vec![0i32; n * j * f];
        let mut second = vec![0.0f32; n * j * f];
        if n * j * f == 0 {
            return Ok((out, arg, second));
        }
        let pool = Pool {
            layer: self,
            sparse: &sparse,
            mask,
            n,
        };
        out.par_chunks_mut(n * f)
            .zip(arg.par_chunks_mut(n * f))
            .zip(second.par_chunks_mut(n * f))
            .enumerate()
            .for_each(|(jj, ((out_j, arg_j), second_j))| {
                pool.run(jj, out_j, arg_j, Some(second_j))
            });
        Ok((out, arg, second))
    }

    /// The pooled features with nothing dropped and with each slot dropped in turn, as one
    /// `[J, S + 1, N, F]` array: block 0 pools every slot, block `1 + s` every slot but `s`.
    /// One [`forward_top2`](Self::forward_top2) pass gives them all: without slot `s` the max
    /// is the second largest feature where `s` holds the max, the max elsewhere. This is the
    /// input of CMI estimation, written here in the layout the predictor reads. Needs at least
    /// two slots.
    pub fn forward_dropped(&self, x: &[f32], n: usize) -> Result<Vec<f32>, NnError> {
        // `forward_top2` validates the layer and `x` before anything reads them.
        let (s, j, f) = (self.slots(), self.outputs, self.features);
        let mask = vec![true; n * j * s];
        let (top, arg, second) = self.forward_top2(x, n, &mask)?;
        let block = n * f;
        let mut out = vec![0.0f32; j * (s + 1) * block];
        if block == 0 {
            return Ok(out);
        }
        out.par_chunks_mut((s + 1) * block)
            .zip(top.par_chunks(block))
            .zip(arg.par_chunks(block).zip(second.par_chunks(block)))
            .for_each(|((out_j, top_j), (arg_j, second_j))| {
                let (full, rest) = out_j.split_at_mut(block);
                full.copy_from_slice(top_j);
                for (slot, dst) in rest.chunks_exact_mut(block).enumerate() {
                    let slot = slot as i32;
                    for (((d, &t), &a), &sec) in dst.iter_mut().zip(top_j).zip(arg_j).zip(second_j)
                    {
                        *d = if a == slot { sec } else { t };
                    }
                }
            });
        Ok(out)
    }

    /// Gradients of `sum(grad * forward(x, mask).0)` given the forward arg-max `arg`.
    ///
    /// `x` is `[N, K]`, `arg` and `grad` are `[J, N, F]`; `input_grad[s]` says whether the
    /// gradient with respect to slot `s`'s columns of `x` is wanted.
    pub fn backward(
        &self,
        x: &[f32],
        n: usize,
        arg: &[i32],
        grad: &[f32],
        input_grad: &[bool],
    ) -> Result<Gradients, NnError> {
        self.validate()?;
        let (k, s, j, f) = (self.width(), self.slots(), self.outputs, self.features);
        check("x", format!("[N={n}, K={k}]"), n * k, x.len())?;
        check(
            "arg",
            format!("[J={j}, N={n}, F={f}]"),
            n * j * f,
            arg.len(),
        )?;
        check(
            "grad",
            format!("[J={j}, N={n}, F={f}]"),
            n * j * f,
            grad.len(),
        )?;
        check("input_grad", format!("[S={s}]"), s, input_grad.len())?;
        if let Some((position, &value)) = arg
            .iter()
            .enumerate()
            .find(|&(_, &a)| a < 0 || a as usize >= s)
        {
            return Err(NnError::BadArg {
                value,
                position,
                slots: s,
            });
        }
        let sparse = Sparse::new(x, n, self.slot_start);
        let mut gw = vec![0.0f32; j * k * f];
        let mut gb = vec![0.0f32; j * s * f];
        if j * f > 0 {
            gw.par_chunks_mut(k * f)
                .zip(gb.par_chunks_mut(s * f))
                .enumerate()
                .for_each(|(jj, (gw_j, gb_j))| {
                    // Per sample, each slot's single non-zero input `(column, value)` (the
                    // common case: one-hot or one real value), or `None` for the general path.
                    let mut single: Vec<Option<(usize, f32)>> = vec![None; s];
                    for sample in 0..n {
                        for (slot, one) in single.iter_mut().enumerate() {
                            *one = match sparse.get(sample, slot, s) {
                                &[(col, v)] => Some((col as usize, v)),
                                _ => None,
                            };
                        }
                        let base = (jj * n + sample) * f;
                        let (g, a) = (&grad[base..base + f], &arg[base..base + f]);
                        for t in 0..f {
                            let slot = a[t] as usize;
                            gb_j[slot * f + t] += g[t];
                            match single[slot] {
                                Some((col, v)) => gw_j[col * f + t] += g[t] * v,
                                None => {
                                    for &(col, v) in sparse.get(sample, slot, s) {
                                        gw_j[col as usize * f + t] += g[t] * v;
                                    }
                                }
                            }
                        }
                    }
                });
        }
        let mut gx = vec![0.0f32; n * k];
        if input_grad.iter().any(|&b| b) && k > 0 {
            gx.par_chunks_mut(k).enumerate().for_each(|(sample, gx_n)| {
                for jj in 0..j {
                    let base = (jj * n + sample) * f;
                    let (g, a) = (&grad[base..base + f], &arg[base..base + f]);
                    for t in 0..f {
                        let slot = a[t] as usize;
                        if !input_grad[slot] {
                            continue;
                        }
                        let cols = self.slot_start[slot]..self.slot_start[slot + 1];
                        for (col, gx) in cols.clone().zip(&mut gx_n[cols]) {
                            *gx += g[t] * self.w[(jj * k + col) * f + t];
                        }
                    }
                }
            });
        }
        Ok(Gradients {
            w: gw,
            b: gb,
            x: gx,
        })
    }
}

#[cfg(test)]
mod tests;
