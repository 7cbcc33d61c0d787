//! Ray casting by hand: ray / primitive intersections (boxes, cylinders, spheres and cones as
//! convex solids, the table and wall planes), shading (Lambert + Blinn-Phong from the lights,
//! shadows, one reflection bounce for metal, refraction through glass with Fresnel), and the
//! per-pixel quantities the sensor model needs.

use glam::Vec3;

use super::rng::{fbm, value_noise};
use super::scene::{Material, Object, Scene, Shape};

const EPS: f32 = 1e-4;
/// Ray-tracing depth: primary = 0; bounces beyond this shade every object as diffuse.
const MAX_BOUNCE: u32 = 2;

/// What a ray hit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Surface {
    Table,
    Wall,
    Object(usize),
}

#[derive(Debug, Clone, Copy)]
pub struct Hit {
    pub t: f32,
    pub point: Vec3,
    /// Outward unit normal.
    pub normal: Vec3,
    pub surface: Surface,
}

/// Entry and exit of a ray through a convex solid: parameters and outward normals.
#[derive(Debug, Clone, Copy)]
struct Span {
    t0: f32,
    n0: Vec3,
    t1: f32,
    n1: Vec3,
}

impl Span {
    const ALL: Span = Span {
        t0: f32::NEG_INFINITY,
        n0: Vec3::ZERO,
        t1: f32::INFINITY,
        n1: Vec3::ZERO,
    };

    fn and(self, o: Span) -> Option<Span> {
        let (t0, n0) = if o.t0 > self.t0 {
            (o.t0, o.n0)
        } else {
            (self.t0, self.n0)
        };
        let (t1, n1) = if o.t1 < self.t1 {
            (o.t1, o.n1)
        } else {
            (self.t1, self.n1)
        };
        (t0 <= t1).then_some(Span { t0, n0, t1, n1 })
    }
}

/// `lo <= o + t d <= hi` along one axis with unit `axis`.
fn slab(o: f32, d: f32, lo: f32, hi: f32, axis: Vec3) -> Option<Span> {
    if d.abs() < 1e-12 {
        return (lo <= o && o <= hi).then_some(Span::ALL);
    }
    let (ta, tb) = ((lo - o) / d, (hi - o) / d);
    Some(if d > 0.0 {
        Span {
            t0: ta,
            n0: -axis,
            t1: tb,
            n1: axis,
        }
    } else {
        Span {
            t0: tb,
            n0: axis,
            t1: ta,
            n1: -axis,
        }
    })
}

/// Where `a t^2 + b t + c <= 0` (the inside of a quadric), clipped to `clip`; the quadric's
/// inside within `clip` must be convex. `grad` gives the outward normal at a parameter.
fn quadric(a: f32, b: f32, c: f32, clip: Span, grad: impl Fn(f32) -> Vec3) -> Option<Span> {
    let with_normals = |t0: f32, t1: f32| -> Option<Span> {
        let s = Span {
            t0,
            n0: if t0.is_finite() { grad(t0) } else { Vec3::ZERO },
            t1,
            n1: if t1.is_finite() { grad(t1) } else { Vec3::ZERO },
        };
        clip.and(s)
    };
    if a.abs() < 1e-12 {
        if b.abs() < 1e-12 {
            return (c <= 0.0).then_some(clip);
        }
        let r = -c / b;
        return if b > 0.0 {
            with_normals(f32::NEG_INFINITY, r)
        } else {
            with_normals(r, f32::INFINITY)
        };
    }
    let disc = b * b - 4.0 * a * c;
    if disc < 0.0 {
        return (a < 0.0).then_some(clip);
    }
    let q = disc.sqrt();
    let (mut r1, mut r2) = ((-b - q) / (2.0 * a), (-b + q) / (2.0 * a));
    if r1 > r2 {
        std::mem::swap(&mut r1, &mut r2);
    }
    if a > 0.0 {
        with_normals(r1, r2)
    } else {
        // Two half-lines; within the clip only one is part of the convex solid.
        with_normals(f32::NEG_INFINITY, r1).or_else(|| with_normals(r2, f32::INFINITY))
    }
}

