//! One simulated episode as a step-by-step environment: perturbations fire at
//! their step, the tracker observes, a policy (the scripted expert, or a learned
//! model in closed-loop evaluation) answers with joint targets, physics advances.
//! Demonstration generation and closed-loop runs share it, so both see exactly
//! the same scenes for the same seed and episode index.

use super::camera;
use super::tasks::{Expert, HOME, SUCCESS_STEPS, TaskInstance, TaskKind, success_now};
use super::tracker::Tracker;
use super::world::{D_Q, World};
use super::{Perturbation, SimConfig, moved_goal, object_offset};
use crate::recording::{CameraSpec, EpisodeEvent, EventKind};
use crate::rng::Rng;

/// What a policy sees at one control step.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    pub step: usize,
    /// Measured joint positions.
    pub q: [f64; D_Q],
    /// Tracked points (pixels); positions of points not visible are the
    /// tracker's guesses and must not be trusted.
    pub points_px: Vec<[f32; 2]>,
    pub visible: Vec<bool>,
    /// The goal now (it may move mid-episode).
    pub goal: Option<Vec<f64>>,
    /// The camera is dark this step (no tracks at all).
    pub blackout: bool,
    /// Perturbations that fired at this step.
    pub events: Vec<EpisodeEvent>,
}

/// A running episode.
pub struct Env {
    task: TaskKind,
    steps: usize,
    perturbations: Vec<Perturbation>,
    inst: TaskInstance,
    world: World,
    tracker: Tracker,
    cam: CameraSpec,
    goal: Option<Vec<f64>>,
    perturb_rng: Rng,
    t: usize,
    success_steps: usize,
    events: Vec<EpisodeEvent>,
}

impl Env {
    /// Episode `index` of `cfg`: the same scene, tracker noise and perturbation
    /// draws as `sim generate` with the same seed.
    pub fn new(cfg: &SimConfig, index: usize) -> Self {
        let mut rng = Rng::derive(cfg.seed, index as u64);
        let inst = TaskInstance::sample(cfg.task, &mut rng);
        let perturb_rng = Rng::derive(cfg.seed ^ 0x5045_5254, index as u64);
        let cam = camera::default_camera(cfg.image_px);
        let world = World::new(inst.shape, inst.object, &HOME);
        let tracker = Tracker::new(
            inst.shape,
            cfg.n_points,
            cfg.noise_px,
            Rng::derive(cfg.seed ^ 0x0074_726B, index as u64),
        );
        Self {
            task: cfg.task,
            steps: cfg.steps,
            perturbations: cfg.perturbations.clone(),
            goal: inst.goal.clone(),
            inst,
            world,
            tracker,
            cam,
            perturb_rng,
            t: 0,
            success_steps: 0,
            events: Vec::new(),
        }
    }

    pub fn task(&self) -> TaskKind {
        self.task
    }
    pub fn instance(&self) -> &TaskInstance {
        &self.inst
    }
    pub fn world(&self) -> &World {
        &self.world
    }
    pub fn camera(&self) -> &CameraSpec {
        &self.cam
    }
    /// Control steps taken so far.
    pub fn step_index(&self) -> usize {
        self.t
    }
    /// The episode is over (all configured steps taken).
    pub fn done(&self) -> bool {
        self.t >= self.steps
    }
    pub fn goal(&self) -> Option<&[f64]> {
        self.goal.as_deref()
    }
    /// Every perturbation fired so far.
    pub fn events(&self) -> &[EpisodeEvent] {
        &self.events
    }
    /// The task's success rule held for enough steps.
    pub fn success(&self) -> bool {
        self.success_steps >= SUCCESS_STEPS
    }

    /// How far the object is from the success condition now
    /// ([`super::tasks::goal_error`]).
    pub fn goal_error(&self) -> Option<f64> {
        super::tasks::goal_error(self.task, &self.world, self.goal.as_deref())
    }

    fn blackout_now(&self) -> bool {
        self.perturbations.iter().any(|p| match *p {
            Perturbation::Blackout { step, until } => {
                self.t >= step && until.is_none_or(|u| self.t < u)
            }
            _ => false,
        })
    }

