//! Choosing a replan threshold: compute each episode's monitor error trace
//! once (plan from the first frame, compare every later frame), then sweep
//! thresholds and debounce values over the stored traces with the live trigger
//! rule. A sweep over a hundred episodes takes milliseconds, so an interactive
//! slider can call it on every move.
//!
//! Traces are scored up to the end of the detection window after the
//! perturbation step (nominal episodes: the perturbed episodes' median step).
//! Later steps are not scored: in a live run the first trigger replans, so a
//! stored plan-once trace says nothing about what the monitor sees after it.
//!
//! That is why the sweep only proposes: [`verify_closed_loop`] then runs the
//! candidate rules in the simulator with replanning, as `kubm eval` does, and
//! scores them with the same [`score`], so the recommendation's figures are
//! what a live run gives; [`verify_rules`] does the same through any runner
//! (a bridge).

use std::borrow::Borrow;

use serde::Serialize;

use crate::monitor::{
    Monitor, MonitorConfig, MonitorInput, MonitorTrace, PlanSource, TriggerRule, shape_at,
    triggers_shaped,
};
use crate::recording::{Episode, EventKind};

use super::closed_loop::{
    ClosedLoopError, DETECTION_WINDOW, MonitoredRunner, PolicyScore, run_episodes, score,
};
use crate::sim::Scenario;
use crate::sim::tasks::TaskKind;

/// One episode's stored error trace, with the step of its perturbation.
#[derive(Debug, Clone, PartialEq)]
pub struct ErrorTrace {
    pub errors: Vec<Option<f64>>,
    /// The perturbation's step; `None` for a nominal episode.
    pub event_step: Option<usize>,
}

/// The figures of one (threshold, debounce) pair.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SweepPoint {
    pub threshold: f64,
    pub debounce: usize,
    /// Share of perturbed episodes with a trigger within the detection window.
    pub trigger_ratio: f64,
    /// Triggers per nominal episode before the end of the detection window.
    pub false_triggers_per_episode: f64,
    /// Triggers before the perturbation, per perturbed episode.
    pub early_triggers_per_episode: f64,
    /// Mean steps from the perturbation to its detection (detected episodes).
    pub mean_delay_steps: Option<f64>,
}

/// The monitor run over a recorded episode: plan once from its first frame and
/// compare every frame with the plan (the plan is never replaced). The trace's
/// first plan is the episode's open-loop plan.
pub fn replay_recorded<S: PlanSource + ?Sized>(
    source: &S,
    config: &MonitorConfig,
    ep: &Episode,
) -> Result<MonitorTrace, crate::monitor::MonitorError> {
    let mut cfg = config.clone();
    cfg.replan = false;
    cfg.replan_on_goal_change = false;
    replay_monitor(source, &cfg, ep)
}

/// The monitor run over a recorded episode with `config` as given: with
/// replanning on, it shows what the monitor would have replanned to (the
/// recording's own commands are what was executed). Plans cover the episode.
pub fn replay_monitor<S: PlanSource + ?Sized>(
    source: &S,
    config: &MonitorConfig,
    ep: &Episode,
) -> Result<MonitorTrace, crate::monitor::MonitorError> {
    let tracks = ep.tracks.as_ref().ok_or_else(|| {
        crate::monitor::MonitorError::Input("episode has no tracked points".into())
    })?;
    let goal: Vec<f64> = ep.meta.goal.clone().unwrap_or_default();
    let mut cfg = config.clone();
    cfg.horizon = ep.len();
    let mut monitor: Option<Monitor<S>> = None;
    for t in 0..ep.len() {
        let input = MonitorInput {
            step: t,
            q: ep.q.row(t),
            points_px: tracks.points_at(t),
            visible: tracks.visible_at(t),
            feature: None,
            goal: &goal,
        };
        let m = match monitor.as_mut() {
            Some(m) => m,
            None => monitor.insert(Monitor::start(source, cfg.clone(), &input)?),
        };
        m.step(&input)?;
    }
    monitor
        .map(Monitor::into_trace)
        .ok_or_else(|| crate::monitor::MonitorError::Input("episode has no steps".into()))
}

