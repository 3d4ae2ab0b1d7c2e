#![allow(clippy::unwrap_used, clippy::expect_used)]
use flowvel_hil::{Hil, HilOptions, Scenario};
use flowvel_msgs::Clock;
fn main() {
    let name = std::env::args().nth(1).unwrap_or("canyon".into());
    let s = Scenario::load(&name).unwrap();
    let mut hil = Hil::build(&s, &HilOptions { duration_s: Some(8.0), ..Default::default() }).unwrap();
    let mut k = 0;
    while hil.clock.now_us() < 8_000_000 {
        let now = hil.clock.now_us();
        hil.autopilot.run_until(now);
        hil.camera.run_until(now);
        let out = hil.runtime.step(&mut hil.camera);
        hil.autopilot.read_incoming(now);
        if let Some(flowvel_runtime::FrameOutcome::Fix { fix, estimate }) = out {
            k += 1;
            if k % 20 == 0 {
                let t = hil.world.truth(estimate.t_us);
                println!("t {:.2} est {:?} true {:.3?} d {:.3} rej {:?}", now as f64*1e-6, estimate.v_ned.map(|x| (x*1000.0).round()/1000.0), t.v_ned, fix.distance_m, hil.runtime.solver().last_reject);
            }
        }
        hil.clock.advance(1000);
    }
    flowvel_vision::io::save_gray(hil.camera.image(), std::path::Path::new("/tmp/frame.png")).unwrap();
}
