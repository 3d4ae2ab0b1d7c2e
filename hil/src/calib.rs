//! Mount calibration flights: a scenario flown through the real loop with
//! the calibration's observation taken after every step
//! ([`flowvel_runtime::mount_cal::observe`]). A recording replayed through
//! the loop produces the same stream; the estimator does not care which.

use std::cell::RefCell;
use std::rc::Rc;

use flowvel_runtime::mount_cal::{observe, MountObs};

use crate::scenario::Scenario;
use crate::sim::{FlightLog, Hil, HilError, HilOptions};

/// Flies `s` and hands every frame's observation to `sink`; returns the
/// flight's log (velocity errors against the truth).
pub fn fly_observing(
    s: &Scenario,
    opts: &HilOptions,
    sink: &mut dyn FnMut(MountObs),
    progress: &mut dyn FnMut(f64),
) -> Result<FlightLog, HilError> {
    let mut hil = Hil::build(s, opts)?;
    let seen: Rc<RefCell<Vec<MountObs>>> = Rc::default();
    let store = seen.clone();
    hil.step_hook = Some(Box::new(move |rt, out| {
        if let Some(o) = observe(rt, out) {
            store.borrow_mut().push(o);
        }
    }));
    let log = hil.run(progress);
    for o in seen.borrow_mut().drain(..) {
        sink(o);
    }
    Ok(log)
}
