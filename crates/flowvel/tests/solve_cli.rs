//! End-to-end: the built binary against data from an independent
//! implementation of SPEC section 3 (3-D points moved rigidly, projected,
//! differentiated by the quotient rule).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::io::Write;
use std::process::{Command, Stdio};

use serde_json::Value;

/// Tiny LCG so this file shares no code with the crate under test.
struct Lcg(u64);
impl Lcg {
    fn f(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn r(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.f()
    }
    fn g(&mut self) -> f64 {
        let (u, v) = (1.0 - self.f(), self.f());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// CSV of `n` points on the plane n.X = d seen by a camera moving with v, w.
fn make_csv(
    rng: &mut Lcg,
    n: usize,
    normal: [f64; 3],
    d: f64,
    v: [f64; 3],
    w: [f64; 3],
    noise: f64,
) -> (String, Vec<[f64; 4]>) {
    let mut s = String::from("x,y,dx,dy\n");
    let mut pts = Vec::new();
    while pts.len() < n {
        let (u, vv) = (rng.r(-0.6, 0.6), rng.r(-0.45, 0.45));
        let dot = normal[0] * u + normal[1] * vv + normal[2];
        if dot < 0.05 {
            continue;
        }
        let t = d / dot;
        let xw = [u * t, vv * t, t];
        let wx = cross(w, xw);
        let xd = [-wx[0] - v[0], -wx[1] - v[1], -wx[2] - v[2]];
        let z = xw[2];
        let dx = (xd[0] * z - xw[0] * xd[2]) / (z * z) + noise * rng.g();
        let dy = (xd[1] * z - xw[1] * xd[2]) / (z * z) + noise * rng.g();
        let p = [xw[0] / z, xw[1] / z, dx, dy];
        s.push_str(&format!("{:.17e},{:.17e},{:.17e},{:.17e}\n", p[0], p[1], p[2], p[3]));
        pts.push(p);
    }
    (s, pts)
}

fn fmt3(a: [f64; 3]) -> String {
    format!("{:.17e},{:.17e},{:.17e}", a[0], a[1], a[2])
}

fn run(csv: &str, args: &[String]) -> (bool, String, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_flowvel"))
        .arg("solve")
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child.stdin.take().unwrap().write_all(csv.as_bytes()).unwrap();
    let out = child.wait_with_output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

fn vec3(v: &Value, k: &str) -> [f64; 3] {
    let a = v[k].as_array().unwrap();
    [a[0].as_f64().unwrap(), a[1].as_f64().unwrap(), a[2].as_f64().unwrap()]
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

#[test]
fn recovers_truth_noise_free() {
    let mut rng = Lcg(42);
    for case in 0..40 {
        let tilt = rng.r(0.0, 75f64.to_radians());
        let az = rng.r(0.0, std::f64::consts::TAU);
        let scale = rng.r(0.3, 3.0);
        let unit = [tilt.sin() * az.cos(), tilt.sin() * az.sin(), tilt.cos()];
        // The CLI takes any length of normal; the points lie on unit . X = d.
        let normal = [scale * unit[0], scale * unit[1], scale * unit[2]];
        let d = rng.r(0.2, 8.0);
        let v = [rng.r(-10.0, 10.0), rng.r(-10.0, 10.0), rng.r(-3.0, 3.0)];
        let w = [rng.r(-20.0, 20.0), rng.r(-20.0, 20.0), rng.r(-20.0, 20.0)];
        let lever = [rng.r(-0.3, 0.3), rng.r(-0.3, 0.3), rng.r(-0.3, 0.3)];
        let n = 3 + (rng.f() * 200.0) as usize;
        let (csv, _) = make_csv(&mut rng, n, unit, d, v, w, 0.0);
        let args: Vec<String> = vec![
            format!("--normal={}", fmt3(normal)),
            format!("--distance={d:.17e}"),
            format!("--omega={}", fmt3(w)),
            format!("--lever={}", fmt3(lever)),
        ];
        let (ok, out, err) = run(&csv, &args);
        assert!(ok, "case {case}: {err}");
        let j: Value = serde_json::from_str(&out).unwrap();
        let tol = 1e-9 * (1.0 + v.iter().map(|c| c * c).sum::<f64>().sqrt());
        assert!(dist(vec3(&j, "v_cam"), v) < tol, "case {case}: {out}");
        let wl = cross(w, lever);
        let v_imu = [v[0] - wl[0], v[1] - wl[1], v[2] - wl[2]];
        assert!(dist(vec3(&j, "v_imu"), v_imu) < tol * 10.0, "case {case}");
        assert_eq!(j["used"].as_u64().unwrap() as usize, n);
        assert_eq!(j["cov"].as_array().unwrap().len(), 9);
    }
}

#[test]
fn reject_with_thirty_percent_movers() {
    let mut rng = Lcg(7);
    let (mut sum_clean, mut sum_rej) = (0.0, 0.0);
    for _ in 0..10 {
        let v = [rng.r(-2.0, 2.0), rng.r(-2.0, 2.0), rng.r(-0.5, 0.5)];
        let w = [rng.r(-0.5, 0.5), rng.r(-0.5, 0.5), rng.r(-0.5, 0.5)];
        let (clean, _) = make_csv(&mut rng, 70, [0.0, 0.0, 1.0], 1.5, v, w, 3e-3);
        let (_, mut movers) = make_csv(&mut rng, 30, [0.0, 0.0, 1.0], 1.5, v, w, 3e-3);
        let mut all = clean.clone();
        for m in &mut movers {
            let a = rng.r(0.0, std::f64::consts::TAU);
            let s = rng.r(0.3, 2.0) / 1.5;
            m[2] += s * a.cos();
            m[3] += s * a.sin();
            all.push_str(&format!("{},{},{},{}\n", m[0], m[1], m[2], m[3]));
        }
        let args = vec!["--distance=1.5".to_string(), format!("--omega={}", fmt3(w))];
        let (ok, out_clean, _) = run(&clean, &args);
        assert!(ok);
        let mut rargs = args.clone();
        rargs.push("--reject".into());
        let (ok, out_rej, err) = run(&all, &rargs);
        assert!(ok, "{err}");
        let jc: Value = serde_json::from_str(&out_clean).unwrap();
        let jr: Value = serde_json::from_str(&out_rej).unwrap();
        sum_clean += dist(vec3(&jc, "v_cam"), v);
        sum_rej += dist(vec3(&jr, "v_cam"), v);
        assert!(jr["rejected"].as_u64().unwrap() >= 28, "{out_rej}");
        let (ok, out_plain, _) = run(&all, &args);
        assert!(ok);
        let jp: Value = serde_json::from_str(&out_plain).unwrap();
        assert!(dist(vec3(&jp, "v_cam"), v) > 3.0 * dist(vec3(&jr, "v_cam"), v));
    }
    assert!(sum_rej <= 2.0 * sum_clean, "reject {sum_rej} vs clean {sum_clean}");
}

#[test]
fn bad_input_is_one_line_error() {
    let cases: [(&str, &[&str], &str); 6] = [
        ("x,y,dx\n1,2,3\n", &["--distance=1"], "missing column 'dy'"),
        ("x,y,dx,dy\n1,2,a,4\n0,0,0,0\n1,1,1,1\n", &["--distance=1"], "not a number"),
        ("x,y,dx,dy\n0.1,0.2,0.3,0.4\n0.2,0.1,0.0,0.1\n", &["--distance=1"], "too few"),
        ("x,y,dx,dy\n0.1,0.1,0.3,0.4\n0.1,0.1,0.3,0.4\n0.1,0.1,0.3,0.4\n", &["--distance=1"], "degenerate"),
        ("x,y,dx,dy\n0.1,0.1,0.3,0.4\n", &["--distance=-1"], "distance"),
        ("", &["--distance=1"], "empty input"),
    ];
    for (csv, args, want) in cases {
        let args: Vec<String> = args.iter().map(|s| s.to_string()).collect();
        let (ok, out, err) = run(csv, &args);
        assert!(!ok, "{csv:?} succeeded: {out}");
        assert!(err.to_lowercase().contains(want), "{csv:?}: {err}");
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    }
}