/// The step of an episode's first object or goal move, if any.
pub fn perturbation_step(ep: &Episode) -> Option<usize> {
    ep.meta
        .events
        .iter()
        .find(|e| {
            matches!(
                e.kind,
                EventKind::ObjectMoved { .. } | EventKind::GoalMoved { .. }
            )
        })
        .map(|e| e.step)
}

/// The error trace of a recorded episode (see [`replay_recorded`]).
pub fn recorded_trace<S: PlanSource + ?Sized>(
    source: &S,
    config: &MonitorConfig,
    ep: &Episode,
) -> Result<ErrorTrace, crate::monitor::MonitorError> {
    Ok(ErrorTrace {
        errors: replay_recorded(source, config, ep)?.errors(),
        event_step: perturbation_step(ep),
    })
}

/// `n` thresholds at evenly spaced quantiles (5 % to 99.5 %) of every error
/// value in the traces, so the grid is dense where the errors are.
pub fn threshold_grid<T: Borrow<ErrorTrace>>(traces: &[T], n: usize) -> Vec<f64> {
    threshold_grid_shaped(traces, n, &[])
}

/// [`threshold_grid`] for a rule with a threshold shape: quantiles of each
/// error divided by the shape's value at its step, so the grid holds the
/// values of `rule.threshold` at which some step's error crosses.
pub fn threshold_grid_shaped<T: Borrow<ErrorTrace>>(
    traces: &[T],
    n: usize,
    shape: &[f64],
) -> Vec<f64> {
    let mut all: Vec<f64> = traces
        .iter()
        .flat_map(|t| {
            t.borrow()
                .errors
                .iter()
                .enumerate()
                .filter_map(move |(k, e)| e.map(|e| e / shape_at(shape, k)))
        })
        .filter(|v| v.is_finite())
        .collect();
    if all.is_empty() || n == 0 {
        return Vec::new();
    }
    all.sort_by(f64::total_cmp);
    let at = |q: f64| all[((all.len() - 1) as f64 * q).round() as usize];
    let mut grid: Vec<f64> = (0..n)
        .map(|i| at(0.05 + (0.995 - 0.05) * i as f64 / (n.max(2) - 1) as f64))
        .collect();
    grid.dedup();
    grid
}

/// The last step scored on nominal traces: the perturbed episodes' median
/// event step plus the detection window (every step without perturbed episodes).
pub fn scored_until(event_steps: impl Iterator<Item = usize>) -> usize {
    let mut steps: Vec<usize> = event_steps.collect();
    steps.sort_unstable();
    steps
        .get(steps.len() / 2)
        .map_or(usize::MAX, |&p| p + DETECTION_WINDOW)
}

/// The trigger that detects a perturbation at `event`: the first one within
/// the detection window after it.
pub fn detection(triggers: &[usize], event: usize) -> Option<usize> {
    triggers
        .iter()
        .copied()
        .find(|&s| s >= event && s < event + DETECTION_WINDOW)
}

/// Sweeps every threshold and debounce value over nominal and perturbed traces.
pub fn sweep<T: Borrow<ErrorTrace>>(
    nominal: &[T],
    perturbed: &[T],
    thresholds: &[f64],
    debounces: &[usize],
    cooldown_steps: usize,
) -> Vec<SweepPoint> {
    sweep_shaped(
        nominal,
        perturbed,
        thresholds,
        debounces,
        cooldown_steps,
        &[],
    )
}

