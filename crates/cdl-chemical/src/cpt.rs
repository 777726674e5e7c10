//! Conditional probability tables: one random MLP per object.
//!
//! Object `j`'s next color is sampled from `softmax(W2_j relu(W1_j (m_j * x) + b1_j) + b2_j)`,
//! where `x` is the one-hot encoding of all colors (index `p * C + c`) and `m_j` masks it to
//! `j`'s parents. Shapes follow torch's `Linear` (weight is `[out, in]`): `W1_j` is
//! `[4N, N*C]`, `W2_j` is `[C, 4N]`. Because the input is one-hot, `W1_j (m_j * x)` is the sum of
//! the columns `W1_j[:, p * C + c_p]` over the parents `p`, which is how [`Cpt::sample`] computes
//! it (from a transposed copy, so that each column is contiguous).
//!
//! Default init from a seed (as in the authors' release): orthogonal weights with gain 3.0,
//! biases uniform in `[-0.2, 0.2]`.

use rand::RngExt;
use rand_distr::StandardNormal;
use rand_pcg::Pcg64;

use crate::ChemicalError;

/// Stream of the PCG generator that initialises the CPT MLPs.
const CPT_STREAM: u128 = 0xc97_0002;

/// Gain of the orthogonal weight init.
pub const INIT_GAIN: f64 = 3.0;
/// Half-width of the uniform bias init.
pub const INIT_BIAS: f32 = 0.2;

/// The CPT MLPs of all objects (`hidden = 4 * num_objects`).
#[derive(Debug, Clone, PartialEq)]
pub struct Cpt {
    n: usize,
    c: usize,
    h: usize,
    /// `[N, H, N*C]`, torch layout.
    w1: Vec<f32>,
    /// `[N, H]`.
    b1: Vec<f32>,
    /// `[N, C, H]`, torch layout.
    w2: Vec<f32>,
    /// `[N, C]`.
    b2: Vec<f32>,
    /// `H` rounded up to a multiple of [`LANES`]; the padded hidden units have zero weights.
    hp: usize,
    /// `[N, N*C, HP]`: `w1` transposed and padded, so that an input column is contiguous.
    w1t: Vec<f32>,
    /// `[N, HP]`: `b1` padded.
    b1p: Vec<f32>,
    /// `[N, C, HP]`: `w2` padded.
    w2p: Vec<f32>,
    /// Whether the CPU has AVX (checked once; the AVX kernel gives the same bits as SSE).
    avx: bool,
    /// Whether the CPU has AVX2 (for the vectorised softmax; same bits as the scalar one).
    avx2: bool,
}

/// Width of the blocks the MLP kernels work in (one AVX register, two SSE registers).
pub(crate) const LANES: usize = 8;

impl Cpt {
    /// Random MLPs for `n` objects with `c` colors from `seed` (the default init).
    pub fn random(n: usize, c: usize, seed: u64) -> Self {
        let h = 4 * n;
        let inputs = n * c;
        let mut rng = Pcg64::new(u128::from(seed), CPT_STREAM);
        let mut w1 = Vec::with_capacity(n * h * inputs);
        let mut b1 = Vec::with_capacity(n * h);
        let mut w2 = Vec::with_capacity(n * c * h);
        let mut b2 = Vec::with_capacity(n * c);
        for _ in 0..n {
            w1.extend(orthogonal(h, inputs, INIT_GAIN, &mut rng));
            b1.extend((0..h).map(|_| rng.random_range(-INIT_BIAS..INIT_BIAS)));
            w2.extend(orthogonal(c, h, INIT_GAIN, &mut rng));
            b2.extend((0..c).map(|_| rng.random_range(-INIT_BIAS..INIT_BIAS)));
        }
        Self::from_parts(n, c, w1, b1, w2, b2).expect("shapes are consistent by construction")
    }

