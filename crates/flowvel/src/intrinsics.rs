//! Camera calibrations in the files the usual tools write, scaled to the
//! stream the loop flies with:
//! - OpenCV FileStorage YAML (`%YAML:1.0` or `%YAML 1.2`, `!!opencv-matrix`
//!   nodes with rows/cols/dt/data) and FileStorage JSON (`"type_id":
//!   "opencv-matrix"`), as `calibrateCamera` samples and `cv::FileStorage`
//!   write them: `camera_matrix`, `distortion_coefficients`,
//!   `image_width`/`image_height`, `fisheye_model: 1` for `cv::fisheye`;
//! - ROS `camera_info` YAML (camera_calibration's `ost.yaml`):
//!   `distortion_model` plumb_bob, rational_polynomial or equidistant;
//! - Kalibr camchain YAML: `cam0:` with `camera_model: pinhole`,
//!   `intrinsics: [fu, fv, pu, pv]`, `distortion_model` radtan or
//!   equidistant, `resolution: [w, h]`.
//!
//! Scaling rule ([`Calibration::scaled_to`]): a calibration holds for the
//! sensor crop it was made with, so it must come from the same sensor mode
//! (checked loosely: its focal length, scaled, must be near the mode's
//! nominal one) and the same image aspect (within 1 %, else refused: a
//! different aspect is a different crop). Both images are then windows of
//! that crop, centred and as large as their aspect allows (libcamera keeps
//! pixels square), and pixel coordinates scale between them with the pixel
//! centre convention of OpenCV (pixel 0 spans -0.5..0.5):
//! `cx' = (cx + 0.5) * s - 0.5`, `fx' = fx * s`, s = stream width /
//! calibration width; the distortion coefficients act on normalised
//! coordinates and stay as they are.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, ensure, Context, Result};
use flowvel_camera::{SensorMode, FOCAL_FULL_PX};
use flowvel_core::{Distortion, Intrinsics};

/// Which tool's file it was.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    OpenCvYaml,
    OpenCvJson,
    RosCameraInfo,
    Kalibr,
}

impl Format {
    pub fn name(self) -> &'static str {
        match self {
            Self::OpenCvYaml => "OpenCV FileStorage YAML",
            Self::OpenCvJson => "OpenCV FileStorage JSON",
            Self::RosCameraInfo => "ROS camera_info YAML",
            Self::Kalibr => "Kalibr camchain YAML",
        }
    }
}

/// A calibration as the file states it, at the size it was made at.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    pub format: Format,
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub distortion: Option<Distortion>,
}

/// The parsed file, reduced to what a calibration needs (YAML and JSON alike).
#[derive(Debug, Clone, PartialEq)]
enum Node {
    Map(Vec<(String, Node)>),
    Seq(Vec<Node>),
    Num(f64),
    Str(String),
    Other,
}

impl Node {
    /// A key of a mapping, ignoring case (OpenCV's tutorial writes `Camera_Matrix`).
    fn get(&self, key: &str) -> Option<&Node> {
        match self {
            Node::Map(m) => m.iter().find(|(k, _)| k.eq_ignore_ascii_case(key)).map(|(_, v)| v),
            _ => None,
        }
    }
    fn num(&self) -> Option<f64> {
        match self {
            Node::Num(x) => Some(*x),
            _ => None,
        }
    }
    fn text(&self) -> Option<&str> {
        match self {
            Node::Str(s) => Some(s),
            _ => None,
        }
    }
    fn numbers(&self, what: &str) -> Result<Vec<f64>> {
        match self {
            Node::Seq(v) => v.iter().map(|n| n.num().ok_or_else(|| anyhow!("{what}: not a list of numbers"))).collect(),
            _ => bail!("{what}: expected a list of numbers"),
        }
    }
    /// A matrix node, `{rows, cols, data}` (OpenCV, ROS): its data, row-major.
    fn matrix(&self, what: &str) -> Result<Vec<f64>> {
        let data = self.get("data").ok_or_else(|| anyhow!("{what}: no data"))?.numbers(what)?;
        if let (Some(r), Some(c)) = (self.get("rows").and_then(Node::num), self.get("cols").and_then(Node::num)) {
            ensure!(r * c == data.len() as f64, "{what}: {r} x {c} declared but {} numbers given", data.len());
        }
        Ok(data)
    }
}

