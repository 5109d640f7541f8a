//! The spec as written in TOML. Every struct rejects unknown keys, so a typo is an
//! error that names the key instead of a silently ignored setting.

use serde::{Deserialize, Serialize};

/// A whole SAM graph: preprocessing, both CNNs, the latent stack and the heads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Spec {
    /// Short name, used in kernel and file names (`[a-z0-9_-]+`).
    pub name: String,
    pub input: Input,
    pub backbone: Cnn,
    pub positional: Positional,
    pub tokens: Tokens,
    pub structure: Structure,
    pub latent: Latent,
    pub head: Head,
    pub refinement: Refinement,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Color {
    Grey,
    Rgb,
}

impl Color {
    pub fn channels(self) -> usize {
        match self {
            Color::Grey => 1,
            Color::Rgb => 3,
        }
    }
}

/// Preprocessing: `x = (pixel * scale - mean[c]) / std[c]`, after resizing so that the
/// longer side is `longer_side` and both sides are floored to a multiple of `divisible_by`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Input {
    pub color: Color,
    pub scale: f64,
    /// One value per channel.
    pub mean: Vec<f64>,
    /// One value per channel, all positive.
    pub std: Vec<f64>,
    pub longer_side: usize,
    pub divisible_by: usize,
    /// The smallest side (after resizing) the network accepts.
    pub min_side: usize,
    /// The largest network input, in pixels; larger inputs are an error, not an OOM.
    pub max_pixels: usize,
}

/// A plain CNN: a list of stages applied in order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Cnn {
    pub stages: Vec<Stage>,
    /// Whether the last residual block ends with a ReLU (the paper removes it).
    pub last_relu: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum Stage {
    /// conv (no bias) → BatchNorm → ReLU; padding `kernel / 2`.
    Conv { channels: usize, kernel: usize, stride: usize },
    /// `blocks` ResNet basic blocks; the first has the stride and, when the stride or the
    /// width changes, a 1×1 conv + BatchNorm downsample on the shortcut.
    Residual { channels: usize, blocks: usize, stride: usize },
}

impl Stage {
    pub fn channels(&self) -> usize {
        match *self {
            Stage::Conv { channels, .. } | Stage::Residual { channels, .. } => channels,
        }
    }
    pub fn stride(&self) -> usize {
        match *self {
            Stage::Conv { stride, .. } | Stage::Residual { stride, .. } => stride,
        }
    }
}

