//! Adam (Kingma & Ba, 2015) over flat `f32` buffers: the update `torch.optim.Adam` makes
//! without weight decay, AMSGrad or maximisation, on both cores.
//!
//! For step number `t` (counted from 1), learning rate `lr`, gradient `g`:
//!
//! ```text
//! m     = m + (1 - beta1) (g - m)
//! v     = beta2 v + (1 - beta2) g^2
//! theta = theta - lr / (1 - beta1^t) * m / (sqrt(v) / sqrt(1 - beta2^t) + eps)
//! ```
//!
//! Every element is updated on its own, so the result does not depend on how the buffers are
//! split over threads.

use cdl_parallel::Team;

use crate::NnError;
use crate::isa::{Isa, Simd, Stage};

/// Adam's hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Adam {
    /// Learning rate.
    pub lr: f64,
    /// Decay of the first moment's moving average.
    pub beta1: f64,
    /// Decay of the second moment's moving average.
    pub beta2: f64,
    /// Added to the denominator for stability.
    pub eps: f64,
}

/// One parameter buffer with its gradient and Adam's two moving averages (all the same length).
#[derive(Debug)]
pub struct AdamBuffers<'a> {
    /// The parameters, updated in place.
    pub param: &'a mut [f32],
    /// Their gradient.
    pub grad: &'a [f32],
    /// The first moment's moving average `m`, updated in place.
    pub exp_avg: &'a mut [f32],
    /// The second moment's moving average `v`, updated in place.
    pub exp_avg_sq: &'a mut [f32],
}

/// Elements per parallel task: large enough to amortise scheduling, small enough to share the
/// work of a few tensors of very different sizes evenly.
const CHUNK: usize = 8192;

impl Adam {
    fn validate(&self, step: u64) -> Result<(), NnError> {
        let bad = |message: String| Err(NnError::Optimizer { message });
        if !(self.lr.is_finite() && self.lr >= 0.0) {
            return bad(format!("lr must be finite and >= 0, got {}", self.lr));
        }
        for (name, beta) in [("beta1", self.beta1), ("beta2", self.beta2)] {
            if !(0.0..1.0).contains(&beta) {
                return bad(format!("{name} must be in [0, 1), got {beta}"));
            }
        }
        if !(self.eps.is_finite() && self.eps >= 0.0) {
            return bad(format!("eps must be finite and >= 0, got {}", self.eps));
        }
        if step == 0 {
            return bad("step counts from 1, got 0".into());
        }
        Ok(())
    }

    /// Applies step number `step` (counted from 1) to every buffer in place.
    pub fn step(&self, step: u64, buffers: Vec<AdamBuffers<'_>>) -> Result<(), NnError> {
        self.validate(step)?;
        for (i, b) in buffers.iter().enumerate() {
            let n = b.param.len();
            if b.grad.len() != n || b.exp_avg.len() != n || b.exp_avg_sq.len() != n {
                return Err(NnError::Optimizer {
                    message: format!(
                        "buffer {i}: param, grad, exp_avg and exp_avg_sq must have the same \
                         length, got {n}, {}, {} and {}",
                        b.grad.len(),
                        b.exp_avg.len(),
                        b.exp_avg_sq.len()
                    ),
                });
            }
        }
        let t = step as f64;
        let correction1 = 1.0 - self.beta1.powf(t);
        let correction2_sqrt = (1.0 - self.beta2.powf(t)).sqrt();
        let coefficients = Coefficients {
            one_minus_beta1: (1.0 - self.beta1) as f32,
            beta2: self.beta2 as f32,
            one_minus_beta2: (1.0 - self.beta2) as f32,
            step_size: (self.lr / correction1) as f32,
            inv_correction2_sqrt: (1.0 / correction2_sqrt) as f32,
            eps: self.eps as f32,
        };
        let mut tasks = Vec::new();
        for b in buffers {
            tasks.extend(
                b.param
                    .chunks_mut(CHUNK)
                    .zip(b.grad.chunks(CHUNK))
                    .zip(b.exp_avg.chunks_mut(CHUNK))
                    .zip(b.exp_avg_sq.chunks_mut(CHUNK))
                    .map(|(((p, g), m), v)| (p, g, m, v)),
            );
        }
        let isa = Isa::detect();
        // The team the fused update uses: its workers are already awake after an update.
        Team::current().for_each_mut(&mut tasks, |(p, g, m, v)| {
            isa.run(Chunk {
                c: &coefficients,
                p,
                g,
                m,
                v,
            })
        });
        Ok(())
    }
}

/// The step's scalars, in `f32`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Coefficients {
    one_minus_beta1: f32,
    beta2: f32,
    one_minus_beta2: f32,
    step_size: f32,
    inv_correction2_sqrt: f32,
    eps: f32,
}

impl Coefficients {
    /// The update of one chunk, element by element (the module docs' equations).
    #[inline(always)]
    pub(crate) fn apply(&self, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m).zip(v) {
            *m += self.one_minus_beta1 * (g - *m);
            *v = self.beta2 * *v + self.one_minus_beta2 * g * g;
            let denom = v.sqrt() * self.inv_correction2_sqrt + self.eps;
            *p -= self.step_size * *m / denom;
        }
    }
}

/// One chunk of a step: [`Simd::adam`] where the set has it, else [`Coefficients::apply`].
struct Chunk<'a> {
    c: &'a Coefficients,
    p: &'a mut [f32],
    g: &'a [f32],
    m: &'a mut [f32],
    v: &'a mut [f32],
}

