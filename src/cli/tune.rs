//! `kubm tune`: sweeps the replan threshold and debounce over nominal and
//! perturbed episodes (recordings, or simulated runs) and reports trigger
//! ratio, false triggers and delay; recommends a setting and can write it as
//! `monitor.toml` for `kubm eval`.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;

use kubm::eval::closed_loop::{MonitoredRunner, run_episodes};
use kubm::eval::{plot, tune as sweep};
use kubm::model::load_model;
use kubm::monitor::{ErrorMetric, MonitorConfig, threshold_shape};
use kubm::plan::Planner;
use kubm::recording;
use kubm::sim::Scenario;
use kubm::sim::tasks::TaskKind;

use super::common::{BlendArg, MetricArg, read_config, write_text};

#[derive(Args)]
pub struct TuneArgs {
    /// K-UBM model folder.
    #[arg(long)]
    model: PathBuf,
    /// Recordings of nominal episodes (every episode without a perturbation is used).
    #[arg(long, requires = "perturbed", num_args = 1..)]
    nominal: Vec<PathBuf>,
    /// Recordings of perturbed episodes (each with an object_moved or goal_moved event).
    #[arg(long, requires = "nominal", num_args = 1..)]
    perturbed: Vec<PathBuf>,
    /// Instead of recordings: simulate this many nominal and perturbed
    /// episodes, the model following its plan open loop under the monitor.
    #[arg(long, conflicts_with_all = ["nominal", "perturbed"])]
    simulate: Option<usize>,
    /// Perturbation step of simulated episodes.
    #[arg(long, default_value_t = 15)]
    at: usize,
    /// With --simulate: run the episodes through the bridge at this endpoint
    /// instead of the built-in simulator (a bridge that resets to a seed's
    /// scene, as `kubm bridge eval` needs; plain gRPC on loopback): the same
    /// client, scenes and scoring as `kubm bridge eval`, so give it the
    /// same --seed and --perturb.
    #[arg(long, requires = "simulate")]
    bridge: Option<String>,
    /// Shared secret of the bridge (or KUBM_BRIDGE_TOKEN).
    #[arg(long, env = "KUBM_BRIDGE_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// With --bridge: what the bridge does to each perturbed scene, as
    /// KIND@TICK (object@30, goal@60; repeatable); default object@AT with AT
    /// the --at value.
    #[arg(long, requires = "bridge", value_parser = super::bridge::parse_perturbation)]
    perturb: Vec<kubm::bridge::proto::Perturbation>,
    /// With --bridge: clamp a plan that leaves a limit into it before
    /// sending instead of refusing it (as `kubm bridge eval --clamp`).
    #[arg(long, requires = "bridge")]
    clamp: bool,
    #[arg(long, default_value_t = 1000)]
    seed: u64,
    /// Error metric.
    #[arg(long, value_enum, default_value = "centroid")]
    metric: MetricArg,
    /// Window of the motion metric, steps (`motion_steps`, 1 to 1000).
    #[arg(long, default_value_t = 1)]
    motion_steps: usize,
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
    /// With --simulate: run this many candidate rules per debounce value
    /// closed loop with replanning (as `kubm eval` does) and recommend from
    /// those figures; 0 keeps the plan-once sweep's recommendation.
    #[arg(long, default_value_t = 6)]
    verify: usize,
    /// With --simulate and --verify: also run the recommended rule closed loop
    /// with a periodic replan every this many steps (comma-separated), and
    /// keep the period whose success (mean of nominal and perturbed) is
    /// highest when it is at least --periodic-min-gain above the rule alone's
    /// and neither scenario's success falls; "0" tries none.
    #[arg(long, default_value = "5,10")]
    periodic: String,
    /// Least gain in mean success (0 to 1) for a periodic replan (or, with
    /// --replan-from-start auto, the regrasp replan) to be kept.
    #[arg(long, default_value_t = 0.1)]
    periodic_min_gain: f64,
    /// With --simulate and --verify: replan as a regrasp (`replan_from_start`:
    /// re-encode from the skill's first joints and the current view, join
    /// where that plan comes closest). auto: run the candidate rules closed
    /// loop that way too and keep it, with its own rule, when its mean
    /// success is at least --periodic-min-gain higher and neither scenario's
    /// falls; on: always (its best rule); off: never.
    #[arg(long, value_enum, default_value = "auto")]
    replan_from_start: Choice,
    /// Let the threshold grow along the episode as the nominal runs' error
    /// does (`threshold_shape`: per step the 90 % quantile of the nominal
    /// errors, non-decreasing, divided by its end value, at least 0.25).
    /// auto: sweep and run the rules closed loop both ways and keep the one
    /// the recommendation rule picks; on: only shaped; off: one threshold
    /// throughout, as in the paper.
    #[arg(long, value_enum, default_value = "auto")]
    threshold_shape: Choice,
    /// With --simulate and --verify: whether the recommendation replans on
    /// triggers. auto: run the kept rule once more without replanning (the
    /// plan alone, its triggers only recorded) and keep replanning when its
    /// mean of nominal and perturbed success is above the plan alone's;
    /// otherwise write `replan = false` (monitor only); on: always replan;
    /// off: monitor only. A monitor-only recommendation takes its rule from
    /// every candidate run again the way it will run (the plan alone,
    /// triggers recorded), by the same rule: the highest trigger ratio within
    /// --max-false.
    #[arg(long, value_enum, default_value = "auto")]
    replan: Choice,
    /// What the recommendation maximises among the rules run closed loop
    /// within --max-false: detection (the highest trigger ratio, then the
    /// shortest delay; a replan period or the regrasp replan kept when it adds
    /// --periodic-min-gain of success), or success (the highest mean of
    /// nominal and perturbed success over every rule, period and replan mode
    /// run; then the trigger ratio). Either way --replan auto then checks it
    /// against the plan alone.
    #[arg(long, value_enum, default_value = "detection")]
    objective: Objective,
    /// With --simulate and --verify: splice blend lengths to try (steps over
    /// which the commands move onto each new plan; comma-separated, 0 to
    /// 1000). Each replan period runs with each and is judged at its best;
    /// when no period is kept, the kept settings run once per length. The
    /// best is the highest mean of nominal and perturbed success within
    /// --max-false, of those that tie the longest, whose commands are the
    /// smoothest. The candidate rules blend over the default's 10 steps.
    #[arg(long, default_value = "10,20,40")]
    blend_steps: String,
    /// How every closed-loop run's splices blend onto a new plan, written as
    /// `splice.blend` (smooth: from the old plan's course; min-jerk: from the
    /// last commands' motion straight to the new plan's).
    #[arg(long, value_enum, default_value = "smooth")]
    blend_shape: BlendArg,
    /// With --simulate and --verify: the most RMS arm jerk the settings kept
    /// to replan with may have, as a ratio of the plan alone's on the same
    /// scenes: R for nominal and perturbed runs, or R_NOMINAL,R_PERTURBED
    /// (each finite and at least 1). Periods and blends above it are not
    /// chosen; when the kept settings stay above it at every blend, the
    /// recommendation monitors only (with --replan on, tune stops instead).
    /// Unset: no limit.
    #[arg(long, requires = "simulate", value_parser = parse_jerk_ratio)]
    max_jerk_ratio: Option<(f64, f64)>,
    /// Folder for sweep.csv and sweep.png.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write the recommended monitor settings here (TOML, read by `kubm eval`;
    /// the settings tune does not choose are those of the model's
    /// `monitor.toml`, beside or inside its folder, which its runs use too).
    #[arg(long)]
    write_config: Option<PathBuf>,
    /// Topic map (TOML) for bags recorded with other topic names.
    #[arg(long)]
    topic_map: Option<PathBuf>,
}

