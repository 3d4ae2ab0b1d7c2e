//! The estimate as the MAVLink messages ArduPilot consumes (SPEC section 12).
//! Every builder refuses a non-finite estimate: nothing NaN leaves here.

use flowvel_msgs::{Estimate, RangeSample};
use mavlink::dialects::ardupilotmega::{
    MavCmd, MavComponent, MavDistanceSensor, MavEstimatorType, MavFrame, MavMessage, MavSensorOrientation, MavState,
    MavType, COMMAND_LONG_DATA, DISTANCE_SENSOR_DATA, HEARTBEAT_DATA, ODOMETRY_DATA, OPTICAL_FLOW_DATA,
    VISION_SPEED_ESTIMATE_DATA,
};

/// How the estimate reaches the autopilot (each needs its own parameters, see
/// [`OutputMode::ardupilot_params`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputMode {
    /// VISION_SPEED_ESTIMATE: NED velocity + covariance (EKF3 external-nav velocity).
    VisionSpeed,
    /// ODOMETRY: body velocity, integrated position and attitude, so EKF3's
    /// external-nav position does not time out (ArduPilot issue 23485).
    Odometry,
    /// OPTICAL_FLOW like a PX4FLOW, plus DISTANCE_SENSOR from our sonar.
    OpticalFlow,
}

impl OutputMode {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "vision-speed" | "vision_speed" => Some(Self::VisionSpeed),
            "odometry" => Some(Self::Odometry),
            "optical-flow" | "optical_flow" => Some(Self::OpticalFlow),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::VisionSpeed => "vision-speed",
            Self::Odometry => "odometry",
            Self::OpticalFlow => "optical-flow",
        }
    }

    /// The ArduPilot (Copter 4.x) parameters this mode needs, as (name, value, why).
    pub fn ardupilot_params(self) -> &'static [(&'static str, &'static str, &'static str)] {
        match self {
            Self::VisionSpeed => &[
                ("VISO_TYPE", "1", "accept MAVLink vision messages"),
                ("EK3_SRC1_VELXY", "6", "horizontal velocity from ExternalNav"),
                ("EK3_SRC1_VELZ", "6", "vertical velocity from ExternalNav (or 0)"),
                ("VISO_VEL_M_NSE", "0.1", "velocity noise, m/s (the covariance is ignored)"),
                ("VISO_DELAY_MS", "10", "delay of our estimate"),
            ],
            Self::Odometry => &[
                ("VISO_TYPE", "1", "accept MAVLink vision messages"),
                ("EK3_SRC1_POSXY", "6", "position from ExternalNav (our integrated position)"),
                ("EK3_SRC1_VELXY", "6", "horizontal velocity from ExternalNav"),
                ("EK3_SRC1_VELZ", "6", "vertical velocity from ExternalNav"),
                ("EK3_SRC1_YAW", "1", "keep the compass for yaw"),
            ],
            Self::OpticalFlow => &[
                ("FLOW_TYPE", "5", "optical flow over MAVLink"),
                ("EK3_SRC1_VELXY", "5", "horizontal velocity from optical flow"),
                ("RNGFND1_TYPE", "10", "rangefinder over MAVLink (our DISTANCE_SENSOR)"),
                ("RNGFND1_ORIENT", "25", "rangefinder facing down"),
                ("RNGFND1_MAX_CM", "700", "sonar maximum"),
            ],
        }
    }
}

/// Why a message was not built.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum OutputError {
    #[error("estimate has a non-finite field; nothing sent")]
    NonFinite,
}

fn f(x: f64) -> f32 {
    x as f32
}

/// VISION_SPEED_ESTIMATE (id 103), stamped `usec` on the autopilot's clock.
pub fn vision_speed(e: &Estimate, usec: u64) -> Result<MavMessage, OutputError> {
    if !e.is_finite() {
        return Err(OutputError::NonFinite);
    }
    Ok(MavMessage::VISION_SPEED_ESTIMATE(VISION_SPEED_ESTIMATE_DATA {
        usec,
        x: f(e.v_ned[0]),
        y: f(e.v_ned[1]),
        z: f(e.v_ned[2]),
        covariance: e.cov_ned.map(f),
        reset_counter: e.reset_counter,
    }))
}

