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
}

pub fn view(a: ViewArgs) -> Result<()> {
    kubm::app::run(
        a.files,
        a.model,
        a.compare_model,
        a.episode,
        a.frame,
        a.health,
    )
    .map_err(anyhow::Error::msg)
}