fn from_yaml(y: &yaml_rust2::Yaml) -> Node {
    use yaml_rust2::Yaml;
    match y {
        Yaml::Hash(h) => Node::Map(
            h.iter()
                .map(|(k, v)| {
                    let key = match k {
                        Yaml::String(s) | Yaml::Real(s) => s.clone(),
                        Yaml::Integer(i) => i.to_string(),
                        _ => String::new(),
                    };
                    (key, from_yaml(v))
                })
                .collect(),
        ),
        Yaml::Array(a) => Node::Seq(a.iter().map(from_yaml).collect()),
        Yaml::Integer(i) => Node::Num(*i as f64),
        Yaml::Real(_) => y.as_f64().map_or(Node::Other, Node::Num),
        Yaml::String(s) => Node::Str(s.clone()),
        _ => Node::Other,
    }
}

fn from_json(j: &serde_json::Value) -> Node {
    use serde_json::Value;
    match j {
        Value::Object(m) => Node::Map(m.iter().map(|(k, v)| (k.clone(), from_json(v))).collect()),
        Value::Array(a) => Node::Seq(a.iter().map(from_json).collect()),
        Value::Number(n) => n.as_f64().map_or(Node::Other, Node::Num),
        Value::String(s) => Node::Str(s.clone()),
        _ => Node::Other,
    }
}

/// OpenCV writes `%YAML:1.0`, which no YAML parser accepts, and tags its
/// matrices `!!opencv-matrix`: directive lines go, OpenCV tags go.
fn strip_opencv_yaml(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for line in text.lines() {
        if line.starts_with('%') {
            continue;
        }
        let mut l = line.to_string();
        while let Some(at) = l.find("!!opencv-") {
            let end = l[at..].find(char::is_whitespace).map_or(l.len(), |e| at + e);
            l.replace_range(at..end, "");
        }
        out.push_str(&l);
        out.push('\n');
    }
    out
}

fn parse_tree(text: &str) -> Result<(Node, bool)> {
    let body = text.trim_start_matches('\u{feff}');
    if body.trim_start().starts_with('{') {
        // OpenCV's JSON writer puts `// comment` lines in (fs.writeComment); JSON has none.
        let clean: String = body.lines().filter(|l| !l.trim_start().starts_with("//")).collect::<Vec<_>>().join("\n");
        let v: serde_json::Value = serde_json::from_str(&clean).context("not valid JSON")?;
        return Ok((from_json(&v), true));
    }
    let docs = yaml_rust2::YamlLoader::load_from_str(&strip_opencv_yaml(body)).context("not valid YAML")?;
    let doc = docs.first().ok_or_else(|| anyhow!("empty file"))?;
    Ok((from_yaml(doc), false))
}

/// Reads a calibration file; `camera` picks the camera of a Kalibr chain (default cam0).
pub fn load(path: &Path, camera: Option<&str>) -> Result<Calibration> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    parse(&text, camera).with_context(|| path.display().to_string())
}

pub fn parse(text: &str, camera: Option<&str>) -> Result<Calibration> {
    let (root, json) = parse_tree(text)?;
    let Node::Map(entries) = &root else {
        bail!("not a calibration file: expected a mapping of named fields at the top");
    };
    let kalibr_cams: Vec<&str> = entries
        .iter()
        .filter(|(k, v)| {
            k.len() > 3
                && k.starts_with("cam")
                && k[3..].bytes().all(|b| b.is_ascii_digit())
                && v.get("intrinsics").is_some()
        })
        .map(|(k, _)| k.as_str())
        .collect();
    let c = if !kalibr_cams.is_empty() {
        let name = camera.unwrap_or("cam0");
        let cam = root
            .get(name)
            .ok_or_else(|| anyhow!("Kalibr camchain: no camera `{name}` (the file has {})", kalibr_cams.join(", ")))?;
        kalibr(cam).with_context(|| format!("Kalibr camchain, {name}"))?
    } else if root.get("distortion_model").is_some() && root.get("camera_matrix").is_some() {
        ros(&root).context("ROS camera_info")?
    } else if root.get("camera_matrix").is_some() {
        opencv(&root, if json { Format::OpenCvJson } else { Format::OpenCvYaml }).context(if json {
            "OpenCV FileStorage JSON"
        } else {
            "OpenCV FileStorage YAML"
        })?
    } else {
        bail!(
            "unrecognised calibration file: expected OpenCV FileStorage (camera_matrix, distortion_coefficients), \
             ROS camera_info (camera_matrix, distortion_model) or a Kalibr camchain (cam0: intrinsics, resolution)"
        );
    };
    if camera.is_some() && c.format != Format::Kalibr {
        bail!("--camera picks a camera of a Kalibr camchain; this is a {} file", c.format.name());
    }
    c.check()?;
    Ok(c)
}

fn size(root: &Node, w: &str, h: &str) -> Result<(u32, u32)> {
    let get = |k: &str| {
        root.get(k)
            .and_then(Node::num)
            .filter(|v| v.fract() == 0.0 && *v >= 1.0 && *v <= 65535.0)
            .map(|v| v as u32)
            .ok_or_else(|| anyhow!("no valid `{k}`: the image size the calibration was made at is needed to scale it"))
    };
    Ok((get(w)?, get(h)?))
}

