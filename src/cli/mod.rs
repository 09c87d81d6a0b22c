//! The closed-loop commands of the command line: `train-reactive`, `eval`
//! (closed-loop runs in the simulator, with a Markdown/CSV/PNG report) and
//! `tune` (threshold sweeps); exports, rollouts and the demo in their own
//! modules. Kept apart from `main.rs` so each file stays about one thing.

pub mod bridge;
pub mod demo;
pub mod export;
pub mod rerun_log;
pub mod rollout;

/// A `--scenario` value at event step `at`, or an error naming the flag.
pub fn parse_scenario(name: &str, at: usize) -> Result<Scenario> {
    Scenario::parse(name.trim(), at).with_context(|| {
        format!("--scenario: `{name}`; expected nominal, perturb, perturb-goal or blackout")
    })
}

/// A built-in task named by `flag`, or an error naming it.
pub fn parse_task(flag: &str, name: &str) -> Result<TaskKind> {
    TaskKind::from_name(name.trim())
        .with_context(|| format!("{flag}: `{name}`; expected relocate, reorient or open"))
}

/// Episode `index` of a recording, or an error naming the file and how many
/// episodes it has.
pub fn read_episode_with(
    path: &Path,
    index: usize,
    cfg: &recording::ReadConfig,
) -> Result<recording::Episode> {
    let rec = recording::read_recording(path, cfg)?;
    let count = rec.episodes.len();
    rec.episodes.into_iter().nth(index).with_context(|| {
        format!(
            "{}: episode {index} does not exist (the file has {count})",
            path.display()
        )
    })
}

pub fn read_episode(path: &Path, index: usize) -> Result<recording::Episode> {
    read_episode_with(path, index, &recording::ReadConfig::default())
}

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;

use kubm::eval::closed_loop::{
    ExpertRunner, MonitoredRunner, Policy, PolicyScore, ReactiveRunner, Scenario, run_episodes,
    score,
};
use kubm::eval::open_loop::KodexModel;
use kubm::eval::{plot, report, tune};
use kubm::model::reactive::{
    ReactiveConfig, ReactiveDemo, ReactiveMeta, ReactivePolicy, fit_reactive, save_reactive,
};
use kubm::monitor::{ErrorMetric, MonitorConfig};
use kubm::plan::Planner;
use kubm::recording;
use kubm::sim::tasks::TaskKind;

#[derive(Args)]
pub struct ReactiveArgs {
    /// Recordings to learn from (train-split episodes).
    #[arg(long, required = true, num_args = 1..)]
    data: Vec<PathBuf>,
    /// K-UBM model folder whose flow autoencoder encodes the tracked points.
    #[arg(long)]
    flow_model: PathBuf,
    /// Model folder to write.
    #[arg(long)]
    out: PathBuf,
    /// Commands predicted per query (chunk size C).
    #[arg(long, default_value_t = 10)]
    chunk: usize,
    #[arg(long, default_value_t = 300)]
    epochs: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Topic map (TOML) for bags recorded with other topic names.
    #[arg(long)]
    topic_map: Option<PathBuf>,
}

