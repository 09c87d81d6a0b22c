//! The model as its own runtime monitor: each step, compare the points (or
//! features) the current plan predicted with what the tracker sees, decide by
//! the trigger rule whether to replan, and if so re-encode the current state,
//! roll a new plan and splice onto it. Everything that happened is kept in a
//! [`MonitorTrace`] for plots, exports and evaluation.

pub mod metric;
pub mod splice;
pub mod trigger;

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use metric::{
    ErrorMetric, PointErrors, PointsAt, StepError, cosine_error, motion_error, point_errors,
};
pub use splice::{BlendShape, Follower, SpliceConfig, closest_index};
pub use trigger::{
    SHAPE_FLOOR, SHAPE_QUANTILE, StepStatus, TriggerRule, TriggerState, shape_at, threshold_shape,
    triggers, triggers_shaped,
};

use crate::plan::spectral::PendingFeatures;
use crate::plan::{Plan, Planner};

/// The `monitor.toml` a model folder runs with, if it has one: beside the
/// folder (`models/relocate/monitor.toml` for `models/relocate/kubm`, where
/// `kubm tune --write-config` and the viewer put it) or inside it. One in
/// each place is refused: which should win is not obvious, and a rule tuned
/// for a robot must not give way to another without a word. "Beside" is
/// beside the path as given, not where a symbolic link leads, so that
/// `models/relocate/kubm` may link to a training run elsewhere. The path is
/// absolute.
pub fn monitor_toml_of(model_dir: &Path) -> Result<Option<PathBuf>, MonitorError> {
    let dir = lexical_absolute(model_dir).map_err(|e| {
        MonitorError::Config(format!(
            "{}: cannot open the model folder: {e}",
            model_dir.display()
        ))
    })?;
    let inside = dir.join("monitor.toml");
    let beside = dir.parent().map(|p| p.join("monitor.toml"));
    match (beside.filter(|p| p.is_file()), inside.is_file()) {
        (Some(beside), true) => Err(MonitorError::Config(format!(
            "{} and {}: two for the model {}; keep one",
            beside.display(),
            inside.display(),
            model_dir.display()
        ))),
        (Some(beside), false) => Ok(Some(beside)),
        (None, true) => Ok(Some(inside)),
        (None, false) => Ok(None),
    }
}

/// `path` made absolute with `.` and `..` taken away by their names, links
/// left as they are (`models/relocate/kubm/..` is `models/relocate`).
fn lexical_absolute(path: &Path) -> std::io::Result<PathBuf> {
    use std::path::Component;
    let mut out = PathBuf::new();
    for c in std::path::absolute(path)?.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir => {
                out.pop();
            }
            c => out.push(c),
        }
    }
    Ok(out)
}

/// A model the monitor can plan with: K-UBM, KODex, or anything with a
/// predicted feature per step.
pub trait PlanSource {
    fn d_q(&self) -> usize;
    /// The feature the model sees for a frame of tracked points (`None` when
    /// the model has no flow encoder).
    fn observe_feature(&self, points_px: &[[f32; 2]]) -> Option<Vec<f32>>;
    /// A plan of `horizon` steps from joint state `q`, observed feature and goal;
    /// step 0 is the command for the current step.
    fn plan_from(&self, q: &[f64], feature: &[f32], goal: &[f64], horizon: usize) -> Plan;
    /// [`Self::plan_from`] with the feature rows left to compute when the
    /// monitor reads them: the actions whole, the features NaN until the
    /// [`PendingFeatures`] fills them. By default the plan is whole.
    fn plan_actions_from(
        &self,
        q: &[f64],
        feature: &[f32],
        goal: &[f64],
        horizon: usize,
    ) -> (Plan, Option<PendingFeatures>) {
        (self.plan_from(q, feature, goal, horizon), None)
    }
    /// The points (pixels) a predicted feature stands for.
    fn predicted_points(&self, feature: &[f32]) -> Option<Vec<[f32; 2]>>;
    /// One-time work before a control loop (so that no step pays for it).
    fn prepare(&self) {}
    /// Sees every step's measured joints and observed feature before any
    /// plan of that step is made, `first` at a monitor's first step (a policy
    /// that reads a history keeps it, and starts it again on `first`).
    fn observe(&self, _first: bool, _q: &[f64], _feature: &[f32]) {}
    /// Whether [`Self::observe`] reads every step's observed feature. The
    /// monitor then encodes the tracked points on every step; otherwise only
    /// when the step needs them (the cosine metric, a replan).
    fn observes_every_step(&self) -> bool {
        false
    }
}