/// Upper triangle (row-major, 21 entries) of a 6x6 block-diagonal covariance
/// with a 3x3 block `a` first and a scalar `b` on the last three diagonals.
fn urt6(a: &[f64; 9], b: f64) -> [f32; 21] {
    let mut out = [0f32; 21];
    let mut k = 0;
    for i in 0..6 {
        for j in i..6 {
            out[k] = if i < 3 && j < 3 {
                f(a[i * 3 + j])
            } else if i == j && i >= 3 {
                f(b)
            } else {
                0.0
            };
            k += 1;
        }
    }
    out
}

/// ODOMETRY (id 331): LOCAL_FRD position, BODY_FRD velocity, attitude.
pub fn odometry(e: &Estimate, time_usec: u64) -> Result<MavMessage, OutputError> {
    if !e.is_finite() {
        return Err(OutputError::NonFinite);
    }
    let pv = e.p_var.max(0.0);
    let pose = [pv, 0.0, 0.0, 0.0, pv, 0.0, 0.0, 0.0, pv];
    // Attitude variance: the autopilot's own estimate; a nominal 0.01 rad².
    let pose_covariance = urt6(&pose, 0.01);
    // Velocity covariance in body axes: the NED one has the same trace; keep
    // its diagonal as an isotropic figure (ArduPilot reads only the trace).
    let tr = (e.cov_ned[0] + e.cov_ned[4] + e.cov_ned[8]) / 3.0;
    let vel = [tr, 0.0, 0.0, 0.0, tr, 0.0, 0.0, 0.0, tr];
    Ok(MavMessage::ODOMETRY(ODOMETRY_DATA {
        time_usec,
        x: f(e.p_ned[0]),
        y: f(e.p_ned[1]),
        z: f(e.p_ned[2]),
        q: e.q_wxyz.map(f),
        vx: f(e.v_body[0]),
        vy: f(e.v_body[1]),
        vz: f(e.v_body[2]),
        rollspeed: f(e.rates_body[0]),
        pitchspeed: f(e.rates_body[1]),
        yawspeed: f(e.rates_body[2]),
        pose_covariance,
        velocity_covariance: urt6(&vel, 0.01),
        frame_id: MavFrame::MAV_FRAME_LOCAL_FRD,
        child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
        reset_counter: e.reset_counter,
        estimator_type: MavEstimatorType::MAV_ESTIMATOR_TYPE_VIO,
        quality: ((u32::from(e.quality) * 100) / 255) as i8,
    }))
}

/// OPTICAL_FLOW (id 100) like a PX4FLOW: `flow_x/y` in decipixels over the
/// frame (`f_px` focal length, `dt` frame interval), flow rates in rad/s.
pub fn optical_flow(e: &Estimate, time_usec: u64, f_px: f64, dt_s: f64) -> Result<MavMessage, OutputError> {
    if !(e.is_finite() && f_px.is_finite() && dt_s.is_finite()) {
        return Err(OutputError::NonFinite);
    }
    let dpix = |rate: f64| (rate * dt_s * f_px * 10.0).round().clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16;
    Ok(MavMessage::OPTICAL_FLOW(OPTICAL_FLOW_DATA {
        time_usec,
        flow_comp_m_x: f(e.v_body[0]),
        flow_comp_m_y: f(e.v_body[1]),
        ground_distance: f(e.distance_m),
        flow_x: dpix(e.flow_rate_xy[0]),
        flow_y: dpix(e.flow_rate_xy[1]),
        sensor_id: 0,
        quality: e.quality,
        flow_rate_x: f(e.flow_rate_xy[0]),
        flow_rate_y: f(e.flow_rate_xy[1]),
    }))
}

