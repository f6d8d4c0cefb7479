//! Flat-colour ray casting into RGB8 images. Every surface in the scene is horizontal (tops of blocks,
//! tray rims and floors, finger pads, the table), so along a downward ray the first hit is the highest
//! surface containing the ray's point at that height. Brightness grows with height so z is visible.

use crate::geom::*;
use crate::world::{World, LEFT, RIGHT};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Camera {
    /// Fixed, orthographic, straight down, covering the table: image right = +x, image up = +y.
    Base,
    /// Perspective, straight down from WRIST_CAM_UP above the grasp point, turning with the EE's yaw.
    LeftWrist,
    RightWrist,
}

impl Camera {
    /// Camera order of the critic's sequence (SPEC §2).
    pub const ALL: [Camera; 3] = [Camera::Base, Camera::LeftWrist, Camera::RightWrist];

    pub fn name(self) -> &'static str {
        match self {
            Camera::Base => "base_0_rgb",
            Camera::LeftWrist => "left_wrist_0_rgb",
            Camera::RightWrist => "right_wrist_0_rgb",
        }
    }

    pub fn from_name(name: &str) -> Option<Camera> {
        Camera::ALL.into_iter().find(|c| c.name() == name)
    }
}

/// Row-major RGB, 3 bytes per pixel, row 0 at the top.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rgb8Image {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl Rgb8Image {
    pub fn pixel(&self, col: usize, row: usize) -> [u8; 3] {
        let i = (row * self.width + col) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }
}

pub const TABLE_RGB: [u8; 3] = [205, 190, 160];
pub const BACKGROUND_RGB: [u8; 3] = [45, 45, 50];
/// A tray's floor is its colour, dimmed: the tray reads as its colour even where the rim is sub-pixel.
pub const TRAY_FLOOR_DIM: f32 = 0.45;
pub const FINGER_RGB: [[u8; 3]; 2] = [[245, 245, 245], [25, 25, 25]];

/// Brightness factor of a surface at height z: darker when lower.
pub fn shade_factor(z: f32) -> f32 {
    (0.65 + 1.75 * z).clamp(0.35, 1.0)
}

pub fn shade(rgb: [u8; 3], z: f32) -> [u8; 3] {
    let f = shade_factor(z);
    rgb.map(|c| (c as f32 * f).round().clamp(0.0, 255.0) as u8)
}

/// The base-camera pixel (col, row) that shows table point (x, y), for an image of side `size`.
pub fn base_pixel(x: f32, y: f32, size: usize) -> (usize, usize) {
    let s = size as f32;
    let col = ((x + TABLE_HALF) / (2.0 * TABLE_HALF) * s).floor().clamp(0.0, s - 1.0);
    let row = ((TABLE_HALF - y) / (2.0 * TABLE_HALF) * s).floor().clamp(0.0, s - 1.0);
    (col as usize, row as usize)
}

struct Surface {
    center: [f32; 2],
    half: [f32; 2],
    /// A rim: the inner rectangle of this half-size is open.
    hole: Option<[f32; 2]>,
    /// cos, sin of the rotation about z.
    rot: [f32; 2],
    z: f32,
    rgb: [u8; 3],
}

impl Surface {
    fn contains(&self, x: f32, y: f32) -> bool {
        let (dx, dy) = (x - self.center[0], y - self.center[1]);
        let [c, s] = self.rot;
        let (lx, ly) = ((c * dx + s * dy).abs(), (-s * dx + c * dy).abs());
        let inside = lx <= self.half[0] && ly <= self.half[1];
        inside && !self.hole.is_some_and(|h| lx < h[0] && ly < h[1])
    }
}

