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
    /// Match two images: query points (a grid or a file) in the source, their
    /// correspondents in the target.
    Match(MatchArgs),
    /// The paper's diagnostic maps for one query: the map from the visual half next to the
    /// one from the positional half (before the output cross-attention), and the average
    /// query map next to the average latent map.
    Maps(MapsArgs),
    /// Time the generated engine against the candle reference on a real pair.
    Bench(BenchArgs),
    /// Weights files.
    Weights {
        #[command(subcommand)]
        command: WeightsCommand,
    },
    /// The paper's study on a dataset: MA, MA_text and AUC.
    Eval {
        #[command(subcommand)]
        kind: EvalKind,
    },
}

#[derive(clap::Args)]
struct MapsArgs {
    source: PathBuf,
    target: PathBuf,
    /// The query, `x,y` in source pixels.
    #[arg(long)]
    query: String,
    #[arg(long)]
    out: PathBuf,
    #[arg(long)]
    weights: Option<PathBuf>,
    #[arg(long)]
    spec: Option<String>,
}

#[derive(clap::Args)]
struct BenchArgs {
    /// A spec file or a shipped spec name.
    #[arg(long, default_value = "sam-tiny")]
    spec: String,
    /// The image pair's size before the spec's resize rule.
    #[arg(long, default_value = "640x480")]
    size: String,
    /// f32, or f16 (half storage of weights and activations; built with `--features f16`).
    #[arg(long, default_value = "f32")]
    variant: String,
    /// The linear layers multiply in bf16 (`EngineOptions::bf16_products`; fast on CPUs
    /// with AVX512-BF16, its scalar oracle elsewhere); reported as variant `f32+bf16`.
    #[arg(long)]
    bf16_products: bool,
    #[arg(long)]
    json: Option<PathBuf>,
    /// Timed repetitions (after one warm-up) of each side.
    #[arg(long, default_value_t = 3)]
    reps: usize,
    /// Skip the candle reference (it takes ~30 s a batch on sam.toml).
    #[arg(long)]
    no_reference: bool,
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Exit non-zero when a measurement breaks its budget.
    #[arg(long)]
    check: bool,
    /// Budgets file (default: the crate's runtime/budgets.toml).
    #[arg(long)]
    budgets: Option<PathBuf>,
}

#[derive(Subcommand)]
enum WeightsCommand {
    /// The matcher of one training run with the refinement network of another (the two
    /// phases train separately): every tensor from MATCHER except `refinement.*`.
    Combine {
        matcher: PathBuf,
        refinement: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = "sam-tiny")]
        spec: String,
    },
    /// The element-wise mean of several weight files of one spec (checkpoint averaging,
    /// BatchNorm statistics included): smooths the step-to-step swings of a run's end.
    Average {
        #[arg(required = true, num_args = 2..)]
        inputs: Vec<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = "sam-tiny")]
        spec: String,
    },
}

#[derive(Subcommand)]
enum EvalKind {
    /// HPatches layout: <seq>/1.<ext>, k.<ext>, H_1_k.
    Homography(EvalArgs),
    /// Middlebury layout: <scene>/im0.<ext>, im1.<ext>, disp0.pfm.
    Stereo(EvalArgs),
    /// WxBS layout: <scene>/01.<ext>, 02.<ext>, corrs.txt; the labelled points are the queries.
    Sparse(EvalArgs),
    /// SuperGlue pairs file: pairs.txt, images/, optional depth/<stem>.npz.
    Pose(EvalArgs),
}

