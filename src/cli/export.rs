//! `kubm export`: one episode with the model's overlays, as an MCAP file that
//! Foxglove draws (tracked and predicted points, residual lines, the monitor's
//! error, threshold and triggers per step).

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;

use kubm::app::data::{load_view_model, predict};
use kubm::monitor::MonitorConfig;
use kubm::recording::{self, TopicMap};

#[derive(Args)]
pub struct ExportArgs {
    /// Output format: mcap (frames, joints, tracks and the overlays as
    /// foxglove_msgs/ImageAnnotations, the monitor as kubm_msgs/MonitorState);
    /// png (a folder of frames with the overlays and the error strip burned in);
    /// mp4 (the same frames as H.264 video, through ffmpeg).
    #[arg(long, default_value = "mcap", value_parser = ["mcap", "png", "mp4"])]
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
    #[arg(long)]
    out: PathBuf,
    /// Topic map (TOML) for bags recorded with other topic names.
    #[arg(long)]
    topic_map: Option<PathBuf>,
}

pub fn export(a: ExportArgs, quiet: bool) -> Result<()> {
    let read_cfg = crate::load_config(a.topic_map.as_deref())?;
    let rec = recording::read_recording(&a.data, &read_cfg)?;
    let count = rec.episodes.len();
    let Some(ep) = rec.episodes.into_iter().nth(a.episode) else {
        bail!(
            "{}: episode {} does not exist (the file has {count})",
            a.data.display(),
            a.episode
        );
    };
    let model = load_view_model(&a.model).map_err(anyhow::Error::msg)?;
    let mut monitor = MonitorConfig::default();
    if let Some(t) = a.threshold {
        monitor.rule.threshold = t;
    }
    if let Some(d) = a.debounce {
        monitor.rule.debounce = d.max(1);
    }
    let pred = predict(&model, &monitor, &ep)
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("{} episode {}", a.data.display(), a.episode))?;
    let fired = kubm::monitor::triggers(&pred.trace.errors, &monitor.rule);
    let overlay = kubm::app::data::overlay(&ep, &pred, &monitor.rule);
    if a.format != "mcap" {
        return export_frames(&a, &ep, &pred, &fired, monitor.rule.threshold, quiet);
    }
    let info = BTreeMap::from([
        ("exported_from".to_string(), a.data.display().to_string()),
        ("exported_episode".to_string(), a.episode.to_string()),
        ("model".to_string(), a.model.display().to_string()),
        ("threshold".to_string(), monitor.rule.threshold.to_string()),
        ("debounce".to_string(), monitor.rule.debounce.to_string()),
    ]);
    recording::write_recording_annotated(
        &a.out,
        &[ep],
        &[Some(overlay)],
        &TopicMap::default(),
        &info,
    )?;
    if !quiet {
        println!(
            "wrote {} ({} steps, {} triggers at threshold {:.3}); open it in Foxglove: image panel on /kubm/camera/image/compressed with annotations /kubm/camera/annotations, plot /kubm/monitor.error",
            a.out.display(),
            pred.trace.errors.len(),
            fired.len(),
            monitor.rule.threshold
        );
    }
    Ok(())
}

/// Renders every frame with its overlays; writes PNGs or pipes them to ffmpeg.
fn export_frames(
    a: &ExportArgs,
    ep: &recording::Episode,
    pred: &kubm::app::data::EpisodePrediction,
    fired: &[usize],
    threshold: f64,
    quiet: bool,
) -> Result<()> {
    use std::io::Write;
    let tracks = ep
        .tracks
        .as_ref()
        .with_context(|| format!("{}: the episode has no tracked points", a.data.display()))?;
    if ep.frames.is_empty() {
        bail!("{}: the episode has no camera frames", a.data.display());
    }
    let render = |t: usize| -> Result<(Vec<u8>, u32, u32)> {
        let overlay = kubm::viz::FrameOverlay {
            tracked_px: tracks.points_at(t),
            visible: tracks.visible_at(t),
            predicted_px: pred.points_px.get(t).map(Vec::as_slice),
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
    if a.format == "png" {
        std::fs::create_dir_all(&a.out).with_context(|| format!("{}", a.out.display()))?;
        for t in 0..ep.frames.len() {
            let (rgba, w, h) = render(t)?;
            let path = a.out.join(format!("frame_{t:04}.png"));
            let tmp = path.with_extension("png.tmp");
            std::fs::write(&tmp, png_of(&rgba, w, h)?)
                .with_context(|| format!("{}", tmp.display()))?;
            std::fs::rename(&tmp, &path).with_context(|| format!("{}", path.display()))?;
        }
        if !quiet {
            println!(
                "wrote {} annotated frames to {}",
                ep.frames.len(),
                a.out.display()
            );
        }
        return Ok(());
    }
    // MP4 through ffmpeg, into a temporary file that is renamed when complete.
    let fps = (1.0 / ep.meta.dt_secs.max(1e-3)).round().max(1.0);
    let tmp = a.out.with_extension("mp4.tmp");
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
        bail!("ffmpeg failed ({status}) encoding {}", a.out.display());
    }
    std::fs::rename(&tmp, &a.out).with_context(|| format!("{}", a.out.display()))?;
    if !quiet {
        println!(
            "wrote {} ({} frames at {fps} fps, H.264)",
            a.out.display(),
            ep.frames.len()
        );
    }
    Ok(())
}
