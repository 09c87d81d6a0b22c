//! `kubm export`: one episode with the model's overlays, as an MCAP file that
//! Foxglove draws (tracked, predicted and replanned points, residual lines,
//! the monitor's error, threshold and triggers per step), a Rerun `.rrd`, or
//! frames with the overlays burned in (PNG folder, H.264 MP4).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;

use kubm::app::data::{EpisodePrediction, load_view_model, predict_with};
use kubm::monitor::MonitorConfig;
use kubm::recording::{self, TopicMap};

#[derive(Args)]
pub struct ExportArgs {
    /// Output format: mcap (frames, joints, tracks and the overlays as
    /// foxglove_msgs/ImageAnnotations, the monitor as kubm_msgs/MonitorState);
    /// rrd (a Rerun recording, as `kubm rollout --data` writes);
    /// png (a folder of frames with the overlays and the error strip burned in);
    /// mp4 (the same frames as H.264 video, through ffmpeg).
    #[arg(long, default_value = "mcap", value_parser = ["mcap", "rrd", "png", "mp4"])]
    format: String,
    /// K-UBM model folder.
    #[arg(long)]
    model: PathBuf,
    /// Recording holding the episode.
    #[arg(long)]
    data: PathBuf,
    #[arg(long, default_value_t = 0)]
    episode: usize,
    /// Replan threshold of the monitor (its metric's unit).
    #[arg(long)]
    threshold: Option<f64>,
    #[arg(long)]
    debounce: Option<usize>,
    /// Let the monitor replan on its triggers over the recording and show
    /// the new plans' points (magenta); default: the plan from the first frame.
    #[arg(long)]
    replan: bool,
    #[arg(long)]
    out: PathBuf,
    /// Topic map (TOML) for bags recorded with other topic names.
    #[arg(long)]
    topic_map: Option<PathBuf>,
}

pub fn export(a: ExportArgs, quiet: bool) -> Result<()> {
    let read_cfg = crate::load_config(a.topic_map.as_deref())?;
    let ep = super::read_episode_with(&a.data, a.episode, &read_cfg)?;
    let model = load_view_model(&a.model).map_err(anyhow::Error::msg)?;
    let mut monitor = MonitorConfig::default();
    if let Some(t) = a.threshold {
        monitor.rule.threshold = t;
    }
    if let Some(d) = a.debounce {
        monitor.rule.debounce = d.max(1);
    }
    let pred = predict_with(&model, &monitor, &ep, a.replan)
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("{} episode {}", a.data.display(), a.episode))?;
    let rule = monitor.rule;
    let message = match a.format.as_str() {
        "mcap" => {
            let info = BTreeMap::from([
                ("exported_from".to_string(), a.data.display().to_string()),
                ("exported_episode".to_string(), a.episode.to_string()),
                ("model".to_string(), a.model.display().to_string()),
                ("threshold".to_string(), rule.threshold.to_string()),
                ("debounce".to_string(), rule.debounce.to_string()),
            ]);
            let fired = write_mcap(&a.out, &ep, &pred, &rule, &info)?;
            format!(
                "wrote {} ({} steps, {fired} triggers at threshold {:.3}); open it in Foxglove: image panel on /kubm/camera/image/compressed with annotations /kubm/camera/annotations, plot /kubm/monitor.error",
                a.out.display(),
                ep.len(),
                rule.threshold
            )
        }
        "rrd" => {
            super::rerun_log::write(
                &super::rerun_log::Sink::File(&a.out),
                &model.planner,
                &ep,
                &pred.monitor,
            )?;
            format!(
                "wrote {} ({} steps, {} replans); open it with `rerun {}`",
                a.out.display(),
                ep.len(),
                pred.monitor.replans.len(),
                a.out.display()
            )
        }
        "png" => {
            let n = write_frames(&a.out, FrameFormat::Png, &ep, &pred, &rule)?;
            format!("wrote {n} annotated frames to {}", a.out.display())
        }
        _ => {
            let n = write_frames(&a.out, FrameFormat::Mp4, &ep, &pred, &rule)?;
            let fps = (1.0 / ep.meta.dt_secs.max(1e-3)).round().max(1.0);
            format!("wrote {} ({n} frames at {fps} fps, H.264)", a.out.display())
        }
    };
    if !quiet {
        println!("{message}");
    }
    Ok(())
}

