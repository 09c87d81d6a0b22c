//! `kubm demo`: the whole story on the built-in simulator in one command.
//! Trains a model on demonstrations from the scripted expert unless one is
//! cached, runs a perturbed closed-loop episode under the monitor with
//! replanning, writes it as annotated MCAP, MP4 and `.rrd`, and opens the
//! viewer on it (without a display it says so and stops after the files).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;

use kubm::eval::prediction::{EpisodePrediction, load_view_model};
use kubm::monitor::MonitorConfig;
use kubm::sim::tasks::TaskKind;
use kubm::viz::export::{FrameFormat, write_frames, write_mcap};
use kubm::viz::rerun_log::{self, Sink};

use super::common::{TaskArg, command_line, progress};

#[derive(Args)]
pub struct DemoArgs {
    /// Built-in task: open (the door; the default), relocate or reorient.
    #[arg(long, value_enum, default_value = "open")]
    task: TaskArg,
    #[command(flatten)]
    run: super::rollout::RunArgs,
    /// Replan threshold (px; default: the monitor's default).
    #[arg(long)]
    threshold: Option<f64>,
    /// Folder for the annotated MCAP, MP4 and .rrd of the run.
    #[arg(long, default_value = "kubm-demo")]
    out: PathBuf,
    /// Folder of the cached demonstrations and model (default:
    /// $XDG_CACHE_HOME/kubm/demo or ~/.cache/kubm/demo).
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Train again even if a model is cached.
    #[arg(long)]
    retrain: bool,
    /// Demonstrations to train on (80 % train, 20 % validation).
    #[arg(long, default_value_t = 30)]
    demos: usize,
    /// K-UBM epochs (the flow autoencoder trains for 100).
    #[arg(long, default_value_t = 60)]
    epochs: usize,
    /// Write the files only; do not open the viewer.
    #[arg(long)]
    no_window: bool,
}

fn cache_root(a: &DemoArgs) -> Result<PathBuf> {
    if let Some(c) = &a.cache {
        return Ok(c.clone());
    }
    if let Some(x) = std::env::var_os("XDG_CACHE_HOME").filter(|x| !x.is_empty()) {
        return Ok(PathBuf::from(x).join("kubm/demo"));
    }
    let home =
        std::env::var_os("HOME").context("neither --cache, XDG_CACHE_HOME nor HOME is set")?;
    Ok(PathBuf::from(home).join(".cache/kubm/demo"))
}

/// The cached model for `task`, trained first if there is none.
fn cached_model(a: &DemoArgs, task: TaskKind, quiet: bool) -> Result<PathBuf> {
    let dir = cache_root(a)?.join(format!(
        "{}-{}demos-{}epochs",
        task.name(),
        a.demos,
        a.epochs
    ));
    let model = dir.join("model");
    if !a.retrain && load_view_model(&model).is_ok() {
        if !quiet {
            eprintln!("using the cached model in {}", model.display());
        }
        return Ok(model);
    }
    std::fs::create_dir_all(&dir).with_context(|| format!("{}", dir.display()))?;
    let mut cfg = kubm::sim::SimConfig::new(task);
    cfg.episodes = a.demos.max(2);
    cfg.seed = 0;
    cfg.test_fraction = 0.2;
    cfg.validate()?;
    let pb = progress(cfg.episodes as u64, quiet, "demonstrations");
    let episodes = kubm::sim::generate(&cfg, |_| pb.inc(1))?;
    pb.finish_and_clear();
    let data = dir.join("demos.mcap");
    kubm::recording::write_recording(
        &data,
        &episodes,
        &kubm::recording::TopicMap::default(),
        &std::collections::BTreeMap::from([(
            "command".to_string(),
            format!(
                "kubm sim generate --task {} --episodes {} --seed 0 --test-fraction 0.2",
                task.name(),
                cfg.episodes
            ),
        )]),
    )?;
    if !quiet {
        eprintln!(
            "generated {} {} demonstrations ({}); training (about 1.5 min on 2 cores)",
            episodes.len(),
            task.name(),
            data.display()
        );
    }
    let mut train = kubm::model::TrainConfig::default();
    // Fewer epochs than the paper's 300: smaller batches and a higher rate,
    // so that the autoencoder still beats the mean frame.
    train.flow_ae.epochs = 100;
    train.flow_ae.batch_size = 32;
    train.flow_ae.lr = 1e-2;
    train.kubm.epochs = a.epochs;
    let summary = super::train::train_and_save(&episodes, None, &[data], &train, &model, quiet)?;
    if !quiet {
        eprintln!("{summary}");
    }
    Ok(model)
}

