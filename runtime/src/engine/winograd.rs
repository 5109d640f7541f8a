//! Winograd F(2×2, 3×3) for 3×3 stride-1 convolutions: 16 GEMMs of `[tiles × Cin] ·
//! [Cin × Cout]` replace 36 multiply-adds per 2×2 output tile with 16 (2.25× fewer),
//! tile block by tile block, so the transformed input never exists for the whole image.
//!
//! `V = Bᵀ d B` (input 4×4), `U = G g Gᵀ` (weights, once at load), `Y = Aᵀ (U ⊙ V) A`.

use super::threads::{PerThread, SyncPtr, Threads};
use crate::kernels::{pack_b, packed_len, Elem, Kernels, Panels};
pub use crate::kernels::winograd::TILES;


#[derive(Debug, Clone)]
pub struct Winograd<W = f32> {
    /// 16 packed `[cin × cout]` matrices `U_ξ`.
    packed: Vec<W>,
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
        const G: [[f32; 3]; 4] = [[1.0, 0.0, 0.0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0.0, 0.0, 1.0]];
        let mut u = vec![0f32; 16 * cin * cout];
        for ci in 0..cin {
            for co in 0..cout {
                let g = |ky: usize, kx: usize| b[((ky * 3 + kx) * cin + ci) * cout + co];
                for i in 0..4 {
                    for j in 0..4 {
                        let mut s = 0f32;
                        for ky in 0..3 {
                            for kx in 0..3 {
                                s += G[i][ky] * g(ky, kx) * G[j][kx];
                            }
                        }
                        u[((i * 4 + j) * cin + ci) * cout + co] = s;
                    }
                }
            }
        }
        let plen = packed_len(cin, cout, nr);
        let mut packed = vec![0f32; 16 * plen];
        for xi in 0..16 {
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
        16 * TILES * (self.cin + self.cout) + 32 * self.cin + 6 * self.cout
    }

    /// `y = act(conv(x) + bias (+ residual))`, NHWC, `h` and `w` even.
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
        scratch: &PerThread<Vec<f32>>,
    ) {
        let (cin, cout) = (self.cin, self.cout);
        let (th_, tw) = (h / 2, w / 2);
        let tiles = th_ * tw;
        let yp = SyncPtr::new(y);
        let zeros = &self.zeros;
        th.run(tiles.div_ceil(TILES), &|task, slot| {
            let (t0, t1) = (task * TILES, ((task + 1) * TILES).min(tiles));
            let p = t1 - t0;
            // SAFETY: one task per slot at a time.
            let buf = unsafe { scratch.get(slot) };
            let (v, rest) = buf.split_at_mut(16 * TILES * cin);
            let (m, rest) = rest.split_at_mut(16 * TILES * cout);
            let (rows, obuf) = rest.split_at_mut(32 * cin);
            (X::wino_input(kern))(kern, x, h, w, cin, tw, t0, t1, zeros, rows, v);
            for xi in 0..16 {
                let panels = Panels::new(&self.packed[xi * self.plen..(xi + 1) * self.plen], cin, cout, self.nr);
                kern.gemm.run(p, &v[xi * TILES * cin..], cin, panels, &mut m[xi * TILES * cout..], cout, false);
            }
            // SAFETY: tiles t0..t1 (their output pixels) belong to this task only.
            unsafe { (Y::wino_output(kern))(kern, m, cout, w, tw, t0, t1, bias, residual, relu, yp, obuf) };
        });
    }
}
