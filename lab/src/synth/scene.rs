//! A random tabletop scene from one frame's random stream: camera pose, a textured table and
//! back wall, 1 to 6 objects (boxes, cylinders, spheres, cones) standing on the table, each
//! diffuse, transparent or specular, and one or two lights.
//!
//! World frame: metres, z up, the table is the plane z = 0. The back wall is a vertical plane
//! facing the camera, placed so that no visible point is deeper than [`MAX_SCENE_DEPTH_M`].

use glam::Vec3;
use serde::Serialize;

use super::rng::{fbm, value_noise, Rng};
use crate::data::Intrinsics;

/// No visible surface is deeper than this (the dataset range ends at 1.5 m).
pub const MAX_SCENE_DEPTH_M: f32 = 1.45;
/// Objects are placed so that their nearest point stays deeper than this (range starts at 0.3 m).
const MIN_OBJECT_DEPTH_M: f32 = 0.33;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Shape {
    Box,
    Cylinder,
    Sphere,
    Cone,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Material {
    Diffuse,
    Transparent,
    Specular,
}

impl Material {
    /// Class id in [`crate::data::CLASS_NAMES`].
    pub fn class_id(self) -> u8 {
        match self {
            Material::Diffuse => 1,
            Material::Transparent => 2,
            Material::Specular => 3,
        }
    }
}

/// One object standing on the table.
#[derive(Debug, Clone)]
pub struct Object {
    pub shape: Shape,
    pub material: Material,
    /// Centre of the footprint, on the table (z = 0).
    pub base: Vec3,
    /// Full extents in the object's frame: x, y (footprint) and z (height).
    pub size: Vec3,
    /// Rotation about the world z axis, radians.
    pub yaw: f32,
    /// Albedo (diffuse), tint (transparent: transmitted colour; specular: metal reflectance).
    pub colour: Vec3,
    /// Index of refraction (transparent objects).
    pub ior: f32,
    /// Diffuse objects: stripe pattern frequency (0 = plain).
    pub stripes: f32,
    /// Fraction of the object the simulated sensor loses (holes).
    pub hole_fraction: f32,
}

impl Object {
    /// Centre of the bounding box.
    pub fn centre(&self) -> Vec3 {
        self.base + Vec3::Z * (0.5 * self.size.z)
    }
    /// Radius of the footprint's bounding circle.
    pub fn footprint_radius(&self) -> f32 {
        match self.shape {
            Shape::Box => 0.5 * (self.size.x.hypot(self.size.y)),
            _ => 0.5 * self.size.x,
        }
    }
}

/// Pinhole camera: x right, y down, z forward (the image axes).
#[derive(Debug, Clone)]
pub struct Camera {
    pub position: Vec3,
    pub right: Vec3,
    pub down: Vec3,
    pub forward: Vec3,
    /// Horizontal viewing direction (unit, z = 0).
    pub heading: Vec3,
    pub look_at: Vec3,
    pub yaw: f32,
    pub pitch: f32,
    pub distance: f32,
}

impl Camera {
    /// Ray direction through pixel (u, v), scaled so that its depth component is 1.
    pub fn ray(&self, k: &Intrinsics, u: f32, v: f32) -> Vec3 {
        self.forward + self.right * ((u - k.cx) / k.fx) + self.down * ((v - k.cy) / k.fy)
    }
    /// Depth (distance along the optical axis) of a world point.
    pub fn depth(&self, p: Vec3) -> f32 {
        (p - self.position).dot(self.forward)
    }
}

#[derive(Debug, Clone)]
pub struct Light {
    pub position: Vec3,
    /// Linear RGB intensity.
    pub colour: Vec3,
}

#[derive(Debug, Clone)]
pub enum TableTexture {
    Wood {
        light: Vec3,
        dark: Vec3,
        rings_per_m: f32,
        angle: f32,
    },
    Checker {
        a: Vec3,
        b: Vec3,
        cell_m: f32,
    },
    Speckle {
        a: Vec3,
        b: Vec3,
        scale_per_m: f32,
    },
}

impl TableTexture {
    pub fn name(&self) -> &'static str {
        match self {
            TableTexture::Wood { .. } => "wood",
            TableTexture::Checker { .. } => "checker",
            TableTexture::Speckle { .. } => "speckle",
        }
    }
}

#[derive(Debug, Clone)]
pub enum WallTexture {
    Plaster {
        colour: Vec3,
    },
    Stripes {
        a: Vec3,
        b: Vec3,
        width_m: f32,
    },
    Tiles {
        tile: Vec3,
        grout: Vec3,
        size_m: f32,
    },
}

