//! `kubm view`: the visual debugger on recordings, with a model (and a
//! second one to compare with).

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

#[derive(Args)]
pub struct ViewArgs {
    /// Recordings to open.
    files: Vec<PathBuf>,
    /// K-UBM model folder: predicted points, monitor error and plans.
    #[arg(long)]
    model: Option<PathBuf>,
    /// A second model folder shown beside the first (side B: its points,
    /// error trace, triggers and plan).
    #[arg(long, requires = "model")]
    compare_model: Option<PathBuf>,
    /// Episode to show first (index over all opened files).
    #[arg(long)]
    episode: Option<usize>,
    /// Frame to show first.
    #[arg(long)]
    frame: Option<usize>,
    /// Open with the model-health panel shown (loss curves, Koopman modes
    /// along the plan, open-loop error per episode).
    #[arg(long)]
    health: bool,
    /// Render the app once everything is loaded to this PNG and exit (for
    /// docs and tests; needs a display, e.g. `xvfb-run -a kubm view ...`).
    #[arg(long)]
    screenshot: Option<PathBuf>,
    /// Window size in points, WIDTHxHEIGHT (default 1280x800).
    #[arg(long, value_parser = parse_size)]
    size: Option<[f32; 2]>,
    /// Topic map (TOML) for bags recorded with other topic names.
    #[arg(long)]
    topic_map: Option<PathBuf>,
}

/// `WIDTHxHEIGHT` in points, each 200 to 8000.
fn parse_size(s: &str) -> Result<[f32; 2], String> {
    let bad = || format!("`{s}`: expected WIDTHxHEIGHT in points, e.g. 1280x800, each 200 to 8000");
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    let parse = |v: &str| {
        v.trim()
            .parse::<u32>()
            .ok()
            .filter(|v| (200..=8000).contains(v))
            .ok_or_else(bad)
    };
    Ok([parse(w)? as f32, parse(h)? as f32])
}

pub fn view(a: ViewArgs) -> Result<()> {
    let shot = a.screenshot.clone();
    let read = super::common::read_config(a.topic_map.as_deref())?;
    kubm::app::run(kubm::app::ViewOptions {
        files: a.files,
        model: a.model,
        compare_model: a.compare_model,
        episode: a.episode,
        frame: a.frame,
        show_health: a.health,
        screenshot: a.screenshot,
        size: a.size,
        read,
    })
    .map_err(anyhow::Error::msg)?;
    if let Some(p) = shot {
        println!("wrote {}", p.display());
    }
    Ok(())
}