impl PlanSource for Planner {
    fn d_q(&self) -> usize {
        self.d_q
    }
    fn observe_feature(&self, points_px: &[[f32; 2]]) -> Option<Vec<f32>> {
        self.flow_feature(points_px)
    }
    fn plan_from(&self, q: &[f64], feature: &[f32], goal: &[f64], horizon: usize) -> Plan {
        self.plan_fast(&state_of(self, q, feature, goal), horizon)
    }
    fn plan_actions_from(
        &self,
        q: &[f64],
        feature: &[f32],
        goal: &[f64],
        horizon: usize,
    ) -> (Plan, Option<PendingFeatures>) {
        self.plan_actions(&state_of(self, q, feature, goal), horizon)
    }
    fn predicted_points(&self, feature: &[f32]) -> Option<Vec<[f32; 2]>> {
        self.decode_points(feature)
    }
    /// Decomposes K for [`Planner::plan_fast`].
    fn prepare(&self) {
        self.spectral();
    }
}

/// The behavioral state of measured joints, a feature and a goal.
fn state_of(planner: &Planner, q: &[f64], feature: &[f32], goal: &[f64]) -> Vec<f32> {
    let q: Vec<f32> = q.iter().map(|&v| v as f32).collect();
    let goal: Vec<f32> = goal.iter().map(|&v| v as f32).collect();
    planner.behavioral_state(&q, feature, &goal)
}

/// Monitor settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MonitorConfig {
    pub metric: ErrorMetric,
    pub rule: TriggerRule,
    pub splice: SpliceConfig,
    /// Replan on triggers (off: monitor only, follow the first plan).
    pub replan: bool,
    /// Replan at once when the goal input changes.
    pub replan_on_goal_change: bool,
    /// Steps in every plan.
    pub horizon: usize,
    /// Fewest visible points that give an error value.
    pub min_visible: usize,
    /// Steps over which the `motion` metric compares observed and predicted
    /// motion (from 1 to [`MAX_MOTION_STEPS`]): a move shows for this many
    /// steps, drift accumulates over them. Never further back than the step
    /// the plan followed was entered.
    pub motion_steps: usize,
    /// Re-encode with the last command as the joint part of the state (as in
    /// the training data, where the state holds the previous command); off:
    /// the measured joint state.
    pub replan_from_command: bool,
    /// Join a new plan at the point closest to the joints it was encoded
    /// from (the last command, with `replan_from_command`) instead of the
    /// measured joints: for robots whose commands are position targets, which
    /// settle away from the measured joints.
    pub splice_from_command: bool,
    /// Also replan whenever the plan followed is this many steps old,
    /// whatever the error, if the tracker sees at least `min_visible` points
    /// (receding horizon; 0: only on triggers and goal changes, as in the
    /// paper). Needs `replan`.
    pub replan_every_steps: usize,
    /// On a trigger, re-encode with the joints of the monitor's first step
    /// (the skill's start) and the current view and goal, as if the skill
    /// began now with the object where it is, and join that plan where it
    /// comes closest to the joints (within `splice.search_steps`): a regrasp.
    /// Off: re-encode from the current joints (`replan_from_command`), a
    /// state mid-skill that the demonstrations only hold with the object
    /// where the hand expects it. Periodic and goal replans always re-encode
    /// from the current joints.
    pub replan_from_start: bool,
    /// How the threshold grows along the episode: at the `k`-th step since
    /// the monitor's first, the rule fires above `rule.threshold *
    /// threshold_shape[min(k, len - 1)]`. Empty: the same threshold at every
    /// step, as in the paper. A plan's own error grows with its age, so one
    /// threshold is either too low late (false triggers on the drift) or too
    /// high early (moves missed); `kubm tune` writes a shape from the nominal
    /// runs' error (see [`threshold_shape()`]).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub threshold_shape: Vec<f64>,
}

