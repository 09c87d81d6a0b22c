//! Closed-loop runs in the built-in simulator: a policy answers every
//! observation with joint targets, physics moves on, and the episode is scored
//! by the task's success rule. Policies: the scripted expert (reference), a
//! planner followed open loop or under the monitor with replanning (K-UBM or
//! KODex), and the reactive action-chunking baseline with or without temporal
//! ensembling. Scenarios: nominal, one perturbation mid-episode, or a camera
//! blackout from a chosen step.

use std::collections::VecDeque;
use std::time::Instant;

use serde::Serialize;

use crate::monitor::{Monitor, MonitorConfig, MonitorInput, MonitorTrace, PlanSource};
use crate::plan::Planner;
use crate::plan::reactive::ReactivePolicy;
use crate::recording::Episode;
use crate::sim::tasks::TaskKind;
use crate::sim::world::{D_Q, JOINT_NAMES};
use crate::sim::{Env, ExpertPolicy, Observation, Recorder, SimConfig};

use super::open_loop::{is_arm_joint, rms_jerk};

pub use crate::sim::Scenario;

/// Why a closed-loop run failed.
#[derive(Debug, thiserror::Error)]
pub enum ClosedLoopError {
    #[error(transparent)]
    Sim(#[from] crate::sim::SimError),
    #[error(transparent)]
    Monitor(#[from] crate::monitor::MonitorError),
    #[error("policy `{policy}`: {reason}")]
    Policy { policy: String, reason: String },
}

/// A controller for the built-in tasks.
pub trait Policy {
    fn name(&self) -> String;
    /// Joint targets for this step. `env` is there for privileged policies
    /// (the expert); learned ones use only `obs`.
    fn act(&mut self, env: &Env, obs: &Observation) -> Result<Vec<f64>, ClosedLoopError>;
    /// The monitor trace of the episode just run, for monitored policies.
    fn take_trace(&mut self) -> Option<MonitorTrace> {
        None
    }
    /// The monitor trace so far, for monitored policies.
    fn trace(&self) -> Option<&MonitorTrace> {
        None
    }
    /// Forget the last episode.
    fn reset(&mut self);
}

/// The scripted expert with privileged state: the reference row.
pub struct ExpertRunner {
    task: TaskKind,
    expert: ExpertPolicy,
}

impl ExpertRunner {
    pub fn new(task: TaskKind) -> Self {
        Self {
            task,
            expert: ExpertPolicy::new(task),
        }
    }
}

impl Policy for ExpertRunner {
    fn name(&self) -> String {
        "expert".into()
    }
    fn act(&mut self, env: &Env, obs: &Observation) -> Result<Vec<f64>, ClosedLoopError> {
        Ok(self.expert.act(env, obs).to_vec())
    }
    fn reset(&mut self) {
        self.expert = ExpertPolicy::new(self.task);
    }
}

/// A planner followed under the monitor (with or without replanning).
pub struct MonitoredRunner<'a, S: PlanSource + ?Sized> {
    name: String,
    source: &'a S,
    config: MonitorConfig,
    monitor: Option<Monitor<'a, S>>,
}

impl<'a, S: PlanSource + ?Sized> MonitoredRunner<'a, S> {
    /// Prepares `source` (outside any timed step) and wraps it.
    pub fn new(name: impl Into<String>, source: &'a S, config: MonitorConfig) -> Self {
        source.prepare();
        Self {
            name: name.into(),
            source,
            config,
            monitor: None,
        }
    }
}

fn goal_of(obs: &Observation) -> Vec<f64> {
    obs.goal.clone().unwrap_or_default()
}

impl<S: PlanSource + ?Sized> Policy for MonitoredRunner<'_, S> {
    fn name(&self) -> String {
        self.name.clone()
    }
    fn act(&mut self, _env: &Env, obs: &Observation) -> Result<Vec<f64>, ClosedLoopError> {
        let goal = goal_of(obs);
        let input = MonitorInput {
            step: obs.step,
            q: &obs.q,
            points_px: &obs.points_px,
            visible: &obs.visible,
            feature: None,
            goal: &goal,
        };
        if self.monitor.is_none() {
            self.monitor = Some(Monitor::start(self.source, self.config.clone(), &input)?);
        }
        match self.monitor.as_mut() {
            Some(m) => Ok(m.step(&input)?),
            None => Err(ClosedLoopError::Policy {
                policy: self.name.clone(),
                reason: "monitor did not start".into(),
            }),
        }
    }
    fn take_trace(&mut self) -> Option<MonitorTrace> {
        self.monitor.take().map(Monitor::into_trace)
    }
    fn trace(&self) -> Option<&MonitorTrace> {
        self.monitor.as_ref().map(Monitor::trace)
    }
    fn reset(&mut self) {
        self.monitor = None;
    }
}