#[derive(clap::Args)]
struct EvalArgs {
    root: PathBuf,
    /// Write the report as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Score another matcher's `<pair>.csv` files instead of running ours.
    #[arg(long)]
    predictions: Option<PathBuf>,
    #[arg(long, default_value_t = 8)]
    stride: usize,
    /// Weights (safetensors); default: the model compiled into the binary.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// The spec of --weights, or of the compiled-in model (a file or a shipped name);
    /// default: sam-tiny.
    #[arg(long)]
    spec: Option<String>,
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// f32, or f16 (half storage of weights and activations; built with `--features f16`).
    #[arg(long, default_value = "f32")]
    variant: String,
    /// The linear layers (and, on CPUs with AVX512-BF16, attention's two products)
    /// multiply in bf16 (`EngineOptions::bf16_products`; its scalar oracle elsewhere, slow).
    #[arg(long)]
    bf16_products: bool,
    /// Seed of the homography and pose RANSAC: with a few pairs their AUCs swing with it,
    /// so compare matchers over several.
    #[arg(long, default_value_t = 0)]
    ransac_seed: u64,
    /// RANSAC runs per pair (seeds --ransac-seed, +1, ...) on the same matches, the AUCs
    /// their mean (each run's too, in the table and the JSON's `auc_runs`).
    #[arg(long, default_value_t = 1)]
    ransac_runs: u64,
    /// Levenberg-Marquardt iterations refining each homography (not the pose) on its
    /// inliers' reprojection error, as OpenCV's findHomography (10); 0 keeps the DLT refit
    /// alone (the evaluation before session 27).
    #[arg(long, default_value_t = 10)]
    lm_iters: u32,
    /// With the mutual check: leave a query none of whose candidates matches back at its
    /// best-ranked candidate, instead of the one most of its mutual neighbours agree with.
    #[arg(long)]
    no_support: bool,
    /// Match once: not again with each image warped into the other's frame by the
    /// homography of the first pass's mutual matches.
    #[arg(long)]
    no_prewarp: bool,
    /// Seed of the shuffle that batches the queries (L at a time; queries attend to each
    /// other, so each query's match depends a little on its batch): compare matchers over
    /// several, as over RANSAC seeds.
    #[arg(long, default_value_t = 0)]
    shuffle_seed: u64,
    /// Batch contexts (query shuffles) each query's map is averaged over (default: the
    /// spec's `head.contexts`; 1 is the paper's single shuffle, the fastest).
    #[arg(long)]
    contexts: Option<usize>,
    /// With --mnn: batch contexts the queries the mutual check rejects are checked again
    /// over (their maps averaged; default: the library's `MatchOptions::retry_contexts`;
    /// 0: no second check).
    #[arg(long)]
    retry: Option<usize>,
    /// The second check's tolerance in source pixels (default: the library's
    /// `MatchOptions::retry_px`, 1).
    #[arg(long)]
    retry_px: Option<f32>,
}

