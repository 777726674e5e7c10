//! The forward half of the fused pass: each output's pooled features, MLP and head, step by
//! step, and the pieces the CMI estimate shares with it (the module docs of [`crate::net`]
//! give the equations).

#[cfg(doc)]
use crate::PerInputLinear;
use crate::dims::Dims;
use crate::error::NnError;
use crate::gemm::gemm_new;
use crate::isa::{Simd, Stage};
use crate::net::{FactoredNet, Input, Segments, Variable};
use crate::pool::{RowInputs, RowOutputs, Source, pool_row};
use crate::scratch::filled;
use crate::update::{Activations, Output};

const HALF_LOG_TWO_PI: f32 = 0.918_938_5;

/// The pooled features `[N, F]` of one output: max, arg-max and with `TOP2` the second
/// largest over the used slots of each column.
pub(crate) struct Pooled {
    pub(crate) max: Vec<f32>,
    pub(crate) arg: Vec<i32>,
    /// `[N, F]` with `TOP2`, else empty.
    pub(crate) second: Vec<f32>,
}

/// `[cols, rows]`: the transpose of the row-major `[rows, cols]` matrix `m`.
fn transpose(m: &[f32], rows: usize, cols: usize) -> Result<Vec<f32>, NnError> {
    let mut t = filled("transposed weights", &[rows, cols], 0.0f32)?;
    for (r, row) in m.chunks_exact(cols).take(rows).enumerate() {
        for (c, &v) in row.iter().enumerate() {
            t[c * rows + r] = v;
        }
    }
    Ok(t)
}

/// Step `t` of one output's rollout ([`FactoredNet::forward_impl`]), a stage of the pass.
pub(crate) struct ForwardStep<'a, 'g> {
    pub(crate) net: &'a FactoredNet<'a>,
    pub(crate) out: &'a mut Output<'g>,
    pub(crate) t: usize,
    pub(crate) inputs: &'a [Input],
    pub(crate) seg: &'a Segments<'a>,
    pub(crate) d: &'a Dims,
}

impl Stage for ForwardStep<'_, '_> {
    type Output = Result<(), NnError>;

    #[inline(always)]
    fn run<I: Simd>(self, isa: I) -> Result<(), NnError> {
        self.net
            .forward_impl(isa, self.out, self.t, self.inputs, self.seg, self.d)
    }
}

