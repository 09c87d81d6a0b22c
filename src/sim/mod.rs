//! Built-in planar dexterous tasks that produce real demonstrations: a rapier2d
//! physics scene, scripted experts, a rendered top-down camera and a simulated
//! point tracker. Deterministic for a given seed.

pub mod camera;
pub mod env;
pub use crate::rng;
pub mod scenario;
pub mod tasks;
pub mod tracker;
pub mod world;

use crate::recording::{
    Episode, EpisodeMeta, Frame, ImageFormat, JointSpec, Series, Split, Tracks,
};
use crate::rng::Rng;
pub use env::{Env, ExpertPolicy, Observation};
pub use scenario::Scenario;
use tasks::TaskKind;
use world::{D_Q, JOINT_LIMITS, JOINT_NAMES, World};

/// Name recorded as the robot of simulated episodes.
pub const ROBOT_NAME: &str = "kubm_planar_hand_2f3j";
/// Control period of the built-in tasks, seconds (20 Hz).
pub const DT_SECS: f64 = 0.05;
/// Start time of the first simulated episode: 2026-01-01T00:00:00Z, in ns.
pub const EPOCH_NS: u64 = 1_767_225_600_000_000_000;
/// Gap between consecutive episodes in a file.
const EPISODE_GAP_NS: u64 = 1_000_000_000;

/// A perturbation to apply during every generated episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Perturbation {
    /// Move the object (a door: with its hinge) by a random offset at `step`.
    Object { step: usize },
    /// Move the goal at `step` (goal-conditioned tasks only).
    Goal { step: usize },
    /// Black frames and no tracks from `step` until `until` (exclusive) or the end.
    Blackout { step: usize, until: Option<usize> },
}

impl Perturbation {
    /// Parses `object@STEP`, `goal@STEP`, `blackout@STEP` or `blackout@STEP..END`.
    pub fn parse(s: &str) -> Result<Self, SimError> {
        let bad = || {
            SimError::Config(format!(
                "perturbation `{s}`: expected object@STEP, goal@STEP or blackout@STEP[..END]"
            ))
        };
        let (kind, at) = s.split_once('@').ok_or_else(bad)?;
        let (from, to) = match at.split_once("..") {
            Some((a, b)) => (a, Some(b)),
            None => (at, None),
        };
        let step: usize = from.parse().map_err(|_| bad())?;
        let until = to
            .map(|t| t.parse::<usize>().map_err(|_| bad()))
            .transpose()?;
        match (kind, until) {
            ("object", None) => Ok(Perturbation::Object { step }),
            ("goal", None) => Ok(Perturbation::Goal { step }),
            ("blackout", u) => {
                if u.is_some_and(|u| u <= step) {
                    return Err(bad());
                }
                Ok(Perturbation::Blackout { step, until: u })
            }
            _ => Err(bad()),
        }
    }

    pub fn step(&self) -> usize {
        match *self {
            Perturbation::Object { step }
            | Perturbation::Goal { step }
            | Perturbation::Blackout { step, .. } => step,
        }
    }
}

/// What to generate.
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    pub task: TaskKind,
    pub episodes: usize,
    pub seed: u64,
    /// Control steps per episode.
    pub steps: usize,
    /// Square image size in pixels.
    pub image_px: u32,
    /// Share of episodes (the last ones) marked as test.
    pub test_fraction: f64,
    pub perturbations: Vec<Perturbation>,
    /// Render camera frames (off: no frames, much faster).
    pub render: bool,
    /// Tracked points per frame.
    pub n_points: usize,
    /// Tracker noise, pixels (standard deviation).
    pub noise_px: f64,
    /// The scripted expert's commands through a first-order low-pass filter:
    /// `a_t = s a_{t-1} + (1 - s) raw_t` (0: the raw commands, which switch
    /// phases abruptly).
    pub expert_smoothing: f64,
}

impl SimConfig {
    pub fn new(task: TaskKind) -> Self {
        Self {
            task,
            episodes: 50,
            seed: 0,
            steps: 100,
            image_px: 160,
            test_fraction: 0.0,
            perturbations: Vec::new(),
            render: true,
            n_points: 256,
            noise_px: 0.3,
            expert_smoothing: 0.0,
        }
    }