/// The reactive baseline: query the network, execute its chunk with a
/// receding horizon (every `chunk` steps), or query every step and average the
/// overlapping chunks (temporal ensembling, weights `exp(-m i)`, oldest first).
pub struct ReactiveRunner<'a> {
    name: String,
    policy: &'a ReactivePolicy,
    flow: &'a Planner,
    ensemble: bool,
    decay: f64,
    prev: Option<([f64; D_Q], Vec<f32>)>,
    /// Chunks in flight: the step they were predicted at and their commands.
    chunks: VecDeque<(usize, Vec<f64>)>,
}

/// ACT's temporal-ensembling weight decay.
pub const ENSEMBLE_DECAY: f64 = 0.01;

impl<'a> ReactiveRunner<'a> {
    pub fn new(policy: &'a ReactivePolicy, flow: &'a Planner, ensemble: bool) -> Self {
        let name = format!(
            "reactive C={}{}",
            policy.chunk(),
            if ensemble { " +ens" } else { "" }
        );
        Self {
            name,
            policy,
            flow,
            ensemble,
            decay: ENSEMBLE_DECAY,
            prev: None,
            chunks: VecDeque::new(),
        }
    }
}

impl Policy for ReactiveRunner<'_> {
    fn name(&self) -> String {
        self.name.clone()
    }
    fn act(&mut self, _env: &Env, obs: &Observation) -> Result<Vec<f64>, ClosedLoopError> {
        let c = self.policy.chunk();
        let d_q = self.policy.meta.d_q;
        let t = obs.step;
        let due = self.ensemble || self.chunks.back().is_none_or(|(t0, _)| t >= t0 + c);
        if due {
            let f =
                self.flow
                    .flow_feature(&obs.points_px)
                    .ok_or_else(|| ClosedLoopError::Policy {
                        policy: self.name.clone(),
                        reason: "the flow model has no autoencoder".into(),
                    })?;
            let (q_prev, f_prev) = self.prev.clone().unwrap_or((obs.q, f.clone()));
            let chunk = self
                .policy
                .predict(&q_prev, &f_prev, &obs.q, &f, &goal_of(obs));
            self.chunks.push_back((t, chunk));
            self.prev = Some((obs.q, f));
        }
        while self.chunks.front().is_some_and(|(t0, _)| t >= t0 + c) {
            self.chunks.pop_front();
        }
        if !self.ensemble {
            let (t0, chunk) = self.chunks.back().ok_or_else(|| ClosedLoopError::Policy {
                policy: self.name.clone(),
                reason: "no chunk".into(),
            })?;
            let k = t - t0;
            return Ok(chunk[k * d_q..(k + 1) * d_q].to_vec());
        }
        let mut cmd = vec![0.0; d_q];
        let mut wsum = 0.0;
        for (i, (t0, chunk)) in self.chunks.iter().enumerate() {
            let k = t - t0;
            let w = (-self.decay * i as f64).exp();
            for (c, &v) in cmd.iter_mut().zip(&chunk[k * d_q..(k + 1) * d_q]) {
                *c += w * v;
            }
            wsum += w;
        }
        for c in &mut cmd {
            *c /= wsum;
        }
        Ok(cmd)
    }
    fn reset(&mut self) {
        self.prev = None;
        self.chunks.clear();
    }
}

/// One closed-loop episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRun {
    pub index: usize,
    pub success: bool,
    pub steps: usize,
    /// Commanded joints, `steps x d_q`.
    pub commands: Vec<f64>,
    /// Step of the scenario's event (perturbation or blackout start).
    pub event_step: Option<usize>,
    pub trace: Option<MonitorTrace>,
    /// Time spent in the policy, seconds, summed over the episode.
    pub policy_secs: f64,
    pub jerk_arm: f64,
    pub jerk_hand: f64,
    /// How far the object ended from the success condition, in the task's
    /// unit ([`crate::sim::tasks::goal_error`]); `None` where it is not known
    /// (runs through a bridge).
    pub end_goal_error: Option<f64>,
}

