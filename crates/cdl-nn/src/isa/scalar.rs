//! The portable set: no explicit vector loop, every stage runs its plain loops.

use super::Simd;

/// The token of the portable set (any CPU).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Scalar;

impl Simd for Scalar {
    const VECTOR: bool = false;
}
