//! Predicted tracking on the fine levels with the fallback to every level:
//! a good prediction needs no coarse level; a wrong one costs a second
//! search, and the tracks come out as a full-pyramid search from the same
//! start gives them, except for a few false matches near the prediction.
#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;

use common::*;
use flowvel_vision::features::Track;
use flowvel_vision::{FeatureSet, FeatureSetParams, GrayImage};

/// How far the scene moves between the two frames, pixels.
const SHIFT: [f64; 2] = [11.3, -6.6];

fn pair() -> (GrayImage, GrayImage) {
    let photo = load("aerial/seneca_IMG_0544.jpg");
    // 4 x 4 box average: about the ground sampling of a camera at 1-2 m.
    let tex = GrayImage::from_fn(photo.width / 4, photo.height / 4, |x, y| {
        let s: u32 = (0..16).map(|k| u32::from(photo.data[(4 * y + k / 4) * photo.width + 4 * x + k % 4])).sum();
        ((s + 8) / 16) as u8
    });
    let tex = blur(&tex, 1);
    let (ox, oy) = (250.0, 200.0);
    // The second crop starts SHIFT earlier: its content moves by SHIFT.
    (crop(&tex, ox, oy, 320, 240), crop(&tex, ox - SHIFT[0], oy - SHIFT[1], 320, 240))
}

/// Tracks the features of `a` into `b` from `guess` (added to each
/// position): on levels `0..=first` first when `first` is given, else
/// through every level. Returns the tracks and how many were retried.
fn run(a: &GrayImage, b: &GrayImage, guess: [f32; 2], first: Option<usize>) -> (Vec<Track>, usize) {
    let params = FeatureSetParams { max_features: 60, ..FeatureSetParams::default() };
    let mut fs = FeatureSet::new(a.width, a.height, params).unwrap();
    fs.load_frame(&a.view()).unwrap();
    fs.top_up(60).unwrap();
    fs.advance();
    match first {
        Some(l) => fs.load_frame_levels(&b.view(), l).unwrap(),
        None => fs.load_frame(&b.view()).unwrap(),
    }
    let tracks = fs.track(|p| [p[0] + guess[0], p[1] + guess[1]]).unwrap().to_vec();
    (tracks, fs.last_retracked())
}

fn error(t: &Track) -> f64 {
    (f64::from(t.next[0] - t.prev[0]) - SHIFT[0]).hypot(f64::from(t.next[1] - t.prev[1]) - SHIFT[1])
}

#[test]
fn good_prediction_stays_on_the_fine_levels() {
    let (a, b) = pair();
    let guess = [SHIFT[0] as f32 + 0.4, SHIFT[1] as f32 - 0.3];
    let (fast, retried) = run(&a, &b, guess, Some(1));
    let (full, _) = run(&a, &b, guess, None);
    let n = fast.len();
    eprintln!("0.5 px prediction: {n} tracks, {retried} retried");
    assert!(n >= 40, "only {n} features");
    assert!(retried <= n / 5, "{retried} of {n} retried with a 0.5 px prediction");
    // Where the full search finds the shift, the fast one does too.
    for (f, g) in fast.iter().zip(&full) {
        assert_eq!(f.id, g.id);
        if g.status.is_tracked() && error(g) < 0.1 {
            assert!(f.status.is_tracked() && error(f) < 0.1, "{f:?} vs {g:?}");
        }
    }
}

#[test]
fn wrong_prediction_falls_back_to_all_levels() {
    let (a, b) = pair();
    // The identity is 13 px off: the fine levels alone cannot find the points.
    let (fast, retried) = run(&a, &b, [0.0, 0.0], Some(1));
    let (full, _) = run(&a, &b, [0.0, 0.0], None);
    let n = fast.len();
    // Points predicted within half a window of the edge are not searched
    // again (their window reaches past the image); all the others are.
    let half = (FeatureSetParams::default().lk.window / 2) as f32;
    let inner = fast
        .iter()
        .filter(|t| {
            let (w, h) = ((a.width - 1) as f32 - half, (a.height - 1) as f32 - half);
            t.prev[0] >= half && t.prev[1] >= half && t.prev[0] <= w && t.prev[1] <= h
        })
        .count();
    assert!(retried >= inner * 9 / 10, "only {retried} of {inner} retried with a 13 px prediction error");
    assert!(inner * 3 >= n * 2, "only {inner} of {n} features away from the edge");
    // Points the full search finds but the fast one does not: false matches
    // accepted near the wrong prediction.
    let lost = fast
        .iter()
        .zip(&full)
        .filter(|(f, g)| g.status.is_tracked() && error(g) < 0.1 && !(f.status.is_tracked() && error(f) < 0.1))
        .count();
    let found = full.iter().filter(|g| g.status.is_tracked() && error(g) < 0.1).count();
    eprintln!("13 px prediction error: {n} tracks, {retried} retried, {found} correct in the full search, {lost} of them wrong after the fallback");
    // Points near the top edge leave the frame: the full search misses those too.
    assert!(found >= n * 3 / 5, "the full search found only {found} of {n}");
    assert!(lost * 10 <= found, "{lost} of {found} correct tracks lost to false matches");
}