impl Default for MonitorConfig {
    fn default() -> Self {
        Self {
            metric: ErrorMetric::Centroid,
            rule: TriggerRule::default(),
            splice: SpliceConfig::default(),
            replan: true,
            replan_on_goal_change: true,
            horizon: 100,
            min_visible: 8,
            motion_steps: 1,
            replan_from_command: true,
            splice_from_command: false,
            replan_every_steps: 0,
            replan_from_start: false,
            threshold_shape: Vec::new(),
        }
    }
}

/// The longest plan the monitor makes, steps (a plan of `d_z` f32 per step;
/// 100 000 steps at the paper's size is 165 MB).
pub const MAX_HORIZON: usize = 100_000;
/// The longest window of the `motion` metric, steps.
pub const MAX_MOTION_STEPS: usize = 1000;

impl MonitorConfig {
    /// The threshold in force `k` steps after the monitor's first step.
    pub fn threshold_at(&self, k: usize) -> f64 {
        self.rule.threshold * shape_at(&self.threshold_shape, k)
    }

    /// Parses a `monitor.toml` and checks it for a robot of `d_q` joints.
    pub fn from_toml(text: &str, d_q: usize) -> Result<Self, MonitorError> {
        let cfg: Self = toml::from_str(text)
            .map_err(|e| MonitorError::Config(format!("not a monitor config: {e}")))?;
        cfg.validate(d_q)?;
        Ok(cfg)
    }

    /// Every value usable, for a robot of `d_q` joints: a threshold that is a
    /// number at least 0, a debounce of at least 1, a horizon from 1 to
    /// [`MAX_HORIZON`], and a rate limit of one finite positive value or one
    /// per joint. The error names the key as `monitor.toml` spells it.
    pub fn validate(&self, d_q: usize) -> Result<(), MonitorError> {
        let bad = |key: &str, value: String, expected: &str| {
            Err(MonitorError::Config(format!(
                "{key} = {value}: expected {expected}"
            )))
        };
        let t = self.rule.threshold;
        if !(t.is_finite() && t >= 0.0) {
            return bad("rule.threshold", t.to_string(), "a finite number >= 0");
        }
        if self.rule.debounce == 0 {
            return bad("rule.debounce", "0".into(), "a whole number >= 1");
        }
        if !(1..=MAX_HORIZON).contains(&self.horizon) {
            return bad(
                "horizon",
                self.horizon.to_string(),
                &format!("1 to {MAX_HORIZON} steps"),
            );
        }
        if !(1..=MAX_MOTION_STEPS).contains(&self.motion_steps) {
            return bad(
                "motion_steps",
                self.motion_steps.to_string(),
                &format!("1 to {MAX_MOTION_STEPS} steps"),
            );
        }
        if self.replan_every_steps > MAX_HORIZON {
            return bad(
                "replan_every_steps",
                self.replan_every_steps.to_string(),
                &format!("0 (off) to {MAX_HORIZON} steps"),
            );
        }
        if self.threshold_shape.len() > MAX_HORIZON {
            return bad(
                "threshold_shape",
                format!("{} values", self.threshold_shape.len()),
                &format!("at most {MAX_HORIZON} values"),
            );
        }
        if let Some(v) = self
            .threshold_shape
            .iter()
            .find(|v| !(v.is_finite() && **v > 0.0))
        {
            return bad(
                "threshold_shape",
                format!("[.., {v}, ..]"),
                "finite numbers > 0 (or an empty list: one threshold throughout)",
            );
        }
        let deltas = &self.splice.max_step_delta;
        if let Some(v) = deltas.iter().find(|v| !(v.is_finite() && **v > 0.0)) {
            return bad(
                "splice.max_step_delta",
                format!("[.., {v}, ..]"),
                "finite numbers > 0",
            );
        }
        if deltas.len() > 1 && deltas.len() != d_q {
            return bad(
                "splice.max_step_delta",
                format!("{} values", deltas.len()),
                &format!("one value shared by all joints, or exactly one per joint ({d_q})"),
            );
        }
        Ok(())
    }
}

