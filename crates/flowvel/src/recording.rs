//! `--record` for `hil`, `replay` and `run`: the options and the line that
//! says what the recorder wrote.

use std::path::PathBuf;

use clap::Args;

/// Recording a flight (`hil`, `replay`; `run` on the Pi).
#[derive(Debug, Args)]
pub struct RecordArgs {
    /// Record everything the loop saw and did to this MCAP file (Foxglove
    /// opens it; `flowvel replay` runs it again). The loop never waits for
    /// the recorder: what it cannot keep up with is dropped and counted.
    #[arg(long, value_name = "FILE.mcap")]
    pub record: Option<PathBuf>,
    /// Keep every Nth frame's image (1: all, which `flowvel replay` needs;
    /// 0: none).
    #[arg(long, default_value_t = 1, value_name = "N")]
    pub record_frames: u32,
}

impl RecordArgs {
    pub fn options(&self) -> Option<flowvel_record::RecordOptions> {
        self.record.as_ref().map(|p| flowvel_record::RecordOptions {
            frame_every: self.record_frames,
            ..flowvel_record::RecordOptions::new(p)
        })
    }
}

/// One line on what the recorder wrote.
pub fn print_recording(r: &flowvel_record::RecordReport) {
    println!(
        "recording: {} ({} messages, {:.1} MB, {} dropped{})",
        r.path,
        r.written,
        r.bytes as f64 / 1e6,
        r.dropped,
        r.stopped.as_ref().map(|w| format!("; stopped early: {w}")).unwrap_or_default()
    );
}
