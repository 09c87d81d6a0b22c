//! An episode written with a model's overlays: as an annotated MCAP
//! recording (Foxglove's ImageAnnotations plus the monitor's state), as a
//! folder of PNG frames with the overlays and error strip burned in, or as
//! the same frames encoded to H.264 by ffmpeg. `kubm export`, `kubm demo`
//! and the viewer's export button share these.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::eval::prediction::{EpisodePrediction, overlay};
use crate::monitor::{TriggerRule, triggers};
use crate::recording::{self, Episode, RecordingError, TopicMap};

use super::{FrameOverlay, VizError, annotate, annotate_video};

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Recording(#[from] RecordingError),
    #[error(transparent)]
    Frame(#[from] VizError),
    #[error("the episode has no {0}")]
    Missing(&'static str),
    #[error("{}: {cause}", path.display())]
    Io {
        path: PathBuf,
        cause: std::io::Error,
    },
    #[error("encoding a PNG: {0}")]
    Png(String),
    #[error(
        "cannot run ffmpeg (Debian package `ffmpeg`): {0}; --format png writes the frames without it"
    )]
    NoFfmpeg(std::io::Error),
    #[error("ffmpeg failed ({status}) encoding {}", path.display())]
    Ffmpeg { status: String, path: PathBuf },
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> ExportError + '_ {
    move |cause| ExportError::Io {
        path: path.to_path_buf(),
        cause,
    }
}

/// Writes `ep` with the prediction's overlays as MCAP, with a Foxglove layout
/// in a `foxglove.layout` metadata record and beside it (`NAME.layout.json`);
/// returns the trigger count.
pub fn write_mcap(
    out: &Path,
    ep: &Episode,
    pred: &EpisodePrediction,
    rule: &TriggerRule,
    info: &BTreeMap<String, String>,
) -> Result<usize, ExportError> {
    let overlay = overlay(ep, pred, rule);
    let fired = overlay.monitor.iter().filter(|m| m.2).count();
    let topics = TopicMap::default();
    let layout = super::layout::foxglove_layout(ep, &topics).to_string();
    let record = BTreeMap::from([
        ("name".to_string(), "kubm episode".to_string()),
        ("layout".to_string(), layout.clone()),
    ]);
    recording::write_recording_with(
        out,
        std::slice::from_ref(ep),
        &[Some(overlay)],
        &topics,
        info,
        &[(super::layout::LAYOUT_RECORD.to_string(), record)],
    )?;
    // The same layout beside the file, for File > Import layout.
    let sidecar = layout_sidecar(out);
    crate::files::write_atomic(&sidecar, layout.as_bytes()).map_err(io_err(&sidecar))?;
    Ok(fired)
}

/// `run.mcap` -> `run.layout.json`.
pub fn layout_sidecar(out: &Path) -> std::path::PathBuf {
    let stem = out
        .file_stem()
        .map_or_else(|| "export".into(), |s| s.to_string_lossy().into_owned());
    out.with_file_name(format!("{stem}.layout.json"))
}

/// Frames with burned-in overlays: a folder of PNGs or an H.264 MP4.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameFormat {
    Png,
    Mp4,
}

fn png_of(rgba: &[u8], w: u32, h: u32) -> Result<Vec<u8>, ExportError> {
    use image::ImageEncoder;
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new(&mut png)
        .write_image(rgba, w, h, image::ExtendedColorType::Rgba8)
        .map_err(|e| ExportError::Png(e.to_string()))?;
    Ok(png)
}

/// Steps a trigger stays written in the video's caption, so it can be read.
const TRIGGER_SHOWN_STEPS: usize = 5;

