//! A recording in memory, from an MCAP file ([`read_mcap`]) or a plain
//! folder ([`crate::folder::read`]): the inputs a replay feeds the loop.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use base64::Engine;
use flowvel_msgs::Micros;
use serde_json::Value;

use crate::{topic, RecordError, TruthSample};

/// An I2C transaction with the sonar as it happened.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct I2cEvent {
    pub t_us: Micros,
    pub ok: bool,
    /// A write-only transaction (a ranging command).
    pub write: bool,
    pub read: Vec<u8>,
}

/// The pixels of a frame: in the recording, or in a file next to it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Pixels {
    Gray(Vec<u8>),
    File(PathBuf),
}

/// A frame as the loop took it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecFrame {
    /// When the loop took it (our clock).
    pub t_take_us: Micros,
    pub exposure_us: Micros,
    pub arrival_us: Micros,
    /// Frames the camera had dropped before this one.
    pub dropped_before: u64,
    pub width: u32,
    pub height: u32,
    pub pixels: Pixels,
}

/// Body rates and specific force, FRD, from the autopilot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuRow {
    pub t_us: Micros,
    pub gyro: [f64; 3],
    /// `None` when the dataset has body rates only.
    pub accel: Option<[f64; 3]>,
}

/// Attitude body to NED.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeRow {
    pub t_us: Micros,
    pub q_wxyz: [f64; 4],
}

/// What came from the autopilot.
#[derive(Debug, Clone, PartialEq)]
pub enum LinkInput {
    /// The bytes as the loop read them (our own recordings).
    Raw(Vec<(Micros, Vec<u8>)>),
    /// Samples to be sent as MAVLink by a replay autopilot (data from elsewhere).
    Samples { imu: Vec<ImuRow>, attitude: Vec<AttitudeRow> },
}

/// What came from the sonar.
#[derive(Debug, Clone, PartialEq)]
pub enum SonarInput {
    Raw(Vec<I2cEvent>),
    /// Readings along the sonar's axis, m.
    Ranges(Vec<(Micros, f64)>),
    None,
}

/// A whole recording.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    pub source: String,
    /// The `flowvel` metadata: `source` ("hil" or "run"), `scenario` or
    /// `config` (TOML) to rebuild the loop with, `version`.
    pub metadata: BTreeMap<String, String>,
    pub frames: Vec<RecFrame>,
    pub link: LinkInput,
    pub sonar: SonarInput,
    pub truth: Vec<TruthSample>,
    /// The estimates the recorded run published: (time valid, NED m/s).
    pub estimates: Vec<(Micros, [f64; 3])>,
    /// The folder format's `recording.toml` (camera and mount), if any.
    pub folder: Option<crate::folder::RecordingToml>,
}

impl Recording {
    /// The truth at `t` (linear between samples), if `t` is inside them.
    pub fn truth_at(&self, t: Micros) -> Option<TruthSample> {
        let k = self.truth.partition_point(|s| s.t_us < t);
        let b = self.truth.get(k)?;
        if b.t_us == t {
            return Some(*b);
        }
        let a = self.truth.get(k.checked_sub(1)?)?;
        let f = (t - a.t_us) as f64 / (b.t_us - a.t_us).max(1) as f64;
        let lerp = |x: [f64; 3], y: [f64; 3]| [0, 1, 2].map(|i| x[i] + (y[i] - x[i]) * f);
        Some(TruthSample {
            t_us: t,
            v_ned: lerp(a.v_ned, b.v_ned),
            p_ned: lerp(a.p_ned, b.p_ned),
            q_wxyz: if f < 0.5 { a.q_wxyz } else { b.q_wxyz },
        })
    }

    /// The last time anything in the recording happened.
    pub fn end_us(&self) -> Micros {
        let f = self.frames.last().map_or(0, |f| f.t_take_us);
        let l = match &self.link {
            LinkInput::Raw(r) => r.last().map_or(0, |x| x.0),
            LinkInput::Samples { imu, attitude } => {
                imu.last().map_or(0, |x| x.t_us).max(attitude.last().map_or(0, |x| x.t_us))
            }
        };
        f.max(l)
    }
}

fn bad(path: &Path, what: impl std::fmt::Display) -> RecordError {
    RecordError::Read(path.display().to_string(), what.to_string())
}

fn field_u64(v: &Value, k: &str) -> Option<u64> {
    v.get(k).and_then(Value::as_u64)
}

fn vec3(v: &Value, k: &str) -> Option<[f64; 3]> {
    let o = v.get(k)?;
    Some([o.get("x")?.as_f64()?, o.get("y")?.as_f64()?, o.get("z")?.as_f64()?])
}

fn bytes(v: &Value, k: &str) -> Option<Vec<u8>> {
    base64::engine::general_purpose::STANDARD.decode(v.get(k)?.as_str()?).ok()
}

