#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `flowvel calibrate mount` on a flight without rotation: refused with the
//! axes named, a failure exit status, and the config left alone.

use std::process::Command;

#[test]
fn calibrate_mount_refuses_a_level_flight_and_leaves_the_config() {
    let dir = std::env::temp_dir().join(format!("flowvel-calibrate-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("flowvel.toml");
    std::fs::write(&cfg, "[mount]\nlever_arm_m = [0.05, 0.0, 0.03]  # measured with a ruler\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_flowvel"))
        .args(["calibrate", "mount", "--scenario", "mountcal-level", "--duration", "5", "--quiet", "--write-config"])
        .arg(&cfg)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("not enough rotation") && err.contains("missing: roll, pitch, yaw"), "{err}");
    let text = std::fs::read_to_string(&cfg).unwrap();
    assert_eq!(text, "[mount]\nlever_arm_m = [0.05, 0.0, 0.03]  # measured with a ruler\n");
    std::fs::remove_dir_all(&dir).ok();
}
