//! The fixed top-down camera: projection of table points to pixels and the
//! rendering of RGB frames (table, goal marker, object, hand) with tiny-skia.

use tiny_skia::{FillRule, LineCap, Paint, PathBuilder, Pixmap, Stroke, Transform};

use super::tasks::{OPEN_ANGLE_RAD, TaskInstance, TaskKind};
use super::world::{HandPart, ObjectShape, Pose2, VISUAL_MARGIN_M, World};
use crate::recording::CameraSpec;

/// Height of the camera above the table, metres.
pub const CAMERA_HEIGHT_M: f64 = 1.0;

/// A square top-down camera of `size_px` pixels that sees 0.5 m x 0.5 m of the table.
pub fn default_camera(size_px: u32) -> CameraSpec {
    let f = f64::from(size_px) * 2.0 * CAMERA_HEIGHT_M;
    CameraSpec {
        width_px: size_px,
        height_px: size_px,
        fx_px: f,
        fy_px: f,
        cx_px: f64::from(size_px) / 2.0,
        cy_px: f64::from(size_px) / 2.0,
    }
}

/// Projects a table point (world frame, metres) to pixels (x right, y down).
pub fn project(cam: &CameraSpec, p_world: [f64; 2]) -> [f64; 2] {
    [
        cam.cx_px + cam.fx_px * p_world[0] / CAMERA_HEIGHT_M,
        cam.cy_px - cam.fy_px * p_world[1] / CAMERA_HEIGHT_M,
    ]
}

fn paint(r: u8, g: u8, b: u8, a: u8) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color_rgba8(r, g, b, a);
    p.anti_alias = true;
    p
}

fn rect_path(pose: Pose2, half: [f64; 2]) -> Option<tiny_skia::Path> {
    let mut pb = PathBuilder::new();
    let corners = [
        [-half[0], -half[1]],
        [half[0], -half[1]],
        [half[0], half[1]],
        [-half[0], half[1]],
    ];
    for (i, c) in corners.iter().enumerate() {
        let p = pose.apply(*c);
        if i == 0 {
            pb.move_to(p[0] as f32, p[1] as f32);
        } else {
            pb.line_to(p[0] as f32, p[1] as f32);
        }
    }
    pb.close();
    pb.finish()
}

fn segment(pix: &mut Pixmap, a: [f64; 2], b: [f64; 2], width_m: f64, p: &Paint<'_>, tf: Transform) {
    let mut pb = PathBuilder::new();
    pb.move_to(a[0] as f32, a[1] as f32);
    pb.line_to(b[0] as f32, b[1] as f32);
    if let Some(path) = pb.finish() {
        let stroke = Stroke {
            width: width_m as f32,
            line_cap: LineCap::Round,
            ..Stroke::default()
        };
        pix.stroke_path(&path, p, &stroke, tf, None);
    }
}