/// Where tune's closed-loop episodes run.
enum Episodes {
    /// The built-in simulator: the model's task, this many scenes per scenario.
    Sim { task: TaskKind, episodes: usize },
    /// A bridge that resets.
    Bridge(Box<super::bridge::BridgeEpisodes>),
}

impl Episodes {
    /// Scenes per scenario.
    fn count(&self) -> usize {
        match self {
            Self::Sim { episodes, .. } => *episodes,
            Self::Bridge(b) => b.episodes(),
        }
    }

    /// Where the episodes ran, for the report.
    fn place(&self) -> String {
        match self {
            Self::Sim { .. } => String::new(),
            Self::Bridge(b) => format!(" through the bridge ({})", b.perturbation()),
        }
    }

    /// The plan-once error traces of the nominal or perturbed scenes, and the
    /// plan alone's RMS arm jerk over them (the mean over episodes).
    fn traces(
        &self,
        planner: &Planner,
        cfg: &MonitorConfig,
        a: &TuneArgs,
        perturbed: bool,
        quiet: bool,
    ) -> Result<(Vec<sweep::ErrorTrace>, f64)> {
        let label = if perturbed {
            "plan-once runs, perturbed"
        } else {
            "plan-once runs, nominal"
        };
        let bar = super::common::progress(self.count() as u64, quiet, label);
        let runs = match self {
            Self::Sim { task, episodes } => {
                let scenario = if perturbed {
                    Scenario::Perturb {
                        step: a.at,
                        goal: false,
                    }
                } else {
                    Scenario::Nominal
                };
                let mut runner = MonitoredRunner::new("kubm", planner, cfg.clone());
                run_episodes(&mut runner, *task, scenario, *episodes, a.seed, 100, |_| {
                    bar.inc(1)
                })?
            }
            Self::Bridge(b) => b.run(planner, cfg, perturbed, |_| bar.inc(1))?,
        };
        bar.finish_and_clear();
        let jerk_arm = runs.iter().map(|r| r.jerk_arm).sum::<f64>() / runs.len().max(1) as f64;
        let traces = runs
            .into_iter()
            .map(|r| sweep::ErrorTrace {
                errors: r.trace.map(|t| t.errors()).unwrap_or_default(),
                event_step: r.event_step,
            })
            .collect();
        Ok((traces, jerk_arm))
    }

    /// Each rule run closed loop on `base`, nominal and perturbed.
    fn verify(
        &self,
        planner: &Planner,
        base: &MonitorConfig,
        a: &TuneArgs,
        rules: &[(f64, usize)],
        progress: impl FnMut(usize),
    ) -> Result<Vec<sweep::VerifiedPoint>> {
        Ok(match self {
            Self::Sim { task, episodes } => sweep::verify_closed_loop(
                planner,
                base,
                *task,
                rules,
                *episodes,
                a.seed,
                a.at,
                base.horizon,
                progress,
            )?,
            Self::Bridge(b) => sweep::verify_rules(
                base,
                rules,
                |cfg, perturbed| b.score(planner, cfg, perturbed),
                progress,
            )?,
        })
    }
}

/// The rules swept with one threshold shape (empty: one threshold throughout).
struct Family {
    shape: Vec<f64>,
    grid_len: usize,
    points: Vec<sweep::SweepPoint>,
    /// Candidates to run closed loop.
    rules: Vec<(f64, usize)>,
}

impl Family {
    /// 1 with a threshold shape, 0 without (the `shaped` column of the CSVs).
    fn shaped(&self) -> u8 {
        u8::from(!self.shape.is_empty())
    }
}

/// What tune's recommendation maximises.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Objective {
    Detection,
    Success,
}

/// Whether tune uses a replanning option: tried and kept when it pays, always, or never.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Choice {
    Auto,
    On,
    Off,
}

/// A comma-separated list of whole numbers from 0 to `max` given as `flag`,
/// each once, in order.
fn whole_numbers(text: &str, flag: &str, max: usize) -> Result<Vec<usize>> {
    let mut out = Vec::new();
    for v in text.split(',').map(str::trim).filter(|v| !v.is_empty()) {
        let n: usize =
            v.parse().ok().filter(|&n| n <= max).with_context(|| {
                format!("{flag}: `{v}`; expected whole numbers from 0 to {max}")
            })?;
        if !out.contains(&n) {
            out.push(n);
        }
    }
    Ok(out)
}

/// `--periodic`: replan periods of 1 to 100 000 steps; `0` alone for none.
fn periods(text: &str) -> Result<Vec<usize>> {
    let mut out = whole_numbers(text, "--periodic", 100_000)?;
    out.retain(|&p| p > 0);
    Ok(out)
}

