//! A measured try, not an engine path: AMX-BF16 (`tdpbf16ps`: bf16 products summed in
//! f32) on one thread. First the tile multiply's rate with its operands in L1 (a 2×2 block
//! of 16×16 accumulator tiles, two A and two B tile loads per step), next to the f32 FMA
//! peak `sam bench` measures; then a GEMM at the shape of sam's latent q/k projection
//! (1152 × 256 → 256) next to the engine's f32 GEMM on the same operands. The weights are
//! packed once into VNNI bf16 tiles; the activations are rounded to bf16 on every call
//! (counted in the time).
//!
//! ```text
//! cargo run --release -p sam-runtime --example amx_bf16
//! ```
//! Linux only (the tile data state is requested with `arch_prctl`); stable inline assembly.

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn main() {
    use sam_runtime::kernels::{pack_b, packed_len, Isa, Panels};
    use std::arch::asm;
    use std::time::Instant;
    #[repr(C, align(64))]
    struct TileConfig([u8; 64]);

    if !std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default().contains("amx_bf16") {
        println!("this CPU has no AMX-BF16");
        return;
    }
    let r: i64;
    // SAFETY: arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA), register arguments only.
    unsafe { asm!("syscall", inlateout("rax") 158i64 => r, in("rdi") 0x1023i64, in("rsi") 18i64, lateout("rcx") _, lateout("r11") _) };
    if r != 0 {
        println!("the kernel refused the AMX tile state (arch_prctl returned {r})");
        return;
    }
    let (m, k, n) = (1152usize, 256usize, 256usize);
    let mut rng = sam_runtime::weights::SplitMix::new(1);
    let a: Vec<f32> = (0..m * k).map(|_| rng.normal() as f32).collect();
    let b: Vec<f32> = (0..k * n).map(|_| rng.normal() as f32 * 0.06).collect();
    let bf = |v: f32| -> u16 {
        // Round to nearest even.
        let u = v.to_bits();
        ((u + 0x7fff + ((u >> 16) & 1)) >> 16) as u16
    };
    // B in VNNI tiles: per (16-column block, 32-deep block) a 16 × 64-byte tile whose row r
    // holds (b[2r][j], b[2r+1][j]) for its 16 columns j.
    let (nb, kb) = (n / 16, k / 32);
    let mut bt = vec![0u16; nb * kb * 512];
    for jb in 0..nb {
        for q in 0..kb {
            let t = &mut bt[(jb * kb + q) * 512..][..512];
            for r in 0..16 {
                for j in 0..16 {
                    t[r * 32 + 2 * j] = bf(b[(q * 32 + 2 * r) * n + jb * 16 + j]);
                    t[r * 32 + 2 * j + 1] = bf(b[(q * 32 + 2 * r + 1) * n + jb * 16 + j]);
                }
            }
        }
    }
    let mut a16 = vec![0u16; m * k];
    let mut c = vec![0f32; m * n];
    let mut cfg = TileConfig([0; 64]);
    cfg.0[0] = 1;
    for t in 0..8 {
        cfg.0[16 + 2 * t] = 64;
        cfg.0[48 + t] = 16;
    }
    // The tile multiply in L1: 7 steps of two 1 KB A and B tiles, cycled.
    let steps = 4_000_000u64;
    let t = Instant::now();
    // SAFETY: the tile state was granted; every load reads 16 rows of 64 bytes below 8 KB
    // into `a16` / `bt` (both longer), the store writes 16 × 64 bytes of `c`.
    unsafe {
        asm!("ldtilecfg [{}]", in(reg) cfg.0.as_ptr());
        asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3");
        for i in 0..steps {
            let o = (i % 7) as usize * 512;
            asm!(
                "tileloadd tmm4, [{a} + {s}]",
                "tileloadd tmm5, [{a2} + {s}]",
                "tileloadd tmm6, [{b} + {s}]",
                "tileloadd tmm7, [{b2} + {s}]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                a = in(reg) a16.as_ptr().add(o), a2 = in(reg) a16.as_ptr().add(o + 512),
                b = in(reg) bt.as_ptr().add(o), b2 = in(reg) bt.as_ptr().add(o + 512), s = in(reg) 64usize,
            );
        }
        asm!("tilestored [{} + {}], tmm0", in(reg) c.as_mut_ptr(), in(reg) 64usize);
        asm!("tilerelease");
    }
    let peak = steps as f64 * 4.0 * (16 * 16 * 32 * 2) as f64 / t.elapsed().as_secs_f64() * 1e-9;
    let fma = sam_runtime::kernels::peak::fma_peak_gflops(Isa::Avx512, 1, 300);
    println!("AMX tdpbf16ps in L1, one thread: {peak:.0} GFLOP/s; AVX-512 f32 FMA peak, one thread: {fma:.0} GFLOP/s");

    let amx = |a16: &mut [u16], c: &mut [f32]| {
        for (d, &v) in a16.iter_mut().zip(&a) {
            *d = bf(v);
        }
        // SAFETY: the tile state was granted; A tiles read 16 rows of 64 bytes at stride
        // 2k inside a16, B tiles 1 KB inside bt, C tiles write 16 rows of 64 bytes at
        // stride 4n inside c (m, n multiples of 32, k of 32).
        unsafe {
            asm!("ldtilecfg [{}]", in(reg) cfg.0.as_ptr());
            for i0 in (0..m).step_by(32) {
                for j0 in (0..n).step_by(32) {
                    asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3");
                    for q in 0..kb {
                        let pa = a16.as_ptr().add(i0 * k + q * 32);
                        let pb = bt.as_ptr().add(((j0 / 16) * kb + q) * 512);
                        asm!(
                            "tileloadd tmm4, [{a} + {sa}]",
                            "tileloadd tmm5, [{a2} + {sa}]",
                            "tileloadd tmm6, [{b} + {sb}]",
                            "tileloadd tmm7, [{b2} + {sb}]",
                            "tdpbf16ps tmm0, tmm4, tmm6",
                            "tdpbf16ps tmm1, tmm4, tmm7",
                            "tdpbf16ps tmm2, tmm5, tmm6",
                            "tdpbf16ps tmm3, tmm5, tmm7",
                            a = in(reg) pa, a2 = in(reg) pa.add(16 * k), sa = in(reg) 2 * k,
                            b = in(reg) pb, b2 = in(reg) pb.add(kb * 512), sb = in(reg) 64usize,
                        );
                    }
                    let pc = c.as_mut_ptr().add(i0 * n + j0);
                    asm!(
                        "tilestored [{c} + {s}], tmm0",
                        "tilestored [{c1} + {s}], tmm1",
                        "tilestored [{c2} + {s}], tmm2",
                        "tilestored [{c3} + {s}], tmm3",
                        c = in(reg) pc, c1 = in(reg) pc.add(16), c2 = in(reg) pc.add(16 * n), c3 = in(reg) pc.add(16 * n + 16), s = in(reg) 4 * n,
                    );
                }
            }
            asm!("tilerelease");
        }
    };
    // The engine's f32 GEMM (one thread: Gemm::run is single-threaded).
    let g = Isa::detect().kernels().unwrap().gemm;
    let mut p = vec![0f32; packed_len(k, n, g.nr)];
    pack_b(&mut p, &b, k, n, n, g.nr);
    let mut cf = vec![0f32; m * n];
    let flops = (2 * m * n * k) as f64;
    let time = |f: &mut dyn FnMut()| {
        f();
        let mut best = f64::MAX;
        for _ in 0..7 {
            let t = Instant::now();
            for _ in 0..20 {
                f();
            }
            best = best.min(t.elapsed().as_secs_f64() / 20.0);
        }
        flops / best * 1e-9
    };
    let amx_rate = time(&mut || amx(&mut a16, &mut c));
    let f32_rate = time(&mut || g.run(m, &a, k, Panels::new(&p, k, n, g.nr), &mut cf, n, false));
    let worst = c.iter().zip(&cf).map(|(x, y)| (x - y).abs() / (1.0 + y.abs())).fold(0f32, f32::max);
    println!("{m}x{k}->{n}, one thread, best of 7: AMX bf16 {amx_rate:.0} GFLOP/s (A rounded to bf16 each call), f32 GEMM {f32_rate:.0} GFLOP/s; worst |bf16 - f32| / (1 + |f32|) = {worst:.1e}");
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn main() {
    println!("AMX needs x86-64 Linux");
}