/// fx, fy, cx, cy from a row-major 3x3 camera matrix; skew is refused.
fn camera_matrix(k: &[f64]) -> Result<[f64; 4]> {
    ensure!(k.len() == 9, "camera_matrix: {} numbers, expected 9 (3 x 3)", k.len());
    ensure!(
        k[1].abs() <= 1e-9 * k[0].abs() && k[3] == 0.0 && k[6] == 0.0 && k[7] == 0.0 && k[8] == 1.0,
        "camera_matrix is not [fx 0 cx; 0 fy cy; 0 0 1] (skew or a scaled matrix): not supported"
    );
    Ok([k[0], k[4], k[2], k[5]])
}

/// OpenCV's coefficient vector (4, 5, 8, 12 or 14 long); thin-prism and tilt terms must be zero.
fn opencv_radtan(d: &[f64]) -> Result<Distortion> {
    ensure!(
        matches!(d.len(), 0 | 4 | 5 | 8 | 12 | 14),
        "{} distortion coefficients: OpenCV's model has 4, 5, 8, 12 or 14",
        d.len()
    );
    ensure!(
        d.iter().skip(8).all(|c| *c == 0.0),
        "thin-prism or tilt coefficients (s1..s4, tau_x, tau_y) are not supported"
    );
    let c = |i: usize| d.get(i).copied().unwrap_or(0.0);
    Ok(Distortion::RadTan { k1: c(0), k2: c(1), p1: c(2), p2: c(3), k3: c(4), k4: c(5), k5: c(6), k6: c(7) })
}

fn equidistant(d: &[f64]) -> Result<Distortion> {
    ensure!(d.len() == 4, "{} equidistant (fisheye) coefficients, expected 4 (k1..k4)", d.len());
    Ok(Distortion::Equidistant { k1: d[0], k2: d[1], k3: d[2], k4: d[3] })
}

fn opencv(root: &Node, format: Format) -> Result<Calibration> {
    let (width, height) = size(root, "image_width", "image_height")?;
    let k = root.get("camera_matrix").map(|n| n.matrix("camera_matrix")).transpose()?.unwrap_or_default();
    let [fx, fy, cx, cy] = camera_matrix(&k)?;
    let d = match root.get("distortion_coefficients") {
        Some(n) => n.matrix("distortion_coefficients")?,
        None => Vec::new(),
    };
    let fisheye = root.get("fisheye_model").and_then(Node::num).is_some_and(|v| v != 0.0);
    let distortion = if fisheye { equidistant(&d)? } else { opencv_radtan(&d)? };
    Ok(Calibration { format, width, height, fx, fy, cx, cy, distortion: Some(distortion) })
}

fn ros(root: &Node) -> Result<Calibration> {
    let (width, height) = size(root, "image_width", "image_height")?;
    let k = root.get("camera_matrix").map(|n| n.matrix("camera_matrix")).transpose()?.unwrap_or_default();
    let [fx, fy, cx, cy] = camera_matrix(&k)?;
    let d = match root.get("distortion_coefficients") {
        Some(n) => n.matrix("distortion_coefficients")?,
        None => Vec::new(),
    };
    let model = root.get("distortion_model").and_then(Node::text).unwrap_or("");
    let distortion = match model {
        "plumb_bob" => {
            ensure!(matches!(d.len(), 0 | 4 | 5), "plumb_bob with {} coefficients, expected 5", d.len());
            opencv_radtan(&d)?
        }
        "rational_polynomial" => {
            ensure!(d.len() >= 8, "rational_polynomial with {} coefficients, expected 8", d.len());
            opencv_radtan(&d)?
        }
        "equidistant" | "fisheye" => equidistant(&d)?,
        other => bail!("distortion_model `{other}`: supported are plumb_bob, rational_polynomial and equidistant"),
    };
    Ok(Calibration { format: Format::RosCameraInfo, width, height, fx, fy, cx, cy, distortion: Some(distortion) })
}

