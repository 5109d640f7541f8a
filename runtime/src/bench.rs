//! `sam bench`: the generated engine and the candle reference graph on the same pair, in
//! one process, alternating, after a warm-up; medians, minima and p95 per stage, GFLOP/s
//! against the FMA peak measured here, peak memory, and the reference / engine ratio.

use std::time::Instant;

use candle_core::{Device, Tensor};
use image::DynamicImage;
use sam_spec::Spec;

use crate::engine::{BatchMatches, EncodedImage, Engine, EngineOptions};
use crate::kernels::peak::fma_peak_gflops;
use crate::kernels::Elem;
use crate::pipeline::{prepare, prepare_refinement, Prepared};
use crate::reference::{self, Sam};
use crate::weights;

#[derive(Debug, Clone)]
pub struct Stat {
    pub median_ms: f64,
    pub min_ms: f64,
    pub p95_ms: f64,
}

fn stat(mut v: Vec<f64>) -> Stat {
    v.sort_by(|a, b| a.total_cmp(b));
    let q = |f: f64| v[((v.len() - 1) as f64 * f).round() as usize];
    Stat { median_ms: q(0.5), min_ms: v[0], p95_ms: q(0.95) }
}

#[derive(Debug, Clone)]
pub struct BenchReport {
    pub spec: String,
    pub size: [usize; 2],
    pub variant: String,
    pub threads: usize,
    pub isa: String,
    pub queries: usize,
    /// Queries per batch (the spec's L).
    pub batch_queries: usize,
    pub gflop: f64,
    /// Per stage of the engine: `backbone` and `refinement` (CNN + FPN; both images),
    /// `target` (target-only projections), `batches` (latent stack, correlation, windows
    /// for every batch), `batch` (the first, full, batch alone), `match_grid` (all of it).
    pub stages: Vec<(String, Stat)>,
    /// One forward with a single batch of L queries (encodings, target, first batch).
    pub forward_one: Stat,
    pub reference: Option<Stat>,
    /// The reference's forward with a single batch.
    pub reference_one: Option<Stat>,
    pub peak_gflops: f64,
    pub peak_rss_mb: f64,
    /// The engine's packed weights and its activations (workspace and both encoded
    /// images) after the run, MB: what the variant's storage type changes.
    pub weights_mb: f64,
    pub activations_mb: f64,
}

impl BenchReport {
    pub fn generated_ms(&self) -> f64 {
        self.stages.iter().find(|s| s.0 == "match_grid").map_or(0.0, |s| s.1.median_ms)
    }

    pub fn gflops(&self) -> f64 {
        self.gflop / (self.generated_ms() * 1e-3)
    }

    pub fn ratio(&self) -> Option<f64> {
        self.reference.as_ref().map(|r| r.median_ms / self.generated_ms())
    }

    /// Reference / engine for one forward with a single batch of L queries.
    pub fn ratio_one(&self) -> Option<f64> {
        self.reference_one.as_ref().map(|r| r.median_ms / self.forward_one.median_ms)
    }

    pub fn table(&self) -> String {
        let mut s = format!(
            "{} {}x{} {} ({} threads, {}), {} queries, {:.1} GFLOP per pair\n",
            self.spec, self.size[0], self.size[1], self.variant, self.threads, self.isa, self.queries, self.gflop
        );
        s.push_str(&format!("{:<14}{:>10}{:>10}{:>10}\n", "stage", "median ms", "min ms", "p95 ms"));
        for (n, st) in &self.stages {
            s.push_str(&format!("{n:<14}{:>10.1}{:>10.1}{:>10.1}\n", st.median_ms, st.min_ms, st.p95_ms));
        }
        let row = |s: &mut String, n: &str, r: &Stat| s.push_str(&format!("{n:<14}{:>10.1}{:>10.1}{:>10.1}\n", r.median_ms, r.min_ms, r.p95_ms));
        row(&mut s, "forward 1 batch", &self.forward_one);
        if let Some(r) = &self.reference {
            row(&mut s, "reference", r);
        }
        if let Some(r) = &self.reference_one {
            row(&mut s, "ref 1 batch", r);
        }
        s.push_str(&format!(
            "engine {:.1} GFLOP/s = {:.0}% of the measured {:.0} GFLOP/s FMA peak; peak RSS {:.0} MB",
            self.gflops(),
            100.0 * self.gflops() / self.peak_gflops,
            self.peak_gflops,
            self.peak_rss_mb
        ));
        if let Some(r) = self.ratio() {
            s.push_str(&format!("; reference / engine = {r:.1}x"));
        }
        if let Some(r) = self.ratio_one() {
            s.push_str(&format!(" ({r:.1}x for one batch of {} queries)", self.batch_queries));
        }
        s.push_str(&format!("\nengine memory: weights {:.1} MB, activations {:.1} MB\n", self.weights_mb, self.activations_mb));
        s
    }

