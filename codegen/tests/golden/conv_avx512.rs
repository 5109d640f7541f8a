
    /// The GEMM of this spec's convolutions with each of their depths fixed at compile time
    /// (avx512 microkernels, plain and grouped): constant trip counts in the tile's K loop.
    /// Depths: 1, 16, 32; any other keeps `g`.
    #[cfg(target_arch = "x86_64")]
    pub fn conv_gemm__avx512(k: usize, g: Gemm) -> Gemm {
        match k {
            1 => Gemm {
                kernel: micro::avx512::kernel_k::<1>,
                kernel_h: micro::avx512::kernel_hk::<1>,
                kernel_g: micro::avx512::kernel_gk::<1>,
                kernel_gh: micro::avx512::kernel_ghk::<1>,
                ..g
            },
            16 => Gemm {
                kernel: micro::avx512::kernel_k::<16>,
                kernel_h: micro::avx512::kernel_hk::<16>,
                kernel_g: micro::avx512::kernel_gk::<16>,
                kernel_gh: micro::avx512::kernel_ghk::<16>,
                ..g
            },
            32 => Gemm {
                kernel: micro::avx512::kernel_k::<32>,
                kernel_h: micro::avx512::kernel_hk::<32>,
                kernel_g: micro::avx512::kernel_gk::<32>,
                kernel_gh: micro::avx512::kernel_ghk::<32>,
                ..g
            },
            _ => g,
        }
    }