impl WallTexture {
    pub fn name(&self) -> &'static str {
        match self {
            WallTexture::Plaster { .. } => "plaster",
            WallTexture::Stripes { .. } => "stripes",
            WallTexture::Tiles { .. } => "tiles",
        }
    }
}

#[derive(Debug, Clone)]
pub struct Scene {
    pub width: usize,
    pub height: usize,
    pub intrinsics: Intrinsics,
    pub camera: Camera,
    /// Horizontal distance from the camera to the back wall, along the camera's heading.
    pub wall_distance: f32,
    pub table: TableTexture,
    pub wall: WallTexture,
    pub objects: Vec<Object>,
    pub lights: Vec<Light>,
    pub ambient: Vec3,
    /// Salt of this frame's noise fields (textures, sensor).
    pub salt: u64,
}

/// A colour from hue (0..1), saturation and value.
fn hsv(h: f32, s: f32, v: f32) -> Vec3 {
    let h6 = (h.fract() * 6.0).max(0.0);
    let c = v * s;
    let x = c * (1.0 - ((h6 % 2.0) - 1.0).abs());
    let (r, g, b) = match h6 as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    Vec3::new(r + m, g + m, b + m)
}

fn random_colour(rng: &mut Rng, s: (f32, f32), v: (f32, f32)) -> Vec3 {
    let h = rng.f32();
    let s = rng.range(s.0, s.1);
    let v = rng.range(v.0, v.1);
    hsv(h, s, v)
}

impl Scene {
    /// The scene of one frame; `rng` is that frame's stream.
    pub fn random(rng: &mut Rng, width: usize, height: usize, intrinsics: Intrinsics) -> Scene {
        let salt = rng.next_u64();
        // Camera: distance to the look-at point on the table, pitch below horizontal, yaw.
        let distance = rng.range(0.55, 0.95);
        let pitch = rng.range(35.0f32, 70.0).to_radians();
        let yaw = rng.range(0.0, std::f32::consts::TAU);
        let look_at = Vec3::new(rng.range(-0.1, 0.1), rng.range(-0.1, 0.1), 0.0);
        let heading = Vec3::new(yaw.cos(), yaw.sin(), 0.0);
        let forward = heading * pitch.cos() - Vec3::Z * pitch.sin();
        let right = forward.cross(Vec3::Z).normalize();
        let down = forward.cross(right);
        let camera = Camera {
            position: look_at - forward * distance,
            right,
            down,
            forward,
            heading,
            look_at,
            yaw,
            pitch,
            distance,
        };
        // The deepest visible point is where the table meets the wall: its depth is
        // D cos(pitch) + h sin(pitch) for wall distance D and camera height h.
        let cam_h = camera.position.z;
        let d_max = (MAX_SCENE_DEPTH_M - cam_h * pitch.sin()) / pitch.cos();
        let look_d = distance * pitch.cos();
        let wall_distance = (look_d + rng.range(0.3, 0.7)).min(d_max);

        let table = match rng.int(0, 2) {
            0 => {
                let base = hsv(
                    rng.range(0.05, 0.11),
                    rng.range(0.4, 0.75),
                    rng.range(0.45, 0.8),
                );
                TableTexture::Wood {
                    light: base,
                    dark: base * rng.range(0.45, 0.7),
                    rings_per_m: rng.range(40.0, 110.0),
                    angle: rng.range(0.0, std::f32::consts::PI),
                }
            }
            1 => TableTexture::Checker {
                a: random_colour(rng, (0.1, 0.6), (0.5, 0.9)),
                b: random_colour(rng, (0.1, 0.6), (0.15, 0.45)),
                cell_m: rng.range(0.03, 0.08),
            },
            _ => TableTexture::Speckle {
                a: random_colour(rng, (0.0, 0.5), (0.4, 0.85)),
                b: random_colour(rng, (0.0, 0.5), (0.1, 0.5)),
                scale_per_m: rng.range(20.0, 60.0),
            },
        };
        let wall = match rng.int(0, 2) {
            0 => WallTexture::Plaster {
                colour: random_colour(rng, (0.0, 0.3), (0.55, 0.9)),
            },
            1 => WallTexture::Stripes {
                a: random_colour(rng, (0.1, 0.6), (0.5, 0.9)),
                b: random_colour(rng, (0.1, 0.6), (0.3, 0.7)),
                width_m: rng.range(0.02, 0.08),
            },
            _ => WallTexture::Tiles {
                tile: random_colour(rng, (0.0, 0.4), (0.6, 0.95)),
                grout: Vec3::splat(rng.range(0.2, 0.5)),
                size_m: rng.range(0.05, 0.15),
            },
        };

        let lights = (0..rng.int(1, 2))
            .map(|i| {
                let side = rng.range(-0.6, 0.6);
                let along = rng.range(-0.4, (wall_distance - look_d - 0.1).max(-0.3));
                let position =
                    look_at + right * side + heading * along + Vec3::Z * rng.range(0.7, 1.5);
                let strength = if i == 0 {
                    rng.range(0.75, 1.0)
                } else {
                    rng.range(0.3, 0.55)
                };
                let warm = rng.range(-0.08, 0.08);
                Light {
                    position,
                    colour: Vec3::new(1.0 + warm, 1.0, 1.0 - warm) * strength,
                }
            })
            .collect();

        let mut scene = Scene {
            width,
            height,
            intrinsics,
            camera,
            wall_distance,
            table,
            wall,
            objects: Vec::new(),
            lights,
            ambient: Vec3::splat(rng.range(0.18, 0.3)),
            salt,
        };
        let wanted = rng.int(1, 6) as usize;
        for _ in 0..wanted {
            let o = scene.random_object(rng);
            if let Some(o) = scene.place(rng, o) {
                scene.objects.push(o);
            }
        }
        if scene.objects.is_empty() {
            // The look-at point is always visible and free.
            let mut o = scene.random_object(rng);
            o.base = scene.camera.look_at;
            scene.objects.push(o);
        }
        if scene
            .objects
            .iter()
            .all(|o| o.material == Material::Diffuse)
        {
            let i = rng.int(0, scene.objects.len() as u32 - 1) as usize;
            let m = if rng.chance(0.5) {
                Material::Transparent
            } else {
                Material::Specular
            };
            let fresh = scene.object_with_material(rng, scene.objects[i].shape, m);
            let o = &mut scene.objects[i];
            (o.material, o.colour, o.ior) = (fresh.material, fresh.colour, fresh.ior);
            o.hole_fraction = fresh.hole_fraction;
        }
        scene
    }

