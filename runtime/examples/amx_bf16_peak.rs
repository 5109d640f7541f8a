//! A measured try, not an engine path: the AMX-BF16 tile multiply's rate on one thread,
//! next to the f32 FMA peak `sam bench` measures. Four 16×16 f32 accumulator tiles, each
//! step loading two 16×32 bf16 A tiles and two B tiles from L1 (a 2×2 register block, as a
//! GEMM microkernel would) and issuing four `tdpbf16ps` (16·16·32 multiply-adds each).
//!
//! ```text
//! cargo run --release -p sam-runtime --example amx_bf16_peak
//! ```
//! Linux only (the tile data state is requested with `arch_prctl`); stable inline assembly.

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn main() {
    use std::arch::asm;
    use std::time::Instant;
    #[repr(C, align(64))]
    struct TileConfig([u8; 64]);

    if !is_x86_feature_detected!("avx512f") || !std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default().contains("amx_bf16") {
        println!("this CPU has no AMX-BF16");
        return;
    }
    // arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA): without it the first tile
    // instruction faults.
    let r: i64;
    // SAFETY: a plain syscall; it reads only its register arguments.
    unsafe { asm!("syscall", inlateout("rax") 158i64 => r, in("rdi") 0x1023i64, in("rsi") 18i64, lateout("rcx") _, lateout("r11") _) };
    if r != 0 {
        println!("the kernel refused the AMX tile state (arch_prctl returned {r})");
        return;
    }
    // Palette 1, eight tiles of 16 rows × 64 bytes.
    let mut cfg = TileConfig([0; 64]);
    cfg.0[0] = 1;
    for t in 0..8 {
        cfg.0[16 + 2 * t] = 64;
        cfg.0[48 + t] = 16;
    }
    let a = vec![0x3f80u16; 8 * 1024]; // bf16 1.0: 8 steps of two 1 KB tiles
    let b = vec![0x3f80u16; 8 * 1024];
    let mut c = vec![0f32; 16 * 16];
    let steps = 4_000_000u64;
    let t = Instant::now();
    // SAFETY: the tile state was granted above; every tile load reads 16 rows of 64 bytes
    // inside `a` / `b` (offsets below 8 KB + 1 KB), the store writes 16 × 64 bytes of `c`.
    unsafe {
        asm!("ldtilecfg [{}]", in(reg) cfg.0.as_ptr());
        asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3");
        for i in 0..steps {
            let o = (i % 7) as usize * 1024;
            asm!(
                "tileloadd tmm4, [{a} + {s}]",
                "tileloadd tmm5, [{a2} + {s}]",
                "tileloadd tmm6, [{b} + {s}]",
                "tileloadd tmm7, [{b2} + {s}]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                a = in(reg) a.as_ptr().add(o), a2 = in(reg) a.as_ptr().add(o + 512),
                b = in(reg) b.as_ptr().add(o), b2 = in(reg) b.as_ptr().add(o + 512), s = in(reg) 64usize,
            );
        }
        asm!("tilestored [{} + {}], tmm0", in(reg) c.as_mut_ptr(), in(reg) 64usize);
        asm!("tilerelease");
    }
    let dt = t.elapsed().as_secs_f64();
    let gflops = steps as f64 * 4.0 * (16 * 16 * 32 * 2) as f64 / dt * 1e-9;
    assert_eq!(c[0], (steps * 32) as f32, "tile result");
    let fma = sam_runtime::kernels::peak::fma_peak_gflops(sam_runtime::kernels::Isa::Avx512, 1, 300);
    println!("AMX tdpbf16ps, one thread: {gflops:.0} GFLOP/s (bf16 products, f32 sums); AVX-512 f32 FMA peak, one thread: {fma:.0} GFLOP/s");
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn main() {
    println!("AMX needs x86-64 Linux");
}
