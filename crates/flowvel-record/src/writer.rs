//! The writer thread: records to MCAP messages (JSON encoding), the raw
//! link and bus bytes decoded for viewing on the way.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, SyncSender};
use std::sync::Arc;

use base64::Engine;
use flowvel_mavlink::mavlink::dialects::ardupilotmega::MavMessage;
use flowvel_mavlink::Parser;
use flowvel_msgs::Micros;
use serde_json::{json, Value};

use crate::{topic, PointKind, Record, Shared, TrackPoint};

/// Foxglove's `foxglove.RawImage`, as a JSON schema.
const RAW_IMAGE_SCHEMA: &str = r#"{"title":"foxglove.RawImage","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0}}},"frame_id":{"type":"string"},"width":{"type":"integer","minimum":0},"height":{"type":"integer","minimum":0},"encoding":{"type":"string"},"step":{"type":"integer","minimum":0},"data":{"type":"string","contentEncoding":"base64"}}}"#;

/// Foxglove's `foxglove.ImageAnnotations` (points only), as a JSON schema.
const ANNOTATIONS_SCHEMA: &str = r#"{"title":"foxglove.ImageAnnotations","type":"object","properties":{"circles":{"type":"array","items":{"type":"object"}},"points":{"type":"array","items":{"type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"type":{"type":"integer"},"points":{"type":"array","items":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"}}}},"outline_color":{"type":"object","properties":{"r":{"type":"number"},"g":{"type":"number"},"b":{"type":"number"},"a":{"type":"number"}}},"outline_colors":{"type":"array","items":{"type":"object"}},"fill_color":{"type":"object"},"thickness":{"type":"number"}}}},"texts":{"type":"array","items":{"type":"object"}}}}"#;

/// Foxglove's `foxglove.CompressedImage`, as a JSON schema.
const COMPRESSED_IMAGE_SCHEMA: &str = r#"{"title":"foxglove.CompressedImage","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0}}},"frame_id":{"type":"string"},"data":{"type":"string","contentEncoding":"base64"},"format":{"type":"string"}}}"#;

