//! `kubm sim`: the built-in planar tasks. `generate` records the scripted
//! expert's demonstrations, `tasks` lists the tasks, `expert-stats` measures
//! the experts' success rates.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand};

use kubm::recording;
use kubm::sim::{self, Perturbation, SimConfig, tasks::TaskKind};

use super::common::{TaskArg, progress};

#[derive(Subcommand)]
pub enum SimCommand {
    /// Run the scripted expert and record episodes (frames, joints, targets, tracks) to MCAP.
    #[command(
        after_help = "Examples:\n  kubm sim generate --task relocate --episodes 50 --seed 0 --out relocate.mcap\n  \
                            kubm sim generate --task open --episodes 40 --test-fraction 0.2 --out open.mcap\n  \
                            kubm sim generate --task relocate --episodes 10 --perturb object@40 --perturb blackout@60..70 --out perturbed.mcap"
    )]
    Generate(GenerateArgs),
    /// List the built-in tasks with their randomisation ranges and success rules.
    Tasks,
    /// Measure the scripted experts' success rate over many seeds (no frames are rendered).
    #[command(after_help = "Example:\n  kubm sim expert-stats --episodes 100")]
    ExpertStats {
        /// Seeds (episodes) per task.
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Low-pass factor of the expert's commands (0: raw)
        #[arg(long, default_value_t = 0.0)]
        expert_smoothing: f64,
    },
}

#[derive(Args)]
pub struct GenerateArgs {
    #[arg(long, value_enum)]
    task: TaskArg,
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Control steps per episode (20 Hz).
    #[arg(long, default_value_t = 100)]
    steps: usize,
    /// Square camera image size, pixels.
    #[arg(long, default_value_t = 160)]
    image_size: u32,
    /// Share of episodes (the last ones) marked as test, 0 to 1.
    #[arg(long, default_value_t = 0.0)]
    test_fraction: f64,
    /// Perturbation applied in every episode: object@STEP, goal@STEP, blackout@STEP[..END]. Repeatable.
    #[arg(long)]
    perturb: Vec<String>,
    /// Record each episode from its first perturbation on (recovery
    /// demonstrations: the expert's answer to the moved object or goal,
    /// without the jump itself); needs --perturb.
    #[arg(long, requires = "perturb")]
    from_perturbation: bool,
    /// Record no camera frames (joints and tracks only; much faster).
    #[arg(long)]
    no_frames: bool,
    /// Tracked points per frame.
    #[arg(long, default_value_t = 256)]
    points: usize,
    /// Tracker noise, pixels (standard deviation).
    #[arg(long, default_value_t = 0.3)]
    noise_px: f64,
    /// Low-pass factor of the expert's commands, 0 to below 0.99 (0: the
    /// scripted phases switch at once)
    #[arg(long, default_value_t = 0.0)]
    expert_smoothing: f64,
    /// Output MCAP file.
    #[arg(long)]
    out: PathBuf,
}

pub fn run(cmd: SimCommand, quiet: bool) -> Result<()> {
    match cmd {
        SimCommand::Generate(a) => generate(a, quiet),
        SimCommand::Tasks => {
            for t in TaskKind::ALL {
                outln!("{:<9} {}", t.name(), t.describe())?;
            }
            Ok(())
        }
        SimCommand::ExpertStats {
            episodes,
            seed,
            expert_smoothing,
        } => expert_stats(episodes, seed, expert_smoothing, quiet),
    }
}

