
    /// Online-softmax attention, 2 heads of 32, f16 storage; the
    /// score tile's depth is fixed to 32 at compile time (avx2 microkernels).
    /// Queries, key/value panels and output are each f32 or f16 (`SpecKernels`).
    #[cfg(target_arch = "x86_64")]
    pub fn attn_online_f16_d32__avx2<Q: Elem, P: Elem, O: Elem>(
        k: &Kernels,
        th: &Threads,
        q: &[Q],
        nq: usize,
        d: usize,
        heads: usize,
        kp: &[P],
        vp: &[P],
        nk: usize,
        out: &mut [O],
        sc: &PerThread<AttnScratch>,
    ) {
        debug_assert_eq!((d, heads), (D_MODEL, HEADS));
        let qk = Gemm { kernel: micro::avx2::kernel_k::<HEAD_DIM>, kernel_h: micro::avx2::kernel_hk::<HEAD_DIM>, ..k.gemm };
        ops::attention_with(k, th, q, nq, D_MODEL, HEADS, kp, vp, nk, out, sc, Const::<HEAD_DIM>, qk)
    }
