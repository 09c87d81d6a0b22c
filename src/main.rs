//! The `kubm` command line: parses arguments, calls the library, and decides
//! what to print.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use kubm::recording::{self, ReadConfig, Recording};
use kubm::sim::{self, Perturbation, SimConfig, tasks::TaskKind};

#[derive(Parser)]
#[command(name = "kubm", version, about = "Koopman Unified Behavioral Models for dexterous manipulation", long_about = None)]
struct Cli {
    /// Print only errors.
    #[arg(long, short, global = true)]
    quiet: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Built-in planar dexterous tasks: generate demonstrations.
    #[command(subcommand)]
    Sim(SimCommand),
    /// Summarise recordings: episodes, duration, topics, joints, success rates.
    #[command(
        after_help = "Examples:\n  kubm info recordings/relocate_sample.mcap\n  kubm info bag.mcap --topic-map topics.toml"
    )]
    Info(InfoArgs),
    /// Attach point tracks (CoTracker-style .npz/.npy) to an episode of a recording.
    #[command(
        name = "import-tracks",
        after_help = "Examples:\n  kubm import-tracks --recording demo.mcap --episode 0 --tracks tracks.npz --out demo_tracked.mcap\n  \
                      kubm import-tracks --recording bag.mcap --topic-map topics.toml --episode 0 \\\n      --tracks tracks.npy --visibility visibility.npy --out bag_tracked.mcap"
    )]
    ImportTracks(ImportArgs),
}

#[derive(Subcommand)]
enum SimCommand {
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
    },
}

#[derive(Args)]
struct GenerateArgs {
    /// Task: relocate, reorient or open.
    #[arg(long)]
    task: String,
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
    /// Record no camera frames (joints and tracks only; much faster).
    #[arg(long)]
    no_frames: bool,
    /// Tracked points per frame.
    #[arg(long, default_value_t = 256)]
    points: usize,
    /// Tracker noise, pixels (standard deviation).
    #[arg(long, default_value_t = 0.3)]
    noise_px: f64,
    /// Output MCAP file.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct InfoArgs {
    /// Recordings to summarise.
    #[arg(required = true)]
    files: Vec<PathBuf>,
    /// Topic map (TOML) for bags recorded with other topic names.
    #[arg(long)]
    topic_map: Option<PathBuf>,
    /// Print one line per episode as well.
    #[arg(long)]
    episodes: bool,
}

#[derive(Args)]
struct ImportArgs {
    /// Recording to read.
    #[arg(long)]
    recording: PathBuf,
    /// Topic map (TOML) for bags recorded with other topic names.
    #[arg(long)]
    topic_map: Option<PathBuf>,
    /// Episode index to attach the tracks to.
    #[arg(long, default_value_t = 0)]
    episode: usize,
    /// .npz with `tracks` [T, N, 2] (or [1, T, N, 2]) and `visibility` [T, N], or a .npy of tracks.
    #[arg(long)]
    tracks: PathBuf,
    /// Separate .npy of visibility [T, N] (boolean or score; > 0.5 is visible).
    #[arg(long)]
    visibility: Option<PathBuf>,
    /// Output MCAP file (all episodes, in kubm's layout).
    #[arg(long)]
    out: PathBuf,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let quiet = cli.quiet;
    let result = match cli.command {
        Command::Sim(SimCommand::Generate(a)) => generate(a, quiet),
        Command::Sim(SimCommand::Tasks) => {
            for t in TaskKind::ALL {
                println!("{:<9} {}", t.name(), t.describe());
            }
            Ok(())
        }
        Command::Sim(SimCommand::ExpertStats { episodes, seed }) => {
            expert_stats(episodes, seed, quiet)
        }
        Command::Info(a) => info(a),
        Command::ImportTracks(a) => import_tracks(a, quiet),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn progress(len: u64, quiet: bool, what: &str) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(len);
    if let Ok(style) =
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta}")
    {
        pb.set_style(style.progress_chars("=> "));
    }
    pb.set_message(what.to_string());
    pb
}

