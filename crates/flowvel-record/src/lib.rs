//! flowvel-record: flight recordings.
//!
//! The loop hands what it saw and did to a [`Recorder`]; a writer thread
//! turns it into an MCAP file with Foxglove's well-known JSON schemas
//! (`foxglove.RawImage`, `foxglove.ImageAnnotations`) and plain JSON
//! channels for everything else, so the Foxglove app shows it without
//! set-up. The flying loop never waits for the writer: records go through a
//! bounded queue with `try_send`, a full queue drops the record and counts
//! it, and image buffers are recycled through a second queue so the steady
//! state allocates nothing on the loop's thread. A loop on a simulated clock
//! (a replay) asks for [`RecordOptions::lossless`] instead: it waits for the
//! writer, so its recording misses nothing. A write error (disk full, an
//! unwritable path) stops the recorder with its reason; the flight goes on.
//!
//! What the loop *read* is recorded as it came (the MAVLink bytes from the
//! autopilot, every I2C transaction with the sonar, every frame with its
//! stamps), so [`read`] can give `flowvel replay` the same inputs at the same
//! times and a deterministic run replays exactly. The decoded channels
//! (`/imu`, `/attitude`, `/range`, `/mavlink/sent`) are made from those
//! bytes on the writer thread, for looking at.

pub mod folder;
#[cfg(feature = "live")]
mod live;
pub mod read;
mod taps;
mod writer;

use std::cell::{Cell, RefCell};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use flowvel_msgs::{Estimate, Micros};
use flowvel_runtime::{Counters, Frame, FrameOutcome, Health};

/// The MCAP crate this writes with, for readers and tests.
pub use mcap;
pub use taps::{RecFrames, RecI2c, RecTransport};

/// The topics a recording has; `flowvel replay` reads the raw ones.
pub mod topic {
    pub const IMAGE: &str = "/camera/image";
    /// The same frames as lossless PNG (`RecordOptions::png`).
    pub const IMAGE_PNG: &str = "/camera/image/compressed";
    pub const ANNOTATIONS: &str = "/camera/annotations";
    pub const MAVLINK_RX: &str = "/mavlink/rx";
    pub const MAVLINK_TX: &str = "/mavlink/tx";
    pub const MAVLINK_SENT: &str = "/mavlink/sent";
    pub const IMU: &str = "/imu";
    pub const ATTITUDE: &str = "/attitude";
    pub const SONAR_I2C: &str = "/sonar/i2c";
    pub const RANGE: &str = "/range";
    pub const ESTIMATE: &str = "/estimate";
    pub const FRAME: &str = "/frame";
    pub const COUNTERS: &str = "/counters";
    pub const HEALTH: &str = "/health";
    pub const TRUTH: &str = "/truth";
    pub const RECORDER: &str = "/recorder";
}

/// Name of the MCAP metadata record that says where a recording came from.
pub const METADATA: &str = "flowvel";

/// How to record.
#[derive(Debug, Clone)]
pub struct RecordOptions {
    /// The MCAP file (`None`: live view only).
    pub path: Option<PathBuf>,
    /// Serve the channels to the Foxglove app here (feature `live`).
    pub live: Option<std::net::SocketAddr>,
    /// Record every Nth frame's image (1: all, which `flowvel replay`
    /// needs; 0: none).
    pub frame_every: u32,
    /// Records waiting for the writer before new ones are dropped.
    pub queue: usize,
    /// Image buffers in flight (each one frame).
    pub image_buffers: usize,
    /// Frames as lossless PNG (`foxglove.CompressedImage` on
    /// `/camera/image/compressed`, encoded on the writer thread) instead of raw.
    pub png: bool,
    /// Wait for the writer instead of dropping (a full queue, no free image
    /// buffer): for loops whose clock is simulated, where waiting changes
    /// nothing but the wall time. A replay runs faster than the writer can
    /// write and dropped up to half its frames otherwise. Never on a flying loop.
    pub lossless: bool,
}

impl Default for RecordOptions {
    /// Nowhere to write yet; every frame, raw.
    fn default() -> Self {
        Self { path: None, live: None, frame_every: 1, queue: 4096, image_buffers: 16, png: false, lossless: false }
    }
}

impl RecordOptions {
    pub fn new(path: impl Into<PathBuf>) -> Self {
        Self { path: Some(path.into()), ..Self::default() }
    }

    /// The live view alone, no file.
    pub fn live(addr: std::net::SocketAddr) -> Self {
        Self { live: Some(addr), ..Self::default() }
    }
}

/// Bytes of one raw chunk record (the link reads up to this at once).
pub const CHUNK: usize = 256;

