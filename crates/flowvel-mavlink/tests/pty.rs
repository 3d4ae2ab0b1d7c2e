#![allow(clippy::unwrap_used, clippy::expect_used)]
//! Round trip through a pseudo-terminal pair: the same termios path as a UART.

use std::fs::File;
use std::io::{Read, Write};
use std::os::fd::OwnedFd;
use std::time::{Duration, Instant};

use flowvel_mavlink::mavlink::dialects::ardupilotmega::{
    MavAutopilot, MavMessage, MavModeFlag, MavType, ATTITUDE_QUATERNION_DATA, HEARTBEAT_DATA, RAW_IMU_DATA,
};
use flowvel_mavlink::{AutopilotLink, Connection, Encoder, LinkConfig, Parser, Telemetry};

fn pty() -> (File, String) {
    let r = nix::pty::openpty(None, None).unwrap();
    let path = nix::unistd::ttyname(&r.slave).unwrap().to_string_lossy().into_owned();
    let master: OwnedFd = r.master;
    // Keep the slave open in this process too, so the pair stays up.
    std::mem::forget(r.slave);
    let flags = nix::fcntl::fcntl(&master, nix::fcntl::FcntlArg::F_GETFL).unwrap();
    let flags = nix::fcntl::OFlag::from_bits_truncate(flags) | nix::fcntl::OFlag::O_NONBLOCK;
    nix::fcntl::fcntl(&master, nix::fcntl::FcntlArg::F_SETFL(flags)).unwrap();
    (File::from(master), path)
}

#[test]
fn telemetry_in_and_heartbeat_out_over_a_pty() {
    let (mut master, path) = pty();
    let conn = Connection::open(&format!("serial:{path}:921600")).unwrap();
    let mut link = AutopilotLink::new(conn, LinkConfig::default());
    let mut ap = Encoder::new(1, 1);
    let mut bytes = Vec::new();
    bytes.extend_from_slice(ap.encode(&MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode: MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
        ..Default::default()
    })));
    bytes.extend_from_slice(&[0x55, 0xFD, 0x01]); // garbage
    bytes.extend_from_slice(ap.encode(&MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
        time_boot_ms: 1000,
        q1: 2.0, // unnormalised on purpose
        yawspeed: 0.5,
        ..Default::default()
    })));
    bytes.extend_from_slice(ap.encode(&MavMessage::RAW_IMU(RAW_IMU_DATA {
        time_usec: 1_000_500,
        zacc: -1000,
        ..Default::default()
    })));
    master.write_all(&bytes).unwrap();

    let mut got = Vec::new();
    let t0 = Instant::now();
    while got.len() < 3 && t0.elapsed() < Duration::from_secs(5) {
        link.poll(t0.elapsed().as_micros() as u64, |t| got.push(t));
        std::thread::sleep(Duration::from_millis(2));
    }
    assert!(matches!(got[0], Telemetry::Heartbeat { system_id: 1, armed: true, .. }), "{got:?}");
    let Telemetry::AttitudeQuaternion(a) = got[1] else { panic!("{got:?}") };
    assert_eq!(a.q_wxyz, [1.0, 0.0, 0.0, 0.0]);
    assert!((a.rates_body[2] - 0.5).abs() < 1e-7);
    let Telemetry::Imu(i) = got[2] else { panic!("{got:?}") };
    assert!((i.accel_body[2] + 9.80665).abs() < 1e-9);
    assert!(link.stats().parser.garbage_bytes >= 1);

    // Our side: heartbeat, time sync and interval requests reach the "autopilot".
    link.tick(10);
    let mut p = Parser::new();
    let mut buf = [0u8; 512];
    let mut seen = Vec::new();
    let t0 = Instant::now();
    while seen.len() < 6 && t0.elapsed() < Duration::from_secs(5) {
        match master.read(&mut buf) {
            Ok(n) if n > 0 => {
                p.push(&buf[..n]);
                while let Some((h, m)) = p.next_message() {
                    assert_eq!(h.component_id, 197);
                    seen.push(m);
                }
            }
            _ => std::thread::sleep(Duration::from_millis(2)),
        }
    }
    assert!(seen
        .iter()
        .any(|m| matches!(m, MavMessage::HEARTBEAT(h) if h.mavtype == MavType::MAV_TYPE_ONBOARD_CONTROLLER)));
    assert!(seen.iter().any(|m| matches!(m, MavMessage::TIMESYNC(t) if t.tc1 == 0)));
    let intervals = seen
        .iter()
        .filter(|m| matches!(m, MavMessage::COMMAND_LONG(c) if c.command as u32 == 511 && c.target_system == 1))
        .count();
    assert_eq!(intervals, 4);
}
