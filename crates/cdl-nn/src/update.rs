//! One whole training update of the fused network: the forward rollout of every output
//! ([`crate::forward`]), step by step, then the backward pass ([`crate::backward`]) from the
//! last step to the first, with each output's state and gradients kept here in between.

use cdl_parallel::Team;

use crate::backward::{BackwardStep, RouteTables};
use crate::error::NnError;
use crate::forward::ForwardStep;
use crate::net::{FactoredNet, Input, Segments, StepResult};
use crate::scratch::{copied, filled, reserved};

/// The activations of one output at one step, kept for the backward pass.
pub(crate) struct Activations {
    /// `[N, F]` pooled features and `[N, F]` their arg-max slots.
    pub(crate) pooled: Vec<f32>,
    pub(crate) arg: Vec<i32>,
    /// Per layer `[N, width]`: after the ReLU for hidden layers, the raw outputs for the last.
    pub(crate) layers: Vec<Vec<f32>>,
    /// `[N, out]`: d loss / d raw outputs of this step's own loss term.
    pub(crate) dout: Vec<f32>,
    /// Categorical, fed back: `[N, classes]`, the relaxed sample `softmax(o + g)`.
    pub(crate) soft: Vec<f32>,
}

/// One output's rollout state and gradients (the gradients are this output's slices of the
/// [`StepResult`] buffers, so they need no copy at the end).
pub(crate) struct Output<'g> {
    pub(crate) j: usize,
    pub(crate) steps: Vec<Activations>,
    /// `[N]`: the input fed back for the next step.
    pub(crate) next: Vec<Input>,
    /// `[K, F]`: the feature of every one-hot input row (bias included); other rows unused.
    pub(crate) table: Vec<f32>,
    /// Per layer `[inputs, outputs]`: this output's weights, transposed.
    pub(crate) wt: Vec<Vec<f32>>,
    /// `[N, K]`: this output's share of d loss / d (inputs of the current step).
    pub(crate) dx: Vec<f32>,
    /// `[F, K + DX_LANES]`: this output's feature weights transposed, for the vector
    /// input-gradient loop (built at its first use in an update).
    pub(crate) wf: Vec<f32>,
    pub(crate) gw: &'g mut [f32],
    pub(crate) gb: &'g mut [f32],
    pub(crate) layers: Vec<(&'g mut [f32], &'g mut [f32])>,
    /// `[H, V]`.
    pub(crate) nll: Vec<f64>,
    /// The first error of this output's stages (a buffer that could not be allocated); the
    /// pass stops after the stage.
    pub(crate) failed: Option<NnError>,
}

impl Output<'_> {
    /// Records the error of a stage, if any.
    pub(crate) fn note(&mut self, result: Result<(), NnError>) {
        if let Err(err) = result {
            self.failed.get_or_insert(err);
        }
    }
}

