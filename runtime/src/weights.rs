//! Weights files: safetensors checked against a spec's weight schema.
//!
//! Checking never stops at the first problem: one error lists every missing, unexpected,
//! wrongly shaped, wrongly typed and non-finite tensor, so a user fixes a file in one go.
//! This module does not depend on candle: the engine and the reference graph share it.

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::path::Path;

use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use sam_spec::{Spec, TensorSpec};

/// One thing wrong with a weights file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum WeightProblem {
    Missing { name: String, shape: Vec<usize> },
    Unexpected { name: String },
    Shape { name: String, expected: Vec<usize>, found: Vec<usize> },
    DType { name: String, expected: String, found: String },
    NonFinite { name: String, count: usize },
}

impl fmt::Display for WeightProblem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            WeightProblem::Missing { name, shape } => write!(f, "missing `{name}` {shape:?}"),
            WeightProblem::Unexpected { name } => write!(f, "unexpected `{name}`"),
            WeightProblem::Shape { name, expected, found } => {
                write!(f, "`{name}` has shape {found:?}, expected {expected:?}")
            }
            WeightProblem::DType { name, expected, found } => {
                write!(f, "`{name}` is {found}, expected {expected}")
            }
            WeightProblem::NonFinite { name, count } => {
                write!(f, "`{name}` has {count} NaN or infinite values")
            }
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("cannot read weights {path}: {message}")]
    Io { path: String, message: String },
    #[error("weights are not a valid safetensors file: {0}")]
    Format(String),
    #[error("weights do not match spec `{spec}` ({} problems): {}", .problems.len(), join(.problems))]
    Mismatch { spec: String, problems: Vec<WeightProblem> },
}

fn join(p: &[WeightProblem]) -> String {
    p.iter().map(|p| p.to_string()).collect::<Vec<_>>().join("; ")
}

/// A checked set of f32 tensors, by name (row-major data).
#[derive(Debug, Clone, PartialEq)]
pub struct Weights {
    pub tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
}

impl Weights {
    /// Parse and check safetensors bytes against the spec's schema.
    pub fn from_bytes(spec: &Spec, bytes: &[u8]) -> Result<Weights, WeightsError> {
        let st = SafeTensors::deserialize(bytes).map_err(|e| WeightsError::Format(e.to_string()))?;
        let schema = spec.schema();
        check(spec, &schema, &st)?;
        let mut tensors = BTreeMap::new();
        for t in &schema {
            let view = st.tensor(&t.name).map_err(|e| WeightsError::Format(e.to_string()))?;
            tensors.insert(t.name.clone(), (t.shape.clone(), to_f32(view.data())));
        }
        Ok(Weights { tensors })
    }

    pub fn load(spec: &Spec, path: impl AsRef<Path>) -> Result<Weights, WeightsError> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| WeightsError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Weights::from_bytes(spec, &bytes)
    }

    /// The element-wise mean of weight sets of one spec (checkpoint averaging, BatchNorm
    /// statistics included); `None` if `all` is empty or their names or shapes differ.
    pub fn mean(all: &[Weights]) -> Option<Weights> {
        let first = all.first()?;
        let same = |w: &Weights| w.tensors.len() == first.tensors.len() && w.tensors.iter().zip(&first.tensors).all(|(a, b)| a.0 == b.0 && a.1 .0 == b.1 .0);
        if !all.iter().all(same) {
            return None;
        }
        let n = all.len() as f64;
        let tensors = first
            .tensors
            .iter()
            .map(|(name, (shape, v))| {
                let mut acc = vec![0f64; v.len()];
                for w in all {
                    for (a, x) in acc.iter_mut().zip(&w.tensors[name].1) {
                        *a += *x as f64;
                    }
                }
                (name.clone(), (shape.clone(), acc.into_iter().map(|a| (a / n) as f32).collect()))
            })
            .collect();
        Some(Weights { tensors })
    }

    /// Serialise as safetensors, with the spec name in the metadata.
    pub fn to_bytes(&self, spec_name: &str) -> Result<Vec<u8>, WeightsError> {
        let meta: HashMap<String, String> = [("spec".to_string(), spec_name.to_string())].into();
        serialize_f32(self.tensors.iter().map(|(n, (s, d))| (n.as_str(), s.as_slice(), d.as_slice())), meta)
            .map_err(WeightsError::Format)
    }

    pub fn save(&self, spec_name: &str, path: impl AsRef<Path>) -> Result<(), WeightsError> {
        let path = path.as_ref();
        let bytes = self.to_bytes(spec_name)?;
        std::fs::write(path, bytes).map_err(|e| WeightsError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        })
    }
}

