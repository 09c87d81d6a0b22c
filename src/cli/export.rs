//! `kubm export`: one episode with the model's overlays, as an MCAP file that
//! Foxglove draws (tracked, predicted and replanned points, residual lines,
//! the monitor's error, threshold and triggers per step), a Rerun `.rrd`, or
//! frames with the overlays burned in (PNG folder, H.264 MP4); or a whole
//! recording as a LeRobot v3.0 dataset.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};

use kubm::eval::prediction::{load_view_model, predict_with};
use kubm::viz::export::{FrameFormat, write_frames, write_mcap};

use super::common::{monitor_settings, read_config, read_episode};

/// What `kubm export` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ExportFormat {
    Mcap,
    Rrd,
    Png,
    Mp4,
    Lerobot,
}

/// The video encoder of `--format lerobot`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum CodecArg {
    Av1,
    H264,
}

#[derive(Args)]
pub struct ExportArgs {
    /// Output format: mcap (frames, joints, tracks and the overlays as
    /// foxglove_msgs/ImageAnnotations, the monitor as kubm_msgs/MonitorState);
    /// rrd (a Rerun recording, as `kubm rollout --data` writes);
    /// png (a folder of frames with the overlays and the error strip burned in);
    /// mp4 (the same frames as H.264 video, through ffmpeg);
    /// lerobot (the recording's episodes, or --episodes, as a LeRobot v3.0
    /// dataset folder with tracked points as a per-frame feature; no model).
    #[arg(long, value_enum, default_value = "mcap")]
    format: ExportFormat,
    /// K-UBM model folder (every format but lerobot; a `monitor.toml` beside
    /// or inside it sets the monitor).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Recording holding the episode (--format lerobot: one or more
    /// recordings, their episodes in order).
    #[arg(long, required = true, num_args = 1..)]
    data: Vec<PathBuf>,
    #[arg(long, default_value_t = 0)]
    episode: usize,
    /// Episodes of --format lerobot (a list such as 0-9,20; default: all).
    #[arg(long)]
    episodes: Option<String>,
    /// Video encoder of --format lerobot: av1 (SVT-AV1, LeRobot's default) or h264.
    #[arg(long, value_enum, default_value = "av1")]
    codec: CodecArg,
    /// Replan threshold of the monitor (its metric's unit; default:
    /// monitor.toml's or 8 px).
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
    let read_cfg = read_config(a.topic_map.as_deref())?;
    if a.format == ExportFormat::Lerobot {
        return export_lerobot(&a, &read_cfg, quiet);
    }
    let Some(model_dir) = &a.model else {
        bail!(
            "--model: --format {:?} draws a model's predictions; give its folder (only --format lerobot needs none)",
            a.format
        );
    };
    let [data] = a.data.as_slice() else {
        bail!(
            "--data: --format {:?} writes one episode of one recording; {} given (only --format lerobot takes several)",
            a.format,
            a.data.len()
        );
    };
    let data = data.clone();
    let ep = read_episode(&data, a.episode, &read_cfg)?;
    let model = load_view_model(model_dir).map_err(anyhow::Error::msg)?;
    let (base, monitor_toml) = super::common::model_monitor(model_dir, model.meta.d_q)?;
    let monitor = monitor_settings(base, a.threshold, a.debounce, model.meta.d_q)?;
    if !quiet {
        eprintln!("{}", super::common::monitor_origin(monitor_toml.as_deref()));
    }
    let pred = predict_with(&model, &monitor, &ep, a.replan)
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("{} episode {}", data.display(), a.episode))?;
    let rule = monitor.rule;
    let message = match a.format {
        ExportFormat::Mcap => {
            let info = BTreeMap::from([
                ("exported_from".to_string(), data.display().to_string()),
                ("exported_episode".to_string(), a.episode.to_string()),
                ("model".to_string(), model_dir.display().to_string()),
                ("threshold".to_string(), rule.threshold.to_string()),
                ("debounce".to_string(), rule.debounce.to_string()),
                (
                    "monitor_toml".to_string(),
                    monitor_toml
                        .as_ref()
                        .map_or_else(String::new, |p| p.display().to_string()),
                ),
            ]);
            let fired = write_mcap(&a.out, &ep, &pred, &rule, &info)?;
            format!(
                "wrote {} ({} steps, {fired} triggers at threshold {:.3}); open it in Foxglove: image panel on /kubm/camera/image/compressed with annotations /kubm/camera/annotations, plot /kubm/monitor.error",
                a.out.display(),
                ep.len(),
                rule.threshold
            )
        }
        ExportFormat::Rrd => {
            kubm::viz::rerun_log::write(
                &kubm::viz::rerun_log::Sink::File(&a.out),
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
        ExportFormat::Png => {
            let n = write_frames(&a.out, FrameFormat::Png, &ep, &pred, &rule)?;
            format!("wrote {n} annotated frames to {}", a.out.display())
        }
        ExportFormat::Mp4 => {
            let n = write_frames(&a.out, FrameFormat::Mp4, &ep, &pred, &rule)?;
            let fps = (1.0 / ep.meta.dt_secs.max(1e-3)).round().max(1.0);
            format!("wrote {} ({n} frames at {fps} fps, H.264)", a.out.display())
        }
        ExportFormat::Lerobot => unreachable!("handled above"),
    };
    if !quiet {
        outln!("{message}")?;
    }
    Ok(())
}

fn export_lerobot(a: &ExportArgs, cfg: &kubm::recording::ReadConfig, quiet: bool) -> Result<()> {
    use kubm::recording::lerobot::{ExportOptions, VideoCodec, export_dataset};
    let mut all = Vec::new();
    for f in &a.data {
        all.extend(kubm::recording::read_recording(f, cfg)?.episodes);
    }
    let count = all.len();
    let names = || {
        a.data
            .iter()
            .map(|f| f.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    };
    let episodes = match &a.episodes {
        None => all,
        Some(list) => {
            let wanted = super::import::parse_list(list).context("--episodes")?;
            if let Some(bad) = wanted.iter().find(|&&e| e >= count) {
                bail!(
                    "--episodes: {} hold {count} episodes (0 to {}), not {bad}",
                    names(),
                    count.saturating_sub(1)
                );
            }
            let mut all: Vec<Option<kubm::recording::Episode>> =
                all.into_iter().map(Some).collect();
            wanted.iter().filter_map(|&e| all[e].take()).collect()
        }
    };
    let opts = ExportOptions {
        codec: match a.codec {
            CodecArg::Av1 => VideoCodec::Av1,
            CodecArg::H264 => VideoCodec::H264,
        },
        ..ExportOptions::default()
    };
    let summary = export_dataset(&episodes, &a.out, &opts)
        .with_context(|| format!("exporting {}", names()))?;
    if !quiet {
        outln!(
            "wrote {} (LeRobot v3.0: {} episodes, {} frames at {} fps, {} video frames, features {})",
            a.out.display(),
            summary.episodes,
            summary.frames,
            summary.fps,
            summary.video_frames,
            summary.features.join(", ")
        )?;
        for note in &summary.notes {
            outln!("  note: {note}")?;
        }
    }
    Ok(())
}
