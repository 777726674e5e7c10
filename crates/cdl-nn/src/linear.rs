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

use cdl_parallel::Pool;

use crate::error::{NnError, check};
use crate::isa::{Isa, Simd, Stage};
use crate::pool::{RowInputs, RowOutputs, Source, pool_row};
use crate::scratch::{filled, grow, reserved};

/// Weights of `J x S` linear extractors: `w` is `[J, K, F]`, `b` is `[J, S, F]` (row-major).
#[derive(Debug, Clone, Copy)]
pub struct PerInputLinear<'a> {
    /// `[J, K, F]`: the weight row of every input column, per output.
    pub w: &'a [f32],
    /// `[J, S, F]`: the bias of every slot, per output.
    pub b: &'a [f32],
    /// `[S + 1]`: slot `s` owns input columns `slot_start[s] .. slot_start[s + 1]`.
    pub slot_start: &'a [usize],
    /// `J`: output variables.
    pub outputs: usize,
    /// `F`: the feature width.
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
    fn new(x: &[f32], n: usize, slot_start: &[usize]) -> Result<Self, NnError> {
        let k = *slot_start.last().unwrap_or(&0);
        let slots = slot_start.len() - 1;
        let mut entries = Vec::new();
        let mut start = reserved(
            "sparse inputs",
            &[n.saturating_mul(slots).saturating_add(1)],
        )?;
        let mut kind = reserved("sparse inputs", &[n, slots])?;
        start.push(0);
        for row in x.chunks_exact(k.max(1)).take(n) {
            for s in 0..slots {
                let first = entries.len();
                let cols = slot_start[s]..slot_start[s + 1];
                for (col, &v) in cols.clone().zip(&row[cols]) {
                    if v != 0.0 {
                        grow(&mut entries, "sparse inputs", 1)?;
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
        Ok(Sparse {
            entries,
            start,
            kind,
        })
    }

    fn get(&self, sample: usize, slot: usize, slots: usize) -> &[(u32, f32)] {
        let i = sample * slots + slot;
        &self.entries[self.start[i]..self.start[i + 1]]
    }
}

/// One forward pass's shared inputs: the masked max over the slots of every output
/// ([`MaxPool::run`] pools one).
struct MaxPool<'a> {
    layer: &'a PerInputLinear<'a>,
    sparse: &'a Sparse,
    mask: &'a [bool],
    n: usize,
}

impl MaxPool<'_> {
    /// Pools output `jj` for every sample into `out_j`, `arg_j` (and `second_j`), each `[N, F]`.
    fn run(&self, jj: usize, out_j: &mut [f32], arg_j: &mut [i32], second_j: Option<&mut [f32]>) {
        Isa::detect().run(PoolOutput {
            pool: self,
            jj,
            out_j,
            arg_j,
            second_j,
        })
    }
}

/// The pooling of one output by [`MaxPool::run`].
struct PoolOutput<'a> {
    pool: &'a MaxPool<'a>,
    jj: usize,
    out_j: &'a mut [f32],
    arg_j: &'a mut [i32],
    second_j: Option<&'a mut [f32]>,
}

impl Stage for PoolOutput<'_> {
    type Output = ();

    #[inline(always)]
    fn run<I: Simd>(self, isa: I) {
        let PoolOutput {
            pool,
            jj,
            out_j,
            arg_j,
            second_j,
        } = self;
        let l = pool.layer;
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
        for sample in 0..pool.n {
            let m = &pool.mask[(sample * j + jj) * s..(sample * j + jj + 1) * s];
            active.clear();
            let kinds = &pool.sparse.kind[sample * s..(sample + 1) * s];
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
                        for &(col, v) in pool.sparse.get(sample, slot, s) {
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
                    pool_row::<I, true>(isa, &inputs, f, &mut out)
                }
                None => pool_row::<I, false>(isa, &inputs, f, &mut out),
            }
        }
    }
}

impl PerInputLinear<'_> {
    /// `S`: the number of slots.
    pub(crate) fn slots(&self) -> usize {
        self.slot_start.len().saturating_sub(1)
    }

    /// `K`: the number of input columns.
    pub(crate) fn width(&self) -> usize {
        *self.slot_start.last().unwrap_or(&0)
    }

    /// `Ok` where the slots and the weights' lengths fit together.
    pub(crate) fn validate(&self) -> Result<(), NnError> {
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
        let sparse = Sparse::new(x, n, self.slot_start)?;
        let mut out = filled("pooled features", &[n, j, f], 0.0f32)?;
        let mut arg = filled("arg-max slots", &[n, j, f], 0i32)?;
        if n * j * f == 0 {
            return Ok((out, arg));
        }
        let pool = MaxPool {
            layer: self,
            sparse: &sparse,
            mask,
            n,
        };
        // One thread per output variable: its weights stay in cache across the samples.
        let items: Vec<_> = out
            .chunks_mut(n * f)
            .zip(arg.chunks_mut(n * f))
            .enumerate()
            .collect();
        Pool::global().for_each(items, |(jj, (out_j, arg_j))| {
            pool.run(jj, out_j, arg_j, None)
        });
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
        let sparse = Sparse::new(x, n, self.slot_start)?;
        let mut out = filled("pooled features", &[n, j, f], 0.0f32)?;
        let mut arg = filled("arg-max slots", &[n, j, f], 0i32)?;
        let mut second = filled("second largest features", &[n, j, f], 0.0f32)?;
        if n * j * f == 0 {
            return Ok((out, arg, second));
        }
        let pool = MaxPool {
            layer: self,
            sparse: &sparse,
            mask,
            n,
        };
        let items: Vec<_> = out
            .chunks_mut(n * f)
            .zip(arg.chunks_mut(n * f))
            .zip(second.chunks_mut(n * f))
            .enumerate()
            .collect();
        Pool::global().for_each(items, |(jj, ((out_j, arg_j), second_j))| {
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
        let mask = filled("mask", &[n, j, s], true)?;
        let (top, arg, second) = self.forward_top2(x, n, &mask)?;
        let block = n * f;
        let mut out = filled("dropped variants", &[j, s + 1, block], 0.0f32)?;
        if block == 0 {
            return Ok(out);
        }
        let items: Vec<_> = out
            .chunks_mut((s + 1) * block)
            .zip(top.chunks(block))
            .zip(arg.chunks(block).zip(second.chunks(block)))
            .collect();
        Pool::global().for_each(items, |((out_j, top_j), (arg_j, second_j))| {
            let (full, rest) = out_j.split_at_mut(block);
            full.copy_from_slice(top_j);
            for (slot, dst) in rest.chunks_exact_mut(block).enumerate() {
                let slot = slot as i32;
                for (((d, &t), &a), &sec) in dst.iter_mut().zip(top_j).zip(arg_j).zip(second_j) {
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
        let sparse = Sparse::new(x, n, self.slot_start)?;
        let mut gw = filled("weight gradients", &[j, k, f], 0.0f32)?;
        let mut gb = filled("bias gradients", &[j, s, f], 0.0f32)?;
        if j * f > 0 {
            let items: Vec<_> = gw
                .chunks_mut(k * f)
                .zip(gb.chunks_mut(s * f))
                .enumerate()
                .collect();
            Pool::global().for_each(items, |(jj, (gw_j, gb_j))| {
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
        let mut gx = filled("input gradients", &[n, k], 0.0f32)?;
        if input_grad.iter().any(|&b| b) && k > 0 {
            let items: Vec<_> = gx.chunks_mut(k).enumerate().collect();
            Pool::global().for_each(items, |(sample, gx_n)| {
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
#[path = "linear_tests.rs"]
mod tests;