    /// Fires the perturbations due now and observes the scene.
    pub fn observe(&mut self) -> Observation {
        let t = self.t;
        let mut fired = Vec::new();
        for p in self.perturbations.iter().filter(|p| p.step() == t) {
            match *p {
                Perturbation::Object { .. } => {
                    let (dx, dy, dth) = object_offset(self.task, &mut self.perturb_rng);
                    self.world.move_object(dx, dy, dth);
                    fired.push(EventKind::ObjectMoved {
                        dx_m: dx,
                        dy_m: dy,
                        dz_m: 0.0,
                        dtheta_rad: dth,
                    });
                }
                Perturbation::Goal { .. } => {
                    if let Some(g) = moved_goal(self.task, &self.world, &mut self.perturb_rng) {
                        self.goal = Some(g.clone());
                        fired.push(EventKind::GoalMoved { goal: g });
                    }
                }
                Perturbation::Blackout { until, .. } => {
                    fired.push(EventKind::Blackout { until_step: until });
                }
            }
        }
        let fired: Vec<EpisodeEvent> = fired
            .into_iter()
            .map(|kind| EpisodeEvent { step: t, kind })
            .collect();
        self.events.extend(fired.iter().cloned());
        let blackout = self.blackout_now();
        let (points_px, visible) = self.tracker.observe(&self.world, &self.cam, blackout);
        Observation {
            step: t,
            q: self.world.q(),
            points_px,
            visible,
            goal: self.goal.clone(),
            blackout,
            events: fired,
        }
    }

    /// The camera image now (RGB8), as the recording shows it.
    pub fn render(&self, blackout: bool) -> Vec<u8> {
        camera::render(
            &self.cam,
            &self.world,
            &self.inst,
            self.goal.as_deref(),
            blackout,
        )
    }

    /// Applies joint targets (clamped to the limits) and advances one control step.
    pub fn act(&mut self, targets: &[f64]) {
        self.world.set_targets(targets);
        self.world.step();
        if success_now(self.task, &self.world, self.goal.as_deref()) {
            self.success_steps += 1;
        }
        self.t += 1;
    }
}

/// The scripted expert as a policy: privileged state in, joint targets out.
/// It starts its grasp over when the object (or a relocate goal) moves.
pub struct ExpertPolicy {
    expert: Expert,
    /// Low-pass factor ([`crate::sim::SimConfig::expert_smoothing`]).
    smoothing: f64,
    last: Option<[f64; D_Q]>,
}

impl ExpertPolicy {
    pub fn new(task: TaskKind) -> Self {
        Self::smoothed(task, 0.0)
    }

    /// The expert with its commands low-passed by factor `smoothing`.
    pub fn smoothed(task: TaskKind, smoothing: f64) -> Self {
        Self {
            expert: Expert::new(task),
            smoothing,
            last: None,
        }
    }

    pub fn act(&mut self, env: &Env, obs: &Observation) -> [f64; D_Q] {
        for e in &obs.events {
            let regrasp = match e.kind {
                EventKind::ObjectMoved { .. } => true,
                EventKind::GoalMoved { .. } => env.task() == TaskKind::Relocate,
                EventKind::Blackout { .. } => false,
            };
            if regrasp {
                self.expert.regrasp();
            }
        }
        let raw = self.expert.act(env.world(), env.goal());
        let s = self.smoothing;
        let out = match self.last {
            Some(last) if s > 0.0 => std::array::from_fn(|j| s * last[j] + (1.0 - s) * raw[j]),
            _ => raw,
        };
        self.last = Some(out);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expert_runs_to_success_through_the_env() {
        let mut cfg = SimConfig::new(TaskKind::Relocate);
        cfg.render = false;
        let mut env = Env::new(&cfg, 0);
        let mut expert = ExpertPolicy::new(cfg.task);
        while !env.done() {
            let obs = env.observe();
            let a = expert.act(&env, &obs);
            env.act(&a);
        }
        assert!(env.success());
    }
}