/// Runs `policy` on episodes `0..episodes` of the scenario.
pub fn run_episodes(
    policy: &mut dyn Policy,
    task: TaskKind,
    scenario: Scenario,
    episodes: usize,
    seed: u64,
    steps: usize,
    mut progress: impl FnMut(usize),
) -> Result<Vec<EpisodeRun>, ClosedLoopError> {
    let cfg = scenario.sim_config(task, episodes, seed, steps);
    cfg.validate()?;
    let arm: Vec<usize> = (0..D_Q).filter(|&j| is_arm_joint(JOINT_NAMES[j])).collect();
    let hand: Vec<usize> = (0..D_Q).filter(|j| !arm.contains(j)).collect();
    let mut out = Vec::with_capacity(episodes);
    for index in 0..episodes {
        policy.reset();
        let mut env = Env::new(&cfg, index);
        let mut commands = Vec::with_capacity(steps * D_Q);
        let mut policy_secs = 0.0;
        while !env.done() {
            let obs = env.observe();
            let started = Instant::now();
            let cmd = policy.act(&env, &obs)?;
            policy_secs += started.elapsed().as_secs_f64();
            check_command(&policy.name(), index, obs.step, &cmd)?;
            commands.extend_from_slice(&cmd);
            env.act(&cmd);
        }
        let as_f32: Vec<f32> = commands.iter().map(|&v| v as f32).collect();
        out.push(EpisodeRun {
            index,
            success: env.success(),
            steps,
            event_step: scenario.event_step(),
            trace: policy.take_trace(),
            policy_secs,
            jerk_arm: rms_jerk(&as_f32, D_Q, &arm, crate::sim::DT_SECS),
            jerk_hand: rms_jerk(&as_f32, D_Q, &hand, crate::sim::DT_SECS),
            end_goal_error: env.goal_error(),
            commands,
        });
        progress(index + 1);
    }
    Ok(out)
}

/// A closed-loop episode kept whole: the episode as a recording holds it (its
/// commands are the policy's) and, for monitored policies, the monitor trace.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedRun {
    pub episode: Episode,
    pub trace: Option<MonitorTrace>,
}

/// Runs `policy` on episode `index` of `cfg` and records everything (frames
/// too when `cfg.render`). `on_step` is called after every step with the
/// recorder, the environment and the trace so far, e.g. to show the run live;
/// when it returns `false` the run stops there and the steps so far are kept.
pub fn record_run(
    policy: &mut dyn Policy,
    cfg: &SimConfig,
    index: usize,
    mut on_step: impl FnMut(&Recorder, &Env, Option<&MonitorTrace>) -> bool,
) -> Result<RecordedRun, ClosedLoopError> {
    cfg.validate()?;
    policy.reset();
    let mut env = Env::new(cfg, index);
    let mut rec = Recorder::new(cfg, index);
    while !env.done() {
        let obs = env.observe();
        rec.observe(&env, &obs)?;
        let cmd = policy.act(&env, &obs)?;
        check_command(&policy.name(), index, obs.step, &cmd)?;
        rec.command(&cmd);
        env.act(&cmd);
        if !on_step(&rec, &env, policy.trace()) {
            break;
        }
    }
    Ok(RecordedRun {
        episode: rec.finish(&env),
        trace: policy.take_trace(),
    })
}

fn check_command(
    policy: &str,
    index: usize,
    step: usize,
    cmd: &[f64],
) -> Result<(), ClosedLoopError> {
    if cmd.len() != D_Q || cmd.iter().any(|v| !v.is_finite()) {
        return Err(ClosedLoopError::Policy {
            policy: policy.into(),
            reason: format!(
                "episode {index} step {step}: command of {} values (finite, {D_Q} expected)",
                cmd.len()
            ),
        });
    }
    Ok(())
}

