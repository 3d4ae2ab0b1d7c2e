//! Solve of 30, 100, 300 points, and the backward rejection for comparison
//! (the default 96 hypotheses, and the loop's 32 at 40 and 100 points).
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]
use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion};
use flowvel_core::rng::Rng;
use flowvel_core::solve::image_motion;
use flowvel_core::{solve_velocity, FeatureMotion, Geometry, Plane, RejectConfig, Rejector, SolveConfig};
use nalgebra::{Vector2, Vector3};

fn points(n: usize, plane: &Plane, v: &Vector3<f64>, w: &Vector3<f64>) -> Vec<FeatureMotion> {
    let mut rng = Rng::new(n as u64);
    (0..n)
        .map(|_| {
            let x = Vector2::new(rng.range(-0.6, 0.6), rng.range(-0.45, 0.45));
            let xdot = image_motion(x, v, w, plane) + Vector2::new(rng.gauss(2e-3), rng.gauss(2e-3));
            FeatureMotion { x, xdot }
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let plane = Plane::level(1.0).unwrap();
    let v = Vector3::new(1.0, 1.0, 1.0);
    let w = Vector3::new(1.0, 1.0, 1.0);
    let g = Geometry { plane, omega_cam: w, lever_cam: Vector3::new(0.02, 0.0, 0.205) };
    let cfg = SolveConfig::default();
    let mut group = c.benchmark_group("solve");
    for n in [30usize, 100, 300] {
        let p = points(n, &plane, &v, &w);
        group.bench_with_input(BenchmarkId::from_parameter(n), &p, |b, p| {
            b.iter(|| solve_velocity(black_box(p), &g, &cfg).unwrap())
        });
    }
    group.finish();
    let mut group = c.benchmark_group("reject_backward");
    for n in [30usize, 100, 300] {
        let p = points(n, &plane, &v, &w);
        let mut rej = Rejector::new(n, RejectConfig::default());
        group.bench_with_input(BenchmarkId::from_parameter(n), &p, |b, p| {
            b.iter(|| rej.solve_backward(black_box(p), &g).unwrap())
        });
    }
    group.finish();
    // The loop's setting (32 hypotheses) at the feature floor it keeps when short of time.
    let mut group = c.benchmark_group("reject_backward_32_hypotheses");
    for n in [40usize, 100] {
        let p = points(n, &plane, &v, &w);
        let mut rej = Rejector::new(n, RejectConfig { hypotheses: 32, ..RejectConfig::default() });
        group.bench_with_input(BenchmarkId::from_parameter(n), &p, |b, p| {
            b.iter(|| rej.solve_backward(black_box(p), &g).unwrap())
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