    /// MLPs from explicit parameters (torch layout, see the module docs). Checks the lengths and
    /// that every value is finite.
    pub fn from_parts(
        n: usize,
        c: usize,
        w1: Vec<f32>,
        b1: Vec<f32>,
        w2: Vec<f32>,
        b2: Vec<f32>,
    ) -> Result<Self, ChemicalError> {
        let h = 4 * n;
        let inputs = n * c;
        for (name, values, shape) in [
            ("w1", &w1, vec![n, h, inputs]),
            ("b1", &b1, vec![n, h]),
            ("w2", &w2, vec![n, c, h]),
            ("b2", &b2, vec![n, c]),
        ] {
            let expected: usize = shape.iter().product();
            if values.len() != expected {
                return Err(ChemicalError::Params(format!(
                    "{name} must have shape {shape:?} ({expected} values), got {} values",
                    values.len()
                )));
            }
            if let Some(at) = values.iter().position(|v| !v.is_finite()) {
                return Err(ChemicalError::Params(format!(
                    "{name} has a non-finite value at flat index {at}"
                )));
            }
        }
        let hp = h.div_ceil(LANES) * LANES;
        let mut w1t = vec![0.0; n * inputs * hp];
        let mut b1p = vec![0.0; n * hp];
        let mut w2p = vec![0.0; n * c * hp];
        for j in 0..n {
            let src = &w1[j * h * inputs..(j + 1) * h * inputs];
            let dst = &mut w1t[j * inputs * hp..(j + 1) * inputs * hp];
            for r in 0..h {
                for col in 0..inputs {
                    dst[col * hp + r] = src[r * inputs + col];
                }
            }
            b1p[j * hp..j * hp + h].copy_from_slice(&b1[j * h..(j + 1) * h]);
            for k in 0..c {
                let row = (j * c + k) * h;
                w2p[(j * c + k) * hp..(j * c + k) * hp + h].copy_from_slice(&w2[row..row + h]);
            }
        }
        Ok(Cpt {
            n,
            c,
            h,
            w1,
            b1,
            w2,
            b2,
            hp,
            w1t,
            b1p,
            w2p,
            avx: cdl_parallel::cpu_features().avx,
            avx2: cdl_parallel::cpu_features().avx2,
        })
    }

    /// Number of objects.
    pub fn num_objects(&self) -> usize {
        self.n
    }

    /// Number of colors.
    pub fn num_colors(&self) -> usize {
        self.c
    }

    /// Hidden width (`4 * num_objects`).
    pub fn hidden(&self) -> usize {
        self.h
    }

    /// `(w1, b1, w2, b2)` in torch layout.
    pub fn parts(&self) -> (&[f32], &[f32], &[f32], &[f32]) {
        (&self.w1, &self.b1, &self.w2, &self.b2)
    }

    /// Length of the scratch buffer [`Cpt::logits`] and [`Cpt::sample`] need (`LANES * C`).
    pub fn scratch_len(&self) -> usize {
        LANES * self.c
    }

    /// Logits of object `j`'s next color into `logits` (`[C]`), using the colors of `parents`.
    /// `scratch` has [`Cpt::scratch_len`] entries.
    ///
    /// The hidden layer is processed in blocks of 8 units (one AVX register); for up to 16 objects the
    /// whole hidden layer stays in registers. Both kernels add in the same order, so the results
    /// are identical.
    #[inline]
    pub fn logits(
        &self,
        j: usize,
        parents: &[usize],
        colors: &[u8],
        scratch: &mut [f32],
        logits: &mut [f32],
    ) {
        let (hp, c) = (self.hp, self.c);
        let inputs = self.n * c;
        let m = Mlp {
            w1t: &self.w1t[j * inputs * hp..(j + 1) * inputs * hp],
            b1: &self.b1p[j * hp..(j + 1) * hp],
            w2: &self.w2p[j * c * hp..(j + 1) * c * hp],
            b2: &self.b2[j * c..(j + 1) * c],
            c,
            hp,
        };
        #[cfg(target_arch = "x86_64")]
        if self.avx {
            // SAFETY: `avx` is set only where the CPU supports AVX.
            unsafe {
                match hp / LANES {
                    1 => return avx::logits::<1>(&m, parents, colors, logits),
                    2 => return avx::logits::<2>(&m, parents, colors, logits),
                    3 => return avx::logits::<3>(&m, parents, colors, logits),
                    4 => return avx::logits::<4>(&m, parents, colors, logits),
                    5 => return avx::logits::<5>(&m, parents, colors, logits),
                    6 => return avx::logits::<6>(&m, parents, colors, logits),
                    7 => return avx::logits::<7>(&m, parents, colors, logits),
                    8 => return avx::logits::<8>(&m, parents, colors, logits),
                    _ => {}
                }
            }
        }
        #[cfg(target_arch = "x86_64")]
        match hp / 4 {
            2 => return sse::logits::<2>(&m, parents, colors, logits),
            4 => return sse::logits::<4>(&m, parents, colors, logits),
            6 => return sse::logits::<6>(&m, parents, colors, logits),
            8 => return sse::logits::<8>(&m, parents, colors, logits),
            10 => return sse::logits::<10>(&m, parents, colors, logits),
            12 => return sse::logits::<12>(&m, parents, colors, logits),
            14 => return sse::logits::<14>(&m, parents, colors, logits),
            16 => return sse::logits::<16>(&m, parents, colors, logits),
            _ => {}
        }
        m.logits_blocks(parents, colors, scratch, logits)
    }

