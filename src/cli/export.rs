//! `kubm export`: one episode with the model's overlays, as an MCAP file that
//! Foxglove draws (tracked, predicted and replanned points, residual lines,
//! the monitor's error, threshold and triggers per step), a Rerun `.rrd`, or
//! frames with the overlays burned in (PNG folder, H.264 MP4).

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};

use kubm::eval::prediction::{load_view_model, predict_with};
use kubm::monitor::MonitorConfig;
use kubm::viz::export::{FrameFormat, write_frames, write_mcap};

use super::common::{monitor_settings, read_config, read_episode};

/// What `kubm export` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ExportFormat {
    Mcap,
    Rrd,
    Png,
    Mp4,
}

#[derive(Args)]
pub struct ExportArgs {
    /// Output format: mcap (frames, joints, tracks and the overlays as
    /// foxglove_msgs/ImageAnnotations, the monitor as kubm_msgs/MonitorState);
    /// rrd (a Rerun recording, as `kubm rollout --data` writes);
    /// png (a folder of frames with the overlays and the error strip burned in);
    /// mp4 (the same frames as H.264 video, through ffmpeg).
    #[arg(long, value_enum, default_value = "mcap")]
    format: ExportFormat,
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
    let read_cfg = read_config(a.topic_map.as_deref())?;
    let ep = read_episode(&a.data, a.episode, &read_cfg)?;
    let model = load_view_model(&a.model).map_err(anyhow::Error::msg)?;
    let monitor = monitor_settings(
        MonitorConfig::default(),
        a.threshold,
        a.debounce,
        model.meta.d_q,
    )?;
    let pred = predict_with(&model, &monitor, &ep, a.replan)
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("{} episode {}", a.data.display(), a.episode))?;
    let rule = monitor.rule;
    let message = match a.format {
        ExportFormat::Mcap => {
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
    };
    if !quiet {
        outln!("{message}")?;
    }
    Ok(())
}