/// What the monitor is given at one step.
#[derive(Debug, Clone, Copy)]
pub struct MonitorInput<'a> {
    pub step: usize,
    /// Measured joint state.
    pub q: &'a [f64],
    /// Tracked points and their visibility (empty without a tracker).
    pub points_px: &'a [[f32; 2]],
    pub visible: &'a [bool],
    /// The observed feature when it does not come from points (external features).
    pub feature: Option<&'a [f32]>,
    pub goal: &'a [f64],
}

/// Why a plan was replaced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReplanReason {
    Monitor,
    GoalChanged,
    /// The plan followed was `replan_every_steps` old.
    Periodic,
}

/// One replan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Replan {
    pub step: usize,
    pub reason: ReplanReason,
    /// The error that triggered it (none for a goal change without tracks).
    pub error: Option<f64>,
    pub threshold: f64,
    pub old_plan: usize,
    pub new_plan: usize,
    /// Index of the new plan entered at `step`.
    pub splice_index: usize,
    /// The new plan was not used (a safety check held it back) and the old
    /// one went on.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub rejected: bool,
}

/// One plan made during the episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanRecord {
    pub id: usize,
    /// Episode step the plan was made at.
    pub step: usize,
    pub splice_index: usize,
    pub plan: Plan,
}

/// One step of the trace.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TraceStep {
    pub step: usize,
    /// The error of the monitor's metric (`None`: nothing to compare).
    pub error: Option<f64>,
    pub centroid_px: Option<f64>,
    pub mean_point_px: Option<f64>,
    /// The `cosine` metric's value (only computed when it is the metric:
    /// other steps do not encode the tracked points unless they replan).
    pub cosine_error: Option<f64>,
    /// The `motion` metric's value (only computed when it is the metric).
    #[serde(default)]
    pub motion_px: Option<f64>,
    pub visible: usize,
    pub excluded: usize,
    pub status: StepStatus,
    /// The threshold in force at this step (`rule.threshold`, times the
    /// shape's value with a `threshold_shape`).
    #[serde(default)]
    pub threshold: f64,
    /// The plan followed and its index at this step (before any replan made now).
    pub plan_id: usize,
    pub plan_index: usize,
}

/// Everything one monitored episode did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MonitorTrace {
    pub config: MonitorConfig,
    pub steps: Vec<TraceStep>,
    pub replans: Vec<Replan>,
    pub plans: Vec<PlanRecord>,
    /// Commanded joints, `steps x d_q`.
    pub commands: Vec<f64>,
    pub d_q: usize,
}

impl MonitorTrace {
    /// The metric's error per step.
    pub fn errors(&self) -> Vec<Option<f64>> {
        self.steps.iter().map(|s| s.error).collect()
    }
    /// Steps at which the rule triggered (whether or not a replan followed).
    pub fn trigger_steps(&self) -> Vec<usize> {
        self.steps
            .iter()
            .filter(|s| s.status == StepStatus::Trigger)
            .map(|s| s.step)
            .collect()
    }
    pub fn command(&self, t: usize) -> &[f64] {
        &self.commands[t * self.d_q..(t + 1) * self.d_q]
    }
}

/// Errors of the monitor.
#[derive(Debug, thiserror::Error)]
pub enum MonitorError {
    #[error("monitor: {0}")]
    Input(String),
    /// A setting that would make the monitor misbehave.
    #[error("monitor settings: {0}")]
    Config(String),
    /// A plan (the first, or a replan's) that is not finite.
    #[error("planning at step {step}: {plan}")]
    NonFinitePlan {
        step: usize,
        plan: crate::plan::NonFinitePlan,
    },
}

