//! The shapes of one pass of the fused network, validated before anything is computed: every
//! argument that does not fit is reported by name ([`NnError`]).

use crate::backward::{DX_LANES, ROUTE_SLOTS};
use crate::error::{NnError, check};
use crate::isa::Isa;
#[cfg(doc)]
use crate::isa::Simd;
use crate::net::{FactoredNet, Segments, Variable};

/// Shapes of one update, validated.
pub(crate) struct Dims {
    /// The instruction set of the pass: the network's, or the CPU's widest where narrower.
    pub(crate) isa: Isa,
    pub(crate) j: usize,
    pub(crate) s: usize,
    pub(crate) k: usize,
    pub(crate) f: usize,
    pub(crate) b: usize,
    pub(crate) h: usize,
    pub(crate) v: usize,
    pub(crate) n: usize,
    pub(crate) c: usize,
    pub(crate) action_slot: usize,
    /// `[S]`: whether the slot's input is one-hot (a categorical variable or the action).
    pub(crate) one_hot: Vec<bool>,
    /// `[S]`: the slot's input-gradient width (its columns for a state slot, 0 for the action
    /// slot), where every state slot has at most [`DX_LANES`] columns; else empty, and the
    /// input gradients take the scalar loop.
    pub(crate) dx_width: Vec<usize>,
    /// Whether the pooled gradient is routed to the feature weights by [`Simd::route`] (and
    /// the input gradients, where `dx_width` is set, take [`Simd::dx_columns`]): the pass runs
    /// on AVX-512, every slot fits one 32-entry permute table (`S <= 32`), and `K * F`
    /// is indexable by `i32`.
    pub(crate) route512: bool,
    /// `[S]` with `route512`: [`Self::dx_width`] as mask-register bits (the slot's first
    /// `width` bits set), for [`Simd::dx_columns`]; else empty.
    pub(crate) dx_lane_masks: Vec<u8>,
}

