#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `flowvel hil --record` then `flowvel replay`: the same figures from the
//! recording, a parameter changed with `--set` changes them, an exported
//! folder replays, and a broken file is a clear error (exit 1, no panic).

use std::process::Command;

fn flowvel(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_flowvel")).args(args).output().unwrap()
}

fn json(p: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

/// An empty scratch folder for one test.
fn scratch(tag: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("flowvel-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn record_replay_and_change_a_parameter() {
    let dir = scratch("replay-cli");
    let p = |n: &str| dir.join(n).to_str().unwrap().to_string();
    let hil = flowvel(&[
        "hil",
        "--scenario",
        "canyon",
        "--duration",
        "3",
        "--quiet",
        "--record",
        &p("c.mcap"),
        "--json",
        &p("hil.json"),
    ]);
    assert!(hil.status.success(), "{}", String::from_utf8_lossy(&hil.stderr));
    assert!(String::from_utf8_lossy(&hil.stdout).contains("recording: "));

    let rep = flowvel(&["replay", &p("c.mcap"), "--quiet", "--json", &p("replay.json")]);
    assert!(rep.status.success(), "{}", String::from_utf8_lossy(&rep.stderr));
    let (a, b) = (json(&dir.join("hil.json")), json(&dir.join("replay.json")));
    assert_eq!(a["fixes"], b["fixes"]);
    assert_eq!(a["rms_m_s"], b["rms_m_s"], "replay of a deterministic recording");
    assert_eq!(a["max_err_m_s"], b["max_err_m_s"]);

    let off = flowvel(&["replay", &p("c.mcap"), "--quiet", "--set", "pipeline.reject=false", "--json", &p("off.json")]);
    assert!(off.status.success(), "{}", String::from_utf8_lossy(&off.stderr));
    let c = json(&dir.join("off.json"));
    let (with, without) = (b["rms_m_s"]["horizontal"].as_f64().unwrap(), c["rms_m_s"]["horizontal"].as_f64().unwrap());
    println!("canyon 3 s replayed: rejection on {with:.4} m/s, off {without:.4} m/s");
    assert!(without > 2.0 * with, "rejection off must show on the same data: {with} vs {without}");

    let ex = flowvel(&["replay", &p("c.mcap"), "--export-folder", &p("folder")]);
    assert!(ex.status.success(), "{}", String::from_utf8_lossy(&ex.stderr));
    assert!(dir.join("folder/recording.toml").is_file() && dir.join("folder/frames/000000.pgm").is_file());
    let fr = flowvel(&["replay", &p("folder"), "--quiet", "--json", &p("folder.json")]);
    assert!(fr.status.success(), "{}", String::from_utf8_lossy(&fr.stderr));
    assert!(json(&dir.join("folder.json"))["fixes"].as_u64().unwrap() > 50);

    let bytes = std::fs::read(dir.join("c.mcap")).unwrap();
    std::fs::write(dir.join("cut.mcap"), &bytes[..bytes.len() / 3]).unwrap();
    let bad = flowvel(&["replay", &p("cut.mcap"), "--quiet"]);
    assert_eq!(bad.status.code(), Some(1));
    let msg = String::from_utf8_lossy(&bad.stderr);
    assert!(msg.contains("cut.mcap") && !msg.contains("panicked"), "{msg}");
    let bad = flowvel(&["replay", &p("c.mcap"), "--quiet", "--set", "pipeline.max_features=-3"]);
    assert_ne!(bad.status.code(), Some(0));
    assert!(!String::from_utf8_lossy(&bad.stderr).contains("panicked"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// The mount calibration reads a recording: `hil --record` of the perturbed
/// `mountcal` flight, then `calibrate mount FILE` recovers the true mount
/// from it (issue 15: <= 5 mm, <= 0.3 deg).
#[test]
fn calibrate_mount_from_a_recording() {
    let dir = scratch("cal-rec");
    let p = |n: &str| dir.join(n).to_str().unwrap().to_string();
    let hil = flowvel(&["hil", "--scenario", "mountcal", "--duration", "12", "--quiet", "--record", &p("m.mcap")]);
    assert!(hil.status.success(), "{}", String::from_utf8_lossy(&hil.stderr));
    let cal = flowvel(&["calibrate", "mount", &p("m.mcap"), "--quiet", "--json", &p("cal.json")]);
    assert!(cal.status.success(), "{}", String::from_utf8_lossy(&cal.stderr));
    let j = json(&dir.join("cal.json"));
    let (c, t) = (&j["calibrated"], &j["truth"]);
    for k in 0..3 {
        let e = (c["lever_arm_m"][k].as_f64().unwrap() - t["lever_arm_m"][k].as_f64().unwrap()).abs();
        assert!(e <= 0.005, "T1[{k}] off by {e} m");
    }
    for k in ["camera_roll_deg", "camera_pitch_deg", "camera_yaw_deg"] {
        let e = (c[k].as_f64().unwrap() - t[k].as_f64().unwrap()).abs();
        assert!(e <= 0.3, "{k} off by {e} deg");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A replay recorded again (`replay --record`) replays to the same figures:
/// the re-recording carries what rebuilds the loop (a HIL flag given on the
/// command line, a folder's camera and mount, the configuration as used),
/// not only the frames.
#[test]
fn a_replay_recorded_again_replays_the_same() {
    let dir = scratch("rerecord");
    let p = |n: &str| dir.join(n).to_str().unwrap().to_string();
    let run = |args: &[&str]| {
        let o = flowvel(args);
        assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
        let out = String::from_utf8_lossy(&o.stdout).to_string();
        // A replay's recorder waits for its writer: nothing is dropped.
        if args[0] == "replay" && args.contains(&"--record") {
            assert!(out.contains(" 0 dropped"), "{args:?}: {out}");
        }
    };
    let same = |a: &str, b: &str| {
        let (x, y) = (json(&dir.join(a)), json(&dir.join(b)));
        assert!(x["fixes"].as_u64().unwrap() > 50, "{a}: {}", x["fixes"]);
        assert_eq!((&x["fixes"], &x["rms_m_s"]), (&y["fixes"], &y["rms_m_s"]), "{a} vs {b}");
    };
    // Rejection off by a flag, not by the scenario: only the metadata says so.
    let hil = ["hil", "--scenario", "canyon", "--duration", "3", "--quiet", "--reject", "false"];
    run(&[&hil[..], &["--record", &p("c.mcap"), "--json", &p("hil.json")]].concat());
    run(&["replay", &p("c.mcap"), "--quiet", "--record", &p("r.mcap"), "--json", &p("r.json")]);
    run(&["replay", &p("r.mcap"), "--quiet", "--json", &p("rr.json")]);
    same("hil.json", "r.json");
    same("r.json", "rr.json");

    run(&["replay", &p("c.mcap"), "--export-folder", &p("folder")]);
    run(&["replay", &p("folder"), "--quiet", "--record", &p("f.mcap"), "--json", &p("f.json")]);
    run(&["replay", &p("f.mcap"), "--quiet", "--json", &p("ff.json")]);
    same("f.json", "ff.json");
    let _ = std::fs::remove_dir_all(&dir);
}