    pub fn to_json(&self) -> String {
        let stages: Vec<String> = self
            .stages
            .iter()
            .map(|(n, st)| format!("\"{n}\": {{\"median_ms\": {:.3}, \"min_ms\": {:.3}, \"p95_ms\": {:.3}}}", st.median_ms, st.min_ms, st.p95_ms))
            .collect();
        let opt = |v: Option<f64>| v.map_or("null".to_string(), |x| format!("{x:.3}"));
        format!(
            "{{\"spec\": \"{}\", \"size\": [{}, {}], \"variant\": \"{}\", \"threads\": {}, \"isa\": \"{}\", \"queries\": {}, \"generated_ms\": {:.3}, \"reference_ms\": {}, \"ratio\": {}, \"gflops\": {:.3}, \"peak_gflops\": {:.3}, \"peak_rss_mb\": {:.1}, \"weights_mb\": {:.3}, \"activations_mb\": {:.3}, \"forward_one_ms\": {:.3}, \"reference_one_ms\": {}, \"ratio_one\": {}, \"stages\": {{{}}}}}\n",
            self.spec,
            self.size[0],
            self.size[1],
            self.variant,
            self.threads,
            self.isa,
            self.queries,
            self.generated_ms(),
            opt(self.reference.as_ref().map(|r| r.median_ms)),
            opt(self.ratio()),
            self.gflops(),
            self.peak_gflops,
            self.peak_rss_mb,
            self.weights_mb,
            self.activations_mb,
            self.forward_one.median_ms,
            opt(self.reference_one.as_ref().map(|r| r.median_ms)),
            opt(self.ratio_one()),
            stages.join(", ")
        )
    }
}

/// Peak resident memory of this process so far (Linux `VmHWM`), MB.
pub fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok()))
        .map_or(0.0, |kb| kb / 1024.0)
}

/// Stride-8 grid queries of a network input.
fn grid(p: &Prepared) -> Vec<[usize; 2]> {
    let mut q = Vec::new();
    for y in (0..p.height).step_by(8) {
        for x in (0..p.width).step_by(8) {
            q.push([x, y]);
        }
    }
    q
}

