#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The loop allocates nothing per frame in its steady state: allocations are
//! counted around every `Runtime::step` after a warm-up (the simulated
//! devices outside the loop may allocate; the loop may not).

use flowvel_hil::{Hil, HilOptions, Scenario};
use flowvel_msgs::Clock;

#[global_allocator]
static A: flowvel_testkit::Counting = flowvel_testkit::Counting;

#[test]
fn steady_state_loop_does_not_allocate() {
    let s = Scenario::load("canyon").unwrap();
    let mut hil = Hil::build(&s, &HilOptions { duration_s: Some(6.0), ..Default::default() }).unwrap();
    let mut in_loop = 0usize;
    let mut frames = 0;
    while hil.clock.now_us() < 6_000_000 {
        let now = hil.clock.now_us();
        hil.autopilot.run_until(now);
        hil.camera.run_until(now);
        let before = flowvel_testkit::allocations();
        let out = hil.runtime.step(&mut hil.camera);
        let after = flowvel_testkit::allocations();
        if now > 2_000_000 {
            in_loop += after - before;
            frames += usize::from(out.is_some());
        }
        hil.autopilot.read_incoming(now);
        hil.clock.advance(1000);
    }
    assert!(frames > 100, "{frames} frames");
    assert!(hil.runtime.counters.fixes > 100);
    assert_eq!(in_loop, 0, "{in_loop} allocations in {frames} steady-state frames");
    // Non-vacuity: the counter does see allocations.
    let before = flowvel_testkit::allocations();
    let v: Vec<u8> = Vec::with_capacity(std::hint::black_box(16));
    drop(v);
    assert!(flowvel_testkit::allocations() > before);
}
