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
}

pub fn view(a: ViewArgs) -> Result<()> {
    kubm::app::run(a.files, a.model, a.compare_model, a.episode, a.frame)
        .map_err(anyhow::Error::msg)
}