pub fn demo(a: DemoArgs, quiet: bool) -> Result<()> {
    let task = TaskKind::from(a.task);
    let scenario = a.run.scenario();
    let model_dir = cached_model(&a, task, quiet)?;
    let model = load_view_model(&model_dir).map_err(anyhow::Error::msg)?;
    let monitor = super::common::monitor_settings(
        MonitorConfig::default(),
        a.threshold,
        None,
        model.meta.d_q,
    )?;
    let run = super::rollout::simulate(
        &model.planner,
        monitor.clone(),
        task,
        scenario,
        a.run.seed,
        100,
    )?;
    let trace = run.trace.context("the monitored policy kept no trace")?;
    let ep = run.episode;
    if !quiet {
        eprintln!(
            "{} / {} seed {}: {} with {} replans (threshold {:.1} px)",
            task.name(),
            scenario.name(),
            a.run.seed,
            if ep.meta.success {
                "success"
            } else {
                "failure"
            },
            trace.replans.len(),
            monitor.rule.threshold
        );
    }
    let first_replan = trace.replans.first().map(|r| r.step);
    let pred = EpisodePrediction::from_trace(&model.planner, trace, &ep, true)
        .map_err(anyhow::Error::msg)?;
    let written = write_outputs(&a.out, &model_dir, &model.planner, &ep, &pred, &monitor)?;
    if !quiet {
        for (what, path) in &written {
            outln!("{what}: {}", path.display())?;
        }
    }
    if a.no_window {
        return Ok(());
    }
    if !kubm::viz::display_available() {
        outln!(
            "no display (DISPLAY is not set), so the viewer does not open; the files above hold the run (or run under xvfb-run)"
        )?;
        return Ok(());
    }
    open_viewer(&a.out, ep, pred, model, &monitor, first_replan)
}

/// Opens the viewer on the run, a few steps after the first replan.
fn open_viewer(
    out: &Path,
    episode: kubm::recording::Episode,
    prediction: EpisodePrediction,
    model: kubm::eval::prediction::ViewModel,
    monitor: &MonitorConfig,
    first_replan: Option<usize>,
) -> Result<()> {
    use kubm::app::data::{Session, ViewEpisode};
    let session = Session {
        episodes: vec![ViewEpisode {
            file: out.join("rollout.mcap"),
            index: 0,
            episode,
            prediction: Some(prediction),
            compare: None,
            stored: false,
        }],
        model: Some(model),
        compare_model: None,
        warnings: Vec::new(),
    };
    let state = kubm::app::UiState {
        rule: monitor.rule,
        // Open a few steps after the first replan, where the new plan shows.
        frame: first_replan.map_or(0, |s| (s + 3).min(99)),
        ..Default::default()
    };
    kubm::app::run_session(session, state).map_err(anyhow::Error::msg)
}

/// Writes the run as annotated MCAP, MP4 (when ffmpeg is there) and `.rrd`.
fn write_outputs(
    out: &Path,
    model_dir: &Path,
    planner: &kubm::plan::Planner,
    ep: &kubm::recording::Episode,
    pred: &EpisodePrediction,
    monitor: &MonitorConfig,
) -> Result<Vec<(&'static str, PathBuf)>> {
    std::fs::create_dir_all(out).with_context(|| format!("{}", out.display()))?;
    let mut written = Vec::new();
    let mcap = out.join("rollout.mcap");
    let info = std::collections::BTreeMap::from([
        ("model".to_string(), model_dir.display().to_string()),
        ("threshold".to_string(), monitor.rule.threshold.to_string()),
        ("command".to_string(), command_line()),
    ]);
    write_mcap(&mcap, ep, pred, &monitor.rule, &info)?;
    written.push(("annotated MCAP (Foxglove, kubm view)", mcap));
    let rrd = out.join("rollout.rrd");
    rerun_log::write(&Sink::File(&rrd), planner, ep, &pred.monitor)?;
    written.push(("Rerun recording (rerun FILE)", rrd));
    let mp4 = out.join("rollout.mp4");
    match write_frames(&mp4, FrameFormat::Mp4, ep, pred, &monitor.rule) {
        Ok(_) => written.push(("video with overlays (H.264)", mp4)),
        Err(e) => eprintln!("no video: {e:#}"),
    }
    Ok(written)
}
