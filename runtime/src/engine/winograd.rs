//! Winograd F(4×4, 3×3) for 3×3 stride-1 convolutions: 36 GEMMs of `[tiles × Cin] ·
//! [Cin × Cout]` replace 144 multiply-adds per 4×4 output tile with 36 (4× fewer; F(2×2)
//! did 2.25×), tile block by tile block, so the transformed input never exists for the
//! whole image. Partial tiles at the right and bottom edges are clipped: any size runs.
//!
//! `V = Bᵀ d B` (input 6×6), `U = G g Gᵀ` (weights, once at load), `Y = Aᵀ (U ⊙ V) A`.
//! `U` is 36 `Cin × Cout` matrices (2.4 MB at 128 → 128, past one core's L2): each task
//! streams it once per task of up to `TILES` tiles, 16 FLOPs per byte ([`tiles_per_task`]).

use super::threads::{PerThread, SyncPtr, Threads};
use crate::kernels::{pack_b, packed_len, Buf, Elem, Kernels, Panels};
pub use crate::kernels::winograd::{plane, P, T, TILES};


/// Tiles per task: the most that are a whole number of the microkernel's `mr`-row tiles
/// (a partial row tile costs a full one) and whose transformed inputs and products
/// (`36 × tiles × (cin + cout)` floats) fit one core's L2, at most [`TILES`] (the scratch's
/// planes), at least one row tile. On the AMD EPYC (Zen 2, 512 KiB L2, `mr` 6) 12 tiles at
/// 128 → 128 ran 80-90 ms against 89-108 ms for 32 (criterion, two alternating rounds).
pub fn tiles_per_task(mr: usize, cin: usize, cout: usize, l2: usize) -> usize {
    let fit = l2 / (P * (cin + cout) * std::mem::size_of::<f32>());
    (fit.min(TILES) / mr * mr).max(mr.min(TILES))
}

/// One core's L2 in bytes (Linux sysfs; 512 KiB, the smallest of this project's machines,
/// where it cannot be read). Read once.
pub fn l2_bytes() -> usize {
    static L2: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *L2.get_or_init(|| {
        let read = |i: usize, f: &str| std::fs::read_to_string(format!("/sys/devices/system/cpu/cpu0/cache/index{i}/{f}")).ok();
        (0..8).filter(|&i| read(i, "level").is_some_and(|l| l.trim() == "2")).find_map(|i| read(i, "size").and_then(|s| cache_size(s.trim()))).unwrap_or(512 << 10)
    })
}

/// sysfs's cache size (`512K`, `2M`, or bytes).
fn cache_size(s: &str) -> Option<usize> {
    let (n, unit) = match (s.strip_suffix('K'), s.strip_suffix('M')) {
        (Some(n), _) => (n, 1 << 10),
        (_, Some(n)) => (n, 1 << 20),
        _ => (s, 1),
    };
    n.parse::<usize>().ok().map(|n| n * unit)
}

#[derive(Debug, Clone)]
pub struct Winograd<W = f32> {
    /// 36 packed `[cin × cout]` matrices `U_ξ`.
    packed: Buf<W>,
    plen: usize,
    cin: usize,
    cout: usize,
    nr: usize,
    /// A zero channel vector for the padding (allocated once, not per call).
    zeros: Vec<f32>,
}

