//! The planner's random streams and its bulk draws, written as straight-line loops that the
//! compiler vectorises.
//!
//! The CEM's sampling is nothing but random draws (`J x L x dim` per problem and round), so it
//! is bound by them. One value at a time from a serial generator (`Pcg64Mcg`: a 128-bit
//! multiply per output) and `rand_distr`'s ziggurat `StandardNormal` (a data-dependent branch
//! per value) cost more than everything else the planner does. Here:
//!
//! * [`SplitMix64`] is the SplitMix64 generator (Steele, Lea and Flood, OOPSLA 2014; the
//!   generator of Java's `SplittableRandom`): output `i` is a fixed 64-bit mixing function of
//!   `seed + (i + 1) * GAMMA`, so a block of outputs is one independent computation per lane.
//! * [`fill_standard_normal`] is the Box-Muller transform: each 64-bit output gives two
//!   values, its high 24 bits a radius `sqrt(-2 ln u1)` with `u1` in `(0, 1]`, its next 24 bits
//!   an angle `2 pi u2`. `ln`, `sin` and `cos` are polynomials (absolute error below `3e-7`),
//!   and the radius is at most `sqrt(2 ln 2^24) = 5.77`, so values beyond 5.77 standard
//!   deviations (probability `2^-24` of a radius) are not drawn.
//!
//! The loops are compiled for the CPU's widest vector unit (AVX-512 or AVX2, detected at run
//! time) and generically otherwise. No operation is fused (Rust never contracts `a * b + c`),
//! so every build gives the same bits.

use std::convert::Infallible;

use rand::TryRng;

/// SplitMix64's increment: the odd integer nearest `2^64 / phi`.
const GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;
/// `2^-24`: one unit of a 24-bit uniform.
const UNIT: f32 = 1.0 / 16_777_216.0;
/// `2^-22`: one unit of the 22-bit position inside a quarter turn.
const QUARTER_UNIT: f32 = 1.0 / 4_194_304.0;

/// SplitMix64's output function (David Stafford's "Mix13" variant of the MurmurHash3
/// finaliser), a bijection of 64-bit words.
#[inline(always)]
pub(crate) fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The SplitMix64 generator (see the module documentation). `next_u64`, a block of
/// [`SplitMix64::fill_u64`] and the outputs behind [`fill_standard_normal`] continue one
/// sequence.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    /// The stream of `seed`.
    pub fn new(seed: u64) -> SplitMix64 {
        SplitMix64 { state: seed }
    }

    /// The next `out.len()` outputs.
    pub fn fill_u64(&mut self, out: &mut [u64]) {
        let state = self.advance(out.len());
        match level() {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: level 2 is returned only where the CPU has these features.
            2 => unsafe { u64_avx512(state, out) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: level 1 is returned only where the CPU has AVX2 and FMA.
            1 => unsafe { u64_avx2(state, out) },
            _ => u64_block(state, out),
        }
    }

    /// Move on by `n` outputs; the state before them.
    fn advance(&mut self, n: usize) -> u64 {
        let state = self.state;
        self.state = state.wrapping_add((n as u64).wrapping_mul(GAMMA));
        state
    }
}

impl TryRng for SplitMix64 {
    type Error = Infallible;

    fn try_next_u32(&mut self) -> Result<u32, Infallible> {
        Ok((self.try_next_u64()? >> 32) as u32)
    }

    fn try_next_u64(&mut self) -> Result<u64, Infallible> {
        self.state = self.state.wrapping_add(GAMMA);
        Ok(mix(self.state))
    }

    fn try_fill_bytes(&mut self, dst: &mut [u8]) -> Result<(), Infallible> {
        rand::rand_core::utils::fill_bytes_via_next_word(dst, || self.try_next_u64())
    }
}

/// Output `i + 1` of the stream whose state is `state`.
#[inline(always)]
fn output(state: u64, i: usize) -> u64 {
    mix(state.wrapping_add((i as u64).wrapping_add(1).wrapping_mul(GAMMA)))
}

/// `ln(u)` for `u` in `(0, 1]` (and any positive normal `f32`): `u = m 2^e` with `m` in
/// `[sqrt(1/2), sqrt(2))`, `ln m = 2 atanh(z)` with `z = (m - 1) / (m + 1)`, `|z| <= 0.172`, by
/// its series to `z^9` (truncation below `1e-9`).
#[inline(always)]
fn ln(u: f32) -> f32 {
    let bits = u.to_bits();
    let mut e = ((bits >> 23) & 0xff) as i32 - 127;
    let mut m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    let big = m > std::f32::consts::SQRT_2;
    m = if big { m * 0.5 } else { m };
    e += big as i32;
    let z = (m - 1.0) / (m + 1.0);
    let z2 = z * z;
    let series = 1.0 + z2 * (1.0 / 3.0 + z2 * (1.0 / 5.0 + z2 * (1.0 / 7.0 + z2 * (1.0 / 9.0))));
    e as f32 * std::f32::consts::LN_2 + 2.0 * z * series
}