/// Bench `spec` on `source`/`target` (already at the size to test: the spec's resize rule
/// applies). `reps` timed repetitions after one warm-up, engine and reference alternating.
pub fn run<E: Elem>(spec: &Spec, source: &DynamicImage, target: &DynamicImage, opts: &EngineOptions, reps: usize, with_reference: bool) -> Result<BenchReport, String> {
    let w = weights::init(spec, 1);
    let eng = Engine::<E>::new(spec, &w, opts).map_err(|e| e.to_string())?;
    let ps = prepare(spec, source, "source").map_err(|e| e.to_string())?;
    let pt = prepare(spec, target, "target").map_err(|e| e.to_string())?;
    // The refinement on finer inputs of its own where the spec says so, as `Matcher` runs it.
    let fine = |img, name| prepare_refinement(spec, img, name).map_err(|e| e.to_string());
    let (rs, rt) = (fine(source, "source")?, fine(target, "target")?);
    let q = grid(&ps);
    let l = spec.latent.queries;
    let mut ws = eng.workspace();
    let (mut es, mut et) = (EncodedImage::default(), EncodedImage::default());
    let mut out = BatchMatches::default();
    // Stages: backbone (both images), refinement CNN + FPN (both), target projections,
    // every batch, one full batch of L queries (the first), the whole match_grid.
    let mut engine_run = || -> Result<[f64; 6], String> {
        let t0 = Instant::now();
        eng.encode_backbone(&ps, &mut ws, &mut es).map_err(|e| e.to_string())?;
        let r0 = Instant::now();
        eng.encode_refinement_from(rs.as_ref(), &mut ws, &mut es).map_err(|e| e.to_string())?;
        let r1 = Instant::now();
        eng.encode_backbone(&pt, &mut ws, &mut et).map_err(|e| e.to_string())?;
        let r2 = Instant::now();
        eng.encode_refinement_from(rt.as_ref(), &mut ws, &mut et).map_err(|e| e.to_string())?;
        let t1 = Instant::now();
        eng.prepare_target(&mut ws, &mut et);
        let t2 = Instant::now();
        let mut first = 0.0;
        for (i, chunk) in q.chunks(l).enumerate() {
            let b0 = Instant::now();
            eng.match_batch(&mut ws, &es, &mut et, chunk, &mut out, None).map_err(|e| e.to_string())?;
            if i == 0 {
                first = b0.elapsed().as_secs_f64() * 1e3;
            }
        }
        let t3 = Instant::now();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        let refine = ms(r0, r1) + ms(r2, t1);
        Ok([ms(t0, t1) - refine, refine, ms(t1, t2), ms(t2, t3), first, ms(t0, t3)])
    };
    let sam = if with_reference {
        Some(Sam::new(reference::var_builder(&w, &Device::Cpu).map_err(|e| e.to_string())?, spec).map_err(|e| e.to_string())?)
    } else {
        None
    };
    let tensor = |p: &Prepared| Tensor::from_slice(&p.data, (1, p.channels, p.height, p.width), &Device::Cpu).map_err(|e| e.to_string());
    let (st, tt) = (tensor(&ps)?, tensor(&pt)?);
    let fine_t = |r: &Option<Prepared>| r.as_ref().map(&tensor).transpose();
    let (rst, rtt) = (fine_t(&rs)?, fine_t(&rt)?);
    // The reference's whole match_grid, and its encoding + first batch alone.
    let reference_run = |sam: &Sam| -> Result<(f64, f64), String> {
        let t0 = Instant::now();
        // Without finer inputs' features computed twice: the network input's are skipped.
        let mut s = sam.encode_mode(&st, reference::Mode::Eval, rst.is_none()).map_err(|e| e.to_string())?;
        let mut t = sam.encode_mode(&tt, reference::Mode::Eval, rtt.is_none()).map_err(|e| e.to_string())?;
        for (e, r) in [(&mut s, &rst), (&mut t, &rtt)] {
            if let Some(r) = r {
                sam.refine_from(e, r).map_err(|e| e.to_string())?;
            }
        }
        let mut one = 0.0;
        for (i, chunk) in q.chunks(l).enumerate() {
            sam.match_batch(&s, &t, chunk, None).map_err(|e| e.to_string())?;
            if i == 0 {
                one = t0.elapsed().as_secs_f64() * 1e3;
            }
        }
        Ok((t0.elapsed().as_secs_f64() * 1e3, one))
    };
    engine_run()?;
    if let Some(s) = &sam {
        reference_run(s)?;
    }
    let mut stages: [Vec<f64>; 6] = Default::default();
    let (mut refs, mut ref_one) = (Vec::new(), Vec::new());
    let mut one = Vec::new();
    for _ in 0..reps.max(1) {
        let t = engine_run()?;
        // One forward with a single batch: both encodings, the target, the first batch.
        one.push(t[0] + t[1] + t[2] + t[4]);
        for (v, x) in stages.iter_mut().zip(t) {
            v.push(x);
        }
        if let Some(s) = &sam {
            let (all, first) = reference_run(s)?;
            refs.push(all);
            ref_one.push(first);
        }
    }
    let size = sam_spec::InputSize { width: ps.width, height: ps.height };
    let flops = match &rs {
        Some(r) => spec.flops_refined_at(size, sam_spec::InputSize { width: r.width, height: r.height }, q.len()),
        None => spec.flops(size, q.len()),
    };
    let gflop = flops.total() as f64 * 1e-9;
    let names = ["backbone", "refinement", "target", "batches", "batch", "match_grid"];
    let mb = |b: usize| b as f64 / 1e6;
    let (weights_mb, activations_mb) = (mb(eng.weight_bytes()), mb(ws.bytes() + es.bytes() + et.bytes()));
    Ok(BenchReport {
        spec: spec.name.clone(),
        size: [ps.width, ps.height],
        variant: if opts.bf16_products { format!("{}+bf16", E::DTYPE) } else { E::DTYPE.into() },
        threads: eng.threads(),
        isa: eng.attention_kernel().to_string(),
        queries: q.len(),
        batch_queries: l,
        gflop,
        stages: names.iter().zip(stages).map(|(n, v)| (n.to_string(), stat(v))).collect(),
        forward_one: stat(one),
        reference: (!refs.is_empty()).then(|| stat(refs)),
        reference_one: (!ref_one.is_empty()).then(|| stat(ref_one)),
        peak_gflops: fma_peak_gflops(eng.isa(), eng.threads(), 300),
        peak_rss_mb: peak_rss_mb(),
        weights_mb,
        activations_mb,
    })
}

