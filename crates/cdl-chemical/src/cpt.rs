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
    /// `[N, N*C, H]`: `w1` transposed, so that an input column is contiguous.
    w1t: Vec<f32>,
}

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
        let mut w1t = vec![0.0; w1.len()];
        for j in 0..n {
            let src = &w1[j * h * inputs..(j + 1) * h * inputs];
            let dst = &mut w1t[j * h * inputs..(j + 1) * h * inputs];
            for r in 0..h {
                for col in 0..inputs {
                    dst[col * h + r] = src[r * inputs + col];
                }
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
            w1t,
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

    /// Logits of object `j`'s next color into `logits` (`[C]`), using the colors of `parents`.
    /// `hidden` is scratch of length `4N`.
    #[inline]
    pub fn logits(
        &self,
        j: usize,
        parents: &[usize],
        colors: &[u8],
        hidden: &mut [f32],
        logits: &mut [f32],
    ) {
        let (h, inputs, c) = (self.h, self.n * self.c, self.c);
        hidden.copy_from_slice(&self.b1[j * h..(j + 1) * h]);
        let w1t = &self.w1t[j * inputs * h..(j + 1) * inputs * h];
        for &p in parents {
            let col = (p * c + colors[p] as usize) * h;
            for (x, w) in hidden.iter_mut().zip(&w1t[col..col + h]) {
                *x += w;
            }
        }
        for x in hidden.iter_mut() {
            *x = x.max(0.0);
        }
        let w2 = &self.w2[j * c * h..(j + 1) * c * h];
        let b2 = &self.b2[j * c..(j + 1) * c];
        for ((out, row), b) in logits.iter_mut().zip(w2.chunks_exact(h)).zip(b2) {
            *out = b + dot(row, hidden);
        }
    }

    /// Samples object `j`'s next color by inverting the softmax CDF at `u` in `[0, 1)`.
    #[inline]
    pub fn sample(
        &self,
        j: usize,
        parents: &[usize],
        colors: &[u8],
        hidden: &mut [f32],
        logits: &mut [f32],
        u: f32,
    ) -> u8 {
        self.logits(j, parents, colors, hidden, logits);
        let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut total = 0.0;
        for l in logits.iter_mut() {
            *l = (*l - max).exp();
            total += *l;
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
        let mut hidden = vec![0.0; self.h];
        let mut logits = vec![0.0; self.c];
        self.logits(j, parents, colors, &mut hidden, &mut logits);
        let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
        let exp: Vec<f64> = logits.iter().map(|&l| (l as f64 - max).exp()).collect();
        let total: f64 = exp.iter().sum();
        exp.into_iter().map(|e| e / total).collect()
    }
}

/// Dot product with 8 independent accumulators (vectorises without reassociation flags).
#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut sum = (acc[0] + acc[4]) + (acc[1] + acc[5]) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for (x, y) in ra.iter().zip(rb) {
        sum += x * y;
    }
    sum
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
        let (mut hidden, mut logits) = (vec![0.0; 12], vec![0.0; 5]);
        let mut cum = 0.0;
        for (k, p) in probs.iter().enumerate() {
            if *p < 1e-4 {
                cum += p;
                continue;
            }
            let u = (cum + 0.5 * p) as f32;
            let s = cpt.sample(2, &parents, &colors, &mut hidden, &mut logits, u);
            assert_eq!(s as usize, k);
            cum += p;
        }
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
