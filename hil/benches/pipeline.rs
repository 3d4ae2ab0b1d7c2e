#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The whole pipeline per frame (640x480, 100 features) inside the HIL
//! square flight: only the time spent in `Runtime::step` calls that
//! processed a frame is counted (link poll, sonar, pyramid, track, solve,
//! top-up, publish). Reference in the same run: building one 640x480
//! pyramid alone, so the ratio survives a noisy machine.

use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use flowvel_hil::{Hil, HilOptions, Scenario};
use flowvel_msgs::Clock;

/// One simulated millisecond: the devices, then the loop's step. Returns
/// the time `Runtime::step` took when it processed a frame.
fn tick(hil: &mut Hil) -> Option<Duration> {
    let now = hil.clock.now_us();
    hil.autopilot.run_until(now);
    hil.camera.run_until(now);
    let t = Instant::now();
    let out = hil.runtime.step(&mut hil.camera);
    let dt = t.elapsed();
    hil.autopilot.read_incoming(now);
    hil.clock.advance(1000);
    out.map(|_| dt)
}

fn pipeline(c: &mut Criterion) {
    let s = Scenario::load("square").unwrap();
    let mut hil = Hil::build(&s, &HilOptions { duration_s: Some(1e6), ..Default::default() }).unwrap();
    // Warm up into the first edge (2 m/s).
    while hil.clock.now_us() < 3_000_000 {
        tick(&mut hil);
    }
    let mut g = c.benchmark_group("pipeline");
    g.sample_size(20).measurement_time(Duration::from_secs(10));
    g.bench_function("frame_640x480_100_features", |b| {
        b.iter_custom(|iters| {
            let mut spent = Duration::ZERO;
            let mut done = 0;
            while done < iters {
                if hil.clock.now_us() > 30_000_000 {
                    // Start the flight over rather than run out of plan.
                    hil = Hil::build(&s, &HilOptions { duration_s: Some(1e6), ..Default::default() }).unwrap();
                }
                if let Some(dt) = tick(&mut hil) {
                    spent += dt;
                    done += 1;
                }
            }
            spent
        })
    });
    let img = hil.camera.image().clone();
    let mut p = flowvel_vision::pyramid::Pyramid::new(640, 480, 3).unwrap();
    g.bench_function("reference_pyramid_640x480", |b| b.iter(|| p.build(&img.view()).unwrap()));
    g.finish();

    // The bar is a median per frame (criterion reports means over batches,
    // which the top-up frames dominate): 600 frames, each next to one
    // reference pyramid build, so the ratio holds on a noisy machine.
    hil = Hil::build(&s, &HilOptions { duration_s: Some(1e6), ..Default::default() }).unwrap();
    let (mut frames, mut refs) = (Vec::new(), Vec::new());
    while frames.len() < 600 {
        let warm = hil.clock.now_us() > 3_000_000;
        if let Some(dt) = tick(&mut hil).filter(|_| warm) {
            frames.push(dt.as_secs_f64() * 1e3);
            let t = Instant::now();
            p.build(&img.view()).unwrap();
            refs.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (m, r) = (median(&mut frames), median(&mut refs));
    let p90 = frames[frames.len() * 9 / 10];
    println!(
        "pipeline per frame over 600 frames of the square flight: median {m:.3} ms, p90 {p90:.3} ms \
         (bar 1.5 ms); reference pyramid build median {r:.3} ms; ratio {:.2}",
        m / r
    );
}

criterion_group!(benches, pipeline);
criterion_main!(benches);
