//! The command line: one module per command group, each with its `Args`;
//! [`Command`] is the clap tree and [`run`] dispatches it. Commands parse
//! their flags, call the library, and decide what to print.

/// `println!` that returns the write's error instead of panicking, so a
/// closed stdout (`kubm info FILE | head -1`) ends the command quietly.
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout(), $($arg)*)
    }};
}

/// `print!` that returns the write's error instead of panicking.
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        write!(std::io::stdout(), $($arg)*)
    }};
}

pub mod bridge;
pub mod closed_loop;
pub mod common;
pub mod demo;
pub mod export;
pub mod import;
pub mod plan;
pub mod progress;
pub mod recording;
pub mod rollout;
pub mod serve;
pub mod sim;
pub mod sweep;
pub mod threads;
pub mod train;
pub mod tune;
pub mod view;

use anyhow::Result;
use clap::Subcommand;

#[derive(Subcommand)]
pub enum Command {
    /// The whole story in one command: train on simulated demonstrations (cached), run a perturbed
    /// closed-loop episode with replanning, write MCAP/MP4/.rrd, open the viewer.
    #[command(
        after_help = "Examples:\n  cargo run --release -- demo\n  kubm demo --task relocate --seed 1003 --threshold 12\n  kubm demo --no-window --out /tmp/demo"
    )]
    Demo(demo::DemoArgs),
    /// The hardware bridge: a reference bridge around the simulator, and streaming plans to a bridge.
    #[command(subcommand)]
    Bridge(bridge::BridgeCommand),
    /// Built-in planar dexterous tasks: generate demonstrations.
    #[command(subcommand)]
    Sim(sim::SimCommand),
    /// Summarise recordings: episodes, duration, topics, joints, success rates.
    #[command(
        after_help = "Examples:\n  kubm info recordings/relocate_sample.mcap\n  kubm info bag.mcap --topic-map topics.toml"
    )]
    Info(recording::InfoArgs),
    /// Import datasets made by other tools (LeRobot v3.0) as kubm recordings.
    #[command(subcommand)]
    Import(import::ImportCommand),
    /// Merge recordings and bags (each cut into episodes by the topic map) into one recording.
    #[command(
        after_help = "Examples:\n  kubm merge episode_*.mcap --topic-map topics.toml --out demos.mcap\n  \
                      kubm merge relocate.mcap reorient.mcap --out both.mcap"
    )]
    Merge(recording::MergeArgs),
    /// Attach point tracks (CoTracker-style .npz/.npy) to an episode of a recording.
    #[command(
        name = "import-tracks",
        after_help = "Examples:\n  kubm import-tracks --recording demo.mcap --episode 0 --tracks tracks.npz --out demo_tracked.mcap\n  \
                      kubm import-tracks --recording bag.mcap --topic-map topics.toml --episode 0 \\\n      --tracks tracks.npy --visibility visibility.npy --out bag_tracked.mcap"
    )]
    ImportTracks(recording::ImportArgs),
    /// Train the flow autoencoder and a K-UBM on the train split of recordings.
    #[command(
        after_help = "Examples:\n  kubm train --data relocate.mcap --out models/relocate\n  \
                            kubm train --config train.toml --data a.mcap b.mcap --out models/ab --epochs 50 --seed 3"
    )]
    Train(train::TrainArgs),
    /// Roll a trained model out from an episode's initial state and print or write the plan.
    #[command(
        after_help = "Examples:\n  kubm plan --model models/relocate --episode relocate.mcap:45\n  \
                            kubm plan --model models/relocate --episode relocate.mcap:0 --horizon 200 --out plan.csv"
    )]
    Plan(plan::PlanArgs),
    /// Plan once from each episode's start and compare with the demonstration.
    #[command(
        name = "eval-open-loop",
        after_help = "Examples:\n  kubm eval-open-loop --model models/relocate --data relocate.mcap\n  \
                      kubm eval-open-loop --model models/relocate --data relocate.mcap --split all --out eval/relocate"
    )]
    EvalOpenLoop(plan::OpenLoopArgs),
    /// Fit the KODex baseline (polynomial lift V1, V2 or V3, K by least squares).
    #[command(
        name = "train-kodex",
        after_help = "Examples:\n  kubm train-kodex --data relocate.mcap --flow-model models/relocate --lift v2 --out models/relocate_kodex\n  \
                      kubm plan --model models/relocate_kodex --episode relocate.mcap:45"
    )]
    TrainKodex(train::KodexArgs),
    /// Refit a trained K-UBM's Koopman matrix by least squares on its own lift (one-step, ridge)
    #[command(
        after_help = "Example:\n  kubm refit-koopman --model models/relocate/kubm --data relocate.mcap --out models/relocate_refit"
    )]
    RefitKoopman(train::RefitArgs),
    /// Train the reactive baseline (last two observations -> chunk of C commands).
    #[command(
        name = "train-reactive",
        after_help = "Examples:\n  kubm train-reactive --data relocate.mcap --flow-model models/relocate/kubm --chunk 10 --out models/relocate/reactive-c10"
    )]
    TrainReactive(train::ReactiveArgs),
    /// Closed-loop runs in the simulator: success, triggers, delays, jerk, time per step.
    #[command(
        name = "eval",
        after_help = "Examples:\n  kubm eval --model models --tasks relocate,reorient,open --episodes 20 --scenario nominal,perturb,blackout --out results\n  \
                      kubm eval --model models/open/kubm --tasks open --episodes 5 --scenario perturb --threshold 6 --out /tmp/open"
    )]
    EvalClosedLoop(closed_loop::ClosedLoopArgs),
    /// Seed sweeps: plan a campaign (tasks x seeds x variants), run its entries (a local pool,
    /// Slurm or Ray), collect mean +- std tables.
    #[command(subcommand)]
    Sweep(sweep::SweepCommand),
    /// Sweep the replan threshold and debounce; report trigger ratio, false triggers, delay.
    #[command(
        after_help = "Examples:\n  kubm tune --model models/relocate/kubm --nominal nominal.mcap --perturbed perturbed.mcap --out tune/relocate\n  \
                      kubm tune --model models/relocate/kubm --simulate 50 --write-config models/relocate/monitor.toml"
    )]
    Tune(tune::TuneArgs),
    /// The visual debugger: frames with tracked and predicted points, monitor error, threshold tuning.
    #[command(
        after_help = "Examples:\n  kubm view recordings/relocate_sample.mcap --model models/relocate/kubm\n  \
                      xvfb-run kubm view demo/open.mcap --model models/open/kubm"
    )]
    View(view::ViewArgs),
    /// The visual debugger as a web page: the viewer compiled to WebAssembly with these recordings and models.
    #[command(
        after_help = "Examples:\n  kubm serve recordings --model models/relocate/kubm\n  \
                      kubm serve a.mcap b.mcap --listen 127.0.0.1:0\n  \
                      kubm serve recordings --listen 0.0.0.0:8080 --public"
    )]
    Serve(serve::ServeArgs),
    /// Write an episode with the model's overlays (predicted points, residuals, monitor): MCAP, .rrd, PNG, MP4;
    /// or a recording as a LeRobot v3.0 dataset.
    #[command(
        after_help = "Examples:\n  kubm export --format mcap --model models/relocate/kubm --data relocate.mcap --episode 45 --out annotated.mcap\n  \
                      kubm export --format rrd --replan --model models/relocate/kubm --data relocate.mcap --episode 45 --out episode.rrd\n  \
                      kubm export --format mp4 --model models/relocate/kubm --data relocate.mcap --episode 45 --out episode.mp4\n  \
                      kubm export --format lerobot --data relocate.mcap --out datasets/relocate"
    )]
    Export(export::ExportArgs),
    /// Run one closed-loop episode with the monitor and replanning (or replay a recorded one) and send it to Rerun.
    #[command(
        after_help = "Examples:\n  kubm rollout --model models/relocate/kubm --seed 3 --scenario perturb --save-rrd rollout.rrd\n  \
                      kubm rollout --model models/open/kubm --scenario blackout --rerun\n  \
                      kubm rollout --model models/relocate/kubm --data relocate.mcap --episode 45 --save-rrd replay.rrd"
    )]
    Rollout(rollout::RolloutArgs),
}

