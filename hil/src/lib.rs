//! flowvel-hil: the simulated world and devices for hardware-in-the-loop
//! runs of the real loop on any machine (SPEC sections 9-12).
//!
//! The loop ([`flowvel_runtime::Runtime`]) runs unchanged: the autopilot is
//! a model writing real MAVLink bytes into the link's byte stream, the sonar
//! an I2C device model under the real MB1242 driver, the camera a renderer
//! of a textured scene at the pose of each exposure. One simulated clock
//! drives everything, so runs are deterministic; in timing-faithful mode
//! the clock also advances by the measured compute time times `cpu_scale`.

pub mod ardupilot;
pub mod calib;
pub mod devices;
pub mod probe;
pub mod replay;
pub mod scenario;
pub mod scene;
pub mod sim;
pub mod trajectory;

pub use scenario::Scenario;
pub use sim::{FlightLog, FlightSummary, Hil, HilOptions};