fn generate(a: GenerateArgs, quiet: bool) -> Result<()> {
    let task = TaskKind::from(a.task);
    let mut cfg = SimConfig::new(task);
    cfg.episodes = a.episodes;
    cfg.seed = a.seed;
    cfg.steps = a.steps;
    cfg.image_px = a.image_size;
    cfg.test_fraction = a.test_fraction;
    cfg.render = !a.no_frames;
    cfg.n_points = a.points;
    cfg.noise_px = a.noise_px;
    cfg.expert_smoothing = a.expert_smoothing;
    cfg.perturbations = a
        .perturb
        .iter()
        .map(|p| Perturbation::parse(p))
        .collect::<Result<_, _>>()?;
    cfg.validate()?;
    let pb = progress(cfg.episodes as u64, quiet, &format!("sim {}", task.name()));
    let mut episodes = sim::generate(&cfg, |i| pb.set_position(i as u64))?;
    pb.finish_and_clear();
    if a.from_perturbation {
        episodes = recovery_parts(episodes)?;
    }
    let mut info = BTreeMap::new();
    info.insert(
        "generator".to_string(),
        format!(
            "kubm sim generate --task {} --episodes {} --seed {} --steps {} --image-size {} --test-fraction {} --points {} --noise-px {}{}{}{}",
            task.name(),
            cfg.episodes,
            cfg.seed,
            cfg.steps,
            cfg.image_px,
            cfg.test_fraction,
            cfg.n_points,
            cfg.noise_px,
            if cfg.render { "" } else { " --no-frames" },
            a.perturb.iter().map(|p| format!(" --perturb {p}")).collect::<String>(),
            if cfg.expert_smoothing > 0.0 {
                format!(" --expert-smoothing {}", cfg.expert_smoothing)
            } else {
                String::new()
            },
        ) + if a.from_perturbation { " --from-perturbation" } else { "" },
    );
    recording::write_recording(&a.out, &episodes, &recording::TopicMap::default(), &info)?;
    if !quiet {
        let ok = episodes.iter().filter(|e| e.meta.success).count();
        let size = std::fs::metadata(&a.out).map(|m| m.len()).unwrap_or(0);
        outln!(
            "wrote {} episodes of {} ({} succeeded, {:.1}%) to {} ({:.2} MB)",
            episodes.len(),
            task.name(),
            ok,
            100.0 * ok as f64 / episodes.len().max(1) as f64,
            a.out.display(),
            size as f64 / 1e6
        )?;
    }
    Ok(())
}

/// Each episode from its first event on; an episode whose perturbation left
/// fewer than two steps cannot teach anything and is refused by name.
fn recovery_parts(episodes: Vec<recording::Episode>) -> Result<Vec<recording::Episode>> {
    episodes
        .into_iter()
        .enumerate()
        .map(|(i, ep)| {
            let start = ep.meta.events.iter().map(|e| e.step).min().ok_or_else(|| {
                anyhow::anyhow!("episode {i}: no perturbation fired, nothing to record from")
            })?;
            let steps = ep.len();
            match ep.from_step(start) {
                Some(part) if part.len() >= 2 => Ok(part),
                _ => anyhow::bail!(
                    "episode {i}: the perturbation at step {start} leaves fewer than 2 of its {steps} steps"
                ),
            }
        })
        .collect()
}

fn expert_stats(episodes: usize, seed: u64, expert_smoothing: f64, quiet: bool) -> Result<()> {
    outln!(
        "{:<9} {:>8} {:>9} {:>8}",
        "task",
        "episodes",
        "succeeded",
        "rate"
    )?;
    for task in TaskKind::ALL {
        let mut cfg = SimConfig::new(task);
        cfg.episodes = episodes;
        cfg.seed = seed;
        cfg.render = false;
        cfg.expert_smoothing = expert_smoothing;
        cfg.validate()?;
        let pb = progress(episodes as u64, quiet, task.name());
        let eps = sim::generate(&cfg, |i| pb.set_position(i as u64))?;
        pb.finish_and_clear();
        let ok = eps.iter().filter(|e| e.meta.success).count();
        outln!(
            "{:<9} {:>8} {:>9} {:>7.1}%",
            task.name(),
            episodes,
            ok,
            100.0 * ok as f64 / episodes.max(1) as f64
        )?;
    }
    Ok(())
}
