//! Weights round-trip through safetensors; a bad file gives one error naming every problem.

mod common;

use candle_core::Device;
use sam_runtime::reference::{self, Sam};
use sam_runtime::weights::{self, WeightProblem, Weights, WeightsError};

#[test]
fn round_trip_gives_identical_outputs() {
    let spec = common::tiny_spec(128);
    let w = weights::init(&spec, 7);
    let bytes = w.to_bytes(&spec.name).unwrap();
    let back = Weights::from_bytes(&spec, &bytes).unwrap();
    assert_eq!(w, back);

    let src = common::real_image(&spec, "homography/graf/1.png", (200, 150, 256, 192));
    let tgt = common::real_image(&spec, "homography/graf/2.png", (200, 150, 256, 192));
    let queries = [[0, 0], [17, 33], [127, 95], [64, 40]];
    let run = |w: &Weights| {
        let sam = Sam::new(reference::var_builder(w, &Device::Cpu).unwrap(), &spec).unwrap();
        sam.forward(&src, &tgt, &queries).unwrap().2
    };
    let (a, b) = (run(&w), run(&back));
    assert_eq!(common::max_abs_diff(&a.maps, &b.maps), 0.0);
    assert_eq!(a.refined, b.refined);

    // A different seed really gives different weights (so the comparison above can fail).
    let other = weights::init(&spec, 8);
    assert_ne!(w, other);
    assert_eq!(w, weights::init(&spec, 7), "initialisation is deterministic for a seed");
}

#[test]
fn mean_of_weight_sets_is_element_wise() {
    let spec = common::tiny_spec(128);
    let (a, b, c) = (weights::init(&spec, 1), weights::init(&spec, 2), weights::init(&spec, 3));
    let m = Weights::mean(&[a.clone(), b.clone(), c.clone()]).unwrap();
    for (name, (shape, v)) in &m.tensors {
        assert_eq!(shape, &a.tensors[name].0);
        for (i, x) in v.iter().enumerate() {
            let want = (a.tensors[name].1[i] as f64 + b.tensors[name].1[i] as f64 + c.tensors[name].1[i] as f64) / 3.0;
            assert!((*x as f64 - want).abs() <= 1e-7 * (1.0 + want.abs()), "{name}[{i}]: {x} vs {want}");
        }
    }
    assert_eq!(Weights::mean(std::slice::from_ref(&a)).unwrap(), a);
    assert!(Weights::mean(&[]).is_none());
    let mut odd = b.clone();
    odd.tensors.pop_last();
    assert!(Weights::mean(&[a, odd]).is_none(), "sets with different tensors have no mean");
}

#[test]
fn missing_extra_and_misshaped_tensors_are_reported_together() {
    let spec = common::tiny_spec(128);
    let mut w = weights::init(&spec, 1);
    w.tensors.remove("latent.self.1.q.weight").unwrap();
    w.tensors.insert("latent.self.1.bogus".into(), (vec![3], vec![0.0; 3]));
    let (shape, data) = w.tensors.get_mut("positional.layers.0.weight").unwrap();
    *shape = vec![data.len()];
    let (_, nan) = w.tensors.get_mut("latent.latents").unwrap();
    nan[5] = f32::NAN;
    let bytes = w.to_bytes(&spec.name).unwrap();
    let err = Weights::from_bytes(&spec, &bytes).unwrap_err();
    let msg = err.to_string();
    let WeightsError::Mismatch { problems, .. } = err else { panic!("{msg}") };
    assert_eq!(problems.len(), 4, "{msg}");
    assert!(problems.iter().any(|p| matches!(p, WeightProblem::Missing { name, .. } if name == "latent.self.1.q.weight")));
    assert!(problems.iter().any(|p| matches!(p, WeightProblem::Unexpected { name } if name == "latent.self.1.bogus")));
    assert!(problems.iter().any(|p| matches!(p, WeightProblem::Shape { name, .. } if name == "positional.layers.0.weight")));
    assert!(problems.iter().any(|p| matches!(p, WeightProblem::NonFinite { name, count: 1 } if name == "latent.latents")));
    for name in ["latent.self.1.q.weight", "latent.self.1.bogus", "positional.layers.0.weight", "latent.latents"] {
        assert!(msg.contains(name), "{msg}");
    }
    assert!(!msg.contains('\n'));
}

#[test]
fn weights_of_another_spec_and_garbage_are_rejected() {
    let tiny = common::tiny_spec(128);
    let sam = sam_spec::Spec::shipped("sam").unwrap();
    let bytes = weights::init(&tiny, 1).to_bytes("sam-tiny").unwrap();
    assert!(matches!(Weights::from_bytes(&sam, &bytes), Err(WeightsError::Mismatch { .. })));
    assert!(matches!(Weights::from_bytes(&tiny, b"not a safetensors file"), Err(WeightsError::Format(_))));
    let missing = Weights::load(&tiny, "/nonexistent/w.safetensors").unwrap_err().to_string();
    assert!(missing.contains("/nonexistent/w.safetensors"), "{missing}");
}

#[test]
fn a_tensor_of_the_wrong_dtype_is_named() {
    let spec = common::tiny_spec(128);
    let w = weights::init(&spec, 1);
    let mut raw: Vec<(String, Vec<usize>, safetensors::Dtype, Vec<u8>)> = w
        .tensors
        .iter()
        .map(|(n, (s, d))| (n.clone(), s.clone(), safetensors::Dtype::F32, d.iter().flat_map(|v| v.to_le_bytes()).collect()))
        .collect();
    let e = raw.iter_mut().find(|t| t.0 == "latent.latents").unwrap();
    e.2 = safetensors::Dtype::F16;
    e.3.truncate(e.3.len() / 2);
    let views: Vec<(String, safetensors::tensor::TensorView)> = raw
        .iter()
        .map(|(n, s, dt, d)| (n.clone(), safetensors::tensor::TensorView::new(*dt, s.clone(), d).unwrap()))
        .collect();
    let bytes = safetensors::serialize(views, None).unwrap();
    let msg = Weights::from_bytes(&spec, &bytes).unwrap_err().to_string();
    assert!(msg.contains("`latent.latents` is f16, expected f32"), "{msg}");
}