/// A point of the image annotation: where it is, where it came from, what
/// became of it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackPoint {
    pub prev: [f32; 2],
    pub next: [f32; 2],
    pub kind: PointKind,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PointKind {
    /// Tracked and used by the solve.
    Inlier,
    /// Tracked but rejected (another motion or plane).
    Rejected,
    /// Lost by the tracker.
    Lost,
    /// Tracked, on a frame that did not reach the solve (no fix).
    Tracked,
}

/// The truth of a simulated flight at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthSample {
    pub t_us: Micros,
    pub v_ned: [f64; 3],
    pub p_ned: [f64; 3],
    pub q_wxyz: [f64; 4],
}

/// Per-frame figures.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameFigures {
    pub stamp_us: Micros,
    pub outcome: &'static str,
    pub features: usize,
    pub tracked: usize,
    pub stage_us: [u64; 7],
}

/// One thing for the writer. Fixed size, no heap on the loop's side except
/// the recycled buffers.
#[derive(Debug)]
pub(crate) enum Record {
    Rx { t: Micros, len: u16, data: [u8; CHUNK] },
    Tx { t: Micros, len: u16, data: [u8; 280] },
    I2c { t: Micros, ok: bool, write: bool, len: u8, data: [u8; 8] },
    Image { t: Micros, exposure_us: Micros, arrival_us: Micros, dropped: u64, width: u32, height: u32, buf: Vec<u8> },
    Annotations { t: Micros, stamp_us: Micros, points: Vec<TrackPoint> },
    Frame { t: Micros, f: FrameFigures },
    Estimate { t: Micros, e: Estimate },
    Counters { t: Micros, c: Counters, f: flowvel_runtime::FilterStats },
    Health { t: Micros, h: Health },
    Truth { t: Micros, s: TruthSample },
}

/// The loop's tracks of the last frame into `out` (cleared first): used
/// by the solve, rejected by it (only when the frame had a fix: `fixed`),
/// or lost by the tracker. No allocation once `out` has the capacity.
pub fn track_points<C, T, I>(rt: &flowvel_runtime::Runtime<C, T, I>, fixed: bool, out: &mut Vec<TrackPoint>)
where
    C: flowvel_msgs::Clock,
    T: flowvel_mavlink::Transport,
    I: embedded_hal::i2c::I2c,
{
    out.clear();
    for tr in rt.features().tracks() {
        let kind = match (tr.status.is_tracked(), fixed) {
            (false, _) => PointKind::Lost,
            (true, true) => PointKind::Inlier,
            (true, false) => PointKind::Tracked,
        };
        out.push(TrackPoint { prev: tr.prev, next: tr.next, kind });
    }
    // Only a fixed frame's solve speaks for this frame's tracks.
    if fixed {
        if let (idx, Some(inl)) = rt.solver().last_points() {
            for (&k, &keep) in idx.iter().zip(inl) {
                if let (Some(p), false) = (out.get_mut(usize::from(k)), keep) {
                    p.kind = PointKind::Rejected;
                }
            }
        }
    }
}

/// Shared between the loop's side and the writer.
#[derive(Debug, Default)]
pub(crate) struct Shared {
    pub written: AtomicU64,
    pub bytes: AtomicU64,
    pub stopped: Mutex<Option<String>>,
}

/// What a recording run came to.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct RecordReport {
    pub path: String,
    pub written: u64,
    /// Records the queue had no room for (or, for images, no buffer).
    pub dropped: u64,
    pub bytes: u64,
    /// Why the recorder stopped early, if it did.
    pub stopped: Option<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("recording `{0}`: {1}")]
    Open(String, String),
    #[error("recording `{0}`: {1}")]
    Read(String, String),
}

/// The loop's handle. Single-threaded (the loop's thread); cheap to share
/// with the taps through `Rc`.
#[derive(Debug)]
pub struct Recorder {
    tx: RefCell<Option<SyncSender<Record>>>,
    pool: Receiver<Vec<u8>>,
    point_pool: Receiver<Vec<TrackPoint>>,
    buffers_made: Cell<usize>,
    point_buffers_made: Cell<usize>,
    max_buffers: usize,
    frame_every: u32,
    lossless: bool,
    frames_seen: Cell<u64>,
    now: Cell<Micros>,
    dropped: Cell<u64>,
    last_slow_us: Cell<Option<Micros>>,
    shared: Arc<Shared>,
    path: PathBuf,
    live_addr: Option<std::net::SocketAddr>,
    handle: RefCell<Option<JoinHandle<()>>>,
}

