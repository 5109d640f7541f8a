//! The reference forward on sam-tiny with random weights and a real image pair: finite
//! outputs of the stated shapes, intermediates reachable.

mod common;

use sam_spec::TOKEN_STRIDE;

fn finite(t: &candle_core::Tensor) -> bool {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().all(|v| v.is_finite())
}

#[test]
fn tiny_forward_on_a_real_pair_has_the_stated_shapes() {
    let spec = common::tiny_spec(256);
    let (sam, _) = common::model(&spec, 3);
    let src = common::real_image(&spec, "homography/boat/1.png", (100, 100, 512, 384));
    let tgt = common::real_image(&spec, "homography/boat/2.png", (100, 100, 512, 384));
    let (w, h) = (256, 192);
    assert_eq!(src.dims(), &[1, 1, h, w]);
    let queries: Vec<[usize; 2]> = (0..40).map(|i| [(i * 37) % w, (i * 23) % h]).collect();
    let (es, et, out) = sam.forward(&src, &tgt, &queries).unwrap();

    let (gh, gw) = (h / TOKEN_STRIDE, w / TOKEN_STRIDE);
    let t = gh * gw;
    let d = spec.d_model();
    let m = spec.latent.latents;
    let lq = queries.len();
    assert_eq!(es.features.dims(), &[1, spec.visual_channels(), gh, gw]);
    assert_eq!(es.positional.dims(), &[t, spec.positional.channels]);
    assert_eq!(et.tokens.dims(), &[t, d]);
    assert_eq!(es.refinement.as_ref().unwrap().dims(), &[1, spec.refinement.fpn_channels, h, w]);
    assert_eq!(out.descriptors.dims(), &[lq, d]);
    assert_eq!(out.stack.layers.len(), 2 + spec.latent.self_layers);
    for l in &out.stack.layers {
        assert_eq!(l.dims(), &[m + lq, d]);
        assert!(finite(l));
    }
    assert_eq!(out.stack.target_out.dims(), &[t, d]);
    let c = &out.stack.coefficients;
    assert_eq!(c.input_ca.as_ref().unwrap().dims(), &[spec.latent.heads, m + lq, t]);
    assert_eq!(c.output_ca.as_ref().unwrap().dims(), &[spec.latent.heads, t, m + lq]);
    assert_eq!(out.maps.dims(), &[lq, t]);
    let win = spec.refinement.window;
    assert_eq!(out.window_maps.as_ref().unwrap().dims(), &[lq, win * win]);
    for tns in [&es.features, &es.tokens, &et.tokens, &out.stack.target_out, &out.maps] {
        assert!(finite(tns));
    }
    // Attention rows are distributions.
    let sums = c.input_ca.as_ref().unwrap().sum(candle_core::D::Minus1).unwrap().flatten_all().unwrap();
    assert!(sums.to_vec1::<f32>().unwrap().iter().all(|s| (s - 1.0).abs() < 1e-4));

    // The map's argmax is among the refinement candidates; the coarse match is the kept
    // (first) candidate's cell centre, the refined one lies in its window.
    let maps = out.maps.to_vec2::<f32>().unwrap();
    let r = (win / 2) as f32 + 0.5;
    for i in 0..lq {
        let best = maps[i].iter().cloned().fold(f32::MIN, f32::max);
        let cand = &out.candidates[i];
        assert_eq!(cand.len(), spec.refinement.candidates);
        assert_eq!(cand[0], (out.cells[i], out.refined[i]));
        assert!(cand.iter().any(|&(c, _)| maps[i][c] == best), "query {i}: the argmax is not a candidate");
        let (cr, cc) = (out.cells[i] / gw, out.cells[i] % gw);
        assert_eq!(out.coarse[i], [cc as f32 * 4.0 + 1.5, cr as f32 * 4.0 + 1.5]);
        let [x, y] = out.refined[i];
        assert!(x >= 0.0 && y >= 0.0 && x < w as f32 && y < h as f32);
        assert!((x - out.coarse[i][0]).abs() <= r + 0.5 && (y - out.coarse[i][1]).abs() <= r + 0.5);
    }
}

#[test]
fn queries_outside_the_image_and_oversized_batches_are_errors() {
    let spec = common::tiny_spec(128);
    let (sam, _) = common::model(&spec, 3);
    let img = common::real_image(&spec, "homography/graf/1.png", (0, 0, 256, 192));
    let (es, et, _) = sam.forward(&img, &img, &[[0, 0]]).unwrap();
    let err = sam.match_batch(&es, &et, &[[128, 0]], None).unwrap_err().to_string();
    assert!(err.contains("outside"), "{err}");
    let too_many = vec![[0usize, 0usize]; spec.latent.queries + 1];
    assert!(sam.match_batch(&es, &et, &too_many, None).is_err());
    assert!(sam.match_batch(&es, &et, &[], None).is_err());
}
