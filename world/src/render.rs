//! RGB renders of the scene: a fixed top-down `front` camera over the whole
//! table, and a `wrist` camera that looks down from the gripper at a patch
//! a third of the table wide, where alignment for a grasp or a placement
//! shows. Plain rasterisation into row-major HWC `u8` buffers.

use crate::scene::{ReceptacleKind, Scene, Shape};

/// One camera's view: the table region it shows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// Centre of the region, table coordinates.
    pub center: [f32; 2],
    /// Half its width (and height).
    pub half: f32,
}

impl View {
    /// The whole table.
    pub fn front() -> View {
        View {
            center: [0.5, 0.5],
            half: 0.5,
        }
    }

    /// A third of the table around the gripper.
    pub fn wrist(scene: &Scene) -> View {
        View {
            center: [scene.gripper.pos[0], scene.gripper.pos[1]],
            half: 1.0 / 6.0,
        }
    }
}

const TABLE: [u8; 3] = [196, 178, 146];

/// A receptacle's rim and floor colours as drawn (the annotation
/// pipeline's verifier finds receptacles in a render by them).
pub fn receptacle_colors(kind: ReceptacleKind) -> ([u8; 3], [u8; 3]) {
    match kind {
        ReceptacleKind::Basket => ([110, 70, 30], [160, 110, 60]),
        ReceptacleKind::Bowl => ([90, 90, 120], [170, 170, 200]),
    }
}
const OFF_TABLE: [u8; 3] = [70, 70, 78];

struct Canvas<'a> {
    px: &'a mut [u8],
    size: usize,
    view: View,
}

impl Canvas<'_> {
    /// The table point at the centre of pixel `(row, col)`.
    fn point(&self, row: usize, col: usize) -> [f32; 2] {
        let s = self.size as f32;
        [
            self.view.center[0] - self.view.half + (col as f32 + 0.5) / s * 2.0 * self.view.half,
            self.view.center[1] - self.view.half + (row as f32 + 0.5) / s * 2.0 * self.view.half,
        ]
    }

    /// Paints every pixel whose table point satisfies `inside`.
    fn fill(&mut self, rgb: [u8; 3], inside: impl Fn([f32; 2]) -> bool) {
        for row in 0..self.size {
            for col in 0..self.size {
                if inside(self.point(row, col)) {
                    let i = (row * self.size + col) * 3;
                    self.px[i..i + 3].copy_from_slice(&rgb);
                }
            }
        }
    }
}

fn shade(rgb: [u8; 3], f: f32) -> [u8; 3] {
    rgb.map(|c| (f32::from(c) * f).clamp(0.0, 255.0) as u8)
}

/// Renders `scene` as seen from `view`, `size` x `size` pixels, HWC RGB.
pub fn render(scene: &Scene, view: View, size: usize) -> Vec<u8> {
    let mut px = vec![0u8; size * size * 3];
    let mut c = Canvas {
        px: &mut px,
        size,
        view,
    };
    c.fill(OFF_TABLE, |_| true);
    c.fill(TABLE, |p| {
        (0.0..=1.0).contains(&p[0]) && (0.0..=1.0).contains(&p[1])
    });
    for r in &scene.receptacles {
        let (rim, floor) = receptacle_colors(r.kind);
        let d = |p: [f32; 2]| ((p[0] - r.pos[0]).powi(2) + (p[1] - r.pos[1]).powi(2)).sqrt();
        c.fill(rim, |p| d(p) <= r.radius);
        c.fill(floor, |p| d(p) <= r.radius * 0.8);
    }
    // Objects low to high, so a held object covers what is under it; a
    // lifted object casts a shadow and looks larger the higher it is.
    let mut order: Vec<usize> = (0..scene.objects.len()).collect();
    order.sort_by(|&a, &b| scene.objects[a].pos[2].total_cmp(&scene.objects[b].pos[2]));
    for &i in &order {
        let o = &scene.objects[i];
        let lift = (o.pos[2] - o.half).max(0.0);
        if lift > 0.005 {
            c.fill([90, 80, 65], |p| {
                (p[0] - o.pos[0]).powi(2) + (p[1] - o.pos[1]).powi(2) <= o.half.powi(2)
            });
        }
        let h = o.half * (1.0 + 1.5 * lift);
        let rgb = o.color.rgb();
        match o.shape {
            Shape::Cube => {
                c.fill(shade(rgb, 0.7), |p| {
                    (p[0] - o.pos[0]).abs() <= h && (p[1] - o.pos[1]).abs() <= h
                });
                c.fill(rgb, |p| {
                    (p[0] - o.pos[0]).abs() <= h * 0.75 && (p[1] - o.pos[1]).abs() <= h * 0.75
                });
            }
            Shape::Cylinder | Shape::Sphere => {
                let d2 = |p: [f32; 2]| (p[0] - o.pos[0]).powi(2) + (p[1] - o.pos[1]).powi(2);
                c.fill(shade(rgb, 0.7), |p| d2(p) <= h * h);
                c.fill(rgb, |p| d2(p) <= (h * 0.75).powi(2));
                if o.shape == Shape::Sphere {
                    let hl = [o.pos[0] - h * 0.3, o.pos[1] - h * 0.3];
                    c.fill(shade(rgb, 1.5), |p| {
                        (p[0] - hl[0]).powi(2) + (p[1] - hl[1]).powi(2) <= (h * 0.25).powi(2)
                    });
                }
            }
        }
    }
    // The gripper: two fingers, apart when open, drawn larger when higher
    // (nearer the camera), and a centre mark.
    let g = &scene.gripper;
    let scale = 1.0 + 2.0 * g.pos[2];
    let gap = if g.closed { 0.012 } else { 0.035 } * scale;
    let (fw, fl) = (0.008 * scale, 0.022 * scale);
    for side in [-1.0f32, 1.0] {
        let fx = g.pos[0] + side * gap;
        c.fill([30, 30, 30], |p| {
            (p[0] - fx).abs() <= fw && (p[1] - g.pos[1]).abs() <= fl
        });
    }
    c.fill([250, 250, 250], |p| {
        (p[0] - g.pos[0]).powi(2) + (p[1] - g.pos[1]).powi(2) <= (0.005 * scale).powi(2)
    });
    px
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task::Split;

    #[test]
    fn objects_appear_where_they_are_and_the_wrist_view_follows_the_gripper() {
        let w = crate::World::new(11, Split::Seen);
        let size = 64;
        let front = render(&w.scene, View::front(), size);
        for o in &w.scene.objects {
            if w.scene
                .objects
                .iter()
                .any(|p| p != o && (p.pos[0] - o.pos[0]).abs() < 0.08)
            {
                continue; // overlapping drawings: skip
            }
            let (col, row) = (
                (o.pos[0] * size as f32) as usize,
                (o.pos[1] * size as f32) as usize,
            );
            let i = (row * size + col) * 3;
            assert_eq!(
                front[i..i + 3],
                o.color.rgb(),
                "{} at {:?}",
                o.name(),
                o.pos
            );
        }
        let mut moved = w.scene.clone();
        moved.gripper.pos[0] += 0.1;
        assert_ne!(
            render(&w.scene, View::wrist(&w.scene), size),
            render(&moved, View::wrist(&moved), size)
        );
    }
}
