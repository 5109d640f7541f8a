
    /// Online-softmax attention, 2 heads of 32; the score tile's depth is
    /// fixed to 32 at compile time (avx512 microkernel).
    #[cfg(target_arch = "x86_64")]
    pub fn attn_online_f32_d32__avx512(
        k: &Kernels,
        th: &Threads,
        q: &[f32],
        nq: usize,
        d: usize,
        heads: usize,
        kp: &[f32],
        vp: &[f32],
        nk: usize,
        out: &mut [f32],
        sc: &PerThread<AttnScratch>,
    ) {
        debug_assert_eq!((d, heads), (D_MODEL, HEADS));
        ops::attention_with(k, th, q, nq, D_MODEL, HEADS, kp, vp, nk, out, sc, Const::<HEAD_DIM>, micro::avx512::kernel_k::<HEAD_DIM>)
    }
