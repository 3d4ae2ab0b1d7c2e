#![allow(clippy::unwrap_used, clippy::expect_used)]
//! Record and replay: a HIL flight recorded to MCAP is a valid file with
//! every channel, replays to the same estimates, exports to a plain folder
//! that replays close to the truth, and bad recordings end in clear errors.

use std::path::{Path, PathBuf};

use flowvel_hil::replay::{folder_config, folder_meta, replay, ReplayOptions};
use flowvel_hil::sim::{runtime_config, FlightLog};
use flowvel_hil::{Hil, HilOptions, Scenario};
use flowvel_record::{read, topic, RecordOptions};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("flowvel-record-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn fly_recorded(s: &Scenario, path: &Path, seconds: f64) -> FlightLog {
    let opts = HilOptions { duration_s: Some(seconds), record: Some(RecordOptions::new(path)), ..Default::default() };
    Hil::build(s, &opts).unwrap().run(&mut |_| {})
}

#[test]
fn a_recorded_flight_is_valid_mcap_and_replays_to_the_same_estimates() {
    let dir = tmp("roundtrip");
    let path = dir.join("square.mcap");
    let s = Scenario::load("square").unwrap();
    let log = fly_recorded(&s, &path, 5.0);
    let rep = log.recording.clone().unwrap();
    assert_eq!(rep.stopped, None);
    assert_eq!(rep.dropped, 0, "{rep:?}");

    // The crate's reader: the summary section and every message parse.
    let buf = std::fs::read(&path).unwrap();
    let summary = flowvel_record::mcap::read::Summary::read(&buf).unwrap().expect("a summary section");
    let topics: Vec<&str> = summary.channels.values().map(|c| c.topic.as_str()).collect();
    let mut seen = std::collections::BTreeMap::<String, u64>::new();
    for m in flowvel_record::mcap::MessageStream::new(&buf).unwrap() {
        let m = m.unwrap();
        serde_json::from_slice::<serde_json::Value>(&m.data).unwrap();
        *seen.entry(m.channel.topic.clone()).or_default() += 1;
    }
    for t in [
        topic::IMAGE,
        topic::ANNOTATIONS,
        topic::MAVLINK_RX,
        topic::MAVLINK_TX,
        topic::MAVLINK_SENT,
        topic::IMU,
        topic::ATTITUDE,
        topic::SONAR_I2C,
        topic::RANGE,
        topic::ESTIMATE,
        topic::FRAME,
        topic::COUNTERS,
        topic::HEALTH,
        topic::TRUTH,
    ] {
        assert!(topics.contains(&t), "channel {t} missing");
        assert!(seen.get(t).copied().unwrap_or(0) > 0, "no messages on {t}: {seen:?}");
    }
    let schemas: Vec<&str> = summary.schemas.values().map(|s| s.name.as_str()).collect();
    assert!(schemas.contains(&"foxglove.RawImage") && schemas.contains(&"foxglove.ImageAnnotations"));
    assert_eq!(seen[topic::IMAGE], log.counters.frames, "every frame's image");

    // Replay: bit-identical estimates.
    let rec = read::read_mcap(&path).unwrap();
    assert_eq!(rec.metadata.get("source").map(String::as_str), Some("hil"));
    let s2 = Scenario::parse("square", &rec.metadata["scenario"]).unwrap();
    let cfg = runtime_config(&s2, &HilOptions::default()).unwrap();
    let again = replay(&rec, cfg, &ReplayOptions::default(), &mut |_| {}).unwrap();
    assert!(log.samples.len() > 100, "{} samples", log.samples.len());
    assert_eq!(again.samples.len(), log.samples.len());
    for (a, b) in log.samples.iter().zip(&again.samples) {
        assert_eq!((a.t_s, a.v_est, a.used), (b.t_s, b.v_est, b.used));
    }
    assert_eq!(again.counters.fixes, log.counters.fixes);
    assert_eq!(again.counters.frames, log.counters.frames);
    // What the recorded run published is what the replay published.
    assert_eq!(rec.estimates.len() as u64, log.counters.fixes);
    for (e, s) in rec.estimates.iter().zip(&again.samples) {
        assert_eq!(e.1, s.v_est);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_folder_made_from_a_recording_replays_close_to_the_truth() {
    let dir = tmp("folder");
    let path = dir.join("canyon.mcap");
    let s = Scenario::load("canyon").unwrap();
    let log = fly_recorded(&s, &path, 5.0);
    let rec = read::read_mcap(&path).unwrap();
    let cfg = runtime_config(&s, &HilOptions::default()).unwrap();
    let folder = dir.join("canyon");
    let n = flowvel_record::folder::write(&rec, &folder_meta(&cfg), &folder).unwrap();
    assert_eq!(n, rec.frames.len());
    let f = flowvel_record::folder::read(&folder).unwrap();
    assert_eq!(f.frames.len(), rec.frames.len());
    let fcfg = folder_config(cfg.clone(), f.folder.as_ref().unwrap()).unwrap();
    let out = replay(&f, fcfg, &ReplayOptions::default(), &mut |_| {}).unwrap();
    let (hil, folder_rms) = (log.summary().rms_m_s.horizontal, out.summary().rms_m_s.horizontal);
    println!(
        "canyon 5 s: HIL {hil:.4} m/s over {} fixes; folder replay {folder_rms:.4} m/s over {} fixes",
        log.samples.len(),
        out.samples.len()
    );
    // Not the same bytes (IMU as HIGHRES_IMU on a shared clock, frames
    // taken when read out): close, not equal.
    assert!(out.samples.len() as f64 > 0.8 * log.samples.len() as f64);
    assert!(folder_rms < 0.05, "folder replay RMS {folder_rms}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_full_disk_stops_the_recorder_not_the_flight() {
    let s = Scenario::load("square").unwrap();
    let log = fly_recorded(&s, Path::new("/dev/full"), 3.0);
    let rep = log.recording.unwrap();
    let why = rep.stopped.expect("the recorder says why it stopped");
    assert!(why.contains("No space") || why.contains("space"), "{why}");
    assert!(log.counters.fixes > 60, "the flight went on: {} fixes", log.counters.fixes);
    // An unwritable path: a clear error before the flight.
    let bad = HilOptions { record: Some(RecordOptions::new("/nonexistent-dir/x.mcap")), ..Default::default() };
    let e = Hil::build(&s, &bad).unwrap_err().to_string();
    assert!(e.contains("/nonexistent-dir/x.mcap"), "{e}");
}

#[test]
fn bad_recordings_end_in_clear_errors() {
    let dir = tmp("bad");
    let path = dir.join("ok.mcap");
    let s = Scenario::load("square").unwrap();
    fly_recorded(&s, &path, 1.0);
    let buf = std::fs::read(&path).unwrap();

    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &buf[..buf.len() / 2]).unwrap();
    let e = read::read_mcap(&cut).unwrap_err().to_string();
    assert!(e.contains("cut.mcap") && e.contains("truncated"), "{e}");

    let junk = dir.join("junk.mcap");
    std::fs::write(&junk, b"not an mcap file at all").unwrap();
    let e = read::read_mcap(&junk).unwrap_err().to_string();
    assert!(e.contains("junk.mcap"), "{e}");
    assert!(read::read_mcap(&dir.join("missing.mcap")).is_err());

    // A folder and its failures, one at a time.
    let rec = read::read_mcap(&path).unwrap();
    let cfg = runtime_config(&s, &HilOptions::default()).unwrap();
    let folder = dir.join("f");
    flowvel_record::folder::write(&rec, &folder_meta(&cfg), &folder).unwrap();
    assert!(flowvel_record::folder::read(&folder).is_ok());
    let edit = |file: &str, f: &dyn Fn(&str) -> String| {
        let p = folder.join(file);
        let orig = std::fs::read_to_string(&p).unwrap();
        std::fs::write(&p, f(&orig)).unwrap();
        let e = flowvel_record::folder::read(&folder).map(|_| ()).unwrap_err().to_string();
        std::fs::write(&p, orig).unwrap();
        e
    };
    let e = edit("imu.csv", &|t| t.replacen("\n", "\n0,NaN,0,0,0,0,-9.8\n", 1));
    assert!(e.contains("imu.csv") && e.contains("line 2"), "{e}");
    let e = edit("range.csv", &|t| {
        let mut l: Vec<&str> = t.lines().collect();
        l.swap(1, 2);
        l.join("\n")
    });
    assert!(e.contains("range.csv") && e.contains("does not rise"), "{e}");
    let e = edit("frames.csv", &|t| t.replace("frames/000001.pgm", "frames/nope.pgm"));
    assert!(e.contains("frames.csv") && e.contains("missing"), "{e}");
    let e = edit("attitude.csv", &|t| t.replacen("\n", "\n1,2,3\n", 1));
    assert!(e.contains("attitude.csv") && e.contains("columns"), "{e}");
    let e = edit("recording.toml", &|t| t.replace("fx = ", "fx = -"));
    assert!(e.contains("recording.toml") && e.contains("fx"), "{e}");

    // A frame of the wrong size replays as a counted no-fix, not a panic.
    let p = folder.join("frames/000003.pgm");
    let mut pgm = b"P5
8 8
255
"
    .to_vec();
    pgm.extend_from_slice(&[0u8; 64]);
    std::fs::write(&p, pgm).unwrap();
    let f = flowvel_record::folder::read(&folder).unwrap();
    let fcfg = folder_config(cfg, f.folder.as_ref().unwrap()).unwrap();
    let out = replay(&f, fcfg, &ReplayOptions::default(), &mut |_| {}).unwrap();
    assert_eq!(out.counters.wrong_frame_size, 1);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn png_frames_are_smaller_and_replay_the_same() {
    let dir = tmp("png");
    let s = Scenario::load("square").unwrap();
    let (raw, png) = (dir.join("raw.mcap"), dir.join("png.mcap"));
    let a = fly_recorded(&s, &raw, 2.0);
    let opts = HilOptions {
        duration_s: Some(2.0),
        record: Some(RecordOptions { png: true, ..RecordOptions::new(&png) }),
        ..Default::default()
    };
    let b = Hil::build(&s, &opts).unwrap().run(&mut |_| {});
    let (ra, rb) = (a.recording.unwrap(), b.recording.unwrap());
    println!("2 s of square: raw {} bytes, PNG {} bytes", ra.bytes, rb.bytes);
    assert!(rb.bytes < ra.bytes * 3 / 4, "PNG {} vs raw {}", rb.bytes, ra.bytes);
    let (x, y) = (read::read_mcap(&raw).unwrap(), read::read_mcap(&png).unwrap());
    assert_eq!(x.frames, y.frames, "lossless: the same pixels");
    let _ = std::fs::remove_dir_all(&dir);
}
