//! `kubm eval`: closed-loop runs in the simulator (the expert, K-UBM open
//! loop and with replanning, KODex, the reactive baselines) over tasks and
//! scenarios, with a Markdown report, a CSV of scores, the run's settings and
//! plots.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;

use kubm::eval::closed_loop::{
    ExpertRunner, MonitoredRunner, Policy, PolicyScore, ReactiveRunner, run_episodes, score,
};
use kubm::eval::open_loop::KodexModel;
use kubm::eval::{plot, report};
use kubm::model::{ModelKind, load_model};
use kubm::monitor::MonitorConfig;
use kubm::plan::Planner;
use kubm::plan::reactive::ReactivePolicy;
use kubm::sim::Scenario;
use kubm::sim::tasks::TaskKind;

use super::common::{
    ScenarioArg, TaskArg, command_line, progress, read_monitor_config, write_text,
};

/// The model folders of one task under an evaluation root:
/// `ROOT/<task>/kubm`, `ROOT/<task>/kodex`, `ROOT/<task>/reactive*`, and the
/// K-UBM's monitor settings (`ROOT/<task>/monitor.toml`, see
/// [`kubm::monitor::monitor_toml_of`]). A K-UBM folder given directly serves
/// its own task, with the `monitor.toml` beside or inside it.
struct TaskModels {
    kubm: PathBuf,
    kodex: Option<PathBuf>,
    reactive: Vec<PathBuf>,
    monitor: Option<PathBuf>,
}

fn task_models(root: &Path, task: TaskKind) -> Result<TaskModels> {
    let dir = root.join(task.name());
    if ModelKind::detect(&dir.join("kubm")) == Some(ModelKind::Kubm) {
        let mut reactive: Vec<PathBuf> = std::fs::read_dir(&dir)
            .with_context(|| format!("{}: cannot list", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("reactive"))
                    && ModelKind::detect(p) == Some(ModelKind::Reactive)
            })
            .collect();
        reactive.sort();
        let kodex = dir.join("kodex");
        let kubm = dir.join("kubm");
        return Ok(TaskModels {
            monitor: kubm::monitor::monitor_toml_of(&kubm)?,
            kubm,
            kodex: (ModelKind::detect(&kodex) == Some(ModelKind::Kodex)).then_some(kodex),
            reactive,
        });
    }
    if ModelKind::detect(root) == Some(ModelKind::Kubm) {
        let m = load_model(root)?;
        if m.meta.task == task.name() {
            return Ok(TaskModels {
                kubm: root.to_path_buf(),
                kodex: None,
                reactive: Vec::new(),
                monitor: kubm::monitor::monitor_toml_of(root)?,
            });
        }
        bail!(
            "{}: a model of task `{}`, not `{}`",
            root.display(),
            m.meta.task,
            task.name()
        );
    }
    bail!(
        "{}: no model for task `{}` (expected {}/kubm/model.json)",
        root.display(),
        task.name(),
        dir.display()
    )
}

#[derive(Args)]
pub struct ClosedLoopArgs {
    /// Models: ROOT/<task>/{kubm,kodex,reactive*}/ (and optional monitor.toml),
    /// or one K-UBM folder for its own task.
    #[arg(long)]
    model: PathBuf,
    /// Comma-separated tasks (default: the model's own task for one K-UBM
    /// folder, else relocate,reorient,open).
    #[arg(long, value_enum, value_delimiter = ',')]
    tasks: Vec<TaskArg>,
    /// Episodes per task, scenario and policy.
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// Comma-separated scenarios: nominal, perturb (object moved), perturb-goal, blackout.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "nominal,perturb,blackout"
    )]
    scenario: Vec<ScenarioArg>,
    /// Step at which the perturbation or blackout starts.
    #[arg(long, default_value_t = 15)]
    at: usize,
    /// Steps per episode.
    #[arg(long, default_value_t = 100)]
    steps: usize,
    /// Seed of the evaluation scenes (the demonstrations used 0).
    #[arg(long, default_value_t = 1000)]
    seed: u64,
    /// Replan threshold (overrides monitor.toml).
    #[arg(long)]
    threshold: Option<f64>,
    /// Only K-UBM (and the expert), no baselines.
    #[arg(long)]
    no_baselines: bool,
    /// Folder for report.md, scores.csv, episodes.csv, run.json and the plots.
    #[arg(long)]
    out: PathBuf,
}