/// Figures of one policy on one task and scenario.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PolicyScore {
    pub policy: String,
    pub task: String,
    pub scenario: String,
    pub episodes: usize,
    pub success_rate: f64,
    /// Share of episodes with a trigger at or after the event, within
    /// `DETECTION_WINDOW` steps (monitored policies in the perturb scenario).
    pub trigger_ratio: Option<f64>,
    /// Mean steps from the event to the first trigger, over detected episodes.
    pub detection_delay_steps: Option<f64>,
    /// Triggers per episode that are not detections: every trigger in nominal
    /// runs, triggers before the event otherwise.
    pub false_triggers_per_episode: Option<f64>,
    /// Triggers while the camera was dark (must be 0).
    pub blackout_triggers: Option<usize>,
    pub replans_per_episode: Option<f64>,
    pub jerk_arm: f64,
    pub jerk_hand: f64,
    /// Mean policy time per step, microseconds.
    pub us_per_step: f64,
}

/// Steps after the event within which a trigger counts as its detection.
pub const DETECTION_WINDOW: usize = 20;

/// What happens in a scenario's episodes, for scoring.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScenarioKind {
    Nominal,
    /// The object or goal moves at each run's `event_step`.
    Perturb,
    /// The camera goes dark at each run's `event_step`.
    Blackout,
}

impl From<Scenario> for ScenarioKind {
    fn from(s: Scenario) -> Self {
        match s {
            Scenario::Perturb { .. } => ScenarioKind::Perturb,
            Scenario::Blackout { .. } => ScenarioKind::Blackout,
            _ => ScenarioKind::Nominal,
        }
    }
}

/// Scores a policy's runs.
pub fn score(policy: &str, task: TaskKind, scenario: Scenario, runs: &[EpisodeRun]) -> PolicyScore {
    score_runs(policy, task.name(), scenario.name(), scenario.into(), runs)
}

/// Scores a policy's runs of any task (the built-in simulator's or a
/// bridge's), each run with its own event step.
pub fn score_runs(
    policy: &str,
    task: &str,
    scenario: &str,
    kind: ScenarioKind,
    runs: &[EpisodeRun],
) -> PolicyScore {
    let n = runs.len().max(1) as f64;
    let mean = |f: &dyn Fn(&EpisodeRun) -> f64| runs.iter().map(f).sum::<f64>() / n;
    let traced: Vec<(&EpisodeRun, Vec<usize>)> = runs
        .iter()
        .filter_map(|r| r.trace.as_ref().map(|t| (r, t.trigger_steps())))
        .collect();
    let monitored = !traced.is_empty();
    let mut detected = 0usize;
    let mut delays = Vec::new();
    let mut false_triggers = 0usize;
    let mut dark_triggers = 0usize;
    for (r, trig) in &traced {
        match (kind, r.event_step) {
            (ScenarioKind::Perturb, Some(p)) => {
                false_triggers += trig.iter().filter(|&&t| t < p).count();
                if let Some(&t) = trig.iter().find(|&&t| t >= p && t < p + DETECTION_WINDOW) {
                    detected += 1;
                    delays.push((t - p) as f64);
                }
            }
            (ScenarioKind::Blackout, Some(step)) => {
                false_triggers += trig.iter().filter(|&&t| t < step).count();
                dark_triggers += trig.iter().filter(|&&t| t >= step).count();
            }
            _ => false_triggers += trig.len(),
        }
    }
    let m = traced.len().max(1) as f64;
    let is_perturb = kind == ScenarioKind::Perturb;
    PolicyScore {
        policy: policy.into(),
        task: task.into(),
        scenario: scenario.into(),
        episodes: runs.len(),
        success_rate: mean(&|r| f64::from(u8::from(r.success))),
        trigger_ratio: (monitored && is_perturb).then(|| detected as f64 / m),
        detection_delay_steps: (monitored && !delays.is_empty())
            .then(|| delays.iter().sum::<f64>() / delays.len() as f64),
        false_triggers_per_episode: monitored.then(|| false_triggers as f64 / m),
        blackout_triggers: (monitored && kind == ScenarioKind::Blackout).then_some(dark_triggers),
        replans_per_episode: monitored.then(|| {
            traced
                .iter()
                .map(|(r, _)| r.trace.as_ref().map_or(0, |t| t.replans.len()) as f64)
                .sum::<f64>()
                / m
        }),
        jerk_arm: mean(&|r| r.jerk_arm),
        jerk_hand: mean(&|r| r.jerk_hand),
        us_per_step: 1e6 * runs.iter().map(|r| r.policy_secs).sum::<f64>()
            / runs.iter().map(|r| r.steps).sum::<usize>().max(1) as f64,
    }
}
