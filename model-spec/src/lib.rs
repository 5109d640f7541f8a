//! `sam-spec`: the declarative spec of the SAM matcher graph (Structured Attention-based
//! image Matcher, "Are Semi-Dense Detector-Free Methods Good at Matching Local Features?").
//!
//! A spec is TOML (see `specs/sam.toml` for the paper's model). Loading it validates every
//! field, with errors that name the field; a valid spec gives every shape, the parameter
//! count, the FLOP count for an input size and the weight [`schema`], the single source of
//! truth for weights files, the code generator and the candle reference graph.
//!
//! ```text
//! cargo run -p sam-runtime --bin sam -- spec check model-spec/specs/sam.toml
//! ```

mod schema;
mod types;

pub use schema::{schema, DType, Init, TensorSpec, BLOCK_NAMES};
pub use types::*;

use std::fmt;
use std::path::Path;

/// The resolution of the tokens relative to the network input (the paper's 1/4).
pub const TOKEN_STRIDE: usize = 4;

/// The shipped specs, by name.
pub const SHIPPED: [(&str, &str); 2] = [
    ("sam", include_str!("../specs/sam.toml")),
    ("sam-tiny", include_str!("../specs/sam-tiny.toml")),
];

/// One thing wrong with a spec, naming the field.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldError {
    pub field: String,
    pub message: String,
}

impl fmt::Display for FieldError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.field, self.message)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SpecError {
    #[error("cannot read spec {path}: {message}")]
    Io { path: String, message: String },
    /// Not TOML, a missing or unknown key, or a value of the wrong type.
    #[error("invalid spec: {0}")]
    Parse(String),
    /// Every problem found, on one line.
    #[error("invalid spec: {}", join(.0))]
    Invalid(Vec<FieldError>),
    #[error("unknown shipped spec `{0}` (shipped: sam, sam-tiny)")]
    UnknownShipped(String),
}

fn join(errors: &[FieldError]) -> String {
    errors.iter().map(|e| e.to_string()).collect::<Vec<_>>().join("; ")
}

impl SpecError {
    /// The fields named by a validation error (empty for other kinds).
    pub fn fields(&self) -> Vec<&str> {
        match self {
            SpecError::Invalid(v) => v.iter().map(|e| e.field.as_str()).collect(),
            _ => vec![],
        }
    }
}

/// Network input size for an image, from the spec's resize rule.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InputSize {
    pub width: usize,
    pub height: usize,
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SizeError {
    #[error("image is {width}x{height}; after resizing its sides would be {rw}x{rh}, under the network's minimum side of {min}")]
    TooSmall { width: usize, height: usize, rw: usize, rh: usize, min: usize },
    #[error("network input {rw}x{rh} exceeds the limit of {max} pixels")]
    TooLarge { rw: usize, rh: usize, max: usize },
}

impl Spec {
    /// Parse and validate.
    pub fn from_toml_str(text: &str) -> Result<Spec, SpecError> {
        let spec: Spec = toml::from_str(text).map_err(|e| parse_error(text, &e))?;
        spec.validate()?;
        Ok(spec)
    }

