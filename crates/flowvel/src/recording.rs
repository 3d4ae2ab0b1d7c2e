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
    /// Frames as lossless PNG (foxglove.CompressedImage on /camera/image/compressed): about a
    /// third of the size, encoded on the recorder's thread.
    #[arg(long)]
    pub record_png: bool,
    /// Serve the same channels to the Foxglove app (Open connection >
    /// Foxglove WebSocket, ws://ADDR) while running; localhost:8765 unless an
    /// address is given. Bounded rate, never blocks the loop (feature `live`).
    #[arg(long, num_args = 0..=1, default_missing_value = "127.0.0.1:8765", value_name = "ADDR")]
    pub live: Option<std::net::SocketAddr>,
}

impl RecordArgs {
    pub fn options(&self) -> Option<flowvel_record::RecordOptions> {
        if self.record.is_none() && self.live.is_none() {
            return None;
        }
        Some(flowvel_record::RecordOptions {
            path: self.record.clone(),
            live: self.live,
            frame_every: self.record_frames,
            png: self.record_png,
            ..flowvel_record::RecordOptions::default()
        })
    }
}

/// One line on what the recorder wrote.
pub fn print_recording(r: &flowvel_record::RecordReport) {
    if r.path.is_empty() {
        return; // live view only
    }
    outln!(
        "recording: {} ({} messages, {:.1} MB, {} dropped{})",
        r.path,
        r.written,
        r.bytes as f64 / 1e6,
        r.dropped,
        r.stopped.as_ref().map(|w| format!("; stopped early: {w}")).unwrap_or_default()
    );
}