/// [`sweep`] for a rule whose threshold is scaled per step by `shape`
/// (`MonitorConfig::threshold_shape`; the sweep's thresholds are values of
/// `rule.threshold`).
pub fn sweep_shaped<T: Borrow<ErrorTrace>>(
    nominal: &[T],
    perturbed: &[T],
    thresholds: &[f64],
    debounces: &[usize],
    cooldown_steps: usize,
    shape: &[f64],
) -> Vec<SweepPoint> {
    let scored_until = scored_until(perturbed.iter().filter_map(|t| t.borrow().event_step));
    let mut out = Vec::with_capacity(thresholds.len() * debounces.len());
    for &debounce in debounces {
        for &threshold in thresholds {
            let rule = TriggerRule {
                threshold,
                debounce,
                cooldown_steps,
            };
            let false_count: usize = nominal
                .iter()
                .map(|t| {
                    triggers_shaped(&t.borrow().errors, &rule, shape)
                        .iter()
                        .filter(|&&s| s < scored_until)
                        .count()
                })
                .sum();
            let (mut detected, mut early, mut delay_sum) = (0usize, 0usize, 0.0f64);
            for t in perturbed {
                let t = t.borrow();
                let p = t.event_step.unwrap_or(0);
                let trig = triggers_shaped(&t.errors, &rule, shape);
                early += trig.iter().filter(|&&s| s < p).count();
                if let Some(s) = detection(&trig, p) {
                    detected += 1;
                    delay_sum += (s - p) as f64;
                }
            }
            out.push(SweepPoint {
                threshold,
                debounce,
                trigger_ratio: detected as f64 / perturbed.len().max(1) as f64,
                false_triggers_per_episode: false_count as f64 / nominal.len().max(1) as f64,
                early_triggers_per_episode: early as f64 / perturbed.len().max(1) as f64,
                mean_delay_steps: (detected > 0).then(|| delay_sum / detected as f64),
            });
        }
    }
    out
}

/// The recommendation rule: among the points with at most `max_false`
/// false triggers per nominal episode, the highest trigger ratio, then the
/// shortest mean delay, then the lowest debounce and threshold. With no point
/// under the budget: the fewest false triggers, then the highest ratio.
pub fn recommend(points: &[SweepPoint], max_false: f64) -> Option<SweepPoint> {
    let delay = |p: &SweepPoint| p.mean_delay_steps.unwrap_or(f64::INFINITY);
    let under: Vec<&SweepPoint> = points
        .iter()
        .filter(|p| p.false_triggers_per_episode <= max_false)
        .collect();
    if under.is_empty() {
        return points
            .iter()
            .min_by(|a, b| {
                a.false_triggers_per_episode
                    .total_cmp(&b.false_triggers_per_episode)
                    .then(b.trigger_ratio.total_cmp(&a.trigger_ratio))
            })
            .copied();
    }
    under
        .into_iter()
        .min_by(|a, b| {
            b.trigger_ratio
                .total_cmp(&a.trigger_ratio)
                .then(delay(a).total_cmp(&delay(b)))
                .then(a.debounce.cmp(&b.debounce))
                .then(a.threshold.total_cmp(&b.threshold))
        })
        .copied()
}

/// Rules worth running closed loop: per debounce value, up to `per_debounce`
/// thresholds of the sweep's grid, from the lowest whose plan-once false
/// triggers are within `max_false` up to the highest, evenly spaced (with
/// none within it, the highest `per_debounce`). Plan-once
/// traces stop counting at the detection window, so they undercount a live
/// run's false triggers: the candidates reach above the plan-once choice.
pub fn candidates(points: &[SweepPoint], max_false: f64, per_debounce: usize) -> Vec<(f64, usize)> {
    let mut debounces: Vec<usize> = points.iter().map(|p| p.debounce).collect();
    debounces.sort_unstable();
    debounces.dedup();
    let mut out = Vec::new();
    for d in debounces {
        let mut ts: Vec<f64> = points
            .iter()
            .filter(|p| p.debounce == d)
            .map(|p| p.threshold)
            .collect();
        ts.sort_by(f64::total_cmp);
        let first = points
            .iter()
            .filter(|p| p.debounce == d && p.false_triggers_per_episode <= max_false)
            .map(|p| p.threshold)
            .fold(f64::INFINITY, f64::min);
        // Nothing within the budget plan-once: the highest thresholds.
        let ts: Vec<f64> = if first.is_finite() {
            ts.into_iter().filter(|&t| t >= first).collect()
        } else {
            ts.split_off(ts.len().saturating_sub(per_debounce))
        };
        let n = ts.len().min(per_debounce);
        for i in 0..n {
            let at = if n == 1 {
                0
            } else {
                i * (ts.len() - 1) / (n - 1)
            };
            out.push((ts[at], d));
        }
    }
    out.dedup();
    out
}