pub fn eval_closed_loop(a: ClosedLoopArgs, quiet: bool) -> Result<()> {
    super::common::check_steps(a.steps)?;
    let tasks: Vec<TaskKind> = if !a.tasks.is_empty() {
        a.tasks.iter().map(|&t| t.into()).collect()
    } else if ModelKind::detect(&a.model) == Some(ModelKind::Kubm) {
        let task = load_model(&a.model)?.meta.task;
        let kind = TaskKind::from_name(&task).with_context(|| {
            format!(
                "{}: the model's task `{task}` is not a built-in task; name one with --tasks",
                a.model.display()
            )
        })?;
        vec![kind]
    } else {
        TaskKind::ALL.to_vec()
    };
    let scenarios: Vec<Scenario> = a.scenario.iter().map(|s| s.at(a.at)).collect();
    let started = std::time::Instant::now();
    let mut scores: Vec<PolicyScore> = Vec::new();
    let mut episodes_csv = String::from(report::EPISODES_CSV_HEADER);
    let mut configs = serde_json::Map::new();
    // Every task's models and settings first: a bad file is refused before
    // anything is written.
    let mut setups = Vec::with_capacity(tasks.len());
    for &task in &tasks {
        let models = task_models(&a.model, task)?;
        let kubm_model = load_model(&models.kubm)?;
        let planner = Planner::from_model(&kubm_model)?;
        let mut base = match &models.monitor {
            Some(p) => read_monitor_config(p, kubm_model.meta.d_q)?,
            None => MonitorConfig::default(),
        };
        base.horizon = a.steps;
        let monitor =
            super::common::monitor_settings(base, a.threshold, None, kubm_model.meta.d_q)?;
        let open_cfg = MonitorConfig {
            replan: false,
            replan_on_goal_change: false,
            ..monitor.clone()
        };
        let kodex = match (&models.kodex, a.no_baselines) {
            (Some(d), false) => Some(KodexModel::load(d)?),
            _ => None,
        };
        let reactive: Vec<ReactivePolicy> = if a.no_baselines {
            Vec::new()
        } else {
            models
                .reactive
                .iter()
                .map(|d| ReactivePolicy::load(d).map_err(anyhow::Error::from))
                .collect::<Result<_>>()?
        };
        setups.push((task, models, planner, monitor, open_cfg, kodex, reactive));
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("{}", a.out.display()))?;
    for (task, models, planner, monitor, open_cfg, kodex, reactive) in &setups {
        let task = *task;
        if !quiet {
            eprintln!(
                "{}: {}",
                task.name(),
                super::common::monitor_origin(models.monitor.as_deref())
            );
        }
        configs.insert(
            task.name().into(),
            serde_json::json!({
                "kubm": models.kubm.display().to_string(),
                "kodex": models.kodex.as_ref().map(|p| p.display().to_string()),
                "reactive": models.reactive.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
                "monitor": monitor,
                "monitor_toml": models.monitor.as_ref().map(|p| p.display().to_string()),
            }),
        );
        let mut policies: Vec<Box<dyn Policy + '_>> = vec![
            Box::new(ExpertRunner::new(task)),
            Box::new(MonitoredRunner::new(
                "kubm open loop",
                planner,
                open_cfg.clone(),
            )),
            Box::new(MonitoredRunner::new(
                "kubm + replan",
                planner,
                monitor.clone(),
            )),
        ];
        if let Some(k) = kodex {
            policies.push(Box::new(MonitoredRunner::new(
                "kodex open loop",
                k,
                open_cfg.clone(),
            )));
        }
        for r in reactive {
            for ensemble in [false, true] {
                policies.push(Box::new(ReactiveRunner::new(r, planner, ensemble)));
            }
        }
        for &sc in &scenarios {
            for policy in policies.iter_mut() {
                let label = format!("{} {} {}", task.name(), sc.name(), policy.name());
                let pb = progress(a.episodes as u64, quiet, &label);
                let runs = run_episodes(
                    policy.as_mut(),
                    task,
                    sc,
                    a.episodes,
                    a.seed,
                    a.steps,
                    |i| pb.set_position(i as u64),
                )?;
                pb.finish_and_clear();
                let name = policy.name();
                if let Some(trace) = runs
                    .first()
                    .and_then(|r| r.trace.as_ref())
                    .filter(|_| name == "kubm + replan")
                {
                    let png = a
                        .out
                        .join(format!("trace_{}_{}.png", task.name(), sc.name()));
                    plot::monitor_trace_png(
                        trace,
                        sc.event_step(),
                        &format!(
                            "{} / {}: K-UBM monitor, episode 0 ({} error)",
                            task.name(),
                            sc.name(),
                            trace.config.metric.name()
                        ),
                        &png,
                    )?;
                }
                episodes_csv.push_str(&report::episodes_csv_rows(
                    task.name(),
                    sc.name(),
                    &name,
                    kubm::sim::tasks::goal_error_unit(task),
                    &runs,
                ));
                scores.push(score(&name, task, sc, &runs));
            }
        }
    }
    let md = format!(
        "# Closed-loop evaluation\n\n{} episodes per task, scenario and policy; scenes from seed {}; \
         perturbations and blackouts at step {} of {}; detection window {} steps.\n\n{}",
        a.episodes,
        a.seed,
        a.at,
        a.steps,
        kubm::eval::closed_loop::DETECTION_WINDOW,
        report::scores_markdown(&scores)
    );
    write_text(&a.out.join("report.md"), &md)?;
    write_text(&a.out.join("scores.csv"), &report::scores_csv(&scores))?;
    write_text(&a.out.join("episodes.csv"), &episodes_csv)?;
    let run = serde_json::json!({
        "kubm_version": env!("CARGO_PKG_VERSION"),
        "command": command_line(),
        "seed": a.seed,
        "episodes": a.episodes,
        "steps": a.steps,
        "event_step": a.at,
        "scenarios": scenarios,
        "tasks": configs,
        "scores": scores,
        "secs": started.elapsed().as_secs_f64(),
    });
    write_text(
        &a.out.join("run.json"),
        &serde_json::to_string_pretty(&run)?,
    )?;
    plot::success_png(&scores, &a.out.join("success.png"))?;
    if !quiet {
        outln!("{md}")?;
        outln!(
            "wrote report.md, scores.csv, episodes.csv, run.json and plots to {} in {:.1} s",
            a.out.display(),
            started.elapsed().as_secs_f64()
        )?;
    }
    Ok(())
}