#[derive(clap::Args)]
struct MatchArgs {
    source: PathBuf,
    target: PathBuf,
    /// Queries on the stride grid (stride·c, stride·r) of the network-resolution source.
    #[arg(long, default_value_t = 8, conflicts_with = "queries")]
    grid: usize,
    /// Queries from a file: one `x,y` per line (source pixels; a header line is allowed).
    #[arg(long)]
    queries: Option<PathBuf>,
    /// Write the matches: `.json` or `.csv` (default: JSON on standard output).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Draw the matches into a PNG (coloured by score, or by pixel error with --homography).
    #[arg(long)]
    viz: Option<PathBuf>,
    /// Ground truth for the figure: a 3x3 homography file (source to target, row-major);
    /// lines are then coloured by pixel error, 0 to 10 px.
    #[arg(long)]
    homography: Option<PathBuf>,
    /// Mutual nearest-neighbour check (5 px); with the spec's several refinement candidates
    /// (sam-tiny: 5) every candidate is matched back and the best that lands is kept.
    #[arg(long)]
    mnn: bool,
    /// Keep each query's best-ranked candidate (of those the mutual check allows) instead
    /// of the one most of its neighbours agree with (with --mnn: only for queries none of
    /// whose candidates matches back, by their mutual neighbours' votes).
    #[arg(long)]
    no_support: bool,
    /// With --mnn, match once: not again with each image warped into the other's frame by
    /// the homography of the first pass's mutual matches (kept where more matches pass).
    #[arg(long, requires = "mnn")]
    no_prewarp: bool,
    /// Seed of the shuffle that batches the queries (L at a time; queries attend to each
    /// other, so each query's match depends a little on its batch).
    #[arg(long, default_value_t = 0)]
    shuffle_seed: u64,
    /// Batch contexts (query shuffles) each query's map is averaged over (default: the
    /// spec's `head.contexts`; 1 is the paper's single shuffle, the fastest).
    #[arg(long)]
    contexts: Option<usize>,
    /// With --mnn: batch contexts the queries the mutual check rejects are checked again
    /// over (their maps averaged; default: the library's `MatchOptions::retry_contexts`;
    /// 0: no second check).
    #[arg(long)]
    retry: Option<usize>,
    /// The second check's tolerance in source pixels (default: the library's
    /// `MatchOptions::retry_px`, 1).
    #[arg(long)]
    retry_px: Option<f32>,
    /// Weights (safetensors); default: the model compiled into the binary.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// The spec of --weights, or of the compiled-in model (a file or a shipped name);
    /// default: sam-tiny.
    #[arg(long)]
    spec: Option<String>,
    /// Threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// f32, or f16 (half storage of weights and activations).
    #[arg(long, default_value = "f32")]
    variant: String,
    /// The linear layers (and, on CPUs with AVX512-BF16, attention's two products)
    /// multiply in bf16 (`EngineOptions::bf16_products`; its scalar oracle elsewhere, slow).
    #[arg(long)]
    bf16_products: bool,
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
    /// Restart the matcher's warm-up and decay at this step (a warm restart after the first
    /// schedule reached its floor).
    #[arg(long, default_value_t = 0)]
    restart_at: u64,
    /// Steps over which the matcher's rate decays exponentially from its peak to 3e-5 after
    /// the warm-up (default 30,000; a shorter decay anneals a warm restart within a session).
    #[arg(long)]
    decay: Option<u64>,
    /// Strength of the synthetic target warp: 1 = rotations to ±23°, relative scale
    /// 0.75-1.35; 2 = ±46°, 0.56-1.8 (nearer the evaluation's harder pairs).
    #[arg(long, default_value_t = 1.0)]
    warp: f64,
    /// The synthetic target's centre moved by up to ±F of the crop (0 to 0.5): without it the
    /// two crops share their centre, and the matcher learns that correspondents stay put.
    #[arg(long, default_value_t = 0.0)]
    shift: f64,
    /// Fraction of pairs (0 to 1) whose target is the source crop itself, unwarped: the
    /// warps never draw an image matched with itself.
    #[arg(long, default_value_t = 0.0)]
    identity: f64,
    /// Probability (0 to 1) that a query is drawn from the source's outer 8 network pixels
    /// instead of anywhere (uniform queries put one in nine there).
    #[arg(long, default_value_t = 0.0)]
    border: f64,
    /// Probability (0 to 1) that an identity pair's source holds a local repeat: a
    /// rectangle copied beside itself, half the pair's queries on the two.
    #[arg(long, default_value_t = 0.0)]
    repeat: f64,
    /// Probability (0 to 1) that a pair's queries come in clusters of five within 12
    /// network pixels, as the mutual check's back pass batches each query's candidates.
    #[arg(long, default_value_t = 0.0)]
    cluster: f64,
    /// Take --init's backbone as it is (fine-tuning a trained matcher) instead of copying
    /// its refinement CNN into it.
    #[arg(long)]
    keep_backbone: bool,
    /// Batches of the spec's L queries per pair in the match phase, sharing the pair's CNN
    /// encodings (a larger batch for less than its price).
    #[arg(long, default_value_t = 1)]
    query_batches: usize,
    #[arg(long, default_value_t = 200)]
    checkpoint_every: u64,
    /// At every checkpoint also keep the weights as `weights.STEP.safetensors`, for
    /// `sam weights average` over a run's end.
    #[arg(long)]
    snapshots: bool,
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
    if !cfg.width.is_multiple_of(div) || !cfg.height.is_multiple_of(div) {
        return Err(format!("--size sides must be multiples of {div}"));
    }
    cfg.queries = spec.latent.queries;
    if !(1..=16).contains(&a.query_batches) {
        return Err(format!("--query-batches must be 1 to 16, not {}", a.query_batches));
    }
    cfg.query_batches = a.query_batches;
    if let Some(lr) = a.lr {
        cfg.lr = lr;
    }
    if !(a.warp.is_finite() && a.warp > 0.0 && a.warp <= 4.0) {
        return Err(format!("--warp must be in (0, 4], not {}", a.warp));
    }
    let within = |flag: &str, v: f64, max: f64| if v.is_finite() && (0.0..=max).contains(&v) { Ok(v) } else { Err(format!("{flag} must be in [0, {max}], not {v}")) };
    cfg.warp = sam_runtime::train::synth::Warp {
        strength: a.warp,
        shift: within("--shift", a.shift, 0.5)?,
        identity: within("--identity", a.identity, 1.0)?,
        border: within("--border", a.border, 1.0)?,
        repeat: within("--repeat", a.repeat, 1.0)?,
        cluster: within("--cluster", a.cluster, 1.0)?,
    };
    cfg.restart = a.restart_at;
    if let Some(d) = a.decay {
        cfg.decay = d;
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
                if phase == Phase::Match && !a.keep_backbone {
                    #[allow(clippy::type_complexity)]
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
        let w = tr.weights().map_err(|e| e.to_string())?;
        w.save(&tr.spec.name, a.out.join("weights.safetensors")).map_err(|e| e.to_string())?;
        if a.snapshots {
            w.save(&tr.spec.name, a.out.join(format!("weights.{}.safetensors", tr.step))).map_err(|e| e.to_string())?;
        }
        let mut csv = String::from("step,loss\n");
        for (s, l) in rows {
            csv.push_str(&format!("{s},{l}\n"));
        }
        std::fs::write(&csv_path, csv).map_err(|e| format!("{}: {e}", csv_path.display()))?;
        plot::loss_png(rows, &a.out.join(format!("{}.loss.png", phase.as_str())))
    };
    let start = std::time::Instant::now();
    let first = tr.step;
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let bar = indicatif::ProgressBar::new(a.steps).with_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} {eta}").unwrap_or(indicatif::ProgressStyle::default_bar()),
    );
    bar.set_position(tr.step);
    while tr.step < a.steps {
        let step = tr.step;
        let loss = tr.train_step(&photos).map_err(|e| e.to_string())?;
        rows.push((step, loss));
        bar.set_position(tr.step);
        if (step + 1) % 25 == 0 {
            let rate = (tr.step - first) as f64 / start.elapsed().as_secs_f64();
            let recent = &rows[rows.len().saturating_sub(25)..];
            let mean = recent.iter().map(|r| r.1).sum::<f32>() / recent.len() as f32;
            let line = format!("step {} loss {mean:.4} lr {:.2e} {rate:.2} pairs/s", tr.step, tr.cfg.lr_at(step));
            if tty {
                bar.set_message(line);
            } else {
                // Logs (not a terminal): one line every 25 steps.
                eprintln!("{line}");
                let _ = std::io::stderr().flush();
            }
        }
        if tr.step % a.checkpoint_every == 0 {
            save(&tr, &rows)?;
        }
    }
    bar.finish_and_clear();
    save(&tr, &rows)
}

