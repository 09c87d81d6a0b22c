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

use serde::Serialize;

use crate::monitor::{
    Monitor, MonitorConfig, MonitorInput, MonitorTrace, PlanSource, TriggerRule, triggers,
};
use crate::recording::{Episode, EventKind};

use super::closed_loop::DETECTION_WINDOW;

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
pub fn threshold_grid(traces: &[ErrorTrace], n: usize) -> Vec<f64> {
    let mut all: Vec<f64> = traces
        .iter()
        .flat_map(|t| t.errors.iter().flatten().copied())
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

/// Sweeps every threshold and debounce value over nominal and perturbed traces.
pub fn sweep(
    nominal: &[ErrorTrace],
    perturbed: &[ErrorTrace],
    thresholds: &[f64],
    debounces: &[usize],
    cooldown_steps: usize,
) -> Vec<SweepPoint> {
    let mut steps: Vec<usize> = perturbed.iter().filter_map(|t| t.event_step).collect();
    steps.sort_unstable();
    let scored_until = steps
        .get(steps.len() / 2)
        .map_or(usize::MAX, |&p| p + DETECTION_WINDOW);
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
                    triggers(&t.errors, &rule)
                        .iter()
                        .filter(|&&s| s < scored_until)
                        .count()
                })
                .sum();
            let (mut detected, mut early, mut delay_sum) = (0usize, 0usize, 0.0f64);
            for t in perturbed {
                let p = t.event_step.unwrap_or(0);
                let trig = triggers(&t.errors, &rule);
                early += trig.iter().filter(|&&s| s < p).count();
                if let Some(&s) = trig.iter().find(|&&s| s >= p && s < p + DETECTION_WINDOW) {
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