pub fn train_reactive(a: ReactiveArgs, quiet: bool) -> Result<()> {
    let flow = Planner::from_model(&kubm::model::load_model(&a.flow_model)?)?;
    let read_cfg = super::load_config(a.topic_map.as_deref())?;
    let mut demos = Vec::new();
    let mut first: Option<recording::EpisodeMeta> = None;
    for f in &a.data {
        for ep in recording::read_recording(f, &read_cfg)?.episodes {
            if ep.meta.split != recording::Split::Train {
                continue;
            }
            let tracks = ep
                .tracks
                .as_ref()
                .with_context(|| format!("{}: an episode has no tracked points", f.display()))?;
            let mut feature = Vec::new();
            for t in 0..ep.len() {
                feature.extend(
                    flow.flow_feature(tracks.points_at(t))
                        .context("the flow model has no flow autoencoder")?,
                );
            }
            demos.push(ReactiveDemo {
                steps: ep.len(),
                q: ep.q.data.iter().map(|&v| v as f32).collect(),
                feature,
                goal: ep.meta.goal.iter().flatten().map(|&g| g as f32).collect(),
                actions: ep.a.data.iter().map(|&v| v as f32).collect(),
            });
            first.get_or_insert(ep.meta.clone());
        }
    }
    let Some(first) = first else {
        bail!("no train-split episodes in the data");
    };
    let cfg = ReactiveConfig {
        chunk: a.chunk,
        epochs: a.epochs,
        ..ReactiveConfig::default()
    };
    let d_q = first.joints.len();
    let pb = super::progress(a.epochs as u64, quiet, "reactive");
    let started = std::time::Instant::now();
    let fit = fit_reactive(&demos, d_q, flow.d_feat, &cfg, a.seed, |epoch, loss| {
        pb.set_position(epoch as u64);
        pb.set_message(format!("reactive loss {loss:.4}"));
    })?;
    pb.finish_and_clear();
    let meta = ReactiveMeta {
        format: 1,
        kubm_version: env!("CARGO_PKG_VERSION").into(),
        seed: a.seed,
        config: cfg,
        d_q,
        d_feat: flow.d_feat,
        d_goal: first.goal.as_ref().map_or(0, Vec::len),
        input_mean: fit.input_mean.clone(),
        input_std: fit.input_std.clone(),
        output_std: fit.output_std.clone(),
        flow_model: Some(a.flow_model.display().to_string()),
        joint_names: first.joints.iter().map(|j| j.name.clone()).collect(),
        dt_secs: first.dt_secs,
        task: first.task.clone(),
        trained_on: a.data.iter().map(|p| p.display().to_string()).collect(),
        samples: fit.samples,
        final_loss: fit.losses.last().copied().unwrap_or(f64::NAN),
    };
    save_reactive(&a.out, &fit, &meta)?;
    if !quiet {
        println!(
            "trained reactive C={} on {} samples from {} demos in {:.1} s (final loss {:.4}); wrote {}",
            a.chunk,
            fit.samples,
            demos.len(),
            started.elapsed().as_secs_f64(),
            meta.final_loss,
            a.out.display()
        );
    }
    Ok(())
}

/// The model folders of one task under an evaluation root:
/// `ROOT/<task>/kubm`, `ROOT/<task>/kodex`, `ROOT/<task>/reactive*`, and the
/// monitor settings `ROOT/<task>/monitor.toml`. A K-UBM folder given directly
/// serves its own task.
struct TaskModels {
    kubm: PathBuf,
    kodex: Option<PathBuf>,
    reactive: Vec<PathBuf>,
    monitor: Option<PathBuf>,
}

