//! Storage element types of the engine's variants: `f32`, and IEEE half (`f16`, cargo
//! feature `f16`). Only what buffers hold changes: every kernel loads half values into f32
//! registers, accumulates, normalises and takes softmaxes in f32, and rounds to half
//! (nearest even) only when it stores. This CPU has no AVX512-FP16 arithmetic, so half is
//! a storage format here: half the bytes of weights and activations to move and keep.
#![allow(non_snake_case)]

use super::gemm::Gemm;
use super::winograd::{InputFn, OutputFn};
use super::Kernels;

pub use half::f16;

/// A storage element. `f32`'s conversions are the identity and cost nothing.
pub trait Elem: super::buf::Zeroed + Default + Send + Sync + PartialEq + std::fmt::Debug + 'static {
    /// `f32` or `f16`: kernel and variant names.
    const DTYPE: &'static str;
    const IS_F32: bool;
    /// Scalar conversions (weight packing at load time, the scalar oracle).
    fn from_f32(v: f32) -> Self;
    fn to_f32(self) -> f32;
    /// The buffer itself when it holds f32 already.
    fn as_f32(s: &[Self]) -> Option<&[f32]>;
    fn as_f32_mut(s: &mut [Self]) -> Option<&mut [f32]>;
    /// `dst[i] = src[i]` widened.
    #[inline(always)]
    fn load(k: &Kernels, src: &[Self], dst: &mut [f32]) {
        Self::widen(&k.gemm, src, dst)
    }
    /// `dst[i] = src[i]` rounded to nearest even.
    fn store(k: &Kernels, src: &[f32], dst: &mut [Self]);
    /// One GEMM microkernel call on a packed panel of this type.
    ///
    /// # Safety
    /// As [`super::micro::scalar::kernel`].
    #[allow(clippy::too_many_arguments)]
    unsafe fn micro(g: &Gemm, k: usize, a: *const f32, lda: usize, p: *const Self, c: *mut f32, ldc: usize, rows: usize, cols: usize, acc: bool);
    /// The grouped tile on a panel of this type.
    ///
    /// # Safety
    /// As [`super::micro::scalar::kernel_g`].
    #[allow(clippy::too_many_arguments)]
    unsafe fn micro_g(g: &Gemm, groups: usize, k: usize, a: *const f32, lda: usize, gstride: usize, p: *const Self, c: *mut f32, ldc: usize, rows: usize, cols: usize, acc: bool);
    /// `dst = src` widened, with the GEMM's converter (the GEMM has no kernel table).
    fn widen(g: &Gemm, src: &[Self], dst: &mut [f32]);
    /// The Winograd transforms reading / writing this type.
    fn wino_input(k: &Kernels) -> InputFn<Self>;
    fn wino_output(k: &Kernels) -> OutputFn<Self>;
    /// The variants of this type compiled into the build (`runtime/build.rs`).
    fn compiled() -> &'static [crate::engine::Compiled<Self>];
}

impl Elem for f32 {
    const DTYPE: &'static str = "f32";
    const IS_F32: bool = true;
    #[inline(always)]
    fn from_f32(v: f32) -> Self {
        v
    }
    #[inline(always)]
    fn to_f32(self) -> f32 {
        self
    }
    #[inline(always)]
    fn as_f32(s: &[f32]) -> Option<&[f32]> {
        Some(s)
    }
    #[inline(always)]
    fn as_f32_mut(s: &mut [f32]) -> Option<&mut [f32]> {
        Some(s)
    }
    #[inline(always)]
    fn store(_: &Kernels, src: &[f32], dst: &mut [f32]) {
        dst.copy_from_slice(src)
    }
    #[inline(always)]
    unsafe fn micro(g: &Gemm, k: usize, a: *const f32, lda: usize, p: *const f32, c: *mut f32, ldc: usize, rows: usize, cols: usize, acc: bool) {
        (g.kernel)(k, a, lda, p, c, ldc, rows, cols, acc)
    }
    #[inline(always)]
    unsafe fn micro_g(g: &Gemm, groups: usize, k: usize, a: *const f32, lda: usize, gstride: usize, p: *const f32, c: *mut f32, ldc: usize, rows: usize, cols: usize, acc: bool) {
        (g.kernel_g)(groups, k, a, lda, gstride, p, c, ldc, rows, cols, acc)
    }
    #[inline(always)]
    fn widen(_: &Gemm, src: &[f32], dst: &mut [f32]) {
        dst.copy_from_slice(src)
    }
    fn wino_input(k: &Kernels) -> InputFn<f32> {
        k.wino_input
    }
    fn wino_output(k: &Kernels) -> OutputFn<f32> {
        k.wino_output
    }
    fn compiled() -> &'static [crate::engine::Compiled<f32>] {
        crate::engine::compiled::COMPILED_F32
    }
}