    fn random_object(&self, rng: &mut Rng) -> Object {
        let shape = match rng.int(0, 3) {
            0 => Shape::Box,
            1 => Shape::Cylinder,
            2 => Shape::Sphere,
            _ => Shape::Cone,
        };
        let material = match rng.int(0, 2) {
            0 => Material::Diffuse,
            1 => Material::Transparent,
            _ => Material::Specular,
        };
        self.object_with_material(rng, shape, material)
    }

    fn object_with_material(&self, rng: &mut Rng, shape: Shape, material: Material) -> Object {
        let size = match shape {
            Shape::Box => Vec3::new(
                rng.range(0.03, 0.12),
                rng.range(0.03, 0.12),
                rng.range(0.03, 0.15),
            ),
            Shape::Cylinder => {
                let d = rng.range(0.03, 0.1);
                Vec3::new(d, d, rng.range(0.05, 0.15))
            }
            Shape::Sphere => Vec3::splat(rng.range(0.04, 0.11)),
            Shape::Cone => {
                let d = rng.range(0.04, 0.11);
                Vec3::new(d, d, rng.range(0.05, 0.15))
            }
        };
        let (colour, ior, hole_fraction) = match material {
            Material::Diffuse => (random_colour(rng, (0.3, 0.9), (0.3, 0.9)), 1.0, 0.0),
            // Glass / clear plastic: a faint tint.
            Material::Transparent => (
                Vec3::ONE.lerp(random_colour(rng, (0.2, 0.6), (0.8, 1.0)), 0.45),
                rng.range(1.3, 1.52),
                rng.range(0.1, 0.45),
            ),
            // Metals: silver, gold, copper, or a coloured anodised look.
            Material::Specular => {
                let c = match rng.int(0, 3) {
                    0 => Vec3::new(0.92, 0.92, 0.94),
                    1 => Vec3::new(1.0, 0.78, 0.34),
                    2 => Vec3::new(0.96, 0.64, 0.54),
                    _ => Vec3::ONE.lerp(random_colour(rng, (0.5, 0.9), (0.7, 1.0)), 0.6),
                };
                (c * rng.range(0.85, 1.0), 1.0, rng.range(0.3, 0.55))
            }
        };
        Object {
            shape,
            material,
            base: Vec3::ZERO,
            size,
            yaw: rng.range(0.0, std::f32::consts::TAU),
            colour,
            ior,
            stripes: if rng.chance(0.4) {
                rng.range(30.0, 90.0)
            } else {
                0.0
            },
            hole_fraction,
        }
    }

