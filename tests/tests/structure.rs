//! Structure on the reference graph: changing the visual half of a structured layer's
//! input leaves the positional half of its output bit-identical (attention layers with
//! their coefficients held), and so does replacing every visual feature over the whole
//! latent stack. Dense controls show the same comparisons do fail when the structure is
//! absent.

mod common;

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, D};
use candle_nn::VarBuilder;
use proptest::prelude::*;
use sam_runtime::reference::{self, AttentionBlock, Mlp, Norm, StructuredLinear};
use sam_runtime::weights::SplitMix;
use sam_spec::{Activation, NormKind, Spec};

const STRUCTURED: [[u8; 2]; 2] = [[1, 1], [0, 1]];
const DENSE: [[u8; 2]; 2] = [[1, 1], [1, 1]];

fn mask(m: [[u8; 2]; 2]) -> Vec<Vec<u8>> {
    m.iter().map(|r| r.to_vec()).collect()
}

fn random(rng: &mut SplitMix, shape: &[usize]) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.normal() as f32).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// `x` with its first `half` columns replaced by fresh random values.
fn replace_visual(x: &Tensor, half: usize, rng: &mut SplitMix) -> Tensor {
    let (n, d) = x.dims2().unwrap();
    let vis = random(rng, &[n, half]);
    Tensor::cat(&[vis, x.narrow(1, half, d - half).unwrap()], 1).unwrap()
}

fn positional(x: &Tensor, half: usize) -> Vec<f32> {
    let d = x.dim(D::Minus1).unwrap();
    x.narrow(D::Minus1, half, d - half).unwrap().flatten_all().unwrap().to_vec1().unwrap()
}

fn vb(tensors: HashMap<String, Tensor>) -> VarBuilder<'static> {
    VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu)
}

fn structured_linear(m: [[u8; 2]; 2], out: [usize; 2], inp: [usize; 2], rng: &mut SplitMix) -> (StructuredLinear, HashMap<String, Tensor>) {
    let mut t = HashMap::new();
    for o in 0..2 {
        for i in 0..2 {
            if m[o][i] == 1 {
                t.insert(sam_spec::BLOCK_NAMES[o][i].to_string(), random(rng, &[out[o], inp[i]]));
            }
        }
    }
    t.insert("bias".into(), random(rng, &[out[0] + out[1]]));
    (StructuredLinear::new(vb(t.clone()), &mask(m), out, inp).unwrap(), t)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Structured linear: positional outputs ignore visual inputs, and the values equal a
    /// scalar oracle over the kept blocks (shapes include 1 and odd sizes).
    #[test]
    fn structured_linear_keeps_positional_outputs_visual_free(
        n in 1usize..9, iv in 1usize..37, ip in 1usize..37, ov in 1usize..37, op in 1usize..37, seed in any::<u64>()
    ) {
        let mut rng = SplitMix::new(seed);
        let (lin, w) = structured_linear(STRUCTURED, [ov, op], [iv, ip], &mut rng);
        let x = random(&mut rng, &[n, iv + ip]);
        let y = lin.forward(&x).unwrap();
        let y2 = lin.forward(&replace_visual(&x, iv, &mut rng)).unwrap();
        prop_assert_eq!(positional(&y, ov), positional(&y2, ov));

        // Scalar oracle.
        let xv: Vec<Vec<f32>> = x.to_vec2().unwrap();
        let yv: Vec<Vec<f32>> = y.to_vec2().unwrap();
        let b: Vec<f32> = w["bias"].to_vec1().unwrap();
        let block = |name: &str| -> Vec<Vec<f32>> { w[name].to_vec2().unwrap() };
        let (vv, vp, pp) = (block("w_vv"), block("w_vp"), block("w_pp"));
        for r in 0..n {
            for o in 0..ov + op {
                let mut acc = b[o] as f64;
                if o < ov {
                    for i in 0..iv { acc += (vv[o][i] * xv[r][i]) as f64; }
                    for i in 0..ip { acc += (vp[o][i] * xv[r][iv + i]) as f64; }
                } else {
                    for i in 0..ip { acc += (pp[o - ov][i] * xv[r][iv + i]) as f64; }
                }
                prop_assert!((acc - yv[r][o] as f64).abs() < 1e-4 * (1.0 + acc.abs()), "{} vs {}", acc, yv[r][o]);
            }
        }
    }

    /// Split norm and structured MLP.
    #[test]
    fn split_norm_and_mlp_keep_positional_halves(n in 1usize..9, half in 1usize..33, f in 1usize..33, seed in any::<u64>()) {
        let mut rng = SplitMix::new(seed);
        let d = 2 * half;
        let mut t = HashMap::new();
        for h in ["vis", "pos"] {
            t.insert(format!("{h}.weight"), random(&mut rng, &[half]));
            t.insert(format!("{h}.bias"), random(&mut rng, &[half]));
        }
        let norm = Norm::new(vb(t), NormKind::Split, d, 1e-5).unwrap();
        let x = random(&mut rng, &[n, d]);
        let x2 = replace_visual(&x, half, &mut rng);
        prop_assert_eq!(positional(&norm.forward(&x).unwrap(), half), positional(&norm.forward(&x2).unwrap(), half));

        let mut t = HashMap::new();
        for (p, out, inp) in [("up", [f, f], [half, half]), ("down", [half, half], [f, f])] {
            let (_, w) = structured_linear(STRUCTURED, out, inp, &mut rng);
            for (k, v) in w { t.insert(format!("{p}.{k}"), v); }
        }
        let mlp = Mlp::new(vb(t), &mask(STRUCTURED), &mask(STRUCTURED), d, 2 * f, Activation::Gelu).unwrap();
        prop_assert_eq!(positional(&mlp.forward(&x).unwrap(), half), positional(&mlp.forward(&x2).unwrap(), half));
    }
}

