//! The portable set: no explicit vector loop, every stage runs its plain loops.

use super::Simd;
use crate::adam::Coefficients;
use crate::backward::{DX_LANES, RouteTables};
use crate::gemm::Operands;
use crate::pool::{RowInputs, RowOutputs};

/// The token of the portable set (any CPU).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Scalar;

impl Simd for Scalar {
    const VECTOR: bool = false;

    #[inline(always)]
    fn pool_vectors<const TOP2: bool>(
        self,
        _: &RowInputs<'_>,
        _: usize,
        _: &mut RowOutputs<'_>,
    ) -> usize {
        0
    }

    #[inline(always)]
    fn route(
        self,
        _: &[f32],
        _: &[i32],
        _: &RouteTables,
        _: usize,
        _: usize,
        _: &mut [f32],
        _: &mut [f32],
    ) -> bool {
        false
    }

    #[inline(always)]
    fn dx_columns(
        self,
        _: &[f32],
        _: &[i32],
        _: usize,
        _: &[f32],
        _: &[usize],
        _: &[u8],
        _: &mut [f32],
        _: &mut [f32],
    ) -> bool {
        false
    }

    #[inline(always)]
    fn dx_column(
        self,
        _: &[f32],
        _: &[i32],
        _: &[f32],
        _: &[usize],
        _: &[[i32; DX_LANES]],
        _: &mut [f32],
        _: &mut [f32],
    ) -> bool {
        false
    }

    #[inline(always)]
    unsafe fn product(self, _: usize, _: Operands) -> bool {
        false
    }

    #[inline(always)]
    fn adam(
        self,
        _: &Coefficients,
        _: &mut [f32],
        _: &[f32],
        _: &mut [f32],
        _: &mut [f32],
    ) -> bool {
        false
    }
}
