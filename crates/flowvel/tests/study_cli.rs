//! Every study listed runs end to end and writes its CSV and PNG files.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

#[test]
fn every_study_writes_csv_and_png() {
    let list = Command::new(env!("CARGO_BIN_EXE_flowvel")).args(["study", "--list"]).output().unwrap();
    assert!(list.status.success());
    let names: Vec<String> = String::from_utf8(list.stdout)
        .unwrap()
        .lines()
        .filter_map(|l| l.split_whitespace().next().map(str::to_string))
        .filter(|n| n != "all")
        .collect();
    assert!(names.len() >= 13, "{names:?}");
    let dir = std::env::temp_dir().join(format!("flowvel-study-{}", std::process::id()));
    let out = Command::new(env!("CARGO_BIN_EXE_flowvel"))
        .args(["study", "all", "--runs", "20", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let files: Vec<String> = String::from_utf8(out.stdout).unwrap().lines().map(str::to_string).collect();
    for n in &names {
        // Files are named after the study's first figure, e.g. 5.13_planes_1ms.png for 5.13-5.14.
        let first = if n.starts_with(char::is_numeric) { n.split('-').next().unwrap() } else { n.as_str() };
        let mine: Vec<&String> = files
            .iter()
            .filter(|f| {
                let base = f.rsplit('/').next().unwrap_or("");
                base.strip_prefix(first).is_some_and(|rest| rest.starts_with(['_', '-']))
            })
            .collect();
        assert!(mine.iter().any(|f| f.ends_with(".csv")), "study {n} wrote no CSV: {files:?}");
        assert!(mine.iter().any(|f| f.ends_with(".png")), "study {n} wrote no PNG");
        for f in mine {
            let len = std::fs::metadata(f).unwrap().len();
            assert!(len > 100, "{f} is only {len} bytes");
            if f.ends_with(".png") {
                let head = std::fs::read(f).unwrap();
                assert_eq!(&head[1..4], b"PNG", "{f}");
            }
        }
    }
    let bad = Command::new(env!("CARGO_BIN_EXE_flowvel")).args(["study", "9.9"]).output().unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("unknown study"));
    let _ = std::fs::remove_dir_all(&dir);
}
