//! The world the camera and sonar see: a textured ground plane, extra
//! horizontal planes at other heights, moving textured objects; ray casting
//! for pixels and sonar echoes.

use flowvel_vision::image::GrayImage;
use nalgebra::Vector3;

/// A grey texture, sampled bilinearly with mirrored repetition (any extent).
#[derive(Debug, Clone)]
pub struct Texture {
    pub img: GrayImage,
    /// Metres per texture pixel.
    pub scale: f64,
}

impl Texture {
    /// A deterministic procedural texture (value noise over several octaves)
    /// when no image is available.
    pub fn procedural(size: usize, scale: f64, seed: u64) -> Self {
        let mut s = seed | 1;
        let mut lattice = |n: usize| -> Vec<f32> {
            (0..n * n)
                .map(|_| {
                    s ^= s << 13;
                    s ^= s >> 7;
                    s ^= s << 17;
                    (s >> 40) as f32 / (1u64 << 24) as f32
                })
                .collect()
        };
        let octaves: Vec<(usize, Vec<f32>)> = [8usize, 16, 32, 64, 128].iter().map(|&n| (n, lattice(n))).collect();
        let img = GrayImage::from_fn(size, size, |x, y| {
            let mut v = 0.0f32;
            let mut amp = 1.0f32;
            let mut tot = 0.0f32;
            for (n, lat) in &octaves {
                let fx = x as f32 / size as f32 * *n as f32;
                let fy = y as f32 / size as f32 * *n as f32;
                let (ix, iy) = (fx.floor() as usize % n, fy.floor() as usize % n);
                let (jx, jy) = ((ix + 1) % n, (iy + 1) % n);
                let (sx, sy) = (fx.fract(), fy.fract());
                let g = |a: usize, b: usize| lat[b * n + a];
                let top = g(ix, iy) * (1.0 - sx) + g(jx, iy) * sx;
                let bot = g(ix, jy) * (1.0 - sx) + g(jx, jy) * sx;
                v += amp * (top * (1.0 - sy) + bot * sy);
                tot += amp;
                amp *= 0.75;
            }
            (v / tot * 255.0).clamp(0.0, 255.0) as u8
        });
        Self { img, scale }
    }

    #[inline]
    fn texel(&self, x: i64, y: i64) -> f32 {
        let (w, h) = (self.img.width as i64, self.img.height as i64);
        // Mirror repeat: period 2w, reflected on odd tiles.
        let m = |v: i64, n: i64| {
            let p = v.rem_euclid(2 * n);
            if p < n {
                p
            } else {
                2 * n - 1 - p
            }
        };
        f32::from(self.img.data[(m(y, h) * w + m(x, w)) as usize])
    }

    /// Brightness at world point (north, east), 0-255.
    #[inline]
    pub fn sample(&self, north: f64, east: f64) -> f32 {
        let u = east / self.scale;
        let v = -north / self.scale;
        let (x0, y0) = (u.floor(), v.floor());
        let (sx, sy) = ((u - x0) as f32, (v - y0) as f32);
        let (x0, y0) = (x0 as i64, y0 as i64);
        let a = self.texel(x0, y0) * (1.0 - sx) + self.texel(x0 + 1, y0) * sx;
        let b = self.texel(x0, y0 + 1) * (1.0 - sx) + self.texel(x0 + 1, y0 + 1) * sx;
        a * (1.0 - sy) + b * sy
    }
}

/// A horizontal rectangle at a height above the ground (a roof, a table),
/// or a moving one (a vehicle, a person). Coordinates north/east, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Slab {
    pub height: f64,
    /// Rectangle at t = 0: [north_min, east_min, north_max, east_max].
    pub rect: [f64; 4],
    /// Velocity (north, east), m/s; zero for a static plane.
    pub velocity: [f64; 2],
    /// Texture offset (metres) so the slab does not look like the ground under it.
    pub tex_offset: [f64; 2],
    /// Brightness gain of the slab's texture.
    pub gain: f32,
}

impl Slab {
    fn contains(&self, n: f64, e: f64, t: f64) -> bool {
        let (dn, de) = (self.velocity[0] * t, self.velocity[1] * t);
        n >= self.rect[0] + dn && n <= self.rect[2] + dn && e >= self.rect[1] + de && e <= self.rect[3] + de
    }
}

#[derive(Debug, Clone)]
pub struct Scene {
    pub ground: Texture,
    pub slabs: Vec<Slab>,
}

/// What a ray hits first.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    pub range: f64,
    /// Index of the slab, `None` for the ground.
    pub slab: Option<usize>,
    pub north: f64,
    pub east: f64,
}