/// Reads a recording written by [`crate::Recorder`]. A truncated or
/// corrupt file, a message that does not parse, times that go backwards:
/// an error that says which and where.
pub fn read_mcap(path: &Path) -> Result<Recording, RecordError> {
    let buf = std::fs::read(path).map_err(|e| bad(path, e))?;
    let mut metadata = BTreeMap::new();
    let mut frames = Vec::new();
    let mut rx = Vec::new();
    let mut i2c = Vec::new();
    let mut truth = Vec::new();
    let mut estimates = Vec::new();
    let stream = mcap::MessageStream::new(&buf).map_err(|e| bad(path, format!("not an MCAP file: {e}")))?;
    let mut last_t: BTreeMap<String, u64> = BTreeMap::new();
    for (n, m) in stream.enumerate() {
        let m = m.map_err(|e| bad(path, format!("message {n}: {e} (truncated or damaged file?)")))?;
        let topic = m.channel.topic.as_str();
        let t_us = m.log_time / 1000;
        let prev = last_t.insert(topic.to_string(), t_us);
        if prev.is_some_and(|p| p > t_us) {
            return Err(bad(
                path,
                format!("message {n} on {topic}: time goes backwards ({} -> {t_us} us)", prev.unwrap_or(0)),
            ));
        }
        let wants =
            [topic::IMAGE, topic::IMAGE_PNG, topic::MAVLINK_RX, topic::SONAR_I2C, topic::TRUTH, topic::ESTIMATE];
        if !wants.contains(&topic) {
            continue;
        }
        let v: Value =
            serde_json::from_slice(&m.data).map_err(|e| bad(path, format!("message {n} on {topic}: {e}")))?;
        let broken = || bad(path, format!("message {n} on {topic}: missing or malformed fields"));
        match topic {
            topic::IMAGE | topic::IMAGE_PNG => {
                let width = field_u64(&v, "width").ok_or_else(broken)? as u32;
                let height = field_u64(&v, "height").ok_or_else(broken)? as u32;
                let mut data = bytes(&v, "data").ok_or_else(broken)?;
                if topic == topic::IMAGE_PNG {
                    let img = flowvel_vision::io::decode_gray(&data)
                        .map_err(|e| bad(path, format!("message {n} on {topic}: {e}")))?;
                    data = img.data;
                } else if v.get("encoding").and_then(Value::as_str) != Some("mono8") {
                    data.clear();
                }
                if data.len() != width as usize * height as usize {
                    return Err(bad(path, format!("message {n} on {topic}: not a mono8 {width}x{height} image")));
                }
                frames.push(RecFrame {
                    t_take_us: t_us,
                    exposure_us: field_u64(&v, "exposure_us").ok_or_else(broken)?,
                    arrival_us: field_u64(&v, "arrival_us").ok_or_else(broken)?,
                    dropped_before: field_u64(&v, "dropped_before").unwrap_or(0),
                    width,
                    height,
                    pixels: crate::read::Pixels::Gray(data),
                });
            }
            topic::MAVLINK_RX => rx.push((t_us, bytes(&v, "data").ok_or_else(broken)?)),
            topic::SONAR_I2C => {
                let read = v
                    .get("read")
                    .and_then(Value::as_array)
                    .map(|a| a.iter().filter_map(|x| x.as_u64().map(|b| b as u8)).collect())
                    .ok_or_else(broken)?;
                i2c.push(I2cEvent {
                    t_us,
                    ok: v.get("ok").and_then(Value::as_bool).ok_or_else(broken)?,
                    write: v.get("write").and_then(Value::as_bool).unwrap_or(false),
                    read,
                });
            }
            topic::TRUTH => {
                let q = v.get("q_wxyz").and_then(Value::as_array).ok_or_else(broken)?;
                let qf = |i: usize| q.get(i).and_then(Value::as_f64).unwrap_or(0.0);
                truth.push(TruthSample {
                    t_us: field_u64(&v, "t_us").ok_or_else(broken)?,
                    v_ned: vec3(&v, "v_ned").ok_or_else(broken)?,
                    p_ned: vec3(&v, "p_ned").ok_or_else(broken)?,
                    q_wxyz: [qf(0), qf(1), qf(2), qf(3)],
                });
            }
            _ => estimates.push((field_u64(&v, "t_us").ok_or_else(broken)?, vec3(&v, "v_ned").ok_or_else(broken)?)),
        }
    }
    if let Ok(reader) = mcap::read::LinearReader::new(&buf) {
        for rec in reader.flatten() {
            if let mcap::records::Record::Metadata(md) = rec {
                if md.name == crate::METADATA {
                    metadata.extend(md.metadata);
                }
            }
        }
    }
    if frames.is_empty() {
        return Err(bad(path, "no camera frames (recorded with --record-frames 0?)"));
    }
    truth.sort_by_key(|s: &TruthSample| s.t_us);
    truth.dedup_by_key(|s| s.t_us);
    Ok(Recording {
        source: path.display().to_string(),
        metadata,
        frames,
        link: LinkInput::Raw(rx),
        sonar: if i2c.is_empty() { SonarInput::None } else { SonarInput::Raw(i2c) },
        truth,
        estimates,
        folder: None,
    })
}
