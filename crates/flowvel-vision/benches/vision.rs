//! Front-end benchmarks at 640x480: pyramid, detection (full frame, a
//! one-cell top-up, the strip a 5 px pan brings in; with the level's
//! gradients and with the detector's own for the regions only, as the
//! feature set calls it), tracking of 30, 100, 300 points.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]
use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion};
use flowvel_vision::detect::Rect;
use flowvel_vision::{Detector, GrayImage, LkParams, LkStatus, Pyramid, ShiTomasiParams, Tracker};

/// A textured frame: blurred hashed noise plus gradients (no files needed).
fn frame(w: usize, h: usize, dx: f64, dy: f64) -> GrayImage {
    let hash = |x: i64, y: i64| {
        let mut v = (x.wrapping_mul(73_856_093) ^ y.wrapping_mul(19_349_663)) as u64;
        v ^= v >> 13;
        v = v.wrapping_mul(0x5bd1_e995);
        (v >> 24) as u8
    };
    GrayImage::from_fn(w, h, |x, y| {
        let (fx, fy) = (x as f64 - dx, y as f64 - dy);
        let (ix, iy) = (fx.floor() as i64, fy.floor() as i64);
        let (ax, ay) = (fx - ix as f64, fy - iy as f64);
        let cell = |x: i64, y: i64| {
            let mut s = 0u32;
            for k in 0..3 {
                s += u32::from(hash((x >> k) + 17 * k, (y >> k) - 5 * k));
            }
            f64::from(s) / 3.0
        };
        let v = (1.0 - ax) * (1.0 - ay) * cell(ix, iy)
            + ax * (1.0 - ay) * cell(ix + 1, iy)
            + (1.0 - ax) * ay * cell(ix, iy + 1)
            + ax * ay * cell(ix + 1, iy + 1);
        v.clamp(0.0, 255.0) as u8
    })
}

fn bench(c: &mut Criterion) {
    let (w, h) = (640, 480);
    let a = frame(w, h, 0.0, 0.0);
    let b = frame(w, h, 3.3, -2.1);
    let mut pa = Pyramid::new(w, h, 3).unwrap();
    let mut pb = Pyramid::new(w, h, 3).unwrap();
    c.bench_function("pyramid_640x480_4_levels", |bn| bn.iter(|| pa.build(black_box(&a.view())).unwrap()));
    // What the loop builds per frame while the prediction is fresh: the images of levels 0-1.
    c.bench_function("pyramid_640x480_images_0_1", |bn| bn.iter(|| pa.build_images(black_box(&a.view()), 1).unwrap()));
    c.bench_function("pyramid_640x480_images_0", |bn| bn.iter(|| pa.build_images(black_box(&a.view()), 0).unwrap()));
    pa.build(&a.view()).unwrap();
    pb.build(&b.view()).unwrap();

    let params = ShiTomasiParams { max_corners: 300, min_distance: 10.0, ..ShiTomasiParams::default() };
    let mut det = Detector::new(w, h, params, 600).unwrap();
    let mut out = Vec::with_capacity(600);
    c.bench_function("detect_full_frame_300", |bn| {
        bn.iter(|| {
            out.clear();
            det.detect(pa.level(0), &[], &[], 300, &mut out).unwrap()
        })
    });
    // The same frame without level gradients: the detector computes them for what it scores.
    let mut pn = Pyramid::new(w, h, 3).unwrap();
    pn.build_images(&a.view(), 3).unwrap();
    c.bench_function("detect_full_frame_300_own_gradients", |bn| {
        bn.iter(|| {
            out.clear();
            det.detect(pn.level(0), &[], &[], 300, &mut out).unwrap()
        })
    });
    let cell = [Rect { x0: 160, y0: 160, x1: 320, y1: 320 }];
    let existing: Vec<[f32; 2]> =
        out.iter().copied().filter(|p| !(p[0] >= 160.0 && p[0] < 320.0 && p[1] >= 160.0 && p[1] < 320.0)).collect();
    c.bench_function("detect_top_up_one_cell_of_12", |bn| {
        bn.iter(|| {
            out.clear();
            det.detect(pa.level(0), &cell, &existing, 8, &mut out).unwrap()
        })
    });
    c.bench_function("detect_top_up_one_cell_of_12_own_gradients", |bn| {
        bn.iter(|| {
            out.clear();
            det.detect(pn.level(0), &cell, &existing, 8, &mut out).unwrap()
        })
    });
    // What a 5 px pan brings in at the right edge, as the feature set scores
    // it: 5 px plus the 3 px border band plus 2 px margin, the whole height,
    // with 100 tracked points elsewhere.
    let strip = [Rect { x0: w - 10, y0: 0, x1: w, y1: h }];
    let tracked: Vec<[f32; 2]> = existing.iter().copied().filter(|p| p[0] < (w - 10) as f32).take(100).collect();
    c.bench_function("detect_top_up_strip_5px_own_gradients", |bn| {
        bn.iter(|| {
            out.clear();
            det.detect(pn.level(0), &strip, &tracked, 10, &mut out).unwrap()
        })
    });

    let mut all = Vec::new();
    det.detect(pa.level(0), &[], &[], 300, &mut all).unwrap();
    let mut group = c.benchmark_group("track");
    for n in [30usize, 100, 300] {
        let pts: Vec<[f32; 2]> = all.iter().copied().cycle().take(n).collect();
        let mut t = Tracker::new(LkParams::default(), n).unwrap();
        let mut next = pts.clone();
        let mut st = vec![LkStatus::Tracked; n];
        let mut err = vec![0f32; n];
        group.bench_with_input(BenchmarkId::from_parameter(n), &pts, |bn, pts| {
            bn.iter(|| {
                next.copy_from_slice(pts);
                t.track(&pa, &pb, pts, &mut next, &mut st, &mut err).unwrap()
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
