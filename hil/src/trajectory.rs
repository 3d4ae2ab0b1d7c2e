//! Flyable trajectories: legs between waypoints with smooth (raised-cosine)
//! speed ramps, yaw turns in the hover, attitude from the acceleration as a
//! multicopter tilts its thrust, body rates from the attitude's change.
//! Precomputed once into a dense table, then interpolated.

use nalgebra::{UnitQuaternion, Vector3};
use std::f64::consts::PI;

/// Gravity in NED.
pub const G: f64 = 9.80665;
/// Table resolution.
const DT: f64 = 0.002;

/// The true state of the IMU (body origin) at one time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Truth {
    pub p_ned: Vector3<f64>,
    pub v_ned: Vector3<f64>,
    pub a_ned: Vector3<f64>,
    pub q: UnitQuaternion<f64>,
    pub omega_body: Vector3<f64>,
}

impl Truth {
    /// Specific force in body axes (what an accelerometer reads).
    pub fn specific_force_body(&self) -> Vector3<f64> {
        self.q.inverse_transform_vector(&(self.a_ned - Vector3::new(0.0, 0.0, G)))
    }
}

/// One leg of a flight plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Leg {
    /// Target (north, east, height above ground), metres.
    pub to: [f64; 3],
    /// Cruise speed, m/s.
    pub speed: f64,
    /// Yaw to turn to (in the hover before the leg), radians; `None` keeps it.
    pub yaw: Option<f64>,
    /// Hover after arriving, seconds.
    pub hold_s: f64,
}

/// A flight plan: start, legs, limits, optional hover wander.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub start: [f64; 3],
    pub start_yaw: f64,
    pub legs: Vec<Leg>,
    /// Peak acceleration of the speed ramps, m/s².
    pub accel: f64,
    /// Peak yaw rate of turns, rad/s.
    pub yaw_rate: f64,
    /// Hover before the first leg, seconds.
    pub initial_hold_s: f64,
    /// Extra hover at the end, seconds (e.g. a pure hover flight).
    pub final_hold_s: f64,
    /// Gentle sinusoidal wander added everywhere (amplitude m, period s).
    pub wander: Option<(f64, f64)>,
    /// Attitude rocking on top of the flown attitude, as a drone turned by
    /// hand or a pilot's stick work: per body axis.
    pub rock: Option<Rock>,
}

/// Sinusoidal roll, pitch and yaw added to the attitude (body axes), faded
/// in and out over the first and last second. The position is untouched:
/// the IMU's point moves as planned, the camera swings around it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rock {
    /// Amplitude per axis (roll, pitch, yaw), radians.
    pub amplitude: [f64; 3],
    /// Period per axis, seconds.
    pub period: [f64; 3],
}

#[derive(Debug, Clone)]
pub struct Trajectory {
    p: Vec<Vector3<f64>>,
    yaw: Vec<f64>,
    // Derived per node.
    v: Vec<Vector3<f64>>,
    a: Vec<Vector3<f64>>,
    q: Vec<UnitQuaternion<f64>>,
    w: Vec<Vector3<f64>>,
}

/// Smooth step 0 -> 1 with zero slope at both ends.
fn smooth_step(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s - (2.0 * PI * s).sin() / (2.0 * PI)
}

/// Distance along a leg of length `l` at time `t` for cruise speed `v`
/// and raised-cosine ramps of duration `ta`.
fn leg_distance(t: f64, l: f64, v: f64, ta: f64) -> f64 {
    let tc = (l - v * ta) / v; // cruise time
    let total = 2.0 * ta + tc;
    let ramp = |tau: f64| v / 2.0 * (tau - ta / PI * (PI * tau / ta).sin());
    if t <= 0.0 {
        0.0
    } else if t < ta {
        ramp(t)
    } else if t < ta + tc {
        v * ta / 2.0 + v * (t - ta)
    } else if t < total {
        l - ramp(total - t)
    } else {
        l
    }
}