    /// Samples object `j`'s next color by inverting the softmax CDF at `u` in `[0, 1)`.
    #[inline]
    pub fn sample(
        &self,
        j: usize,
        parents: &[usize],
        colors: &[u8],
        scratch: &mut [f32],
        logits: &mut [f32],
        u: f32,
    ) -> u8 {
        self.logits(j, parents, colors, scratch, logits);
        let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        #[cfg(target_arch = "x86_64")]
        let vectorised = self.avx2 && logits.len() <= LANES;
        #[cfg(not(target_arch = "x86_64"))]
        let vectorised = false;
        if vectorised {
            // SAFETY: `avx2` is set only where the CPU supports AVX2.
            #[cfg(target_arch = "x86_64")]
            unsafe {
                avx::exp_shifted(logits, max)
            };
        } else {
            for l in logits.iter_mut() {
                *l = exp_nonpositive(*l - max);
            }
        }
        let mut total = 0.0;
        for &l in logits.iter() {
            total += l;
        }
        let target = u * total;
        let mut cum = 0.0;
        for (k, &p) in logits.iter().enumerate() {
            cum += p;
            if target < cum {
                return k as u8;
            }
        }
        // Rounding can leave `target` at `total`: take the last class with positive mass.
        logits.iter().rposition(|&p| p > 0.0).unwrap_or(0) as u8
    }

    /// Probabilities of object `j`'s next color (f64, for tests and exact computations).
    pub fn probs(&self, j: usize, parents: &[usize], colors: &[u8]) -> Vec<f64> {
        let mut scratch = vec![0.0; self.scratch_len()];
        let mut logits = vec![0.0; self.c];
        self.logits(j, parents, colors, &mut scratch, &mut logits);
        let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
        let exp: Vec<f64> = logits.iter().map(|&l| (l as f64 - max).exp()).collect();
        let total: f64 = exp.iter().sum();
        exp.into_iter().map(|e| e / total).collect()
    }
}

// The constants of `exp_nonpositive`, shared with its AVX2 twin.
const EXP_MIN: f32 = -87.0;
/// Round to nearest by the 1.5 * 2^23 trick (valid for |t| < 2^22).
const SHIFT: f32 = 12_582_912.0;
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
const INV: [f32; 7] = [
    1.0,
    1.0,
    0.5,
    1.0 / 6.0,
    1.0 / 24.0,
    1.0 / 120.0,
    1.0 / 720.0,
];

/// `e^x` for `x <= 0` with a relative error below `3e-7` (a few float32 ulps): `2^n * e^y` with
/// `n` the nearest integer to `x log2(e)`, `y = x - n ln(2)` (Cody-Waite, two-part `ln 2`) and a
/// degree-6 Taylor polynomial for `e^y`, `|y| <= ln(2) / 2`. Branch-free and without libm calls,
/// so it vectorises.
#[inline]
fn exp_nonpositive(x: f32) -> f32 {
    // Below -87 the result would be subnormal; such a class has no mass at float32 precision.
    let x = x.max(EXP_MIN);
    let shifted = x * std::f32::consts::LOG2_E + SHIFT;
    let n = shifted - SHIFT;
    let y = (x - n * LN2_HI) - n * LN2_LO;
    // Horner: 1 + y (1 + y (1/2 + y (1/6 + ...))).
    let mut p = INV[6];
    for &a in INV[..6].iter().rev() {
        p = a + y * p;
    }
    // The low mantissa bits of `shifted` hold `n` (offset by those of SHIFT): `2^n` is built
    // from them without a float-to-int conversion.
    let two_n = f32::from_bits(shifted.to_bits().wrapping_sub(SHIFT.to_bits() - 127) << 23);
    two_n * p
}

