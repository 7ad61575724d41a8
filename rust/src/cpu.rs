//! Which vector instructions this CPU runs: one place for the checks that guard the functions
//! compiled with `#[target_feature]`.

/// AVX2 and FMA, which the functions compiled with `enable = "avx2,fma"` use.
pub(crate) fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// AVX-512F and what rustc takes `enable = "avx512f"` to imply, AVX2, FMA and F16C, so that a
/// function compiled for AVX-512F may use any of them. A CPU with AVX-512F has them all, but a
/// hypervisor may hide any one.
pub(crate) fn has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("f16c")
            && has_avx2_fma()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}