/// (topic, schema name, JSON schema) of every channel.
const CHANNELS: &[(&str, &str, &str)] = &[
    (topic::IMAGE, "foxglove.RawImage", RAW_IMAGE_SCHEMA),
    (topic::IMAGE_PNG, "foxglove.CompressedImage", COMPRESSED_IMAGE_SCHEMA),
    (topic::ANNOTATIONS, "foxglove.ImageAnnotations", ANNOTATIONS_SCHEMA),
    (topic::MAVLINK_RX, "flowvel.Bytes", r#"{"title":"flowvel.Bytes","type":"object"}"#),
    (topic::MAVLINK_TX, "flowvel.Bytes", r#"{"title":"flowvel.Bytes","type":"object"}"#),
    (topic::MAVLINK_SENT, "flowvel.MavlinkMessage", r#"{"title":"flowvel.MavlinkMessage","type":"object"}"#),
    (topic::IMU, "flowvel.Imu", r#"{"title":"flowvel.Imu","type":"object"}"#),
    (topic::ATTITUDE, "flowvel.Attitude", r#"{"title":"flowvel.Attitude","type":"object"}"#),
    (topic::SONAR_I2C, "flowvel.I2c", r#"{"title":"flowvel.I2c","type":"object"}"#),
    (topic::RANGE, "flowvel.Range", r#"{"title":"flowvel.Range","type":"object"}"#),
    (topic::ESTIMATE, "flowvel.Estimate", r#"{"title":"flowvel.Estimate","type":"object"}"#),
    (topic::FRAME, "flowvel.Frame", r#"{"title":"flowvel.Frame","type":"object"}"#),
    (topic::COUNTERS, "flowvel.Counters", r#"{"title":"flowvel.Counters","type":"object"}"#),
    (topic::HEALTH, "flowvel.Health", r#"{"title":"flowvel.Health","type":"object"}"#),
    (topic::TRUTH, "flowvel.Truth", r#"{"title":"flowvel.Truth","type":"object"}"#),
];

pub(crate) struct Writer {
    mcap: Option<mcap::Writer<BufWriter<File>>>,
    channels: BTreeMap<&'static str, u16>,
    seq: u32,
    shared: Arc<Shared>,
    pool: SyncSender<Vec<u8>>,
    point_pool: SyncSender<Vec<TrackPoint>>,
    rx_parser: Parser,
    tx_parser: Parser,
    scratch: Vec<u8>,
    png_buf: Vec<u8>,
    /// Frames as PNG (see `RecordOptions::png`).
    pub png: bool,
    #[cfg(feature = "live")]
    live: Option<crate::live::Live>,
    #[cfg(feature = "live")]
    last_poll: Option<std::time::Instant>,
}

/// An MCAP error with the system's reason ("No space left on device").
fn chain(e: &mcap::McapError) -> String {
    match e {
        mcap::McapError::Io(io) => format!("I/O error: {io}"),
        other => other.to_string(),
    }
}

fn stamp(t_us: Micros) -> Value {
    json!({ "sec": t_us / 1_000_000, "nsec": (t_us % 1_000_000) * 1000 })
}

fn v3(v: [f64; 3]) -> Value {
    json!({ "x": v[0], "y": v[1], "z": v[2] })
}

fn b64(d: &[u8]) -> String {
    base64::engine::general_purpose::STANDARD.encode(d)
}

impl Writer {
    pub fn new(
        file: Option<File>,
        shared: Arc<Shared>,
        pool: SyncSender<Vec<u8>>,
        point_pool: SyncSender<Vec<TrackPoint>>,
    ) -> Result<Self, String> {
        let mut channels = BTreeMap::new();
        let mut w = None;
        if let Some(file) = file {
            let opts = mcap::WriteOptions::new().compression(None).profile("").library("flowvel");
            let mut m = opts.create(BufWriter::with_capacity(1 << 20, file)).map_err(|e| chain(&e))?;
            for &(topic, name, schema) in CHANNELS {
                let sid = m.add_schema(name, "jsonschema", schema.as_bytes()).map_err(|e| chain(&e))?;
                let cid = m.add_channel(sid, topic, "json", &BTreeMap::new()).map_err(|e| chain(&e))?;
                channels.insert(topic, cid);
            }
            w = Some(m);
        } else {
            for (k, &(topic, _, _)) in CHANNELS.iter().enumerate() {
                channels.insert(topic, k as u16 + 1);
            }
        }
        Ok(Self {
            mcap: w,
            channels,
            seq: 0,
            shared,
            pool,
            point_pool,
            rx_parser: Parser::new(),
            tx_parser: Parser::new(),
            scratch: Vec::new(),
            png_buf: Vec::new(),
            png: false,
            #[cfg(feature = "live")]
            live: None,
            #[cfg(feature = "live")]
            last_poll: None,
        })
    }

    /// Starts the live view; returns the address it listens on.
    #[cfg(feature = "live")]
    pub fn serve(&mut self, addr: std::net::SocketAddr) -> Result<std::net::SocketAddr, String> {
        let chans = CHANNELS.iter().filter_map(|&(t, n, sc)| self.channels.get(t).map(|&id| (t, id, n, sc))).collect();
        let live = crate::live::Live::bind(addr, chans)?;
        let local = live.local_addr().unwrap_or(addr);
        self.live = Some(live);
        Ok(local)
    }

    #[cfg(not(feature = "live"))]
    pub fn serve(&mut self, _addr: std::net::SocketAddr) -> Result<std::net::SocketAddr, String> {
        Err("this build has no live view (cargo feature `live`)".into())
    }

    pub fn metadata(&mut self, pairs: &[(&str, String)]) {
        let meta = mcap::records::Metadata {
            name: crate::METADATA.into(),
            metadata: pairs.iter().map(|(k, v)| ((*k).to_string(), v.clone())).collect(),
        };
        if let Some(w) = self.mcap.as_mut() {
            if let Err(e) = w.write_metadata(&meta) {
                self.stop(chain(&e));
            }
        }
    }

    fn stop(&mut self, why: String) {
        if let Ok(mut s) = self.shared.stopped.lock() {
            s.get_or_insert(why);
        }
        // The file is left as it is: a reader sees it truncated.
        self.mcap = None;
    }

    fn put(&mut self, topic: &'static str, t_us: Micros, v: &Value) {
        match serde_json::to_vec(v) {
            Ok(d) => self.put_bytes(topic, t_us, &d),
            Err(e) => self.stop(e.to_string()),
        }
    }

    fn put_bytes(&mut self, topic: &'static str, t_us: Micros, data: &[u8]) {
        let Some(&channel_id) = self.channels.get(topic) else { return };
        #[cfg(feature = "live")]
        if let Some(live) = self.live.as_mut() {
            let now = std::time::Instant::now();
            if self.last_poll.is_none_or(|t| now.duration_since(t).as_millis() >= 20) {
                self.last_poll = Some(now);
                live.poll();
            }
            live.publish(channel_id, topic == topic::IMAGE, t_us * 1000, data);
        }
        let Some(w) = self.mcap.as_mut() else { return };
        self.seq = self.seq.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: self.seq,
            log_time: t_us * 1000,
            publish_time: t_us * 1000,
        };
        match w.write_to_known_channel(&header, data) {
            Ok(()) => {
                self.shared.written.fetch_add(1, Ordering::Relaxed);
                self.shared.bytes.fetch_add(data.len() as u64, Ordering::Relaxed);
            }
            Err(e) => self.stop(format!("write failed: {}", chain(&e))),
        }
    }

    /// An image as `foxglove.RawImage` JSON, written straight into a reused
    /// buffer: the pixels are most of what the writer does.
    #[allow(clippy::too_many_arguments)]
    fn image(&mut self, t: Micros, exposure_us: Micros, arrival_us: Micros, dropped: u64, w: u32, h: u32, px: &[u8]) {
        use std::io::Write as _;
        let mut out = std::mem::take(&mut self.scratch);
        out.clear();
        let mut png = std::mem::take(&mut self.png_buf);
        let px = if self.png {
            use image::ImageEncoder as _;
            png.clear();
            let enc = image::codecs::png::PngEncoder::new_with_quality(
                &mut png,
                image::codecs::png::CompressionType::Fast,
                image::codecs::png::FilterType::Sub,
            );
            if let Err(e) = enc.write_image(px, w, h, image::ExtendedColorType::L8) {
                self.png_buf = png;
                self.scratch = out;
                return self.stop(format!("PNG encoding failed: {e}"));
            }
            &png[..]
        } else {
            px
        };
        let _ = write!(
            out,
            "{{\"timestamp\":{{\"sec\":{},\"nsec\":{}}},\"frame_id\":\"camera\",\"width\":{w},\"height\":{h},\
             \"exposure_us\":{exposure_us},\"arrival_us\":{arrival_us},\"dropped_before\":{dropped},{}\"data\":\"",
            exposure_us / 1_000_000,
            (exposure_us % 1_000_000) * 1000,
            if self.png { "\"format\":\"png\",".to_string() } else { format!("\"encoding\":\"mono8\",\"step\":{w},") }
        );
        let start = out.len();
        out.resize(start + base64::encoded_len(px.len(), true).unwrap_or(0), 0);
        let n = base64::engine::general_purpose::STANDARD.encode_slice(px, &mut out[start..]).unwrap_or(0);
        out.truncate(start + n);
        out.extend_from_slice(b"\"}");
        self.put_bytes(if self.png { topic::IMAGE_PNG } else { topic::IMAGE }, t, &out);
        self.scratch = out;
        self.png_buf = png;
    }

    pub fn run(mut self, rx: Receiver<Record>) {
        for r in rx.iter() {
            self.record(r);
        }
        if let Some(mut w) = self.mcap.take() {
            if let Err(e) = w.finish() {
                self.stop(format!("closing the file failed: {}", chain(&e)));
            }
        }
    }

    fn record(&mut self, r: Record) {
        match r {
            Record::Rx { t, len, data } => {
                let d = &data[..usize::from(len)];
                self.put(topic::MAVLINK_RX, t, &json!({ "t_us": t, "data": b64(d) }));
                self.rx_parser.push(d);
                while let Some((_, m)) = self.rx_parser.next_message() {
                    self.telemetry(t, &m);
                }
            }
            Record::Tx { t, len, data } => {
                let d = &data[..usize::from(len)];
                self.put(topic::MAVLINK_TX, t, &json!({ "t_us": t, "data": b64(d) }));
                self.tx_parser.push(d);
                while let Some((_, m)) = self.tx_parser.next_message() {
                    let v = sent(&m);
                    self.put(topic::MAVLINK_SENT, t, &v);
                }
            }
            Record::I2c { t, ok, write, len, data } => {
                let d = &data[..usize::from(len)];
                self.put(topic::SONAR_I2C, t, &json!({ "t_us": t, "ok": ok, "write": write, "read": d }));
                if ok && d.len() == 2 {
                    let cm = u16::from_be_bytes([d[0], d[1]]);
                    self.put(topic::RANGE, t, &json!({ "t_us": t, "range_m": f64::from(cm) * 0.01 }));
                }
            }
            Record::Image { t, exposure_us, arrival_us, dropped, width, height, buf } => {
                self.image(t, exposure_us, arrival_us, dropped, width, height, &buf);
                let _ = self.pool.try_send(buf);
            }
            Record::Annotations { t, stamp_us, points } => {
                let v = annotations(stamp_us, &points);
                self.put(topic::ANNOTATIONS, t, &v);
                let _ = self.point_pool.try_send(points);
            }
            Record::Frame { t, f } => {
                let mut stages = serde_json::Map::new();
                for (s, us) in flowvel_runtime::Stage::ALL.iter().zip(f.stage_us) {
                    stages.insert(s.name().to_string(), json!(us));
                }
                let v = json!({
                    "stamp_us": f.stamp_us,
                    "outcome": f.outcome,
                    "fix": f.outcome == "fix",
                    "features": f.features,
                    "tracked": f.tracked,
                    "stage_us": stages,
                    "total_us": f.stage_us.iter().sum::<u64>(),
                });
                self.put(topic::FRAME, t, &v);
            }
            Record::Estimate { t, e } => {
                let c = e.cov_ned;
                let v = json!({
                    "t_us": e.t_us,
                    "t_exposure_us": e.t_exposure_us,
                    "v_ned": v3(e.v_ned),
                    "sigma_ned": v3([c[0].max(0.0).sqrt(), c[4].max(0.0).sqrt(), c[8].max(0.0).sqrt()]),
                    "cov_ned": c,
                    "v_body": v3(e.v_body),
                    "p_ned": v3(e.p_ned),
                    "p_var": e.p_var,
                    "distance_m": e.distance_m,
                    "quality": e.quality,
                });
                self.put(topic::ESTIMATE, t, &v);
            }
            Record::Counters { t, c, f } => {
                let mut v = serde_json::to_value(c).unwrap_or(Value::Null);
                if let Value::Object(m) = &mut v {
                    m.insert("filter".into(), serde_json::to_value(f).unwrap_or(Value::Null));
                }
                self.put(topic::COUNTERS, t, &v);
            }
            Record::Health { t, h } => {
                let v = serde_json::to_value(h).unwrap_or(Value::Null);
                self.put(topic::HEALTH, t, &v);
            }
            Record::Truth { t, s } => {
                let v = json!({
                    "t_us": s.t_us,
                    "v_ned": v3(s.v_ned),
                    "p_ned": v3(s.p_ned),
                    "q_wxyz": s.q_wxyz,
                });
                self.put(topic::TRUTH, t, &v);
            }
        }
    }

    /// The autopilot's IMU and attitude, for plots.
    fn telemetry(&mut self, t: Micros, m: &MavMessage) {
        match m {
            MavMessage::RAW_IMU(d) => {
                let s = crate::folder::raw_imu_si(d);
                let v = json!({
                    "time_usec": d.time_usec,
                    "gyro": v3(s.gyro_body),
                    "accel": v3(s.accel_body),
                });
                self.put(topic::IMU, t, &v);
            }
            MavMessage::HIGHRES_IMU(d) => {
                let f = |x: f32| f64::from(x);
                let v = json!({
                    "time_usec": d.time_usec,
                    "gyro": v3([f(d.xgyro), f(d.ygyro), f(d.zgyro)]),
                    "accel": v3([f(d.xacc), f(d.yacc), f(d.zacc)]),
                });
                self.put(topic::IMU, t, &v);
            }
            MavMessage::ATTITUDE_QUATERNION(d) => {
                let q = [f64::from(d.q1), f64::from(d.q2), f64::from(d.q3), f64::from(d.q4)];
                let e = flowvel_mavlink::telemetry::euler_from_quat(q);
                let v = json!({
                    "time_boot_ms": d.time_boot_ms,
                    "q": { "w": q[0], "x": q[1], "y": q[2], "z": q[3] },
                    "roll_deg": e[0].to_degrees(),
                    "pitch_deg": e[1].to_degrees(),
                    "yaw_deg": e[2].to_degrees(),
                    "rates": v3([f64::from(d.rollspeed), f64::from(d.pitchspeed), f64::from(d.yawspeed)]),
                });
                self.put(topic::ATTITUDE, t, &v);
            }
            _ => {}
        }
    }
}

/// A message we sent, with the fields worth plotting pulled out.
fn sent(m: &MavMessage) -> Value {
    let text = format!("{m:?}");
    // The variant's name is the message's: the Debug text starts with it.
    let name: String = text.chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect();
    match m {
        MavMessage::ODOMETRY(o) => json!({
            "name": name,
            "velocity": v3([f64::from(o.vx), f64::from(o.vy), f64::from(o.vz)]),
            "position": v3([f64::from(o.x), f64::from(o.y), f64::from(o.z)]),
            "reset_counter": o.reset_counter,
            "quality": o.quality,
            "text": text,
        }),
        MavMessage::VISION_SPEED_ESTIMATE(o) => json!({
            "name": name,
            "velocity": v3([f64::from(o.x), f64::from(o.y), f64::from(o.z)]),
            "text": text,
        }),
        MavMessage::OPTICAL_FLOW(o) => json!({
            "name": name,
            "flow_rate": { "x": o.flow_rate_x, "y": o.flow_rate_y },
            "quality": o.quality,
            "text": text,
        }),
        MavMessage::DISTANCE_SENSOR(o) => json!({
            "name": name,
            "current_distance_m": f64::from(o.current_distance) * 0.01,
            "text": text,
        }),
        _ => json!({ "name": name, "text": text }),
    }
}

/// Tracks as Foxglove draws them over the image: a line from where each
/// point was to where it is, green used, red rejected, grey lost, blue
/// tracked on a frame without a fix.
fn annotations(stamp_us: Micros, points: &[TrackPoint]) -> Value {
    let ts = stamp(stamp_us);
    let group = |kind: PointKind, rgb: [f64; 3]| {
        let mut lines = Vec::new();
        let mut dots = Vec::new();
        for p in points.iter().filter(|p| p.kind == kind) {
            if kind == PointKind::Lost {
                // Where it was: the tracker's last guess means nothing.
                dots.push(json!({ "x": p.prev[0], "y": p.prev[1] }));
                continue;
            }
            lines.push(json!({ "x": p.prev[0], "y": p.prev[1] }));
            lines.push(json!({ "x": p.next[0], "y": p.next[1] }));
            dots.push(json!({ "x": p.next[0], "y": p.next[1] }));
        }
        let color = json!({ "r": rgb[0], "g": rgb[1], "b": rgb[2], "a": 1.0 });
        [
            json!({ "timestamp": ts, "type": 4, "points": lines, "outline_color": color, "outline_colors": [],
                    "fill_color": color, "thickness": 1.5 }),
            json!({ "timestamp": ts, "type": 1, "points": dots, "outline_color": color, "outline_colors": [],
                    "fill_color": color, "thickness": 4.0 }),
        ]
    };
    let mut all = Vec::new();
    all.extend(group(PointKind::Inlier, [0.1, 0.9, 0.2]));
    all.extend(group(PointKind::Rejected, [0.95, 0.15, 0.1]));
    all.extend(group(PointKind::Lost, [0.6, 0.6, 0.6]));
    all.extend(group(PointKind::Tracked, [0.2, 0.5, 1.0]));
    json!({ "circles": [], "points": all, "texts": [] })
}
