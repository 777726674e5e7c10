//! The instruction-set seam: the few inner loops that have explicit vector code, behind one
//! choice.
//!
//! [`Isa`] names an instruction set the kernels have paths for; [`Isa::detect`] is the best one
//! this CPU has (read once from [`cdl_parallel::cpu_features`]). The mathematics is written
//! once, in the stages of the other modules, generic over a [`Simd`] token: a zero-sized value
//! that only this module creates, and only on a CPU with its features, so holding one is the
//! proof that its loops may run. [`Isa::run`] compiles a [`Stage`] for AVX2 + FMA where the set has them
//! (the stage's plain loops then auto-vectorise to eight lanes; no multiply-add is ever fused,
//! so no bit changes) and hands it the token.
//!
//! Every [`Simd`] loop returns whether it did the work; where it did not (the scalar set, or a
//! shape it does not cover) the stage runs its own plain loop, which gives the same bits
//! (tested loop by loop).

use crate::backward::RouteTables;
use crate::pool::{RowInputs, RowOutputs};

#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
#[cfg(target_arch = "x86_64")]
mod registers;
mod scalar;

pub(crate) use scalar::Scalar;

/// An instruction set of the kernels, narrowest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Isa {
    /// Portable code only.
    Scalar,
    /// AVX2 and FMA: eight-lane pooling and input gradients.
    Avx2,
    /// AVX-512 F and VL on top of AVX2: sixteen-lane pooling, gathered and scattered gradient
    /// routing, the register-tiled products and Adam.
    Avx512,
}

impl Isa {
    /// The widest set this CPU has.
    pub fn detect() -> Isa {
        let cpu = cdl_parallel::cpu_features();
        match (cpu.avx2 && cpu.fma, cpu.avx512f && cpu.avx512vl) {
            (true, true) => Isa::Avx512,
            (true, false) => Isa::Avx2,
            (false, _) => Isa::Scalar,
        }
    }

    /// The name of the set: `"scalar"`, `"avx2"` or `"avx512"`.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Scalar => "scalar",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }

    /// Runs `stage` with this set's token, or the widest set the CPU has where that is
    /// narrower (so any value is safe to ask for).
    #[inline]
    pub(crate) fn run<S: Stage>(self, stage: S) -> S::Output {
        match self.min(Isa::detect()) {
            // SAFETY (both arms): `detect` found AVX2 and FMA (and for `Avx512` AVX-512 F and
            // VL) on this CPU, which the tokens and `with_avx2` need.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { with_avx2(stage, avx512::Avx512::new()) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { with_avx2(stage, avx2::Avx2::new()) },
            _ => stage.run(Scalar),
        }
    }
}

/// `stage` compiled for AVX2 + FMA.
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn with_avx2<S: Stage, I: Simd>(stage: S, isa: I) -> S::Output {
    stage.run(isa)
}

/// A piece of the computation written once over the [`Simd`] loops; implementations mark
/// `run` `#[inline(always)]`, so that [`Isa::run`] compiles it for the chosen set.
pub(crate) trait Stage {
    type Output;
    fn run<I: Simd>(self, isa: I) -> Self::Output;
}

/// The explicit vector loops of one instruction set (see the module docs); each returns
/// whether it did the work. The defaults do none: an instruction set implements the loops it
/// has.
pub(crate) trait Simd: Copy + Send + Sync {
    /// Whether the set has vector loops (every one below returns true then, bar `route`,
    /// `dx_columns`, `product` and `adam`, which need AVX-512): stages build the layouts those
    /// loops read only where it does.
    const VECTOR: bool;

    /// Pools the leading features of one row ([`crate::pool::pool_row`]) in vector registers;
    /// returns how many it pooled (a multiple of [`crate::pool::LANES`]).
    fn pool_vectors<const TOP2: bool>(
        self,
        inputs: &RowInputs<'_>,
        f: usize,
        out: &mut RowOutputs<'_>,
    ) -> usize {
        let _ = (inputs, f, out);
        0
    }

    /// Routes the pooled gradient of every column to its arg-max slots' bias and weight rows
    /// (the plain loop of [`crate::backward`]).
    #[allow(clippy::too_many_arguments)]
    fn route(
        self,
        g: &[f32],
        arg: &[i32],
        tables: &RouteTables,
        s: usize,
        f: usize,
        gw: &mut [f32],
        gb: &mut [f32],
    ) -> bool {
        let _ = (g, arg, tables, s, f, gw, gb);
        false
    }

    /// The input gradient of every column at once, with lane masks `masks[slot]` (the slot's
    /// first `width` bits).
    #[allow(clippy::too_many_arguments)]
    fn dx_columns(
        self,
        g: &[f32],
        arg: &[i32],
        f: usize,
        wf: &[f32],
        starts: &[usize],
        masks: &[u8],
        lanes: &mut [f32],
        dx: &mut [f32],
    ) -> bool {
        let _ = (g, arg, f, wf, starts, masks, lanes, dx);
        false
    }

    /// The input gradient of one column, with lane masks `masks[slot]` (`-1` in the slot's
    /// first `width` lanes).
    #[allow(clippy::too_many_arguments)]
    fn dx_column(
        self,
        gr: &[f32],
        ar: &[i32],
        wf: &[f32],
        starts: &[usize],
        masks: &[[i32; crate::backward::DX_LANES]],
        lanes: &mut [f32],
        dx: &mut [f32],
    ) -> bool {
        let _ = (gr, ar, wf, starts, masks, lanes, dx);
        false
    }

    /// The product of [`crate::gemm`] in its register-tiled form.
    ///
    /// # Safety
    /// `ops`' pointers must cover `m` rows of the shapes [`crate::gemm`] checks, and `ops.c`
    /// be valid for writes (and reads where it accumulates).
    unsafe fn product(self, m: usize, ops: crate::gemm::Operands) -> bool {
        let _ = (m, ops);
        false
    }

    /// One chunk of an Adam step ([`crate::adam`]) compiled for wide registers.
    fn adam(
        self,
        c: &crate::adam::Coefficients,
        p: &mut [f32],
        g: &[f32],
        m: &mut [f32],
        v: &mut [f32],
    ) -> bool {
        let _ = (c, p, g, m, v);
        false
    }
}

/// A test body run with the token of each set the CPU has ([`check_every_set`]).
#[cfg(test)]
pub(crate) trait Check {
    fn check<I: Simd>(&self, isa: I);
}

/// Runs `check` with every set this CPU has, narrowest first.
#[cfg(test)]
pub(crate) fn check_every_set(check: impl Check) {
    struct Each<'a, C>(&'a C);

    impl<C: Check> Stage for Each<'_, C> {
        type Output = ();
        fn run<I: Simd>(self, isa: I) {
            self.0.check(isa)
        }
    }

    for isa in [Isa::Scalar, Isa::Avx2, Isa::Avx512] {
        if isa <= Isa::detect() {
            isa.run(Each(&check));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Name;

    impl Stage for Name {
        type Output = &'static str;
        fn run<I: Simd>(self, isa: I) -> &'static str {
            std::any::type_name_of_val(&isa)
        }
    }

    #[test]
    fn a_set_the_cpu_lacks_runs_as_the_widest_it_has() {
        let best = Isa::detect();
        assert_eq!(Isa::Avx512.run(Name), best.run(Name));
        assert!(Isa::Scalar.run(Name).ends_with("Scalar"));
    }
}