fn kalibr(cam: &Node) -> Result<Calibration> {
    let model = cam.get("camera_model").and_then(Node::text).unwrap_or("pinhole");
    ensure!(model == "pinhole", "camera_model `{model}`: only pinhole is supported");
    let i = cam.get("intrinsics").ok_or_else(|| anyhow!("no intrinsics"))?.numbers("intrinsics")?;
    ensure!(i.len() == 4, "intrinsics: {} numbers, expected [fu, fv, pu, pv]", i.len());
    let r = cam.get("resolution").ok_or_else(|| anyhow!("no resolution"))?.numbers("resolution")?;
    ensure!(
        r.len() == 2 && r.iter().all(|v| v.fract() == 0.0 && *v >= 1.0 && *v <= 65535.0),
        "resolution: expected [width, height] in pixels"
    );
    let d = match cam.get("distortion_coeffs") {
        Some(n) => n.numbers("distortion_coeffs")?,
        None => Vec::new(),
    };
    let model = cam.get("distortion_model").and_then(Node::text).unwrap_or("none");
    let distortion = match model {
        "radtan" => {
            ensure!(d.len() == 4, "radtan with {} coefficients, expected [k1, k2, r1, r2]", d.len());
            opencv_radtan(&d)?
        }
        "equidistant" => equidistant(&d)?,
        "none" => Distortion::radtan(0.0, 0.0, 0.0, 0.0, 0.0),
        other => bail!("distortion_model `{other}`: supported are radtan, equidistant and none"),
    };
    Ok(Calibration {
        format: Format::Kalibr,
        width: r[0] as u32,
        height: r[1] as u32,
        fx: i[0],
        fy: i[1],
        cx: i[2],
        cy: i[3],
        distortion: Some(distortion),
    })
}

/// The window a `w` x `h` stream takes of a `crop_w` x `crop_h` sensor crop:
/// centred, as large as the stream's aspect allows. Returns its offset in
/// crop pixels and the scale, stream pixels per crop pixel.
fn window(crop_w: f64, crop_h: f64, w: u32, h: u32) -> (f64, f64, f64) {
    let (w, h) = (f64::from(w), f64::from(h));
    let (ww, wh) = if w * crop_h >= h * crop_w { (crop_w, crop_w * h / w) } else { (crop_h * w / h, crop_h) };
    ((crop_w - ww) / 2.0, (crop_h - wh) / 2.0, w / ww)
}

impl Calibration {
    fn check(&self) -> Result<()> {
        let ok = [self.fx, self.fy, self.cx, self.cy].iter().all(|v| v.is_finite()) && self.fx > 0.0 && self.fy > 0.0;
        ensure!(
            ok,
            "fx = {}, fy = {}, cx = {}, cy = {}: focal lengths must be positive, all finite",
            self.fx,
            self.fy,
            self.cx,
            self.cy
        );
        Ok(())
    }

    /// These intrinsics for a `width` x `height` stream of sensor `mode`,
    /// by the rule in the module doc; the result is validated (the
    /// distortion must invert over the image).
    pub fn scaled_to(&self, mode: SensorMode, width: u32, height: u32) -> Result<Intrinsics> {
        ensure!(width > 0 && height > 0, "stream size {width}x{height}");
        let (a0, a1) = (f64::from(self.width) / f64::from(self.height), f64::from(width) / f64::from(height));
        ensure!(
            (a0 / a1 - 1.0).abs() <= 0.01,
            "calibrated at {}x{} (aspect {a0:.3}) but the stream is {width}x{height} (aspect {a1:.3}): a different \
             aspect is a different part of the sensor, which scaling cannot match; calibrate at the stream's aspect",
            self.width,
            self.height
        );
        let (_, _, crop_w, crop_h) = mode.sensor_crop();
        let (cw, ch) = (f64::from(crop_w), f64::from(crop_h));
        let (x0, y0, s0) = window(cw, ch, self.width, self.height);
        let (x1, y1, s1) = window(cw, ch, width, height);
        let s = s1 / s0;
        let fx = self.fx * s;
        let nominal = FOCAL_FULL_PX * s1;
        let ratio = fx / nominal;
        ensure!(
            (0.7..=1.43).contains(&ratio),
            "the calibration's focal length is {fx:.0} px at {width}x{height}, the {mode} mode's nominal one {nominal:.0} px \
             ({ratio:.2}x): it was made in another sensor mode (the cropped mode magnifies 2.56x) or with another lens; \
             calibrate in the mode you fly, or set camera.fx..cy by hand for another lens"
        );
        let k = Intrinsics {
            fx,
            fy: self.fy * s,
            cx: ((self.cx + 0.5) / s0 + x0 - x1) * s1 - 0.5,
            cy: ((self.cy + 0.5) / s0 + y0 - y1) * s1 - 0.5,
            width,
            height,
            distortion: self.distortion.filter(|d| !d.is_zero()),
        };
        k.validate().map_err(|e| anyhow!("the scaled intrinsics: {e}"))?;
        Ok(k)
    }
}

