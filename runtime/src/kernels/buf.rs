//! `Buf<T>`: a growable buffer that starts on a 64-byte cache line.
//!
//! Why: glibc's malloc hands out 16-byte aligned blocks (a large block sits 16 bytes into
//! its page), so every 64-byte AVX-512 load or store of a panel or output row straddles
//! two cache lines. Packed weights, arenas and scratch live in `Buf`s, and the offsets
//! kernels take into them (panel strides, rows of 16-float multiples) keep the alignment.
//! On a 2-core Skylake-SP (2026-12-17, criterion, old and new benches alternating twice on
//! quiet minutes): sam's latent q/k linear 0.96-0.99 → 0.85 ms, input cross-attention
//! 210 → 188 ms, 3×3 stride-2 convolution 40.7-40.9 → 37.3-37.4 ms, Winograd 128 → 128
//! 53.2-53.7 → 46.7-47.5 ms.

use std::marker::PhantomData;

use super::elem::f16;

#[repr(C, align(64))]
#[derive(Clone, Copy)]
struct Line([u8; 64]);

/// Element types whose all-zero bytes are a valid value (their zero).
///
/// # Safety
/// Every bit pattern of `size_of::<T>()` zero bytes must be a valid `T`, `T`'s alignment
/// and size must divide 64, and `T` must have no padding or interior mutability.
pub unsafe trait Zeroed: Copy + 'static {}
// SAFETY: IEEE floats: all-zero bytes are 0.0, any bits are a valid value.
unsafe impl Zeroed for f32 {}
// SAFETY: any bits are a u32 (bf16 pairs).
unsafe impl Zeroed for u32 {}
// SAFETY: as f32.
unsafe impl Zeroed for f16 {}

/// A zero-initialised, cache-line aligned buffer of `len` values; it derefs to `[T]`.
pub struct Buf<T> {
    lines: Vec<Line>,
    len: usize,
    _t: PhantomData<T>,
}

impl<T> Buf<T> {
    /// An empty buffer (no allocation).
    pub const fn new() -> Self {
        Buf { lines: Vec::new(), len: 0, _t: PhantomData }
    }
}

impl<T: Zeroed> Buf<T> {
    const PER_LINE: usize = 64 / std::mem::size_of::<T>();

    /// `n` zeros.
    pub fn zeroed(n: usize) -> Self {
        let mut b = Buf::new();
        b.ensure(n);
        b
    }

    pub fn from_slice(v: &[T]) -> Self {
        let mut b = Buf::zeroed(v.len());
        b.copy_from_slice(v);
        b
    }

    /// Grows to at least `n` values (new ones zero); never shrinks, so a buffer sized for
    /// the largest input seen allocates nothing afterwards.
    pub fn ensure(&mut self, n: usize) {
        if n > self.len {
            self.lines.resize(n.div_ceil(Self::PER_LINE), Line([0; 64]));
            self.len = n;
        }
    }

    /// Values the allocation holds.
    pub fn capacity(&self) -> usize {
        self.lines.capacity() * Self::PER_LINE
    }
}

impl<T> Default for Buf<T> {
    fn default() -> Self {
        Buf::new()
    }
}

impl<T> Clone for Buf<T> {
    fn clone(&self) -> Self {
        Buf { lines: self.lines.clone(), len: self.len, _t: PhantomData }
    }
}

impl<T: Zeroed> std::ops::Deref for Buf<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        // SAFETY: `lines` holds at least `len` values' bytes (ensure), aligned for T (64 is
        // a multiple of T's alignment), initialised (zeros or written values), and any
        // bytes are a valid T (`Zeroed`).
        unsafe { std::slice::from_raw_parts(self.lines.as_ptr() as *const T, self.len) }
    }
}

impl<T: Zeroed> std::ops::DerefMut for Buf<T> {
    fn deref_mut(&mut self) -> &mut [T] {
        // SAFETY: as in `deref`, borrowed uniquely through `&mut self`.
        unsafe { std::slice::from_raw_parts_mut(self.lines.as_mut_ptr() as *mut T, self.len) }
    }
}

impl<T: Zeroed> FromIterator<T> for Buf<T> {
    fn from_iter<I: IntoIterator<Item = T>>(it: I) -> Self {
        let v: Vec<T> = it.into_iter().collect();
        Buf::from_slice(&v)
    }
}

impl<T> std::fmt::Debug for Buf<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Buf[{}]", self.len)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aligned_zeroed_and_grows_keeping_values() {
        let mut b: Buf<f32> = Buf::zeroed(5);
        assert_eq!(&b[..], &[0.0; 5]);
        assert_eq!(b.as_ptr() as usize % 64, 0);
        b[4] = 3.0;
        b.ensure(1000);
        assert_eq!(b.len(), 1000);
        assert_eq!((b[4], b[999]), (3.0, 0.0));
        assert_eq!(b.as_ptr() as usize % 64, 0);
        b.ensure(10);
        assert_eq!(b.len(), 1000, "never shrinks");
        let h: Buf<f16> = [f16::from_f32(1.5); 33].into_iter().collect();
        assert_eq!((h.len(), h[32].to_f32(), h.as_ptr() as usize % 64), (33, 1.5, 0));
        assert!(h.capacity() >= 33);
        assert!(Buf::<f32>::new().is_empty());
    }
}
