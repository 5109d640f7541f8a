//! Steady-state inference makes zero heap allocations: after the first call at a given
//! size, `encode` and `match_batch` allocate nothing, on any thread (a counting global
//! allocator sees every thread of this test binary).

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use sam_runtime::engine::{BatchMatches, EncodedImage, Engine, EngineOptions};
use sam_runtime::pipeline::{load_image, prepare, prepare_refinement};
use sam_runtime::weights;

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::SeqCst);
        System.alloc(l)
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        System.dealloc(p, l)
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::SeqCst);
        System.realloc(p, l, n)
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn no_allocation_after_the_first_call() {
    steady_state::<f32>(false);
    steady_state::<sam_runtime::kernels::f16>(false);
    // The bf16 products' rounded activations live in a fixed thread-local block.
    steady_state::<f32>(true);
    steady_state::<sam_runtime::kernels::f16>(true);
}

fn steady_state<E: sam_runtime::kernels::Elem>(bf16_products: bool) {
    let mut spec = common::tiny_spec(192);
    // Re-ranking several refinement candidates too (its maps and candidate lists).
    spec.refinement.candidates = 3;
    let w = weights::init(&spec, 2);
    let load = |rel: &str| {
        let img = load_image(common::data_dir().join(rel)).unwrap().crop_imm(100, 100, 320, 240);
        (prepare(&spec, &img, rel).unwrap(), prepare_refinement(&spec, &img, rel).unwrap().unwrap())
    };
    let ((s, sr), (t, tr)) = (load("homography/boat/1.png"), load("homography/boat/2.png"));
    let q: Vec<[usize; 2]> = (0..100).map(|i| [(i * 13) % s.width, (i * 7) % s.height]).collect();
    for threads in [1, 2] {
        let eng = Engine::<E>::new(&spec, &w, &EngineOptions { threads, bf16_products, ..Default::default() }).unwrap();
        let mut ws = eng.workspace();
        let (mut es, mut et) = (EncodedImage::default(), EncodedImage::default());
        let mut out = BatchMatches::default();
        let mut run = |es: &mut EncodedImage<E>, et: &mut EncodedImage<E>, out: &mut BatchMatches| {
            eng.encode(&s, &mut ws, es).unwrap();
            eng.encode(&t, &mut ws, et).unwrap();
            eng.match_batch(&mut ws, es, et, &q, out, None).unwrap();
            eng.match_batch(&mut ws, es, et, &q[..37], out, None).unwrap();
            // Refinement on finer inputs of its own (sam-tiny's longer_side).
            for (p, r, e) in [(&s, &sr, &mut *es), (&t, &tr, &mut *et)] {
                eng.encode_backbone(p, &mut ws, e).unwrap();
                eng.encode_refinement_from(Some(r), &mut ws, e).unwrap();
            }
            eng.match_batch(&mut ws, es, et, &q, out, None).unwrap();
        };
        run(&mut es, &mut et, &mut out);
        let first = out.clone();
        let before = ALLOCS.load(Ordering::SeqCst);
        run(&mut es, &mut et, &mut out);
        let during = ALLOCS.load(Ordering::SeqCst) - before;
        assert_eq!(during, 0, "{} (bf16 products {bf16_products}) {threads} threads: {during} allocations in steady state", E::DTYPE);
        assert_eq!(out, first, "same inputs, same matches");
    }
}