/// The caption of video frame `t`: step and time, error against the
/// threshold, and the monitor's state; `true` while a trigger is shown.
fn caption(
    ep: &Episode,
    pred: &EpisodePrediction,
    threshold: f64,
    fired: &[usize],
    t: usize,
) -> (Vec<String>, bool) {
    let recent = fired
        .iter()
        .rev()
        .find(|&&s| s <= t && t - s < TRIGGER_SHOWN_STEPS);
    let replans = pred.monitor.replans.iter().filter(|r| r.step <= t).count();
    let state = match recent {
        Some(s) => format!("TRIGGER at step {s}"),
        None => "monitoring".to_string(),
    };
    let following = if replans == 0 {
        "first plan".to_string()
    } else {
        format!("after {replans} replans")
    };
    let error = pred
        .trace
        .errors
        .get(t)
        .copied()
        .flatten()
        .map_or_else(|| "-".to_string(), |e| format!("{e:.2} px"));
    (
        vec![
            format!("{state}; {following}"),
            format!(
                "step {t} / {}   {:.2} s",
                ep.len().saturating_sub(1),
                t as f64 * ep.meta.dt_secs
            ),
            format!("error {error}   threshold {threshold:.2} px"),
        ],
        recent.is_some(),
    )
}

/// Renders every frame with its overlays; writes PNGs at the camera's size
/// or pipes frames scaled to at least 720 px tall, with a caption, to
/// ffmpeg. Returns the number of frames.
pub fn write_frames(
    out: &Path,
    format: FrameFormat,
    ep: &Episode,
    pred: &EpisodePrediction,
    rule: &TriggerRule,
) -> Result<usize, ExportError> {
    let fired = triggers(&pred.trace.errors, rule);
    let fired = fired.as_slice();
    let threshold = rule.threshold;
    let tracks = ep
        .tracks
        .as_ref()
        .ok_or(ExportError::Missing("tracked points"))?;
    if ep.frames.is_empty() {
        return Err(ExportError::Missing("camera frames"));
    }
    let render = |t: usize| -> Result<Vec<u8>, ExportError> {
        let overlay = FrameOverlay {
            tracked_px: tracks.points_at(t),
            visible: tracks.visible_at(t),
            predicted_px: pred.points_px.get(t).map(Vec::as_slice),
            replanned_px: pred.replanned_px.get(t).and_then(Option::as_deref),
            errors: Some((&pred.trace.errors, threshold)),
            step: t,
            triggers: fired,
        };
        let (rgba, w, h) = match format {
            FrameFormat::Png => annotate(&ep.frames[t].data, &overlay)?,
            FrameFormat::Mp4 => {
                let (caption, alert) = caption(ep, pred, threshold, fired, t);
                annotate_video(&ep.frames[t].data, &overlay, &caption, alert)?
            }
        };
        png_of(&rgba, w, h)
    };
    if format == FrameFormat::Png {
        std::fs::create_dir_all(out).map_err(io_err(out))?;
        for t in 0..ep.frames.len() {
            let path = out.join(format!("frame_{t:04}.png"));
            crate::files::write_atomic(&path, &render(t)?).map_err(io_err(&path))?;
        }
        return Ok(ep.frames.len());
    }
    // MP4 through ffmpeg, into a temporary file that is renamed when complete.
    let fps = (1.0 / ep.meta.dt_secs.max(1e-3)).round().max(1.0);
    crate::files::write_atomic_path(
        out,
        |tmp| {
            let mut child = std::process::Command::new("ffmpeg")
                .args(["-y", "-loglevel", "error", "-f", "image2pipe", "-framerate"])
                .arg(fps.to_string())
                .args([
                    "-c:v", "png", "-i", "-", "-c:v", "libx264", "-pix_fmt", "yuv420p",
                ])
                .args(["-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", "-f", "mp4"])
                .arg(tmp)
                .stdin(std::process::Stdio::piped())
                .spawn()
                .map_err(ExportError::NoFfmpeg)?;
            let fed: Result<(), ExportError> = (|| {
                let stdin = child
                    .stdin
                    .as_mut()
                    .ok_or_else(|| ExportError::Png("ffmpeg has no input pipe".into()))?;
                for t in 0..ep.frames.len() {
                    stdin.write_all(&render(t)?).map_err(io_err(out))?;
                }
                Ok(())
            })();
            drop(child.stdin.take());
            let status = child.wait().map_err(io_err(out))?;
            fed?;
            if !status.success() {
                return Err(ExportError::Ffmpeg {
                    status: status.to_string(),
                    path: out.to_path_buf(),
                });
            }
            Ok(())
        },
        io_err(out),
    )?;
    Ok(ep.frames.len())
}
