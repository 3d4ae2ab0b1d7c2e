#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `flowvel config check` on the documented default and on a broken file,
//! `flowvel run` on a machine without the camera backend, and the doctor's
//! board part in a build without the `pi` feature.

use std::process::Command;

fn flowvel(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_flowvel")).args(args).output().unwrap()
}

#[test]
fn default_config_checks_and_errors_name_their_fields() {
    let dir = std::env::temp_dir().join(format!("flowvel-cfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let def = flowvel(&["config", "default"]);
    assert!(def.status.success());
    let good = dir.join("good.toml");
    std::fs::write(&good, &def.stdout).unwrap();
    let ok = flowvel(&["config", "check", good.to_str().unwrap()]);
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));

    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "[camera]\nfps = 90\n[sonar]\naddress = 200\n[autopilot]\noutput = \"gps\"\n[pipeline]\nfallback_radius_px = -1.0\nwindow_sigma_px = -2.0\nphotometric = \"auto\"\n").unwrap();
    let e = flowvel(&["config", "check", bad.to_str().unwrap()]);
    assert_eq!(e.status.code(), Some(1));
    let msg = String::from_utf8_lossy(&e.stderr);
    for f in [
        "camera.fps",
        "sonar.address",
        "autopilot.output",
        "pipeline.fallback_radius_px",
        "pipeline.window_sigma_px",
        "pipeline.photometric",
        "6 problem",
    ] {
        assert!(msg.contains(f), "{f} missing: {msg}");
    }
    let typo = dir.join("typo.toml");
    std::fs::write(&typo, "[pipline]\nreject = true\n").unwrap();
    let e = flowvel(&["config", "check", typo.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&e.stderr).contains("pipline"));

    // Without the camera backend `run` refuses clearly (after validating the config).
    let r = flowvel(&["run", "--config", good.to_str().unwrap()]);
    assert_eq!(r.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&r.stderr).contains("camera backend not compiled in"));
}

#[test]
fn import_intrinsics_prints_writes_and_refuses() {
    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/intrinsics");
    let kalibr = fixtures.join("kalibr_camchain_equidistant.yaml");
    let out = flowvel(&["config", "import-intrinsics", kalibr.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.starts_with("[camera]\n") && text.contains("distortion_model = \"equidistant\""), "{text}");

    let dir = std::env::temp_dir().join(format!("flowvel-import-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("flowvel.toml");
    std::fs::write(&cfg, flowvel(&["config", "default"]).stdout).unwrap();
    let ros = fixtures.join("ros_ost_plumb_bob.yaml");
    let w = flowvel(&["config", "import-intrinsics", ros.to_str().unwrap(), "--write", cfg.to_str().unwrap()]);
    assert!(w.status.success(), "{}", String::from_utf8_lossy(&w.stderr));
    let written = std::fs::read_to_string(&cfg).unwrap();
    assert!(written.contains("fx = 507.10215") && written.contains("# Sensor mode of the Pi Camera v2"), "{written}");
    let ok = flowvel(&["config", "check", cfg.to_str().unwrap()]);
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));

    // A file that is no calibration, and a calibration of the other mode: one-line errors, exit 1.
    for (file, args, needle) in [
        (fixtures.join("README.md"), vec![], "not valid YAML"),
        (ros, vec!["--mode", "cropped"], "another sensor mode"),
    ] {
        let mut a = vec!["config", "import-intrinsics", file.to_str().unwrap()];
        a.extend(args);
        let e = flowvel(&a);
        assert_eq!(e.status.code(), Some(1));
        let msg = String::from_utf8_lossy(&e.stderr);
        assert!(msg.contains(needle) && msg.lines().count() == 1, "{msg}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// On x86 (no `pi` feature) the doctor's board part says it cannot check
/// here, and `--only` leaves out the parts not asked for (the autopilot is
/// then not required).
#[cfg(not(feature = "pi"))]
#[test]
fn doctor_board_check_is_not_available_here() {
    let out = flowvel(&["doctor", "--only", "board", "--json", "--seconds", "0.1"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let d: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(d["ok"], true);
    assert_eq!(d["board"]["available"], false);
    assert!(d["board"]["note"].as_str().unwrap().contains("board check not available here"), "{d}");
    assert_eq!(d["autopilot"]["error"], "skipped (--only)");
    assert_eq!(d["camera"]["configured"], false);
    let text = flowvel(&["doctor", "--only", "board", "--seconds", "0.1"]);
    assert!(String::from_utf8_lossy(&text.stdout).contains("[--] board"));
}

/// `flowvel hil | head -1`: a reader that goes away ends the output, not the
/// program (Rust ignores SIGPIPE, and `println!` panics on EPIPE). The pipe's
/// read end is closed before the flight ends, so every write fails.
#[test]
fn a_closed_stdout_ends_the_output_not_the_run() {
    let dir = std::env::temp_dir().join(format!("flowvel-pipe-{}", std::process::id()));
    let mut child = Command::new(env!("CARGO_BIN_EXE_flowvel"))
        .args(["hil", "--duration", "0.5", "--report"])
        .arg(&dir)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{:?}: {err}", out.status);
    assert!(!err.contains("panicked"), "{err}");
    // The work after the first line was still done.
    assert!(dir.join("frames.csv").is_file(), "no report in {}", dir.display());
    let _ = std::fs::remove_dir_all(&dir);

    // Any other failure of stdout (a full disk) is one warning, no panic.
    let full = std::fs::OpenOptions::new().write(true).open("/dev/full").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_flowvel")).args(["config", "default"]).stdout(full).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && !err.contains("panicked"), "{:?}: {err}", out.status);
    assert_eq!(err.matches("standard output failed").count(), 1, "{err}");
}
