//! `kubm export`: one episode with the model's overlays, as an MCAP file that
//! Foxglove draws (tracked and predicted points, residual lines, the monitor's
//! error, threshold and triggers per step).

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;

use kubm::app::data::{load_view_model, predict};
use kubm::monitor::MonitorConfig;
use kubm::recording::{self, Overlay, TopicMap};

#[derive(Args)]
pub struct ExportArgs {
    /// Output format: mcap (frames, joints, tracks and the overlays as
    /// foxglove_msgs/ImageAnnotations, the monitor as kubm_msgs/MonitorState).
    #[arg(long, default_value = "mcap", value_parser = ["mcap"])]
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
    let tracks = ep.tracks.as_ref();
    let overlay = Overlay {
        predicted_px: pred.points_px.clone(),
        monitor: pred
            .trace
            .errors
            .iter()
            .enumerate()
            .map(|(t, &e)| {
                let visible =
                    tracks.map_or(0, |tr| tr.visible_at(t).iter().filter(|&&v| v).count());
                (e, visible as u32, fired.contains(&t))
            })
            .collect(),
        threshold: monitor.rule.threshold,
    };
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
