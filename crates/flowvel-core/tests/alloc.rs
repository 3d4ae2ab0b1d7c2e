//! Proof that the solve and the rejection allocate nothing after set-up.
#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;

use common::*;
use flowvel_core::rng::Rng;
use flowvel_core::{solve_velocity, Geometry, Plane, RejectConfig, Rejector, SolveConfig};
use nalgebra::Vector3;

#[global_allocator]
static GLOBAL: flowvel_testkit::Counting = flowvel_testkit::Counting;

#[test]
fn steady_state_allocates_nothing() {
    let mut rng = Rng::new(3);
    let plane = Plane::level(1.2).unwrap();
    let v = Vector3::new(1.0, 0.4, -0.2);
    let w = Vector3::new(0.3, 0.1, -0.4);
    let frames: Vec<_> = (0..20)
        .map(|_| {
            let mut p = scene(&mut rng, &plane, &v, &w, 150, 0.6, 0.45);
            for q in p.iter_mut().take(30) {
                q.xdot.x += 1.0;
            }
            for q in p.iter_mut() {
                q.xdot.y += rng.gauss(2e-3);
            }
            p
        })
        .collect();
    let g = Geometry { plane, omega_cam: w, lever_cam: Vector3::new(0.0, 0.0, 0.2) };
    let mut rej = Rejector::new(200, RejectConfig::default());
    rej.solve_backward(&frames[0], &g).unwrap();
    // The counter must see allocations at all, or the zero below proves nothing.
    let probe = flowvel_testkit::allocations();
    let probe_vec: Vec<u64> = std::hint::black_box(Vec::with_capacity(16));
    assert!(flowvel_testkit::allocations() > probe, "the counting allocator is not installed");
    drop(probe_vec);
    let before = flowvel_testkit::allocations();
    let mut acc = 0.0;
    for f in &frames {
        acc += solve_velocity(f, &g, &SolveConfig::default()).unwrap().v_cam.x;
        acc += rej.solve_backward(f, &g).unwrap().0.v_cam.x;
        acc += rej.solve_forward(f, &g, &v).unwrap().0.v_cam.x;
    }
    let after = flowvel_testkit::allocations();
    assert!(acc.is_finite());
    assert_eq!(after - before, 0, "allocations in the steady state");
}