impl Recorder {
    /// Opens the file and starts the writer. `metadata` (name/value pairs)
    /// says where the recording comes from: the scenario or the flight
    /// configuration, so a replay can rebuild the same loop.
    pub fn start(opts: &RecordOptions, metadata: &[(&str, String)]) -> Result<Self, RecordError> {
        let name = opts.path.as_ref().map_or_else(|| "live view".to_string(), |p| p.display().to_string());
        let file = match &opts.path {
            Some(p) => Some(std::fs::File::create(p).map_err(|e| RecordError::Open(name.clone(), e.to_string()))?),
            None => None,
        };
        let shared = Arc::new(Shared::default());
        let (tx, rx) = mpsc::sync_channel(opts.queue.max(16));
        let (pool_tx, pool) = mpsc::sync_channel(opts.image_buffers.max(1) + 1);
        let (point_pool_tx, point_pool) = mpsc::sync_channel(opts.image_buffers.max(1) + 1);
        let mut live_addr = None;
        // A file that opens but cannot take the header (a full disk) is a
        // recorder stopped at once, with its reason: the flight goes on.
        let handle = match writer::Writer::new(file, shared.clone(), pool_tx, point_pool_tx) {
            Ok(mut w) => {
                w.png = opts.png;
                if let Some(addr) = opts.live {
                    live_addr = Some(w.serve(addr).map_err(|e| RecordError::Open(addr.to_string(), e))?);
                }
                w.metadata(metadata);
                Some(
                    std::thread::Builder::new()
                        .name("flowvel-recorder".into())
                        .spawn(move || w.run(rx))
                        .map_err(|e| RecordError::Open(name.clone(), e.to_string()))?,
                )
            }
            Err(e) => {
                if let Ok(mut s) = shared.stopped.lock() {
                    *s = Some(format!("writing the file's header failed: {e}"));
                }
                None
            }
        };
        Ok(Self {
            tx: RefCell::new(Some(tx)),
            pool,
            point_pool,
            buffers_made: Cell::new(0),
            point_buffers_made: Cell::new(0),
            max_buffers: opts.image_buffers.max(1),
            frame_every: opts.frame_every,
            lossless: opts.lossless,
            frames_seen: Cell::new(0),
            now: Cell::new(0),
            dropped: Cell::new(0),
            last_slow_us: Cell::new(None),
            shared,
            path: opts.path.clone().unwrap_or_default(),
            live_addr,
            handle: RefCell::new(handle),
        })
    }

    /// The loop's time for what the taps see next (set before each step).
    pub fn set_now(&self, t: Micros) {
        self.now.set(t);
    }

    pub fn now(&self) -> Micros {
        self.now.get()
    }

    /// Why the recorder stopped, if it did.
    pub fn stopped(&self) -> Option<String> {
        self.shared.stopped.lock().ok().and_then(|s| s.clone())
    }

    pub fn dropped(&self) -> u64 {
        self.dropped.get()
    }

    fn send(&self, r: Record) {
        let tx = self.tx.borrow();
        let Some(tx) = tx.as_ref() else { return };
        if self.lossless {
            // Fails only once the writer has gone (its reason is in `stopped`).
            let _ = tx.send(r);
            return;
        }
        match tx.try_send(r) {
            Ok(()) => {}
            Err(TrySendError::Full(r)) => {
                self.dropped.set(self.dropped.get() + 1);
                self.recycle(r);
            }
            Err(TrySendError::Disconnected(_)) => {}
        }
    }

    /// A record that could not be sent gives its buffer back to the pool by
    /// dropping it: the pool then makes a new one (bounded by `max_buffers`).
    fn recycle(&self, r: Record) {
        match r {
            Record::Image { .. } => self.buffers_made.set(self.buffers_made.get().saturating_sub(1)),
            Record::Annotations { .. } => self.point_buffers_made.set(self.point_buffers_made.get().saturating_sub(1)),
            _ => {}
        }
    }

    pub(crate) fn rx(&self, data: &[u8]) {
        for c in data.chunks(CHUNK) {
            let mut d = [0u8; CHUNK];
            d[..c.len()].copy_from_slice(c);
            self.send(Record::Rx { t: self.now(), len: c.len() as u16, data: d });
        }
    }

    pub(crate) fn tx(&self, frame: &[u8]) {
        let mut d = [0u8; 280];
        let n = frame.len().min(280);
        d[..n].copy_from_slice(&frame[..n]);
        self.send(Record::Tx { t: self.now(), len: n as u16, data: d });
    }