impl FactoredNet<'_> {
    /// `Ok` where the network's parts fit together: slots, variables, layers and heads (its
    /// parameters' lengths included); else the first that does not, by name.
    pub fn check_layout(&self) -> Result<(), NnError> {
        self.layout().map(|_| ())
    }

    /// [`Self::check_layout`], and the action's slot and `C`, the most classes (at least 1).
    fn layout(&self) -> Result<(usize, usize), NnError> {
        let feat = &self.features;
        feat.validate()?;
        let (s, j, f) = (feat.slots(), feat.outputs, feat.features);
        let bad = |message: String| Err(NnError::Network { message });
        if self.state_slot.len() != j || self.variables.len() != j || s != j + 1 {
            return bad(format!(
                "{j} outputs need {j} state slots, {j} variables and {} slots, got {}, {} and {s}",
                j + 1,
                self.state_slot.len(),
                self.variables.len()
            ));
        }
        let mut taken = vec![false; s];
        for (i, (&slot, var)) in self.state_slot.iter().zip(self.variables).enumerate() {
            if slot >= s || taken[slot] {
                return bad(format!(
                    "state_slot must list distinct slots < {s}, got {:?}",
                    self.state_slot
                ));
            }
            taken[slot] = true;
            let width = feat.slot_start[slot + 1] - feat.slot_start[slot];
            if width != var.width() || width == 0 {
                return bad(format!(
                    "variable {i} needs {} input columns, its slot {slot} has {width}",
                    var.width()
                ));
            }
            if let Variable::Continuous { input_scale, .. } = *var
                && (input_scale == 0.0 || !input_scale.is_finite())
            {
                return bad(format!(
                    "variable {i}: input_scale must be finite and non-zero"
                ));
            }
        }
        let action_slot = taken.iter().position(|&t| !t).unwrap_or(0);
        if feat.slot_start[action_slot + 1] == feat.slot_start[action_slot] {
            return bad("the action slot has no columns".into());
        }
        let mut width = f;
        for (l, layer) in self.layers.iter().enumerate() {
            if layer.inputs != width {
                return bad(format!(
                    "layer {l} reads {} inputs, the previous gives {width}",
                    layer.inputs
                ));
            }
            let (o, i) = (layer.outputs, layer.inputs);
            check(
                "layer weight",
                format!("[J={j}, {o}, {i}]"),
                j * o * i,
                layer.w.len(),
            )?;
            check("layer bias", format!("[J={j}, {o}]"), j * o, layer.b.len())?;
            width = o;
        }
        let needed = self
            .variables
            .iter()
            .map(Variable::outputs)
            .max()
            .unwrap_or(0);
        if self.layers.is_empty() || width < needed {
            return bad(format!(
                "the last layer must give at least {needed} outputs, got {}",
                if self.layers.is_empty() { 0 } else { width }
            ));
        }
        let c = self
            .variables
            .iter()
            .map(|v| match *v {
                Variable::Categorical { classes } => classes,
                Variable::Continuous { .. } => 1,
            })
            .max()
            .unwrap_or(1);
        Ok((action_slot, c))
    }

    /// The shapes of a pass over `seg`, or the first argument that does not fit.
    pub(crate) fn dims(&self, seg: &Segments<'_>) -> Result<Dims, NnError> {
        let (action_slot, c) = self.layout()?;
        let feat = &self.features;
        let (k, s, j, f) = (feat.width(), feat.slots(), feat.outputs, feat.features);
        let bad = |message: String| Err(NnError::Network { message });
        let (b, h, v) = (seg.batch, seg.horizon, seg.variants);
        if h == 0 || b == 0 || v == 0 {
            return bad(format!(
                "batch, horizon and variants must be >= 1, got {b}, {h}, {v}"
            ));
        }
        // The inputs' sizes below, and the pass's buffers, are products of these.
        let fits = |factors: &[usize]| {
            factors
                .iter()
                .try_fold(1usize, |acc, &x| acc.checked_mul(x))
                .is_some()
        };
        if !fits(&[v, b, h.saturating_add(1), j, s, c.max(f).max(k)]) {
            return bad(format!(
                "batch {b}, horizon {h} and variants {v} are too large: the sizes of the \
                 inputs overflow"
            ));
        }
        let n = v * b;
        check(
            "states",
            format!("[B={b}, H+1={}, d={j}]", h + 1),
            b * (h + 1) * j,
            seg.states.len(),
        )?;
        check(
            "actions",
            format!("[B={b}, H={h}]"),
            b * h,
            seg.actions.len(),
        )?;
        check(
            "mask",
            format!("[N={n}, J={j}, S={s}]"),
            n * j * s,
            seg.mask.len(),
        )?;
        check(
            "gumbel",
            format!("[H-1={}, J={j}, C={c}, N={n}]", h - 1),
            (h - 1) * j * c * n,
            seg.gumbel.len(),
        )?;
        for (position, &value) in seg.states.iter().enumerate() {
            let ok = match self.variables[position % j] {
                Variable::Categorical { classes } => {
                    value >= 0.0 && value.fract() == 0.0 && (value as usize) < classes
                }
                Variable::Continuous { .. } => value.is_finite(),
            };
            if !ok {
                return Err(NnError::BadValue {
                    name: "states",
                    position,
                    value,
                });
            }
        }
        let actions = feat.slot_start[action_slot + 1] - feat.slot_start[action_slot];
        for (position, &value) in seg.actions.iter().enumerate() {
            if value < 0 || value as usize >= actions {
                return Err(NnError::OutOfRange {
                    name: "actions",
                    position,
                    value: value as i64,
                    limit: actions,
                });
            }
        }
        for (row, used) in seg.mask.chunks(s).enumerate() {
            if !used.iter().any(|&u| u) {
                return Err(NnError::NoActiveInput {
                    sample: row / j,
                    output: row % j,
                });
            }
        }
        let mut dx_width: Vec<usize> = (0..s)
            .map(|slot| feat.slot_start[slot + 1] - feat.slot_start[slot])
            .collect();
        dx_width[action_slot] = 0;
        if dx_width.iter().any(|&w| w > DX_LANES) {
            dx_width.clear();
        }
        let isa = self.isa.min(Isa::detect());
        let avx512 = isa == Isa::Avx512;
        #[cfg(test)]
        let avx512 = avx512 && !crate::net::tests::PORTABLE_ROUTING.with(|p| p.get());
        // Every slot has a column, so `K >= S` and `K * F` bounds the bias indices too.
        let route512 =
            avx512 && s <= ROUTE_SLOTS && k.checked_mul(f).is_some_and(|x| x <= i32::MAX as usize);
        let dx_lane_masks = match route512 {
            true => dx_width.iter().map(|&w| ((1u16 << w) - 1) as u8).collect(),
            false => Vec::new(),
        };
        Ok(Dims {
            isa,
            dx_width,
            route512,
            dx_lane_masks,
            j,
            s,
            k,
            f,
            b,
            h,
            v,
            n,
            c,
            action_slot,
            one_hot: (0..s)
                .map(
                    |slot| match self.state_slot.iter().position(|&x| x == slot) {
                        Some(i) => matches!(self.variables[i], Variable::Categorical { .. }),
                        None => true,
                    },
                )
                .collect(),
        })
    }
}