/// One object's padded MLP.
struct Mlp<'a> {
    w1t: &'a [f32],
    b1: &'a [f32],
    w2: &'a [f32],
    b2: &'a [f32],
    c: usize,
    hp: usize,
}

impl Mlp<'_> {
    /// Any width: one block of hidden units at a time, the per-class accumulators in `lanes`.
    fn logits_blocks(
        &self,
        parents: &[usize],
        colors: &[u8],
        lanes: &mut [f32],
        logits: &mut [f32],
    ) {
        let hp = self.hp;
        lanes.fill(0.0);
        for k in 0..hp / LANES {
            let mut h = [0.0f32; LANES];
            h.copy_from_slice(&self.b1[k * LANES..(k + 1) * LANES]);
            for &p in parents {
                let col = (p * self.c + colors[p] as usize) * hp + k * LANES;
                for (x, w) in h.iter_mut().zip(&self.w1t[col..col + LANES]) {
                    *x += w;
                }
            }
            for x in h.iter_mut() {
                *x = x.max(0.0);
            }
            for (cls, acc) in lanes.chunks_exact_mut(LANES).enumerate() {
                let row = &self.w2[cls * hp + k * LANES..cls * hp + (k + 1) * LANES];
                for ((a, w), x) in acc.iter_mut().zip(row).zip(&h) {
                    *a += w * x;
                }
            }
        }
        for ((out, acc), b) in logits
            .iter_mut()
            .zip(lanes.chunks_exact(LANES))
            .zip(self.b2)
        {
            *out = b + reduce(acc);
        }
    }
}

/// The kernel for up to 16 objects on x86-64: the hidden layer as `V` SSE registers (baseline
/// x86-64, no runtime dispatch). It adds in the same order as [`Mlp::logits_blocks`] (lane `l`
/// of the 8-lane accumulators is lane `l % 4` of the low or high register), so both kernels give
/// bitwise identical results.
#[cfg(target_arch = "x86_64")]
mod sse {
    use std::arch::x86_64::{
        _mm_add_ps, _mm_loadu_ps, _mm_max_ps, _mm_mul_ps, _mm_setzero_ps, _mm_storeu_ps,
    };

    use super::Mlp;

    #[inline(always)]
    pub(super) fn logits<const V: usize>(
        m: &Mlp<'_>,
        parents: &[usize],
        colors: &[u8],
        logits: &mut [f32],
    ) {
        let hp = 4 * V;
        assert!(m.b1.len() == hp && m.w2.len() == m.c * hp && logits.len() == m.c);
        // SAFETY: SSE is part of the x86-64 baseline; every pointer below reads `hp` floats
        // from a slice checked to hold them (b1, each w1t column, each w2 row).
        unsafe {
            let zero = _mm_setzero_ps();
            let mut h = [zero; V];
            for (v, x) in h.iter_mut().enumerate() {
                *x = _mm_loadu_ps(m.b1.as_ptr().add(4 * v));
            }
            for &p in parents {
                let col = (p * m.c + colors[p] as usize) * hp;
                let w = m.w1t[col..col + hp].as_ptr();
                for (v, x) in h.iter_mut().enumerate() {
                    *x = _mm_add_ps(*x, _mm_loadu_ps(w.add(4 * v)));
                }
            }
            for x in h.iter_mut() {
                *x = _mm_max_ps(*x, zero);
            }
            for ((out, row), b) in logits.iter_mut().zip(m.w2.chunks_exact(hp)).zip(m.b2) {
                let r = row.as_ptr();
                let (mut lo, mut hi) = (zero, zero);
                for k in 0..V / 2 {
                    lo = _mm_add_ps(lo, _mm_mul_ps(_mm_loadu_ps(r.add(8 * k)), h[2 * k]));
                    hi = _mm_add_ps(hi, _mm_mul_ps(_mm_loadu_ps(r.add(8 * k + 4)), h[2 * k + 1]));
                }
                let mut t = [0.0f32; 4];
                _mm_storeu_ps(t.as_mut_ptr(), _mm_add_ps(lo, hi));
                *out = b + ((t[0] + t[1]) + (t[2] + t[3]));
            }
        }
    }
}

