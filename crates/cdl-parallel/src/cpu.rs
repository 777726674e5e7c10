//! The CPU's vector instruction sets, detected once per process.
//!
//! Every engine that has instruction-set specific kernels reads its choice from here, so the
//! detection (and its `cfg` for other architectures) lives in one place.

use std::sync::OnceLock;

/// The vector extensions of the CPU the engines have kernels for (all false off x86-64).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[non_exhaustive]
pub struct Features {
    /// AVX (256-bit float vectors).
    pub avx: bool,
    /// AVX2 (256-bit integer vectors, gathers).
    pub avx2: bool,
    /// Fused multiply-add.
    pub fma: bool,
    /// AVX-512 Foundation (512-bit vectors, mask registers).
    pub avx512f: bool,
    /// AVX-512 Vector Length extensions (the AVX-512 instructions on 128- and 256-bit vectors).
    pub avx512vl: bool,
}

/// The features of this CPU (detected on the first call).
pub fn features() -> Features {
    static FEATURES: OnceLock<Features> = OnceLock::new();
    *FEATURES.get_or_init(detect)
}

#[cfg(target_arch = "x86_64")]
fn detect() -> Features {
    Features {
        avx: std::arch::is_x86_feature_detected!("avx"),
        avx2: std::arch::is_x86_feature_detected!("avx2"),
        fma: std::arch::is_x86_feature_detected!("fma"),
        avx512f: std::arch::is_x86_feature_detected!("avx512f"),
        avx512vl: std::arch::is_x86_feature_detected!("avx512vl"),
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn detect() -> Features {
    Features::default()
}

#[cfg(test)]
mod tests {
    #[test]
    fn wider_sets_imply_the_narrower_ones() {
        let f = super::features();
        assert!(!f.avx2 || f.avx);
        assert!(!f.avx512vl || f.avx512f);
        assert_eq!(f, super::features());
    }
}