/// Runs a parsed command.
pub fn run(command: Command, quiet: bool) -> Result<()> {
    match command {
        Command::Sim(c) => sim::run(c, quiet),
        Command::Info(a) => recording::info(a),
        Command::Import(c) => import::run(c, quiet),
        Command::Merge(a) => recording::merge(a, quiet),
        Command::ImportTracks(a) => recording::import_tracks(a, quiet),
        Command::Train(a) => train::train(a, quiet),
        Command::TrainKodex(a) => train::train_kodex(a, quiet),
        Command::RefitKoopman(a) => train::refit_koopman(a, quiet),
        Command::TrainReactive(a) => train::train_reactive(a, quiet),
        Command::Plan(a) => plan::plan(a, quiet),
        Command::EvalOpenLoop(a) => plan::eval_open_loop(a, quiet),
        Command::EvalClosedLoop(a) => closed_loop::eval_closed_loop(a, quiet),
        Command::Tune(a) => tune::tune(a, quiet),
        Command::Sweep(c) => sweep::run(c, quiet),
        Command::Export(a) => export::export(a, quiet),
        Command::Rollout(a) => rollout::rollout(a, quiet),
        Command::Demo(a) => demo::demo(a, quiet),
        Command::Bridge(c) => bridge::run(c, quiet),
        Command::View(a) => view::view(a),
        Command::Serve(a) => serve::serve(a),
    }
}