    pub fn load(path: impl AsRef<Path>) -> Result<Spec, SpecError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| SpecError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Spec::from_toml_str(&text)
    }

    /// One of the specs shipped in `model-spec/specs/`.
    pub fn shipped(name: &str) -> Result<Spec, SpecError> {
        let (_, text) = SHIPPED
            .iter()
            .find(|(n, _)| *n == name)
            .ok_or_else(|| SpecError::UnknownShipped(name.to_string()))?;
        Spec::from_toml_str(text)
    }

    pub fn d_model(&self) -> usize {
        self.tokens.d_model
    }

    /// Width of the visual features the backbone must produce.
    pub fn visual_channels(&self) -> usize {
        match self.tokens.layout {
            Layout::Concat => self.tokens.d_model / 2,
            Layout::Add => self.tokens.d_model,
        }
    }

    pub fn head_dim(&self) -> usize {
        self.tokens.d_model / self.latent.heads
    }

    pub fn refinement_cnn(&self) -> &Cnn {
        self.refinement.cnn.as_ref().unwrap_or(&self.backbone)
    }

    /// Network input size for an image of `width × height`: longer side to
    /// `longer_side` (ties rounded to even, as Python's `round`), then each side floored
    /// to a multiple of `divisible_by`.
    pub fn input_size(&self, width: usize, height: usize) -> Result<InputSize, SizeError> {
        let inp = &self.input;
        let longer = width.max(height).max(1) as f64;
        let s = inp.longer_side as f64 / longer;
        let fit = |v: usize| {
            let r = (v as f64 * s).round_ties_even() as usize;
            r / inp.divisible_by * inp.divisible_by
        };
        let (rw, rh) = (fit(width), fit(height));
        if rw.min(rh) < inp.min_side {
            return Err(SizeError::TooSmall { width, height, rw, rh, min: inp.min_side });
        }
        if rw * rh > inp.max_pixels {
            return Err(SizeError::TooLarge { rw, rh, max: inp.max_pixels });
        }
        Ok(InputSize { width: rw, height: rh })
    }

    /// The refinement's input size for an image of `width × height` (see
    /// [`Refinement::longer_side`]); `None` when it refines on the network input.
    pub fn refinement_size(&self, width: usize, height: usize) -> Result<Option<InputSize>, SizeError> {
        let net = self.input_size(width, height)?;
        let Some(cap) = self.refinement.longer_side.filter(|_| self.refinement.enabled) else { return Ok(None) };
        let mut side = cap.min(width.max(height)).max(self.input.longer_side);
        let mut s = self.clone();
        loop {
            s.input.longer_side = side;
            match s.input_size(width, height) {
                Ok(size) => return Ok((size != net).then_some(size)),
                // Shrink towards the network's size until it fits `max_pixels`.
                Err(SizeError::TooLarge { .. }) if side > self.input.longer_side => {
                    side = (side * 15 / 16).max(self.input.longer_side)
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// The refinement window's side on features `ratio` times finer than the network
    /// input: the same reach in network pixels, kept odd.
    pub fn refinement_window(&self, ratio: f32) -> usize {
        let r = self.refinement.window / 2;
        2 * ((r as f32 * ratio.max(1.0)).round() as usize) + 1
    }

    pub fn schema(&self) -> Vec<TensorSpec> {
        schema(self)
    }

    /// Trainable parameters (BatchNorm running statistics excluded).
    pub fn parameter_count(&self) -> usize {
        self.schema().iter().filter(|t| t.trainable).map(TensorSpec::numel).sum()
    }

    /// Validate every field; all problems are reported at once.
    pub fn validate(&self) -> Result<(), SpecError> {
        let mut v = Validator::default();
        v.check(self);
        if v.errors.is_empty() {
            Ok(())
        } else {
            Err(SpecError::Invalid(v.errors))
        }
    }

    /// Multiply-adds × 2 of one forward for a source/target pair at this network input
    /// size with `queries` queries (in batches of L), by stage.
    pub fn flops(&self, size: InputSize, queries: usize) -> Flops {
        let (w, h) = (size.width, size.height);
        let cin = self.input.color.channels();
        let backbone = 2 * cnn_flops(&self.backbone, cin, w, h);
        let t = (w / TOKEN_STRIDE) * (h / TOKEN_STRIDE);
        let pe = {
            let mut f = 0;
            let mut a = 2;
            for &b in self.positional.hidden.iter().chain([self.positional.channels].iter()) {
                f += 2 * a * b;
                a = b;
            }
            2 * f * t
        };
        let l = self.latent.queries;
        let batches = queries.div_ceil(l).max(1);
        let n = self.latent.latents + l.min(queries.max(1));
        let d = self.tokens.d_model;
        let st = &self.structure;
        let ff = self.latent.mlp_hidden;
        let slin = |m: &Mask, o: usize, i: usize| {
            let blocks: usize = m.iter().flatten().map(|&b| b as usize).sum();
            2 * blocks * (o / 2) * (i / 2)
        };
        let qk = 2 * 2 * d * d;
        let vo = slin(&st.value, d, d) + slin(&st.output, d, d);
        let mlp = slin(&st.mlp_up, ff, d) + slin(&st.mlp_down, d, ff);
        let attn = |nq: usize, nk: usize| 4 * nq * nk * d;
        let lat = &self.latent;
        // Projections of the target alone are computed once per pair, not per batch.
        let mut target_proj = 0;
        let mut latent = 0;
        if lat.input_cross_attention {
            target_proj += t * (qk / 2 + slin(&st.value, d, d));
            latent += n * (qk / 2 + slin(&st.output, d, d) + mlp) + attn(n, t);
        }
        latent += lat.self_layers * (n * (qk + vo + mlp) + attn(n, n));
        if lat.output_cross_attention {
            target_proj += t * qk / 2;
            latent += t * slin(&st.output, d, d) + n * (qk / 2 + slin(&st.value, d, d)) + attn(t, n);
        }
        let corr = 2 * l.min(queries.max(1)) * t * d;
        let refinement = self.refinement_flops(size, self.refinement.window, queries);
        Flops { backbone: backbone + pe, latent: target_proj + batches * (latent + corr), refinement }
    }

    /// [`flops`](Self::flops) with the refinement on inputs of its own size `refine`
    /// ([`refinement_size`](Self::refinement_size)), its window scaled with them.
    pub fn flops_refined_at(&self, size: InputSize, refine: InputSize, queries: usize) -> Flops {
        let ratio = refine.width as f32 / size.width as f32;
        Flops { refinement: self.refinement_flops(refine, self.refinement_window(ratio), queries), ..self.flops(size, queries) }
    }

    fn refinement_flops(&self, size: InputSize, win: usize, queries: usize) -> usize {
        if !self.refinement.enabled {
            return 0;
        }
        let (w, h) = (size.width, size.height);
        let cnn = self.refinement_cnn();
        let mut f = 2 * cnn_flops(cnn, self.input.color.channels(), w, h);
        let mut stride = 1;
        for s in &cnn.stages {
            stride *= s.stride();
            f += 2 * 2 * (w / stride) * (h / stride) * s.channels() * self.refinement.fpn_channels;
        }
        f + 2 * queries * self.refinement.candidates * win * win * self.refinement.fpn_channels
    }

    /// A multi-line human summary: stages, token sizes, parameters.
    pub fn summary(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let inp = &self.input;
        let _ = writeln!(s, "spec: {}", self.name);
        let _ = writeln!(
            s,
            "input: {:?}, longer side {}, sides divisible by {}, min side {}, max {} px",
            inp.color, inp.longer_side, inp.divisible_by, inp.min_side, inp.max_pixels
        );
        let describe = |s: &mut String, label: &str, cnn: &Cnn| {
            let mut stride = 1;
            for (i, st) in cnn.stages.iter().enumerate() {
                stride *= st.stride();
                let what = match *st {
                    Stage::Conv { channels, kernel, stride } => {
                        format!("conv {kernel}x{kernel}/{stride} -> {channels}")
                    }
                    Stage::Residual { channels, blocks, stride } => {
                        format!("{blocks} basic blocks /{stride} -> {channels}")
                    }
                };
                let _ = writeln!(s, "{label}.stages.{i}: {what}  (1/{stride})");
            }
        };
        describe(&mut s, "backbone", &self.backbone);
        let _ = writeln!(
            s,
            "positional: MLP 2 -> {:?} -> {}",
            self.positional.hidden, self.positional.channels
        );
        let d = self.tokens.d_model;
        let _ = writeln!(
            s,
            "tokens: D = {d} ({:?}: visual {} + positional {}), 1/{TOKEN_STRIDE} resolution",
            self.tokens.layout,
            self.visual_channels(),
            if self.tokens.layout == Layout::Concat { d / 2 } else { 0 }
        );
        let st = &self.structure;
        let _ = writeln!(
            s,
            "structure: value {:?}, output {:?}, mlp_up {:?}, mlp_down {:?}, norm {:?}",
            st.value, st.output, st.mlp_up, st.mlp_down, st.norm
        );
        let l = &self.latent;
        let _ = writeln!(
            s,
            "latent: M = {} latents, L = {} queries, {} heads x {}, S = {} self-attention layers, MLP {}, input CA {}, output CA {}",
            l.latents, l.queries, l.heads, self.head_dim(), l.self_layers, l.mlp_hidden,
            l.input_cross_attention, l.output_cross_attention
        );
        let _ = writeln!(s, "head: dot product x {}, argmax", self.head.scale);
        if self.refinement.enabled {
            let r = &self.refinement;
            if r.cnn.is_some() {
                describe(&mut s, "refinement.cnn", self.refinement_cnn());
            } else {
                let _ = writeln!(s, "refinement.cnn: same stages as the backbone, own weights");
            }
            let at = match r.longer_side {
                Some(side) => format!("on its own input (longer side up to {side}, the window scaled with it)"),
                None => "at the network input's resolution".to_string(),
            };
            let pick = match r.argmax {
                WindowArgmax::Dot => "dot",
                WindowArgmax::MaxNorm => "max-norm",
            };
            let _ = writeln!(s, "refinement: FPN -> {} channels {at}, window {}x{} ({pick} argmax)", r.fpn_channels, r.window, r.window);
        } else {
            let _ = writeln!(s, "refinement: disabled");
        }
        let schema = self.schema();
        let _ = writeln!(s, "weight tensors: {}", schema.len());
        if let Ok(size) = self.input_size(640, 480) {
            let f = self.flops(size, (size.width / 8) * (size.height / 8));
            let _ = writeln!(
                s,
                "flops for 640x480 -> {}x{} with the stride-8 grid: backbone+PE {:.1} G, latent {:.1} G, refinement {:.1} G",
                size.width, size.height, f.backbone as f64 * 1e-9, f.latent as f64 * 1e-9, f.refinement as f64 * 1e-9
            );
        }
        let _ = writeln!(s, "parameters: {}", self.parameter_count());
        s
    }
}

/// The sizes generated kernels are specialised to: everything static in a spec that the
/// kernels' loops depend on (the spatial size stays dynamic).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct StaticSizes {
    pub d_model: usize,
    pub heads: usize,
    pub head_dim: usize,
    pub mlp_hidden: usize,
    pub latents: usize,
    pub queries: usize,
}

impl StaticSizes {
    pub fn of(spec: &Spec) -> StaticSizes {
        StaticSizes {
            d_model: spec.d_model(),
            heads: spec.latent.heads,
            head_dim: spec.head_dim(),
            mlp_hidden: spec.latent.mlp_hidden,
            latents: spec.latent.latents,
            queries: spec.latent.queries,
        }
    }
}

/// FLOPs of one pair, by stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Flops {
    pub backbone: usize,
    pub latent: usize,
    pub refinement: usize,
}

impl Flops {
    pub fn total(&self) -> usize {
        self.backbone + self.latent + self.refinement
    }
}

fn cnn_flops(cnn: &Cnn, cin: usize, w: usize, h: usize) -> usize {
    let mut c = cin;
    let mut stride = 1;
    let mut f = 0;
    for st in &cnn.stages {
        match *st {
            Stage::Conv { channels, kernel, stride: s } => {
                stride *= s;
                f += 2 * (w / stride) * (h / stride) * c * channels * kernel * kernel;
            }
            Stage::Residual { channels, blocks, stride: s } => {
                stride *= s;
                let px = (w / stride) * (h / stride);
                f += 2 * px * (c * channels * 9 + channels * channels * 9);
                if s != 1 || c != channels {
                    f += 2 * px * c * channels;
                }
                f += (blocks - 1) * 2 * px * 2 * channels * channels * 9;
            }
        }
        c = st.channels();
    }
    f
}

fn parse_error(text: &str, e: &toml::de::Error) -> SpecError {
    let at = e
        .span()
        .map(|sp| {
            let line = text[..sp.start.min(text.len())].matches('\n').count() + 1;
            format!(" (line {line})")
        })
        .unwrap_or_default();
    SpecError::Parse(format!("{}{at}", e.message().replace('\n', " ")))
}

#[derive(Default)]
struct Validator {
    errors: Vec<FieldError>,
}

impl Validator {
    fn err(&mut self, field: impl Into<String>, message: impl Into<String>) {
        self.errors.push(FieldError { field: field.into(), message: message.into() });
    }

    fn positive_finite(&mut self, field: &str, v: f64) {
        if !(v.is_finite() && v > 0.0) {
            self.err(field, format!("must be a positive finite number, got {v}"));
        }
    }

    fn check(&mut self, s: &Spec) {
        if s.name.is_empty()
            || !s.name.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-' || c == '_')
        {
            self.err("name", format!("`{}` must be non-empty and use only [a-z0-9_-]", s.name));
        }
        let d = s.tokens.d_model;
        if d == 0 || !d.is_multiple_of(2) {
            self.err("tokens.d_model", format!("D = {d} must be a positive even number (two halves)"));
        }
        let visual = s.visual_channels();

        // input
        let inp = &s.input;
        let nc = inp.color.channels();
        if inp.mean.len() != nc {
            self.err("input.mean", format!("needs {nc} values for {:?}, got {}", inp.color, inp.mean.len()));
        }
        if inp.std.len() != nc {
            self.err("input.std", format!("needs {nc} values for {:?}, got {}", inp.color, inp.std.len()));
        }
        for (i, &v) in inp.std.iter().enumerate() {
            self.positive_finite(&format!("input.std[{i}]"), v);
        }
        for (i, &v) in inp.mean.iter().enumerate() {
            if !v.is_finite() {
                self.err(format!("input.mean[{i}]"), "must be finite");
            }
        }
        self.positive_finite("input.scale", inp.scale);

        // CNNs
        let bstride = self.cnn("backbone", &s.backbone);
        if bstride != TOKEN_STRIDE {
            self.err(
                "backbone.stages",
                format!("strides multiply to {bstride}, but tokens are at 1/{TOKEN_STRIDE} resolution"),
            );
        }
        if let Some(last) = s.backbone.stages.last() {
            if last.channels() != visual {
                self.err(
                    format!("backbone.stages.{}.channels", s.backbone.stages.len() - 1),
                    format!("is {}, but the {:?} layout with D = {d} needs {visual} visual channels", last.channels(), s.tokens.layout),
                );
            }
        }
        let mut need_div = bstride;
        if s.refinement.enabled {
            if let Some(cnn) = &s.refinement.cnn {
                need_div = need_div.max(self.cnn("refinement.cnn", cnn));
            }
            let r = &s.refinement;
            if r.window == 0 || r.window.is_multiple_of(2) {
                self.err("refinement.window", format!("must be odd, got {}", r.window));
            }
            if r.fpn_channels == 0 {
                self.err("refinement.fpn_channels", "must be positive");
            }
            self.positive_finite("refinement.scale", r.scale);
            if let Some(w) = r.rank_scale {
                self.positive_finite("refinement.rank_scale", w);
            }
            if let Some(w) = r.back_rank_scale {
                self.positive_finite("refinement.back_rank_scale", w);
            }
            if 2 * r.edge_snap >= r.window {
                self.err("refinement.edge_snap", format!("must be under half the window ({}), got {}", r.window, r.edge_snap));
            }
            if !(1..=7).contains(&r.candidates) {
                // The engine's one-pass selection keeps 9(k-1)+1 <= 64 cells.
                self.err("refinement.candidates", format!("must be 1 to 7, got {}", r.candidates));
            } else {
                // Each pick rules out at most 9 cells, so 9(k-1)+1 cells always hold k picks:
                // every query then has exactly k candidates, which the engine relies on.
                let side = s.input.min_side / TOKEN_STRIDE;
                let need = 9 * (r.candidates - 1) + 1;
                if side * side < need {
                    self.err("refinement.candidates", format!("{} candidates need a token grid of at least {need} cells; input.min_side {} gives {side}x{side}", r.candidates, s.input.min_side));
                }
            }
            if let Some(side) = r.longer_side {
                if side < s.input.longer_side {
                    self.err("refinement.longer_side", format!("must be at least input.longer_side ({}), got {side}", s.input.longer_side));
                }
            }
        }
        if inp.divisible_by == 0 || !inp.divisible_by.is_multiple_of(need_div.max(1)) {
            self.err(
                "input.divisible_by",
                format!("is {}, must be a positive multiple of the CNN stride {need_div}", inp.divisible_by),
            );
        }
        if inp.min_side < inp.divisible_by.max(1) {
            self.err("input.min_side", format!("is {}, must be at least input.divisible_by", inp.min_side));
        }
        if inp.longer_side < inp.min_side {
            self.err("input.longer_side", "must be at least input.min_side");
        }
        if inp.max_pixels < inp.longer_side * inp.min_side {
            self.err("input.max_pixels", "must admit at least longer_side x min_side");
        }

        // positional encoding
        let pe_needed = match s.tokens.layout {
            Layout::Concat => d / 2,
            Layout::Add => d,
        };
        if s.positional.channels != pe_needed {
            self.err(
                "positional.channels",
                format!("is {}, the {:?} layout with D = {d} needs {pe_needed}", s.positional.channels, s.tokens.layout),
            );
        }
        for (i, &h) in s.positional.hidden.iter().enumerate() {
            if h == 0 {
                self.err(format!("positional.hidden[{i}]"), "must be positive");
            }
        }

        // structure
        let st = &s.structure;
        for (field, m) in [
            ("structure.value", &st.value),
            ("structure.output", &st.output),
            ("structure.mlp_up", &st.mlp_up),
            ("structure.mlp_down", &st.mlp_down),
        ] {
            if m.len() != 2 || m.iter().any(|r| r.len() != 2) {
                self.err(field, format!("must be a 2x2 block mask like [[1,1],[0,1]], got {m:?}"));
                continue;
            }
            if m.iter().flatten().any(|&b| b > 1) {
                self.err(field, format!("entries must be 0 or 1, got {m:?}"));
                continue;
            }
            for (o, row) in m.iter().enumerate() {
                if row.iter().all(|&b| b == 0) {
                    let half = ["visual", "positional"][o];
                    self.err(field, format!("the {half} output block reads no input block: {m:?}"));
                }
            }
            if s.tokens.layout == Layout::Add && m.iter().flatten().any(|&b| b == 0) {
                self.err(field, "the add layout has no halves: the mask must be [[1,1],[1,1]]");
            }
        }
        if s.tokens.layout == Layout::Add && st.norm == NormKind::Split {
            self.err("structure.norm", "the add layout has no halves: use \"full\"");
        }

        // latent stack
        let l = &s.latent;
        if l.heads == 0 || !(d / 2).is_multiple_of(l.heads) {
            self.err(
                "latent.heads",
                format!("{} heads must divide each half (D/2 = {}) evenly", l.heads, d / 2),
            );
        }
        if l.queries == 0 {
            self.err("latent.queries", "L must be at least 1");
        }
        if l.mlp_hidden == 0 || !l.mlp_hidden.is_multiple_of(2) {
            self.err("latent.mlp_hidden", format!("must be positive and even (two halves), got {}", l.mlp_hidden));
        }
        self.positive_finite("latent.norm_eps", l.norm_eps);
        self.positive_finite("head.scale", s.head.scale);
        if !(1..=16).contains(&s.head.contexts) {
            self.err("head.contexts", format!("must be 1 to 16, got {}", s.head.contexts));
        }
    }

    /// Checks one CNN and returns its total stride.
    fn cnn(&mut self, p: &str, cnn: &Cnn) -> usize {
        if cnn.stages.is_empty() {
            self.err(format!("{p}.stages"), "needs at least one stage");
        }
        let mut stride = 1usize;
        for (i, st) in cnn.stages.iter().enumerate() {
            let f = format!("{p}.stages.{i}");
            if st.channels() == 0 {
                self.err(format!("{f}.channels"), "must be positive");
            }
            if !matches!(st.stride(), 1 | 2) {
                self.err(format!("{f}.stride"), format!("must be 1 or 2, got {}", st.stride()));
            }
            match *st {
                Stage::Conv { kernel, .. } if kernel == 0 || kernel % 2 == 0 => {
                    self.err(format!("{f}.kernel"), format!("must be odd, got {kernel}"));
                }
                Stage::Residual { blocks: 0, .. } => {
                    self.err(format!("{f}.blocks"), "must be at least 1");
                }
                _ => {}
            }
            stride = stride.saturating_mul(st.stride().max(1));
        }
        stride
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_specs_validate() {
        for (name, _) in SHIPPED {
            let s = Spec::shipped(name).unwrap();
            assert!(s.parameter_count() > 0);
        }
    }

    #[test]
    fn input_size_follows_the_rule() {
        let s = Spec::shipped("sam").unwrap();
        // 1024x768 -> longer side 640: 640x480.
        assert_eq!(s.input_size(1024, 768).unwrap(), InputSize { width: 640, height: 480 });
        // 800x533: s = 0.8, 426.4 -> 426 -> floored to a multiple of 8: 424.
        assert_eq!(s.input_size(800, 533).unwrap(), InputSize { width: 640, height: 424 });
        assert!(matches!(s.input_size(4000, 10), Err(SizeError::TooSmall { .. })));
    }
}