    /// Puts `o` on the table at a random visible spot clear of the other objects and the wall.
    fn place(&self, rng: &mut Rng, mut o: Object) -> Option<Object> {
        let (w, h) = (self.width as f32, self.height as f32);
        let cam = &self.camera;
        let r = o.footprint_radius();
        for _ in 0..40 {
            let u = rng.range(0.15 * w, 0.85 * w);
            let v = rng.range(0.35 * h, 0.9 * h);
            let d = cam.ray(&self.intrinsics, u, v);
            if d.z >= -1e-3 {
                continue;
            }
            let p = cam.position + d * (-cam.position.z / d.z);
            let along = (p - cam.position).dot(cam.heading);
            if along + r > self.wall_distance - 0.03 {
                continue;
            }
            if self
                .objects
                .iter()
                .any(|q| q.base.distance(p) < q.footprint_radius() + r + 0.01)
            {
                continue;
            }
            // Nearest point (roughly): the top, towards the camera.
            let top = p + Vec3::Z * o.size.z - cam.heading * r;
            if cam.depth(top) < MIN_OBJECT_DEPTH_M || cam.depth(p) > MAX_SCENE_DEPTH_M - 0.1 {
                continue;
            }
            o.base = p;
            return Some(o);
        }
        None
    }

    /// Table albedo at a point of the plane z = 0.
    pub fn table_albedo(&self, p: Vec3) -> Vec3 {
        match &self.table {
            TableTexture::Wood {
                light,
                dark,
                rings_per_m,
                angle,
            } => {
                let (s, c) = angle.sin_cos();
                let a = p.x * c + p.y * s;
                let b = -p.x * s + p.y * c;
                let warp = fbm(a * 4.0, b * 25.0, self.salt ^ 0xA1) * 3.0;
                let grain = ((a * rings_per_m + warp * 2.0) * std::f32::consts::TAU)
                    .sin()
                    .abs()
                    .powf(0.6);
                let fine = value_noise(a * 60.0, b * 600.0, self.salt ^ 0xA2);
                dark.lerp(*light, grain * 0.8 + 0.2 * fine)
            }
            TableTexture::Checker { a, b, cell_m } => {
                let i = (p.x / cell_m).floor() as i64 + (p.y / cell_m).floor() as i64;
                let base = if i.rem_euclid(2) == 0 { *a } else { *b };
                base * (0.9 + 0.2 * value_noise(p.x * 80.0, p.y * 80.0, self.salt ^ 0xA3))
            }
            TableTexture::Speckle { a, b, scale_per_m } => {
                let n = fbm(p.x * scale_per_m, p.y * scale_per_m, self.salt ^ 0xA4);
                let dots = value_noise(p.x * 300.0, p.y * 300.0, self.salt ^ 0xA5);
                b.lerp(*a, n) * (0.85 + 0.3 * dots)
            }
        }
    }

    /// Wall albedo at a point of the wall plane.
    pub fn wall_albedo(&self, p: Vec3) -> Vec3 {
        let s = p.dot(self.camera.right);
        let z = p.z;
        match &self.wall {
            WallTexture::Plaster { colour } => {
                *colour * (0.8 + 0.35 * fbm(s * 30.0, z * 30.0, self.salt ^ 0xB1))
            }
            WallTexture::Stripes { a, b, width_m } => {
                let i = (s / width_m).floor() as i64;
                let base = if i.rem_euclid(2) == 0 { *a } else { *b };
                base * (0.9 + 0.2 * value_noise(s * 50.0, z * 50.0, self.salt ^ 0xB2))
            }
            WallTexture::Tiles {
                tile,
                grout,
                size_m,
            } => {
                let (fs, fz) = ((s / size_m).fract().abs(), (z / size_m).fract().abs());
                let edge = 0.06;
                if fs < edge || fs > 1.0 - edge || fz < edge || fz > 1.0 - edge {
                    *grout
                } else {
                    let id = value_noise(
                        (s / size_m).floor() + 0.5,
                        (z / size_m).floor() + 0.5,
                        self.salt ^ 0xB3,
                    );
                    *tile * (0.85 + 0.25 * id)
                }
            }
        }
    }
}
