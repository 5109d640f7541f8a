//! Can the matcher fit a handful of training pairs? `sam train`'s matcher steps, repeated
//! on the same few synthetic pairs (drawn as training draws them) from the shipped
//! weights at a constant rate: the loss of each pass shows whether the model underfits for
//! want of capacity (the loss stalls) or of training (it keeps falling).
//! `cargo run --release -p sam-runtime --example fit_probe -- PHOTOS [PAIRS] [PASSES] [LR]`
use sam_runtime::train::synth::Photos;
use sam_runtime::train::{Config, Phase, Trainer};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let photos = Photos::load_dir(std::path::Path::new(args.get(1).expect("usage: fit_probe PHOTOS [PAIRS] [PASSES] [LR]"))).unwrap();
    let pairs: u64 = args.get(2).map_or(4, |s| s.parse().unwrap());
    let passes: usize = args.get(3).map_or(30, |s| s.parse().unwrap());
    let lr: f64 = args.get(4).map_or(3e-4, |s| s.parse().unwrap());
    let (spec, bytes) = sam_runtime::pipeline::default_model().expect("a build with the default model");
    let w = sam_runtime::weights::Weights::from_bytes(&spec, bytes).unwrap();
    let mut cfg = Config::new(Phase::Match);
    (cfg.width, cfg.height, cfg.lr, cfg.warmup, cfg.decay, cfg.lr_floor) = (320, 240, lr, 1, u64::MAX / 2, lr);
    cfg.seed = 0x5EED_0000;
    let mut t = Trainer::new(&spec, cfg, Some(&w)).unwrap();
    let set: Vec<_> = (0..pairs).map(|i| t.pair(&photos, 1_000_000 + i)).collect();
    for pass in 0..passes {
        let losses: Vec<f32> = set.iter().map(|p| t.step_on(p).unwrap()).collect();
        println!("pass {pass:>3}: mean loss {:.3} ({})", losses.iter().sum::<f32>() / pairs as f32, losses.iter().map(|l| format!("{l:.2}")).collect::<Vec<_>>().join(" "));
    }
}