#[test]
fn dense_controls_do_leak() {
    let mut rng = SplitMix::new(11);
    let (lin, _) = structured_linear(DENSE, [8, 8], [8, 8], &mut rng);
    let x = random(&mut rng, &[4, 16]);
    let x2 = replace_visual(&x, 8, &mut rng);
    assert_ne!(positional(&lin.forward(&x).unwrap(), 8), positional(&lin.forward(&x2).unwrap(), 8));

    let mut t = HashMap::new();
    t.insert("weight".into(), random(&mut rng, &[16]));
    t.insert("bias".into(), random(&mut rng, &[16]));
    let full = Norm::new(vb(t), NormKind::Full, 16, 1e-5).unwrap();
    assert_ne!(positional(&full.forward(&x).unwrap(), 8), positional(&full.forward(&x2).unwrap(), 8));
}

struct Fixture {
    spec: Spec,
    vb: VarBuilder<'static>,
    queries: Tensor,
    target: Tensor,
    latents: Tensor,
}

fn fixture(spec: Spec) -> Fixture {
    let (sam, w) = common::model(&spec, 5);
    let src = common::real_image(&spec, "homography/graf/1.png", (150, 120, 320, 240));
    let tgt = common::real_image(&spec, "homography/graf/2.png", (150, 120, 320, 240));
    let es = sam.encode(&src).unwrap();
    let et = sam.encode(&tgt).unwrap();
    let qs: Vec<[usize; 2]> = (0..24).map(|i| [(i * 29) % es.width, (i * 17) % es.height]).collect();
    let queries = sam.descriptors(&es, &qs).unwrap();
    let latents = sam.stack().latents().unwrap().clone();
    Fixture { vb: reference::var_builder(&w, &Device::Cpu).unwrap(), spec, queries, target: et.tokens, latents }
}

