//! Fused CPU kernels for CDL's factored dynamics networks (Wang et al., ICML 2022, Sec. 3.3).
//!
//! CDL predicts every state variable `s_j(t+1)` from per-input features `f_j^i(s_i(t))` and
//! `f_j^a(a(t))`, masked to `-inf` where an input is dropped, pooled by an element-wise max and
//! read by a per-variable MLP. The masks follow the project's graph convention: the causal graph
//! is a `(d, d + 1)` matrix, **row = effect, column = cause, last column = the action**, and a
//! mask `[N, J, S]` over `J = d` outputs and `S = d + 1` input slots is, per sample, such a
//! matrix (slot `d` is the action's).
//!
//! * [`PerInputLinear`]: per-input linear features and their masked element-wise max, with the
//!   max's gradient ([`Gradients`]) and all "drop one input" variants at once ([`Top2`]).
//! * [`FactoredNet`]: the whole network (features, per-variable MLPs of [`Dense`] layers, heads
//!   per [`Variable`]) as one fused training pass over [`Segments`] ([`StepResult`]) and one
//!   CMI estimate (paper Eq. 2, 3).
//! * [`Adam`]: the Adam step over flat buffers ([`AdamBuffers`]).
//! * [`Isa`]: the instruction set (scalar, AVX2, AVX-512) the kernels run on; everything above
//!   that one seam is written once.
//!
//! Work is split over samples or outputs so that every output element is written by one thread
//! in a fixed order: results are identical for any number of threads.
//!
//! # Example
//!
//! One output variable, two categorical inputs of two classes each (one-hot, `K = 4` columns),
//! a feature of width 1; the second sample masks input 1 out:
//!
//! ```
//! use cdl_nn::PerInputLinear;
//!
//! let layer = PerInputLinear {
//!     w: &[1.0, 2.0, 5.0, -1.0], // [J = 1, K = 4, F = 1]: a weight per one-hot column
//!     b: &[0.0, 0.0],            // [J, S = 2, F]: a bias per slot
//!     slot_start: &[0, 2, 4],    // slot s owns columns slot_start[s] .. slot_start[s + 1]
//!     outputs: 1,
//!     features: 1,
//! };
//! let x = [0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.0]; // [N = 2, K]: classes (1, 0), (1, 0)
//! let mask = [true, true, true, false]; // [N, J, S]
//! let (pooled, arg) = layer.forward(&x, 2, &mask)?;
//! assert_eq!(pooled, [5.0, 2.0]); // max(2, 5), then input 0 alone
//! assert_eq!(arg, [1, 0]); // the slot that won the max
//! # Ok::<(), cdl_nn::NnError>(())
//! ```

#![warn(missing_docs)]

mod adam;
mod backward;
mod cmi;
mod dims;
mod error;
mod forward;
mod gemm;
mod isa;
mod linear;
mod net;
mod pool;
mod scratch;
mod update;

pub use adam::{Adam, AdamBuffers};
pub use error::NnError;
pub use isa::Isa;
pub use linear::{Gradients, PerInputLinear, Top2};
pub use net::{Dense, FactoredNet, Segments, StepResult, Variable};