/// `(cos, sin)` of `phi` in `[0, pi / 2]` by their Taylor series to `phi^12` and `phi^11`
/// (truncation below `6e-8`), in Horner form with the coefficients `(-1)^k / k!` as constants
/// (multiplications only: a division per term would cost more than the rest of the loop).
#[inline(always)]
fn cos_sin_quarter(phi: f32) -> (f32, f32) {
    const S: [f32; 5] = [
        -1.0 / 6.0,
        1.0 / 120.0,
        -1.0 / 5040.0,
        1.0 / 362_880.0,
        -1.0 / 39_916_800.0,
    ];
    const C: [f32; 6] = [
        -1.0 / 2.0,
        1.0 / 24.0,
        -1.0 / 720.0,
        1.0 / 40_320.0,
        -1.0 / 3_628_800.0,
        1.0 / 479_001_600.0,
    ];
    let p2 = phi * phi;
    let s = phi * (1.0 + p2 * (S[0] + p2 * (S[1] + p2 * (S[2] + p2 * (S[3] + p2 * S[4])))));
    let c = 1.0 + p2 * (C[0] + p2 * (C[1] + p2 * (C[2] + p2 * (C[3] + p2 * (C[4] + p2 * C[5])))));
    (c, s)
}

/// The two standard normal values of one 64-bit output.
#[inline(always)]
fn pair(bits: u64) -> (f32, f32) {
    let hi = (bits >> 40) as u32; // 24 bits
    let lo = ((bits >> 8) & 0x00ff_ffff) as u32; // 24 bits
    let u1 = (hi + 1) as i32 as f32 * UNIT; // (0, 1]
    let r = (-2.0 * ln(u1)).sqrt();
    let quadrant = lo >> 22; // 0 .. 3
    let phi = (lo & 0x003f_ffff) as i32 as f32 * QUARTER_UNIT * std::f32::consts::FRAC_PI_2;
    let (c, s) = cos_sin_quarter(phi);
    // Turn by `quadrant` quarter turns: (c, s) -> (-s, c) -> (-c, -s) -> (s, -c).
    let odd = quadrant & 1 == 1;
    let (x, y) = if odd { (s, c) } else { (c, s) };
    let x_negative = quadrant == 1 || quadrant == 2;
    let y_negative = quadrant >= 2;
    let x = if x_negative { -x } else { x };
    let y = if y_negative { -y } else { y };
    (r * x, r * y)
}

#[inline(always)]
fn u64_block(state: u64, out: &mut [u64]) {
    for (i, o) in out.iter_mut().enumerate() {
        *o = output(state, i);
    }
}