/// One spec's budget (`runtime/budgets.toml`): its limits, and the limits that replace
/// them on one instruction set (`[sam.avx2]`): the ratio to candle depends on the vector
/// width (candle's GEMM gains less from AVX-512 than the engine does), and absolute times
/// on the machine.
#[derive(Debug, Clone, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Budget {
    pub min_ratio: Option<f64>,
    pub min_ratio_one: Option<f64>,
    pub max_ms: Option<f64>,
    pub at_peak_gflops: Option<f64>,
    pub min_peak_share: Option<f64>,
    pub avx512: Option<Limits>,
    pub avx2: Option<Limits>,
    pub scalar: Option<Limits>,
}

/// The floors and ceilings of a budget; those left out are not checked.
#[derive(Debug, Clone, Copy, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Limits {
    pub min_ratio: Option<f64>,
    /// Reference / engine for one forward with a single batch of L queries.
    pub min_ratio_one: Option<f64>,
    pub max_ms: Option<f64>,
    /// The FMA peak of the machine `max_ms` was set on: on another machine the ceiling
    /// scales by this over the peak measured in the same run (a machine with half the
    /// peak gets twice the time); without it `max_ms` is taken as it is.
    pub at_peak_gflops: Option<f64>,
    /// Share of the measured FMA peak the engine must reach.
    pub min_peak_share: Option<f64>,
}

impl Budget {
    /// The limits on an instruction set (a kernel name's suffix: `avx512`, `avx2`,
    /// `scalar`): its own where it has them, the spec's otherwise.
    pub fn on(&self, isa: &str) -> Limits {
        let own = match isa {
            "avx512" => self.avx512,
            "avx2" => self.avx2,
            "scalar" => self.scalar,
            _ => None,
        };
        let o = own.unwrap_or_default();
        Limits {
            min_ratio: o.min_ratio.or(self.min_ratio),
            min_ratio_one: o.min_ratio_one.or(self.min_ratio_one),
            max_ms: o.max_ms.or(self.max_ms),
            // A ceiling and the peak it was set at belong together.
            at_peak_gflops: if o.max_ms.is_some() { o.at_peak_gflops } else { o.at_peak_gflops.or(self.at_peak_gflops) },
            min_peak_share: o.min_peak_share.or(self.min_peak_share),
        }
    }
}

/// The budgets shipped with the crate.
pub const BUDGETS: &str = include_str!("../budgets.toml");

