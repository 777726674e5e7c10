//! The masked max over slots of one (output, sample) row of features, shared by the
//! per-input linear kernels ([`crate::linear`]) and the fused network ([`crate::forward`]):
//! the running max, its arg-max slot and (for CMI) the second largest, feature by feature.

use crate::PerInputLinear;
use crate::isa::Simd;

/// Lanes of one AVX2 register of f32.
pub(crate) const LANES: usize = 8;

/// Where one allowed slot's feature row comes from, for one (output, sample).
#[derive(Clone, Copy)]
pub(crate) enum Source {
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
pub(crate) struct RowInputs<'a> {
    pub(crate) buf: &'a [f32],
    pub(crate) layer: &'a PerInputLinear<'a>,
    pub(crate) active: &'a [(i32, Source)],
}

/// Where one (output, sample)'s pooled row goes, `[F]` each (`second` only with `TOP2`).
pub(crate) struct RowOutputs<'a> {
    pub(crate) max: &'a mut [f32],
    pub(crate) arg: &'a mut [i32],
    pub(crate) second: &'a mut [f32],
}

/// Max (and with `TOP2` the second largest) over the allowed slots of features `c .. c + L`,
/// kept in registers. Ties keep the earlier slot; NaN never wins, so the arg-max then keeps the
/// first allowed slot.
#[inline(always)]
pub(crate) fn pool_chunk<const L: usize, const TOP2: bool>(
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

/// [`pool_chunk`] over all `f` features: the full registers of `isa` first
/// ([`Simd::pool_vectors`]), the rest in chunks of [`LANES`], then one by one.
#[inline(always)]
pub(crate) fn pool_row<I: Simd, const TOP2: bool>(
    isa: I,
    inputs: &RowInputs<'_>,
    f: usize,
    out: &mut RowOutputs<'_>,
) {
    let done = isa.pool_vectors::<TOP2>(inputs, f, out);
    let narrow = done + (f - done) / LANES * LANES;
    for c in (done..narrow).step_by(LANES) {
        pool_chunk::<LANES, TOP2>(inputs, c, out);
    }
    for c in narrow..f {
        pool_chunk::<1, TOP2>(inputs, c, out);
    }
}
