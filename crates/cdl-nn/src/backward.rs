//! The backward half of the fused pass: per step and output, the gradients of the MLP, the
//! routing of the pooled gradient to the arg-max slots' weights, and the gradient of the step's
//! inputs (through the fed-back predictions, into the previous step).

use crate::dims::Dims;
use crate::error::NnError;
use crate::gemm::{gemm, gemm_new};
use crate::isa::{Simd, Stage};
use crate::net::{FactoredNet, Input, Variable};
use crate::scratch::{copied, filled, resized};
use crate::update::Output;

/// Slots of one [`RouteTables`] column: the most [`Simd::route`] handles.
pub(crate) const ROUTE_SLOTS: usize = 32;

/// Per column of one step's inputs `[N, S]`: each slot's weight row times `F` and its value,
/// padded to [`ROUTE_SLOTS`] entries (the tables [`Simd::route`] permutes from).
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(crate) struct RouteTables {
    /// `[N, ROUTE_SLOTS]`, each a multiple of `F` below `limit`.
    pub(crate) rows: Vec<i32>,
    /// `K * F`: the length of the weight gradient these rows index.
    pub(crate) limit: usize,
    /// `F`.
    pub(crate) features: usize,
    /// `[N, ROUTE_SLOTS]`.
    pub(crate) values: Vec<f32>,
}

impl RouteTables {
    /// The tables of `inputs` (`[N, S]`, `S <= ROUTE_SLOTS`) for `K` weight rows of `F`
    /// features (`K * F` indexable by `i32`), or the error of a buffer that cannot be allocated.
    pub(crate) fn new(inputs: &[Input], s: usize, k: usize, f: usize) -> Result<Self, NnError> {
        assert!(s <= ROUTE_SLOTS && inputs.len().is_multiple_of(s.max(1)));
        assert!(k.checked_mul(f).is_some_and(|x| x <= i32::MAX as usize));
        let n = inputs.len() / s.max(1);
        let mut rows = filled("routing tables", &[n, ROUTE_SLOTS], 0i32)?;
        let mut values = filled("routing tables", &[n, ROUTE_SLOTS], 0.0f32)?;
        for (col, col_inputs) in inputs.chunks_exact(s).enumerate() {
            for (slot, &Input { row, value }) in col_inputs.iter().enumerate() {
                // A row outside the weights would route outside the gradient buffer.
                assert!((row as usize) < k);
                rows[col * ROUTE_SLOTS + slot] = (row as usize * f) as i32;
                values[col * ROUTE_SLOTS + slot] = value;
            }
        }
        Ok(Self {
            rows,
            values,
            limit: k * f,
            features: f,
        })
    }
}

/// Lanes of the vector input-gradient loop: a state slot's columns, padded.
pub(crate) const DX_LANES: usize = 8;

/// The lane masks of the vector input-gradient loop ([`Simd::dx_column`]): per slot, its
/// first `width` lanes.
pub(crate) fn dx_masks(widths: &[usize]) -> Vec<[i32; DX_LANES]> {
    widths
        .iter()
        .map(|&w| std::array::from_fn(|l| if l < w { -1 } else { 0 }))
        .collect()
}

/// The gradients of step `t` of one output ([`FactoredNet::backward_impl`]), a stage of the
/// pass.
pub(crate) struct BackwardStep<'a, 'g> {
    pub(crate) net: &'a FactoredNet<'a>,
    pub(crate) out: &'a mut Output<'g>,
    pub(crate) t: usize,
    pub(crate) inputs: &'a [Input],
    pub(crate) route: Option<&'a RouteTables>,
    pub(crate) dx_next: Option<&'a [f32]>,
    pub(crate) needs_dx: bool,
    pub(crate) d: &'a Dims,
}

impl Stage for BackwardStep<'_, '_> {
    type Output = Result<(), NnError>;

    #[inline(always)]
    fn run<I: Simd>(self, isa: I) -> Result<(), NnError> {
        let BackwardStep {
            net,
            out,
            t,
            inputs,
            route,
            dx_next,
            needs_dx,
            d,
        } = self;
        net.backward_impl(isa, out, t, inputs, route, dx_next, needs_dx, d)
    }
}