impl FactoredNet<'_> {
    /// The input of state variable `i` observed as `value`.
    fn observed(&self, i: usize, value: f32) -> Input {
        let start = self.features.slot_start[self.state_slot[i]] as u32;
        match self.variables[i] {
            Variable::Categorical { .. } => Input {
                row: start + value as u32,
                value: 1.0,
            },
            Variable::Continuous {
                input_loc,
                input_scale,
                ..
            } => Input {
                row: start,
                value: (value - input_loc) / input_scale,
            },
        }
    }

    /// `[N, S]`: the inputs of the segments' first states (action slots unset).
    pub(crate) fn initial_inputs(
        &self,
        seg: &Segments<'_>,
        d: &Dims,
    ) -> Result<Vec<Input>, NnError> {
        let mut inputs = filled("inputs", &[d.n, d.s], Input::default())?;
        for n in 0..d.n {
            let row = (n % d.b) * (d.h + 1) * d.j;
            for (i, &value) in seg.states[row..row + d.j].iter().enumerate() {
                inputs[n * d.s + self.state_slot[i]] = self.observed(i, value);
            }
        }
        Ok(inputs)
    }

    /// Sets the action slot of every column of `inputs` to the action of step `t`.
    pub(crate) fn set_actions(&self, inputs: &mut [Input], seg: &Segments<'_>, d: &Dims, t: usize) {
        let action_start = self.features.slot_start[d.action_slot] as u32;
        for n in 0..d.n {
            inputs[n * d.s + d.action_slot] = Input {
                row: action_start + seg.actions[(n % d.b) * d.h + t] as u32,
                value: 1.0,
            };
        }
    }

    /// Output `j`'s weights of every layer, transposed: per layer `[inputs, outputs]`.
    pub(crate) fn transposed_layers(&self, j: usize) -> Result<Vec<Vec<f32>>, NnError> {
        self.layers
            .iter()
            .map(|l| {
                let (o, i) = (l.outputs, l.inputs);
                transpose(&l.w[j * o * i..(j + 1) * o * i], o, i)
            })
            .collect()
    }

    /// `[K, F]`: the feature `b[j, slot(row)] + W[j, row]` of every one-hot input row of output
    /// `j` (rows of continuous slots are left 0).
    pub(crate) fn one_hot_table(&self, j: usize, d: &Dims) -> Result<Vec<f32>, NnError> {
        let (s, f, k) = (d.s, d.f, d.k);
        let (w, bias) = (self.features.w, self.features.b);
        let mut table = filled("one-hot feature table", &[k, f], 0.0)?;
        for slot in (0..s).filter(|&slot| d.one_hot[slot]) {
            let br = &bias[(j * s + slot) * f..(j * s + slot + 1) * f];
            let rows = self.features.slot_start[slot]..self.features.slot_start[slot + 1];
            for row in rows {
                let wr = &w[(j * k + row) * f..(j * k + row + 1) * f];
                for ((v, &b), &w) in table[row * f..(row + 1) * f].iter_mut().zip(br).zip(wr) {
                    *v = b + w;
                }
            }
        }
        Ok(table)
    }

    /// Pooled features of output `j` over the `n` columns of `inputs` (`[n, S]`), column `col`
    /// using the slots `used(col)` (`[S]`); one-hot rows come from `table`, continuous ones are
    /// computed in the pooling loop (the kernel of [`PerInputLinear::forward`]).
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn pool<'m, I: Simd, const TOP2: bool>(
        &self,
        isa: I,
        j: usize,
        table: &[f32],
        inputs: &[Input],
        d: &Dims,
        n: usize,
        used: impl Fn(usize) -> &'m [bool],
    ) -> Result<Pooled, NnError> {
        let (s, f, k) = (d.s, d.f, d.k);
        let mut max = filled("pooled features", &[n, f], f32::NEG_INFINITY)?;
        let mut arg = filled("arg-max slots", &[n, f], 0i32)?;
        let mut second = filled(
            "second largest features",
            &[if TOP2 { n } else { 0 }, f],
            f32::NEG_INFINITY,
        )?;
        let mut active: Vec<(i32, Source)> = vec![(0, Source::Row(0)); s];
        for col in 0..n {
            // Every slot's entry is written, and the count advances only past used ones (no
            // branch on the mask).
            let mut len = 0;
            let col_inputs = &inputs[col * s..(col + 1) * s];
            for (slot, ((&used, &Input { row, value }), &one_hot)) in
                used(col).iter().zip(col_inputs).zip(&d.one_hot).enumerate()
            {
                let row = row as usize;
                active[len] = (
                    slot as i32,
                    if one_hot {
                        Source::Row(row * f)
                    } else {
                        Source::Affine {
                            bias: (j * s + slot) * f,
                            weight: (j * k + row) * f,
                            value,
                        }
                    },
                );
                len += usize::from(used);
            }
            let row_inputs = RowInputs {
                buf: table,
                layer: &self.features,
                active: &active[..len],
            };
            let rows = col * f..(col + 1) * f;
            let mut out = RowOutputs {
                max: &mut max[rows.clone()],
                arg: &mut arg[rows.clone()],
                second: if TOP2 { &mut second[rows] } else { &mut [] },
            };
            pool_row::<I, TOP2>(isa, &row_inputs, f, &mut out);
        }
        Ok(Pooled { max, arg, second })
    }

    /// The activations of output `j`'s MLP on pooled features `[n, F]`: per layer `[n, width]`,
    /// after the ReLU for hidden layers, the raw outputs for the last.
    #[inline(always)]
    fn mlp_forward<I: Simd>(
        &self,
        isa: I,
        j: usize,
        wt: &[Vec<f32>],
        pooled: &[f32],
        n: usize,
    ) -> Result<Vec<Vec<f32>>, NnError> {
        self.mlp_layers(isa, j, 0, wt, pooled, n)
    }

    /// [`Self::mlp_forward`] from layer `start` on, `input` (`[n, width]`) being what that
    /// layer reads; per layer `start ..` its `[n, width]` activations. `wt` holds output `j`'s
    /// weights transposed ([`Self::transposed_layers`]).
    #[inline(always)]
    pub(crate) fn mlp_layers<I: Simd>(
        &self,
        isa: I,
        j: usize,
        start: usize,
        wt: &[Vec<f32>],
        input: &[f32],
        n: usize,
    ) -> Result<Vec<Vec<f32>>, NnError> {
        let last = self.layers.len() - 1;
        let mut layers: Vec<Vec<f32>> = Vec::with_capacity(self.layers.len() - start);
        for (l, layer) in self.layers.iter().enumerate().skip(start) {
            let (o, i) = (layer.outputs, layer.inputs);
            let input = if l == start {
                input
            } else {
                &layers[l - start - 1]
            };
            // z [n, o] = input [n, i] . W_j^T (W_j is [o, i], so W_j^T is `wt[l]`).
            let mut z = gemm_new(isa, "layer activations", n, i, o, input, (i, 1), &wt[l], o)?;
            let bj = &layer.b[j * o..(j + 1) * o];
            for row in z.chunks_mut(o) {
                for (v, &b) in row.iter_mut().zip(bj) {
                    *v += b;
                    if l < last && *v < 0.0 {
                        *v = 0.0;
                    }
                }
            }
            layers.push(z);
        }
        Ok(layers)
    }

    /// `log p(target | o)` of output `j` from its raw outputs `o` (`[out]`); with `grad =
    /// (g, scale)` also writes `scale * d(-log p) / d o` into `g` (`[out]`, rows not used left).
    #[inline(always)]
    pub(crate) fn head_log_prob(
        &self,
        j: usize,
        o: &[f32],
        target: f32,
        grad: Option<(&mut [f32], f32)>,
    ) -> f32 {
        match self.variables[j] {
            Variable::Categorical { classes } => {
                let o = &o[..classes];
                let target = target as usize;
                let max = o.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let sum: f32 = o.iter().map(|&v| (v - max).exp()).sum();
                let lse = max + sum.ln();
                if let Some((g, scale)) = grad {
                    for (c, (g, &v)) in g.iter_mut().zip(o).enumerate() {
                        let hit = if c == target { 1.0 } else { 0.0 };
                        *g = ((v - lse).exp() - hit) * scale;
                    }
                }
                o[target] - lse
            }
            Variable::Continuous {
                target_loc,
                target_scale,
                ..
            } => {
                let mean = target_loc + target_scale * o[0];
                let sig = 1.0 / (1.0 + (-o[1]).exp());
                let log_std = self.log_std_min + self.log_std_span * sig;
                let inv_std = (-log_std).exp();
                let z = (target - mean) * inv_std;
                if let Some((g, scale)) = grad {
                    // d(-lp)/d mean = -z / std; d(-lp)/d log std = 1 - z^2.
                    g[0] = -z * inv_std * target_scale * scale;
                    g[1] = (1.0 - z * z) * self.log_std_span * sig * (1.0 - sig) * scale;
                }
                -0.5 * z * z - log_std - HALF_LOG_TWO_PI
            }
        }
    }

    /// Step `t` of output `out`: pooled features, the MLP, the loss term and its gradient with
    /// respect to the raw outputs, and the input fed back for step `t + 1`.
    #[inline(always)]
    fn forward_impl<I: Simd>(
        &self,
        isa: I,
        out: &mut Output,
        t: usize,
        inputs: &[Input],
        seg: &Segments<'_>,
        d: &Dims,
    ) -> Result<(), NnError> {
        let (j, s, n) = (out.j, d.s, d.n);
        if t == 0 {
            out.table = self.one_hot_table(j, d)?;
            out.wt = self.transposed_layers(j)?;
        }
        let mask = &seg.mask;
        let Pooled {
            max: pooled, arg, ..
        } = self.pool::<I, false>(isa, j, &out.table, inputs, d, n, |col| {
            &mask[(col * d.j + j) * s..(col * d.j + j + 1) * s]
        })?;
        let layers = self.mlp_forward(isa, j, &out.wt, &pooled, n)?;
        let last = self.layers.len() - 1;
        let out_dim = self.layers[last].outputs;
        let raw = &layers[last];
        let mut dout = filled("output gradients", &[n, out_dim], 0.0f32)?;
        let feeds_back = t + 1 < d.h;
        let var = self.variables[j];
        let mut soft = Vec::new();
        let inv_b = 1.0 / d.b as f32;
        let start = self.features.slot_start[self.state_slot[j]] as u32;
        let target_of = |col: usize| seg.states[((col % d.b) * (d.h + 1) + t + 1) * d.j + j];
        match var {
            Variable::Categorical { classes } => {
                if feeds_back {
                    soft = filled("relaxed samples", &[n, classes], 0.0f32)?;
                }
                for col in 0..n {
                    let o = &raw[col * out_dim..(col + 1) * out_dim];
                    let g = &mut dout[col * out_dim..(col + 1) * out_dim];
                    let lp = self.head_log_prob(j, o, target_of(col), Some((g, inv_b)));
                    out.nll[t * d.v + col / d.b] -= f64::from(lp) / d.b as f64;
                    let o = &o[..classes];
                    if feeds_back {
                        let noise = |c: usize| seg.gumbel[((t * d.j + j) * d.c + c) * n + col];
                        let p = &mut soft[col * classes..(col + 1) * classes];
                        let mut top = f32::NEG_INFINITY;
                        for (c, (p, &v)) in p.iter_mut().zip(o).enumerate() {
                            *p = v + noise(c);
                            top = top.max(*p);
                        }
                        let mut total = 0.0f32;
                        for p in p.iter_mut() {
                            *p = (*p - top).exp();
                            total += *p;
                        }
                        let mut best = 0;
                        for c in 0..classes {
                            p[c] /= total;
                            if p[c] > p[best] {
                                best = c;
                            }
                        }
                        out.next[col] = Input {
                            row: start + best as u32,
                            value: 1.0,
                        };
                    }
                }
            }
            Variable::Continuous {
                input_loc,
                input_scale,
                target_loc,
                target_scale,
            } => {
                for col in 0..n {
                    let o = &raw[col * out_dim..(col + 1) * out_dim];
                    let g = &mut dout[col * out_dim..(col + 1) * out_dim];
                    let lp = self.head_log_prob(j, o, target_of(col), Some((g, inv_b)));
                    out.nll[t * d.v + col / d.b] -= f64::from(lp) / d.b as f64;
                    let mean = target_loc + target_scale * o[0];
                    if feeds_back {
                        out.next[col] = Input {
                            row: start,
                            value: (mean - input_loc) / input_scale,
                        };
                    }
                }
            }
        }
        out.steps.push(Activations {
            pooled,
            arg,
            layers,
            dout,
            soft,
        });
        Ok(())
    }
}
