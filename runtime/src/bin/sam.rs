//! The `sam` command line. Errors print one line and exit non-zero.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use sam_spec::Spec;

#[derive(Parser)]
#[command(name = "sam", version, about = "SAM: structured attention-based image matcher")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Model specs.
    Spec {
        #[command(subcommand)]
        command: SpecCommand,
    },
    /// Train with candle autograd on synthetic pairs from photographs.
    Train(TrainArgs),
}

#[derive(clap::Args)]
struct TrainArgs {
    /// `refine` (the refinement CNN + FPN, first) or `match` (the matcher).
    #[arg(long)]
    phase: String,
    /// A spec file or a shipped spec name.
    #[arg(long, default_value = "sam-tiny")]
    spec: String,
    /// Folder of training photographs (scripts/fetch-photos.sh); never evaluation data.
    #[arg(long)]
    photos: PathBuf,
    /// Output folder: checkpoint, weights, loss.csv, loss.png. An existing checkpoint of the
    /// same phase there is resumed.
    #[arg(long)]
    out: PathBuf,
    /// Train until this many steps in total.
    #[arg(long, default_value_t = 20_000)]
    steps: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Start from these weights; the match phase copies their refinement CNN into the
    /// backbone (the paper initialises the matcher's CNN from the trained refinement CNN).
    #[arg(long)]
    init: Option<PathBuf>,
    /// Training crop size, WxH.
    #[arg(long, default_value = "160x128")]
    size: String,
    /// Peak learning rate (default: 1e-3 refine, 3e-4 match).
    #[arg(long)]
    lr: Option<f64>,
    #[arg(long, default_value_t = 200)]
    checkpoint_every: u64,
}

#[derive(Subcommand)]
enum SpecCommand {
    /// Validate a spec and print its stages, token sizes and parameter count.
    Check {
        /// A spec file, or the name of a shipped spec (`sam`, `sam-tiny`).
        spec: String,
    },
}

fn load_spec(arg: &str) -> Result<Spec, String> {
    let path = PathBuf::from(arg);
    if path.exists() || arg.ends_with(".toml") {
        Spec::load(&path).map_err(|e| format!("{}: {e}", path.display()))
    } else {
        Spec::shipped(arg).map_err(|e| e.to_string())
    }
}

fn train(a: TrainArgs) -> Result<(), String> {
    use sam_runtime::train::{plot, synth::Photos, Config, Phase, Trainer};
    use sam_runtime::weights::Weights;
    use std::io::Write;
    let spec = load_spec(&a.spec)?;
    let phase = Phase::parse(&a.phase)?;
    let mut cfg = Config::new(phase);
    cfg.seed = a.seed;
    let (w, h) = a.size.split_once('x').ok_or("--size is WxH")?;
    let div = spec.input.divisible_by;
    cfg.width = w.parse().map_err(|_| "--size width is not a number")?;
    cfg.height = h.parse().map_err(|_| "--size height is not a number")?;
    if cfg.width % div != 0 || cfg.height % div != 0 {
        return Err(format!("--size sides must be multiples of {div}"));
    }
    cfg.queries = spec.latent.queries;
    if let Some(lr) = a.lr {
        cfg.lr = lr;
    }
    std::fs::create_dir_all(&a.out).map_err(|e| format!("{}: {e}", a.out.display()))?;
    let ckpt = a.out.join(format!("{}.ckpt.safetensors", phase.as_str()));
    let photos = Photos::load_dir(&a.photos)?;
    let mut tr = if ckpt.exists() {
        let t = Trainer::resume(&spec, cfg, &ckpt)?;
        eprintln!("resuming {} at step {}", ckpt.display(), t.step);
        t
    } else {
        let init = match &a.init {
            Some(p) => {
                let mut w = Weights::load(&spec, p).map_err(|e| e.to_string())?;
                if phase == Phase::Match {
                    let copies: Vec<(String, (Vec<usize>, Vec<f32>))> = w
                        .tensors
                        .iter()
                        .filter_map(|(n, t)| n.strip_prefix("refinement.cnn.").map(|r| (format!("backbone.{r}"), t.clone())))
                        .collect();
                    for (n, t) in copies {
                        if w.tensors.get(&n).map(|o| o.0 == t.0) == Some(true) {
                            w.tensors.insert(n, t);
                        }
                    }
                }
                Some(w)
            }
            None => None,
        };
        Trainer::new(&spec, cfg, init.as_ref()).map_err(|e| e.to_string())?
    };
    eprintln!("{} photographs; phase {}; {} steps", photos.images.len(), phase.as_str(), a.steps);
    let csv_path = a.out.join(format!("{}.loss.csv", phase.as_str()));
    let mut rows: Vec<(u64, f32)> = std::fs::read_to_string(&csv_path)
        .unwrap_or_default()
        .lines()
        .skip(1)
        .filter_map(|l| {
            let mut it = l.split(',');
            Some((it.next()?.parse().ok()?, it.next()?.parse().ok()?))
        })
        .filter(|r: &(u64, f32)| r.0 < tr.step)
        .collect();
    let save = |tr: &Trainer, rows: &[(u64, f32)]| -> Result<(), String> {
        tr.save_checkpoint(&ckpt)?;
        tr.weights().map_err(|e| e.to_string())?.save(&tr.spec.name, a.out.join("weights.safetensors")).map_err(|e| e.to_string())?;
        let mut csv = String::from("step,loss\n");
        for (s, l) in rows {
            csv.push_str(&format!("{s},{l}\n"));
        }
        std::fs::write(&csv_path, csv).map_err(|e| format!("{}: {e}", csv_path.display()))?;
        plot::loss_png(rows, &a.out.join(format!("{}.loss.png", phase.as_str())))
    };
    let start = std::time::Instant::now();
    let first = tr.step;
    while tr.step < a.steps {
        let step = tr.step;
        let loss = tr.train_step(&photos).map_err(|e| e.to_string())?;
        rows.push((step, loss));
        if (step + 1) % 25 == 0 {
            let rate = (tr.step - first) as f64 / start.elapsed().as_secs_f64();
            let recent = &rows[rows.len().saturating_sub(25)..];
            let mean = recent.iter().map(|r| r.1).sum::<f32>() / recent.len() as f32;
            eprintln!("step {} loss {mean:.4} lr {:.2e} {rate:.2} pairs/s", tr.step, tr.cfg.lr_at(step));
            let _ = std::io::stderr().flush();
        }
        if tr.step % a.checkpoint_every == 0 {
            save(&tr, &rows)?;
        }
    }
    save(&tr, &rows)
}

fn run(cli: Cli) -> Result<(), String> {
    match cli.command {
        Command::Spec { command: SpecCommand::Check { spec } } => {
            let spec = load_spec(&spec)?;
            print!("{}", spec.summary());
            Ok(())
        }
        Command::Train(a) => train(a),
    }
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", e.replace('\n', " "));
            ExitCode::FAILURE
        }
    }
}