/// `flowvel config import-intrinsics FILE`.
#[derive(Debug, clap::Args)]
pub struct ImportArgs {
    /// Calibration file: OpenCV FileStorage YAML/JSON, ROS camera_info YAML or Kalibr camchain YAML.
    pub file: PathBuf,
    /// Stream width the loop flies with (default: the config's from --write, else 640).
    #[arg(long)]
    pub width: Option<u32>,
    /// Stream height (default: the config's from --write, else 480).
    #[arg(long)]
    pub height: Option<u32>,
    /// Sensor mode, binned or cropped: the one the calibration was made in and the loop flies
    /// (default: the config's from --write, else binned).
    #[arg(long)]
    pub mode: Option<String>,
    /// Camera of a Kalibr camchain (default cam0).
    #[arg(long)]
    pub camera: Option<String>,
    /// Set mode, size and fx..distortion in this config file's [camera] section (its comments
    /// stay; created when missing); without it the [camera] lines are printed.
    #[arg(long)]
    pub write: Option<PathBuf>,
}

/// The [camera] keys for intrinsics `k` of a `mode` stream, as TOML values.
fn camera_keys(k: &Intrinsics, mode: SensorMode) -> Vec<(&'static str, String)> {
    let (model, coeffs): (&str, Vec<f64>) = match k.distortion {
        None => ("radtan", vec![0.0; 5]),
        Some(Distortion::RadTan { k1, k2, p1, p2, k3, k4, k5, k6 }) => {
            let mut v = vec![k1, k2, p1, p2, k3, k4, k5, k6];
            if k4 == 0.0 && k5 == 0.0 && k6 == 0.0 {
                v.truncate(5);
            }
            ("radtan", v)
        }
        Some(Distortion::Equidistant { k1, k2, k3, k4 }) => ("equidistant", vec![k1, k2, k3, k4]),
    };
    let list = coeffs.iter().map(|c| format!("{c:?}")).collect::<Vec<_>>().join(", ");
    vec![
        ("mode", format!("{:?}", mode.name())),
        ("width", k.width.to_string()),
        ("height", k.height.to_string()),
        ("fx", format!("{:?}", k.fx)),
        ("fy", format!("{:?}", k.fy)),
        ("cx", format!("{:?}", k.cx)),
        ("cy", format!("{:?}", k.cy)),
        ("distortion_model", format!("{model:?}")),
        ("distortion", format!("[{list}]")),
        ("intrinsics_file", "\"\"".into()),
    ]
}

/// Where a `key = value` line's value ends: at a `#` outside a string.
fn value_end(rest: &str) -> usize {
    let mut quote = None;
    for (i, ch) in rest.char_indices() {
        match (quote, ch) {
            (None, '"' | '\'') => quote = Some(ch),
            (Some(q), c) if c == q => quote = None,
            (None, '#') => return i,
            _ => {}
        }
    }
    rest.len()
}

/// Sets `keys` in the `[camera]` table of a TOML text, line by line so every
/// comment stays; keys it lacks are added at the end of the table.
fn set_camera_keys(text: &str, keys: &[(&str, String)]) -> Result<String> {
    set_table_keys(text, "camera", keys)
}

/// Sets `keys` in the `[table]` of a TOML text, line by line so every
/// comment stays; keys it lacks are added at the end of the table, a table
/// it lacks at the end of the text.
pub fn set_table_keys(text: &str, table: &str, keys: &[(&str, String)]) -> Result<String> {
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    let head = format!("[{table}]");
    let header = lines.iter().position(|l| l.trim() == head);
    let start = match header {
        Some(h) => h + 1,
        None => {
            if lines.last().is_some_and(|l| !l.trim().is_empty()) {
                lines.push(String::new());
            }
            lines.push(head.clone());
            lines.len()
        }
    };
    let mut end =
        lines[start..].iter().position(|l| l.trim_start().starts_with('[')).map_or(lines.len(), |e| start + e);
    for (key, value) in keys {
        let found = (start..end).find(|&i| {
            let t = lines[i].trim_start();
            t.strip_prefix(key).is_some_and(|r| r.trim_start().starts_with('='))
        });
        match found {
            Some(i) => {
                let line = &lines[i];
                let eq = line.find('=').unwrap_or(line.len());
                let rest = &line[eq + 1..];
                let old = &rest[..value_end(rest)];
                ensure!(
                    old.matches('[').count() == old.matches(']').count(),
                    "{table}.{key} spans several lines; make it one line to let --write set it"
                );
                let comment = &rest[value_end(rest)..];
                let lead = &line[..eq];
                let pad = if comment.is_empty() {
                    String::new()
                } else {
                    " ".repeat(old.len().saturating_sub(value.len() + 1).max(1))
                };
                lines[i] = format!("{lead}= {value}{pad}{comment}").trim_end().to_string();
            }
            None => {
                let mut at = end;
                while at > start && lines[at - 1].trim().is_empty() {
                    at -= 1;
                }
                lines.insert(at, format!("{key} = {value}"));
                end += 1;
            }
        }
    }
    let mut out = lines.join("\n");
    out.push('\n');
    Ok(out)
}