    pub fn validate(&self) -> Result<(), SimError> {
        let bad = |m: String| Err(SimError::Config(m));
        if self.episodes == 0 {
            return bad("episodes: expected at least 1".into());
        }
        if self.steps < 2 {
            return bad(format!("steps: expected at least 2, found {}", self.steps));
        }
        if !(64..=1024).contains(&self.image_px) {
            return bad(format!(
                "image size: expected 64 to 1024 pixels, found {}",
                self.image_px
            ));
        }
        if !(0.0..=1.0).contains(&self.test_fraction) {
            return bad(format!(
                "test fraction: expected 0 to 1, found {}",
                self.test_fraction
            ));
        }
        if self.n_points == 0 {
            return bad("points: expected at least 1".into());
        }
        if !(self.noise_px.is_finite() && self.noise_px >= 0.0) {
            return bad(format!(
                "tracker noise: expected a non-negative number, found {}",
                self.noise_px
            ));
        }
        if !(self.expert_smoothing.is_finite() && (0.0..0.99).contains(&self.expert_smoothing)) {
            return bad(format!(
                "expert smoothing: expected a number from 0 to below 0.99, found {}",
                self.expert_smoothing
            ));
        }
        for p in &self.perturbations {
            if p.step() >= self.steps {
                return bad(format!(
                    "perturbation at step {}: episodes have {} steps",
                    p.step(),
                    self.steps
                ));
            }
            if matches!(p, Perturbation::Goal { .. }) && !self.task.goal_conditioned() {
                return bad(format!(
                    "goal perturbation: task `{}` has no goal",
                    self.task.name()
                ));
            }
        }
        Ok(())
    }

    /// How many of the episodes are test episodes.
    pub fn test_episodes(&self) -> usize {
        (self.episodes as f64 * self.test_fraction).round() as usize
    }

    /// Start time of episode `index`.
    pub fn episode_start_ns(&self, index: usize) -> u64 {
        let dt_ns = (DT_SECS * 1e9).round() as u64;
        EPOCH_NS + index as u64 * (self.steps as u64 * dt_ns + EPISODE_GAP_NS)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("simulator config: {0}")]
    Config(String),
    #[error("episode {episode}: cannot encode frame {step}: {reason}")]
    Encode {
        episode: usize,
        step: usize,
        reason: String,
    },
}

/// The joint list of the simulated hand.
pub fn joint_specs() -> Vec<JointSpec> {
    JOINT_NAMES
        .iter()
        .zip(JOINT_LIMITS.iter())
        .map(|(n, &(lo, hi))| JointSpec {
            name: (*n).to_string(),
            lower: Some(lo),
            upper: Some(hi),
        })
        .collect()
}

/// Random offset of an object perturbation, per task.
fn object_offset(task: TaskKind, rng: &mut Rng) -> (f64, f64, f64) {
    match task {
        TaskKind::Relocate => (
            rng.sign() * rng.uniform(0.03, 0.06),
            rng.uniform(-0.03, 0.03),
            0.0,
        ),
        TaskKind::Reorient => (
            rng.uniform(-0.02, 0.02),
            rng.uniform(-0.02, 0.02),
            rng.sign() * rng.uniform(0.3, 0.6),
        ),
        TaskKind::Open => (
            rng.sign() * rng.uniform(0.02, 0.04),
            rng.uniform(-0.01, 0.02),
            0.0,
        ),
    }
}

/// A new goal for a goal perturbation, per task.
fn moved_goal(task: TaskKind, world: &World, rng: &mut Rng) -> Option<Vec<f64>> {
    let p = world.object_pose();
    match task {
        TaskKind::Relocate => {
            let dist = rng.uniform(0.06, 0.12);
            let bearing = rng.uniform(-40f64.to_radians(), 40f64.to_radians());
            Some(vec![
                p.x_m - dist * bearing.sin(),
                p.y_m + dist * bearing.cos(),
            ])
        }
        TaskKind::Reorient => {
            let delta = rng.sign() * rng.uniform(30f64.to_radians(), 65f64.to_radians());
            Some(vec![tasks::wrap_half_turn(p.theta_rad + delta)])
        }
        TaskKind::Open => None,
    }
}

/// Records an episode as it runs: the measured joints, commands, tracks and
/// (when the configuration renders) camera frames of every step. Generation
/// with the expert and closed-loop runs of learned policies share it, so both
/// write the same kind of episode.
pub struct Recorder {
    index: usize,
    render: bool,
    split: Split,
    seed: u64,
    start_ns: u64,
    dt_ns: u64,
    stamps_ns: Vec<u64>,
    q: Series,
    a: Series,
    frames: Vec<Frame>,
    tracks: Tracks,
}