/// SuperGlue-style MLP from the normalised (x, y) of a token's cell centre.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Positional {
    /// Hidden widths; each hidden layer is Linear → ReLU.
    pub hidden: Vec<usize>,
    /// Output width (the last layer is a plain Linear).
    pub channels: usize,
    pub normalization: PosNorm,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PosNorm {
    /// SuperGlue's `normalize_keypoints`: `(p - (W/2, H/2)) / (0.7 * max(W, H))`, with W, H
    /// the network input size in pixels and p the pixel position of the cell centre.
    Superglue,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    /// `[visual (D/2) | positional (D/2)]`, the paper's model.
    Concat,
    /// Ablation: positional encoding added to D visual channels.
    Add,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Tokens {
    /// Token width D.
    pub d_model: usize,
    pub layout: Layout,
}

/// A 2×2 block mask over (visual, positional) blocks: `mask[out][in] == 1` means the
/// output block reads the input block. `[[1,1],[0,1]]` keeps positional outputs free of
/// visual inputs.
pub type Mask = Vec<Vec<u8>>;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NormKind {
    /// One LayerNorm per half, so the positional half never sees visual statistics.
    Split,
    /// Ablation: one LayerNorm over the whole token.
    Full,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Structure {
    pub value: Mask,
    pub output: Mask,
    pub mlp_up: Mask,
    pub mlp_down: Mask,
    pub norm: NormKind,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Gelu,
    Relu,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Latent {
    /// M learned latents (0: the ablation without them).
    pub latents: usize,
    /// L queries per batch.
    pub queries: usize,
    pub heads: usize,
    /// S self-attention layers.
    pub self_layers: usize,
    pub mlp_hidden: usize,
    pub activation: Activation,
    pub norm_eps: f64,
    pub input_cross_attention: bool,
    /// Ablation switch: without it the maps are dot products with the raw target tokens.
    pub output_cross_attention: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Head {
    /// Correspondence map `C[i, t] = scale * <h_i, H_out[t]>`; argmax does not depend on it,
    /// the loss does.
    pub scale: f64,
    /// Each query's map is the mean of its maps in this many batch contexts: the matcher
    /// runs its queries in as many shuffles (the first the paper's), and the queries of a
    /// batch attend to each other, so one shuffle's maps depend on it. Not in the paper
    /// (1, the default): averaging removes most of that dependence, so that on a pair
    /// matched with itself a query's back-match replays its forward match.
    #[serde(default = "one")]
    pub contexts: usize,
}

/// Upsampling of a feature map by an integer factor.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Upsample {
    /// Each coarse pixel repeated over its block (the FPN paper's choice).
    #[default]
    Nearest,
    /// Bilinear with half-pixel centres (PyTorch's `align_corners = False`): smooth, so
    /// that the refinement's window scores do not tie across a coarse pixel's block.
    Bilinear,
}

/// How the refinement picks its pixel in the window.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WindowArgmax {
    /// The highest dot product with the query's descriptor (the paper's).
    #[default]
    Dot,
    /// The highest dot divided by the larger of the two feature norms (the query's and
    /// the target pixel's): the cosine times the smaller norm. The query's own feature
    /// wins over any pixel merely larger along it (an image matched with itself refines to
    /// the query's pixel), and a weak pixel pointing its way still ranks below a strong
    /// one. The logit that ranks candidates is that score times the query's norm,
    /// `dot · min(1, |q| / |t|)` (the dot's scale; the query's own pixel scores `|q|²`,
    /// the most any pixel can).
    MaxNorm,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Refinement {
    /// Ablation switch: without it matches are the coarse cell centres.
    pub enabled: bool,
    /// Side of the square window around the coarse match (odd).
    pub window: usize,
    /// FPN output width.
    pub fpn_channels: usize,
    /// Scale of the window correlation (for the loss).
    pub scale: f64,
    /// How the FPN's top-down pass upsamples its coarser levels (absent: nearest).
    #[serde(default)]
    pub fpn_upsample: Upsample,
    /// The refinement CNN's stages; absent means the same stages as the backbone (the
    /// paper: "the previous CNN backbone is used for refinement"), with its own weights.
    #[serde(default)]
    pub cnn: Option<Cnn>,
    /// The refinement's own input: the image resized to this longer side, but never past
    /// the original's nor under the network input's (absent: the network input). The paper
    /// refines at full resolution; a matcher trained small can refine on a finer copy. The
    /// window then grows with the ratio, keeping its reach in network pixels.
    #[serde(default)]
    pub longer_side: Option<usize>,
    /// Refine the correspondence map's best `candidates` cells (greedy, none beside another
    /// taken) and keep the one with the highest map logit + refinement logit (the window's
    /// best score × `scale`): not in the paper, which refines the argmax alone (1, the
    /// default). At most 7.
    #[serde(default = "one")]
    pub candidates: usize,
    /// The window's argmax (absent: the dot product's).
    #[serde(default)]
    pub argmax: WindowArgmax,
    /// The weight of the refinement logit (the window's best score on the dot's scale)
    /// where it ranks the candidates against their map logits (absent: `scale`).
    #[serde(default)]
    pub rank_scale: Option<f64>,
    /// The same weight in the matcher's back passes, which only check a forward match (the
    /// mutual check's; absent: `rank_scale`). Not in the paper, like the ranking itself.
    #[serde(default)]
    pub back_rank_scale: Option<f64>,
    /// A window that stops at most this many pixels (of the refinement's features) short of
    /// an image edge is moved onto it, the same size (absent: 0, never): a match at the
    /// edge is otherwise out of reach of a window centred on the cell beside the edge's.
    #[serde(default)]
    pub edge_snap: usize,
}

impl Refinement {
    /// The weight of the refinement logit in the candidates' ranking.
    pub fn rank_scale(&self) -> f64 {
        self.rank_scale.unwrap_or(self.scale)
    }

    /// That weight in the matcher's back passes.
    pub fn back_rank_scale(&self) -> f64 {
        self.back_rank_scale.unwrap_or(self.rank_scale())
    }
}

fn one() -> usize {
    1
}