/// A plan follower watched by its own predictions.
pub struct Monitor<'a, S: PlanSource + ?Sized> {
    source: &'a S,
    trigger: TriggerState,
    /// Follows the plan's actions (it holds no features).
    follower: Follower,
    goal: Vec<f64>,
    trace: MonitorTrace,
    /// Per plan of the trace, its feature rows not computed yet: a replan
    /// computes only the actions, and each step the row it reads.
    pending: Vec<Option<PendingFeatures>>,
    /// The follower and goal before the last replan, to go back to.
    before_replan: Option<(Follower, Vec<f64>)>,
    /// Joints at the first step (`replan_from_start`).
    start_q: Vec<f64>,
    /// The first step's number (`threshold_shape` counts from it).
    start_step: usize,
    /// The last `motion_steps` steps' points, oldest first (`motion` metric).
    seen: VecDeque<Seen>,
}

/// One step's observed and predicted points, kept for the `motion` metric.
#[derive(Debug, Default)]
struct Seen {
    step: usize,
    /// The plan followed at that step (before any replan made then).
    plan_id: usize,
    predicted_px: Vec<[f32; 2]>,
    observed_px: Vec<[f32; 2]>,
    visible: Vec<bool>,
    /// At least `min_visible` points were visible.
    lit: bool,
}

impl<'a, S: PlanSource + ?Sized> Monitor<'a, S> {
    /// Plans from the first observation.
    pub fn start(
        source: &'a S,
        config: MonitorConfig,
        input: &MonitorInput,
    ) -> Result<Self, MonitorError> {
        config.validate(source.d_q())?;
        let feature = observed_feature(source, input)?;
        source.observe(true, input.q, &feature);
        let (mut plan, pending) = finite_plan(
            source,
            input.q,
            &feature,
            input.goal,
            config.horizon,
            input.step,
        )?;
        // The first plan is made before the control loop: whole at once.
        if let Some(mut p) = pending {
            p.complete(&mut plan);
        }
        let follower = Follower::new(plan.actions_only(), 0, input.step, &config.splice);
        Ok(Self {
            source,
            trigger: TriggerState::default(),
            pending: vec![None],
            before_replan: None,
            follower,
            goal: input.goal.to_vec(),
            start_q: input.q.to_vec(),
            start_step: input.step,
            seen: VecDeque::new(),
            trace: MonitorTrace {
                steps: Vec::new(),
                replans: Vec::new(),
                plans: vec![PlanRecord {
                    id: 0,
                    step: input.step,
                    splice_index: 0,
                    plan,
                }],
                commands: Vec::new(),
                d_q: source.d_q(),
                config,
            },
        })
    }

    /// The trace so far. Its plans' actions are whole, and so is the first
    /// plan; a later plan's features are computed where the monitor has
    /// read them, which includes the row of every trace step (its `plan_id`
    /// and `plan_index`), and are NaN elsewhere until [`Self::into_trace`].
    pub fn trace(&self) -> &MonitorTrace {
        &self.trace
    }
    /// The whole trace, every plan's features computed.
    pub fn into_trace(mut self) -> MonitorTrace {
        for (record, pending) in self.trace.plans.iter_mut().zip(&mut self.pending) {
            if let Some(p) = pending {
                p.complete(&mut record.plan);
            }
        }
        self.trace
    }
    /// The plan followed, as in [`Self::trace`].
    pub fn current_plan(&self) -> &Plan {
        self.trace
            .plans
            .get(self.follower.plan_id())
            .map_or_else(|| self.follower.plan(), |r| &r.plan)
    }

