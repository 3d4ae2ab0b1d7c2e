//! `flowvel hil --report`: a self-contained page with the SVG plots (and a
//! frame with its tracks) inline,
//! written with no font (the font loader is pointed at nothing).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

#[test]
fn report_embeds_svg_plots_and_needs_no_font() {
    let dir = std::env::temp_dir().join(format!("flowvel-report-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = Command::new(env!("CARGO_BIN_EXE_flowvel"))
        .args(["hil", "--duration", "1.5", "--quiet", "--report"])
        .arg(&dir)
        .env("FLOWVEL_FONT", "/nonexistent/font.ttf")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(!stdout.contains("note:"), "no fallback: {stdout}");
    let html = std::fs::read_to_string(dir.join("index.html")).unwrap();
    assert_eq!(html.matches("<svg ").count(), 5, "four plots and the frame with its tracks inline");
    // The only raster is the camera frame, inside its SVG under the tracks.
    let frame = std::fs::read_to_string(dir.join("frame.svg")).unwrap();
    assert!(html.contains(frame.trim()) && frame.contains("data:image/png") && frame.contains("<line "));
    assert_eq!(html.matches("data:image/png").count(), 1);
    for stem in ["velocity", "error", "timing", "features"] {
        let svg = std::fs::read_to_string(dir.join(format!("{stem}.svg"))).unwrap();
        assert!(html.contains(svg.trim()), "{stem}.svg is inline");
        assert!(svg.matches("<text").count() >= 5, "{stem}: text stays text");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