impl Stage for Chunk<'_> {
    type Output = ();
    #[inline(always)]
    fn run<I: Simd>(self, isa: I) {
        if !isa.adam(self.c, self.p, self.g, self.m, self.v) {
            self.c.apply(self.p, self.g, self.m, self.v)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The textbook update in `f64`, one element at a time.
    fn reference(adam: &Adam, grads: &[f64], theta: f64) -> f64 {
        let (mut m, mut v, mut theta) = (0.0, 0.0, theta);
        for (t, &g) in grads.iter().enumerate() {
            let t = (t + 1) as f64;
            m = adam.beta1 * m + (1.0 - adam.beta1) * g;
            v = adam.beta2 * v + (1.0 - adam.beta2) * g * g;
            let m_hat = m / (1.0 - adam.beta1.powf(t));
            let v_hat = v / (1.0 - adam.beta2.powf(t));
            theta -= adam.lr * m_hat / (v_hat.sqrt() + adam.eps);
        }
        theta
    }

    #[test]
    fn matches_the_textbook_update() {
        let adam = Adam {
            lr: 1e-2,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        };
        let grads: Vec<Vec<f32>> = (0..5)
            .map(|t| {
                (0..20_000)
                    .map(|i| ((i * 7 + t * 13) % 11) as f32 - 5.0)
                    .collect()
            })
            .collect();
        let mut p: Vec<f32> = (0..20_000).map(|i| (i % 3) as f32).collect();
        let start = p.clone();
        let (mut m, mut v) = (vec![0.0; p.len()], vec![0.0; p.len()]);
        for (t, g) in grads.iter().enumerate() {
            let buffers = vec![AdamBuffers {
                param: &mut p,
                grad: g,
                exp_avg: &mut m,
                exp_avg_sq: &mut v,
            }];
            adam.step(t as u64 + 1, buffers).unwrap();
        }
        for i in (0..20_000).step_by(997) {
            let history: Vec<f64> = grads.iter().map(|g| f64::from(g[i])).collect();
            let want = reference(&adam, &history, f64::from(start[i]));
            // The textbook form divides by sqrt(v_hat) + eps; torch's by sqrt(v) /
            // sqrt(1 - beta2^t) + eps: the same number.
            assert!(
                (f64::from(p[i]) - want).abs() < 1e-5,
                "element {i}: {} vs {want}",
                p[i]
            );
        }
    }

    #[test]
    fn vector_width_does_not_change_a_bit() {
        let c = Coefficients {
            one_minus_beta1: 0.1,
            beta2: 0.999,
            one_minus_beta2: 1e-3,
            step_size: 3e-3,
            inv_correction2_sqrt: 1.7,
            eps: 1e-8,
        };
        let n = 1_000 + 13; // a tail past every vector width
        let wave = |scale: f32, phase: f32| -> Vec<f32> {
            (0..n)
                .map(|i| (i as f32 * 0.731 + phase).sin() * scale)
                .collect()
        };
        let (g, p0, m0) = (wave(1e-2, 0.0), wave(1.0, 1.0), wave(1e-3, 2.0));
        let v0: Vec<f32> = wave(1e-4, 3.0).iter().map(|x| x.abs()).collect();
        let (mut p1, mut m1, mut v1) = (p0.clone(), m0.clone(), v0.clone());
        Isa::detect().run(Chunk {
            c: &c,
            p: &mut p1,
            g: &g,
            m: &mut m1,
            v: &mut v1,
        });
        let (mut p2, mut m2, mut v2) = (p0.clone(), m0, v0);
        c.apply(&mut p2, &g, &mut m2, &mut v2);
        let bits = |x: &[f32]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_ne!(bits(&p1), bits(&p0));
        assert_eq!(bits(&p1), bits(&p2));
        assert_eq!(bits(&m1), bits(&m2));
        assert_eq!(bits(&v1), bits(&v2));
    }

    #[test]
    fn independent_of_thread_count() {
        let adam = Adam {
            lr: 3e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        };
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let mut p: Vec<f32> = (0..50_000).map(|i| (i as f32 * 0.37).sin()).collect();
            let g: Vec<f32> = (0..50_000).map(|i| (i as f32 * 0.11).cos()).collect();
            let (mut m, mut v) = (vec![0.0; p.len()], vec![0.0; p.len()]);
            pool.install(|| {
                for t in 1..=3 {
                    let buffers = vec![AdamBuffers {
                        param: &mut p,
                        grad: &g,
                        exp_avg: &mut m,
                        exp_avg_sq: &mut v,
                    }];
                    adam.step(t, buffers).unwrap();
                }
            });
            (p, m, v)
        };
        assert_eq!(run(1), run(3));
    }

    #[test]
    fn rejects_bad_arguments() {
        let good = Adam {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        };
        let (mut p, g, mut m, mut v) =
            (vec![0.0f32; 4], vec![0.0f32; 3], vec![0.0; 4], vec![0.0; 4]);
        let err = good
            .step(
                1,
                vec![AdamBuffers {
                    param: &mut p,
                    grad: &g,
                    exp_avg: &mut m,
                    exp_avg_sq: &mut v,
                }],
            )
            .unwrap_err();
        assert!(err.to_string().contains("same length"), "{err}");
        for (adam, step, needle) in [
            (Adam { lr: -1.0, ..good }, 1, "lr"),
            (
                Adam {
                    lr: f64::NAN,
                    ..good
                },
                1,
                "lr",
            ),
            (Adam { beta1: 1.0, ..good }, 1, "beta1"),
            (
                Adam {
                    beta2: -0.1,
                    ..good
                },
                1,
                "beta2",
            ),
            (Adam { eps: -1e-8, ..good }, 1, "eps"),
            (good, 0, "step"),
        ] {
            let err = adam.step(step, Vec::new()).unwrap_err();
            assert!(err.to_string().contains(needle), "{err}");
        }
    }
}