impl Trajectory {
    pub fn from_plan(plan: &Plan) -> Self {
        let mut p = Vec::new();
        let mut yaw = Vec::new();
        let ned = |x: [f64; 3]| Vector3::new(x[0], x[1], -x[2]);
        let mut cur = ned(plan.start);
        let mut psi = plan.start_yaw;
        let hold = |p: &mut Vec<Vector3<f64>>, yaw: &mut Vec<f64>, at: Vector3<f64>, psi: f64, s: f64| {
            for _ in 0..(s / DT).round() as usize {
                p.push(at);
                yaw.push(psi);
            }
        };
        hold(&mut p, &mut yaw, cur, psi, plan.initial_hold_s.max(DT));
        for leg in &plan.legs {
            if let Some(target) = leg.yaw {
                // Shortest turn, smooth in yaw rate.
                let d = (target - psi + PI).rem_euclid(2.0 * PI) - PI;
                if d.abs() > 1e-9 {
                    let t_turn = (d.abs() * 2.0 / plan.yaw_rate.max(0.05)).max(0.5);
                    let n = (t_turn / DT).round() as usize;
                    for k in 0..n {
                        p.push(cur);
                        yaw.push(psi + d * smooth_step(k as f64 / n as f64));
                    }
                    psi += d;
                }
            }
            let to = ned(leg.to);
            let l = (to - cur).norm();
            if l > 1e-9 && leg.speed > 0.0 {
                let a = plan.accel.max(0.05);
                let mut v = leg.speed;
                let mut ta = v * PI / (2.0 * a);
                if v * ta > l {
                    v = (2.0 * a * l / PI).sqrt();
                    ta = v * PI / (2.0 * a);
                }
                let total = 2.0 * ta + (l - v * ta) / v;
                let dir = (to - cur) / l;
                let n = (total / DT).ceil() as usize;
                for k in 0..n {
                    p.push(cur + dir * leg_distance(k as f64 * DT, l, v, ta));
                    yaw.push(psi);
                }
                cur = to;
            }
            hold(&mut p, &mut yaw, cur, psi, leg.hold_s);
        }
        hold(&mut p, &mut yaw, cur, psi, plan.final_hold_s.max(4.0 * DT));
        if let Some((amp, period)) = plan.wander {
            let w = 2.0 * PI / period.max(1.0);
            for (k, pk) in p.iter_mut().enumerate() {
                let t = k as f64 * DT;
                *pk += Vector3::new((w * t).sin(), (0.7 * w * t).cos() - 1.0, 0.3 * (1.3 * w * t).sin()) * amp;
            }
        }
        Self::derive(p, yaw, plan.rock)
    }