/// The first error the outputs recorded in a stage, in output order.
fn first_failure(outputs: &mut [Output<'_>]) -> Result<(), NnError> {
    match outputs.iter_mut().find_map(|out| out.failed.take()) {
        Some(err) => Err(err),
        None => Ok(()),
    }
}

/// Buffers of `outputs * size` zeros for each of `sizes`, output `j`'s piece of every buffer
/// zeroed by one task on `team` (so both cores share the pass, and a piece is likely in the
/// cache of a thread that goes on to write it).
fn zeroed_per_output(
    team: &Team,
    outputs: usize,
    sizes: &[usize],
) -> Result<Vec<Vec<f32>>, NnError> {
    let buffers: Result<Vec<Vec<f32>>, NnError> = sizes
        .iter()
        .map(|&size| reserved("gradients", &[outputs, size]))
        .collect();
    let mut buffers = buffers?;
    let mut pieces: Vec<Vec<&mut [std::mem::MaybeUninit<f32>]>> = (0..outputs)
        .map(|_| Vec::with_capacity(sizes.len()))
        .collect();
    for (buffer, &size) in buffers.iter_mut().zip(sizes) {
        let spare = &mut buffer.spare_capacity_mut()[..outputs * size];
        for (list, piece) in pieces.iter_mut().zip(spare.chunks_mut(size.max(1))) {
            list.push(piece);
        }
    }
    team.for_each_mut(&mut pieces, |list| {
        for piece in list.iter_mut() {
            piece.fill(std::mem::MaybeUninit::new(0.0));
        }
    });
    drop(pieces);
    for (buffer, &size) in buffers.iter_mut().zip(sizes) {
        // SAFETY: the first `outputs * size` elements were all written just above.
        unsafe { buffer.set_len(outputs * size) };
    }
    Ok(buffers)
}

impl FactoredNet<'_> {
    /// The loss terms of one update and the gradient of their sum (see the module docs).
    pub fn loss_and_gradients(&self, seg: &Segments<'_>) -> Result<StepResult, NnError> {
        let d = self.dims(seg)?;
        let team = Team::current();
        let mut sizes = vec![d.k * d.f, d.s * d.f];
        for l in &self.layers {
            sizes.extend([l.outputs * l.inputs, l.outputs]);
        }
        let mut buffers = zeroed_per_output(team, d.j, &sizes)?.into_iter();
        let mut next = || buffers.next().expect("one buffer per size");
        let (features_w, features_b) = (next(), next());
        let layers = self.layers.iter().map(|_| (next(), next())).collect();
        let mut result = StepResult {
            nll: Vec::new(), // summed over the outputs at the end
            features_w,
            features_b,
            layers,
        };
        let mut layer_chunks: Vec<_> = result
            .layers
            .iter_mut()
            .zip(&self.layers)
            .map(|((w, b), l)| (w.chunks_mut(l.outputs * l.inputs), b.chunks_mut(l.outputs)))
            .collect();
        let mut outputs: Vec<Output> = reserved("outputs", &[d.j])?;
        for (j, (gw, gb)) in result
            .features_w
            .chunks_mut(d.k * d.f)
            .zip(result.features_b.chunks_mut(d.s * d.f))
            .enumerate()
        {
            outputs.push(Output {
                j,
                steps: reserved("activations", &[d.h])?,
                next: filled("fed-back inputs", &[d.n], Input::default())?,
                table: Vec::new(),
                wt: Vec::new(),
                dx: Vec::new(),
                wf: Vec::new(),
                gw,
                gb,
                layers: layer_chunks
                    .iter_mut()
                    .map(|(w, b)| {
                        (
                            w.next().expect("one chunk per output"),
                            b.next().expect("one chunk per output"),
                        )
                    })
                    .collect(),
                nll: filled("losses", &[d.h, d.v], 0.0)?,
                failed: None,
            });
        }
        // `[N, S]`: every slot's input, per step (the action's slot from the segments).
        let mut inputs = self.initial_inputs(seg, &d)?;
        let mut steps: Vec<Vec<Input>> = reserved("step inputs", &[d.h])?;
        let mut routes: Vec<Option<RouteTables>> = reserved("routing tables", &[d.h])?;
        for t in 0..d.h {
            self.set_actions(&mut inputs, seg, &d, t);
            team.for_each_mut(&mut outputs, |out| {
                let result = d.isa.run(ForwardStep {
                    net: self,
                    out,
                    t,
                    inputs: &inputs,
                    seg,
                    d: &d,
                });
                out.note(result);
            });
            first_failure(&mut outputs)?;
            steps.push(copied("step inputs", &inputs)?);
            routes.push(match d.route512 {
                true => Some(RouteTables::new(&inputs, d.s, d.k, d.f)?),
                false => None,
            });
            if t + 1 < d.h {
                for out in &outputs {
                    let slot = self.state_slot[out.j];
                    for (n, &next) in out.next.iter().enumerate() {
                        inputs[n * d.s + slot] = next;
                    }
                }
            }
        }
        let mut dx_next: Option<Vec<f32>> = None;
        for t in (0..d.h).rev() {
            let needs_dx = t > 0;
            team.for_each_mut(&mut outputs, |out| {
                let result = d.isa.run(BackwardStep {
                    net: self,
                    out,
                    t,
                    inputs: &steps[t],
                    route: routes[t].as_ref(),
                    dx_next: dx_next.as_deref(),
                    needs_dx,
                    d: &d,
                });
                out.note(result);
            });
            first_failure(&mut outputs)?;
            // The sum over outputs, of the state slots' columns only: nothing reads the
            // action's (they stay 0).
            let action = &self.features.slot_start[d.action_slot..d.action_slot + 2];
            let state_columns = [0..action[0], action[1]..d.k];
            // The previous step's buffer is freed before the next one is allocated.
            dx_next = None;
            if needs_dx {
                let mut dx = filled("input gradients", &[d.n, d.k], 0.0f32)?;
                team.for_each_chunk_mut(&mut dx, d.k, |n, row| {
                    for out in &outputs {
                        let share = &out.dx[n * d.k..(n + 1) * d.k];
                        for columns in state_columns.clone() {
                            for (a, &g) in row[columns.clone()].iter_mut().zip(&share[columns]) {
                                *a += g;
                            }
                        }
                    }
                });
                dx_next = Some(dx);
            }
        }
        let nll: Vec<f64> = (0..d.h * d.v)
            .map(|i| outputs.iter().map(|out| out.nll[i]).sum())
            .collect();
        drop(outputs);
        result.nll = nll;
        Ok(result)
    }
}
