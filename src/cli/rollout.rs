//! `kubm rollout`: one closed-loop episode of K-UBM with the monitor and
//! replanning in the simulator, or the monitor replayed over a recorded
//! episode, sent to Rerun (a viewer, or an `.rrd` file); see [`kubm::viz::rerun_log`].

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;

use kubm::eval::closed_loop::{MonitoredRunner, RecordedRun, record_run};
use kubm::eval::tune::replay_monitor;
use kubm::monitor::MonitorConfig;
use kubm::plan::Planner;
use kubm::recording::ReadConfig;
use kubm::sim::Scenario;
use kubm::sim::tasks::TaskKind;
use kubm::viz::rerun_log::{self, Sink};

use super::common::{ScenarioArg, TaskArg, check_steps, monitor_settings, read_episode};

/// The scene of a closed-loop run in the simulator.
#[derive(Args)]
pub struct RunArgs {
    /// Scene seed (episode 0 of this seed; the demonstrations use seed 0).
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    #[arg(long, value_enum, default_value = "perturb")]
    pub scenario: ScenarioArg,
    /// Step of the perturbation or blackout.
    #[arg(long, default_value_t = 15)]
    pub at: usize,
}

impl RunArgs {
    pub fn scenario(&self) -> Scenario {
        self.scenario.at(self.at)
    }
}

#[derive(Args)]
pub struct RolloutArgs {
    /// K-UBM model folder (a `monitor.toml` beside or inside it sets the
    /// monitor).
    #[arg(long)]
    model: PathBuf,
    /// Built-in task (default: the model's task).
    #[arg(long, value_enum)]
    task: Option<TaskArg>,
    #[command(flatten)]
    run: RunArgs,
    #[arg(long, default_value_t = 100)]
    steps: usize,
    /// Replan threshold (the monitor metric's unit; default: monitor.toml's or 8 px).
    #[arg(long)]
    threshold: Option<f64>,
    /// Replay this recording instead of simulating: the monitor (with
    /// replanning) runs over the recorded frames, the recorded commands are
    /// what was executed.
    #[arg(long, conflicts_with_all = ["task", "scenario"])]
    data: Option<PathBuf>,
    /// Episode of --data.
    #[arg(long, default_value_t = 0, requires = "data")]
    episode: usize,
    /// Write an .rrd file instead of streaming.
    #[arg(long, conflicts_with = "rerun")]
    save_rrd: Option<PathBuf>,
    /// Stream to a Rerun viewer (spawned if none is running).
    #[arg(long)]
    rerun: bool,
}

pub fn rollout(a: RolloutArgs, quiet: bool) -> Result<()> {
    let loaded = kubm::model::load_model(&a.model)?;
    let planner = Planner::from_model(&loaded)?;
    check_steps(a.steps)?;
    let (base, monitor_toml) = super::common::model_monitor(&a.model, loaded.meta.d_q)?;
    let base = MonitorConfig {
        horizon: a.steps,
        ..base
    };
    let monitor = monitor_settings(base, a.threshold, None, loaded.meta.d_q)?;
    if !quiet {
        eprintln!("{}", super::common::monitor_origin(monitor_toml.as_deref()));
    }
    let sink = match (&a.save_rrd, a.rerun) {
        (Some(path), _) => Sink::File(path),
        (None, true) => Sink::Viewer,
        (None, false) => bail!("give --save-rrd FILE or --rerun"),
    };
    let (run, what) = match &a.data {
        Some(data) => {
            let ep = read_episode(data, a.episode, &ReadConfig::default())?;
            let trace = replay_monitor(&planner, &monitor, &ep)
                .with_context(|| format!("{} episode {}", data.display(), a.episode))?;
            let what = format!("{} episode {} (replayed)", data.display(), a.episode);
            (
                RecordedRun {
                    episode: ep,
                    trace: Some(trace),
                },
                what,
            )
        }
        None => {
            let task = match a.task {
                Some(t) => TaskKind::from(t),
                None => TaskKind::from_name(&loaded.meta.task).with_context(|| {
                    format!(
                        "{}: the model's task `{}` is not a built-in task; name one with --task",
                        a.model.display(),
                        loaded.meta.task
                    )
                })?,
            };
            let scenario = a.run.scenario();
            let run = simulate(&planner, monitor, task, scenario, a.run.seed, a.steps)?;
            (
                run,
                format!("{} / {} seed {}", task.name(), scenario.name(), a.run.seed),
            )
        }
    };
    let trace = run
        .trace
        .as_ref()
        .context("the monitored policy kept no trace")?;
    rerun_log::write(&sink, &planner, &run.episode, trace)?;
    if !quiet {
        outln!(
            "{what}: {} ({} replans); {}",
            if run.episode.meta.success {
                "success"
            } else {
                "failure"
            },
            trace.replans.len(),
            match &a.save_rrd {
                Some(p) => format!("wrote {}", p.display()),
                None => "sent to the Rerun viewer".into(),
            }
        )?;
    }
    Ok(())
}

/// One closed-loop episode of `planner` under the monitor, with frames.
pub fn simulate(
    planner: &Planner,
    monitor: MonitorConfig,
    task: TaskKind,
    scenario: Scenario,
    seed: u64,
    steps: usize,
) -> Result<RecordedRun> {
    let mut cfg = scenario.sim_config(task, 1, seed, steps);
    cfg.render = true;
    cfg.validate()?;
    let mut policy = MonitoredRunner::new("kubm + replan", planner, monitor);
    Ok(record_run(&mut policy, &cfg, 0, |_, _, _| true)?)
}
