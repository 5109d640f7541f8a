//! The matching pipeline end to end on real pairs, the CLI's outputs, and every bad input
//! with its message. Weights are random here (the trained default model is issue 6), so
//! these tests check plumbing, coordinates and errors, not match quality.

// `.err().expect()`: expect_err would print the whole Ok value (thousands of matches).
#![allow(clippy::err_expect)]

mod common;

use sam_runtime::pipeline::{load_image, MatchError, MatchOptions, Matcher};
use sam_runtime::weights;

fn matcher(mutual: bool) -> Matcher {
    let spec = common::tiny_spec(256);
    Matcher::new(&spec, &weights::init(&spec, 5), MatchOptions { mutual, ..Default::default() }).unwrap()
}

#[test]
fn grid_matches_equal_point_matches_and_map_back_to_original_pixels() {
    let mut m = matcher(false);
    let src = load_image(common::data_dir().join("homography/boat/1.png")).unwrap();
    let tgt = load_image(common::data_dir().join("homography/boat/2.png")).unwrap();
    let grid = m.match_grid(&src, &tgt, 8).unwrap();
    // 850x680 -> 256x200 (longer side 256, sides floored to multiples of 8): 32 x 25 cells of 8.
    assert_eq!(grid.matches.len(), 32 * 25);
    assert_eq!(grid.source_size, [850, 680]);
    let pts: Vec<[f32; 2]> = grid.matches.iter().map(|x| x.source).collect();
    let again = m.match_points(&src, &tgt, &pts).unwrap();
    assert_eq!(again, grid);
    for x in &grid.matches {
        assert!(x.target[0] >= 0.0 && x.target[0] < 850.0 && x.target[1] >= 0.0 && x.target[1] < 680.0);
        assert!(x.score.is_finite() && x.mutual.is_none());
    }
    // The grid's second point is (8, 0) in the 256-wide network input: 8 * 850/256 px.
    assert!((grid.matches[1].source[0] - 8.0 * 850.0 / 256.0).abs() < 1e-3);
}

#[test]
fn small_batches_are_filled_with_context_queries_whose_matches_are_dropped() {
    let spec = common::tiny_spec(256);
    let w = weights::init(&spec, 5);
    let with = |fill_below| Matcher::<f32>::new(&spec, &w, MatchOptions { fill_below, ..Default::default() }).unwrap();
    let src = load_image(common::data_dir().join("homography/boat/1.png")).unwrap();
    let tgt = load_image(common::data_dir().join("homography/boat/2.png")).unwrap();
    let few: Vec<[f32; 2]> = (0..5).map(|i| [100.0 + 120.0 * i as f32, 90.0 + 100.0 * i as f32]).collect();
    let (filled, alone) = (with(48).match_points(&src, &tgt, &few).unwrap(), with(0).match_points(&src, &tgt, &few).unwrap());
    assert_eq!(filled.matches.len(), 5);
    assert_eq!(filled, with(48).match_points(&src, &tgt, &few).unwrap(), "deterministic");
    assert!(filled.matches.iter().zip(&alone.matches).any(|(a, b)| a.score != b.score), "the context changed nothing: not filled");
    // A batch at or over the threshold runs as it is.
    let many: Vec<[f32; 2]> = (0..48).map(|i| [10.0 + 17.0 * i as f32, 20.0 + 13.0 * i as f32]).collect();
    assert_eq!(with(48).match_points(&src, &tgt, &many).unwrap(), with(0).match_points(&src, &tgt, &many).unwrap());
}

#[test]
fn mutual_check_marks_every_match() {
    let mut m = matcher(true);
    let src = load_image(common::data_dir().join("homography/graf/1.png")).unwrap();
    let res = m.match_grid(&src, &src, 16).unwrap();
    assert!(res.matches.iter().all(|x| x.mutual.is_some()));
}

#[test]
fn bad_inputs_are_typed_errors() {
    let mut m = matcher(false);
    let img = load_image(common::data_dir().join("homography/graf/1.png")).unwrap();
    let e = m.match_points(&img, &img, &[[10.0, 10.0], [800.0, 5.0]]).err().expect("outside");
    assert!(matches!(e, MatchError::QueryOutside { index: 1, .. }), "{e}");
    assert!(m.match_points(&img, &img, &[[f32::NAN, 1.0]]).is_err());
    // 100x4 resizes to 256x8 (sides floored to multiples of 8): under the minimum side.
    let tiny = image::DynamicImage::new_rgb8(100, 4);
    let e = m.match_grid(&tiny, &img, 8).err().expect("too small").to_string();
    assert!(e.contains("minimum side"), "{e}");
    assert!(m.match_grid(&img, &img, 0).is_err());

    let dir = std::env::temp_dir().join(format!("sam-pipe-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let corrupt = dir.join("corrupt.png");
    let mut bytes = std::fs::read(common::data_dir().join("homography/graf/1.png")).unwrap();
    bytes.truncate(2000);
    std::fs::write(&corrupt, &bytes).unwrap();
    let e = load_image(&corrupt).unwrap_err().to_string();
    assert!(e.contains("corrupt.png"), "{e}");
    std::fs::write(&corrupt, b"not an image at all").unwrap();
    assert!(load_image(&corrupt).unwrap_err().to_string().contains("corrupt.png"));
    // A header that claims a 100000x100000 image: refused before decoding.
    let huge = dir.join("huge.png");
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = b"IHDR".to_vec();
    ihdr.extend(100_000u32.to_be_bytes());
    ihdr.extend(100_000u32.to_be_bytes());
    ihdr.extend([8, 2, 0, 0, 0]);
    png.extend((13u32).to_be_bytes());
    png.extend(&ihdr);
    png.extend(crc32(&ihdr).to_be_bytes());
    std::fs::write(&huge, &png).unwrap();
    let e = load_image(&huge).unwrap_err().to_string();
    assert!(e.contains("huge.png"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

fn crc32(data: &[u8]) -> u32 {
    let mut c = 0xffff_ffffu32;
    for &b in data {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xedb8_8320 ^ (c >> 1) } else { c >> 1 };
        }
    }
    !c
}