/// `--blend-steps`: one or more blend lengths of 0 to 1000 steps.
fn blend_lengths(text: &str) -> Result<Vec<usize>> {
    let out = whole_numbers(text, "--blend-steps", 1000)?;
    if out.is_empty() {
        bail!("--blend-steps: expected at least one blend length, e.g. 10,20,40");
    }
    Ok(out)
}

/// `--max-jerk-ratio`: R, or R_NOMINAL,R_PERTURBED, each finite and >= 1.
fn parse_jerk_ratio(text: &str) -> Result<(f64, f64), String> {
    let ratio = |v: &str| {
        v.trim()
            .parse::<f64>()
            .ok()
            .filter(|r| r.is_finite() && *r >= 1.0)
            .ok_or_else(|| {
                format!(
                    "`{v}`: expected a finite ratio >= 1 of the plan alone's RMS arm jerk \
                     (R, or R_NOMINAL,R_PERTURBED)"
                )
            })
    };
    match text.split_once(',') {
        Some((n, p)) => Ok((ratio(n)?, ratio(p)?)),
        None => ratio(text).map(|r| (r, r)),
    }
}

/// An RMS arm jerk to three significant figures: the arm's jerk scale
/// differs by task and model, from thousandths on a tiny model to tens.
fn jerk(value: f64) -> String {
    if !value.is_finite() || value == 0.0 {
        return format!("{value}");
    }
    let digits = (2 - value.abs().log10().floor() as i32).clamp(0, 12) as usize;
    format!("{value:.digits$}")
}

/// The sweep's own settings: a grid of 2 to 10 000 thresholds and a finite
/// false-trigger limit.
fn check_sweep(a: &TuneArgs) -> Result<()> {
    if !(2..=10_000).contains(&a.thresholds) {
        bail!(
            "--thresholds {}: expected 2 to 10000 thresholds in the sweep",
            a.thresholds
        );
    }
    if !(a.max_false.is_finite() && a.max_false >= 0.0) {
        bail!(
            "--max-false {}: expected a finite number of false triggers per episode >= 0",
            a.max_false
        );
    }
    Ok(())
}

/// The settings tune's runs start from: the model's own `monitor.toml`
/// (its rate limit, splice search, visibility floor and replan state, which
/// are the robot's and not tune's to choose), with every setting tune does
/// choose at kubm's default and the 100 steps of `kubm eval`'s episodes.
fn tune_base(file: &MonitorConfig) -> MonitorConfig {
    let d = MonitorConfig::default();
    MonitorConfig {
        metric: d.metric,
        motion_steps: d.motion_steps,
        rule: d.rule,
        threshold_shape: d.threshold_shape,
        replan: d.replan,
        replan_every_steps: d.replan_every_steps,
        replan_from_start: d.replan_from_start,
        horizon: d.horizon,
        splice: kubm::monitor::SpliceConfig {
            blend_steps: d.splice.blend_steps,
            blend: d.splice.blend,
            ..file.splice.clone()
        },
        ..file.clone()
    }
}