impl Recorder {
    /// A recorder for episode `index` of `cfg` (its split and start time).
    pub fn new(cfg: &SimConfig, index: usize) -> Self {
        let split = if index >= cfg.episodes - cfg.test_episodes().min(cfg.episodes) {
            Split::Test
        } else {
            Split::Train
        };
        Self {
            index,
            render: cfg.render,
            split,
            seed: cfg.seed,
            start_ns: cfg.episode_start_ns(index),
            dt_ns: (DT_SECS * 1e9).round() as u64,
            stamps_ns: Vec::with_capacity(cfg.steps),
            q: Series::new(D_Q),
            a: Series::new(D_Q),
            frames: Vec::with_capacity(if cfg.render { cfg.steps } else { 0 }),
            tracks: Tracks {
                n_points: cfg.n_points,
                points_px: Vec::new(),
                visible: Vec::new(),
            },
        }
    }

    /// Records what was observed at this step (and the frame, when rendering).
    pub fn observe(&mut self, env: &Env, obs: &Observation) -> Result<(), SimError> {
        let t = obs.step;
        self.stamps_ns.push(self.start_ns + t as u64 * self.dt_ns);
        self.q.push(&obs.q);
        self.tracks.points_px.extend_from_slice(&obs.points_px);
        self.tracks.visible.extend_from_slice(&obs.visible);
        if self.render {
            let rgb = env.render(obs.blackout);
            let cam = env.camera();
            let png = camera::encode_png(&rgb, cam.width_px, cam.height_px).map_err(|e| {
                SimError::Encode {
                    episode: self.index,
                    step: t,
                    reason: e.to_string(),
                }
            })?;
            self.frames.push(Frame {
                format: ImageFormat::Png,
                data: png,
            });
        }
        Ok(())
    }

    /// Records the command given at this step.
    pub fn command(&mut self, cmd: &[f64]) {
        self.a.push(cmd);
    }

    /// Steps recorded with their command.
    pub fn len(&self) -> usize {
        self.a.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The episode so far (every step that has its command), e.g. to show a run
    /// while it is going.
    pub fn snapshot(&self, env: &Env) -> Episode {
        let n = self.len();
        let n_pts = self.tracks.n_points;
        Episode {
            meta: self.meta(env),
            stamps_ns: self.stamps_ns[..n].to_vec(),
            q: Series {
                dim: D_Q,
                data: self.q.data[..n * D_Q].to_vec(),
            },
            a: self.a.clone(),
            frames: self.frames[..n.min(self.frames.len())].to_vec(),
            tracks: Some(Tracks {
                n_points: n_pts,
                points_px: self.tracks.points_px[..n * n_pts].to_vec(),
                visible: self.tracks.visible[..n * n_pts].to_vec(),
            }),
            features: None,
        }
    }

    fn meta(&self, env: &Env) -> EpisodeMeta {
        EpisodeMeta {
            task: env.task().name().into(),
            robot: ROBOT_NAME.into(),
            joints: joint_specs(),
            dt_secs: DT_SECS,
            camera: Some(env.camera().clone()),
            goal: env.instance().goal.clone(),
            split: self.split,
            seed: self.seed,
            success: env.success(),
            events: env.events().to_vec(),
        }
    }

    /// The whole episode, once `env` is done.
    pub fn finish(self, env: &Env) -> Episode {
        Episode {
            meta: self.meta(env),
            stamps_ns: self.stamps_ns,
            q: self.q,
            a: self.a,
            frames: self.frames,
            tracks: Some(self.tracks),
            features: None,
        }
    }
}

/// Runs one episode with the scripted expert and records it.
pub fn generate_episode(cfg: &SimConfig, index: usize) -> Result<Episode, SimError> {
    let mut env = Env::new(cfg, index);
    let mut expert = ExpertPolicy::smoothed(cfg.task, cfg.expert_smoothing);
    let mut rec = Recorder::new(cfg, index);
    while !env.done() {
        let obs = env.observe();
        rec.observe(&env, &obs)?;
        let cmd = expert.act(&env, &obs);
        rec.command(&cmd);
        env.act(&cmd);
    }
    Ok(rec.finish(&env))
}

/// Generates every episode of `cfg`, calling `progress` after each one.
pub fn generate(
    cfg: &SimConfig,
    mut progress: impl FnMut(usize),
) -> Result<Vec<Episode>, SimError> {
    cfg.validate()?;
    let mut out = Vec::with_capacity(cfg.episodes);
    for i in 0..cfg.episodes {
        out.push(generate_episode(cfg, i)?);
        progress(i + 1);
    }
    Ok(out)
}