    /// Computes feature row `index` of plan `id` if it is pending.
    fn fill_row(&mut self, id: usize, index: usize) {
        if let (Some(Some(p)), Some(r)) = (self.pending.get_mut(id), self.trace.plans.get_mut(id)) {
            p.fill(&mut r.plan, index);
            if p.is_complete() {
                self.pending[id] = None;
            }
        }
    }

    /// Goes back to the plan followed before the last replan, when the new
    /// plan cannot be used (a safety check held it back): the monitor then
    /// compares against what actually runs. The replan stays in the trace,
    /// marked rejected. False when there is no replan to undo.
    pub fn reject_last_replan(&mut self) -> bool {
        let Some((follower, goal)) = self.before_replan.take() else {
            return false;
        };
        self.follower = follower;
        self.goal = goal;
        if let Some(r) = self.trace.replans.last_mut() {
            r.rejected = true;
        }
        true
    }

    /// One control step: compare, maybe replan, and return the joint command.
    pub fn step(&mut self, input: &MonitorInput) -> Result<Vec<f64>, MonitorError> {
        self.before_replan = None;
        let index = self.follower.index_at(input.step);
        let plan_id = self.follower.plan_id();
        if self.trace.config.metric == ErrorMetric::Motion {
            // The motion metric reads the row of the step the plan was entered
            // at too: one product from there covers both.
            self.fill_row(plan_id, self.follower.index_at(self.plan_made_at()));
        }
        self.fill_row(plan_id, index);
        let cfg = &self.trace.config;
        let predicted_feature = feature_row(&self.trace.plans, plan_id, index)
            .map(<[f32]>::to_vec)
            .unwrap_or_default();
        // The tracked points' feature, encoded only when this step reads it
        // (a replan below encodes it when this did not).
        let observed = (self.source.observes_every_step() || cfg.metric == ErrorMetric::Cosine)
            .then(|| observed_feature(self.source, input).ok())
            .flatten();
        if let Some(f) = &observed {
            self.source.observe(false, input.q, f);
        }
        let predicted_px = if input.points_px.is_empty() {
            None
        } else {
            self.source.predicted_points(&predicted_feature)
        };
        let pts = predicted_px
            .as_ref()
            .map(|pred| point_errors(pred, input.points_px, input.visible, cfg.min_visible));
        let motion = match predicted_px {
            Some(pred) if cfg.metric == ErrorMetric::Motion => self.motion_px(input, pred),
            _ => None,
        };
        let cfg = &self.trace.config;
        let tracks_ok = pts.is_none_or(|p| p.centroid_px.is_some());
        let cos = observed
            .as_ref()
            .filter(|_| cfg.metric == ErrorMetric::Cosine)
            .filter(|_| tracks_ok && !predicted_feature.is_empty())
            .map(|o| cosine_error(&predicted_feature, o));
        let error = match cfg.metric {
            ErrorMetric::Centroid => pts.and_then(|p| p.centroid_px),
            ErrorMetric::MeanPoint => pts.and_then(|p| p.mean_point_px),
            ErrorMetric::Cosine => cos,
            ErrorMetric::Motion => motion,
        };
        let mut rule = cfg.rule;
        rule.threshold = cfg.threshold_at(input.step.saturating_sub(self.start_step));
        let status = self.trigger.update(&rule, error);
        let goal_changed = cfg.replan_on_goal_change && input.goal != self.goal.as_slice();
        let (visible, excluded) = pts.map_or((0, 0), |p| (p.visible, p.excluded));
        self.trace.steps.push(TraceStep {
            step: input.step,
            error,
            centroid_px: pts.and_then(|p| p.centroid_px),
            mean_point_px: pts.and_then(|p| p.mean_point_px),
            cosine_error: cos,
            motion_px: motion,
            visible,
            excluded,
            status,
            threshold: rule.threshold,
            plan_id: self.follower.plan_id(),
            plan_index: index,
        });
        let reason = if goal_changed {
            Some(ReplanReason::GoalChanged)
        } else if status == StepStatus::Trigger && self.trace.config.replan {
            Some(ReplanReason::Monitor)
        } else if tracks_ok && self.plan_is_due(input.step) {
            // Not in the dark: a blind re-encode would plan from stale tracks.
            Some(ReplanReason::Periodic)
        } else {
            None
        };
        if let Some(reason) = reason {
            let feature = observed.or_else(|| observed_feature(self.source, input).ok());
            if let Some(feature) = feature {
                self.replan(input, &feature, reason, error, rule.threshold)?;
            }
        }
        let cmd = self.follower.command(input.step);
        self.trace.commands.extend_from_slice(&cmd);
        Ok(cmd)
    }