impl FactoredNet<'_> {
    /// The gradients of step `t` of output `out` (given the next step's input gradient), and
    /// with `needs_dx` this output's share of the gradient of step `t`'s inputs. `route` is
    /// step `t`'s [`RouteTables`] where `d.route512`.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn backward_impl<I: Simd>(
        &self,
        isa: I,
        out: &mut Output,
        t: usize,
        inputs: &[Input],
        route: Option<&RouteTables>,
        dx_next: Option<&[f32]>,
        needs_dx: bool,
        d: &Dims,
    ) -> Result<(), NnError> {
        let (j, s, f, n, k) = (out.j, d.s, d.f, d.n, d.k);
        let acts = &out.steps[t];
        let last = self.layers.len() - 1;
        let out_dim = self.layers[last].outputs;
        let mut g = copied("output gradients", &acts.dout)?;
        if let Some(dx) = dx_next {
            // The gradient of the fed-back input, into this step's raw outputs.
            let start = self.features.slot_start[self.state_slot[j]];
            match self.variables[j] {
                Variable::Categorical { classes } => {
                    for col in 0..n {
                        let p = &acts.soft[col * classes..(col + 1) * classes];
                        let dxc = &dx[col * k + start..col * k + start + classes];
                        let dot: f32 = p.iter().zip(dxc).map(|(p, x)| p * x).sum();
                        for c in 0..classes {
                            g[col * out_dim + c] += p[c] * (dxc[c] - dot);
                        }
                    }
                }
                Variable::Continuous {
                    input_scale,
                    target_scale,
                    ..
                } => {
                    for col in 0..n {
                        g[col * out_dim] += dx[col * k + start] * target_scale / input_scale;
                    }
                }
            }
        }
        for l in (0..=last).rev() {
            let layer = &self.layers[l];
            let (o, i) = (layer.outputs, layer.inputs);
            if l < last {
                for (g, &a) in g.iter_mut().zip(&acts.layers[l]) {
                    if a <= 0.0 {
                        *g = 0.0;
                    }
                }
            }
            let input = if l == 0 {
                &acts.pooled
            } else {
                &acts.layers[l - 1]
            };
            let (gw, gb) = &mut out.layers[l];
            // dW [o, i] += g^T [o, N] . input [N, i].
            gemm(isa, o, n, i, &g, (1, o), input, i, 1.0, gw);
            for row in g.chunks(o) {
                for (b, &v) in gb.iter_mut().zip(row) {
                    *b += v;
                }
            }
            let wj = &layer.w[j * o * i..(j + 1) * o * i];
            // d input [N, i] = g [N, o] . W_j [o, i].
            g = gemm_new(isa, "layer gradients", n, o, i, &g, (o, 1), wj, i)?;
        }
        // `g` is d loss / d pooled [N, F]: route it to the arg-max slot's bias and weight row,
        // and (for fed-back steps) to the slot's input through its weight rows.
        let w = self.features.w;
        let vector_dx = I::VECTOR && !d.dx_width.is_empty();
        if needs_dx {
            // The vector loop stores every state column of every row (the action's columns
            // are never read), so only the scalar loop, which adds, needs zeros.
            if !vector_dx {
                out.dx.clear();
            }
            resized(&mut out.dx, "input gradients", &[n, k], 0.0)?;
            if vector_dx && out.wf.is_empty() {
                out.wf = self.transposed_state_rows(j, d)?;
            }
        }
        let (gw, gb, dx_all, wf) = (&mut out.gw, &mut out.gb, &mut out.dx, &out.wf);
        let mut lanes = vec![0.0f32; if vector_dx { s * DX_LANES } else { 0 }];
        let masks = if vector_dx {
            dx_masks(&d.dx_width)
        } else {
            Vec::new()
        };
        let routed = route.is_some_and(|tables| isa.route(&g, &acts.arg, tables, s, f, gw, gb));
        let dx_done = needs_dx && vector_dx && d.route512 && {
            let starts = &self.features.slot_start[..s];
            let masks = &d.dx_lane_masks;
            isa.dx_columns(&g, &acts.arg, f, wf, starts, masks, &mut lanes, dx_all)
        };
        if routed && (dx_done || !needs_dx) {
            return Ok(());
        }
        for col in 0..n {
            let (gr, ar) = (
                &g[col * f..(col + 1) * f],
                &acts.arg[col * f..(col + 1) * f],
            );
            let col_inputs = &inputs[col * s..(col + 1) * s];
            if !routed {
                for e in 0..f {
                    let slot = ar[e] as usize;
                    let Input { row, value } = col_inputs[slot];
                    let (bi, wi) = (slot * f + e, row as usize * f + e);
                    assert!(bi < gb.len() && wi < gw.len());
                    // SAFETY: both indices were checked by the assert just above.
                    unsafe {
                        *gb.get_unchecked_mut(bi) += gr[e];
                        *gw.get_unchecked_mut(wi) += gr[e] * value;
                    }
                }
            }
            if !needs_dx || dx_done {
                continue;
            }
            let dx = &mut dx_all[col * k..(col + 1) * k];
            let starts = &self.features.slot_start[..s];
            if vector_dx && isa.dx_column(gr, ar, wf, starts, &masks, &mut lanes, dx) {
                continue;
            }
            let wj = &w[j * k * f..(j + 1) * k * f];
            for e in 0..f {
                let slot = ar[e] as usize;
                if slot == d.action_slot {
                    continue;
                }
                let (c0, c1) = (
                    self.features.slot_start[slot],
                    self.features.slot_start[slot + 1],
                );
                for (c, dxc) in dx[c0..c1].iter_mut().enumerate() {
                    *dxc += gr[e] * wj[(c0 + c) * f + e];
                }
            }
        }
        Ok(())
    }

    /// `[F, K + DX_LANES]`: the transpose of output `j`'s feature weights (`[K, F]`), the rows
    /// of state slots only (the action's columns and the padding left 0).
    fn transposed_state_rows(&self, j: usize, d: &Dims) -> Result<Vec<f32>, NnError> {
        let (f, k) = (d.f, d.k);
        let kp = k + DX_LANES;
        let wj = &self.features.w[j * k * f..(j + 1) * k * f];
        let starts = self.features.slot_start;
        let mut t = filled("transposed feature weights", &[f, kp], 0.0f32)?;
        for slot in (0..d.s).filter(|&slot| slot != d.action_slot) {
            for row in starts[slot]..starts[slot + 1] {
                for (e, &v) in wj[row * f..(row + 1) * f].iter().enumerate() {
                    t[e * kp + row] = v;
                }
            }
        }
        Ok(t)
    }
}