/// The same kernel with the hidden layer as `K` AVX registers of [`LANES`] floats, for CPUs that
/// have AVX (detected at run time). No FMA: every product is rounded before it is added, exactly
/// as in the SSE kernel, so the results are bitwise identical.
#[cfg(target_arch = "x86_64")]
mod avx {
    use std::arch::x86_64::{
        _mm_add_ps, _mm_storeu_ps, _mm256_add_ps, _mm256_castps256_ps128, _mm256_extractf128_ps,
        _mm256_loadu_ps, _mm256_max_ps, _mm256_mul_ps, _mm256_setzero_ps,
    };

    use std::arch::x86_64::{
        _mm256_add_epi32, _mm256_castps_si256, _mm256_castsi256_ps, _mm256_cmpgt_epi32,
        _mm256_maskload_ps, _mm256_maskstore_ps, _mm256_set1_epi32, _mm256_set1_ps,
        _mm256_setr_epi32, _mm256_slli_epi32, _mm256_sub_ps,
    };

    use super::{EXP_MIN, INV, LANES, LN2_HI, LN2_LO, Mlp, SHIFT};

    /// `values[i] = exp_nonpositive(values[i] - max)` for up to [`LANES`] values at once, with
    /// exactly the operations of the scalar function (so the same bits).
    ///
    /// # Safety
    /// The CPU must support AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn exp_shifted(values: &mut [f32], max: f32) {
        assert!(values.len() <= LANES);
        // SAFETY: the masked load and store touch only the first `values.len()` lanes, which
        // `values` holds; the other lanes are computed on zeros and dropped.
        unsafe {
            let mask = _mm256_cmpgt_epi32(
                _mm256_set1_epi32(values.len() as i32),
                _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
            );
            let loaded = _mm256_maskload_ps(values.as_ptr(), mask);
            let x = _mm256_sub_ps(loaded, _mm256_set1_ps(max));
            let x = _mm256_max_ps(x, _mm256_set1_ps(EXP_MIN));
            let shifted = _mm256_add_ps(
                _mm256_mul_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E)),
                _mm256_set1_ps(SHIFT),
            );
            let n = _mm256_sub_ps(shifted, _mm256_set1_ps(SHIFT));
            let y = _mm256_sub_ps(
                _mm256_sub_ps(x, _mm256_mul_ps(n, _mm256_set1_ps(LN2_HI))),
                _mm256_mul_ps(n, _mm256_set1_ps(LN2_LO)),
            );
            let mut p = _mm256_set1_ps(INV[6]);
            for &a in INV[..6].iter().rev() {
                p = _mm256_add_ps(_mm256_set1_ps(a), _mm256_mul_ps(y, p));
            }
            let offset = _mm256_set1_epi32(127 - SHIFT.to_bits() as i32);
            let two_n = _mm256_castsi256_ps(_mm256_slli_epi32(
                _mm256_add_epi32(_mm256_castps_si256(shifted), offset),
                23,
            ));
            _mm256_maskstore_ps(values.as_mut_ptr(), mask, _mm256_mul_ps(two_n, p));
        }
    }

    /// # Safety
    /// The CPU must support AVX.
    #[target_feature(enable = "avx")]
    pub(super) unsafe fn logits<const K: usize>(
        m: &Mlp<'_>,
        parents: &[usize],
        colors: &[u8],
        logits: &mut [f32],
    ) {
        let hp = LANES * K;
        assert!(m.b1.len() == hp && m.w2.len() == m.c * hp && logits.len() == m.c);
        // SAFETY: every pointer below reads `hp` floats from a slice checked to hold them.
        unsafe {
            let zero = _mm256_setzero_ps();
            let mut h = [zero; K];
            for (k, x) in h.iter_mut().enumerate() {
                *x = _mm256_loadu_ps(m.b1.as_ptr().add(LANES * k));
            }
            for &p in parents {
                let col = (p * m.c + colors[p] as usize) * hp;
                let w = m.w1t[col..col + hp].as_ptr();
                for (k, x) in h.iter_mut().enumerate() {
                    *x = _mm256_add_ps(*x, _mm256_loadu_ps(w.add(LANES * k)));
                }
            }
            for x in h.iter_mut() {
                *x = _mm256_max_ps(*x, zero);
            }
            for ((out, row), b) in logits.iter_mut().zip(m.w2.chunks_exact(hp)).zip(m.b2) {
                let r = row.as_ptr();
                let mut acc = zero;
                for (k, x) in h.iter().enumerate() {
                    acc = _mm256_add_ps(acc, _mm256_mul_ps(_mm256_loadu_ps(r.add(LANES * k)), *x));
                }
                let half = _mm_add_ps(_mm256_castps256_ps128(acc), _mm256_extractf128_ps(acc, 1));
                let mut t = [0.0f32; 4];
                _mm_storeu_ps(t.as_mut_ptr(), half);
                *out = b + ((t[0] + t[1]) + (t[2] + t[3]));
            }
        }
    }
}

