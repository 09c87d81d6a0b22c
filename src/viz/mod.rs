//! Showing a run outside the viewer. This module draws annotated frames: the
//! camera image with the tracked points, the model's predicted points and the
//! residuals between them burned in, and a strip under it plotting the
//! monitor error against the threshold up to the current step, in the
//! viewer's colours ([`crate::palette`]). [`export`] writes annotated MCAP,
//! PNG folders and MP4, with the Foxglove layout of [`layout`]; [`rerun_log`]
//! (feature `rerun`) logs to Rerun.

use tiny_skia::{LineCap, Paint, PathBuilder, Pixmap, Stroke, Transform};

pub mod export;
pub mod layout;
#[cfg(feature = "rerun")]
pub mod rerun_log;

use crate::palette::{
    ERROR as ERROR_RGB, HIDDEN as HIDDEN_RGB, PREDICTED as PREDICTED_RGB,
    REPLANNED as REPLANNED_RGB, RESIDUAL as RESIDUAL_RGB, THRESHOLD as THRESHOLD_RGB,
    TRACKED as TRACKED_RGB,
};

/// Whether a window can open here: an X11 or Wayland display is set.
pub fn display_available() -> bool {
    std::env::var_os("DISPLAY").is_some() || std::env::var_os("WAYLAND_DISPLAY").is_some()
}

/// Height of the plot strip, pixels.
pub const STRIP_PX: u32 = 80;

fn paint(c: [u8; 3], a: u8) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color_rgba8(c[0], c[1], c[2], a);
    p.anti_alias = true;
    p
}

/// What one annotated frame shows.
pub struct FrameOverlay<'a> {
    pub tracked_px: &'a [[f32; 2]],
    pub visible: &'a [bool],
    pub predicted_px: Option<&'a [[f32; 2]]>,
    /// After a replan, the points of the plan followed now (magenta); the
    /// residuals then run from these.
    pub replanned_px: Option<&'a [[f32; 2]]>,
    /// The monitor error of every step (drawn up to `step`), with the threshold.
    pub errors: Option<(&'a [Option<f64>], f64)>,
    pub step: usize,
    /// Steps at which the trigger rule fired.
    pub triggers: &'a [usize],
}

/// Why a frame could not be annotated.
#[derive(Debug, Clone, thiserror::Error)]
pub enum VizError {
    #[error("frame {step}: cannot decode the camera image: {reason}")]
    Decode { step: usize, reason: String },
    #[error("frame {step}: image of {width} x {height} pixels is too large to draw")]
    Size {
        step: usize,
        width: u32,
        height: u32,
    },
}

/// Decodes a camera frame (PNG or JPEG) and draws the overlays on it; with
/// errors, a plot strip is added below. Returns RGBA8 and its size.
pub fn annotate(frame: &[u8], o: &FrameOverlay<'_>) -> Result<(Vec<u8>, u32, u32), VizError> {
    let img = decode(frame, o.step)?;
    let (w, h) = img.dimensions();
    let strip = if o.errors.is_some() { STRIP_PX } else { 0 };
    let size_err = VizError::Size {
        step: o.step,
        width: w,
        height: h,
    };
    let mut pix = Pixmap::new(w, h + strip).ok_or(size_err)?;
    pix.fill(tiny_skia::Color::from_rgba8(20, 20, 20, 255));
    // Opaque camera pixels: straight and premultiplied RGBA agree.
    let row = (w * 4) as usize;
    pix.data_mut()[..row * h as usize].copy_from_slice(img.as_raw());
    draw_points(&mut pix, o, Transform::identity());
    if let Some((errors, threshold)) = o.errors {
        draw_strip(&mut pix, o, (errors, threshold), (h, strip), 1.0);
    }
    let (w, h) = (pix.width(), pix.height());
    Ok((pix.take(), w, h))
}