/// Checks an output path before the work that fills it (an evaluation takes minutes): its
/// folder exists, it is not a folder itself nor read-only and, for a figure, its extension
/// names an image format this build writes.
fn writable(p: &std::path::Path, image: bool) -> Result<(), String> {
    let dir = match p.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => std::path::Path::new("."),
    };
    if !dir.is_dir() {
        return Err(format!("{}: cannot write there, folder {} does not exist", p.display(), dir.display()));
    }
    if p.is_dir() {
        return Err(format!("{}: is a folder, not a file", p.display()));
    }
    if std::fs::metadata(p).is_ok_and(|m| m.permissions().readonly()) {
        return Err(format!("{}: is read-only", p.display()));
    }
    if image && !image::ImageFormat::from_path(p).is_ok_and(|f| f.writing_enabled()) {
        return Err(format!("{}: not an image format this build writes (use .png)", p.display()));
    }
    Ok(())
}

fn read_queries(path: &PathBuf) -> Result<Vec<[f32; 2]>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let parsed: Option<Vec<f32>> = line.split([',', ' ', '\t']).filter(|s| !s.is_empty()).map(|s| s.parse().ok()).collect();
        match parsed.as_deref() {
            Some([x, y]) => out.push([*x, *y]),
            _ if i == 0 => continue, // a header
            _ => return Err(format!("{}: line {}: expected `x,y`, got `{line}`", path.display(), i + 1)),
        }
    }
    if out.is_empty() {
        return Err(format!("{}: no queries", path.display()));
    }
    Ok(out)
}

/// Matches with a matcher of the storage type `E`; also says which model and kernels ran.
fn run_match<E: sam_runtime::kernels::Elem>(a: &MatchArgs, src: &image::DynamicImage, tgt: &image::DynamicImage) -> Result<(sam_runtime::pipeline::Matches, f64, String), String> {
    let mut m = matcher::<E>(&a.weights, &a.spec, engine(a.threads, a.bf16_products), a.mnn, !a.no_support, !a.no_prewarp, a.shuffle_seed, a.contexts, a.retry, a.retry_px)?;
    let queries = a.queries.as_ref().map(read_queries).transpose()?;
    let start = std::time::Instant::now();
    let res = match &queries {
        Some(q) => m.match_points(src, tgt, q),
        None => m.match_grid(src, tgt, a.grid),
    }
    .map_err(|e| e.to_string())?;
    let ms = start.elapsed().as_secs_f64() * 1e3;
    let bf16 = m.engine().bf16_products().map(|g| format!(", bf16 products {g}")).unwrap_or_default();
    Ok((res, ms, format!("{} ({}{bf16}, {} threads)", m.spec().name, m.engine().attention_kernel(), m.engine().threads())))
}