/// Sum of [`LANES`] partial sums in a fixed order.
#[inline(always)]
fn reduce(acc: &[f32]) -> f32 {
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]))
}

/// A `rows x cols` matrix (row-major) with orthonormal rows or columns (whichever are fewer),
/// times `gain`: the QR of a Gaussian matrix, as in torch's `orthogonal_`.
fn orthogonal(rows: usize, cols: usize, gain: f64, rng: &mut Pcg64) -> Vec<f32> {
    // Orthonormalise the columns of a tall `m x k` Gaussian matrix (modified Gram-Schmidt,
    // which equals Householder QR with the signs fixed so that diag(R) > 0).
    let (m, k) = if rows < cols {
        (cols, rows)
    } else {
        (rows, cols)
    };
    let mut q: Vec<Vec<f64>> = (0..k)
        .map(|_| (0..m).map(|_| rng.sample(StandardNormal)).collect())
        .collect();
    for a in 0..k {
        for b in 0..a {
            let proj: f64 = q[a].iter().zip(&q[b]).map(|(x, y)| x * y).sum();
            let (head, tail) = q.split_at_mut(a);
            for (x, y) in tail[0].iter_mut().zip(&head[b]) {
                *x -= proj * y;
            }
        }
        let norm = q[a].iter().map(|x| x * x).sum::<f64>().sqrt();
        for x in q[a].iter_mut() {
            *x /= norm;
        }
    }
    let mut out = vec![0.0f32; rows * cols];
    for r in 0..rows {
        for col in 0..cols {
            // Tall case: entry (r, col) is column `col` of Q; wide case: Q transposed.
            let v = if rows < cols { q[r][col] } else { q[col][r] };
            out[r * cols + col] = (gain * v) as f32;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn orthogonal_init() {
        let cpt = Cpt::random(3, 4, 7);
        let (w1, b1, w2, b2) = cpt.parts();
        let (h, inputs) = (12, 12);
        // W1_j (12 x 12) and W2_j (4 x 12): W W^T = gain^2 I (rows are fewer or equal).
        for (w, rows, cols) in [(&w1[..h * inputs], h, inputs), (&w2[..4 * h], 4, h)] {
            for a in 0..rows {
                for b in 0..rows {
                    let dot: f64 = (0..cols)
                        .map(|k| w[a * cols + k] as f64 * w[b * cols + k] as f64)
                        .sum();
                    let expected = if a == b { 9.0 } else { 0.0 };
                    assert!((dot - expected).abs() < 1e-4, "({a}, {b}): {dot}");
                }
            }
        }
        assert!(b1.iter().chain(b2).all(|b| b.abs() <= INIT_BIAS));
        assert_eq!(cpt, Cpt::random(3, 4, 7));
        assert_ne!(cpt, Cpt::random(3, 4, 8));
    }

    #[test]
    fn sample_inverts_the_cdf() {
        let cpt = Cpt::random(3, 5, 1);
        let colors = [2u8, 4, 0];
        let parents = [0, 1];
        let probs = cpt.probs(2, &parents, &colors);
        let (mut scratch, mut logits) = (vec![0.0; cpt.scratch_len()], vec![0.0; 5]);
        let mut cum = 0.0;
        for (k, p) in probs.iter().enumerate() {
            if *p < 1e-4 {
                cum += p;
                continue;
            }
            let u = (cum + 0.5 * p) as f32;
            let s = cpt.sample(2, &parents, &colors, &mut scratch, &mut logits, u);
            assert_eq!(s as usize, k);
            cum += p;
        }
    }

    #[test]
    fn kernels_agree_bitwise() {
        // The register kernel (<= 16 objects) and the block kernel give identical logits, and
        // both match a plain float64 forward pass.
        for n in [3, 6, 10] {
            let c = 5;
            let cpt = Cpt::random(n, c, n as u64);
            let colors: Vec<u8> = (0..n).map(|i| (i * 7 % c) as u8).collect();
            let parents: Vec<usize> = (0..n - 1).collect();
            let inputs = n * c;
            let m = Mlp {
                w1t: &cpt.w1t[(n - 1) * inputs * cpt.hp..n * inputs * cpt.hp],
                b1: &cpt.b1p[(n - 1) * cpt.hp..n * cpt.hp],
                w2: &cpt.w2p[(n - 1) * c * cpt.hp..n * c * cpt.hp],
                b2: &cpt.b2[(n - 1) * c..n * c],
                c,
                hp: cpt.hp,
            };
            let (mut fixed, mut blocks) = (vec![0.0; c], vec![0.0; c]);
            cpt.logits(
                n - 1,
                &parents,
                &colors,
                &mut vec![0.0; c * LANES],
                &mut fixed,
            );
            m.logits_blocks(&parents, &colors, &mut vec![0.0; c * LANES], &mut blocks);
            assert_eq!(fixed, blocks, "n = {n}");
            #[cfg(target_arch = "x86_64")]
            {
                let mut sse_out = vec![0.0; c];
                match cpt.hp / 4 {
                    4 => sse::logits::<4>(&m, &parents, &colors, &mut sse_out),
                    6 => sse::logits::<6>(&m, &parents, &colors, &mut sse_out),
                    10 => sse::logits::<10>(&m, &parents, &colors, &mut sse_out),
                    _ => unreachable!(),
                }
                assert_eq!(sse_out, blocks, "sse, n = {n}");
            }
            let h = 4 * n;
            let (w1, b1, w2, b2) = cpt.parts();
            let j = n - 1;
            let hidden: Vec<f64> = (0..h)
                .map(|r| {
                    let pre = b1[j * h + r] as f64
                        + parents
                            .iter()
                            .map(|&p| w1[(j * h + r) * inputs + p * c + colors[p] as usize] as f64)
                            .sum::<f64>();
                    pre.max(0.0)
                })
                .collect();
            for k in 0..c {
                let exact = b2[j * c + k] as f64
                    + (0..h)
                        .map(|r| w2[(j * c + k) * h + r] as f64 * hidden[r])
                        .sum::<f64>();
                assert!(
                    (exact - fixed[k] as f64).abs() < 1e-4,
                    "{exact} vs {}",
                    fixed[k]
                );
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn vector_exp_matches_scalar_bitwise() {
        if !cdl_parallel::cpu_features().avx2 {
            return;
        }
        let mut rng = Pcg64::new(3, 1);
        for len in 1..=LANES {
            for _ in 0..2000 {
                let logits: Vec<f32> = (0..len).map(|_| rng.random_range(-120.0..40.0)).collect();
                let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let mut vector = logits.clone();
                unsafe { avx::exp_shifted(&mut vector, max) };
                let scalar: Vec<f32> = logits.iter().map(|&l| exp_nonpositive(l - max)).collect();
                assert_eq!(vector, scalar);
            }
        }
    }

    #[test]
    fn fast_exp_is_accurate() {
        for i in 0..200_000 {
            let x = -(i as f32) * 1e-3 * 0.435;
            let (fast, exact) = (exp_nonpositive(x) as f64, (x as f64).exp());
            assert!(
                ((fast - exact) / exact).abs() < 3e-7,
                "x = {x}: {fast} vs {exact}"
            );
        }
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert!(exp_nonpositive(-1000.0) < 1e-37);
    }

    #[test]
    fn from_parts_checks() {
        let err = Cpt::from_parts(
            2,
            2,
            vec![0.0; 3],
            vec![0.0; 16],
            vec![0.0; 32],
            vec![0.0; 4],
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("w1 must have shape [2, 8, 4]"), "{err}");
        let mut b2 = vec![0.0; 4];
        b2[3] = f32::NAN;
        let err = Cpt::from_parts(2, 2, vec![0.0; 64], vec![0.0; 16], vec![0.0; 32], b2)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("b2 has a non-finite value at flat index 3"),
            "{err}"
        );
    }
}