/// A rule's figures from closed-loop runs with replanning.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct VerifiedPoint {
    pub threshold: f64,
    pub debounce: usize,
    /// As `kubm eval` scores it: a trigger within the detection window after
    /// the perturbation.
    pub trigger_ratio: f64,
    /// Every trigger of a nominal run.
    pub false_triggers_per_episode: f64,
    pub mean_delay_steps: Option<f64>,
    pub nominal_success: f64,
    pub perturbed_success: f64,
    /// RMS jerk of the arm's commands over the nominal runs (m/s^3 or
    /// rad/s^3, the mean over episodes as `kubm eval` reports it).
    pub nominal_jerk_arm: f64,
    /// The same over the perturbed runs, where the replans after a move are.
    pub perturbed_jerk_arm: f64,
}

/// Runs each `(threshold, debounce)` rule on `episodes` nominal and perturbed
/// (object moved at `at`) scenes from `seed`, replanning as `base` says, and
/// scores the runs as `kubm eval` does. `progress` gets the rules done.
#[allow(clippy::too_many_arguments)]
pub fn verify_closed_loop<S: PlanSource + ?Sized>(
    source: &S,
    base: &MonitorConfig,
    task: TaskKind,
    rules: &[(f64, usize)],
    episodes: usize,
    seed: u64,
    at: usize,
    steps: usize,
    progress: impl FnMut(usize),
) -> Result<Vec<VerifiedPoint>, ClosedLoopError> {
    let perturb = Scenario::Perturb {
        step: at,
        goal: false,
    };
    let base = MonitorConfig {
        horizon: steps,
        ..base.clone()
    };
    verify_rules(
        &base,
        rules,
        |cfg, perturbed| {
            let scenario = if perturbed {
                perturb
            } else {
                Scenario::Nominal
            };
            let mut runner = MonitoredRunner::new("kubm + replan", source, cfg.clone());
            let runs = run_episodes(&mut runner, task, scenario, episodes, seed, steps, |_| {})?;
            Ok(score("kubm + replan", task, scenario, &runs))
        },
        progress,
    )
}

/// Runs each `(threshold, debounce)` rule on `base` through `run`, which
/// runs one scenario (perturbed or nominal) closed loop under a monitor
/// config and scores it as `kubm eval` does: the built-in simulator
/// ([`verify_closed_loop`]) or a bridge. `progress` gets the rules done.
pub fn verify_rules<E>(
    base: &MonitorConfig,
    rules: &[(f64, usize)],
    mut run: impl FnMut(&MonitorConfig, bool) -> Result<PolicyScore, E>,
    mut progress: impl FnMut(usize),
) -> Result<Vec<VerifiedPoint>, E> {
    let mut out = Vec::with_capacity(rules.len());
    for (i, &(threshold, debounce)) in rules.iter().enumerate() {
        let mut cfg = base.clone();
        cfg.rule.threshold = threshold;
        cfg.rule.debounce = debounce;
        let nominal = run(&cfg, false)?;
        let perturbed = run(&cfg, true)?;
        out.push(VerifiedPoint::from_scores(
            threshold, debounce, &nominal, &perturbed,
        ));
        progress(i + 1);
    }
    Ok(out)
}

impl VerifiedPoint {
    /// A rule's figures from its nominal and perturbed scores.
    pub fn from_scores(
        threshold: f64,
        debounce: usize,
        nominal: &PolicyScore,
        perturbed: &PolicyScore,
    ) -> Self {
        Self {
            threshold,
            debounce,
            trigger_ratio: perturbed.trigger_ratio.unwrap_or(0.0),
            false_triggers_per_episode: nominal.false_triggers_per_episode.unwrap_or(0.0),
            mean_delay_steps: perturbed.detection_delay_steps,
            nominal_success: nominal.success_rate,
            perturbed_success: perturbed.success_rate,
            nominal_jerk_arm: nominal.jerk_arm,
            perturbed_jerk_arm: perturbed.jerk_arm,
        }
    }

