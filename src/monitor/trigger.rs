//! When an error trace asks for a replan: above a threshold for `debounce`
//! consecutive steps, and not within `cooldown_steps` of the last trigger.
//! A step with nothing to compare (a blackout) never triggers and breaks a run.
//! The same rule runs live ([`TriggerState`]) and over stored traces
//! ([`triggers`]), so a threshold sweep gives what the live monitor would do.

use serde::{Deserialize, Serialize};

/// The trigger rule.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TriggerRule {
    /// Error above this counts (in the metric's unit).
    pub threshold: f64,
    /// Consecutive steps above the threshold needed to trigger (1: at once).
    pub debounce: usize,
    /// Steps after a trigger during which no new trigger fires.
    pub cooldown_steps: usize,
}

impl Default for TriggerRule {
    fn default() -> Self {
        Self {
            threshold: 8.0,
            debounce: 2,
            cooldown_steps: 10,
        }
    }
}

/// What the rule made of one step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StepStatus {
    /// Nothing to compare (e.g. a blackout); never triggers.
    NoTracks,
    Below,
    /// Above the threshold, `run` steps in a row, not yet triggering.
    Above {
        run: usize,
    },
    /// Above, but inside the cooldown after a trigger.
    Cooldown,
    Trigger,
}

/// The live state of the rule.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TriggerState {
    run: usize,
    cooldown_left: usize,
}

impl TriggerState {
    /// Feeds one step's error.
    pub fn update(&mut self, rule: &TriggerRule, error: Option<f64>) -> StepStatus {
        let cooling = self.cooldown_left > 0;
        self.cooldown_left = self.cooldown_left.saturating_sub(1);
        let Some(e) = error else {
            self.run = 0;
            return StepStatus::NoTracks;
        };
        // NaN counts as below: it never triggers.
        if e.is_nan() || e <= rule.threshold {
            self.run = 0;
            return StepStatus::Below;
        }
        if cooling {
            self.run = 0;
            return StepStatus::Cooldown;
        }
        self.run += 1;
        if self.run >= rule.debounce.max(1) {
            self.run = 0;
            self.cooldown_left = rule.cooldown_steps;
            StepStatus::Trigger
        } else {
            StepStatus::Above { run: self.run }
        }
    }

    /// Forgets any run in progress and starts a cooldown (after a replan
    /// asked for by something other than the error, e.g. a new goal).
    pub fn restart(&mut self, rule: &TriggerRule) {
        self.run = 0;
        self.cooldown_left = rule.cooldown_steps;
    }
}

/// The steps at which `rule` triggers over a stored error trace (the plan is
/// not changed by the triggers).
pub fn triggers(errors: &[Option<f64>], rule: &TriggerRule) -> Vec<usize> {
    triggers_shaped(errors, rule, &[])
}

/// The share of `rule.threshold` in force `k` steps after the monitor's first
/// step under a threshold `shape`: `shape[min(k, len - 1)]`, 1 without one.
pub fn shape_at(shape: &[f64], k: usize) -> f64 {
    shape
        .get(k.min(shape.len().saturating_sub(1)))
        .copied()
        .unwrap_or(1.0)
}

/// [`triggers`] with the threshold scaled per step by `shape` as the live
/// monitor scales it (`MonitorConfig::threshold_shape`; step `k` of the trace
/// is the `k`-th since the monitor's first).
pub fn triggers_shaped(errors: &[Option<f64>], rule: &TriggerRule, shape: &[f64]) -> Vec<usize> {
    let mut state = TriggerState::default();
    let mut at = *rule;
    errors
        .iter()
        .enumerate()
        .filter(|(t, e)| {
            at.threshold = rule.threshold * shape_at(shape, *t);
            state.update(&at, **e) == StepStatus::Trigger
        })
        .map(|(t, _)| t)
        .collect()
}

/// Quantile of the nominal error that a threshold shape follows.
pub const SHAPE_QUANTILE: f64 = 0.9;
/// Least value of a threshold shape: early on a trigger still needs a quarter
/// of the end threshold (the plan's error there is mostly tracker noise).
pub const SHAPE_FLOOR: f64 = 0.25;

/// A threshold shape from nominal error traces (step `k` of each trace the
/// `k`-th since the monitor's first): per step the [`SHAPE_QUANTILE`] of the
/// errors seen there, made non-decreasing (a plan's drift does not undo
/// itself), divided by its largest value and raised to at least
/// [`SHAPE_FLOOR`]. The shape ends at 1, so `rule.threshold` is the threshold
/// at the end of the episode. Empty when no trace has an error.
pub fn threshold_shape<'a>(traces: impl IntoIterator<Item = &'a [Option<f64>]>) -> Vec<f64> {
    let traces: Vec<&[Option<f64>]> = traces.into_iter().collect();
    let len = traces.iter().map(|t| t.len()).max().unwrap_or(0);
    let mut level = 0.0f64;
    let mut shape = Vec::with_capacity(len);
    for k in 0..len {
        let mut at: Vec<f64> = traces
            .iter()
            .filter_map(|t| t.get(k).copied().flatten())
            .filter(|e| e.is_finite())
            .collect();
        if !at.is_empty() {
            at.sort_by(f64::total_cmp);
            let i = ((at.len() - 1) as f64 * SHAPE_QUANTILE).round() as usize;
            level = level.max(at[i]);
        }
        shape.push(level);
    }
    let top = shape.last().copied().unwrap_or(0.0);
    if !(top > 0.0 && top.is_finite()) {
        return Vec::new();
    }
    shape.iter().map(|v| (v / top).max(SHAPE_FLOOR)).collect()
}