fn generate(a: GenerateArgs, quiet: bool) -> Result<()> {
    let Some(task) = TaskKind::from_name(&a.task) else {
        bail!(
            "--task: unknown task `{}`; expected one of relocate, reorient, open",
            a.task
        );
    };
    let mut cfg = SimConfig::new(task);
    cfg.episodes = a.episodes;
    cfg.seed = a.seed;
    cfg.steps = a.steps;
    cfg.image_px = a.image_size;
    cfg.test_fraction = a.test_fraction;
    cfg.render = !a.no_frames;
    cfg.n_points = a.points;
    cfg.noise_px = a.noise_px;
    cfg.perturbations = a
        .perturb
        .iter()
        .map(|p| Perturbation::parse(p))
        .collect::<Result<_, _>>()?;
    cfg.validate()?;
    let pb = progress(cfg.episodes as u64, quiet, &format!("sim {}", task.name()));
    let episodes = sim::generate(&cfg, |i| pb.set_position(i as u64))?;
    pb.finish_and_clear();
    let mut info = BTreeMap::new();
    info.insert(
        "generator".to_string(),
        format!(
            "kubm sim generate --task {} --episodes {} --seed {} --steps {} --image-size {} --test-fraction {} --points {} --noise-px {}{}{}",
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
        ),
    );
    recording::write_recording(&a.out, &episodes, &recording::TopicMap::default(), &info)?;
    if !quiet {
        let ok = episodes.iter().filter(|e| e.meta.success).count();
        let size = std::fs::metadata(&a.out).map(|m| m.len()).unwrap_or(0);
        println!(
            "wrote {} episodes of {} ({} succeeded, {:.1}%) to {} ({:.2} MB)",
            episodes.len(),
            task.name(),
            ok,
            100.0 * ok as f64 / episodes.len().max(1) as f64,
            a.out.display(),
            size as f64 / 1e6
        );
    }
    Ok(())
}

fn expert_stats(episodes: usize, seed: u64, quiet: bool) -> Result<()> {
    println!(
        "{:<9} {:>8} {:>9} {:>8}",
        "task", "episodes", "succeeded", "rate"
    );
    for task in TaskKind::ALL {
        let mut cfg = SimConfig::new(task);
        cfg.episodes = episodes;
        cfg.seed = seed;
        cfg.render = false;
        let pb = progress(episodes as u64, quiet, task.name());
        let eps = sim::generate(&cfg, |i| pb.set_position(i as u64))?;
        pb.finish_and_clear();
        let ok = eps.iter().filter(|e| e.meta.success).count();
        println!(
            "{:<9} {:>8} {:>9} {:>7.1}%",
            task.name(),
            episodes,
            ok,
            100.0 * ok as f64 / episodes.max(1) as f64
        );
    }
    Ok(())
}

fn load_config(topic_map: Option<&Path>) -> Result<ReadConfig> {
    Ok(match topic_map {
        Some(p) => ReadConfig::load(p)?,
        None => ReadConfig::default(),
    })
}

fn info(a: InfoArgs) -> Result<()> {
    let cfg = load_config(a.topic_map.as_deref())?;
    for f in &a.files {
        let rec = recording::read_recording(f, &cfg)?;
        print_info(&rec, a.episodes);
    }
    Ok(())
}

