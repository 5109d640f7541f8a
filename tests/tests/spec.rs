//! The shipped specs validate; broken specs are rejected with the field named; ablation
//! variants validate and change the schema as they should.

use sam_spec::{Spec, SpecError};

const SAM: &str = include_str!("../../model-spec/specs/sam.toml");

fn edit(from: &str, to: &str) -> String {
    assert!(SAM.contains(from), "test edit `{from}` not in sam.toml");
    SAM.replacen(from, to, 1)
}

fn rejected_field(text: &str) -> String {
    match Spec::from_toml_str(text) {
        Ok(_) => panic!("spec should have been rejected"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn shipped_specs_validate_with_the_papers_sizes() {
    let sam = Spec::shipped("sam").unwrap();
    assert_eq!(sam.d_model(), 256);
    assert_eq!((sam.latent.heads, sam.latent.latents, sam.latent.queries, sam.latent.self_layers), (8, 128, 1024, 16));
    assert_eq!(sam.visual_channels(), 128);
    assert_eq!(sam.head_dim(), 32);
    let tiny = Spec::shipped("sam-tiny").unwrap();
    assert!(tiny.parameter_count() < sam.parameter_count() / 10);
    assert!(matches!(Spec::shipped("nope"), Err(SpecError::UnknownShipped(_))));
}

#[test]
fn broken_specs_name_the_field() {
    let cases: &[(&str, &str, &str)] = &[
        ("d_model = 256", "d_model = 255", "tokens.d_model"),
        ("heads = 8 ", "heads = 6 ", "latent.heads"),
        ("value = [[1, 1], [0, 1]]", "value = [[1, 1, 0], [0, 1]]", "structure.value"),
        ("value = [[1, 1], [0, 1]]", "value = [[1, 1], [0, 2]]", "structure.value"),
        ("output = [[1, 1], [0, 1]]", "output = [[1, 1], [0, 0]]", "structure.output"),
        ("blocks = 2\nstride = 1", "blocks = 2\nstride = 2", "backbone.stages"),
        ("window = 11", "window = 10", "refinement.window"),
        ("mean = [0.485, 0.456, 0.406]", "mean = [0.485]", "input.mean"),
        ("divisible_by = 8", "divisible_by = 6", "input.divisible_by"),
        ("channels = 128\nnormalization", "channels = 64\nnormalization", "positional.channels"),
        ("layout = \"concat\"", "layout = \"add\"", "structure.value"),
        ("mlp_hidden = 1024", "mlp_hidden = 1023", "latent.mlp_hidden"),
        ("kernel = 7", "kernel = 4", "backbone.stages.0.kernel"),
        ("[latent]\n", "[latent]\nbogus_key = 3\n", "bogus_key"),
        ("scale = 0.0625", "scale = -1.0", "head.scale"),
        ("window = 11", "window = 11\nlonger_side = 320", "refinement.longer_side"),
        ("window = 11", "window = 11\ncandidates = 0", "refinement.candidates"),
        ("window = 11", "window = 11\ncandidates = 8", "refinement.candidates"),
        ("scale = 0.0625", "scale = 0.0625\ncontexts = 0", "head.contexts"),
        ("scale = 0.0625", "scale = 0.0625\ncontexts = 17", "head.contexts"),
        ("window = 11", "window = 11\nedge_snap = 6", "refinement.edge_snap"),
        ("window = 11", "window = 11\nrank_scale = 0.0", "refinement.rank_scale"),
        ("window = 11", "window = 11\nback_rank_scale = -1.5", "refinement.back_rank_scale"),
    ];
    for (from, to, field) in cases {
        let msg = rejected_field(&edit(from, to));
        assert!(msg.contains(field), "editing `{from}` -> `{to}`: error `{msg}` does not name `{field}`");
        assert!(!msg.contains('\n'), "error is not one line: {msg}");
    }
    // A 16 px side is a 4x4 token grid: too small to always hold five candidates apart
    // (a 32 px one holds them).
    let small = edit("min_side = 32", "min_side = 16").replacen("window = 11", "window = 11\ncandidates = 5", 1);
    assert!(rejected_field(&small).contains("refinement.candidates"));
    assert!(Spec::from_toml_str(&edit("window = 11", "window = 11\ncandidates = 5")).is_ok());
    // A missing key and a value of the wrong type are parse errors that name the key.
    let msg = rejected_field(&edit("self_layers = 16      # S\n", ""));
    assert!(msg.contains("self_layers"), "{msg}");
    let msg = rejected_field(&edit("latents = 128", "latents = \"many\""));
    assert!(msg.contains("latents") || msg.contains("line"), "{msg}");
    // An unknown upsampling mode names the line and the modes there are.
    let msg = rejected_field(&edit("window = 11", "window = 11\nfpn_upsample = \"cubic\""));
    assert!(msg.contains("cubic") && msg.contains("bilinear") && msg.contains("line 82"), "{msg}");
}

#[test]
fn several_problems_are_reported_together() {
    let text = edit("d_model = 256", "d_model = 254").replacen("window = 11", "window = 4", 1);
    match Spec::from_toml_str(&text) {
        Err(e @ SpecError::Invalid(_)) => {
            let fields = e.fields();
            assert!(fields.contains(&"tokens.d_model") || fields.iter().any(|f| f.contains("channels")), "{fields:?}");
            assert!(fields.contains(&"refinement.window"), "{fields:?}");
        }
        other => panic!("expected a validation error, got {other:?}"),
    }
}

#[test]
fn ablation_variants_validate_and_change_the_schema() {
    let names = |s: &Spec| s.schema().into_iter().map(|t| t.name).collect::<Vec<_>>();
    let full = Spec::from_toml_str(SAM).unwrap();
    let full_names = names(&full);
    assert!(full_names.iter().any(|n| n == "latent.self.15.v.w_pp"));
    assert!(!full_names.iter().any(|n| n.ends_with(".w_pv")), "structured masks store no w_pv");

    // Dense instead of structured: every block stored, one norm per token.
    let dense = SAM.replace("[[1, 1], [0, 1]]", "[[1, 1], [1, 1]]").replace("norm = \"split\"", "norm = \"full\"");
    let dense = Spec::from_toml_str(&dense).unwrap();
    assert!(names(&dense).iter().any(|n| n == "latent.input_ca.mlp.up.w_pv"));
    assert!(dense.parameter_count() > full.parameter_count());

    // Positional encoding added: 256 visual channels, 256-wide encoding, dense.
    let add = SAM
        .replace("[[1, 1], [0, 1]]", "[[1, 1], [1, 1]]")
        .replace("norm = \"split\"", "norm = \"full\"")
        .replace("layout = \"concat\"", "layout = \"add\"")
        .replace("channels = 128\nnormalization", "channels = 256\nnormalization");
    let add = add.replacen("channels = 128\nblocks = 2\nstride = 2", "channels = 256\nblocks = 2\nstride = 2", 1);
    let add = Spec::from_toml_str(&add).unwrap();
    assert_eq!(add.visual_channels(), 256);

    // No learned latents, no output cross-attention, no refinement.
    let bare = edit("latents = 128", "latents = 0")
        .replace("output_cross_attention = true", "output_cross_attention = false")
        .replace("enabled = true", "enabled = false");
    let bare = Spec::from_toml_str(&bare).unwrap();
    let bare_names = names(&bare);
    assert!(!bare_names.iter().any(|n| n == "latent.latents" || n.starts_with("latent.output_ca") || n.starts_with("refinement")));

    // The plain siamese CNN (Table 4, first row): no attention at all.
    let cnn = SAM
        .replace("input_cross_attention = true", "input_cross_attention = false")
        .replace("output_cross_attention = true", "output_cross_attention = false")
        .replace("self_layers = 16", "self_layers = 0");
    let cnn = Spec::from_toml_str(&cnn).unwrap();
    assert!(!names(&cnn).iter().any(|n| n.contains("_ca") || n.contains("latent.self")));
}

#[test]
fn schema_counts_match_hand_derived_values() {
    let s = Spec::shipped("sam").unwrap();
    let get = |name: &str| s.schema().into_iter().find(|t| t.name == name).unwrap_or_else(|| panic!("{name}"));
    assert_eq!(get("backbone.stages.0.conv.weight").shape, vec![64, 3, 7, 7]);
    assert_eq!(get("backbone.stages.1.blocks.0.downsample.conv.weight").shape, vec![64, 64, 1, 1]);
    assert_eq!(get("latent.latents").shape, vec![128, 256]);
    assert_eq!(get("latent.self.0.v.w_vp").shape, vec![128, 128]);
    assert_eq!(get("latent.self.0.mlp.up.w_pp").shape, vec![512, 128]);
    assert_eq!(get("latent.self.0.mlp.down.w_vp").shape, vec![128, 512]);
    assert_eq!(get("refinement.fpn.lateral.0.weight").shape, vec![128, 64, 1, 1]);
    // One structured self-attention layer, by hand: q, k dense 2·(256² + 256); v, o three
    // 128² blocks + 256 bias each; MLP up three 512x128 blocks + 1024, down three 128x512
    // + 256; two split norms 2·2·128 each.
    let layer: usize = s.schema().iter().filter(|t| t.name.starts_with("latent.self.0.")).map(|t| t.numel()).sum();
    let expect = 2 * (256 * 256 + 256) + 2 * (3 * 128 * 128 + 256) + (3 * 512 * 128 + 1024) + (3 * 128 * 512 + 256) + 2 * 512;
    assert_eq!(layer, expect);
}

#[test]
fn input_size_errors_are_typed() {
    let s = Spec::shipped("sam").unwrap();
    assert!(s.input_size(1000, 20).is_err(), "too small after resizing");
    let mut big = s.clone();
    big.input.longer_side = 8192;
    assert!(big.input_size(8192, 8192).is_err(), "too large");
}

#[test]
fn refinement_input_sizes_follow_the_rule() {
    // sam-tiny refines on its own input of longer side up to 1024 (network: 320).
    let t = Spec::shipped("sam-tiny").unwrap();
    let size = |w, h| t.refinement_size(w, h).unwrap().map(|s| (s.width, s.height));
    assert_eq!(t.input_size(800, 640).map(|s| (s.width, s.height)), Ok((320, 256)));
    assert_eq!(size(800, 640), Some((800, 640)), "the original itself: never past it");
    assert_eq!(size(2048, 1536), Some((1024, 768)), "capped at 1024");
    assert_eq!(size(850, 681), Some((848, 680)), "sides floored to a multiple of 8");
    assert_eq!(size(320, 240), None, "no finer than the network input: none of its own");
    assert_eq!(size(200, 100), None, "never under the network input (320x160 upsampled)");
    // Shrunk to fit max_pixels: 1024x768 is 786,432 pixels.
    let mut small = t.clone();
    small.input.max_pixels = 500_000;
    let s = small.refinement_size(2048, 1536).unwrap().unwrap();
    assert!(s.width * s.height <= 500_000 && s.width >= 320 && s.width % 8 == 0, "{s:?}");
    assert!(s.width * s.height > 500_000 * 3 / 4, "{s:?}: shrunk more than needed");
    // Without the field, or without refinement, there is none.
    let mut off = t.clone();
    off.refinement.longer_side = None;
    assert_eq!(off.refinement_size(800, 640), Ok(None));
    off.refinement.longer_side = Some(1024);
    off.refinement.enabled = false;
    assert_eq!(off.refinement_size(800, 640), Ok(None));
    // The window keeps its reach in network pixels: 11 at 1x, radius 5 x 2.5 = 12.5 -> 13.
    assert_eq!((t.refinement_window(1.0), t.refinement_window(2.0), t.refinement_window(2.5)), (11, 21, 27));
    assert_eq!(t.refinement_window(0.5), 11, "never smaller");
}