pub fn import_cmd(a: &ImportArgs) -> Result<()> {
    let base = match &a.write {
        Some(p) if p.exists() => crate::config::Config::load(p)?,
        _ => crate::config::Config::default(),
    };
    let mode_name = a.mode.clone().unwrap_or_else(|| base.camera.mode.clone());
    let mode =
        SensorMode::parse(&mode_name).ok_or_else(|| anyhow!("--mode {mode_name}: expected binned or cropped"))?;
    let (w, h) = (a.width.unwrap_or(base.camera.width), a.height.unwrap_or(base.camera.height));
    let cal = load(&a.file, a.camera.as_deref())?;
    let k = cal.scaled_to(mode, w, h).with_context(|| a.file.display().to_string())?;
    eprintln!(
        "{}: {} calibrated at {}x{} -> {w}x{h} {mode}: fx {:.2}, fy {:.2}, cx {:.2}, cy {:.2}, {}",
        a.file.display(),
        cal.format.name(),
        cal.width,
        cal.height,
        k.fx,
        k.fy,
        k.cx,
        k.cy,
        match k.distortion {
            None => "no distortion",
            Some(Distortion::RadTan { .. }) => "radial-tangential distortion",
            Some(Distortion::Equidistant { .. }) => "equidistant (fisheye) distortion",
        }
    );
    let keys = camera_keys(&k, mode);
    match &a.write {
        None => {
            outln!("[camera]");
            for (key, value) in keys.iter().filter(|(k, _)| *k != "intrinsics_file") {
                outln!("{key} = {value}");
            }
        }
        Some(p) => {
            let text = if p.exists() {
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?
            } else {
                String::new()
            };
            let out = set_camera_keys(&text, &keys)?;
            crate::config::Config::parse(&out).with_context(|| format!("{} after the edit", p.display()))?;
            std::fs::write(p, out).with_context(|| format!("writing {}", p.display()))?;
            eprintln!("wrote [camera] of {}", p.display());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;

    fn fixture(name: &str) -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/intrinsics").join(name)
    }

    #[test]
    fn scaling_keeps_the_pixel_centre_convention() {
        let c = Calibration {
            format: Format::OpenCvYaml,
            width: 1280,
            height: 960,
            fx: 2700.0,
            fy: 2702.0,
            cx: 639.5,
            cy: 479.5,
            distortion: None,
        };
        let k = c.scaled_to(SensorMode::Cropped, 640, 480).unwrap();
        // Half size: the image centre stays the image centre ((w - 1) / 2), not cx / 2.
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (1350.0, 1351.0, 319.5, 239.5));
        let k = c.scaled_to(SensorMode::Cropped, 320, 240).unwrap();
        assert_eq!((k.cx, k.cy), (159.5, 119.5));
        // Off-centre principal point: cx' = (cx + 0.5) s - 0.5.
        let c2 = Calibration { cx: 600.0, cy: 500.0, ..c.clone() };
        let k = c2.scaled_to(SensorMode::Cropped, 640, 480).unwrap();
        assert_eq!((k.cx, k.cy), (299.75, 249.75));
        // Another aspect, another crop: refused.
        let e = c.scaled_to(SensorMode::Cropped, 640, 360).unwrap_err().to_string();
        assert!(e.contains("aspect"), "{e}");
        // A cropped-mode calibration is no good for the binned mode.
        let e = c.scaled_to(SensorMode::Binned, 640, 480).unwrap_err().to_string();
        assert!(e.contains("another sensor mode"), "{e}");
    }

    #[test]
    fn the_binned_modes_near_4_3_output_maps_through_its_crop() {
        // 1640x1232 is a hair wider than 4:3: a 640x480 stream takes 1640x1230 of it.
        let c = Calibration {
            format: Format::Kalibr,
            width: 1640,
            height: 1232,
            fx: 1300.0,
            fy: 1300.0,
            cx: 819.5,
            cy: 615.5,
            distortion: None,
        };
        let k = c.scaled_to(SensorMode::Binned, 640, 480).unwrap();
        let s = 640.0 / 1640.0;
        assert!((k.fx - 1300.0 * s).abs() < 1e-9 && (k.fy - 1300.0 * s).abs() < 1e-9);
        assert!((k.cx - 319.5).abs() < 1e-9, "{}", k.cx);
        assert!((k.cy - 239.5).abs() < 1e-9, "{}", k.cy);
    }

    #[test]
    fn each_format_imports() {
        // (file, format, size, fx, cx, distortion kind)
        for (file, format, (w, h), fx, cx, fisheye) in [
            ("opencv_calibration.yml", Format::OpenCvYaml, (1640, 1232), 1285.3, 819.6, false),
            ("opencv_calibration.json", Format::OpenCvJson, (1640, 1232), 1285.3, 819.6, false),
            ("opencv_tutorial_2011.yml", Format::OpenCvYaml, (640, 480), 654.1234567890124, 319.5, false),
            ("opencv_fisheye.yml", Format::OpenCvYaml, (640, 480), 508.73, 318.9, true),
            ("ros_ost_plumb_bob.yaml", Format::RosCameraInfo, (640, 480), 507.10215, 321.24362, false),
            ("ros_ost_equidistant.yaml", Format::RosCameraInfo, (640, 480), 508.7301, 318.90418, true),
            ("ros_ost_rational.yaml", Format::RosCameraInfo, (1640, 1232), 1290.12046, 821.33913, false),
            ("kalibr_camchain_radtan.yaml", Format::Kalibr, (1640, 1232), 1288.4031452987035, 817.6342189064411, false),
            (
                "kalibr_camchain_equidistant.yaml",
                Format::Kalibr,
                (640, 480),
                508.61947125321336,
                319.1254380167237,
                true,
            ),
        ] {
            let c = load(&fixture(file), None).unwrap_or_else(|e| panic!("{file}: {e:#}"));
            assert_eq!(c.format, format, "{file}");
            assert_eq!((c.width, c.height), (w, h), "{file}");
            assert!((c.fx - fx).abs() < 1e-9 && (c.cx - cx).abs() < 1e-9, "{file}: {c:?}");
            assert_eq!(matches!(c.distortion, Some(Distortion::Equidistant { .. })), fisheye, "{file}: {c:?}");
            let k = c.scaled_to(SensorMode::Binned, 640, 480).unwrap_or_else(|e| panic!("{file}: {e:#}"));
            assert!((k.fx - fx * 640.0 / f64::from(w)).abs() < 1e-9, "{file}: {k:?}");
        }
    }

    #[test]
    fn coefficients_land_in_the_right_places() {
        let c = load(&fixture("opencv_calibration.yml"), None).unwrap();
        assert_eq!(c.distortion, Some(Distortion::radtan(0.1532, -0.2871, -0.0012, 0.00043, 0.1349)));
        let c = load(&fixture("kalibr_camchain_radtan.yaml"), None).unwrap();
        let Some(Distortion::RadTan { k1, p2, k3, .. }) = c.distortion else { panic!("{c:?}") };
        assert_eq!((k1, p2, k3), (0.15406523847461492, -0.0003218876535620342, 0.0));
        let c = load(&fixture("ros_ost_rational.yaml"), None).unwrap();
        let Some(Distortion::RadTan { k4, k6, .. }) = c.distortion else { panic!("{c:?}") };
        assert_eq!((k4, k6), (0.402311, 0.012209));
        let c = load(&fixture("kalibr_camchain_radtan.yaml"), Some("cam1")).unwrap();
        assert_eq!(c.width, 640);
    }

    #[test]
    fn wrong_or_unknown_files_are_clear_errors() {
        for (text, needle) in [
            ("", "empty file"),
            ("just: [1, 2]\n", "unrecognised calibration file"),
            ("- 1\n- 2\n", "expected a mapping"),
            ("camera_matrix: [1, 2\n", "not valid YAML"),
            ("{\"camera_matrix\": ", "not valid JSON"),
            ("%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 500., 0., 320., 0., 500., 240., 0., 0., 1. ]\n", "image_width"),
            ("%YAML:1.0\nimage_width: 640\nimage_height: 480\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 500., 0., 320., 0., 500., 240. ]\n", "3 x 3 declared but 6"),
            ("%YAML:1.0\nimage_width: 640\nimage_height: 480\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 500., 0., 320., 0., 500., 240., 0., 0., 1. ]\ndistortion_coefficients: !!opencv-matrix\n   rows: 3\n   cols: 1\n   dt: d\n   data: [ 0.1, 0.2, 0.3 ]\n", "3 distortion coefficients"),
            ("image_width: 640\nimage_height: 480\ncamera_name: x\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [500, 0, 320, 0, 500, 240, 0, 0, 1]\ndistortion_model: ds\ndistortion_coefficients:\n  rows: 1\n  cols: 0\n  data: []\n", "distortion_model `ds`"),
            ("cam0:\n  camera_model: omni\n  intrinsics: [0.9, 500, 500, 320, 240]\n  resolution: [640, 480]\n", "camera_model `omni`"),
            ("cam0:\n  camera_model: pinhole\n  distortion_model: fov\n  distortion_coeffs: [0.9]\n  intrinsics: [500, 500, 320, 240]\n  resolution: [640, 480]\n", "distortion_model `fov`"),
            ("cam0:\n  camera_model: pinhole\n  intrinsics: [500, 500, 320]\n  resolution: [640, 480]\n", "expected [fu, fv, pu, pv]"),
            ("cam0:\n  camera_model: pinhole\n  intrinsics: [-500, 500, 320, 240]\n  resolution: [640, 480]\n", "must be positive"),
        ] {
            let e = parse(text, None).map(|_| ()).unwrap_err();
            let e = format!("{e:#}");
            assert!(e.contains(needle), "{text:?}: `{e}` lacks `{needle}`");
        }
        let e = format!(
            "{:#}",
            parse("cam0:\n  intrinsics: [500, 500, 320, 240]\n  resolution: [640, 480]\n", Some("cam2")).unwrap_err()
        );
        assert!(e.contains("no camera `cam2`") && e.contains("cam0"), "{e}");
        let e = format!("{:#}", load(&fixture("missing.yaml"), None).unwrap_err());
        assert!(e.contains("reading") && e.contains("missing.yaml"), "{e}");
    }

    #[test]
    fn opencv_yaml_quirks_are_handled() {
        let s = strip_opencv_yaml("%YAML:1.0\n---\nk: !!opencv-matrix\n   rows: 1\nname: \"a b\"\n");
        assert_eq!(s, "---\nk: \n   rows: 1\nname: \"a b\"\n");
    }

    #[test]
    fn write_sets_the_camera_table_and_keeps_comments() {
        let text = crate::config::DEFAULT_TOML;
        let cal = load(&fixture("kalibr_camchain_equidistant.yaml"), None).unwrap();
        let k = cal.scaled_to(SensorMode::Binned, 640, 480).unwrap();
        let out = set_camera_keys(text, &camera_keys(&k, SensorMode::Binned)).unwrap();
        let c = crate::config::Config::parse(&out).unwrap();
        assert_eq!(c.camera.distortion_model, "equidistant");
        assert_eq!(c.camera.fx, k.fx);
        assert_eq!(c.camera.cy, k.cy);
        // Given at rotation 0, used for the image the sensor turns (camera.rotation = 180).
        assert_eq!(c.intrinsics().unwrap(), k.rotated_180());
        // Every comment line of the documented file is still there, and nothing else moved.
        let comments = |t: &str| t.lines().filter(|l| l.trim_start().starts_with('#')).count();
        assert_eq!(comments(&out), comments(text));
        assert_eq!(out.lines().count(), text.lines().count());
        assert_eq!(c.sonar, crate::config::Config::default().sonar);
        // A file without a [camera] table gets one.
        let out = set_camera_keys("[sonar]\nenabled = false\n", &camera_keys(&k, SensorMode::Binned)).unwrap();
        let c = crate::config::Config::parse(&out).unwrap();
        assert!(!c.sonar.enabled && c.camera.fx == k.fx, "{out}");
        let e =
            set_camera_keys("[camera]\ndistortion = [\n 0.1,\n]\n", &camera_keys(&k, SensorMode::Binned)).unwrap_err();
        assert!(e.to_string().contains("several lines"), "{e}");
    }

    #[test]
    fn the_config_field_reads_the_file() {
        let dir = std::env::temp_dir().join(format!("flowvel-intrinsics-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::copy(fixture("ros_ost_rational.yaml"), dir.join("ost.yaml")).unwrap();
        let cfg = dir.join("flowvel.toml");
        std::fs::write(&cfg, "[camera]\nintrinsics_file = \"ost.yaml\"\n").unwrap();
        let c = crate::config::Config::load(&cfg).unwrap();
        let k = c.intrinsics().unwrap();
        let want =
            load(&fixture("ros_ost_rational.yaml"), None).unwrap().scaled_to(SensorMode::Binned, 640, 480).unwrap();
        assert_eq!(k, want.rotated_180());
        c.runtime().unwrap();
        std::fs::write(&cfg, "[camera]\nintrinsics_file = \"nothing.yaml\"\n").unwrap();
        let e = format!("{:#}", crate::config::Config::load(&cfg).unwrap().intrinsics().unwrap_err());
        assert!(e.contains("camera.intrinsics_file") && e.contains("nothing.yaml"), "{e}");
        let e = crate::config::Config::parse(
            "[camera]\nintrinsics_file = \"a.yaml\"\nfx = 500.0\nfy = 500.0\ncx = 320.0\ncy = 240.0\n",
        )
        .unwrap_err();
        assert!(e.to_string().contains("both set"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
