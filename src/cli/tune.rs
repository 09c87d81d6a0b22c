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
use kubm::monitor::{ErrorMetric, MonitorConfig};
use kubm::plan::Planner;
use kubm::recording;
use kubm::sim::Scenario;
use kubm::sim::tasks::TaskKind;

use super::common::{MetricArg, read_config, write_text};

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
    #[arg(long, default_value_t = 1000)]
    seed: u64,
    /// Error metric.
    #[arg(long, value_enum, default_value = "centroid")]
    metric: MetricArg,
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

/// Whether tune uses a replanning option: tried and kept when it pays, always, or never.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Choice {
    Auto,
    On,
    Off,
}

/// The sweep's own settings: a grid of 2 to 10 000 thresholds and a finite
/// false-trigger limit.
/// `--periodic`: replan periods of 1 to 100 000 steps; `0` alone for none.
fn periods(text: &str) -> Result<Vec<usize>> {
    let mut out = Vec::new();
    for p in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let v: usize = p.parse().ok().filter(|&v| v <= 100_000).with_context(|| {
            format!("--periodic: `{p}`; expected whole numbers from 0 to 100000")
        })?;
        if v > 0 {
            out.push(v);
        }
    }
    Ok(out)
}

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

pub fn tune(a: TuneArgs, quiet: bool) -> Result<()> {
    check_sweep(&a)?;
    let periodic = periods(&a.periodic)?;
    if !(a.periodic_min_gain.is_finite() && (0.0..=1.0).contains(&a.periodic_min_gain)) {
        bail!(
            "--periodic-min-gain {}: expected a number from 0 to 1",
            a.periodic_min_gain
        );
    }
    let model = load_model(&a.model)?;
    let planner = Planner::from_model(&model)?;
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
        replan: false,
        replan_on_goal_change: false,
        ..MonitorConfig::default()
    };
    let mut sim_task = None;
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
            let task = TaskKind::from_name(&model.meta.task).with_context(|| {
                format!(
                    "--simulate: the model's task `{}` is not a built-in task",
                    model.meta.task
                )
            })?;
            sim_task = Some((task, n));
            let sim = |sc: Scenario| -> Result<Vec<sweep::ErrorTrace>> {
                let mut runner = MonitoredRunner::new("kubm", &planner, cfg.clone());
                let runs = run_episodes(&mut runner, task, sc, n, a.seed, 100, |_| {})?;
                Ok(runs
                    .into_iter()
                    .map(|r| sweep::ErrorTrace {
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
    let all: Vec<sweep::ErrorTrace> = nominal.iter().chain(&perturbed).cloned().collect();
    let grid = sweep::threshold_grid(&all, a.thresholds);
    let t0 = std::time::Instant::now();
    let points = sweep::sweep(&nominal, &perturbed, &grid, &debounces, a.cooldown);
    let sweep_secs = t0.elapsed().as_secs_f64();
    let chosen = sweep::recommend(&points, a.max_false);
    // Plan-once figures propose; closed-loop runs with replanning decide.
    let mut live = MonitorConfig {
        metric,
        ..MonitorConfig::default()
    };
    live.rule.cooldown_steps = a.cooldown;
    let rules = sweep::candidates(&points, a.max_false, a.verify);
    // `rules` run closed loop on `base`, with a progress bar when `label` names one.
    let run_closed_loop = |base: &MonitorConfig,
                           (task, n): (TaskKind, usize),
                           rules: &[(f64, usize)],
                           label: Option<&str>|
     -> Result<Vec<sweep::VerifiedPoint>> {
        let bar = label.map(|l| super::common::progress(rules.len() as u64, quiet, l));
        let v = sweep::verify_closed_loop(
            &planner,
            base,
            task,
            rules,
            n,
            a.seed,
            a.at,
            live.horizon,
            |_| {
                if let Some(b) = &bar {
                    b.inc(1);
                }
            },
        )?;
        if let Some(b) = bar {
            b.finish_and_clear();
        }
        Ok(v)
    };
    let verified = match sim_task {
        Some(sim) if a.verify > 0 && chosen.is_some() => Some(run_closed_loop(
            &live,
            sim,
            &rules,
            Some("closed-loop runs"),
        )?),
        _ => None,
    };
    let verified_choice = verified
        .as_deref()
        .and_then(|v| sweep::recommend_verified(v, a.max_false));
    let rule = verified_choice
        .map(|v| (v.threshold, v.debounce))
        .or(chosen.map(|c| (c.threshold, c.debounce)));
    // The rule kept, beside a periodic replan: kept when it pays on both.
    let mut periodic_runs = Vec::new();
    if let (Some(sim), Some(choice)) = (sim_task, verified_choice) {
        for &every in &periodic {
            let base = MonitorConfig {
                replan_every_steps: every,
                ..live.clone()
            };
            let v = run_closed_loop(&base, sim, &[(choice.threshold, choice.debounce)], None)?;
            periodic_runs.extend(v.into_iter().map(|p| (every, p)));
        }
    }
    let every_steps = verified_choice
        .and_then(|c| sweep::recommend_period(&c, &periodic_runs, a.periodic_min_gain));
    // The regrasp replan, with its own rule from the same candidates, beside
    // the best of the above.
    let mut regrasp_runs = Vec::new();
    let mut regrasp = None;
    if let (Some(sim), Some(choice)) = (sim_task, verified_choice)
        && a.replan_from_start != Choice::Off
    {
        let base = MonitorConfig {
            replan_from_start: true,
            replan_every_steps: every_steps.unwrap_or(0),
            ..live.clone()
        };
        regrasp_runs = run_closed_loop(&base, sim, &rules, Some("closed-loop runs, regrasp"))?;
        let current = every_steps
            .and_then(|e| periodic_runs.iter().find(|(p, _)| *p == e))
            .map_or(choice, |(_, p)| *p);
        regrasp = sweep::recommend_verified(&regrasp_runs, a.max_false).filter(|r| {
            a.replan_from_start == Choice::On
                || sweep::recommend_period(&current, &[(1, *r)], a.periodic_min_gain).is_some()
        });
    }
    let rule = regrasp.map(|r| (r.threshold, r.debounce)).or(rule);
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
        write_text(&out.join("sweep.csv"), &csv)?;
        if let Some(v) = &verified {
            let mut csv = String::from(
                "threshold,debounce,replan_every_steps,replan_from_start,trigger_ratio,false_triggers_per_episode,mean_delay_steps,nominal_success,perturbed_success\n",
            );
            let regrasp_every = every_steps.unwrap_or(0);
            let rows = v
                .iter()
                .map(|p| (0, 0, p))
                .chain(periodic_runs.iter().map(|(e, p)| (*e, 0, p)))
                .chain(regrasp_runs.iter().map(|p| (regrasp_every, 1, p)));
            for (every, from_start, p) in rows {
                csv.push_str(&format!(
                    "{},{},{every},{from_start},{},{},{},{},{}\n",
                    p.threshold,
                    p.debounce,
                    p.trigger_ratio,
                    p.false_triggers_per_episode,
                    p.mean_delay_steps
                        .map(|d| d.to_string())
                        .unwrap_or_default(),
                    p.nominal_success,
                    p.perturbed_success
                ));
            }
            write_text(&out.join("closed_loop.csv"), &csv)?;
        }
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
    if let (Some(path), Some((threshold, debounce))) = (&a.write_config, rule) {
        let mut m = MonitorConfig {
            metric,
            ..MonitorConfig::default()
        };
        m.rule.threshold = threshold;
        m.rule.debounce = debounce;
        m.rule.cooldown_steps = a.cooldown;
        m.replan_every_steps = every_steps.unwrap_or(0);
        m.replan_from_start = regrasp.is_some();
        let text = toml::to_string(&m).context("monitor config to TOML")?;
        write_text(path, &text)?;
    }
    if !quiet {
        outln!(
            "swept {} thresholds x {} debounce values over {} nominal and {} perturbed episodes in {:.3} ms",
            grid.len(),
            debounces.len(),
            nominal.len(),
            perturbed.len(),
            sweep_secs * 1e3
        )?;
        match &chosen {
            Some(c) => outln!(
                "recommended: threshold {:.3} {} with debounce {}: trigger ratio {:.0} %, {:.2} false triggers per nominal episode, mean delay {} steps \
                 (rule: highest trigger ratio with at most {} false triggers per nominal episode, then shortest delay)",
                c.threshold,
                metric.unit(),
                c.debounce,
                100.0 * c.trigger_ratio,
                c.false_triggers_per_episode,
                delay_text(c.mean_delay_steps),
                a.max_false
            )?,
            None => outln!("no errors to sweep (no visible points in any episode)")?,
        }
        if let (Some(v), Some(n)) = (&verified, sim_task.map(|(_, n)| n)) {
            match &verified_choice {
                Some(c) => outln!(
                    "closed loop with replanning ({} rules x {n} nominal and {n} perturbed episodes): threshold {:.3} {} with debounce {}: \
                     trigger ratio {:.0} %, {:.2} false triggers per nominal episode, mean delay {} steps, success {:.0} % nominal / {:.0} % perturbed; \
                     this rule is the recommendation",
                    v.len(),
                    c.threshold,
                    metric.unit(),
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
        if let Some(c) = verified_choice {
            for (every, p) in &periodic_runs {
                outln!(
                    "with a replan every {every} steps as well: success {:.0} % nominal / {:.0} % perturbed (the rule alone: {:.0} % / {:.0} %){}",
                    100.0 * p.nominal_success,
                    100.0 * p.perturbed_success,
                    100.0 * c.nominal_success,
                    100.0 * c.perturbed_success,
                    if every_steps == Some(*every) {
                        "; kept: `replan_every_steps` in the recommendation"
                    } else {
                        ""
                    }
                )?;
            }
        }
        if let Some(c) = verified_choice
            && !regrasp_runs.is_empty()
        {
            let best = sweep::recommend_verified(&regrasp_runs, a.max_false);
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
    }
    Ok(())
}

/// A mean delay in steps, or `-` when nothing was detected.
fn delay_text(steps: Option<f64>) -> String {
    steps.map_or_else(|| "-".into(), |d| format!("{d:.1}"))
}