/// A camera frame (PNG or JPEG) as RGBA8.
fn decode(frame: &[u8], step: usize) -> Result<image::RgbaImage, VizError> {
    image::load_from_memory(frame)
        .map(|img| img.to_rgba8())
        .map_err(|e| VizError::Decode {
            step,
            reason: e.to_string(),
        })
}

/// Least height of a video frame, pixels.
pub const VIDEO_MIN_HEIGHT_PX: u32 = 720;

/// [`annotate`] for video: the frame and its strip scaled up by a whole
/// factor to at least [`VIDEO_MIN_HEIGHT_PX`] tall (overlays drawn at that
/// size, so residuals stay legible), with `caption` lines written at the
/// top left (the first line in `alert` red when set).
pub fn annotate_video(
    frame: &[u8],
    o: &FrameOverlay<'_>,
    caption: &[String],
    alert: bool,
) -> Result<(Vec<u8>, u32, u32), VizError> {
    let img = decode(frame, o.step)?;
    let (w, h) = img.dimensions();
    let strip = if o.errors.is_some() { STRIP_PX } else { 0 };
    let k = VIDEO_MIN_HEIGHT_PX.div_ceil((h + strip).max(1)).max(1);
    let size_err = VizError::Size {
        step: o.step,
        width: w,
        height: h,
    };
    let (sw, sh) = (
        w.checked_mul(k).ok_or_else(|| size_err.clone())?,
        h.checked_mul(k).ok_or_else(|| size_err.clone())?,
    );
    let big = image::imageops::resize(&img, sw, sh, image::imageops::FilterType::Triangle);
    let mut pix = Pixmap::new(sw, sh + strip * k).ok_or(size_err)?;
    pix.fill(tiny_skia::Color::from_rgba8(20, 20, 20, 255));
    let row = (sw * 4) as usize;
    pix.data_mut()[..row * sh as usize].copy_from_slice(big.as_raw());
    let kf = k as f32;
    draw_points(&mut pix, o, Transform::from_scale(kf, kf));
    if let Some((errors, threshold)) = o.errors {
        draw_strip(&mut pix, o, (errors, threshold), (sh, strip * k), kf);
    }
    let (w, h) = (pix.width(), pix.height());
    let mut rgba = pix.take();
    write_caption(&mut rgba, w, h, caption, alert, kf);
    Ok((rgba, w, h))
}

/// Writes `lines` over a dark box at the top left of an opaque RGBA image.
fn write_caption(rgba: &mut [u8], w: u32, h: u32, lines: &[String], alert: bool, scale: f32) {
    use plotters::prelude::*;
    if lines.is_empty() {
        return;
    }
    crate::eval::plot::register_font();
    let mut rgb: Vec<u8> = rgba
        .chunks_exact(4)
        .flat_map(|p| [p[0], p[1], p[2]])
        .collect();
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        let size = (7.0 * scale).clamp(14.0, 40.0) as i32;
        let line_h = size + size / 3;
        let widest = lines.iter().map(|l| l.chars().count()).max().unwrap_or(0) as i32;
        let box_w = (widest * size * 6 / 10 + size).min(w as i32);
        let box_h = line_h * lines.len() as i32 + size / 2;
        let _ = root.draw(&Rectangle::new(
            [(0, 0), (box_w, box_h)],
            BLACK.mix(0.65).filled(),
        ));
        for (i, line) in lines.iter().enumerate() {
            let color = if i == 0 && alert {
                RGBColor(RESIDUAL_RGB[0], RESIDUAL_RGB[1], RESIDUAL_RGB[2])
            } else {
                WHITE
            };
            let style = ("sans-serif", size).into_font().color(&color);
            let _ = root.draw(&Text::new(
                line.clone(),
                (size / 2, size / 4 + line_h * i as i32),
                style,
            ));
        }
        let _ = root.present();
    }
    for (p, c) in rgba.chunks_exact_mut(4).zip(rgb.chunks_exact(3)) {
        p[..3].copy_from_slice(c);
    }
}

