//! `NNNNNN_meta.json`: the generator's scene, written beside each frame.

use serde::Serialize;

use super::scene::{Material, Scene, Shape};

/// Round for readable, stable JSON.
fn r(x: f32) -> f64 {
    // `+ 0.0` turns -0.0 into 0.0.
    (f64::from(x) * 1e6).round() / 1e6 + 0.0
}

fn v3(v: glam::Vec3) -> [f64; 3] {
    [r(v.x), r(v.y), r(v.z)]
}

#[derive(Serialize)]
struct ObjectMeta {
    shape: Shape,
    material: Material,
    /// Centre of the bounding box, world metres.
    centre_m: [f64; 3],
    /// Full extents in the object's frame (x, y footprint, z height).
    size_m: [f64; 3],
    yaw_deg: f64,
    colour: [f64; 3],
    #[serde(skip_serializing_if = "Option::is_none")]
    ior: Option<f64>,
}

#[derive(Serialize)]
struct CameraMeta {
    position_m: [f64; 3],
    look_at_m: [f64; 3],
    distance_m: f64,
    yaw_deg: f64,
    pitch_deg: f64,
    /// Columns x (right), y (down), z (forward) of the camera-to-world rotation, as rows.
    rotation_camera_to_world: [[f64; 3]; 3],
}

#[derive(Serialize)]
struct LightMeta {
    position_m: [f64; 3],
    colour: [f64; 3],
}

#[derive(Serialize)]
struct FrameMeta {
    index: usize,
    objects: Vec<ObjectMeta>,
    camera: CameraMeta,
    lights: Vec<LightMeta>,
    wall_distance_m: f64,
    table_texture: &'static str,
    wall_texture: &'static str,
}

/// `NNNNNN_meta.json` of a frame.
pub fn frame_meta(index: usize, scene: &Scene) -> serde_json::Value {
    let c = &scene.camera;
    let meta = FrameMeta {
        index,
        objects: scene
            .objects
            .iter()
            .map(|o| ObjectMeta {
                shape: o.shape,
                material: o.material,
                centre_m: v3(o.centre()),
                size_m: v3(o.size),
                yaw_deg: r(o.yaw.to_degrees()),
                colour: v3(o.colour),
                ior: (o.material == Material::Transparent).then(|| r(o.ior)),
            })
            .collect(),
        camera: CameraMeta {
            position_m: v3(c.position),
            look_at_m: v3(c.look_at),
            distance_m: r(c.distance),
            yaw_deg: r(c.yaw.to_degrees()),
            pitch_deg: r(c.pitch.to_degrees()),
            rotation_camera_to_world: [
                [r(c.right.x), r(c.down.x), r(c.forward.x)],
                [r(c.right.y), r(c.down.y), r(c.forward.y)],
                [r(c.right.z), r(c.down.z), r(c.forward.z)],
            ],
        },
        lights: scene
            .lights
            .iter()
            .map(|l| LightMeta {
                position_m: v3(l.position),
                colour: v3(l.colour),
            })
            .collect(),
        wall_distance_m: r(scene.wall_distance),
        table_texture: scene.table.name(),
        wall_texture: scene.wall.name(),
    };
    serde_json::to_value(meta).unwrap_or(serde_json::Value::Null)
}