    /// The `motion` metric at this step, against the oldest step the tracker
    /// saw (at least `min_visible` points) that is at most `motion_steps`
    /// back and not before the plan followed was entered; when the camera was
    /// dark all that time, against the last step it saw, so an object moved
    /// in the dark shows once it is seen again. The plan's prediction at
    /// that step is decoded again when it was compared with the plan before.
    /// Keeps this step for later ones.
    fn motion_px(&mut self, input: &MonitorInput, predicted_px: Vec<[f32; 2]>) -> Option<f64> {
        let cfg = &self.trace.config;
        let (window, min_visible) = (cfg.motion_steps, cfg.min_visible.max(1));
        let plan_id = self.follower.plan_id();
        let entered = self.plan_made_at();
        let from = input.step.saturating_sub(window).max(entered);
        // Steps older than the window go, except the last one the tracker saw.
        let mut spare = None;
        while let Some(front) = self.seen.front() {
            let old = front.step + window < input.step;
            let seen_later = self.seen.iter().skip(1).any(|s| s.lit);
            if old && (seen_later || !front.lit) {
                spare = self.seen.pop_front();
            } else {
                break;
            }
        }
        let now = |predicted_px| PointsAt {
            predicted_px,
            observed_px: input.points_px,
            visible: input.visible,
        };
        let lit = |s: &Seen| s.lit && s.step >= entered && s.step < input.step;
        let then = self
            .seen
            .iter()
            .position(|s| lit(s) && s.step >= from)
            .or_else(|| self.seen.iter().rposition(lit));
        // The plan followed predicted that step too when it was made before.
        let then_index = then
            .map(|k| &self.seen[k])
            .filter(|s| s.plan_id != plan_id)
            .map(|s| self.follower.index_at(s.step));
        if let Some(index) = then_index {
            self.fill_row(plan_id, index);
        }
        let value = match then.map(|k| &self.seen[k]) {
            Some(then) => {
                let decoded;
                let then_predicted = match then_index {
                    None => &then.predicted_px,
                    Some(index) => {
                        let feature = feature_row(&self.trace.plans, plan_id, index)?;
                        decoded = self.source.predicted_points(feature)?;
                        &decoded
                    }
                };
                let then = PointsAt {
                    predicted_px: then_predicted,
                    observed_px: &then.observed_px,
                    visible: &then.visible,
                };
                motion_error(now(&predicted_px), then, min_visible)
            }
            // The plan's first step: it was made from this view, no motion yet.
            None if input.step == entered => {
                motion_error(now(&predicted_px), now(&predicted_px), min_visible)
            }
            None => None,
        };
        let mut keep = spare.unwrap_or_default();
        keep.step = input.step;
        keep.plan_id = plan_id;
        keep.predicted_px = predicted_px;
        keep.observed_px.clear();
        keep.observed_px.extend_from_slice(input.points_px);
        keep.visible.clear();
        keep.visible.extend_from_slice(input.visible);
        keep.lit = keep.visible.iter().filter(|&&v| v).count() >= min_visible;
        self.seen.push_back(keep);
        value
    }

    /// The step the plan followed was made at (and entered).
    fn plan_made_at(&self) -> usize {
        self.trace
            .plans
            .get(self.follower.plan_id())
            .map_or(self.start_step, |p| p.step)
    }