fn scene(world: &World) -> Vec<Surface> {
    let axis = [1.0, 0.0];
    let mut out = Vec::new();
    for t in world.trays() {
        let rgb = t.color.rgb();
        out.push(Surface {
            center: t.center,
            half: [TRAY_HALF; 2],
            hole: Some([TRAY_INNER_HALF; 2]),
            rot: axis,
            z: TRAY_RIM_Z,
            rgb,
        });
        let floor = [TRAY_INNER_HALF; 2];
        let dim = rgb.map(|c| (c as f32 * TRAY_FLOOR_DIM).round() as u8);
        out.push(Surface { center: t.center, half: floor, hole: None, rot: axis, z: TRAY_FLOOR_Z, rgb: dim });
    }
    for b in world.blocks() {
        out.push(Surface {
            center: [b.pos[0], b.pos[1]],
            half: [BLOCK_HALF; 2],
            hole: None,
            rot: axis,
            z: b.pos[2] + BLOCK_HALF,
            rgb: b.color.rgb(),
        });
    }
    for (i, a) in world.arms().iter().enumerate() {
        let (s, c) = a.rpy[2].sin_cos();
        let fx = FINGER_OPEN_X + (FINGER_CLOSED_X - FINGER_OPEN_X) * a.grip.clamp(0.0, 1.0);
        for side in [-1.0f32, 1.0] {
            out.push(Surface {
                center: [a.pos[0] + c * side * fx, a.pos[1] + s * side * fx],
                half: FINGER_HALF,
                hole: None,
                rot: [c, s],
                z: a.pos[2] + FINGER_TOP_DZ,
                rgb: FINGER_RGB[i],
            });
        }
    }
    // Highest first; the sort is stable, so equal heights keep scene order (deterministic).
    out.sort_by(|a, b| b.z.total_cmp(&a.z));
    out
}

fn table_or_background(x: f32, y: f32) -> [u8; 3] {
    if x.abs() <= TABLE_HALF && y.abs() <= TABLE_HALF {
        shade(TABLE_RGB, 0.0)
    } else {
        BACKGROUND_RGB
    }
}

impl World {
    /// Render one camera at the configured image size.
    pub fn render(&self, camera: Camera) -> Rgb8Image {
        self.render_at(camera, self.config().image_size)
    }

    pub fn render_at(&self, camera: Camera, size: usize) -> Rgb8Image {
        let surfaces = scene(self);
        let mut data = Vec::with_capacity(size * size * 3);
        let s = size as f32;
        match camera {
            Camera::Base => {
                for row in 0..size {
                    let y = TABLE_HALF - (row as f32 + 0.5) / s * 2.0 * TABLE_HALF;
                    for col in 0..size {
                        let x = -TABLE_HALF + (col as f32 + 0.5) / s * 2.0 * TABLE_HALF;
                        let rgb = surfaces
                            .iter()
                            .find(|f| f.contains(x, y))
                            .map_or_else(|| table_or_background(x, y), |f| shade(f.rgb, f.z));
                        data.extend_from_slice(&rgb);
                    }
                }
            }
            Camera::LeftWrist | Camera::RightWrist => {
                let arm = &self.arms()[if camera == Camera::LeftWrist { LEFT } else { RIGHT }];
                let cam = [arm.pos[0], arm.pos[1], arm.pos[2] + WRIST_CAM_UP];
                let (sn, cs) = arm.rpy[2].sin_cos();
                let visible: Vec<&Surface> = surfaces.iter().filter(|f| f.z < cam[2]).collect();
                for row in 0..size {
                    let v = (1.0 - (row as f32 + 0.5) / s * 2.0) * WRIST_TAN_HALF_FOV;
                    for col in 0..size {
                        let u = ((col as f32 + 0.5) / s * 2.0 - 1.0) * WRIST_TAN_HALF_FOV;
                        // Ray direction per unit of descent, in world axes.
                        let (dx, dy) = (cs * u - sn * v, sn * u + cs * v);
                        let at = |z: f32| (cam[0] + (cam[2] - z) * dx, cam[1] + (cam[2] - z) * dy);
                        let hit = visible.iter().find(|f| {
                            let (x, y) = at(f.z);
                            f.contains(x, y)
                        });
                        let rgb = match hit {
                            Some(f) => shade(f.rgb, f.z),
                            None => {
                                let (x, y) = at(0.0);
                                table_or_background(x, y)
                            }
                        };
                        data.extend_from_slice(&rgb);
                    }
                }
            }
        }
        Rgb8Image { width: size, height: size, data }
    }
}