/// The span of a ray through an object, in world coordinates.
fn object_span(o: &Object, ro: Vec3, rd: Vec3) -> Option<Span> {
    let (s, c) = o.yaw.sin_cos();
    // World -> object frame: translate to the footprint centre, rotate by -yaw.
    let to_local = |v: Vec3| Vec3::new(c * v.x + s * v.y, -s * v.x + c * v.y, v.z);
    let to_world = |v: Vec3| Vec3::new(c * v.x - s * v.y, s * v.x + c * v.y, v.z);
    let p = to_local(ro - o.base);
    let d = to_local(rd);
    let half = o.size * 0.5;
    let at = |t: f32| p + d * t;
    let span = match o.shape {
        Shape::Box => slab(p.x, d.x, -half.x, half.x, Vec3::X)?
            .and(slab(p.y, d.y, -half.y, half.y, Vec3::Y)?)?
            .and(slab(p.z, d.z, 0.0, o.size.z, Vec3::Z)?)?,
        Shape::Sphere => {
            let r = half.x;
            let q = p - Vec3::Z * r;
            quadric(d.dot(d), 2.0 * q.dot(d), q.dot(q) - r * r, Span::ALL, |t| {
                (at(t) - Vec3::Z * r).normalize_or(Vec3::Z)
            })?
        }
        Shape::Cylinder => {
            let r = half.x;
            let clip = slab(p.z, d.z, 0.0, o.size.z, Vec3::Z)?;
            quadric(
                d.x * d.x + d.y * d.y,
                2.0 * (p.x * d.x + p.y * d.y),
                p.x * p.x + p.y * p.y - r * r,
                clip,
                |t| {
                    let q = at(t);
                    Vec3::new(q.x, q.y, 0.0).normalize_or(Vec3::X)
                },
            )?
        }
        Shape::Cone => {
            let (r, h) = (half.x, o.size.z);
            let k2 = (r / h) * (r / h);
            let clip = slab(p.z, d.z, 0.0, h, Vec3::Z)?;
            let hz = h - p.z;
            quadric(
                d.x * d.x + d.y * d.y - k2 * d.z * d.z,
                2.0 * (p.x * d.x + p.y * d.y + k2 * hz * d.z),
                p.x * p.x + p.y * p.y - k2 * hz * hz,
                clip,
                |t| {
                    let q = at(t);
                    Vec3::new(q.x, q.y, k2 * (h - q.z)).normalize_or(Vec3::Z)
                },
            )?
        }
    };
    Some(Span {
        n0: to_world(span.n0),
        n1: to_world(span.n1),
        ..span
    })
}

/// Nearest intersection of a ray with an object beyond `EPS`: its entry, or its exit for a
/// ray that starts inside.
fn object_hit(o: &Object, ro: Vec3, rd: Vec3) -> Option<(f32, Vec3)> {
    let s = object_span(o, ro, rd)?;
    if s.t0 > EPS {
        Some((s.t0, s.n0))
    } else if s.t1 > EPS {
        Some((s.t1, s.n1))
    } else {
        None
    }
}

fn reflect(d: Vec3, n: Vec3) -> Vec3 {
    d - n * (2.0 * d.dot(n))
}

/// Refraction of unit `d` at unit normal `n` (facing against `d`), `eta` = n1 / n2.
fn refract(d: Vec3, n: Vec3, eta: f32) -> Option<Vec3> {
    let cos_i = -d.dot(n);
    let k = 1.0 - eta * eta * (1.0 - cos_i * cos_i);
    (k >= 0.0).then(|| (d * eta + n * (eta * cos_i - k.sqrt())).normalize())
}

fn schlick(f0: Vec3, cos: f32) -> Vec3 {
    f0 + (Vec3::ONE - f0) * (1.0 - cos.clamp(0.0, 1.0)).powi(5)
}

