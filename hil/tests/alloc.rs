#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The loop allocates nothing per frame in its steady state: allocations are
//! counted on the loop's thread around every `Runtime::step` after a
//! warm-up (the simulated devices outside the loop may allocate, and so may
//! the recorder's writer thread; the loop may not).

use flowvel_hil::{Hil, HilOptions, Scenario};
use flowvel_msgs::Clock;

#[global_allocator]
static A: flowvel_testkit::Counting = flowvel_testkit::Counting;

/// Steps the loop on a 1 ms grid until `end_us`; returns the allocations
/// on this thread inside `Runtime::step` after `warm_us`, and the frames
/// processed then.
fn count_step_allocations(hil: &mut Hil, warm_us: u64, end_us: u64) -> (usize, usize) {
    let (mut in_loop, mut frames) = (0usize, 0usize);
    while hil.clock.now_us() < end_us {
        let now = hil.clock.now_us();
        hil.autopilot.run_until(now);
        hil.camera.run_until(now);
        let before = flowvel_testkit::thread_allocations();
        let out = hil.runtime.step(&mut hil.camera);
        let after = flowvel_testkit::thread_allocations();
        if now > warm_us {
            in_loop += after - before;
            frames += usize::from(out.is_some());
        }
        hil.autopilot.read_incoming(now);
        hil.clock.advance(1000);
    }
    (in_loop, frames)
}

#[test]
fn steady_state_loop_does_not_allocate() {
    let s = Scenario::load("canyon").unwrap();
    let mut hil = Hil::build(&s, &HilOptions { duration_s: Some(6.0), ..Default::default() }).unwrap();
    let (in_loop, frames) = count_step_allocations(&mut hil, 2_000_000, 6_000_000);
    assert!(frames > 100, "{frames} frames");
    assert!(hil.runtime.counters.fixes > 100);
    assert_eq!(in_loop, 0, "{in_loop} allocations in {frames} steady-state frames");
    // Non-vacuity: the counter does see allocations.
    let before = flowvel_testkit::thread_allocations();
    let v: Vec<u8> = Vec::with_capacity(std::hint::black_box(16));
    drop(v);
    assert!(flowvel_testkit::thread_allocations() > before);
}

/// The same with the recorder on: what it copies goes into recycled
/// buffers and through a bounded queue, so the loop's thread still
/// allocates nothing per frame (the writer thread does, on its own).
#[test]
fn recording_adds_no_allocation_to_the_loop() {
    let dir = std::env::temp_dir().join(format!("flowvel-alloc-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("alloc.mcap");
    let s = Scenario::load("canyon").unwrap();
    let opts = HilOptions {
        duration_s: Some(6.0),
        record: Some(flowvel_record::RecordOptions::new(&path)),
        ..Default::default()
    };
    let mut hil = Hil::build(&s, &opts).unwrap();
    let rec = hil.recorder.clone().unwrap();
    let (mut in_loop, mut frames) = (0usize, 0usize);
    while hil.clock.now_us() < 6_000_000 {
        let now = hil.clock.now_us();
        hil.autopilot.run_until(now);
        hil.camera.run_until(now);
        rec.set_now(now);
        let before = flowvel_testkit::thread_allocations();
        let out = hil.runtime.step(&mut flowvel_record::RecFrames { inner: &mut hil.camera, rec: Some(&rec) });
        if let Some(o) = &out {
            rec.outcome(&hil.runtime, o, now);
        }
        let after = flowvel_testkit::thread_allocations();
        if now > 2_000_000 {
            in_loop += after - before;
            frames += usize::from(out.is_some());
        }
        hil.autopilot.read_incoming(now);
        // Let the writer keep up, as a real frame interval would.
        if out.is_some() {
            std::thread::sleep(std::time::Duration::from_micros(300));
        }
        hil.clock.advance(1000);
    }
    let report = rec.finish();
    assert!(frames > 100, "{frames} frames");
    assert!(report.written > 1000, "{report:?}");
    assert_eq!(report.stopped, None);
    assert_eq!(in_loop, 0, "{in_loop} allocations in {frames} steady-state frames with the recorder on");
    let before = flowvel_testkit::thread_allocations();
    let v: Vec<u8> = Vec::with_capacity(std::hint::black_box(16));
    drop(v);
    assert!(flowvel_testkit::thread_allocations() > before);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Short of time (modelled cost of a Pi-class core at 200 fps) the loop
/// lowers its feature target and spreads full detections over frames: that
/// too allocates nothing.
#[test]
fn a_loop_short_of_time_does_not_allocate() {
    let s = Scenario::load("dash200").unwrap();
    let opts = HilOptions { duration_s: Some(4.0), cpu_scale: Some(8.0), modelled: true, ..Default::default() };
    let mut hil = Hil::build(&s, &opts).unwrap();
    let (in_loop, frames) = count_step_allocations(&mut hil, 1_500_000, 4_000_000);
    assert!(frames > 300, "{frames} frames");
    assert!(hil.runtime.counters.target_cuts > 0, "the target was never lowered");
    assert!(hil.runtime.feature_target() < 100);
    assert_eq!(in_loop, 0, "{in_loop} allocations in {frames} steady-state frames");
}
