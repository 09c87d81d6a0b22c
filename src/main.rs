//! The `kubm` command line: parses arguments, calls the library, and decides
//! what to print.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

mod cli;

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
    /// The whole story in one command: train on simulated demonstrations (cached), run a perturbed
    /// closed-loop episode with replanning, write MCAP/MP4/.rrd, open the viewer.
    #[command(
        after_help = "Examples:\n  cargo run --release -- demo\n  kubm demo --task relocate --seed 1003 --threshold 12\n  kubm demo --no-window --out /tmp/demo"
    )]
    Demo(cli::demo::DemoArgs),
    /// The hardware bridge: a reference bridge around the simulator, and streaming plans to a bridge.
    #[command(subcommand)]
    Bridge(cli::bridge::BridgeCommand),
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
    /// Train the flow autoencoder and a K-UBM on the train split of recordings.
    #[command(
        after_help = "Examples:\n  kubm train --data relocate.mcap --out models/relocate\n  \
                            kubm train --config train.toml --data a.mcap b.mcap --out models/ab --epochs 50 --seed 3"
    )]
    Train(TrainArgs),
    /// Roll a trained model out from an episode's initial state and print or write the plan.
    #[command(
        after_help = "Examples:\n  kubm plan --model models/relocate --episode relocate.mcap:45\n  \
                            kubm plan --model models/relocate --episode relocate.mcap:0 --horizon 200 --out plan.csv"
    )]
    Plan(PlanArgs),
    /// Plan once from each episode's start and compare with the demonstration.
    #[command(
        name = "eval-open-loop",
        after_help = "Examples:\n  kubm eval-open-loop --model models/relocate --data relocate.mcap\n  \
                      kubm eval-open-loop --model models/relocate --data relocate.mcap --split all --out eval/relocate"
    )]
    EvalOpenLoop(EvalArgs),
    /// Fit the KODex baseline (polynomial lift V1, V2 or V3, K by least squares).
    #[command(
        name = "train-kodex",
        after_help = "Examples:\n  kubm train-kodex --data relocate.mcap --flow-model models/relocate --lift v2 --out models/relocate_kodex\n  \
                      kubm plan --model models/relocate_kodex --episode relocate.mcap:45"
    )]
    TrainKodex(KodexArgs),
    /// Train the reactive baseline (last two observations -> chunk of C commands).
    #[command(
        name = "train-reactive",
        after_help = "Examples:\n  kubm train-reactive --data relocate.mcap --flow-model models/relocate/kubm --chunk 10 --out models/relocate/reactive-c10"
    )]
    TrainReactive(cli::ReactiveArgs),
    /// Closed-loop runs in the simulator: success, triggers, delays, jerk, time per step.
    #[command(
        after_help = "Examples:\n  kubm eval --model models --tasks relocate,reorient,open --episodes 20 --scenario nominal,perturb,blackout --out results\n  \
                      kubm eval --model models/open/kubm --tasks open --episodes 5 --scenario perturb --threshold 6 --out /tmp/open"
    )]
    Eval(cli::ClosedLoopArgs),
    /// Sweep the replan threshold and debounce; report trigger ratio, false triggers, delay.
    #[command(
        after_help = "Examples:\n  kubm tune --model models/relocate/kubm --nominal nominal.mcap --perturbed perturbed.mcap --out tune/relocate\n  \
                      kubm tune --model models/relocate/kubm --simulate 50 --write-config models/relocate/monitor.toml"
    )]
    Tune(cli::TuneArgs),
    /// The visual debugger: frames with tracked and predicted points, monitor error, threshold tuning.
    #[command(
        after_help = "Examples:\n  kubm view recordings/relocate_sample.mcap --model models/relocate/kubm\n  \
                      xvfb-run kubm view demo/open.mcap --model models/open/kubm"
    )]
    View(ViewArgs),
    /// Write an episode with the model's overlays (predicted points, residuals, monitor): MCAP, .rrd, PNG, MP4.
    #[command(
        after_help = "Examples:\n  kubm export --format mcap --model models/relocate/kubm --data relocate.mcap --episode 45 --out annotated.mcap\n  \
                      kubm export --format rrd --replan --model models/relocate/kubm --data relocate.mcap --episode 45 --out episode.rrd\n  \
                      kubm export --format mp4 --model models/relocate/kubm --data relocate.mcap --episode 45 --out episode.mp4"
    )]
    Export(cli::export::ExportArgs),
    /// Run one closed-loop episode with the monitor and replanning (or replay a recorded one) and send it to Rerun.
    #[command(
        after_help = "Examples:\n  kubm rollout --model models/relocate/kubm --seed 3 --scenario perturb --save-rrd rollout.rrd\n  \
                      kubm rollout --model models/open/kubm --scenario blackout --rerun\n  \
                      kubm rollout --model models/relocate/kubm --data relocate.mcap --episode 45 --save-rrd replay.rrd"
    )]
    Rollout(cli::rollout::RolloutArgs),
}