fn match_cmd(a: MatchArgs) -> Result<(), String> {
    use sam_runtime::pipeline::load_image;
    built(&a.variant)?;
    // The format from the name, checked before the work like the path.
    let csv = match &a.out {
        Some(p) => {
            writable(p, false)?;
            match p.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref() {
                Some("csv") => true,
                Some("json") => false,
                _ => return Err(format!("{}: the matches are written as .json or .csv", p.display())),
            }
        }
        None => false,
    };
    if let Some(p) = &a.viz {
        writable(p, true)?;
    }
    // Read before matching, like every input.
    let truth = a.homography.as_ref().map(|h| sam_runtime::eval::datasets::read_homography(h).map_err(|e| e.to_string())).transpose()?;
    let src = load_image(&a.source).map_err(|e| e.to_string())?;
    let tgt = load_image(&a.target).map_err(|e| e.to_string())?;
    let (res, ms, what) = match a.variant.as_str() {
        "f16" => run_match::<sam_runtime::kernels::f16>(&a, &src, &tgt)?,
        _ => run_match::<f32>(&a, &src, &tgt)?,
    };
    let json = || {
        let list: Vec<serde_json::Value> = res
            .matches
            .iter()
            .map(|x| {
                let mut o = serde_json::json!({"source": x.source, "target": x.target, "coarse": x.coarse, "score": x.score});
                if let Some(mu) = x.mutual {
                    o["mutual"] = mu.into();
                }
                o
            })
            .collect();
        serde_json::to_string_pretty(&list).unwrap_or_default()
    };
    match &a.out {
        Some(p) => {
            let text = if csv {
                let mut s = String::from(if a.mnn { "x_source,y_source,x_target,y_target,score,mutual\n" } else { "x_source,y_source,x_target,y_target,score\n" });
                for x in &res.matches {
                    s.push_str(&format!("{},{},{},{},{}", x.source[0], x.source[1], x.target[0], x.target[1], x.score));
                    if let Some(mu) = x.mutual {
                        s.push_str(&format!(",{}", mu as u8));
                    }
                    s.push('\n');
                }
                s
            } else {
                json()
            };
            std::fs::write(p, text).map_err(|e| format!("{}: {e}", p.display()))?;
            let kept = res.matches.iter().filter(|x| x.mutual != Some(false)).count();
            println!(
                "{} matches ({kept} kept) in {ms:.0} ms with {what} -> {}",
                res.matches.len(),
                p.display()
            );
        }
        None => println!("{}", json()),
    }
    // The figure after the matches: a failure drawing it loses nothing written.
    if let Some(v) = &a.viz {
        use sam_runtime::viz::{draw_matches, Colour};
        // With the mutual check, the figure shows the kept matches only.
        let res = sam_runtime::pipeline::Matches { matches: res.matches.iter().filter(|x| x.mutual != Some(false)).copied().collect(), ..res.clone() };
        let errors: Option<Vec<f32>> = truth.as_ref().map(|h| {
            res.matches
                .iter()
                .map(|x| {
                    sam_runtime::eval::geometry::apply(h, [x.source[0] as f64, x.source[1] as f64])
                        .map_or(f32::NAN, |g| sam_runtime::eval::geometry::dist(g, [x.target[0] as f64, x.target[1] as f64]) as f32)
                })
                .collect()
        });
        let colour = match &errors {
            Some(e) => Colour::Error { errors: e, max: 10.0 },
            None => Colour::Score,
        };
        let img = draw_matches(&src, &tgt, &res, colour, 600);
        img.save(v).map_err(|e| format!("{}: {e}", v.display()))?;
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn matcher<E: sam_runtime::kernels::Elem>(weights: &Option<PathBuf>, spec: &Option<String>, engine: sam_runtime::engine::EngineOptions, mutual: bool, neighbour_support: bool, prewarp: bool, shuffle_seed: u64, contexts: Option<usize>, retry: Option<usize>, retry_px: Option<f32>) -> Result<sam_runtime::pipeline::Matcher<E>, String> {
    use sam_runtime::pipeline::{MatchOptions, Matcher};
    if let Some(px) = retry_px.filter(|px| !(px.is_finite() && *px > 0.0)) {
        return Err(format!("--retry-px must be a positive number of pixels, got {px}"));
    }
    let d = MatchOptions::default();
    let (retry_contexts, retry_px) = (retry.unwrap_or(d.retry_contexts), retry_px.or(d.retry_px));
    let opts = MatchOptions { mutual, neighbour_support, prewarp, shuffle_seed, contexts, retry_contexts, retry_px, engine, ..d };
    let (spec, w) = model(weights, spec)?;
    Matcher::new(&spec, &w, opts).map_err(|e| e.to_string())
}

/// Refuses a variant this build lacks, in one line.
fn built(variant: &str) -> Result<(), String> {
    match sam_runtime::variants().contains(&variant) {
        true => Ok(()),
        false => Err(format!("variant `{variant}` is not built (this build has: {}; f16 needs cargo feature f16)", sam_runtime::variants().join(", "))),
    }
}

/// The engine options the matching commands take.
fn engine(threads: usize, bf16_products: bool) -> sam_runtime::engine::EngineOptions {
    sam_runtime::engine::EngineOptions { threads, bf16_products, ..Default::default() }
}

/// The spec and weights a command runs: `--weights` (of `--spec`, default sam-tiny), or the
/// model compiled in, under `--spec` where one is given (a copy of the shipped spec with
/// another resize rule, say); the weights are checked against the spec either way.
fn model(weights: &Option<PathBuf>, spec: &Option<String>) -> Result<(Spec, sam_runtime::weights::Weights), String> {
    use sam_runtime::weights::Weights;
    match weights {
        Some(p) => {
            let spec = load_spec(spec.as_deref().unwrap_or("sam-tiny"))?;
            let w = Weights::load(&spec, p).map_err(|e| e.to_string())?;
            Ok((spec, w))
        }
        None => {
            let (shipped, bytes) = sam_runtime::pipeline::default_model().ok_or("this build has no default model: pass --weights FILE")?;
            let spec = match spec {
                Some(s) => load_spec(s)?,
                None => shipped,
            };
            let w = Weights::from_bytes(&spec, bytes).map_err(|e| format!("the compiled-in model under spec {}: {e}", spec.name))?;
            Ok((spec, w))
        }
    }
}

use sam_runtime::eval::{self, EvalOptions, Predictor};
/// One of the studies `sam eval` runs.
type Study = fn(&std::path::Path, Predictor, &EvalOptions, &mut dyn FnMut(usize, usize)) -> Result<eval::Report, eval::EvalError>;

fn eval_cmd(kind: EvalKind) -> Result<(), String> {
    let (what, a, run): (&str, EvalArgs, Study) = match kind {
        EvalKind::Homography(a) => ("homography", a, |r, p, o, f| eval::homography(r, p, o, f)),
        EvalKind::Stereo(a) => ("stereo", a, |r, p, o, f| eval::stereo(r, p, o, f)),
        EvalKind::Sparse(a) => ("sparse", a, |r, p, o, f| eval::sparse(r, p, o, f)),
        EvalKind::Pose(a) => ("pose", a, |r, p, o, f| eval::pose(r, p, o, f)),
    };
    if let Some(j) = &a.json {
        writable(j, false)?;
    }
    let mut opts = EvalOptions { stride: a.stride, ..Default::default() };
    opts.ransac.seed = a.ransac_seed;
    opts.ransac_runs = a.ransac_runs;
    opts.ransac.lm_iters = a.lm_iters;
    // Drawn on a terminal only (indicatif hides it otherwise).
    let bar = indicatif::ProgressBar::new(0).with_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} pairs {elapsed}").unwrap_or(indicatif::ProgressStyle::default_bar()),
    );
    bar.set_message(format!("eval {what}"));
    let mut progress = |i: usize, n: usize| {
        bar.set_length(n as u64);
        bar.set_position(i as u64);
        if i == n {
            bar.finish_and_clear();
        }
    };
    let report = match &a.predictions {
        Some(dir) => run(&a.root, Predictor::External(dir), &opts, &mut progress).map_err(|e| e.to_string())?,
        None => {
            built(&a.variant)?;
            // Ours, of the storage type `E`.
            fn ours<E: sam_runtime::kernels::Elem>(a: &EvalArgs, run: Study, opts: &EvalOptions, progress: &mut dyn FnMut(usize, usize)) -> Result<eval::Report, String> {
                let mut m = matcher::<E>(&a.weights, &a.spec, engine(a.threads, a.bf16_products), true, !a.no_support, !a.no_prewarp, a.shuffle_seed, a.contexts, a.retry, a.retry_px)?;
                run(&a.root, Predictor::Ours(&mut m), opts, progress).map_err(|e| e.to_string())
            }
            match a.variant.as_str() {
                "f16" => ours::<sam_runtime::kernels::f16>(&a, run, &opts, &mut progress)?,
                _ => ours::<f32>(&a, run, &opts, &mut progress)?,
            }
        }
    };
    print!("{}", report.table(&format!("{what} {}", a.root.display())));
    if let Some(j) = &a.json {
        let text = serde_json::to_string_pretty(&report.to_json()).unwrap_or_default();
        std::fs::write(j, text).map_err(|e| format!("{}: {e}", j.display()))?;
    }
    Ok(())
}