/// Writes `ep` with the prediction's overlays as MCAP; returns the trigger count.
pub fn write_mcap(
    out: &Path,
    ep: &recording::Episode,
    pred: &EpisodePrediction,
    rule: &kubm::monitor::TriggerRule,
    info: &BTreeMap<String, String>,
) -> Result<usize> {
    let overlay = kubm::app::data::overlay(ep, pred, rule);
    let fired = overlay.monitor.iter().filter(|m| m.2).count();
    recording::write_recording_annotated(
        out,
        std::slice::from_ref(ep),
        &[Some(overlay)],
        &TopicMap::default(),
        info,
    )?;
    Ok(fired)
}

/// Frames with burned-in overlays: a folder of PNGs or an H.264 MP4.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameFormat {
    Png,
    Mp4,
}

/// Renders every frame with its overlays; writes PNGs or pipes them to
/// ffmpeg. Returns the number of frames.
pub fn write_frames(
    out: &Path,
    format: FrameFormat,
    ep: &recording::Episode,
    pred: &EpisodePrediction,
    rule: &kubm::monitor::TriggerRule,
) -> Result<usize> {
    use std::io::Write;
    let fired = kubm::monitor::triggers(&pred.trace.errors, rule);
    let fired = fired.as_slice();
    let threshold = rule.threshold;
    let tracks = ep
        .tracks
        .as_ref()
        .context("the episode has no tracked points")?;
    if ep.frames.is_empty() {
        bail!("the episode has no camera frames");
    }
    let render = |t: usize| -> Result<(Vec<u8>, u32, u32)> {
        let overlay = kubm::viz::FrameOverlay {
            tracked_px: tracks.points_at(t),
            visible: tracks.visible_at(t),
            predicted_px: pred.points_px.get(t).map(Vec::as_slice),
            replanned_px: pred.replanned_px.get(t).and_then(Option::as_deref),
            errors: Some((&pred.trace.errors, threshold)),
            step: t,
            triggers: fired,
        };
        Ok(kubm::viz::annotate(&ep.frames[t].data, &overlay)?)
    };
    let png_of = |rgba: &[u8], w: u32, h: u32| -> Result<Vec<u8>> {
        use image::ImageEncoder;
        let mut png = Vec::new();
        image::codecs::png::PngEncoder::new(&mut png).write_image(
            rgba,
            w,
            h,
            image::ExtendedColorType::Rgba8,
        )?;
        Ok(png)
    };
    if format == FrameFormat::Png {
        std::fs::create_dir_all(out).with_context(|| format!("{}", out.display()))?;
        for t in 0..ep.frames.len() {
            let (rgba, w, h) = render(t)?;
            let path = out.join(format!("frame_{t:04}.png"));
            let tmp = path.with_extension("png.tmp");
            std::fs::write(&tmp, png_of(&rgba, w, h)?)
                .with_context(|| format!("{}", tmp.display()))?;
            std::fs::rename(&tmp, &path).with_context(|| format!("{}", path.display()))?;
        }
        return Ok(ep.frames.len());
    }
    // MP4 through ffmpeg, into a temporary file that is renamed when complete.
    let fps = (1.0 / ep.meta.dt_secs.max(1e-3)).round().max(1.0);
    let tmp = out.with_extension("mp4.tmp");
    let mut child = std::process::Command::new("ffmpeg")
        .args(["-y", "-loglevel", "error", "-f", "image2pipe", "-framerate"])
        .arg(fps.to_string())
        .args(["-c:v", "png", "-i", "-", "-c:v", "libx264", "-pix_fmt", "yuv420p"])
        .args(["-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", "-f", "mp4"])
        .arg(&tmp)
        .stdin(std::process::Stdio::piped())
        .spawn()
        .context("cannot run ffmpeg (Debian package `ffmpeg`); --format png writes the frames without it")?;
    {
        let stdin = child.stdin.as_mut().context("ffmpeg has no input pipe")?;
        for t in 0..ep.frames.len() {
            let (rgba, w, h) = render(t)?;
            stdin
                .write_all(&png_of(&rgba, w, h)?)
                .context("writing to ffmpeg")?;
        }
    }
    let status = child.wait().context("waiting for ffmpeg")?;
    if !status.success() {
        let _ = std::fs::remove_file(&tmp);
        bail!("ffmpeg failed ({status}) encoding {}", out.display());
    }
    std::fs::rename(&tmp, out).with_context(|| format!("{}", out.display()))?;
    Ok(ep.frames.len())
}