    /// The mean of nominal and perturbed success.
    pub fn mean_success(&self) -> f64 {
        0.5 * (self.nominal_success + self.perturbed_success)
    }

    /// The trigger figures as a sweep point (closed loop counts no early triggers apart).
    pub fn as_sweep(&self) -> SweepPoint {
        SweepPoint {
            threshold: self.threshold,
            debounce: self.debounce,
            trigger_ratio: self.trigger_ratio,
            false_triggers_per_episode: self.false_triggers_per_episode,
            early_triggers_per_episode: 0.0,
            mean_delay_steps: self.mean_delay_steps,
        }
    }
}

/// The most arm jerk a closed-loop row that replans may have: a ratio of the
/// plan alone's RMS arm jerk (the same scenes followed open loop, whose
/// commands no rule changes), per scenario. A replan moves the arm onto a
/// new plan within a blend's few steps; this bounds what that may cost.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JerkBudget {
    /// Largest RMS arm jerk over the nominal runs (m/s^3 or rad/s^3, the
    /// mean over episodes as `kubm eval` reports it).
    pub nominal: f64,
    /// Largest RMS arm jerk over the perturbed runs.
    pub perturbed: f64,
}

impl JerkBudget {
    /// Whether `p`'s jerk is within the budget in both scenarios.
    pub fn admits(&self, p: &VerifiedPoint) -> bool {
        let within = |jerk: f64, limit: f64| jerk <= limit * (1.0 + 1e-9);
        within(p.nominal_jerk_arm, self.nominal) && within(p.perturbed_jerk_arm, self.perturbed)
    }
}

/// [`recommend`]'s rule over closed-loop figures.
pub fn recommend_verified(points: &[VerifiedPoint], max_false: f64) -> Option<VerifiedPoint> {
    let as_sweep: Vec<SweepPoint> = points.iter().map(VerifiedPoint::as_sweep).collect();
    let chosen = recommend(&as_sweep, max_false)?;
    points
        .iter()
        .find(|v| v.threshold == chosen.threshold && v.debounce == chosen.debounce)
        .copied()
}

/// The replan period to keep beside the chosen `rule`, from the same rule run
/// closed loop with each period (`(period, figures)`): the one with the
/// highest mean of nominal and perturbed success, when that mean is at least
/// `min_gain` above the rule alone's and neither scenario's success falls.
pub fn recommend_period(
    rule: &VerifiedPoint,
    runs: &[(usize, VerifiedPoint)],
    min_gain: f64,
) -> Option<usize> {
    runs.iter()
        .filter(|(_, p)| {
            p.nominal_success >= rule.nominal_success
                && p.perturbed_success >= rule.perturbed_success
                && p.mean_success() >= rule.mean_success() + min_gain - 1e-9
        })
        .max_by(|x, y| x.1.mean_success().total_cmp(&y.1.mean_success()))
        .map(|(every, _)| *every)
}

/// The splice's blend length to keep, from the kept settings run closed loop
/// with each length (`(blend_steps, figures)`): of the runs within `max_false`
/// false triggers per nominal episode, the highest mean of nominal and
/// perturbed success, and of those the longest blend, whose commands are the
/// smoothest; `None` when no run is within the budget.
pub fn recommend_blend(runs: &[(usize, VerifiedPoint)], max_false: f64) -> Option<usize> {
    let mut best: Option<(usize, f64)> = None;
    for &(steps, p) in runs {
        if p.false_triggers_per_episode > max_false + 1e-12 {
            continue;
        }
        let m = p.mean_success();
        // Successes are counts over episodes: equal within rounding is a tie.
        let better = best.is_none_or(|(b, bm)| m > bm + 1e-9 || (m >= bm - 1e-9 && steps > b));
        if better {
            best = Some((steps, m));
        }
    }
    best.map(|(steps, _)| steps)
}
