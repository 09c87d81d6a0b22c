//! `kubm import`: datasets made by other tools turned into kubm recordings
//! (LeRobot v3.0 datasets; point tracks come after with `kubm import-tracks`).

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};

use kubm::recording::lerobot::{ImportOptions, import_dataset};

use super::common::command_line;

#[derive(Subcommand)]
pub enum ImportCommand {
    /// A local LeRobot dataset (codebase version v3.0): state, action, one camera's frames.
    #[command(
        after_help = "Examples:\n  kubm import lerobot ~/datasets/pusht --out pusht.mcap\n  \
                      kubm import lerobot ds --episodes 0-9,20 --camera observation.images.top --out ds.mcap\n  \
                      kubm import lerobot ds --state observation.state --action action --no-camera --out joints.mcap"
    )]
    Lerobot(LerobotArgs),
}

#[derive(Args)]
pub struct LerobotArgs {
    /// The dataset's root folder (the one holding meta/info.json).
    dir: PathBuf,
    /// Output MCAP file.
    #[arg(long)]
    out: PathBuf,
    /// Episodes to import (`episode_index` values): a list of numbers and ranges, e.g. 0-9,20.
    #[arg(long)]
    episodes: Option<String>,
    /// Camera feature to take frames from (video or image); default: the first one.
    #[arg(long, conflicts_with = "no_camera")]
    camera: Option<String>,
    /// Import no frames.
    #[arg(long)]
    no_camera: bool,
    /// Feature holding measured joint positions.
    #[arg(long, default_value = "observation.state")]
    state: String,
    /// Feature holding commanded joint position targets (as many values as the state).
    #[arg(long, default_value = "action")]
    action: String,
    /// Feature holding each episode's goal (the value at its first frame).
    #[arg(long)]
    goal: Option<String>,
    /// Task name for every episode (default: the dataset's task text).
    #[arg(long)]
    task: Option<String>,
}

pub fn run(c: ImportCommand, quiet: bool) -> Result<()> {
    match c {
        ImportCommand::Lerobot(a) => lerobot(a, quiet),
    }
}

fn lerobot(a: LerobotArgs, quiet: bool) -> Result<()> {
    let opts = ImportOptions {
        state_key: a.state,
        action_key: a.action,
        camera_key: a.camera,
        no_camera: a.no_camera,
        goal_key: a.goal,
        episodes: a.episodes.as_deref().map(parse_list).transpose()?,
        task: a.task,
    };
    let (episodes, summary) = import_dataset(&a.dir, &opts)?;
    if episodes.is_empty() {
        bail!("{}: no episodes to import", a.dir.display());
    }
    let info = BTreeMap::from([
        ("generator".to_string(), command_line()),
        ("imported_from".to_string(), a.dir.display().to_string()),
    ]);
    kubm::recording::write_recording(
        &a.out,
        &episodes,
        &kubm::recording::TopicMap::default(),
        &info,
    )
    .with_context(|| format!("writing {}", a.out.display()))?;
    if !quiet {
        outln!(
            "imported {} episodes ({} steps, frames from {}) into {}",
            summary.episodes,
            summary.frames,
            summary.camera.as_deref().unwrap_or("no camera"),
            a.out.display()
        )?;
        for note in &summary.notes {
            outln!("  note: {note}")?;
        }
    }
    Ok(())
}

/// Parses `0-9,20` into the listed numbers, in order, without repeats.
pub fn parse_list(s: &str) -> Result<Vec<usize>> {
    let mut out = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let num = |t: &str| -> Result<usize> {
            t.trim().parse().with_context(|| {
                format!("`{s}`: `{t}` is not a whole number (expected a list such as 0-9,20)")
            })
        };
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b) = (num(a)?, num(b)?);
                if a > b {
                    bail!("`{s}`: range {a}-{b} runs backwards");
                }
                out.extend(a..=b);
            }
            None => out.push(num(part)?),
        }
    }
    if out.is_empty() {
        bail!("`{s}`: no episodes listed (expected a list such as 0-9,20)");
    }
    let mut seen = std::collections::BTreeSet::new();
    out.retain(|e| seen.insert(*e));
    Ok(out)
}