fn draw_points(pix: &mut Pixmap, o: &FrameOverlay<'_>, tf: Transform) {
    let thin = Stroke {
        width: 1.0,
        line_cap: LineCap::Round,
        ..Stroke::default()
    };
    if let Some(pred) = o.replanned_px.or(o.predicted_px) {
        let mut pb = PathBuilder::new();
        for ((p, t), &v) in pred.iter().zip(o.tracked_px).zip(o.visible) {
            if v {
                pb.move_to(p[0], p[1]);
                pb.line_to(t[0], t[1]);
            }
        }
        if let Some(path) = pb.finish() {
            pix.stroke_path(&path, &paint(RESIDUAL_RGB, 200), &thin, tf, None);
        }
    }
    for (p, &v) in o.tracked_px.iter().zip(o.visible) {
        if let Some(c) = PathBuilder::from_circle(p[0], p[1], if v { 1.5 } else { 2.0 }) {
            if v {
                pix.fill_path(
                    &c,
                    &paint(TRACKED_RGB, 255),
                    tiny_skia::FillRule::Winding,
                    tf,
                    None,
                );
            } else {
                pix.stroke_path(&c, &paint(HIDDEN_RGB, 255), &thin, tf, None);
            }
        }
    }
    for (points, rgb) in [
        (o.predicted_px, PREDICTED_RGB),
        (o.replanned_px, REPLANNED_RGB),
    ] {
        for p in points.unwrap_or(&[]) {
            if let Some(c) = PathBuilder::from_circle(p[0], p[1], 1.5) {
                pix.fill_path(&c, &paint(rgb, 255), tiny_skia::FillRule::Winding, tf, None);
            }
        }
    }
}

/// The error strip in rows `top..top + height` (`area`), line widths times `scale`.
fn draw_strip(
    pix: &mut Pixmap,
    o: &FrameOverlay<'_>,
    (errors, threshold): (&[Option<f64>], f64),
    (top, height): (u32, u32),
    scale: f32,
) {
    let (step, triggers) = (o.step, o.triggers);
    let w = pix.width() as f32;
    let (top, height) = (top as f32 + 4.0 * scale, height as f32 - 8.0 * scale);
    let max = errors
        .iter()
        .flatten()
        .copied()
        .filter(|v| v.is_finite())
        .fold(threshold * 1.5, f64::max)
        .max(1e-9);
    let n = errors.len().max(2) as f32 - 1.0;
    let x = |t: usize| t as f32 / n * (w - 1.0);
    let y = |v: f64| top + height - (v / max) as f32 * height;
    let line = Stroke {
        width: 1.5 * scale,
        ..Stroke::default()
    };
    let mut pb = PathBuilder::new();
    pb.move_to(0.0, y(threshold));
    pb.line_to(w, y(threshold));
    if let Some(p) = pb.finish() {
        pix.stroke_path(
            &p,
            &paint(THRESHOLD_RGB, 255),
            &line,
            Transform::identity(),
            None,
        );
    }
    let mut pb = PathBuilder::new();
    let mut pen_down = false;
    for (t, e) in errors.iter().enumerate().take(step + 1) {
        match e {
            Some(v) if v.is_finite() => {
                if pen_down {
                    pb.line_to(x(t), y(*v));
                } else {
                    pb.move_to(x(t), y(*v));
                    pen_down = true;
                }
            }
            _ => pen_down = false,
        }
    }
    if let Some(p) = pb.finish() {
        pix.stroke_path(
            &p,
            &paint(ERROR_RGB, 255),
            &line,
            Transform::identity(),
            None,
        );
    }
    for &t in triggers.iter().filter(|&&t| t <= step) {
        let v = errors.get(t).copied().flatten().unwrap_or(threshold);
        if let Some(c) = PathBuilder::from_circle(x(t), y(v), 3.0 * scale) {
            pix.fill_path(
                &c,
                &paint(RESIDUAL_RGB, 255),
                tiny_skia::FillRule::Winding,
                Transform::identity(),
                None,
            );
        }
    }
}