fn maps_cmd(a: MapsArgs) -> Result<(), String> {
    use candle_core::{Device, Tensor, D};
    use sam_runtime::pipeline::{load_image, prepare};
    use sam_runtime::viz::{draw_maps, Heat};
    writable(&a.out, true)?;
    let (spec, weights) = model(&a.weights, &a.spec)?;
    let (x, y) = a.query.split_once(',').ok_or("--query is x,y")?;
    let q: [f32; 2] = [x.trim().parse().map_err(|_| "--query x")?, y.trim().parse().map_err(|_| "--query y")?];
    let (src, tgt) = (load_image(&a.source).map_err(|e| e.to_string())?, load_image(&a.target).map_err(|e| e.to_string())?);
    if !(q[0] >= 0.0 && q[1] >= 0.0 && q[0] < src.width() as f32 && q[1] < src.height() as f32) {
        return Err(format!("query ({}, {}) is outside the {}x{} source image", q[0], q[1], src.width(), src.height()));
    }
    let (ps, pt) = (prepare(&spec, &src, "source").map_err(|e| e.to_string())?, prepare(&spec, &tgt, "target").map_err(|e| e.to_string())?);
    let dev = Device::Cpu;
    let vb = sam_runtime::reference::var_builder(&weights, &dev).map_err(|e| e.to_string())?;
    let sam = sam_runtime::reference::Sam::new(vb, &spec).map_err(|e| e.to_string())?;
    let t = |p: &sam_runtime::pipeline::Prepared| Tensor::from_slice(&p.data, (1, p.channels, p.height, p.width), &dev).map_err(|e| e.to_string());
    // The query first, then a stride grid for the average query map (the paper used 64).
    let qn = [((q[0] as f64 / ps.scale_x).round() as usize).min(ps.width - 1), ((q[1] as f64 / ps.scale_y).round() as usize).min(ps.height - 1)];
    let n = spec.latent.queries.min(64);
    let step = (((ps.width * ps.height) as f64 / n as f64).sqrt().ceil() as usize).max(1);
    let mut queries = vec![qn];
    'grid: for yy in (step / 2..ps.height).step_by(step) {
        for xx in (step / 2..ps.width).step_by(step) {
            if queries.len() >= n {
                break 'grid;
            }
            queries.push([xx, yy]);
        }
    }
    let err = |e: candle_core::Error| e.to_string();
    let (_, et, out) = sam.forward(&t(&ps)?, &t(&pt)?, &queries).map_err(err)?;
    let d = spec.d_model();
    let hq = out.stack.queries.get(0).map_err(err)?;
    let half = |v: &Tensor, off: usize| v.narrow(D::Minus1, off, d / 2);
    let vis = et.tokens.narrow(1, 0, d / 2).map_err(err)?.matmul(&half(&hq, 0).map_err(err)?.unsqueeze(1).map_err(err)?).map_err(err)?;
    let pos = et.tokens.narrow(1, d / 2, d / 2).map_err(err)?.matmul(&half(&hq, d / 2).map_err(err)?.unsqueeze(1).map_err(err)?).map_err(err)?;
    let avg_q = out.maps.mean(0).map_err(err)?;
    let m = spec.latent.latents;
    let last = out.stack.layers.last().ok_or("no latent layers")?;
    let v = |t: Tensor| -> Result<Vec<f32>, String> { t.flatten_all().and_then(|t| t.to_vec1()).map_err(err) };
    let (gh, gw) = et.grid();
    let (vis, pos, avg_q) = (v(vis)?, v(pos)?, v(avg_q)?);
    let mut heats = vec![
        Heat { title: "visual half", values: &vis, gw, gh },
        Heat { title: "positional half", values: &pos, gw, gh },
        Heat { title: "query average", values: &avg_q, gw, gh },
    ];
    let avg_l;
    if m > 0 {
        avg_l = v(last.narrow(0, 0, m).map_err(err)?.matmul(&out.stack.target_out.t().map_err(err)?).map_err(err)?.mean(0).map_err(err)?)?;
        heats.push(Heat { title: "latent average", values: &avg_l, gw, gh });
    }
    let img = draw_maps(&src, &tgt, q, &heats, 360);
    img.save(&a.out).map_err(|e| format!("{}: {e}", a.out.display()))?;
    println!("wrote {}", a.out.display());
    Ok(())
}

