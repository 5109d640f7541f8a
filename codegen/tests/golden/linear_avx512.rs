
    /// The GEMM of this spec's linear layers with each of their depths fixed at compile
    /// time (32, 64, 128; avx512 microkernels): constant trip counts in the tile's K loop.
    /// Any other depth keeps `g`.
    #[cfg(target_arch = "x86_64")]
    pub fn linear_gemm__avx512(k: usize, g: Gemm) -> Gemm {
        match k {
            32 => Gemm { kernel: micro::avx512::kernel_k::<32>, kernel_h: micro::avx512::kernel_hk::<32>, ..g },
            64 => Gemm { kernel: micro::avx512::kernel_k::<64>, kernel_h: micro::avx512::kernel_hk::<64>, ..g },
            128 => Gemm { kernel: micro::avx512::kernel_k::<128>, kernel_h: micro::avx512::kernel_hk::<128>, ..g },
            _ => g,
        }
    }