fn print_info(rec: &Recording, per_episode: bool) {
    let size = std::fs::metadata(&rec.path).map(|m| m.len()).unwrap_or(0);
    println!(
        "{} ({:.2} MB, {})",
        rec.path.display(),
        size as f64 / 1e6,
        if rec.native {
            "kubm recording"
        } else {
            "ROS 2 bag"
        }
    );
    if let Some(g) = rec.info.get("generator") {
        println!("  made by: {g}");
    }
    let eps = &rec.episodes;
    let steps: usize = eps.iter().map(|e| e.len()).sum();
    let duration: f64 = eps.iter().map(|e| e.duration_secs()).sum();
    println!(
        "  episodes: {}   steps: {}   duration: {:.1} s",
        eps.len(),
        steps,
        duration
    );
    let mut by_task: BTreeMap<&str, (usize, usize, usize, usize)> = BTreeMap::new();
    for e in eps {
        let entry = by_task.entry(&e.meta.task).or_default();
        entry.0 += 1;
        entry.1 += usize::from(e.meta.success);
        match e.meta.split {
            recording::Split::Train => entry.2 += 1,
            recording::Split::Test => entry.3 += 1,
        }
    }
    for (task, (n, ok, train, test)) in &by_task {
        println!(
            "  task {task}: {n} episodes ({train} train, {test} test), success {ok}/{n} ({:.1}%)",
            100.0 * *ok as f64 / (*n).max(1) as f64
        );
    }
    if let Some(e) = eps.first() {
        println!(
            "  robot: {}   dt: {:.3} s   joints ({}):",
            e.meta.robot,
            e.meta.dt_secs,
            e.d_q()
        );
        for j in &e.meta.joints {
            let lim = match (j.lower, j.upper) {
                (Some(lo), Some(hi)) => format!("[{lo:.3}, {hi:.3}]"),
                _ => "no limits".into(),
            };
            println!("    {:<12} {lim}", j.name);
        }
        if let Some(c) = &e.meta.camera {
            println!(
                "  camera: {}x{} px, fx {:.1} fy {:.1} cx {:.1} cy {:.1}",
                c.width_px, c.height_px, c.fx_px, c.fy_px, c.cx_px, c.cy_px
            );
        }
    }
    println!("  topics:");
    for t in &rec.topics {
        println!(
            "    {:<32} {:<36} {:>7} msgs",
            t.topic, t.schema, t.messages
        );
    }
    if per_episode {
        println!(
            "  {:>4} {:<9} {:<5} {:>5} {:>7} {:>7} {:>6} {:>6}  events",
            "idx", "task", "split", "steps", "secs", "success", "frames", "points"
        );
        for (i, e) in eps.iter().enumerate() {
            let events: Vec<String> = e
                .meta
                .events
                .iter()
                .map(|ev| format!("{}@{}", ev.kind.name(), ev.step))
                .collect();
            println!(
                "  {:>4} {:<9} {:<5} {:>5} {:>7.2} {:>7} {:>6} {:>6}  {}",
                i,
                e.meta.task,
                e.meta.split,
                e.len(),
                e.duration_secs(),
                e.meta.success,
                e.frames.len(),
                e.tracks.as_ref().map_or(0, |t| t.n_points),
                events.join(" ")
            );
        }
    }
}

fn import_tracks(a: ImportArgs, quiet: bool) -> Result<()> {
    let cfg = load_config(a.topic_map.as_deref())?;
    let mut rec = recording::read_recording(&a.recording, &cfg)?;
    let n = rec.episodes.len();
    let Some(ep) = rec.episodes.get_mut(a.episode) else {
        bail!(
            "--episode {}: {} has {n} episodes (0 to {})",
            a.episode,
            a.recording.display(),
            n.saturating_sub(1)
        );
    };
    let tracks = recording::tracks::load_point_tracks(&a.tracks, a.visibility.as_deref())?;
    let (steps, points) = (tracks.steps(), tracks.n_points);
    recording::tracks::attach_tracks(ep, tracks, &a.tracks)?;
    let mut info = rec.info.clone();
    info.insert(
        "imported_tracks".into(),
        format!("episode {} from {}", a.episode, a.tracks.display()),
    );
    recording::write_recording(
        &a.out,
        &rec.episodes,
        &recording::TopicMap::default(),
        &info,
    )
    .with_context(|| format!("writing {}", a.out.display()))?;
    if !quiet {
        println!(
            "attached {points} points x {steps} steps to episode {} and wrote {}",
            a.episode,
            a.out.display()
        );
    }
    Ok(())
}