#[inline(always)]
fn normal_block(state: u64, out: &mut [f32]) {
    let (pairs, rest) = out.as_chunks_mut::<2>();
    for (i, o) in pairs.iter_mut().enumerate() {
        let (x, y) = pair(output(state, i));
        o[0] = x;
        o[1] = y;
    }
    if let Some(last) = rest.first_mut() {
        *last = pair(output(state, pairs.len())).0;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq,avx512vl,avx512bw,avx2,fma")]
fn u64_avx512(state: u64, out: &mut [u64]) {
    u64_block(state, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn u64_avx2(state: u64, out: &mut [u64]) {
    u64_block(state, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq,avx512vl,avx512bw,avx2,fma")]
fn normal_avx512(state: u64, out: &mut [f32]) {
    normal_block(state, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn normal_avx2(state: u64, out: &mut [f32]) {
    normal_block(state, out)
}

/// Which build of the loops runs: 2 = AVX-512, 1 = AVX2, 0 = generic.
fn level() -> u8 {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        if has!("avx512f")
            && has!("avx512dq")
            && has!("avx512vl")
            && has!("avx512bw")
            && has!("fma")
        {
            return 2;
        }
        if has!("avx2") && has!("fma") {
            return 1;
        }
    }
    0
}

fn normal_at(level: u8, state: u64, out: &mut [f32]) {
    match level {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: level 2 is returned only where the CPU has these features.
        2 => unsafe { normal_avx512(state, out) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: level 1 is returned only where the CPU has AVX2 and FMA.
        1 => unsafe { normal_avx2(state, out) },
        _ => normal_block(state, out),
    }
}

/// Fill `out` with standard normal values from `rng`'s next `ceil(out.len() / 2)` outputs, each
/// giving two values in order (the second of the last is dropped for an odd length).
pub fn fill_standard_normal(rng: &mut SplitMix64, out: &mut [f32]) {
    let state = rng.advance(out.len().div_ceil(2));
    normal_at(level(), state, out);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_polynomials_are_accurate_over_their_ranges() {
        for k in 1..=100_000u32 {
            let u = k as f32 / 100_000.0;
            let (got, want) = (ln(u) as f64, (u as f64).ln());
            assert!((got - want).abs() <= 2e-7 * want.abs().max(1.0), "ln({u})");
        }
        for k in [1u32, 2, 3, 1000, 1 << 23, (1 << 24) - 1, 1 << 24] {
            let u = k as f32 * UNIT;
            let want = (u as f64).ln();
            assert!(
                (ln(u) as f64 - want).abs() <= 2e-7 * want.abs().max(1.0),
                "ln({u})"
            );
        }
        for k in 0..=10_000 {
            let phi = k as f32 / 10_000.0 * std::f32::consts::FRAC_PI_2;
            let (c, s) = cos_sin_quarter(phi);
            assert!((c as f64 - (phi as f64).cos()).abs() < 3e-7, "cos({phi})");
            assert!((s as f64 - (phi as f64).sin()).abs() < 3e-7, "sin({phi})");
        }
    }

    #[test]
    fn every_build_gives_the_same_bits() {
        let state = 0x1234_5678_9abc_def0;
        let mut generic = vec![0.0f32; 20_001];
        normal_at(0, state, &mut generic);
        let mut words = vec![0u64; 10_001];
        u64_block(state, &mut words);
        for lv in 1..=level() {
            let mut out = vec![0.0f32; 20_001];
            normal_at(lv, state, &mut out);
            assert!(
                out.iter()
                    .zip(&generic)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "normals at level {lv}"
            );
            let mut w = vec![0u64; 10_001];
            let mut rng = SplitMix64::new(state);
            rng.fill_u64(&mut w);
            assert_eq!(w, words, "words at level {lv}");
        }
    }

    #[test]
    fn blocks_and_single_outputs_continue_one_sequence() {
        use rand::Rng;
        let mut one = SplitMix64::new(42);
        let singles: Vec<u64> = (0..40).map(|_| one.next_u64()).collect();
        let mut blocks = SplitMix64::new(42);
        let mut w = vec![0u64; 10];
        blocks.fill_u64(&mut w);
        assert_eq!(w, &singles[..10]);
        // 21 normals use 11 outputs (the 22nd value is dropped); they are those outputs' pairs.
        let mut z = vec![0.0f32; 21];
        fill_standard_normal(&mut blocks, &mut z);
        for (k, &bits) in singles[10..21].iter().enumerate() {
            let (x, y) = pair(bits);
            assert_eq!(z[2 * k].to_bits(), x.to_bits());
            if 2 * k + 1 < 21 {
                assert_eq!(z[2 * k + 1].to_bits(), y.to_bits());
            }
        }
        assert_eq!(blocks.next_u64(), singles[21]);
        // The first outputs of SplitMix64 seeded 0 (its published reference values).
        let mut zero = SplitMix64::new(0);
        assert_eq!(zero.next_u64(), 0xE220_A839_7B1D_CDAF);
        assert_eq!(zero.next_u64(), 0x6E78_9E6A_A1B9_65F4);
    }

    #[test]
    fn values_follow_the_standard_normal() {
        let mut rng = SplitMix64::new(3);
        let n = 1_000_000;
        let mut out = vec![0.0f32; n];
        fill_standard_normal(&mut rng, &mut out);
        let mean = out.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
        let var = out.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n as f64;
        // 4.5 standard errors: the mean's is 1e-3, the variance's sqrt(2 / n) = 1.4e-3.
        assert!(mean.abs() < 4.5e-3, "mean {mean}");
        assert!((var - 1.0).abs() < 4.5 * 1.42e-3, "variance {var}");
        // The empirical CDF at fixed points against the normal CDF there (to 7 digits), each
        // within 4.5 binomial standard errors.
        let cdf = [
            (0.5, 0.691_462_5),
            (1.0, 0.841_344_7),
            (1.5, 0.933_192_8),
            (2.0, 0.977_249_9),
            (2.5, 0.993_790_3),
            (3.0, 0.998_650_1),
        ];
        for (t, p) in cdf {
            for (t, p) in [(t, p), (-t, 1.0 - p), (0.0, 0.5)] {
                let below = out.iter().filter(|&&x| x <= t as f32).count() as f64 / n as f64;
                let se = (p * (1.0 - p) / n as f64).sqrt();
                assert!(
                    (below - p).abs() < 4.5 * se,
                    "P(x <= {t}) = {below}, want {p}"
                );
            }
        }
        // Consecutive values (the two of a pair, and across pairs) are uncorrelated.
        for lag in [1, 2] {
            let c = out
                .iter()
                .zip(&out[lag..])
                .map(|(&a, &b)| a as f64 * b as f64)
                .sum::<f64>()
                / (n - lag) as f64;
            assert!(c.abs() < 4.5e-3, "lag-{lag} correlation {c}");
        }
        assert!(out.iter().all(|x| x.abs() <= 5.78));
    }
}