    /// Whether the plan followed is `replan_every_steps` old.
    fn plan_is_due(&self, step: usize) -> bool {
        let cfg = &self.trace.config;
        cfg.replan
            && cfg.replan_every_steps > 0
            && step >= self.plan_made_at() + cfg.replan_every_steps
    }

    fn replan(
        &mut self,
        input: &MonitorInput,
        feature: &[f32],
        reason: ReplanReason,
        error: Option<f64>,
        threshold: f64,
    ) -> Result<(), MonitorError> {
        let cfg = &self.trace.config;
        let current = match self.follower.last_command() {
            Some(c) if cfg.replan_from_command => c.to_vec(),
            _ => input.q.to_vec(),
        };
        // Only a trigger replan regrasps: a periodic or goal replan restarting
        // the skill each time would never let it finish.
        let regrasp = cfg.replan_from_start && reason == ReplanReason::Monitor;
        let joints = if regrasp {
            self.start_q.clone()
        } else {
            current.clone()
        };
        let (plan, pending) = finite_plan(
            self.source,
            &joints,
            feature,
            input.goal,
            cfg.horizon,
            input.step,
        )?;
        let splice_to = if cfg.splice_from_command {
            &current[..]
        } else {
            input.q
        };
        let closest = closest_index(&plan, splice_to, cfg.splice.search_steps);
        // A regrasp plan passes through the joints at `closest`: this step's
        // command is the one after (mid-skill, step 0 already is).
        let splice_index = if regrasp {
            (closest + 1).min(plan.horizon.saturating_sub(1))
        } else {
            closest
        };
        let new_id = self.trace.plans.len();
        let replan = Replan {
            step: input.step,
            reason,
            error,
            threshold,
            old_plan: self.follower.plan_id(),
            new_plan: new_id,
            splice_index,
            rejected: false,
        };
        let splice = cfg.splice.clone();
        if reason == ReplanReason::GoalChanged {
            self.trigger.restart(&cfg.rule);
        }
        self.before_replan = Some((self.follower.clone(), self.goal.clone()));
        self.goal = input.goal.to_vec();
        self.follower.switch(
            plan.actions_only(),
            new_id,
            input.step,
            splice_index,
            &splice,
        );
        self.trace.plans.push(PlanRecord {
            id: new_id,
            step: input.step,
            splice_index,
            plan,
        });
        self.pending.push(pending);
        self.trace.replans.push(replan);
        Ok(())
    }
}

/// A plan made at `step`, refused when it holds a value that is not finite:
/// every plan the monitor follows, first or replanned, comes through here.
/// Pending feature rows count as finite only when the eigenvalues' bound
/// vouches for all of them; otherwise they are computed here and looked at.
fn finite_plan<S: PlanSource + ?Sized>(
    source: &S,
    q: &[f64],
    feature: &[f32],
    goal: &[f64],
    horizon: usize,
    step: usize,
) -> Result<(Plan, Option<PendingFeatures>), MonitorError> {
    let (mut plan, mut pending) = source.plan_actions_from(q, feature, goal, horizon);
    if let Some(mut p) = pending.take_if(|p| !p.bounded()) {
        p.complete(&mut plan);
    }
    let checked = match pending {
        Some(_) => plan.check_actions_finite(),
        None => plan.check_finite(),
    };
    checked.map_err(|plan| MonitorError::NonFinitePlan { step, plan })?;
    Ok((plan, pending))
}

/// Feature row `index` of plan `id` (`None` past its horizon).
fn feature_row(plans: &[PlanRecord], id: usize, index: usize) -> Option<&[f32]> {
    let plan = &plans.get(id)?.plan;
    (index < plan.horizon).then(|| plan.feature(index))
}

fn observed_feature<S: PlanSource + ?Sized>(
    source: &S,
    input: &MonitorInput,
) -> Result<Vec<f32>, MonitorError> {
    if let Some(f) = input.feature {
        return Ok(f.to_vec());
    }
    source.observe_feature(input.points_px).ok_or_else(|| {
        MonitorError::Input(
            "the model has no flow encoder and no external feature was given".into(),
        )
    })
}