impl Elem for f16 {
    const DTYPE: &'static str = "f16";
    const IS_F32: bool = false;
    fn from_f32(v: f32) -> Self {
        f16::from_f32_const(v)
    }
    fn to_f32(self) -> f32 {
        self.to_f32_const()
    }
    #[inline(always)]
    fn as_f32(_: &[f16]) -> Option<&[f32]> {
        None
    }
    #[inline(always)]
    fn as_f32_mut(_: &mut [f16]) -> Option<&mut [f32]> {
        None
    }
    #[inline(always)]
    fn store(k: &Kernels, src: &[f32], dst: &mut [f16]) {
        (k.f2h)(src, dst)
    }
    #[inline(always)]
    unsafe fn micro(g: &Gemm, k: usize, a: *const f32, lda: usize, p: *const f16, c: *mut f32, ldc: usize, rows: usize, cols: usize, acc: bool) {
        (g.kernel_h)(k, a, lda, p, c, ldc, rows, cols, acc)
    }
    #[inline(always)]
    unsafe fn micro_g(g: &Gemm, groups: usize, k: usize, a: *const f32, lda: usize, gstride: usize, p: *const f16, c: *mut f32, ldc: usize, rows: usize, cols: usize, acc: bool) {
        (g.kernel_gh)(groups, k, a, lda, gstride, p, c, ldc, rows, cols, acc)
    }
    #[inline(always)]
    fn widen(g: &Gemm, src: &[f16], dst: &mut [f32]) {
        (g.h2f)(src, dst)
    }
    fn wino_input(k: &Kernels) -> InputFn<f16> {
        k.wino_input_h
    }
    fn wino_output(k: &Kernels) -> OutputFn<f16> {
        k.wino_output_h
    }
    fn compiled() -> &'static [crate::engine::Compiled<f16>] {
        crate::engine::compiled::COMPILED_F16
    }
}

/// `src` as f32: itself, or widened into the front of `buf`.
#[inline(always)]
pub fn read<'a, E: Elem>(k: &Kernels, src: &'a [E], buf: &'a mut [f32]) -> &'a [f32] {
    match E::as_f32(src) {
        Some(s) => s,
        None => {
            let b = &mut buf[..src.len()];
            E::load(k, src, b);
            b
        }
    }
}

/// The front of an f32 scratch region viewed as `n` elements of `T`: scratch is sized in
/// floats, and a half takes no more room or alignment than a float.
#[inline(always)]
pub fn view_as<T: Elem>(buf: &mut [f32], n: usize) -> &mut [T] {
    assert!(std::mem::size_of::<T>() <= 4 && std::mem::align_of::<T>() <= 4 && n * std::mem::size_of::<T>() <= buf.len() * 4, "scratch too small");
    // SAFETY: in bounds and aligned (asserted); f32 and f16 are plain data, any bits valid.
    unsafe { std::slice::from_raw_parts_mut(buf.as_mut_ptr() as *mut T, n) }
}

pub type H2F = fn(&[f16], &mut [f32]);
pub type F2H = fn(&[f32], &mut [f16]);

/// Scalar oracles: half's software conversions (round to nearest even).
pub fn h2f__scalar(src: &[f16], dst: &mut [f32]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d = s.to_f32_const();
    }
}

pub fn f2h__scalar(src: &[f32], dst: &mut [f16]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d = f16::from_f32_const(*s);
    }
}

#[cfg(target_arch = "x86_64")]
mod simd {
    use super::f16;
    use core::arch::x86_64::*;

    // Round to nearest even, the scalar oracle's rounding (F16C's immediate has 3 bits; the
    // AVX-512 form also suppresses exceptions).
    const RNE: i32 = _MM_FROUND_TO_NEAREST_INT;
    const RNE_SAE: i32 = _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC;

