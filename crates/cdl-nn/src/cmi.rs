//! Conditional mutual information of every (output, input) pair on held-out transitions
//! (paper Eq. 2), from one top-2 pooling pass of the fused network.

use cdl_parallel::Team;

use crate::dims::Dims;
use crate::error::NnError;
use crate::gemm::gemm;
use crate::isa::{Simd, Stage};
use crate::net::{FactoredNet, Input, Segments};
use crate::scratch::{filled, grow, reserved};

/// Output `j`'s row of the estimate ([`FactoredNet::cmi_impl`]), a stage of the pass.
struct CmiOutput<'a> {
    net: &'a FactoredNet<'a>,
    j: usize,
    inputs: &'a [Input],
    seg: &'a Segments<'a>,
    d: &'a Dims,
}

impl Stage for CmiOutput<'_> {
    type Output = Result<Vec<f64>, NnError>;

    #[inline(always)]
    fn run<I: Simd>(self, isa: I) -> Result<Vec<f64>, NnError> {
        self.net
            .cmi_impl(isa, self.j, self.inputs, self.seg, self.d)
    }
}

impl FactoredNet<'_> {
    /// CMI estimates on one batch of `B` transitions, `states [B, 2, d]` (`s`, `s'`) and
    /// `actions [B]`: `[J, S]` in slot order, the batch mean of
    /// `log p(s_j' | all inputs) - log p(s_j' | all inputs but slot s)` (paper Eq. 2).
    ///
    /// The max over all slots but `s` is the largest feature unless slot `s` holds it, then
    /// the second largest, so one top-2 pass pools all `S + 1` variants.
    pub fn cmi(&self, states: &[f32], actions: &[i32], batch: usize) -> Result<Vec<f64>, NnError> {
        let (j, s) = (self.features.outputs, self.features.slots());
        let mask = filled("mask", &[batch, j, s], true)?;
        let seg = Segments {
            batch,
            horizon: 1,
            variants: 1,
            states,
            actions,
            mask: &mask,
            gumbel: &[],
        };
        let d = self.dims(&seg)?;
        let mut inputs = self.initial_inputs(&seg, &d)?;
        self.set_actions(&mut inputs, &seg, &d, 0);
        let mut rows: Vec<(usize, Result<Vec<f64>, NnError>)> =
            (0..d.j).map(|j| (j, Ok(Vec::new()))).collect();
        Team::current().for_each_mut(&mut rows, |(j, row)| {
            *row = d.isa.run(CmiOutput {
                net: self,
                j: *j,
                inputs: &inputs,
                seg: &seg,
                d: &d,
            })
        });
        let mut estimates = Vec::with_capacity(d.j * d.s);
        for (_, row) in rows {
            estimates.extend(row?);
        }
        Ok(estimates)
    }

    /// Output `j`'s row `[S]` of [`Self::cmi`].
    #[inline(always)]
    fn cmi_impl<I: Simd>(
        &self,
        isa: I,
        j: usize,
        inputs: &[Input],
        seg: &Segments<'_>,
        d: &Dims,
    ) -> Result<Vec<f64>, NnError> {
        let (s, f, b) = (d.s, d.f, d.b);
        let table = self.one_hot_table(j, d)?;
        let all = vec![true; s];
        let top2 = self.pool::<I, true>(isa, j, &table, inputs, d, b, |_| &all)?;
        // The first layer is linear in the pooled features, and dropping a slot changes only
        // the features whose max it holds (to their second largest). So a dropped variant's
        // pre-activation is the full one's plus those changes times their weight columns: all
        // S + 1 variants of the first layer cost about two passes, and a slot that holds no
        // max gives the full model itself (its term is exactly 0) and needs no pass at all.
        let first = &self.layers[0];
        let o1 = first.outputs;
        let b1 = &first.b[j * o1..(j + 1) * o1];
        // Per layer `[inputs, outputs]`; the first layer's `[F, o1]` has its weight columns
        // contiguous.
        let wt = self.transposed_layers(j)?;
        let w1t = &wt[0];
        // Rows 0 .. B: the full variant; then one row per (column, slot holding a max).
        let mut z = filled("first-layer activations", &[b, o1], 0.0f32)?;
        gemm(isa, b, f, o1, &top2.max, (f, 1), w1t, o1, 0.0, &mut z);
        for row in z.chunks_mut(o1) {
            for (v, &bias) in row.iter_mut().zip(b1) {
                *v += bias;
            }
        }
        let mut pairs: Vec<(usize, usize)> = Vec::new();
        let mut row_of_slot = vec![usize::MAX; s];
        for col in 0..b {
            row_of_slot.fill(usize::MAX);
            let features = col * f..(col + 1) * f;
            let (arg, top, second) = (
                &top2.arg[features.clone()],
                &top2.max[features.clone()],
                &top2.second[features],
            );
            for e in 0..f {
                let slot = arg[e] as usize;
                if row_of_slot[slot] == usize::MAX {
                    row_of_slot[slot] = b + pairs.len();
                    grow(&mut pairs, "dropped variants", 1)?;
                    pairs.push((col, slot));
                    grow(&mut z, "first-layer activations", o1)?;
                    z.extend_from_within(col * o1..(col + 1) * o1);
                }
                let row = row_of_slot[slot];
                let delta = second[e] - top[e];
                for (v, &w) in z[row * o1..(row + 1) * o1]
                    .iter_mut()
                    .zip(&w1t[e * o1..(e + 1) * o1])
                {
                    *v += delta * w;
                }
            }
        }
        let rows = b + pairs.len();
        let last = self.layers.len() - 1;
        if last > 0 {
            for v in z.iter_mut() {
                *v = v.max(0.0);
            }
        }
        let raw = match last {
            0 => z,
            _ => self
                .mlp_layers(isa, j, 1, &wt, &z, rows)?
                .pop()
                .expect("validated: at least one layer"),
        };
        let out_dim = raw.len() / rows;
        let mut lp: Vec<f32> = reserved("log-likelihoods", &[rows])?;
        lp.extend((0..rows).map(|row| {
            let col = if row < b { row } else { pairs[row - b].0 };
            let target = seg.states[(col * 2 + 1) * d.j + j];
            self.head_log_prob(j, &raw[row * out_dim..(row + 1) * out_dim], target, None)
        }));
        let mut total = vec![0.0f64; s];
        for (&(col, slot), &rest) in pairs.iter().zip(&lp[b..]) {
            total[slot] += f64::from(lp[col]) - f64::from(rest);
        }
        Ok(total.into_iter().map(|t| t / b as f64).collect())
    }
}