/// Named f32 tensors and metadata as safetensors bytes (weights files, checkpoints).
pub fn serialize_f32<'a>(
    tensors: impl IntoIterator<Item = (&'a str, &'a [usize], &'a [f32])>,
    meta: HashMap<String, String>,
) -> Result<Vec<u8>, String> {
    let bytes: Vec<(&str, &[usize], Vec<u8>)> =
        tensors.into_iter().map(|(n, s, d)| (n, s, d.iter().flat_map(|v| v.to_le_bytes()).collect())).collect();
    let views = bytes
        .iter()
        .map(|(n, s, d)| TensorView::new(Dtype::F32, s.to_vec(), d).map(|v| (n.to_string(), v)))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| e.to_string())?;
    safetensors::serialize(views, Some(meta)).map_err(|e| e.to_string())
}

/// Little-endian f32 data of a safetensors tensor.
pub fn to_f32(bytes: &[u8]) -> Vec<f32> {
    bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

fn check(spec: &Spec, schema: &[TensorSpec], st: &SafeTensors) -> Result<(), WeightsError> {
    let mut problems = Vec::new();
    let mut expected: HashMap<&str, &TensorSpec> = HashMap::new();
    for t in schema {
        expected.insert(t.name.as_str(), t);
    }
    let mut names: Vec<String> = st.names().into_iter().map(|s| s.to_string()).collect();
    names.sort();
    for name in &names {
        if !expected.contains_key(name.as_str()) {
            problems.push(WeightProblem::Unexpected { name: name.clone() });
        }
    }
    for t in schema {
        let Ok(view) = st.tensor(&t.name) else {
            problems.push(WeightProblem::Missing { name: t.name.clone(), shape: t.shape.clone() });
            continue;
        };
        if view.dtype() != Dtype::F32 {
            problems.push(WeightProblem::DType {
                name: t.name.clone(),
                expected: t.dtype.as_str().to_string(),
                found: format!("{:?}", view.dtype()).to_lowercase(),
            });
            continue;
        }
        if view.shape() != t.shape.as_slice() {
            problems.push(WeightProblem::Shape {
                name: t.name.clone(),
                expected: t.shape.clone(),
                found: view.shape().to_vec(),
            });
            continue;
        }
        let bad = to_f32(view.data()).iter().filter(|v| !v.is_finite()).count();
        if bad > 0 {
            problems.push(WeightProblem::NonFinite { name: t.name.clone(), count: bad });
        }
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(WeightsError::Mismatch { spec: spec.name.clone(), problems })
    }
}

/// Deterministic initial weights for training from scratch, following the schema's
/// initialisers. Each tensor draws from its own stream, keyed by seed and name, so adding a
/// tensor to a spec does not change the others.
pub fn init(spec: &Spec, seed: u64) -> Weights {
    use sam_spec::Init;
    let mut tensors = BTreeMap::new();
    for t in spec.schema() {
        let mut rng = SplitMix::new(seed ^ fnv1a(t.name.as_bytes()));
        let n = t.numel();
        let data: Vec<f32> = match t.init {
            Init::Zeros => vec![0.0; n],
            Init::Ones => vec![1.0; n],
            Init::Normal { std } => (0..n).map(|_| (rng.normal() * std) as f32).collect(),
            Init::Uniform { bound } => {
                (0..n).map(|_| ((rng.uniform() * 2.0 - 1.0) * bound) as f32).collect()
            }
        };
        tensors.insert(t.name, (t.shape, data));
    }
    Weights { tensors }
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
}

/// splitmix64: tiny, seedable, and good enough for initialisation and data augmentation.
#[derive(Debug, Clone)]
pub struct SplitMix(u64);

impl SplitMix {
    pub fn new(seed: u64) -> SplitMix {
        SplitMix(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform();
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}