    fn derive(p: Vec<Vector3<f64>>, yaw: Vec<f64>, rock: Option<Rock>) -> Self {
        let n = p.len();
        let diff = |x: &[Vector3<f64>], k: usize| -> Vector3<f64> {
            let (a, b) = (k.saturating_sub(1), (k + 1).min(n - 1));
            (x[b] - x[a]) / ((b - a).max(1) as f64 * DT)
        };
        let v: Vec<_> = (0..n).map(|k| diff(&p, k)).collect();
        let a: Vec<_> = (0..n).map(|k| diff(&v, k)).collect();
        let q: Vec<_> = (0..n)
            .map(|k| {
                // Thrust along body -z: body z (down) opposes the specific force.
                let f = a[k] - Vector3::new(0.0, 0.0, G);
                let zb = -f.normalize();
                let xc = Vector3::new(yaw[k].cos(), yaw[k].sin(), 0.0);
                let yb = zb.cross(&xc).normalize();
                let xb = yb.cross(&zb);
                let m = nalgebra::Matrix3::from_columns(&[xb, yb, zb]);
                let q = UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(m));
                match rock {
                    Some(r) => {
                        let t = k as f64 * DT;
                        let total = (n - 1) as f64 * DT;
                        let fade = smooth_step(t.min(total - t).max(0.0));
                        let ang = |i: usize| {
                            fade * r.amplitude[i] * (2.0 * PI * t / r.period[i].max(0.1) + 0.7 * i as f64).sin()
                        };
                        q * UnitQuaternion::from_euler_angles(ang(0), ang(1), ang(2))
                    }
                    None => q,
                }
            })
            .collect();
        let w: Vec<_> = (0..n)
            .map(|k| {
                let (i, j) = (k.saturating_sub(1), (k + 1).min(n - 1));
                let dq = q[i].inverse() * q[j];
                dq.scaled_axis() / ((j - i).max(1) as f64 * DT)
            })
            .collect();
        Self { p, yaw, v, a, q, w }
    }

    /// Duration of the plan, seconds.
    pub fn duration(&self) -> f64 {
        (self.p.len() - 1) as f64 * DT
    }

    /// The true state at `t` seconds (held at the ends).
    pub fn at(&self, t: f64) -> Truth {
        let x = (t / DT).clamp(0.0, (self.p.len() - 1) as f64);
        let k = (x.floor() as usize).min(self.p.len().saturating_sub(2));
        let s = x - k as f64;
        let j = (k + 1).min(self.p.len() - 1);
        let l = |a: &Vector3<f64>, b: &Vector3<f64>| a + (b - a) * s;
        Truth {
            p_ned: l(&self.p[k], &self.p[j]),
            v_ned: l(&self.v[k], &self.v[j]),
            a_ned: l(&self.a[k], &self.a[j]),
            q: self.q[k].slerp(&self.q[j], s),
            omega_body: l(&self.w[k], &self.w[j]),
        }
    }

    /// Yaw at `t`, radians.
    pub fn yaw(&self, t: f64) -> f64 {
        let k = ((t / DT).round() as usize).min(self.yaw.len() - 1);
        self.yaw[k]
    }

    /// Largest horizontal speed in the plan.
    pub fn max_speed(&self) -> f64 {
        self.v.iter().map(|v| v.xy().norm()).fold(0.0, f64::max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan() -> Plan {
        Plan {
            start: [0.0, 0.0, 1.0],
            start_yaw: 0.0,
            legs: vec![
                Leg { to: [8.0, 0.0, 1.0], speed: 2.0, yaw: None, hold_s: 0.5 },
                Leg { to: [8.0, 8.0, 2.0], speed: 2.0, yaw: Some(PI / 2.0), hold_s: 0.5 },
            ],
            accel: 1.5,
            yaw_rate: 1.0,
            initial_hold_s: 1.0,
            final_hold_s: 1.0,
            wander: None,
            rock: None,
        }
    }

    #[test]
    fn reaches_waypoints_at_the_cruise_speed() {
        let t = Trajectory::from_plan(&plan());
        let end = t.at(t.duration());
        assert!((end.p_ned - Vector3::new(8.0, 8.0, -2.0)).norm() < 1e-9);
        assert!((t.max_speed() - 2.0).abs() < 0.01, "{}", t.max_speed());
        // Hovering level: specific force is -g on body z, no rotation.
        let h = t.at(0.5);
        assert!((h.specific_force_body() - Vector3::new(0.0, 0.0, -G)).norm() < 1e-6);
        assert!(h.omega_body.norm() < 1e-9);
    }

    #[test]
    fn velocity_is_the_derivative_of_position() {
        let t = Trajectory::from_plan(&plan());
        for k in 1..200 {
            let tt = k as f64 * 0.07;
            let num = (t.at(tt + 1e-3).p_ned - t.at(tt - 1e-3).p_ned) / 2e-3;
            assert!((num - t.at(tt).v_ned).norm() < 2e-2, "t={tt}");
        }
        // The vehicle tilts forward (pitch down) to accelerate north.
        let acc = t.at(1.3);
        assert!(acc.a_ned.x > 0.5);
        let (_, pitch, _) = acc.q.euler_angles();
        assert!(pitch < -0.02, "pitch {pitch}");
    }

    #[test]
    fn rocking_turns_about_every_axis_and_keeps_the_position() {
        let rock = Rock { amplitude: [0.1, 0.15, 0.2], period: [2.0, 2.6, 3.1] };
        let plain = Trajectory::from_plan(&Plan { legs: vec![], final_hold_s: 8.0, ..plan() });
        let rocked = Trajectory::from_plan(&Plan { legs: vec![], final_hold_s: 8.0, rock: Some(rock), ..plan() });
        let mut peak = Vector3::<f64>::zeros();
        for k in 0..400 {
            let t = 1.5 + k as f64 * 0.015;
            let (a, b) = (plain.at(t), rocked.at(t));
            assert!((a.p_ned - b.p_ned).norm() < 1e-12);
            peak = peak.zip_map(&b.omega_body, |p, w| p.max(w.abs()));
            // The rates are the attitude's derivative.
            let dq = rocked.at(t - 1e-3).q.inverse() * rocked.at(t + 1e-3).q;
            assert!((dq.scaled_axis() / 2e-3 - b.omega_body).norm() < 0.02, "t={t}");
        }
        for (i, p) in peak.iter().enumerate() {
            let expect = rock.amplitude[i] * 2.0 * PI / rock.period[i];
            assert!(*p > 0.7 * expect && *p < 1.4 * expect, "axis {i}: {p} vs {expect}");
        }
    }
}