pub fn tune(a: TuneArgs, quiet: bool) -> Result<()> {
    check_sweep(&a)?;
    let periodic = periods(&a.periodic)?;
    let blends = blend_lengths(&a.blend_steps)?;
    if !(a.periodic_min_gain.is_finite() && (0.0..=1.0).contains(&a.periodic_min_gain)) {
        bail!(
            "--periodic-min-gain {}: expected a number from 0 to 1",
            a.periodic_min_gain
        );
    }
    let model = load_model(&a.model)?;
    let planner = Planner::from_model(&model)?;
    let (file, file_path) = super::common::model_monitor(&a.model, planner.d_q)?;
    let base = tune_base(&file);
    if !quiet {
        eprintln!(
            "{} (tune chooses the rule, metric, period, regrasp, shape and blend; the rest as there)",
            super::common::monitor_origin(file_path.as_deref())
        );
    }
    let metric = ErrorMetric::from(a.metric);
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
        motion_steps: a.motion_steps,
        replan: false,
        replan_on_goal_change: false,
        ..base.clone()
    };
    cfg.validate(planner.d_q)
        .map_err(|e| anyhow::anyhow!("--motion-steps {}: {e}", a.motion_steps))?;
    let mut episodes: Option<Episodes> = None;
    // The plan alone's RMS arm jerk, nominal and perturbed (simulated runs).
    let mut plan_alone_jerk: Option<(f64, f64)> = None;
    let from_files = !a.nominal.is_empty() && !a.perturbed.is_empty();
    let (nominal, perturbed) = match (from_files, a.simulate) {
        (true, None) => {
            let read_cfg = read_config(a.topic_map.as_deref())?;
            let traces = |files: &[PathBuf], want_event: bool| -> Result<Vec<sweep::ErrorTrace>> {
                let mut out = Vec::new();
                for file in files {
                    let rec = recording::read_recording(file, &read_cfg)?;
                    for (i, ep) in rec.episodes.iter().enumerate() {
                        let tr = sweep::recorded_trace(&planner, &cfg, ep)
                            .with_context(|| format!("{} episode {i}", file.display()))?;
                        if tr.event_step.is_some() == want_event {
                            out.push(tr);
                        }
                    }
                }
                if out.is_empty() {
                    let names: Vec<String> =
                        files.iter().map(|f| f.display().to_string()).collect();
                    bail!(
                        "{}: no {} episodes ({})",
                        names.join(", "),
                        if want_event { "perturbed" } else { "nominal" },
                        if want_event {
                            "a perturbed episode has an object_moved or goal_moved event, as \
                             `kubm sim generate --perturb object@40` records"
                        } else {
                            "a nominal episode has no object_moved or goal_moved event"
                        }
                    );
                }
                Ok(out)
            };
            (traces(&a.nominal, false)?, traces(&a.perturbed, true)?)
        }
        (false, Some(n)) => {
            let env = match &a.bridge {
                Some(endpoint) => {
                    let token = a.token.as_deref().with_context(|| {
                        format!("--bridge {endpoint}: give --token (or KUBM_BRIDGE_TOKEN)")
                    })?;
                    let perturb = if a.perturb.is_empty() {
                        vec![super::bridge::parse_perturbation(&format!("object@{}", a.at))
                            .map_err(|e| anyhow::anyhow!("--at {}: {e}", a.at))?]
                    } else {
                        a.perturb.clone()
                    };
                    Episodes::Bridge(Box::new(super::bridge::BridgeEpisodes::new(
                            endpoint,
                            token,
                            &model.meta,
                            a.clamp,
                            n,
                            a.seed,
                            perturb,
                        )?,
                    ))
                }
                None => Episodes::Sim {
                    task: TaskKind::from_name(&model.meta.task).with_context(|| {
                        format!(
                            "--simulate: the model's task `{}` is not a built-in task (--bridge runs the episodes through a bridge)",
                            model.meta.task
                        )
                    })?,
                    episodes: n,
                },
            };
            let (nominal, nominal_jerk) = env.traces(&planner, &cfg, &a, false, quiet)?;
            let (perturbed, perturbed_jerk) = env.traces(&planner, &cfg, &a, true, quiet)?;
            plan_alone_jerk = Some((nominal_jerk, perturbed_jerk));
            episodes = Some(env);
            (nominal, perturbed)
        }
        _ => bail!("give --nominal and --perturbed recordings, or --simulate N"),
    };
    let env = episodes.as_ref();
    let jerk_budget = a
        .max_jerk_ratio
        .zip(plan_alone_jerk)
        .map(|((rn, rp), (n, p))| sweep::JerkBudget {
            nominal: rn * n,
            perturbed: rp * p,
        });
    let jerk_ok = |p: &sweep::VerifiedPoint| jerk_budget.is_none_or(|b| b.admits(p));
    // The runs (period or blend, figures) within the jerk budget.
    let admitted = |runs: &[(usize, sweep::VerifiedPoint)]| -> Vec<(usize, sweep::VerifiedPoint)> {
        runs.iter().filter(|(_, p)| jerk_ok(p)).copied().collect()
    };
    let all: Vec<sweep::ErrorTrace> = nominal.iter().chain(&perturbed).cloned().collect();
    // One threshold throughout, and/or one that grows as the nominal error does.
    let shape = match a.threshold_shape {
        Choice::Off => Vec::new(),
        _ => threshold_shape(nominal.iter().map(|t| t.errors.as_slice())),
    };
    let shapes: Vec<Vec<f64>> = match a.threshold_shape {
        Choice::On if !shape.is_empty() => vec![shape],
        Choice::Auto if !shape.is_empty() => vec![Vec::new(), shape],
        _ => vec![Vec::new()],
    };
    let t0 = std::time::Instant::now();
    let families: Vec<Family> = shapes
        .into_iter()
        .map(|shape| {
            let grid = sweep::threshold_grid_shaped(&all, a.thresholds, &shape);
            let points =
                sweep::sweep_shaped(&nominal, &perturbed, &grid, &debounces, a.cooldown, &shape);
            let rules = sweep::candidates(&points, a.max_false, a.verify);
            Family {
                shape,
                grid_len: grid.len(),
                points,
                rules,
            }
        })
        .collect();
    let sweep_secs = t0.elapsed().as_secs_f64();
    // The plan-once choice over both families.
    let all_points: Vec<sweep::SweepPoint> = families
        .iter()
        .flat_map(|f| f.points.iter().copied())
        .collect();
    let chosen: Option<(&Family, sweep::SweepPoint)> = sweep::recommend(&all_points, a.max_false)
        .and_then(|c| {
            families
                .iter()
                .find(|f| f.points.contains(&c))
                .map(|f| (f, c))
        });
    // Plan-once figures propose; closed-loop runs with replanning decide.
    let mut live = MonitorConfig {
        metric,
        motion_steps: a.motion_steps,
        ..base.clone()
    };
    live.rule.cooldown_steps = a.cooldown;
    live.splice.blend = a.blend_shape.into();
    // `rules` run closed loop on `base`, with a progress bar when `label` names one.
    let run_closed_loop = |base: &MonitorConfig,
                           on: &Episodes,
                           rules: &[(f64, usize)],
                           label: Option<&str>|
     -> Result<Vec<sweep::VerifiedPoint>> {
        let bar = label.map(|l| super::common::progress(rules.len() as u64, quiet, l));
        let v = on.verify(&planner, base, &a, rules, |_| {
            if let Some(b) = &bar {
                b.inc(1);
            }
        })?;
        if let Some(b) = bar {
            b.finish_and_clear();
        }
        Ok(v)
    };
    let shaped = |shape: &[f64]| MonitorConfig {
        threshold_shape: shape.to_vec(),
        ..live.clone()
    };
    // Every family's candidates closed loop: (family, figures).
    let mut verified: Option<Vec<(usize, sweep::VerifiedPoint)>> = None;
    if let Some(on) = env.filter(|_| a.verify > 0 && chosen.is_some()) {
        let mut v = Vec::new();
        for (i, f) in families.iter().enumerate() {
            let label = if f.shape.is_empty() {
                "closed-loop runs"
            } else {
                "closed-loop runs, shaped threshold"
            };
            let runs = run_closed_loop(&shaped(&f.shape), on, &f.rules, Some(label))?;
            v.extend(runs.into_iter().map(|p| (i, p)));
        }
        verified = Some(v);
    }
    let verified_choice: Option<(usize, sweep::VerifiedPoint)> =
        verified.as_deref().and_then(|v| {
            let points: Vec<sweep::VerifiedPoint> = v.iter().map(|(_, p)| *p).collect();
            let c = sweep::recommend_verified(&points, a.max_false)?;
            v.iter().find(|(_, p)| *p == c).copied()
        });
    // The family the rule comes from, and its shape.
    let mut family_at = verified_choice
        .map(|(i, _)| i)
        .or(chosen.and_then(|(f, _)| families.iter().position(|g| std::ptr::eq(g, f))))
        .unwrap_or(0);
    let live = shaped(&families[family_at].shape);
    let verified_choice = verified_choice.map(|(_, p)| p);
    let rule = verified_choice
        .map(|v| (v.threshold, v.debounce))
        .or(chosen.map(|(_, c)| (c.threshold, c.debounce)));
    // The rule kept, beside a periodic replan with each blend length: a
    // period is kept when, at its best blend, it pays on both.
    let default_blend = live.splice.blend_steps;
    // (period, blend, figures) of every run; (period, figures) and (period,
    // blend) at each period's best blend.
    let mut periodic_all: Vec<(usize, usize, sweep::VerifiedPoint)> = Vec::new();
    let mut periodic_runs = Vec::new();
    let mut periodic_blend: Vec<(usize, usize)> = Vec::new();
    if let (Some(on), Some(choice)) = (env, verified_choice) {
        for &every in &periodic {
            let mut at_blends = Vec::new();
            for &b in &blends {
                let mut base = MonitorConfig {
                    replan_every_steps: every,
                    ..live.clone()
                };
                base.splice.blend_steps = b;
                let v = run_closed_loop(&base, on, &[(choice.threshold, choice.debounce)], None)?;
                at_blends.extend(v.into_iter().map(|p| (b, p)));
            }
            // Over the budget at every blend: the default's, else the first.
            let best = sweep::recommend_blend(&admitted(&at_blends), a.max_false)
                .or_else(|| {
                    at_blends
                        .iter()
                        .find(|(b, _)| *b == default_blend)
                        .or(at_blends.first())
                        .map(|(b, _)| *b)
                })
                .and_then(|b| at_blends.iter().find(|(s, _)| *s == b).copied());
            if let Some((b, p)) = best {
                periodic_runs.push((every, p));
                periodic_blend.push((every, b));
            }
            periodic_all.extend(at_blends.into_iter().map(|(b, p)| (every, b, p)));
        }
    }
    let every_steps = verified_choice
        .and_then(|c| sweep::recommend_period(&c, &admitted(&periodic_runs), a.periodic_min_gain));
    // The regrasp replan, with its own rule from the same candidates, beside
    // the best of the above.
    // (family, figures); with the success objective every family's candidates.
    let mut regrasp_runs: Vec<(usize, sweep::VerifiedPoint)> = Vec::new();
    let mut regrasp = None;
    // The family and period the periodic and regrasp rows ran with.
    let (periodic_family, regrasp_every) = (family_at, every_steps.unwrap_or(0));
    if let (Some(on), Some(choice)) = (env, verified_choice)
        && a.replan_from_start != Choice::Off
    {
        for (i, f) in families.iter().enumerate() {
            if a.objective == Objective::Detection && i != family_at {
                continue;
            }
            let base = MonitorConfig {
                replan_from_start: true,
                replan_every_steps: regrasp_every,
                ..shaped(&f.shape)
            };
            let runs = run_closed_loop(&base, on, &f.rules, Some("closed-loop runs, regrasp"))?;
            regrasp_runs.extend(runs.into_iter().map(|p| (i, p)));
        }
        let current = every_steps
            .and_then(|e| periodic_runs.iter().find(|(p, _)| *p == e))
            .map_or(choice, |(_, p)| *p);
        let own: Vec<sweep::VerifiedPoint> = regrasp_runs
            .iter()
            .filter(|(i, _)| *i == family_at)
            .map(|(_, p)| *p)
            .collect();
        regrasp = sweep::recommend_verified(&own, a.max_false).filter(|r| {
            a.replan_from_start == Choice::On
                || sweep::recommend_period(&current, &[(1, *r)], a.periodic_min_gain).is_some()
        });
    }
    let mut rule = regrasp.map(|r| (r.threshold, r.debounce)).or(rule);
    // The figures of what is kept, and of the plan alone under the same rule:
    // replanning is kept only where it wins against not replanning.
    let mut kept = regrasp
        .or_else(|| {
            every_steps.and_then(|e| periodic_runs.iter().find(|(p, _)| *p == e).map(|(_, p)| *p))
        })
        .or(verified_choice);
    let mut every_steps = every_steps;
    // The success objective: of every closed-loop row with replanning within
    // the false-trigger budget, the highest mean of nominal and perturbed
    // success (then the higher trigger ratio, then fewer false triggers).
    if a.objective == Objective::Success {
        let pool: Vec<(usize, usize, bool, sweep::VerifiedPoint)> = verified
            .iter()
            .flatten()
            .map(|(i, p)| (*i, 0, false, *p))
            .chain(
                periodic_runs
                    .iter()
                    .map(|(e, p)| (periodic_family, *e, false, *p)),
            )
            .chain(
                regrasp_runs
                    .iter()
                    .map(|(i, p)| (*i, regrasp_every, true, *p)),
            )
            .collect();
        let best = pool
            .iter()
            .filter(|(.., p)| p.false_triggers_per_episode <= a.max_false + 1e-12)
            .max_by(|x, y| {
                x.3.mean_success()
                    .total_cmp(&y.3.mean_success())
                    .then(x.3.trigger_ratio.total_cmp(&y.3.trigger_ratio))
                    .then(
                        y.3.false_triggers_per_episode
                            .total_cmp(&x.3.false_triggers_per_episode),
                    )
            });
        if let Some(&(i, every, from_start, p)) = best {
            family_at = i;
            every_steps = (every > 0).then_some(every);
            regrasp = from_start.then_some(p);
            rule = Some((p.threshold, p.debounce));
            kept = Some(p);
        }
    }
    // The splice's blend length: a kept period's own (chosen above), or
    // the kept settings run once per length; the other rows above blend over
    // the default's.
    let mut blend_steps = default_blend;
    // (blend, figures) of the kept settings.
    let mut blend_runs: Vec<(usize, sweep::VerifiedPoint)> = Vec::new();
    let kept_period = every_steps.filter(|_| regrasp.is_none());
    if let Some(e) = kept_period {
        if let Some(&(_, b)) = periodic_blend.iter().find(|(p, _)| *p == e) {
            blend_steps = b;
        }
        blend_runs = periodic_all
            .iter()
            .filter(|(p, ..)| *p == e)
            .map(|(_, b, p)| (*b, *p))
            .collect();
    } else if let (Some(on), Some(k)) = (env, kept)
        && a.replan != Choice::Off
    {
        let kept_base = MonitorConfig {
            replan_every_steps: every_steps.unwrap_or(0),
            replan_from_start: regrasp.is_some(),
            ..shaped(&families[family_at].shape)
        };
        for &b in &blends {
            if b == default_blend {
                blend_runs.push((b, k));
                continue;
            }
            let mut base = kept_base.clone();
            base.splice.blend_steps = b;
            let runs = run_closed_loop(&base, on, &[(k.threshold, k.debounce)], None)?;
            blend_runs.extend(runs.into_iter().map(|p| (b, p)));
        }
        if let Some(b) = sweep::recommend_blend(&admitted(&blend_runs), a.max_false) {
            blend_steps = b;
            kept = blend_runs.iter().find(|(s, _)| *s == b).map(|(_, p)| *p);
        }
    }
    // How the blend rows are labelled: the family, period and regrasp they ran with.
    let blend_label = (
        families[family_at].shaped(),
        every_steps.unwrap_or(0),
        u8::from(regrasp.is_some()),
    );
    let family = &families[family_at];
    let live = shaped(&family.shape);
    let mut plan_alone = None;
    if let (Some(on), Some(k)) = (env, kept)
        && a.replan == Choice::Auto
    {
        let base = MonitorConfig {
            replan: false,
            ..live.clone()
        };
        plan_alone = run_closed_loop(&base, on, &[(k.threshold, k.debounce)], None)?
            .into_iter()
            .next();
    }
    // How the plan alone's row is labelled: the family, period and regrasp it
    // was compared with.
    let (plan_alone_family, alone_every, alone_start) = (
        family_at,
        every_steps.unwrap_or(0),
        u8::from(regrasp.is_some()),
    );
    // The settings kept to replan with (their blend chosen) are above the
    // jerk budget, or closed-loop rows ran and none was kept.
    let over_jerk =
        jerk_budget.is_some() && verified.is_some() && kept.is_none_or(|k| !jerk_ok(&k));
    if over_jerk && a.replan == Choice::On {
        bail!(
            "--replan on: no closed-loop setting that replans is within --max-jerk-ratio {} \
             (of the plan alone's RMS arm jerk {} nominal / {} perturbed); \
             raise the ratio, try longer --blend-steps, or let --replan auto monitor only",
            a.max_jerk_ratio
                .map_or_else(String::new, |(n, p)| format!("{n},{p}")),
            jerk(plan_alone_jerk.map_or(f64::NAN, |j| j.0)),
            jerk(plan_alone_jerk.map_or(f64::NAN, |j| j.1)),
        );
    }
    let replan = match a.replan {
        Choice::On => true,
        Choice::Off => false,
        Choice::Auto if over_jerk => false,
        Choice::Auto => match (kept, plan_alone) {
            // A tie monitors only: replans that add no success add jerk.
            (Some(k), Some(alone)) => k.mean_success() > alone.mean_success() + 1e-9,
            _ => true,
        },
    };
    // Monitor only: the rule is chosen again on the rows it will run as (every
    // family's candidates, the plan alone with its triggers recorded, which
    // the plan alone's run already is for its own rule), so that its false
    // triggers are held to the budget too; no period or regrasp is written,
    // since nothing replans.
    let mut monitor_only_runs: Vec<(usize, sweep::VerifiedPoint)> = Vec::new();
    let mut monitor_only = None;
    if let Some(on) = env.filter(|_| !replan && verified.is_some()) {
        let ran = |i: usize, rule: &(f64, usize)| {
            plan_alone.filter(|p| i == plan_alone_family && (p.threshold, p.debounce) == *rule)
        };
        for (i, f) in families.iter().enumerate() {
            let base = MonitorConfig {
                replan: false,
                ..shaped(&f.shape)
            };
            let to_run: Vec<(f64, usize)> = f
                .rules
                .iter()
                .filter(|r| ran(i, r).is_none())
                .copied()
                .collect();
            let runs = run_closed_loop(&base, on, &to_run, Some("closed-loop runs, monitor only"))?;
            monitor_only_runs.extend(f.rules.iter().filter_map(|r| ran(i, r)).map(|p| (i, p)));
            monitor_only_runs.extend(runs.into_iter().map(|p| (i, p)));
        }
        let points: Vec<sweep::VerifiedPoint> = monitor_only_runs.iter().map(|(_, p)| *p).collect();
        if let Some(c) = sweep::recommend_verified(&points, a.max_false)
            && let Some(&(i, p)) = monitor_only_runs.iter().find(|(_, p)| *p == c)
        {
            family_at = i;
            rule = Some((p.threshold, p.debounce));
            every_steps = None;
            regrasp = None;
            monitor_only = Some(p);
        }
    }
    let family = &families[family_at];
    if let Some(out) = &a.out {
        std::fs::create_dir_all(out).with_context(|| format!("{}", out.display()))?;
        let mut csv = String::from(
            "threshold,debounce,shaped,trigger_ratio,false_triggers_per_episode,early_triggers_per_episode,mean_delay_steps\n",
        );
        for (f, p) in families
            .iter()
            .flat_map(|f| f.points.iter().map(move |p| (f, p)))
        {
            csv.push_str(&format!(
                "{},{},{},{},{},{},{}\n",
                p.threshold,
                p.debounce,
                f.shaped(),
                p.trigger_ratio,
                p.false_triggers_per_episode,
                p.early_triggers_per_episode,
                p.mean_delay_steps
                    .map(|d| d.to_string())
                    .unwrap_or_default()
            ));
        }
        write_text(&out.join("sweep.csv"), &csv)?;
        // The plan-once traces the sweep scored, one row per step.
        let mut csv = String::from("scenario,episode,event_step,step,error\n");
        for (scenario, traces) in [("nominal", &nominal), ("perturbed", &perturbed)] {
            for (i, tr) in traces.iter().enumerate() {
                let event = tr.event_step.map(|s| s.to_string()).unwrap_or_default();
                for (t, e) in tr.errors.iter().enumerate() {
                    let e = e.map(|e| e.to_string()).unwrap_or_default();
                    csv.push_str(&format!("{scenario},{i},{event},{t},{e}\n"));
                }
            }
        }
        write_text(&out.join("traces.csv"), &csv)?;
        if let Some(v) = &verified {
            let mut csv = String::from(
                "threshold,debounce,shaped,replan,replan_every_steps,replan_from_start,blend_steps,trigger_ratio,false_triggers_per_episode,mean_delay_steps,nominal_success,perturbed_success,nominal_jerk_arm,perturbed_jerk_arm\n",
            );
            // Rows that do not replan have no blend.
            let b0 = Some(default_blend);
            let rows =
                v.iter()
                    .map(|(i, p)| (families[*i].shaped(), 1, 0, 0, b0, p))
                    .chain(periodic_all.iter().map(|(e, b, p)| {
                        (families[periodic_family].shaped(), 1, *e, 0, Some(*b), p)
                    }))
                    .chain(
                        regrasp_runs
                            .iter()
                            .map(|(i, p)| (families[*i].shaped(), 1, regrasp_every, 1, b0, p)),
                    )
                    .chain(
                        // Run here when no period is kept (a kept period's
                        // rows are the periodic ones); the default's row is
                        // among those above.
                        blend_runs
                            .iter()
                            .filter(|(b, _)| kept_period.is_none() && *b != default_blend)
                            .map(|(b, p)| {
                                let (shaped, every, from_start) = blend_label;
                                (shaped, 1, every, from_start, Some(*b), p)
                            }),
                    )
                    .chain(
                        // Among the monitor-only rows when there are those.
                        plan_alone
                            .iter()
                            .filter(|_| monitor_only_runs.is_empty())
                            .map(|p| {
                                let shaped = families[plan_alone_family].shaped();
                                (shaped, 0, alone_every, alone_start, None, p)
                            }),
                    )
                    .chain(
                        monitor_only_runs
                            .iter()
                            .map(|(i, p)| (families[*i].shaped(), 0, 0, 0, None, p)),
                    );
            for (shaped, replan, every, from_start, blend, p) in rows {
                let blend = blend.map(|b| b.to_string()).unwrap_or_default();
                csv.push_str(&format!(
                    "{},{},{shaped},{replan},{every},{from_start},{blend},{},{},{},{},{},{},{}\n",
                    p.threshold,
                    p.debounce,
                    p.trigger_ratio,
                    p.false_triggers_per_episode,
                    p.mean_delay_steps
                        .map(|d| d.to_string())
                        .unwrap_or_default(),
                    p.nominal_success,
                    p.perturbed_success,
                    p.nominal_jerk_arm,
                    p.perturbed_jerk_arm
                ));
            }
            write_text(&out.join("closed_loop.csv"), &csv)?;
        }
        plot::sweep_png(
            &family.points,
            chosen
                .filter(|(f, _)| std::ptr::eq(*f, family))
                .map(|(_, c)| c)
                .as_ref(),
            metric.unit(),
            &format!(
                "{}: {} nominal, {} perturbed episodes{}",
                model.meta.task,
                nominal.len(),
                perturbed.len(),
                if family.shape.is_empty() {
                    ""
                } else {
                    ", shaped threshold (its end value)"
                }
            ),
            &out.join("sweep.png"),
        )?;
    }
    if let (Some(path), Some((threshold, debounce))) = (&a.write_config, rule) {
        // What tune chose on the model's own settings, which it keeps (the
        // file's horizon too: the plan length of `kubm bridge stream`).
        let mut m = MonitorConfig {
            metric,
            motion_steps: a.motion_steps,
            horizon: file.horizon,
            ..base.clone()
        };
        m.rule.threshold = threshold;
        m.rule.debounce = debounce;
        m.rule.cooldown_steps = a.cooldown;
        m.replan_every_steps = every_steps.unwrap_or(0);
        m.replan_from_start = regrasp.is_some();
        m.threshold_shape = family.shape.clone();
        m.replan = replan;
        m.splice.blend_steps = blend_steps;
        m.splice.blend = a.blend_shape.into();
        let text = toml::to_string(&m).context("monitor config to TOML")?;
        write_text(path, &text)?;
    }
    if !quiet {
        outln!(
            "swept {} thresholds x {} debounce values over {} nominal and {} perturbed episodes in {:.3} ms",
            families.iter().map(|f| f.grid_len).sum::<usize>(),
            debounces.len(),
            nominal.len(),
            perturbed.len(),
            sweep_secs * 1e3
        )?;
        let shaped_text = |shape: &[f64]| {
            if shape.is_empty() {
                ""
            } else {
                " (shaped: at the end of the episode; it grows to there as the nominal error does)"
            }
        };
        match &chosen {
            Some((f, c)) => outln!(
                "recommended: threshold {:.3} {}{} with debounce {}: trigger ratio {:.0} %, {:.2} false triggers per nominal episode, mean delay {} steps \
                 (rule: highest trigger ratio with at most {} false triggers per nominal episode, then shortest delay)",
                c.threshold,
                metric.unit(),
                shaped_text(&f.shape),
                c.debounce,
                100.0 * c.trigger_ratio,
                c.false_triggers_per_episode,
                delay_text(c.mean_delay_steps),
                a.max_false
            )?,
            None => outln!("no errors to sweep (no visible points in any episode)")?,
        }
        if let (Some(v), Some(on)) = (&verified, env) {
            let n = on.count();
            match &verified_choice {
                Some(c) => outln!(
                    "closed loop with replanning ({} rules x {n} nominal and {n} perturbed episodes{}): threshold {:.3} {}{} with debounce {}: \
                     trigger ratio {:.0} %, {:.2} false triggers per nominal episode, mean delay {} steps, success {:.0} % nominal / {:.0} % perturbed; \
                     the best of these rows",
                    v.len(),
                    on.place(),
                    c.threshold,
                    metric.unit(),
                    shaped_text(&family.shape),
                    c.debounce,
                    100.0 * c.trigger_ratio,
                    c.false_triggers_per_episode,
                    delay_text(c.mean_delay_steps),
                    100.0 * c.nominal_success,
                    100.0 * c.perturbed_success
                )?,
                None => outln!("closed loop: no rule to recommend")?,
            }
        }
        if let (Some(b), Some((rn, rp)), Some((n, p))) =
            (jerk_budget, a.max_jerk_ratio, plan_alone_jerk)
        {
            let rows: Vec<&sweep::VerifiedPoint> = verified
                .iter()
                .flatten()
                .map(|(_, p)| p)
                .chain(periodic_all.iter().map(|(.., p)| p))
                .chain(regrasp_runs.iter().map(|(_, p)| p))
                .collect();
            outln!(
                "jerk budget: {rn} / {rp} x the plan alone's RMS arm jerk ({} nominal / {} perturbed), so at most {} / {}: \
                 {} of {} closed-loop rows that replan are within it{}",
                jerk(n),
                jerk(p),
                jerk(b.nominal),
                jerk(b.perturbed),
                rows.iter().filter(|p| b.admits(p)).count(),
                rows.len(),
                match kept.filter(|_| over_jerk) {
                    Some(k) => format!(
                        "; the kept settings are not ({} / {} with their blend), so the recommendation monitors only",
                        jerk(k.nominal_jerk_arm),
                        jerk(k.perturbed_jerk_arm)
                    ),
                    None if over_jerk =>
                        "; none is kept, so the recommendation monitors only".into(),
                    None => String::new(),
                }
            )?;
        }
        if let Some(c) = verified_choice {
            for (every, b, p) in &periodic_all {
                let best = periodic_blend.contains(&(*every, *b));
                outln!(
                    "with a replan every {every} steps as well and the splice blending over {b} steps: success {:.0} % nominal / {:.0} % perturbed, \
                     RMS arm jerk {} nominal / {} perturbed (the rule alone: {:.0} % / {:.0} %){}",
                    100.0 * p.nominal_success,
                    100.0 * p.perturbed_success,
                    jerk(p.nominal_jerk_arm),
                    jerk(p.perturbed_jerk_arm),
                    100.0 * c.nominal_success,
                    100.0 * c.perturbed_success,
                    match (best, every_steps == Some(*every)) {
                        (true, true) => "; kept: `replan_every_steps` in the recommendation",
                        (true, false) => "; this period's best blend",
                        _ => "",
                    }
                )?;
            }
        }
        if let Some(c) = verified_choice
            && !regrasp_runs.is_empty()
        {
            let own: Vec<sweep::VerifiedPoint> = regrasp_runs
                .iter()
                .filter(|(i, _)| *i == periodic_family)
                .map(|(_, p)| *p)
                .collect();
            let best = sweep::recommend_verified(&own, a.max_false);
            match best {
                Some(r) => outln!(
                    "replanning as a regrasp (replan_from_start): threshold {:.3} {} with debounce {}: success {:.0} % nominal / {:.0} % perturbed, \
                     trigger ratio {:.0} %, {:.2} false triggers per nominal episode (without: {:.0} % / {:.0} %){}",
                    r.threshold,
                    metric.unit(),
                    r.debounce,
                    100.0 * r.nominal_success,
                    100.0 * r.perturbed_success,
                    100.0 * r.trigger_ratio,
                    r.false_triggers_per_episode,
                    100.0 * c.nominal_success,
                    100.0 * c.perturbed_success,
                    if regrasp.is_some() {
                        "; kept: `replan_from_start` and this rule in the recommendation"
                    } else {
                        "; not kept"
                    }
                )?,
                None => outln!("replanning as a regrasp: no rule within --max-false")?,
            }
        }
        if blend_runs.len() > 1 && kept_period.is_none() {
            for (b, p) in &blend_runs {
                outln!(
                    "the kept settings with the splice blending over {b} steps: success {:.0} % nominal / {:.0} % perturbed, \
                     RMS arm jerk {} nominal / {} perturbed{}",
                    100.0 * p.nominal_success,
                    100.0 * p.perturbed_success,
                    jerk(p.nominal_jerk_arm),
                    jerk(p.perturbed_jerk_arm),
                    if *b == blend_steps && replan {
                        "; kept: `splice.blend_steps` in the recommendation"
                    } else {
                        ""
                    }
                )?;
            }
        }
        if let (Objective::Success, Some(k)) = (a.objective, kept) {
            outln!(
                "objective success: threshold {:.3} {}{} with debounce {}{}{}: success {:.0} % nominal / {:.0} % perturbed, \
                 trigger ratio {:.0} %, {:.2} false triggers per nominal episode (the highest mean success within {} false triggers per nominal episode)",
                k.threshold,
                metric.unit(),
                shaped_text(&family.shape),
                k.debounce,
                if regrasp.is_some() {
                    ", replanning as a regrasp"
                } else {
                    ""
                },
                every_steps
                    .map(|e| format!(", a replan every {e} steps"))
                    .unwrap_or_default(),
                100.0 * k.nominal_success,
                100.0 * k.perturbed_success,
                100.0 * k.trigger_ratio,
                k.false_triggers_per_episode,
                a.max_false
            )?;
        }
        if let (Some(k), Some(alone)) = (kept, plan_alone) {
            outln!(
                "the same rule without replanning (the plan alone, triggers recorded): success {:.0} % nominal / {:.0} % perturbed \
                 (replanning: {:.0} % / {:.0} %); {}",
                100.0 * alone.nominal_success,
                100.0 * alone.perturbed_success,
                100.0 * k.nominal_success,
                100.0 * k.perturbed_success,
                if replan {
                    "replanning kept"
                } else if over_jerk {
                    "replanning is above the jerk budget: the recommendation monitors only (`replan = false`)"
                } else {
                    "replanning does not win here: the recommendation monitors only (`replan = false`)"
                }
            )?;
        }
        if let Some(m) = monitor_only {
            outln!(
                "monitor only, the rule chosen again on the plan alone's rows ({} rules): threshold {:.3} {}{} with debounce {}: \
                 trigger ratio {:.0} %, {:.2} false triggers per nominal episode, mean delay {} steps; this rule is the recommendation",
                monitor_only_runs.len(),
                m.threshold,
                metric.unit(),
                shaped_text(&family.shape),
                m.debounce,
                100.0 * m.trigger_ratio,
                m.false_triggers_per_episode,
                delay_text(m.mean_delay_steps),
            )?;
        }
    }
    Ok(())
}

/// A mean delay in steps, or `-` when nothing was detected.
fn delay_text(steps: Option<f64>) -> String {
    steps.map_or_else(|| "-".into(), |d| format!("{d:.1}"))
}