#[test]
fn every_attention_layer_keeps_positional_halves_with_coefficients_held() {
    let f = fixture(common::tiny_spec(128));
    let half = f.spec.d_model() / 2;
    let mut rng = SplitMix::new(99);
    let x = Tensor::cat(&[&f.latents, &f.queries], 0).unwrap();
    let vbl = f.vb.pp("latent");
    let mut layers = vec![("input_ca".to_string(), true, false)];
    for s in 0..f.spec.latent.self_layers {
        layers.push((format!("self.{s}"), true, true));
    }
    layers.push(("output_ca".to_string(), false, false));
    for (name, with_mlp, is_self) in layers {
        let block = AttentionBlock::new(vbl.pp(&name), &f.spec, with_mlp).unwrap();
        // Queries and keys/values of this layer: self-attention reads x, cross-attention
        // reads the target (input CA) or is read by it (output CA).
        let (q, kv) = match (name.as_str(), is_self) {
            ("input_ca", _) => (x.clone(), f.target.clone()),
            ("output_ca", _) => (f.target.clone(), x.clone()),
            _ => (x.clone(), x.clone()),
        };
        let (y, coeff) = block.forward(&q, &kv, None).unwrap();
        let q2 = replace_visual(&q, half, &mut rng);
        let kv2 = if is_self { q2.clone() } else { replace_visual(&kv, half, &mut rng) };
        let (y_held, _) = block.forward(&q2, &kv2, Some(&coeff)).unwrap();
        assert_eq!(positional(&y, half), positional(&y_held, half), "layer {name}");
        // Control: without holding the coefficients the visual change reaches them.
        let (y_free, _) = block.forward(&q2, &kv2, None).unwrap();
        assert_ne!(positional(&y, half), positional(&y_free, half), "layer {name}: control");
    }
}

#[test]
fn whole_latent_stack_keeps_positional_halves_with_coefficients_held() {
    let f = fixture(common::tiny_spec(128));
    let half = f.spec.d_model() / 2;
    let stack = reference::LatentStack::new(f.vb.pp("latent"), &f.spec).unwrap();
    let x0 = Tensor::cat(&[&f.latents, &f.queries], 0).unwrap();
    let out = stack.forward_latents(&x0, &f.target, None).unwrap();
    let mut rng = SplitMix::new(3);
    let x0b = replace_visual(&x0, half, &mut rng);
    let tb = replace_visual(&f.target, half, &mut rng);
    let held = stack.forward_latents(&x0b, &tb, Some(&out.coefficients)).unwrap();
    assert_eq!(out.layers.len(), held.layers.len());
    for (i, (a, b)) in out.layers.iter().zip(&held.layers).enumerate() {
        assert_eq!(positional(a, half), positional(b, half), "latent layer {i}");
    }
    assert_eq!(positional(&out.target_out, half), positional(&held.target_out, half));
    // The visual halves did change, so the comparison above is not vacuous.
    assert_ne!(out.target_out.narrow(1, 0, half).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap(),
               held.target_out.narrow(1, 0, half).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap());
}

#[test]
fn dense_stack_control_leaks() {
    let text = include_str!("../../model-spec/specs/sam-tiny.toml")
        .replace("[[1, 1], [0, 1]]", "[[1, 1], [1, 1]]");
    let mut spec = Spec::from_toml_str(&text).unwrap();
    spec.input.longer_side = 128;
    let f = fixture(spec);
    let half = f.spec.d_model() / 2;
    let stack = reference::LatentStack::new(f.vb.pp("latent"), &f.spec).unwrap();
    let x0 = Tensor::cat(&[&f.latents, &f.queries], 0).unwrap();
    let out = stack.forward_latents(&x0, &f.target, None).unwrap();
    let mut rng = SplitMix::new(3);
    let held = stack
        .forward_latents(&replace_visual(&x0, half, &mut rng), &replace_visual(&f.target, half, &mut rng), Some(&out.coefficients))
        .unwrap();
    assert_ne!(positional(&out.target_out, half), positional(&held.target_out, half));
}