/// DISTANCE_SENSOR (id 132) from our sonar: downward, ultrasound, 20-765 cm.
pub fn distance_sensor(r: &RangeSample, time_boot_ms: u32) -> Result<MavMessage, OutputError> {
    if !r.range_m.is_finite() {
        return Err(OutputError::NonFinite);
    }
    Ok(MavMessage::DISTANCE_SENSOR(DISTANCE_SENSOR_DATA {
        time_boot_ms,
        min_distance: 20,
        max_distance: 765,
        current_distance: (r.range_m * 100.0).round().clamp(0.0, 65535.0) as u16,
        mavtype: MavDistanceSensor::MAV_DISTANCE_SENSOR_ULTRASOUND,
        id: 0,
        orientation: MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270,
        covariance: 1, // 1 cm² (the sensor's resolution)
        ..Default::default()
    }))
}

/// Our HEARTBEAT: an onboard computer, not an autopilot.
pub fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: mavlink::dialects::ardupilotmega::MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: mavlink::dialects::ardupilotmega::MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// MAV_CMD_SET_MESSAGE_INTERVAL (511) for message `id` at `hz`.
pub fn set_message_interval(target_system: u8, target_component: u8, id: u32, hz: f64) -> MavMessage {
    let interval_us = if hz > 0.0 { (1e6 / hz).round() as f32 } else { -1.0 };
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: id as f32,
        param2: interval_us,
        command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        target_system,
        target_component,
        ..Default::default()
    })
}

/// Our component id: visual-inertial odometry.
pub const OUR_COMPONENT: u8 = MavComponent::MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY as u8;

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn sample_estimate() -> Estimate {
        Estimate {
            t_us: 1,
            t_exposure_us: 0,
            v_ned: [1.0, -0.5, 0.1],
            cov_ned: [0.01, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.02],
            v_body: [0.9, 0.6, 0.1],
            p_ned: [3.0, 4.0, -1.0],
            p_var: 0.5,
            q_wxyz: [1.0, 0.0, 0.0, 0.0],
            rates_body: [0.0, 0.1, 0.0],
            distance_m: 1.0,
            flow_rate_xy: [-0.6, 0.9],
            quality: 200,
            reset_counter: 0,
        }
    }

    #[test]
    fn nan_is_never_built() {
        let mut e = sample_estimate();
        e.v_ned[1] = f64::NAN;
        assert_eq!(vision_speed(&e, 0), Err(OutputError::NonFinite));
        assert_eq!(odometry(&e, 0), Err(OutputError::NonFinite));
        assert_eq!(optical_flow(&e, 0, 500.0, 0.033), Err(OutputError::NonFinite));
        let r = RangeSample { t_us: 0, range_m: f64::INFINITY };
        assert!(distance_sensor(&r, 0).is_err());
    }

    #[test]
    fn covariance_triangle_layout() {
        let a = [1.0, 2.0, 3.0, 2.0, 4.0, 5.0, 3.0, 5.0, 6.0];
        let t = urt6(&a, 9.0);
        // Row 0: (0,0)..(0,5), row 1 starts at index 6 with (1,1).
        assert_eq!(&t[..6], &[1.0, 2.0, 3.0, 0.0, 0.0, 0.0]);
        assert_eq!(&t[6..11], &[4.0, 5.0, 0.0, 0.0, 0.0]);
        assert_eq!(t[11], 6.0);
        assert_eq!(t[15], 9.0);
        assert_eq!(t[20], 9.0);
    }

    #[test]
    fn flow_in_decipixels() {
        let e = sample_estimate();
        let Ok(MavMessage::OPTICAL_FLOW(m)) = optical_flow(&e, 5, 500.0, 0.02) else { panic!() };
        assert_eq!(m.flow_x, -60); // -0.6 rad/s * 0.02 s * 500 px * 10
        assert_eq!(m.flow_y, 90);
        assert_eq!(m.quality, 200);
    }
}