impl<W: Elem> Winograd<W> {
    /// From folded weights `b[(ky·3 + kx)·cin + ci][co]`.
    pub fn new(b: &[f32], cin: usize, cout: usize, nr: usize) -> Self {
        const G: [[f64; 3]; 6] = [
            [1.0 / 4.0, 0.0, 0.0],
            [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
            [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
            [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
            [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
            [0.0, 0.0, 1.0],
        ];
        let mut u = vec![0f32; P * cin * cout];
        for ci in 0..cin {
            for co in 0..cout {
                let g = |ky: usize, kx: usize| b[((ky * 3 + kx) * cin + ci) * cout + co] as f64;
                for i in 0..6 {
                    for j in 0..6 {
                        let mut s = 0f64;
                        for ky in 0..3 {
                            for kx in 0..3 {
                                s += G[i][ky] * g(ky, kx) * G[j][kx];
                            }
                        }
                        u[((i * 6 + j) * cin + ci) * cout + co] = s as f32;
                    }
                }
            }
        }
        let plen = packed_len(cin, cout, nr);
        let mut packed = vec![0f32; P * plen];
        for xi in 0..P {
            pack_b(&mut packed[xi * plen..(xi + 1) * plen], &u[xi * cin * cout..], cin, cout, cout, nr);
        }
        Winograd { packed: packed.iter().map(|&v| W::from_f32(v)).collect(), plen, cin, cout, nr, zeros: vec![0.0; cin] }
    }

    /// Bytes of the packed weights.
    pub fn bytes(&self) -> usize {
        self.packed.len() * std::mem::size_of::<W>()
    }

    /// Scratch floats per task: transformed inputs and products, widened input rows, one
    /// output tile and a residual row.
    pub fn scratch(&self) -> usize {
        P * (plane(self.cin) + plane(self.cout)) + 2 * P * self.cin + (T * T + T) * self.cout
    }

    /// `y = act(conv(x) + bias (+ residual))`, NHWC.
    #[allow(clippy::too_many_arguments)]
    pub fn run<X: Elem, Y: Elem>(
        &self,
        kern: &Kernels,
        th: &Threads,
        x: &[X],
        h: usize,
        w: usize,
        bias: &[f32],
        y: &mut [Y],
        residual: Option<&[Y]>,
        relu: bool,
        scratch: &PerThread<Buf<f32>>,
    ) {
        let (cin, cout) = (self.cin, self.cout);
        let (th_, tw) = (h.div_ceil(T), w.div_ceil(T));
        let tiles = th_ * tw;
        let yp = SyncPtr::new(y);
        let zeros = &self.zeros;
        let gemm = (kern.conv_gemm)(cin, kern.gemm);
        let per = tiles_per_task(kern.gemm.mr, cin, cout, l2_bytes());
        th.run(tiles.div_ceil(per), &|task, slot| {
            let (t0, t1) = (task * per, ((task + 1) * per).min(tiles));
            let p = t1 - t0;
            // SAFETY: one task per slot at a time.
            let buf = unsafe { scratch.get(slot) };
            let (v, rest) = buf.split_at_mut(P * plane(cin));
            let (m, rest) = rest.split_at_mut(P * plane(cout));
            let (rows, obuf) = rest.split_at_mut(2 * P * cin);
            (X::wino_input(kern))(kern, x, h, w, cin, tw, t0, t1, zeros, rows, v);
            for xi in 0..P {
                let panels = Panels::new(&self.packed[xi * self.plen..(xi + 1) * self.plen], cin, cout, self.nr);
                gemm.run(p, &v[xi * plane(cin)..], cin, panels, &mut m[xi * plane(cout)..], cout, false);
            }
            // SAFETY: tiles t0..t1 (their output pixels) belong to this task only.
            unsafe { (Y::wino_output(kern))(kern, m, cout, h, w, tw, t0, t1, bias, residual, relu, yp, obuf) };
        });
    }
}

#[cfg(test)]
mod tests {
    use super::{cache_size, l2_bytes, tiles_per_task};

    #[test]
    fn tiles_per_task_fit_l2_in_whole_row_tiles() {
        // 512 KiB / (36 · 256 · 4 B) = 14.2 tiles at 128 → 128: two 6-row tiles.
        assert_eq!(tiles_per_task(6, 128, 128, 512 << 10), 12);
        // 512 KiB / (36 · 192 · 4 B) = 18.96.
        assert_eq!(tiles_per_task(6, 64, 128, 512 << 10), 18);
        // 56 fit; capped at the scratch's 32, then whole 6- or 12-row tiles.
        assert_eq!(tiles_per_task(6, 32, 32, 512 << 10), 30);
        assert_eq!(tiles_per_task(12, 128, 128, 2 << 20), 24);
        // A cache too small for one row tile still runs one.
        assert_eq!(tiles_per_task(6, 128, 128, 64 << 10), 6);
    }

    #[test]
    fn cache_sizes_parse_as_sysfs_writes_them() {
        assert_eq!(cache_size("512K"), Some(512 << 10));
        assert_eq!(cache_size("2M"), Some(2 << 20));
        assert_eq!(cache_size("1024"), Some(1024));
        assert_eq!(cache_size("big"), None);
        assert!(l2_bytes() >= 1 << 10);
    }
}