    #[target_feature(enable = "avx2,f16c")]
    unsafe fn h2f_avx2(src: &[f16], dst: &mut [f32]) {
        let n = src.len().min(dst.len());
        let mut i = 0;
        while i + 8 <= n {
            let h = _mm_loadu_si128(src.as_ptr().add(i) as *const __m128i);
            _mm256_storeu_ps(dst.as_mut_ptr().add(i), _mm256_cvtph_ps(h));
            i += 8;
        }
        super::h2f__scalar(&src[i..n], &mut dst[i..n]);
    }

    #[target_feature(enable = "avx2,f16c")]
    unsafe fn f2h_avx2(src: &[f32], dst: &mut [f16]) {
        let n = src.len().min(dst.len());
        let mut i = 0;
        while i + 8 <= n {
            let h = _mm256_cvtps_ph::<RNE>(_mm256_loadu_ps(src.as_ptr().add(i)));
            _mm_storeu_si128(dst.as_mut_ptr().add(i) as *mut __m128i, h);
            i += 8;
        }
        super::f2h__scalar(&src[i..n], &mut dst[i..n]);
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    unsafe fn h2f_avx512(src: &[f16], dst: &mut [f32]) {
        let n = src.len().min(dst.len());
        let (s, d) = (src.as_ptr() as *const i16, dst.as_mut_ptr());
        let mut i = 0;
        // Unmasked, two vectors a step; the tail masked.
        while i + 32 <= n {
            let a = _mm512_cvtph_ps(_mm256_loadu_si256(s.add(i) as *const __m256i));
            let b = _mm512_cvtph_ps(_mm256_loadu_si256(s.add(i + 16) as *const __m256i));
            _mm512_storeu_ps(d.add(i), a);
            _mm512_storeu_ps(d.add(i + 16), b);
            i += 32;
        }
        while i < n {
            let m: __mmask16 = if n - i >= 16 { 0xffff } else { ((1u32 << (n - i)) - 1) as u16 };
            _mm512_mask_storeu_ps(d.add(i), m, _mm512_cvtph_ps(_mm256_maskz_loadu_epi16(m, s.add(i))));
            i += 16;
        }
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    unsafe fn f2h_avx512(src: &[f32], dst: &mut [f16]) {
        let n = src.len().min(dst.len());
        let (s, d) = (src.as_ptr(), dst.as_mut_ptr() as *mut i16);
        let mut i = 0;
        while i + 32 <= n {
            let a = _mm512_cvtps_ph::<RNE_SAE>(_mm512_loadu_ps(s.add(i)));
            let b = _mm512_cvtps_ph::<RNE_SAE>(_mm512_loadu_ps(s.add(i + 16)));
            _mm256_storeu_si256(d.add(i) as *mut __m256i, a);
            _mm256_storeu_si256(d.add(i + 16) as *mut __m256i, b);
            i += 32;
        }
        while i < n {
            let m: __mmask16 = if n - i >= 16 { 0xffff } else { ((1u32 << (n - i)) - 1) as u16 };
            _mm256_mask_storeu_epi16(d.add(i), m, _mm512_cvtps_ph::<RNE_SAE>(_mm512_maskz_loadu_ps(m, s.add(i))));
            i += 16;
        }
    }

    pub fn h2f__avx2(src: &[f16], dst: &mut [f32]) {
        // SAFETY: only reachable through `Isa::kernels`, which checks the CPU.
        unsafe { h2f_avx2(src, dst) }
    }
    pub fn f2h__avx2(src: &[f32], dst: &mut [f16]) {
        // SAFETY: as above.
        unsafe { f2h_avx2(src, dst) }
    }
    pub fn h2f__avx512(src: &[f16], dst: &mut [f32]) {
        // SAFETY: as above.
        unsafe { h2f_avx512(src, dst) }
    }
    pub fn f2h__avx512(src: &[f32], dst: &mut [f16]) {
        // SAFETY: as above.
        unsafe { f2h_avx512(src, dst) }
    }
}

#[cfg(target_arch = "x86_64")]
pub use simd::{f2h__avx2, f2h__avx512, h2f__avx2, h2f__avx512};
