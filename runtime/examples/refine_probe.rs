//! The refinement on its own: each stride-8 grid query's window placed at its true coarse
//! cell (the ground truth's), so that only the window argmax is measured; the default
//! model, its FPN upsampling overridden with `--nearest` or `--bilinear`; `SEQ:self`
//! matches a pair's first image with itself.
//! `cargo run --release -p sam-runtime --example refine_probe -- ../shared/data/homography graf:self graf boat`
use candle_core::{Device, Tensor};
use sam_runtime::eval::{datasets::read_homography, geometry::apply};
use sam_runtime::pipeline::{default_model, load_image, prepare, Prepared};
use sam_runtime::reference::{self, Mode, Sam};
use sam_runtime::spec::TOKEN_STRIDE;
use sam_runtime::weights::Weights;

fn main() {
    use sam_runtime::spec::Upsample;
    let mut args: Vec<String> = std::env::args().collect();
    let (mut spec, bytes) = default_model().expect("default model");
    for (flag, mode) in [("--nearest", Upsample::Nearest), ("--bilinear", Upsample::Bilinear)] {
        if args.iter().any(|a| a == flag) {
            spec.refinement.fpn_upsample = mode;
        }
    }
    args.retain(|a| !a.starts_with("--"));
    let root = std::path::PathBuf::from(&args[1]);
    let w = Weights::from_bytes(&spec, bytes).unwrap();
    let sam = Sam::new(reference::var_builder(&w, &Device::Cpu).unwrap(), &spec).unwrap();
    let r = sam.refiner().unwrap();
    let tensor = |p: &Prepared| Tensor::from_slice(&p.data, (1, p.channels, p.height, p.width), &Device::Cpu).unwrap();
    for seq in &args[2..] {
        let (self_pair, seq) = match seq.strip_suffix(":self") { Some(s) => (true, s), None => (false, seq.as_str()) };
        let dir = root.join(seq);
        let find = |stem: &str| std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).find(|p| p.file_stem().unwrap() == stem).unwrap();
        let (i1, i2) = (load_image(find("1")).unwrap(), load_image(find("2")).unwrap());
        let i2 = if self_pair { i1.clone() } else { i2 };
        let h = if self_pair { [1., 0., 0., 0., 1., 0., 0., 0., 1.] } else { read_homography(&dir.join("H_1_2")).unwrap() };
        let (s, t) = (prepare(&spec, &i1, "s").unwrap(), prepare(&spec, &i2, "t").unwrap());
        let fs = r.features(&tensor(&s), Mode::Eval).unwrap();
        let ft = r.features(&tensor(&t), Mode::Eval).unwrap();
        let (mut q, mut gt, mut coarse) = (vec![], vec![], vec![]);
        for y in (0..s.height).step_by(8) {
            for x in (0..s.width).step_by(8) {
                let Some([u, v]) = apply(&h, [x as f64 * s.scale_x, y as f64 * s.scale_y]) else { continue };
                let (u, v) = (u / t.scale_x, v / t.scale_y);
                if !(u >= 0.0 && v >= 0.0 && u < t.width as f64 && v < t.height as f64) {
                    continue;
                }
                q.push([x, y]);
                gt.push([u, v]);
                coarse.push(reference::cell_centre(v as usize / TOKEN_STRIDE, u as usize / TOKEN_STRIDE));
            }
        }
        let mut hits = [0usize; 4];
        let (mut bx, mut by) = (0.0, 0.0);
        for (qc, gc) in q.chunks(256).zip(gt.chunks(256).zip(coarse.chunks(256))) {
            let (_, _, refined, _) = r.refine(&fs, &ft, qc, gc.1, spec.refinement.window).unwrap();
            for (p, g) in refined.iter().zip(gc.0) {
                let (dx, dy) = (p[0] as f64 - g[0], p[1] as f64 - g[1]);
                let e = (dx * dx + dy * dy).sqrt();
                for (k, t) in [0.75, 1.0, 2.0, 4.0].iter().enumerate() {
                    hits[k] += (e <= *t) as usize;
                }
                bx += dx;
                by += dy;
            }
        }
        let n = q.len() as f64;
        println!(
            "{seq}{}: {} queries, refined within 0.75/1/2/4 network px: {:.3} {:.3} {:.3} {:.3}; mean offset ({:+.2}, {:+.2})",
            if self_pair { " (self)" } else { "" },
            q.len(),
            hits[0] as f64 / n,
            hits[1] as f64 / n,
            hits[2] as f64 / n,
            hits[3] as f64 / n,
            bx / n,
            by / n
        );
    }
}