    pub(crate) fn i2c(&self, ok: bool, write: bool, read: &[u8]) {
        let mut d = [0u8; 8];
        let n = read.len().min(8);
        d[..n].copy_from_slice(&read[..n]);
        self.send(Record::I2c { t: self.now(), ok, write, len: n as u8, data: d });
    }

    fn buffer<T>(&self, pool: &Receiver<Vec<T>>, made: &Cell<usize>) -> Option<Vec<T>> {
        if let Ok(b) = pool.try_recv() {
            return Some(b);
        }
        if made.get() < self.max_buffers {
            made.set(made.get() + 1);
            return Some(Vec::new());
        }
        if self.lossless {
            // The writer hands every buffer back after writing it; an error
            // here means it has gone, and the frame is dropped as below.
            if let Ok(b) = pool.recv() {
                return Some(b);
            }
        }
        self.dropped.set(self.dropped.get() + 1);
        None
    }

    /// A frame as the loop takes it (every `frame_every`th one is kept).
    pub fn frame(&self, f: &Frame<'_>, dropped: u64) {
        let n = self.frames_seen.get();
        self.frames_seen.set(n + 1);
        if self.frame_every == 0 || n % u64::from(self.frame_every) != 0 {
            return;
        }
        let Some(mut buf) = self.buffer(&self.pool, &self.buffers_made) else { return };
        buf.clear();
        for y in 0..f.view.height() {
            buf.extend_from_slice(f.view.row(y));
        }
        self.send(Record::Image {
            t: self.now(),
            exposure_us: f.t_exposure_us,
            arrival_us: f.t_arrival_us,
            dropped,
            width: f.view.width() as u32,
            height: f.view.height() as u32,
            buf,
        });
    }

    /// What the loop made of the frame it took in this step.
    pub fn outcome<C, T, I>(&self, rt: &flowvel_runtime::Runtime<C, T, I>, out: &FrameOutcome, stamp_us: Micros)
    where
        C: flowvel_msgs::Clock,
        T: flowvel_mavlink::Transport,
        I: embedded_hal::i2c::I2c,
    {
        let t = self.now();
        let fs = rt.features();
        let tracks = fs.tracks();
        let tracked = tracks.iter().filter(|k| k.status.is_tracked()).count();
        let (outcome, fix) = match out {
            FrameOutcome::Fix { estimate, .. } => ("fix", Some(*estimate)),
            FrameOutcome::NoFix(n) => (n.name(), None),
        };
        let f = FrameFigures { stamp_us, outcome, features: fs.features().len(), tracked, stage_us: rt.times.last_us };
        self.send(Record::Frame { t, f });
        if let Some(e) = fix {
            self.send(Record::Estimate { t, e });
        }
        if let Some(mut pts) = self.buffer(&self.point_pool, &self.point_buffers_made) {
            track_points(rt, fix.is_some(), &mut pts);
            self.send(Record::Annotations { t, stamp_us, points: pts });
        }
        self.slow(rt);
    }

    /// Counters and health once a second.
    fn slow<C, T, I>(&self, rt: &flowvel_runtime::Runtime<C, T, I>)
    where
        C: flowvel_msgs::Clock,
        T: flowvel_mavlink::Transport,
        I: embedded_hal::i2c::I2c,
    {
        let t = self.now();
        if self.last_slow_us.get().is_some_and(|s| t.saturating_sub(s) < 1_000_000) {
            return;
        }
        self.last_slow_us.set(Some(t));
        self.send(Record::Counters { t, c: rt.counters, f: rt.filter().stats });
        self.send(Record::Health { t, h: rt.health() });
    }

    /// The truth at `s.t_us` (simulated flights).
    pub fn truth(&self, s: TruthSample) {
        self.send(Record::Truth { t: self.now(), s });
    }

    /// Closes the queue, lets the writer finish the file, and says what was
    /// written.
    pub fn finish(&self) -> RecordReport {
        self.tx.borrow_mut().take();
        if let Some(h) = self.handle.borrow_mut().take() {
            if h.join().is_err() {
                if let Ok(mut s) = self.shared.stopped.lock() {
                    s.get_or_insert_with(|| "the writer thread panicked".into());
                }
            }
        }
        RecordReport {
            path: self.path.display().to_string(),
            written: self.shared.written.load(Ordering::Relaxed),
            dropped: self.dropped.get(),
            bytes: self.shared.bytes.load(Ordering::Relaxed),
            stopped: self.stopped(),
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Where the live view listens, if it does.
    pub fn live_addr(&self) -> Option<std::net::SocketAddr> {
        self.live_addr
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        let _ = self.finish();
    }
}