fn bench_cmd(a: BenchArgs) -> Result<(), String> {
    built(&a.variant)?;
    if let Some(j) = &a.json {
        writable(j, false)?;
    }
    let spec = load_spec(&a.spec)?;
    let (w, h) = a.size.split_once('x').ok_or("--size is WxH")?;
    let (w, h): (u32, u32) = (w.parse().map_err(|_| "--size width")?, h.parse().map_err(|_| "--size height")?);
    let data = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/homography/graf");
    let load = |f: &str| -> Result<image::DynamicImage, String> {
        let img = sam_runtime::pipeline::load_image(data.join(f)).map_err(|e| e.to_string())?;
        Ok(img.resize_exact(w, h, image::imageops::FilterType::Triangle))
    };
    let opts = engine(a.threads, a.bf16_products);
    let (src, tgt) = (load("1.png")?, load("2.png")?);
    let r = match a.variant.as_str() {
        "f16" => sam_runtime::bench::run::<sam_runtime::kernels::f16>(&spec, &src, &tgt, &opts, a.reps, !a.no_reference)?,
        _ => sam_runtime::bench::run::<f32>(&spec, &src, &tgt, &opts, a.reps, !a.no_reference)?,
    };
    print!("{}", r.table());
    if let Some(j) = &a.json {
        std::fs::write(j, r.to_json()).map_err(|e| format!("{}: {e}", j.display()))?;
    }
    if a.check {
        let text = match &a.budgets {
            Some(p) => std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?,
            None => sam_runtime::bench::BUDGETS.to_string(),
        };
        let broken = sam_runtime::bench::check(&r, &text)?;
        if !broken.is_empty() {
            return Err(format!("over budget: {}", broken.join("; ")));
        }
        println!("within budget");
    }
    Ok(())
}

