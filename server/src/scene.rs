//! A synthetic tabletop frame for `adawam run` when no image files are given:
//! a table, a basket, a red cube and a blue cylinder, and a gripper that moves
//! with the step index. Camera 0 is a fixed view; other cameras are a closer
//! view centred on the gripper.

use adawam_models::ImageU8;

/// Renders camera `camera` at `step` as an `h x w` RGB image.
pub fn render(h: usize, w: usize, camera: usize, step: usize) -> ImageU8 {
    let s = step as f32;
    // Gripper path: from the left towards the cube, then over the basket.
    let gx = 0.2 + 0.06 * (s % 10.0);
    let gy = 0.3 + 0.03 * (s % 10.0);
    let zoom = if camera == 0 { 1.0 } else { 2.0 };
    let (cx, cy) = if camera == 0 { (0.5, 0.5) } else { (gx, gy) };
    ImageU8::from_fn(h, w, |r, c| {
        let x = cx + (c as f32 / w as f32 - 0.5) / zoom;
        let y = cy + (r as f32 / h as f32 - 0.5) / zoom;
        let inside = |x0: f32, y0: f32, x1: f32, y1: f32| x >= x0 && x < x1 && y >= y0 && y < y1;
        let near = |px: f32, py: f32, rad: f32| (x - px).powi(2) + (y - py).powi(2) < rad * rad;
        if near(gx, gy, 0.05) {
            [60, 60, 70] // gripper
        } else if inside(0.35, 0.55, 0.45, 0.65) {
            [200, 30, 30] // red cube
        } else if near(0.7, 0.35, 0.05) {
            [30, 60, 200] // blue cylinder
        } else if inside(0.6, 0.65, 0.9, 0.9) && !inside(0.63, 0.68, 0.87, 0.87) {
            [120, 80, 40] // basket rim
        } else {
            let grain = ((x * 40.0).sin() * 6.0) as i32;
            let v = |base: i32| (base + grain).clamp(0, 255) as u8;
            [v(180), v(150), v(110)] // table
        }
    })
}