/// Per-pixel outputs of the renderer.
pub struct Rendered {
    /// Linear RGB.
    pub colour: Vec<Vec3>,
    /// True first-surface depth, metres (NaN where nothing was hit).
    pub gt_m: Vec<f32>,
    pub class: Vec<u8>,
    /// What an ideal active-stereo sensor would measure before noise and edge effects
    /// (see-through depth on glass, reflected path length or holes on metal), NaN = hole.
    pub sensor_m: Vec<f32>,
}

impl Scene {
    /// Nearest hit of a ray (unit or not: `t` is in units of `rd`), skipping the objects whose
    /// bit is set in `skip`.
    pub fn trace(&self, ro: Vec3, rd: Vec3, skip: u64) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let mut consider = |t: f32, n: Vec3, surface: Surface| {
            if t > EPS && best.is_none_or(|b| t < b.t) {
                best = Some(Hit {
                    t,
                    point: ro + rd * t,
                    normal: n,
                    surface,
                });
            }
        };
        if rd.z < -1e-9 {
            consider(-ro.z / rd.z, Vec3::Z, Surface::Table);
        }
        let cam = &self.camera;
        let toward = rd.dot(cam.heading);
        if toward > 1e-9 {
            let wall = cam.position.dot(cam.heading) + self.wall_distance;
            consider(
                (wall - ro.dot(cam.heading)) / toward,
                -cam.heading,
                Surface::Wall,
            );
        }
        for (i, o) in self.objects.iter().enumerate() {
            if skip & (1 << i) != 0 {
                continue;
            }
            if let Some((t, n)) = object_hit(o, ro, rd) {
                consider(t, n, Surface::Object(i));
            }
        }
        best
    }

    /// Light reaching `p` from light `l`: 1 = lit, 0 = in shadow (glass lets some through).
    fn shadow(&self, p: Vec3, to_light: Vec3, dist: f32) -> f32 {
        let mut f = 1.0;
        for o in &self.objects {
            if let Some((t, _)) = object_hit(o, p, to_light) {
                if t < dist {
                    f *= match o.material {
                        Material::Transparent => 0.7,
                        _ => 0.0,
                    };
                    if f == 0.0 {
                        break;
                    }
                }
            }
        }
        f
    }

    /// Lambert + Blinn-Phong from every light, with shadows, plus ambient.
    fn direct(&self, p: Vec3, n: Vec3, view: Vec3, albedo: Vec3, spec: f32, shin: f32) -> Vec3 {
        let mut c = albedo * self.ambient;
        for l in &self.lights {
            let to = l.position - p;
            let dist = to.length();
            let ld = to / dist;
            let ndl = n.dot(ld);
            if ndl <= 0.0 {
                continue;
            }
            let s = self.shadow(p + n * 1e-3, ld, dist);
            if s == 0.0 {
                continue;
            }
            let h = (ld + view).normalize_or(n);
            let highlight = spec * n.dot(h).max(0.0).powf(shin);
            c += (albedo * ndl + Vec3::splat(highlight)) * l.colour * s;
        }
        c
    }

    /// Blinn highlights alone (glass and metal), unshadowed.
    fn highlights(&self, n: Vec3, view: Vec3, shin: f32) -> Vec3 {
        self.lights.iter().fold(Vec3::ZERO, |acc, l| {
            let ld = (l.position - self.camera.position).normalize();
            let h = (ld + view).normalize_or(n);
            acc + l.colour * n.dot(h).max(0.0).powf(shin)
        })
    }

    /// The room around the table, for rays that leave the scene (what metal and glass show
    /// above the table): floor below the horizon, panelled walls, a ceiling with lamps.
    fn environment(&self, rd: Vec3) -> Vec3 {
        let d = rd.normalize();
        let az = d.y.atan2(d.x) / std::f32::consts::TAU + 0.5;
        if d.z < -0.05 {
            return Vec3::new(0.25, 0.2, 0.16)
                * (0.8 + 0.4 * value_noise(az * 40.0, d.z * 20.0, self.salt ^ 0xE1));
        }
        if d.z > 0.55 {
            // Ceiling: a grid of bright lamp panels.
            let (u, v) = (d.x / d.z * 2.0, d.y / d.z * 2.0);
            let lamp = (u.fract().abs() - 0.5).abs() < 0.2 && (v.fract().abs() - 0.5).abs() < 0.12;
            return if lamp {
                Vec3::splat(2.5)
            } else {
                Vec3::splat(0.75)
            };
        }
        // Walls: panels of two colours with dark seams, a window band.
        let panel = (az * 12.0).floor() as i64;
        let seam = (az * 12.0).fract() < 0.04;
        let a = Vec3::new(0.7, 0.62, 0.5);
        let b = Vec3::new(0.35, 0.45, 0.6);
        let mut c = if panel.rem_euclid(3) == 0 { b } else { a };
        if seam {
            c *= 0.3;
        }
        if d.z > 0.15 && d.z < 0.4 && panel.rem_euclid(5) == 1 {
            c = Vec3::new(1.6, 1.7, 1.9);
        }
        c * (0.85 + 0.3 * value_noise(az * 80.0, d.z * 30.0, self.salt ^ 0xE2))
    }

    fn object_albedo(&self, o: &Object, p: Vec3) -> Vec3 {
        if o.stripes > 0.0 {
            let band = ((p.z - o.base.z) * o.stripes).floor() as i64;
            if band.rem_euclid(2) == 1 {
                return o.colour * 0.55;
            }
        }
        o.colour
    }

    /// Colour seen along a ray.
    fn radiance(&self, ro: Vec3, rd: Vec3, bounce: u32, skip: u64) -> Vec3 {
        match self.trace(ro, rd, skip) {
            Some(hit) => self.shade(&hit, rd, bounce, skip),
            None => self.environment(rd),
        }
    }

    /// Colour of a hit seen along unit `rd`.
    fn shade(&self, hit: &Hit, rd: Vec3, bounce: u32, skip: u64) -> Vec3 {
        let view = -rd;
        let (p, n) = (hit.point, hit.normal);
        match hit.surface {
            Surface::Table => self.direct(p, n, view, self.table_albedo(p), 0.25, 40.0),
            Surface::Wall => self.direct(p, n, view, self.wall_albedo(p), 0.05, 10.0),
            Surface::Object(i) => {
                let o = &self.objects[i];
                match (o.material, bounce >= MAX_BOUNCE) {
                    (Material::Diffuse, _) => {
                        self.direct(p, n, view, self.object_albedo(o, p), 0.35, 30.0)
                    }
                    (_, true) => self.direct(p, n, view, o.colour * 0.6, 0.8, 60.0),
                    (Material::Specular, false) => self.shade_metal(o, p, n, rd, bounce, skip),
                    (Material::Transparent, false) => {
                        self.shade_glass(i, o, p, n, rd, bounce, skip)
                    }
                }
            }
        }
    }

    fn shade_metal(&self, o: &Object, p: Vec3, n: Vec3, rd: Vec3, bounce: u32, skip: u64) -> Vec3 {
        // A faint brushed ripple keeps large flat faces from being perfect mirrors.
        let ripple =
            (value_noise(p.x * 300.0, p.y * 300.0 + p.z * 300.0, self.salt ^ 0xC1) - 0.5) * 0.03;
        let nr = (n + Vec3::new(ripple, -ripple, ripple)).normalize();
        let r = reflect(rd, nr);
        let f = schlick(o.colour, -rd.dot(nr));
        let env = self.radiance(p + n * 1e-3, r, bounce + 1, skip);
        f * env * 0.92 + o.colour * self.ambient * 0.15 + self.highlights(nr, -rd, 120.0) * 1.5
    }

    #[allow(clippy::too_many_arguments)]
    fn shade_glass(
        &self,
        i: usize,
        o: &Object,
        p: Vec3,
        n: Vec3,
        rd: Vec3,
        bounce: u32,
        skip: u64,
    ) -> Vec3 {
        let cos_i = (-rd.dot(n)).clamp(0.0, 1.0);
        let f0 = ((o.ior - 1.0) / (o.ior + 1.0)).powi(2);
        // Thin-walled look: a little stronger than pure dielectric Fresnel at the rims.
        let fr = (f0 + (1.0 - f0) * (1.0 - cos_i).powi(4)).min(1.0);
        let reflected = self.radiance(p + n * 1e-3, reflect(rd, n), bounce + 1, skip);
        // Refract in, find the exit, refract out (total internal reflection: straight on).
        let mut transmitted = self.environment(rd);
        if let Some(t_in) = refract(rd, n, 1.0 / o.ior) {
            let start = p - n * 1e-3;
            if let Some((t, n2)) = object_hit(o, start, t_in) {
                let exit = start + t_in * t;
                let out = refract(t_in, -n2, o.ior).unwrap_or(t_in);
                // Beer-Lambert absorption with the tint, per 8 cm of glass.
                let absorb = (Vec3::ONE - o.colour) * (t / 0.08);
                let trans = Vec3::new((-absorb.x).exp(), (-absorb.y).exp(), (-absorb.z).exp());
                let behind = self.radiance(exit + n2 * 1e-3, out, bounce + 1, skip | (1 << i));
                transmitted = behind * trans;
            }
        }
        Vec3::splat(fr) * reflected
            + transmitted * (1.0 - fr)
            + Vec3::splat(0.04)
            + self.highlights(n, -rd, 200.0) * 1.2
    }

    /// Renders the frame: colour, GT depth, class map and the ideal sensor depth.
    pub fn render(&self) -> Rendered {
        let (w, h) = (self.width, self.height);
        let mut out = Rendered {
            colour: Vec::with_capacity(w * h),
            gt_m: Vec::with_capacity(w * h),
            class: Vec::with_capacity(w * h),
            sensor_m: Vec::with_capacity(w * h),
        };
        let cam = &self.camera;
        let transparent: u64 = self
            .objects
            .iter()
            .enumerate()
            .filter(|(_, o)| o.material == Material::Transparent)
            .fold(0, |m, (i, _)| m | (1 << i));
        for v in 0..h {
            for u in 0..w {
                let ray = cam.ray(&self.intrinsics, u as f32, v as f32);
                // `ray` has depth component 1: its parameter is the depth.
                let rd = ray.normalize();
                let per_unit = ray.length();
                let Some(hit) = self.trace(cam.position, ray, 0) else {
                    out.colour.push(self.environment(rd));
                    out.gt_m.push(f32::NAN);
                    out.class.push(0);
                    out.sensor_m.push(f32::NAN);
                    continue;
                };
                let depth = hit.t;
                out.gt_m.push(depth);
                out.colour.push(self.shade(&hit, rd, 0, 0));
                let (class, sensor) = match hit.surface {
                    Surface::Table | Surface::Wall => (0, depth),
                    Surface::Object(i) => {
                        let o = &self.objects[i];
                        let field = fbm(u as f32 / 9.0, v as f32 / 9.0, self.salt ^ (i as u64 + 1));
                        let sensor = match o.material {
                            Material::Diffuse => depth,
                            Material::Transparent => {
                                let grazing = -rd.dot(hit.normal) < 0.3;
                                if grazing || field < o.hole_fraction {
                                    f32::NAN
                                } else {
                                    // The projector pattern lands on what lies behind.
                                    self.trace(cam.position, ray, transparent)
                                        .map_or(f32::NAN, |b| b.t)
                                }
                            }
                            Material::Specular => {
                                let glint = self.highlights(hit.normal, -rd, 60.0).max_element();
                                if field < o.hole_fraction || glint > 0.4 {
                                    f32::NAN
                                } else if field < o.hole_fraction + 0.22 {
                                    // The pattern is seen in the mirror: the reflected path.
                                    let r = reflect(rd, hit.normal);
                                    self.trace(hit.point + hit.normal * 1e-3, r, 0)
                                        .map_or(f32::NAN, |b| depth + b.t / per_unit)
                                } else {
                                    depth
                                }
                            }
                        };
                        (o.material.class_id(), sensor)
                    }
                };
                out.class.push(class);
                out.sensor_m.push(sensor);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::scene::Material;

    fn obj(shape: Shape, size: Vec3) -> Object {
        Object {
            shape,
            material: Material::Diffuse,
            base: Vec3::new(1.0, 0.0, 0.0),
            size,
            yaw: 0.3,
            colour: Vec3::ONE,
            ior: 1.0,
            stripes: 0.0,
            hole_fraction: 0.0,
        }
    }

    #[test]
    fn primitives_are_hit_where_expected() {
        // A ray straight down onto each object's axis hits its top.
        let down = Vec3::new(0.0, 0.0, -1.0);
        let from = Vec3::new(1.0, 0.0, 1.0);
        for (shape, top) in [
            (Shape::Box, 0.1),
            (Shape::Cylinder, 0.1),
            (Shape::Sphere, 0.08),
            (Shape::Cone, 0.1),
        ] {
            let o = obj(
                shape,
                Vec3::new(0.08, 0.06, if shape == Shape::Sphere { 0.08 } else { 0.1 }),
            );
            let (t, n) = object_hit(&o, from, down).unwrap();
            assert!((t - (1.0 - top)).abs() < 1e-4, "{shape:?}: t {t}");
            assert!(n.dot(Vec3::Z) > 0.99, "{shape:?}: normal {n}");
        }
        // Horizontally through the cylinder's middle: enters at x = 0.96 facing -x, leaves
        // from inside at x = 1.04.
        let o = obj(Shape::Cylinder, Vec3::new(0.08, 0.08, 0.1));
        let (t, n) = object_hit(&o, Vec3::new(0.0, 0.0, 0.05), Vec3::X).unwrap();
        assert!((t - 0.96).abs() < 1e-4 && n.x < -0.99, "{t} {n}");
        let (t, n) = object_hit(&o, Vec3::new(1.0, 0.0, 0.05), Vec3::X).unwrap();
        assert!((t - 0.04).abs() < 1e-4 && n.x > 0.99, "{t} {n}");
        // The cone narrows: at half height its radius is half the base radius.
        let o = obj(Shape::Cone, Vec3::new(0.08, 0.08, 0.1));
        let (t, n) = object_hit(&o, Vec3::new(0.0, 0.0, 0.05), Vec3::X).unwrap();
        assert!((t - 0.98).abs() < 1e-4 && n.x < 0.0 && n.z > 0.0, "{t} {n}");
        // Above the apex: a miss (the quadric's other nappe does not count).
        assert!(object_hit(&o, Vec3::new(0.0, 0.0, 0.15), Vec3::X).is_none());
        // Beside the sphere: a miss.
        let o = obj(Shape::Sphere, Vec3::splat(0.08));
        assert!(object_hit(&o, Vec3::new(0.0, 0.2, 0.04), Vec3::X).is_none());
    }

    #[test]
    fn refraction_obeys_snell() {
        let d = Vec3::new(1.0, 0.0, -1.0).normalize();
        let t = refract(d, Vec3::Z, 1.0 / 1.5).unwrap();
        let sin_t = t.x;
        assert!((sin_t - (45f32.to_radians().sin() / 1.5)).abs() < 1e-5);
        // Total internal reflection from inside at a grazing angle.
        assert!(refract(Vec3::new(1.0, 0.0, -0.2).normalize(), Vec3::Z, 1.5).is_none());
    }
}