fn task_models(root: &Path, task: TaskKind) -> Result<TaskModels> {
    let dir = root.join(task.name());
    if dir.join("kubm").join("model.json").is_file() {
        let mut reactive: Vec<PathBuf> = std::fs::read_dir(&dir)
            .with_context(|| format!("{}: cannot list", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("reactive"))
                    && p.join(kubm::model::reactive::REACTIVE_JSON).is_file()
            })
            .collect();
        reactive.sort();
        let kodex = dir.join("kodex");
        let monitor = dir.join("monitor.toml");
        return Ok(TaskModels {
            kubm: dir.join("kubm"),
            kodex: kodex.join("kodex.json").is_file().then_some(kodex),
            reactive,
            monitor: monitor.is_file().then_some(monitor),
        });
    }
    if root.join("model.json").is_file() {
        let m = kubm::model::load_model(root)?;
        if m.meta.task == task.name() {
            return Ok(TaskModels {
                kubm: root.to_path_buf(),
                kodex: None,
                reactive: Vec::new(),
                monitor: None,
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

fn read_monitor_config(path: &Path) -> Result<MonitorConfig> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    toml::from_str(&text).with_context(|| format!("{}: not a monitor config", path.display()))
}

fn parse_tasks(s: &str) -> Result<Vec<TaskKind>> {
    s.split(',')
        .map(|t| {
            TaskKind::from_name(t.trim())
                .with_context(|| format!("--tasks: `{t}`; expected relocate, reorient and/or open"))
        })
        .collect()
}

#[derive(Args)]
pub struct ClosedLoopArgs {
    /// Models: ROOT/<task>/{kubm,kodex,reactive*}/ (and optional monitor.toml),
    /// or one K-UBM folder for its own task.
    #[arg(long)]
    model: PathBuf,
    /// Comma-separated tasks.
    #[arg(long, default_value = "relocate,reorient,open")]
    tasks: String,
    /// Episodes per task, scenario and policy.
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// Comma-separated scenarios: nominal, perturb (object moved), perturb-goal, blackout.
    #[arg(long, default_value = "nominal,perturb,blackout")]
    scenario: String,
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
    /// Folder for report.md, scores.csv, run.json and the plots.
    #[arg(long)]
    out: PathBuf,
}

pub fn closed_loop_eval(a: ClosedLoopArgs, quiet: bool) -> Result<()> {
    let tasks = parse_tasks(&a.tasks)?;
    let scenarios: Vec<Scenario> = a
        .scenario
        .split(',')
        .map(|s| parse_scenario(s, a.at))
        .collect::<Result<_>>()?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("{}", a.out.display()))?;
    let started = std::time::Instant::now();
    let mut scores: Vec<PolicyScore> = Vec::new();
    let mut configs = serde_json::Map::new();
    for &task in &tasks {
        let models = task_models(&a.model, task)?;
        let kubm_model = kubm::model::load_model(&models.kubm)?;
        let planner = Planner::from_model(&kubm_model)?;
        let mut monitor = match &models.monitor {
            Some(p) => read_monitor_config(p)?,
            None => MonitorConfig::default(),
        };
        monitor.horizon = a.steps;
        if let Some(t) = a.threshold {
            monitor.rule.threshold = t;
        }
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
        configs.insert(
            task.name().into(),
            serde_json::json!({
                "kubm": models.kubm.display().to_string(),
                "kodex": models.kodex.as_ref().map(|p| p.display().to_string()),
                "reactive": models.reactive.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
                "monitor": monitor,
            }),
        );
        let mut policies: Vec<Box<dyn Policy + '_>> = vec![
            Box::new(ExpertRunner::new(task)),
            Box::new(MonitoredRunner::new(
                "kubm open loop",
                &planner,
                open_cfg.clone(),
            )),
            Box::new(MonitoredRunner::new(
                "kubm + replan",
                &planner,
                monitor.clone(),
            )),
        ];
        if let Some(k) = &kodex {
            policies.push(Box::new(MonitoredRunner::new(
                "kodex open loop",
                k,
                open_cfg.clone(),
            )));
        }
        for r in &reactive {
            for ensemble in [false, true] {
                policies.push(Box::new(ReactiveRunner::new(r, &planner, ensemble)));
            }
        }
        for &sc in &scenarios {
            for policy in policies.iter_mut() {
                let label = format!("{} {} {}", task.name(), sc.name(), policy.name());
                let pb = super::progress(a.episodes as u64, quiet, &label);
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
    write_atomic(&a.out.join("report.md"), &md)?;
    write_atomic(&a.out.join("scores.csv"), &report::scores_csv(&scores))?;
    let run = serde_json::json!({
        "kubm_version": env!("CARGO_PKG_VERSION"),
        "command": std::env::args().collect::<Vec<_>>().join(" "),
        "seed": a.seed,
        "episodes": a.episodes,
        "steps": a.steps,
        "event_step": a.at,
        "scenarios": scenarios,
        "tasks": configs,
        "scores": scores,
        "secs": started.elapsed().as_secs_f64(),
    });
    write_atomic(
        &a.out.join("run.json"),
        &serde_json::to_string_pretty(&run)?,
    )?;
    plot::success_png(&scores, &a.out.join("success.png"))?;
    if !quiet {
        println!("{md}");
        println!(
            "wrote report.md, scores.csv, run.json and plots to {} in {:.1} s",
            a.out.display(),
            started.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

pub(crate) fn write_atomic(path: &Path, text: &str) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text).with_context(|| format!("{}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("{}", path.display()))
}

#[derive(Args)]
pub struct TuneArgs {
    /// K-UBM model folder.
    #[arg(long)]
    model: PathBuf,
    /// Recording of nominal episodes (every episode without a perturbation is used).
    #[arg(long, requires = "perturbed")]
    nominal: Option<PathBuf>,
    /// Recording of perturbed episodes (each with an object_moved or goal_moved event).
    #[arg(long, requires = "nominal")]
    perturbed: Option<PathBuf>,
    /// Instead of recordings: simulate this many nominal and perturbed
    /// episodes, the model following its plan open loop under the monitor.
    #[arg(long, conflicts_with_all = ["nominal", "perturbed"])]
    simulate: Option<usize>,
    /// Perturbation step of simulated episodes.
    #[arg(long, default_value_t = 15)]
    at: usize,
    #[arg(long, default_value_t = 1000)]
    seed: u64,
    /// Error metric: centroid, mean-point or cosine.
    #[arg(long, default_value = "centroid")]
    metric: String,
    /// Comma-separated debounce values to sweep.
    #[arg(long, default_value = "1,2,3,5")]
    debounce: String,
    #[arg(long, default_value_t = 10)]
    cooldown: usize,
    /// Thresholds in the sweep.
    #[arg(long, default_value_t = 60)]
    thresholds: usize,
    /// Largest acceptable false triggers per nominal episode.
    #[arg(long, default_value_t = 0.1)]
    max_false: f64,
    /// Folder for sweep.csv and sweep.png.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write the recommended monitor settings here (TOML, read by `kubm eval`).
    #[arg(long)]
    write_config: Option<PathBuf>,
    /// Topic map (TOML) for bags recorded with other topic names.
    #[arg(long)]
    topic_map: Option<PathBuf>,
}

pub fn tune_cmd(a: TuneArgs, quiet: bool) -> Result<()> {
    let model = kubm::model::load_model(&a.model)?;
    let planner = Planner::from_model(&model)?;
    let metric = ErrorMetric::parse(&a.metric).with_context(|| {
        format!(
            "--metric: `{}`; expected centroid, mean-point or cosine",
            a.metric
        )
    })?;
    let debounces: Vec<usize> = a
        .debounce
        .split(',')
        .map(|d| {
            d.trim()
                .parse::<usize>()
                .ok()
                .filter(|&d| d >= 1)
                .with_context(|| format!("--debounce: `{d}`; expected whole numbers >= 1"))
        })
        .collect::<Result<_>>()?;
    let cfg = MonitorConfig {
        metric,
        replan: false,
        replan_on_goal_change: false,
        ..MonitorConfig::default()
    };
    let (nominal, perturbed) = match (&a.nominal, &a.perturbed, a.simulate) {
        (Some(n), Some(p), None) => {
            let read_cfg = super::load_config(a.topic_map.as_deref())?;
            let traces = |file: &Path, want_event: bool| -> Result<Vec<tune::ErrorTrace>> {
                let rec = recording::read_recording(file, &read_cfg)?;
                let mut out = Vec::new();
                for (i, ep) in rec.episodes.iter().enumerate() {
                    let tr = tune::recorded_trace(&planner, &cfg, ep)
                        .with_context(|| format!("{} episode {i}", file.display()))?;
                    if tr.event_step.is_some() == want_event {
                        out.push(tr);
                    }
                }
                if out.is_empty() {
                    bail!(
                        "{}: no {} episodes",
                        file.display(),
                        if want_event { "perturbed" } else { "nominal" }
                    );
                }
                Ok(out)
            };
            (traces(n, false)?, traces(p, true)?)
        }
        (None, None, Some(n)) => {
            let task = TaskKind::from_name(&model.meta.task).with_context(|| {
                format!(
                    "--simulate: the model's task `{}` is not a built-in task",
                    model.meta.task
                )
            })?;
            let sim = |sc: Scenario| -> Result<Vec<tune::ErrorTrace>> {
                let mut runner = MonitoredRunner::new("kubm", &planner, cfg.clone());
                let runs = run_episodes(&mut runner, task, sc, n, a.seed, 100, |_| {})?;
                Ok(runs
                    .into_iter()
                    .map(|r| tune::ErrorTrace {
                        errors: r.trace.map(|t| t.errors()).unwrap_or_default(),
                        event_step: r.event_step,
                    })
                    .collect())
            };
            (
                sim(Scenario::Nominal)?,
                sim(Scenario::Perturb {
                    step: a.at,
                    goal: false,
                })?,
            )
        }
        _ => bail!("give --nominal and --perturbed recordings, or --simulate N"),
    };
    let all: Vec<tune::ErrorTrace> = nominal.iter().chain(&perturbed).cloned().collect();
    let grid = tune::threshold_grid(&all, a.thresholds);
    let t0 = std::time::Instant::now();
    let points = tune::sweep(&nominal, &perturbed, &grid, &debounces, a.cooldown);
    let sweep_secs = t0.elapsed().as_secs_f64();
    let chosen = tune::recommend(&points, a.max_false);
    if let Some(out) = &a.out {
        std::fs::create_dir_all(out).with_context(|| format!("{}", out.display()))?;
        let mut csv = String::from(
            "threshold,debounce,trigger_ratio,false_triggers_per_episode,early_triggers_per_episode,mean_delay_steps\n",
        );
        for p in &points {
            csv.push_str(&format!(
                "{},{},{},{},{},{}\n",
                p.threshold,
                p.debounce,
                p.trigger_ratio,
                p.false_triggers_per_episode,
                p.early_triggers_per_episode,
                p.mean_delay_steps
                    .map(|d| d.to_string())
                    .unwrap_or_default()
            ));
        }
        write_atomic(&out.join("sweep.csv"), &csv)?;
        plot::sweep_png(
            &points,
            chosen.as_ref(),
            metric.unit(),
            &format!(
                "{}: {} nominal, {} perturbed episodes",
                model.meta.task,
                nominal.len(),
                perturbed.len()
            ),
            &out.join("sweep.png"),
        )?;
    }
    if let (Some(path), Some(c)) = (&a.write_config, &chosen) {
        let mut m = MonitorConfig {
            metric,
            ..MonitorConfig::default()
        };
        m.rule.threshold = c.threshold;
        m.rule.debounce = c.debounce;
        m.rule.cooldown_steps = a.cooldown;
        let text = toml::to_string(&m).context("monitor config to TOML")?;
        write_atomic(path, &text)?;
    }
    if !quiet {
        println!(
            "swept {} thresholds x {} debounce values over {} nominal and {} perturbed episodes in {:.3} ms",
            grid.len(),
            debounces.len(),
            nominal.len(),
            perturbed.len(),
            sweep_secs * 1e3
        );
        match &chosen {
            Some(c) => println!(
                "recommended: threshold {:.3} {} with debounce {}: trigger ratio {:.0} %, {:.2} false triggers per nominal episode, mean delay {} steps \
                 (rule: highest trigger ratio with at most {} false triggers per nominal episode, then shortest delay)",
                c.threshold,
                metric.unit(),
                c.debounce,
                100.0 * c.trigger_ratio,
                c.false_triggers_per_episode,
                c.mean_delay_steps
                    .map_or_else(|| "-".into(), |d| format!("{d:.1}")),
                a.max_false
            ),
            None => println!("no errors to sweep (no visible points in any episode)"),
        }
    }
    Ok(())
}