/// Renders one RGB8 frame (row-major, 3 bytes a pixel). A blackout frame is all black.
pub fn render(
    cam: &CameraSpec,
    world: &World,
    task: &TaskInstance,
    goal: Option<&[f64]>,
    blackout: bool,
) -> Vec<u8> {
    let (w, h) = (cam.width_px, cam.height_px);
    let n = (w as usize) * (h as usize);
    if blackout {
        return vec![0; n * 3];
    }
    let Some(mut pix) = Pixmap::new(w, h) else {
        return vec![0; n * 3];
    };
    pix.fill(tiny_skia::Color::from_rgba8(214, 200, 170, 255));
    let tf = Transform::from_row(
        (cam.fx_px / CAMERA_HEIGHT_M) as f32,
        0.0,
        0.0,
        (-cam.fy_px / CAMERA_HEIGHT_M) as f32,
        cam.cx_px as f32,
        cam.cy_px as f32,
    );

    // Goal marker.
    let [r, g, b] = crate::palette::GOAL;
    let goal_paint = paint(r, g, b, 170);
    match (task.kind, task.shape, goal) {
        (TaskKind::Relocate, ObjectShape::Disc { radius_m }, Some(g)) => {
            if let Some(c) = PathBuilder::from_circle(g[0] as f32, g[1] as f32, radius_m as f32) {
                let stroke = Stroke {
                    width: 0.004,
                    ..Stroke::default()
                };
                pix.stroke_path(&c, &goal_paint, &stroke, tf, None);
            }
        }
        (TaskKind::Reorient, ObjectShape::Bar { half_len_m, .. }, Some(g)) => {
            let c = Pose2::new(task.object.x_m, task.object.y_m, g[0]);
            segment(
                &mut pix,
                c.apply([-half_len_m, 0.0]),
                c.apply([half_len_m, 0.0]),
                0.004,
                &goal_paint,
                tf,
            );
        }
        (TaskKind::Open, ObjectShape::Door { half_len_m, .. }, _) => {
            if let Some(hinge) = world.hinge_pose() {
                let p = Pose2::new(hinge.x_m, hinge.y_m, hinge.theta_rad + OPEN_ANGLE_RAD);
                segment(
                    &mut pix,
                    p.apply([0.0, 0.0]),
                    p.apply([2.0 * half_len_m, 0.0]),
                    0.003,
                    &goal_paint,
                    tf,
                );
            }
        }
        _ => {}
    }

    // Object.
    let pose = world.object_pose();
    match world.shape() {
        ObjectShape::Disc { radius_m } => {
            if let Some(c) =
                PathBuilder::from_circle(pose.x_m as f32, pose.y_m as f32, radius_m as f32)
            {
                pix.fill_path(&c, &paint(40, 90, 210, 255), FillRule::Winding, tf, None);
            }
            // A stripe so rotation is visible.
            segment(
                &mut pix,
                pose.apply([0.0, 0.0]),
                pose.apply([radius_m * 0.8, 0.0]),
                0.004,
                &paint(240, 240, 255, 255),
                tf,
            );
        }
        ObjectShape::Bar {
            half_len_m,
            half_width_m,
        } => {
            if let Some(r) = rect_path(pose, [half_len_m, half_width_m]) {
                pix.fill_path(&r, &paint(230, 140, 30, 255), FillRule::Winding, tf, None);
            }
            if let Some(tip) = rect_path(
                Pose2::new(
                    pose.apply([half_len_m * 0.85, 0.0])[0],
                    pose.apply([half_len_m * 0.85, 0.0])[1],
                    pose.theta_rad,
                ),
                [half_len_m * 0.15, half_width_m],
            ) {
                pix.fill_path(&tip, &paint(120, 60, 10, 255), FillRule::Winding, tf, None);
            }
        }
        ObjectShape::Door {
            half_len_m,
            half_width_m,
        } => {
            if let Some(r) = rect_path(pose, [half_len_m, half_width_m]) {
                pix.fill_path(&r, &paint(130, 80, 40, 255), FillRule::Winding, tf, None);
            }
            if let Some(hinge) = world.hinge_pose()
                && let Some(c) = PathBuilder::from_circle(hinge.x_m as f32, hinge.y_m as f32, 0.008)
            {
                pix.fill_path(&c, &paint(60, 60, 60, 255), FillRule::Winding, tf, None);
            }
        }
    }

    // Hand, above the object.
    for part in world.hand_parts() {
        match part {
            HandPart::Palm { pose, half } => {
                if let Some(r) =
                    rect_path(pose, [half[0] + VISUAL_MARGIN_M, half[1] + VISUAL_MARGIN_M])
                {
                    pix.fill_path(&r, &paint(60, 62, 70, 255), FillRule::Winding, tf, None);
                }
            }
            HandPart::Link { a, b, radius_m } => {
                segment(
                    &mut pix,
                    a,
                    b,
                    2.0 * (radius_m + VISUAL_MARGIN_M),
                    &paint(110, 114, 124, 255),
                    tf,
                );
            }
        }
    }

    let mut rgb = Vec::with_capacity(n * 3);
    for px in pix.pixels() {
        let c = px.demultiply();
        rgb.extend_from_slice(&[c.red(), c.green(), c.blue()]);
    }
    rgb
}

/// Encodes an RGB8 frame as PNG.
pub fn encode_png(rgb: &[u8], width_px: u32, height_px: u32) -> Result<Vec<u8>, image::ImageError> {
    crate::recording::Frame::png_from_rgb(rgb, width_px, height_px).map(|f| f.data)
}