/// Every budget a report breaks, one message each (empty: within budget). A spec without a
/// budget breaks none; a ratio budget needs the reference to have run.
pub fn check(report: &BenchReport, budgets: &str) -> Result<Vec<String>, String> {
    let all: std::collections::BTreeMap<String, Budget> = toml::from_str(budgets).map_err(|e| format!("budgets: {}", e.message()))?;
    let Some(b) = all.get(&report.spec) else { return Ok(vec![]) };
    // The report names its attention kernel, `attn_online_f32_d32__avx2`: the ISA follows `__`.
    let b = b.on(report.isa.rsplit("__").next().unwrap_or(""));
    let mut out = Vec::new();
    if let Some(min) = b.min_ratio {
        match report.ratio() {
            Some(r) if r < min => out.push(format!("ratio {r:.1}x is under the budget of {min}x")),
            None => out.push("the ratio budget needs the reference run (drop --no-reference)".to_string()),
            _ => {}
        }
    }
    if let Some(min) = b.min_ratio_one {
        match report.ratio_one() {
            Some(r) if r < min => out.push(format!("one-batch ratio {r:.1}x is under the budget of {min}x")),
            None => out.push("the one-batch ratio budget needs the reference run (drop --no-reference)".to_string()),
            _ => {}
        }
    }
    if let Some(max) = b.max_ms {
        let (max, at) = match b.at_peak_gflops {
            Some(p) => (max * p / report.peak_gflops, format!(" ({max} ms at a {p} GFLOP/s peak, this run's {:.0})", report.peak_gflops)),
            None => (max, String::new()),
        };
        if report.generated_ms() > max {
            out.push(format!("match_grid {:.0} ms is over the budget of {max:.0} ms{at}", report.generated_ms()));
        }
    }
    if let Some(min) = b.min_peak_share {
        let share = report.gflops() / report.peak_gflops;
        if share < min {
            out.push(format!("{:.0}% of peak is under the budget of {:.0}%", 100.0 * share, 100.0 * min));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(spec: &str, ms: f64, reference: Option<f64>) -> BenchReport {
        let s = |m: f64| Stat { median_ms: m, min_ms: m, p95_ms: m };
        BenchReport {
            spec: spec.into(),
            size: [640, 480],
            variant: "f32".into(),
            threads: 2,
            isa: "x".into(),
            queries: 1,
            batch_queries: 1,
            gflop: 100.0,
            stages: vec![("match_grid".into(), s(ms))],
            forward_one: s(ms),
            reference: reference.map(s),
            reference_one: reference.map(s),
            peak_gflops: 200.0,
            peak_rss_mb: 1.0,
            weights_mb: 1.0,
            activations_mb: 1.0,
        }
    }

    #[test]
    fn budgets_flag_every_broken_floor() {
        // 100 GFLOP in 1000 ms = 100 GFLOP/s = 50% of peak.
        assert!(check(&report("sam", 1000.0, Some(20_000.0)), BUDGETS).unwrap().is_empty());
        let broken = check(&report("sam", 11_000.0, Some(55_000.0)), BUDGETS).unwrap();
        // 5x < 10x, 5x < 8x for one batch, 11,000 ms > 5000 ms at a 405 peak = 10,125 at 200
        assert_eq!(broken.len(), 3, "{broken:?}");
        assert_eq!(check(&report("sam", 1000.0, None), BUDGETS).unwrap().len(), 2);
        let share = "[sam-tiny]\nmin_peak_share = 0.6\n";
        assert_eq!(check(&report("sam-tiny", 1000.0, None), share).unwrap().len(), 1);
        assert!(check(&report("other", 1e9, None), BUDGETS).unwrap().is_empty());
        assert!(check(&report("sam", 1.0, None), "[sam]\nbogus = 1\n").is_err());
        // An ISA's limits replace the spec's, the others stay.
        let per_isa = "[sam]\nmax_ms = 5000.0\nmin_ratio = 10.0\n[sam.avx2]\nmax_ms = 7000.0\n";
        let mut r = report("sam", 6000.0, Some(120_000.0));
        assert_eq!(check(&r, per_isa).unwrap().len(), 1); // isa "x": 6000 ms > 5000 ms
        r.isa = "attn_online_f32_d32__avx2".into();
        assert!(check(&r, per_isa).unwrap().is_empty());
        r.reference = Some(Stat { median_ms: 30_000.0, min_ms: 30_000.0, p95_ms: 30_000.0 });
        assert_eq!(check(&r, per_isa).unwrap().len(), 1); // 5x < the spec's 10x
        assert!(check(&r, "[sam.avx2]\nbogus = 1\n").is_err());
        // A ceiling set at a 400 GFLOP/s peak doubles on this report's 200.
        let scaled = "[sam]\nmax_ms = 4000.0\nat_peak_gflops = 400.0\n";
        assert!(check(&report("sam", 7900.0, None), scaled).unwrap().is_empty());
        let over = check(&report("sam", 8100.0, None), scaled).unwrap();
        assert_eq!(over, vec!["match_grid 8100 ms is over the budget of 8000 ms (4000 ms at a 400 GFLOP/s peak, this run's 200)".to_string()]);
        // An ISA's own ceiling without a peak is taken as it is, not scaled by the spec's.
        let mut r = report("sam", 6000.0, None);
        r.isa = "attn_online_f32_d32__avx2".into();
        assert_eq!(check(&r, "[sam]\nmax_ms = 4000.0\nat_peak_gflops = 400.0\n[sam.avx2]\nmax_ms = 5000.0\n").unwrap().len(), 1);
    }
}