#[derive(Args)]
struct ViewArgs {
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

#[derive(Args)]
struct KodexArgs {
    /// Recordings to fit on (train-split episodes).
    #[arg(long, required = true, num_args = 1..)]
    data: Vec<PathBuf>,
    /// Model folder to write.
    #[arg(long)]
    out: PathBuf,
    /// Lift: v1, v2 or v3.
    #[arg(long, default_value = "v2")]
    lift: String,
    /// Ridge (Tikhonov) weight of the least squares.
    #[arg(long, default_value_t = 1e-6)]
    ridge: f64,
    /// K-UBM model folder whose flow autoencoder encodes the tracked points;
    /// without it the recordings' external features are used.
    #[arg(long)]
    flow_model: Option<PathBuf>,
    /// Topic map (TOML) for bags recorded with other topic names.
    #[arg(long)]
    topic_map: Option<PathBuf>,
}

#[derive(Args)]
struct EvalArgs {
    /// Model folder written by `kubm train`.
    #[arg(long)]
    model: PathBuf,
    /// Recordings holding the episodes to evaluate.
    #[arg(long, required = true, num_args = 1..)]
    data: Vec<PathBuf>,
    /// Which episodes: test, train or all.
    #[arg(long, default_value = "test")]
    split: String,
    /// Folder for episodes.csv, curves.csv, curves.png, eigenvalues.csv and report.json.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Topic map (TOML) for bags recorded with other topic names.
    #[arg(long)]
    topic_map: Option<PathBuf>,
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

#[derive(Args)]
struct TrainArgs {
    /// Training config (TOML); paper defaults without one.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Recordings to learn from: train-split episodes train, test-split episodes validate.
    #[arg(long, required = true, num_args = 1..)]
    data: Vec<PathBuf>,
    /// Model folder to write.
    #[arg(long)]
    out: PathBuf,
    /// Topic map (TOML) for bags recorded with other topic names.
    #[arg(long)]
    topic_map: Option<PathBuf>,
    /// K-UBM epochs (overrides the config).
    #[arg(long)]
    epochs: Option<usize>,
    /// Flow autoencoder epochs (overrides the config).
    #[arg(long)]
    ae_epochs: Option<usize>,
    #[arg(long)]
    seed: Option<u64>,
    /// Prediction horizon H of the multi-step loss.
    #[arg(long)]
    horizon: Option<usize>,
    #[arg(long)]
    batch_size: Option<usize>,
    /// Visual features: flow (from tracked points) or external (stored in the recording).
    #[arg(long)]
    features: Option<String>,
}

#[derive(Args)]
struct PlanArgs {
    /// Model folder written by `kubm train`.
    #[arg(long)]
    model: PathBuf,
    /// Episode to start from, as FILE:INDEX.
    #[arg(long)]
    episode: String,
    /// Plan steps (default: the episode's length).
    #[arg(long)]
    horizon: Option<usize>,
    /// Write the plan as CSV (step, planned and demonstrated actions).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write the predicted object points as CSV (step, point, x_px, y_px); K-UBM flow models.
    #[arg(long)]
    points_out: Option<PathBuf>,
    /// Topic map (TOML) for bags recorded with other topic names.
    #[arg(long)]
    topic_map: Option<PathBuf>,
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
        Command::Train(a) => train_cmd(a, quiet),
        Command::Plan(a) => plan_cmd(a),
        Command::EvalOpenLoop(a) => eval_cmd(a),
        Command::TrainKodex(a) => kodex_cmd(a, quiet),
        Command::TrainReactive(a) => cli::train_reactive(a, quiet),
        Command::Eval(a) => cli::closed_loop_eval(a, quiet),
        Command::Tune(a) => cli::tune_cmd(a, quiet),
        Command::Export(a) => cli::export::export(a, quiet),
        Command::Rollout(a) => cli::rollout::rollout(a, quiet),
        Command::Demo(a) => cli::demo::demo(a, quiet),
        Command::Bridge(c) => cli::bridge::bridge(c, quiet),
        Command::View(a) => kubm::app::run(a.files, a.model, a.compare_model, a.episode, a.frame)
            .map_err(anyhow::Error::msg),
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

fn train_cmd(a: TrainArgs, quiet: bool) -> Result<()> {
    use kubm::model::{FeatureSource, TrainConfig};
    let mut cfg = match &a.config {
        Some(p) => TrainConfig::load(p)?,
        None => TrainConfig::default(),
    };
    if let Some(e) = a.epochs {
        cfg.kubm.epochs = e;
    }
    if let Some(e) = a.ae_epochs {
        cfg.flow_ae.epochs = e;
    }
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    if let Some(h) = a.horizon {
        cfg.kubm.horizon = h;
    }
    if let Some(b) = a.batch_size {
        cfg.kubm.batch_size = b;
    }
    if let Some(f) = &a.features {
        cfg.features = match f.as_str() {
            "flow" => FeatureSource::Flow,
            "external" => FeatureSource::External,
            other => bail!("--features: unknown source `{other}`; expected flow or external"),
        };
    }
    let read_cfg = load_config(a.topic_map.as_deref())?;
    let mut episodes = Vec::new();
    for f in &a.data {
        episodes.extend(recording::read_recording(f, &read_cfg)?.episodes);
    }
    let summary = train_and_save(&episodes, &a.data, &cfg, &a.out, quiet)?;
    if !quiet {
        println!("{summary}");
    }
    Ok(())
}

/// Trains the flow autoencoder and K-UBM on the train-split `episodes` (the
/// test split validates), with a progress bar, and writes the model folder.
/// Returns a one-line summary.
fn train_and_save(
    episodes: &[recording::Episode],
    data: &[PathBuf],
    cfg: &kubm::model::TrainConfig,
    out: &Path,
    quiet: bool,
) -> Result<String> {
    use kubm::model::{self, FeatureSource, ModelMeta, TrainEvent};
    let train: Vec<&recording::Episode> = episodes
        .iter()
        .filter(|e| e.meta.split == recording::Split::Train)
        .collect();
    let val: Vec<&recording::Episode> = episodes
        .iter()
        .filter(|e| e.meta.split == recording::Split::Test)
        .collect();
    if train.is_empty() {
        bail!(
            "no train-split episodes in {}",
            data.iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let first = train[0];
    let ae_epochs = if cfg.features == FeatureSource::Flow {
        cfg.flow_ae.epochs
    } else {
        0
    };
    let pb = progress(
        (ae_epochs + cfg.kubm.epochs) as u64,
        quiet,
        "flow autoencoder",
    );
    let started = std::time::Instant::now();
    let outcome = model::train(&train, &val, cfg, |ev| match ev {
        TrainEvent::FlowAe(e) => {
            pb.set_message(format!("flow autoencoder: mse {:.3e}", e.loss));
            pb.inc(1);
        }
        TrainEvent::Kubm(e) => {
            let val = e
                .val_loss
                .map(|v| format!(" val {v:.4}"))
                .unwrap_or_default();
            pb.set_message(format!(
                "K-UBM: loss {:.4}{val} rho(K) {:.4}",
                e.train_loss, e.spectral_radius
            ));
            pb.inc(1);
        }
    })?;
    pb.finish_and_clear();
    let d_xi = outcome.d_q + outcome.d_feat + outcome.d_goal;
    let last = outcome.log.last();
    let meta = ModelMeta {
        format: model::checkpoint::MODEL_FORMAT,
        kubm_version: env!("CARGO_PKG_VERSION").into(),
        seed: cfg.seed,
        features: cfg.features,
        kubm: cfg.kubm.clone(),
        flow_ae: (cfg.features == FeatureSource::Flow).then(|| cfg.flow_ae.clone()),
        d_q: outcome.d_q,
        d_feat: outcome.d_feat,
        d_goal: outcome.d_goal,
        d_xi,
        d_z: cfg.kubm.d_z(d_xi),
        scale: outcome.scale,
        image_width_px: first.meta.camera.as_ref().map(|c| c.width_px),
        image_height_px: first.meta.camera.as_ref().map(|c| c.height_px),
        joint_names: first.meta.joints.iter().map(|j| j.name.clone()).collect(),
        task: first.meta.task.clone(),
        dt_secs: first.meta.dt_secs,
        trained_on: data.iter().map(|p| p.display().to_string()).collect(),
        command: std::env::args().collect::<Vec<_>>().join(" "),
        epochs_done: outcome.log.len(),
        final_train_loss: last.map(|e| e.train_loss),
        final_val_loss: last.and_then(|e| e.val_loss),
    };
    model::save_model(out, &outcome, &meta)?;
    if let Some((epoch, loss)) = outcome.diverged {
        bail!(
            "training diverged at epoch {epoch} (loss {loss}); kept the weights of the last good epoch ({}) in {}",
            outcome.log.len(),
            out.display()
        );
    }
    {
        let ae = outcome
            .flow_log
            .last()
            .map(|e| format!("flow autoencoder mse {:.3e}, ", e.loss))
            .unwrap_or_default();
        Ok(format!(
            "trained on {} demos ({} validation) in {:.1} s: {ae}K-UBM loss {:.4}{}, spectral radius {:.4}; wrote {}",
            train.len(),
            val.len(),
            started.elapsed().as_secs_f64(),
            meta.final_train_loss.unwrap_or(f64::NAN),
            meta.final_val_loss
                .map(|v| format!(" (val {v:.4})"))
                .unwrap_or_default(),
            last.map_or(f64::NAN, |e| e.spectral_radius),
            out.display()
        ))
    }
}

/// Parses `FILE:INDEX`.
fn episode_ref(s: &str) -> Result<(PathBuf, usize)> {
    let (file, idx) = s
        .rsplit_once(':')
        .with_context(|| format!("--episode `{s}`: expected FILE:INDEX"))?;
    let idx = idx
        .parse()
        .with_context(|| format!("--episode `{s}`: `{idx}` is not an episode index"))?;
    Ok((PathBuf::from(file), idx))
}

fn plan_cmd(a: PlanArgs) -> Result<()> {
    use kubm::plan::Planner;
    let (file, idx) = episode_ref(&a.episode)?;
    let rec = recording::read_recording(&file, &load_config(a.topic_map.as_deref())?)?;
    let n = rec.episodes.len();
    let ep = rec
        .episodes
        .get(idx)
        .with_context(|| format!("--episode: {} has {n} episodes", file.display()))?;
    let horizon = a.horizon.unwrap_or(ep.len());
    let started = std::time::Instant::now();
    let (plan, names) = if a.model.join(kubm::model::kodex::KODEX_JSON).exists() {
        let m = kubm::eval::open_loop::KodexModel::load(&a.model)?;
        let x0 = m.initial_state(ep)?;
        (m.kodex.plan(&x0, horizon), m.meta.joint_names)
    } else {
        let model = kubm::model::load_model(&a.model)?;
        let planner = Planner::from_model(&model)?;
        let xi0 = kubm::plan::initial_state(&model.meta, &planner, ep)?;
        let plan = planner.plan(&xi0, horizon);
        if let Some(path) = &a.points_out {
            let points = planner
                .plan_points(&plan)
                .context("--points-out: the model has no flow autoencoder")?;
            let mut csv = String::from("step,point,x_px,y_px\n");
            for (t, pts) in points.iter().enumerate() {
                for (k, p) in pts.iter().enumerate() {
                    csv.push_str(&format!("{},{k},{},{}\n", t + 1, p[0], p[1]));
                }
            }
            std::fs::write(path, csv).with_context(|| format!("writing {}", path.display()))?;
        }
        (plan, model.meta.joint_names)
    };
    let secs = started.elapsed().as_secs_f64();
    let names = &names;
    let mut csv = String::from("step");
    for j in names {
        csv.push_str(&format!(",plan_{j}"));
    }
    for j in names {
        csv.push_str(&format!(",demo_{j}"));
    }
    csv.push('\n');
    let mut sq = 0.0;
    let mut count = 0usize;
    for t in 0..horizon {
        csv.push_str(&(t + 1).to_string());
        for v in plan.action(t) {
            csv.push_str(&format!(",{v}"));
        }
        // Plan step t + 1 is the demo's command a_t (the model starts from a_{-1} = q_0).
        if t < ep.len() {
            for (p, d) in plan.action(t).iter().zip(ep.a.row(t)) {
                csv.push_str(&format!(",{d}"));
                sq += (f64::from(*p) - d).powi(2);
                count += 1;
            }
        }
        csv.push('\n');
    }
    match &a.out {
        Some(out) => {
            std::fs::write(out, &csv).with_context(|| format!("writing {}", out.display()))?;
            println!("wrote {horizon} plan steps to {}", out.display());
        }
        None => print!("{csv}"),
    }
    if count > 0 {
        eprintln!(
            "action RMSE vs the demonstration over {} steps: {:.4}; planning took {:.1} us",
            count / names.len().max(1),
            (sq / count as f64).sqrt(),
            secs * 1e6
        );
    }
    Ok(())
}

fn eval_cmd(a: EvalArgs) -> Result<()> {
    use kubm::eval::open_loop::{PERCENTILES, evaluate};
    let split = match a.split.as_str() {
        "test" => Some(recording::Split::Test),
        "train" => Some(recording::Split::Train),
        "all" => None,
        other => bail!("--split: `{other}`; expected test, train or all"),
    };
    use kubm::eval::open_loop::{KodexModel, KubmModel, OpenLoopModel};
    let (model, task): (Box<dyn OpenLoopModel>, String) =
        if a.model.join(kubm::model::kodex::KODEX_JSON).exists() {
            let m = KodexModel::load(&a.model)?;
            let task = format!("{} (KODex {:?})", m.meta.task, m.meta.variant);
            (Box::new(m), task)
        } else {
            let m = KubmModel::new(&kubm::model::load_model(&a.model)?)?;
            let task = m.meta.task.clone();
            (Box::new(m), task)
        };
    let read_cfg = load_config(a.topic_map.as_deref())?;
    let mut episodes = Vec::new();
    for f in &a.data {
        episodes.extend(recording::read_recording(f, &read_cfg)?.episodes);
    }
    let chosen: Vec<(usize, &recording::Episode)> = episodes
        .iter()
        .enumerate()
        .filter(|(_, e)| split.is_none_or(|s| e.meta.split == s))
        .collect();
    if chosen.is_empty() {
        bail!("no {} episodes in the data (try --split all)", a.split);
    }
    let report = evaluate(model.as_ref(), &chosen)?;
    println!(
        "{:>4} {:>5} {:>11} {:>13} {:>13} {:>13} {:>13} {:>10} {:>10}",
        "ep",
        "steps",
        "action_rmse",
        "jerk_arm_plan",
        "jerk_arm_demo",
        "jerk_hand_plan",
        "jerk_hand_demo",
        "pts_px@50",
        "pts_px@100"
    );
    let mut csv = String::from(
        "episode,steps,action_rmse,plan_jerk_arm,demo_jerk_arm,plan_jerk_hand,demo_jerk_hand\n",
    );
    for e in &report.episodes {
        let pt = |i: usize| {
            e.point_rmse_px
                .get(i)
                .map_or("-".to_string(), |v| format!("{v:.2}"))
        };
        println!(
            "{:>4} {:>5} {:>11.4} {:>13.1} {:>13.1} {:>13.1} {:>13.1} {:>10} {:>10}",
            e.index,
            e.steps,
            e.action_rmse,
            e.plan_jerk_arm,
            e.demo_jerk_arm,
            e.plan_jerk_hand,
            e.demo_jerk_hand,
            pt(5),
            pt(10)
        );
        csv.push_str(&format!(
            "{},{},{},{},{},{},{}\n",
            e.index,
            e.steps,
            e.action_rmse,
            e.plan_jerk_arm,
            e.demo_jerk_arm,
            e.plan_jerk_hand,
            e.demo_jerk_hand
        ));
    }
    println!(
        "mean action RMSE: {:.4} over {} episodes",
        report.mean_action_rmse,
        report.episodes.len()
    );
    let mut curves = String::from("percentile,point_rmse_px,feature_cosine\n");
    println!(
        "{:>10} {:>14} {:>14}",
        "percentile", "point_rmse_px", "feature_cos"
    );
    for (i, p) in PERCENTILES.iter().enumerate() {
        let r = report.mean_point_rmse_px.get(i).copied();
        let c = report.mean_feature_cosine.get(i).copied();
        let f = |v: Option<f64>, d: usize| v.map_or("-".to_string(), |v| format!("{v:.d$}"));
        println!("{:>9}% {:>14} {:>14}", p, f(r, 2), f(c, 4));
        curves.push_str(&format!(
            "{p},{},{}\n",
            r.map(|v| v.to_string()).unwrap_or_default(),
            c.map(|v| v.to_string()).unwrap_or_default()
        ));
    }
    let top: Vec<String> = report
        .eigenvalues
        .iter()
        .take(6)
        .map(|(re, im)| format!("{re:.4}{im:+.4}i"))
        .collect();
    println!(
        "spectral radius {:.5}; largest eigenvalues {}",
        report.spectral_radius,
        top.join(", ")
    );
    println!(
        "jerk split: arm/base joints {:?}, the rest hand",
        report.arm_joints
    );
    if let Some(dir) = &a.out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let mut eig = String::from("re,im,modulus\n");
        for (re, im) in &report.eigenvalues {
            eig.push_str(&format!("{re},{im},{}\n", re.hypot(*im)));
        }
        let json = serde_json::to_string_pretty(&report)?;
        for (name, text) in [
            ("episodes.csv", &csv),
            ("curves.csv", &curves),
            ("eigenvalues.csv", &eig),
            ("report.json", &json),
        ] {
            let path = dir.join(name);
            let tmp = dir.join(format!(".{name}.tmp"));
            std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
            std::fs::rename(&tmp, &path).with_context(|| format!("writing {}", path.display()))?;
        }
        let title = format!("{task}: open-loop plans vs {} demos", report.episodes.len());
        kubm::eval::plot::error_curves_png(&report, &title, &dir.join("curves.png"))?;
        println!(
            "wrote episodes.csv, curves.csv, curves.png, eigenvalues.csv and report.json to {}",
            dir.display()
        );
    }
    Ok(())
}

fn kodex_cmd(a: KodexArgs, quiet: bool) -> Result<()> {
    use kubm::model::kodex::{Kodex, KodexMeta, LiftVariant, save_kodex};
    use kubm::model::{FeatureSource, dataset::DemoSet};
    let variant = LiftVariant::parse(&a.lift)
        .with_context(|| format!("--lift: `{}`; expected v1, v2 or v3", a.lift))?;
    let flow = match &a.flow_model {
        Some(dir) => Some(kubm::plan::Planner::from_model(&kubm::model::load_model(
            dir,
        )?)?),
        None => None,
    };
    let read_cfg = load_config(a.topic_map.as_deref())?;
    let mut episodes = Vec::new();
    for f in &a.data {
        for mut ep in recording::read_recording(f, &read_cfg)?.episodes {
            if ep.meta.split == recording::Split::Train {
                let mut feats = recording::Series::new(0);
                for t in 0..ep.len() {
                    let f = kubm::eval::open_loop::kodex_feature(flow.as_ref(), &ep, t)?;
                    if t == 0 {
                        feats = recording::Series::new(f.len());
                    }
                    feats.push(&f.iter().map(|&x| f64::from(x)).collect::<Vec<_>>());
                }
                ep.features = Some(feats);
                episodes.push(ep);
            }
        }
    }
    if episodes.is_empty() {
        bail!("no train-split episodes in the data");
    }
    let refs: Vec<&recording::Episode> = episodes.iter().collect();
    let set = DemoSet::from_episodes(&refs, FeatureSource::External, None)?;
    let scale = set.scale();
    let sequences: Vec<Vec<f64>> = set
        .demos
        .iter()
        .map(|d| {
            set.behavioral_states(d, scale)
                .iter()
                .map(|&v| f64::from(v))
                .collect()
        })
        .collect();
    let started = std::time::Instant::now();
    let model = Kodex::fit(&sequences, set.d_q, set.d_v(), variant, a.ridge, scale)?;
    let pairs: usize = set.demos.iter().map(|d| d.steps - 1).sum();
    let first = &episodes[0];
    let meta = KodexMeta {
        variant,
        n_h: set.d_q,
        n_o: set.d_v(),
        d_feat: set.d_feat,
        d_goal: set.d_goal,
        scale,
        ridge: a.ridge,
        features: if flow.is_some() {
            FeatureSource::Flow
        } else {
            FeatureSource::External
        },
        flow_model: a.flow_model.as_ref().map(|p| p.display().to_string()),
        joint_names: first.meta.joints.iter().map(|j| j.name.clone()).collect(),
        dt_secs: first.meta.dt_secs,
        task: first.meta.task.clone(),
        trained_on: a.data.iter().map(|p| p.display().to_string()).collect(),
        pairs,
    };
    save_kodex(&a.out, &model, &meta)?;
    if !quiet {
        println!(
            "fitted KODex {:?} (lift {}) on {} pairs from {} demos in {:.2} s; wrote {}",
            variant,
            model.dim(),
            pairs,
            episodes.len(),
            started.elapsed().as_secs_f64(),
            a.out.display()
        );
    }
    Ok(())
}