impl Scene {
    /// First hit of a ray from `o` (NED) along unit `d`, at time `t`.
    pub fn cast(&self, o: &Vector3<f64>, d: &Vector3<f64>, t: f64) -> Option<Hit> {
        if d.z <= 1e-9 {
            return None; // looking at or above the horizon
        }
        // Ground: z = 0 (NED down), heights are -z.
        let r0 = -o.z / d.z;
        let mut best = (r0 > 0.0).then(|| Hit { range: r0, slab: None, north: o.x + d.x * r0, east: o.y + d.y * r0 });
        for (i, s) in self.slabs.iter().enumerate() {
            let r = (-s.height - o.z) / d.z;
            if r <= 0.0 || best.is_some_and(|b| r >= b.range) {
                continue;
            }
            let (n, e) = (o.x + d.x * r, o.y + d.y * r);
            if s.contains(n, e, t) {
                best = Some(Hit { range: r, slab: Some(i), north: n, east: e });
            }
        }
        best
    }

    /// Brightness of a hit at time `t`.
    pub fn shade(&self, h: &Hit, t: f64) -> f32 {
        match h.slab {
            None => self.ground.sample(h.north, h.east),
            Some(i) => {
                let s = &self.slabs[i];
                let n = h.north - s.velocity[0] * t + s.tex_offset[0];
                let e = h.east - s.velocity[1] * t + s.tex_offset[1];
                (self.ground.sample(n, e) * s.gain).min(255.0)
            }
        }
    }

    /// Nearest echo inside a beam cone (the MB1242 reports the closest
    /// reflector, not the distance along its axis, SPEC section 6).
    pub fn nearest_echo(&self, o: &Vector3<f64>, axis: &Vector3<f64>, half_angle: f64, t: f64) -> Option<f64> {
        let mut best: Option<f64> = None;
        let mut consider = |d: Vector3<f64>| {
            if let Some(h) = self.cast(o, &d, t) {
                best = Some(best.map_or(h.range, |b: f64| b.min(h.range)));
            }
        };
        consider(*axis);
        // The perpendicular to the horizontal planes, if inside the cone.
        let down = Vector3::z();
        if axis.dot(&down) >= half_angle.cos() {
            consider(down);
        }
        // Two rings of rays across the cone.
        let u = axis.cross(&Vector3::x()).try_normalize(1e-9).unwrap_or_else(|| axis.cross(&Vector3::y()).normalize());
        let v = axis.cross(&u);
        for ring in [0.5, 1.0] {
            let a = half_angle * ring;
            for k in 0..12 {
                let phi = k as f64 * std::f64::consts::PI / 6.0;
                let d = (axis * a.cos() + (u * phi.cos() + v * phi.sin()) * a.sin()).normalize();
                consider(d);
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slabs_occlude_the_ground_and_move() {
        let scene = Scene {
            ground: Texture::procedural(64, 0.01, 1),
            slabs: vec![Slab {
                height: 1.0,
                rect: [0.0, 0.0, 1.0, 1.0],
                velocity: [1.0, 0.0],
                tex_offset: [0.0; 2],
                gain: 1.0,
            }],
        };
        let o = Vector3::new(0.5, 0.5, -3.0);
        let down = Vector3::z();
        let h = scene.cast(&o, &down, 0.0).unwrap();
        assert_eq!(h.slab, Some(0));
        assert!((h.range - 2.0).abs() < 1e-12);
        // Two seconds later the slab has moved 2 m north: the ground shows.
        let h = scene.cast(&o, &down, 2.0).unwrap();
        assert_eq!(h.slab, None);
        assert!((h.range - 3.0).abs() < 1e-12);
    }

    #[test]
    fn cone_finds_the_nearest_echo() {
        let scene = Scene {
            ground: Texture::procedural(64, 0.01, 1),
            slabs: vec![Slab {
                height: 1.0,
                rect: [0.3, -1.0, 1.0, 1.0],
                velocity: [0.0; 2],
                tex_offset: [0.0; 2],
                gain: 1.0,
            }],
        };
        let o = Vector3::new(0.0, 0.0, -2.0);
        // Axis misses the slab (at north 0), a 15-degree cone reaches it (tan 15 * 1 m = 0.27 m < 0.3: no).
        assert!((scene.nearest_echo(&o, &Vector3::z(), 0.26, 0.0).unwrap() - 2.0).abs() < 1e-9);
        // A 20-degree cone reaches the roof 1 m below.
        let r = scene.nearest_echo(&o, &Vector3::z(), 0.35, 0.0).unwrap();
        assert!(r < 1.2 && r > 1.0, "{r}");
    }
}