fn run(cli: Cli) -> Result<(), String> {
    match cli.command {
        Command::Spec { command: SpecCommand::Check { spec } } => {
            let spec = load_spec(&spec)?;
            print!("{}", spec.summary());
            Ok(())
        }
        Command::Train(a) => train(a),
        Command::Match(a) => match_cmd(a),
        Command::Eval { kind } => eval_cmd(kind),
        Command::Bench(a) => bench_cmd(a),
        Command::Maps(a) => maps_cmd(a),
        Command::Weights { command: WeightsCommand::Combine { matcher, refinement, out, spec } } => {
            writable(&out, false)?;
            use sam_runtime::weights::Weights;
            let spec = load_spec(&spec)?;
            let mut w = Weights::load(&spec, &matcher).map_err(|e| e.to_string())?;
            let r = Weights::load(&spec, &refinement).map_err(|e| e.to_string())?;
            for (name, t) in r.tensors {
                if name.starts_with("refinement.") {
                    w.tensors.insert(name, t);
                }
            }
            w.save(&spec.name, &out).map_err(|e| e.to_string())?;
            println!("wrote {}", out.display());
            Ok(())
        }
        Command::Weights { command: WeightsCommand::Average { inputs, out, spec } } => {
            writable(&out, false)?;
            use sam_runtime::weights::Weights;
            let spec = load_spec(&spec)?;
            let all = inputs.iter().map(|p| Weights::load(&spec, p).map_err(|e| e.to_string())).collect::<Result<Vec<_>, _>>()?;
            // Weights::load checked every file against the spec's schema: same names and shapes.
            let mean = Weights::mean(&all).ok_or("the weight files differ in their tensors")?;
            mean.save(&spec.name, &out).map_err(|e| e.to_string())?;
            println!("wrote {} (mean of {})", out.display(), inputs.len());
            Ok(())
        }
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
