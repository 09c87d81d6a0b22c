//! A closed-loop run started from the viewer: the model under the monitor
//! with replanning drives the built-in simulator on a background thread
//! (`kubm-sim`), which sends the episode so far after every step, so the
//! viewer shows the run as it goes (paced at the control rate, or as fast as
//! it computes) and keeps it as an episode when it ends.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

use super::data::{EpisodePrediction, ViewEpisode};
use super::state::SimSettings;
use crate::eval::closed_loop::{MonitoredRunner, Scenario, record_run};
use crate::monitor::MonitorConfig;
use crate::plan::Planner;
use crate::sim::tasks::TaskKind;

/// What the run thread sends.
pub enum LiveUpdate {
    /// The episode up to the latest step.
    Step(ViewEpisode),
    /// The whole run (or why it failed).
    Done(Result<ViewEpisode, String>),
}

/// A run in progress.
pub struct LiveRun {
    pub rx: Receiver<LiveUpdate>,
    stop: Arc<AtomicBool>,
    /// Where the run sits in the session's episodes, once its first step arrived.
    pub index: Option<usize>,
}

impl LiveRun {
    /// Asks the thread to stop after the current step (the steps so far are kept).
    pub fn stop(&self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// The name a run goes by in the episode browser (and exports beside it).
pub fn run_file(s: &SimSettings) -> PathBuf {
    PathBuf::from(format!("sim-{}-{}-seed{}.mcap", s.task, s.scenario, s.seed))
}

/// Starts a run of `planner` with `settings` on its own thread.
pub fn start(
    planner: Planner,
    monitor: MonitorConfig,
    settings: &SimSettings,
    ctx: Option<egui::Context>,
) -> Result<LiveRun, String> {
    let task = TaskKind::from_name(&settings.task).ok_or_else(|| {
        format!(
            "task `{}`: expected relocate, reorient or open",
            settings.task
        )
    })?;
    let scenario = Scenario::parse(&settings.scenario, settings.at).ok_or_else(|| {
        format!(
            "scenario `{}`: expected nominal, perturb, perturb-goal or blackout",
            settings.scenario
        )
    })?;
    let mut cfg = scenario.sim_config(task, 1, settings.seed, settings.steps.max(1));
    cfg.render = true;
    cfg.validate().map_err(|e| e.to_string())?;
    let file = run_file(settings);
    let realtime = settings.realtime;
    let (tx, rx) = channel();
    let stop = Arc::new(AtomicBool::new(false));
    let stop_flag = stop.clone();
    let monitor = MonitorConfig {
        horizon: cfg.steps,
        ..monitor
    };
    std::thread::Builder::new()
        .name("kubm-sim".into())
        .spawn(move || {
            let wake = || {
                if let Some(ctx) = &ctx {
                    ctx.request_repaint();
                }
            };
            let view = |episode, trace| -> Result<ViewEpisode, String> {
                let prediction = EpisodePrediction::from_trace(&planner, trace, &episode, true)?;
                Ok(ViewEpisode {
                    file: file.clone(),
                    index: 0,
                    episode,
                    prediction: Some(prediction),
                    compare: None,
                    stored: false,
                })
            };
            let mut policy = MonitoredRunner::new("kubm + replan", &planner, monitor);
            let started = Instant::now();
            let result = record_run(&mut policy, &cfg, 0, |rec, env, trace| {
                if let Some(trace) = trace
                    && let Ok(v) = view(rec.snapshot(env), trace.clone())
                    && tx.send(LiveUpdate::Step(v)).is_err()
                {
                    // The viewer is gone.
                    return false;
                }
                wake();
                if realtime {
                    let due = Duration::from_secs_f64(rec.len() as f64 * crate::sim::DT_SECS);
                    if let Some(wait) = due.checked_sub(started.elapsed()) {
                        std::thread::sleep(wait);
                    }
                }
                !stop_flag.load(Ordering::Relaxed)
            })
            .map_err(|e| e.to_string())
            .and_then(|run| {
                let trace = run
                    .trace
                    .ok_or_else(|| "the monitored policy kept no trace".to_string())?;
                view(run.episode, trace)
            });
            let _ = tx.send(LiveUpdate::Done(result));
            wake();
        })
        .map_err(|e| format!("cannot start the simulation thread: {e}"))?;
    Ok(LiveRun {
        rx,
        stop,
        index: None,
    })
}
