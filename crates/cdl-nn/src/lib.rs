//! Fused CPU kernels for CDL's factored dynamics networks (Wang et al., ICML 2022, Sec. 3.3).
//!
//! * `linear`: per-input linear features and their masked element-wise max, with the max's
//!   gradient ([`PerInputLinear`]).
//! * `net`: the whole network (features, per-variable MLPs, heads) as one fused training pass
//!   and one CMI estimate (paper Eq. 2, 3): [`FactoredNet`], validated by `dims`, run by
//!   `update` as `forward` then `backward`, and `cmi`.
//! * `adam`: the Adam step over flat buffers ([`Adam`]).
//! * `isa`: the one seam where instruction sets (scalar, AVX2, AVX-512) differ; everything
//!   above it is written once.
//!
//! Work is split over samples or outputs so that every output element is written by one thread
//! in a fixed order: results are identical for any number of threads.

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
mod update;

pub use adam::{Adam, AdamBuffers};
pub use error::NnError;
pub use isa::Isa;
pub use linear::{Gradients, PerInputLinear, Top2};
pub use net::{Dense, FactoredNet, Segments, StepResult, Variable};
