//! The three built-in tasks, mirroring the paper's: `relocate` (move a puck to a
//! goal; goal-conditioned), `reorient` (turn a bar to a goal angle;
//! goal-conditioned) and `open` (swing a hinged door open; articulated). Each
//! has its randomisation ranges, its success rule, and a scripted expert that
//! uses privileged state (true object pose) to produce joint targets.

use super::world::*;
use crate::rng::Rng;
use std::f64::consts::PI;

/// A built-in task.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TaskKind {
    Relocate,
    Reorient,
    Open,
}

impl TaskKind {
    pub const ALL: [TaskKind; 3] = [TaskKind::Relocate, TaskKind::Reorient, TaskKind::Open];

    pub fn name(self) -> &'static str {
        match self {
            TaskKind::Relocate => "relocate",
            TaskKind::Reorient => "reorient",
            TaskKind::Open => "open",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.name() == name)
    }

    /// One line on what varies between episodes and what counts as success.
    pub fn describe(self) -> &'static str {
        match self {
            TaskKind::Relocate => {
                "puck radius U(0.018, 0.024) m at x U(-0.08, 0.08), y U(-0.04, 0.04) m; goal at distance U(0.06, 0.12) m, \
                 bearing U(-40, 40) deg from +y. Success: puck within 0.02 m of the goal for 10 steps."
            }
            TaskKind::Reorient => {
                "bar half-length U(0.04, 0.055) m at x U(-0.05, 0.05), y U(-0.02, 0.04) m, angle U(0, 180) deg; \
                 goal angle = start +/- U(30, 65) deg. Success: bar axis within 0.1 rad of the goal (mod 180 deg) for 10 steps."
            }
            TaskKind::Open => {
                "door half-length U(0.065, 0.085) m hinged at x U(-0.14, -0.08), y U(-0.02, 0.05) m, closed at 0 rad. \
                 Success: opening angle above 1.2 rad for 10 steps."
            }
        }
    }

    /// Whether the task's policy is conditioned on a goal.
    pub fn goal_conditioned(self) -> bool {
        !matches!(self, TaskKind::Open)
    }
}

/// The hand's start configuration, the same for every episode (as in the paper's
/// demonstrations, whose initial joint configurations are aligned).
pub const HOME: [f64; D_Q] = [0.0, -0.17, 0.0, -0.35, 0.15, 0.1, -0.35, 0.15, 0.1];

const FINGERS_OPEN: [f64; 3] = [-0.45, 0.1, 0.1];
const FINGERS_TRAVEL: [f64; 3] = [0.0, 0.05, 0.05];
const FINGERS_CAGE: [f64; 3] = [0.35, 0.85, 0.9];
const FINGERS_PINCH: [f64; 3] = [0.45, 0.25, 0.25];
const FINGERS_FIST: [f64; 3] = [1.2, 1.5, 1.5];

/// Success thresholds.
pub const RELOCATE_TOL_M: f64 = 0.02;
pub const REORIENT_TOL_RAD: f64 = 0.1;
pub const OPEN_ANGLE_RAD: f64 = 1.2;
/// Steps the success condition must hold (not necessarily in a row).
pub const SUCCESS_STEPS: usize = 10;

/// One randomised instance of a task.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskInstance {
    pub kind: TaskKind,
    pub shape: ObjectShape,
    /// Initial object pose (for a door: the hinge pose).
    pub object: Pose2,
    /// Goal: relocate `[x_m, y_m]`, reorient `[angle_rad]`, open none.
    pub goal: Option<Vec<f64>>,
}

impl TaskInstance {
    pub fn sample(kind: TaskKind, rng: &mut Rng) -> Self {
        match kind {
            TaskKind::Relocate => {
                let radius_m = rng.uniform(0.018, 0.024);
                let object = Pose2::new(
                    rng.uniform(-0.08, 0.08),
                    rng.uniform(-0.04, 0.04),
                    rng.uniform(-PI, PI),
                );
                let dist = rng.uniform(0.06, 0.12);
                let bearing = rng.uniform(-40f64.to_radians(), 40f64.to_radians());
                let goal = vec![
                    object.x_m - dist * bearing.sin(),
                    object.y_m + dist * bearing.cos(),
                ];
                Self {
                    kind,
                    shape: ObjectShape::Disc { radius_m },
                    object,
                    goal: Some(goal),
                }
            }
            TaskKind::Reorient => {
                let half_len_m = rng.uniform(0.04, 0.055);
                let angle = rng.uniform(0.0, PI);
                let object = Pose2::new(rng.uniform(-0.05, 0.05), rng.uniform(-0.02, 0.04), angle);
                let delta = rng.sign() * rng.uniform(30f64.to_radians(), 65f64.to_radians());
                let goal = vec![wrap_half_turn(angle + delta)];
                Self {
                    kind,
                    shape: ObjectShape::Bar {
                        half_len_m,
                        half_width_m: 0.009,
                    },
                    object,
                    goal: Some(goal),
                }
            }
            TaskKind::Open => {
                let half_len_m = rng.uniform(0.065, 0.085);
                let object = Pose2::new(rng.uniform(-0.14, -0.08), rng.uniform(-0.02, 0.05), 0.0);
                Self {
                    kind,
                    shape: ObjectShape::Door {
                        half_len_m,
                        half_width_m: 0.008,
                    },
                    object,
                    goal: None,
                }
            }
        }
    }
}

/// Wraps an axis angle to [0, pi): a bar looks the same turned half a turn.
pub fn wrap_half_turn(a: f64) -> f64 {
    a.rem_euclid(PI)
}

/// Signed difference of two axis angles, in (-pi/2, pi/2].
pub fn axis_angle_diff(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(PI);
    if d > PI / 2.0 { d - PI } else { d }
}

/// True if the success condition holds at this moment.
pub fn success_now(kind: TaskKind, world: &World, goal: Option<&[f64]>) -> bool {
    match kind {
        TaskKind::Relocate => goal_error(kind, world, goal).is_some_and(|e| e < RELOCATE_TOL_M),
        TaskKind::Reorient => goal_error(kind, world, goal).is_some_and(|e| e < REORIENT_TOL_RAD),
        TaskKind::Open => door_angle(world) > OPEN_ANGLE_RAD,
    }
}

/// How far the object is from the task's success condition, in the task's
/// own unit ([`goal_error_unit`]): relocate, the puck's distance to the goal
/// (m); reorient, the bar's axis angle off the goal (rad, at most pi / 2);
/// open, the opening angle still missing to the success angle (rad, 0 once
/// open enough). `None` for a goal-conditioned task without a goal.
pub fn goal_error(kind: TaskKind, world: &World, goal: Option<&[f64]>) -> Option<f64> {
    let p = world.object_pose();
    match (kind, goal) {
        (TaskKind::Relocate, Some(g)) => {
            Some(((p.x_m - g[0]).powi(2) + (p.y_m - g[1]).powi(2)).sqrt())
        }
        (TaskKind::Reorient, Some(g)) => Some(axis_angle_diff(p.theta_rad, g[0]).abs()),
        (TaskKind::Open, _) => Some((OPEN_ANGLE_RAD - door_angle(world)).max(0.0)),
        _ => None,
    }
}

/// The unit of [`goal_error`] for a task.
pub fn goal_error_unit(kind: TaskKind) -> &'static str {
    match kind {
        TaskKind::Relocate => "m",
        TaskKind::Reorient | TaskKind::Open => "rad",
    }
}

/// Opening angle of the door (0 when closed).
pub fn door_angle(world: &World) -> f64 {
    let hinge = world.hinge_pose().map_or(0.0, |h| h.theta_rad);
    wrap_angle(world.object_pose().theta_rad - hinge)
}

/// Moves `cur` towards `target` by at most `max_step` (per coordinate group).
fn approach(cur: [f64; 3], target: [f64; 3], max_lin: f64, max_ang: f64) -> [f64; 3] {
    let dx = target[0] - cur[0];
    let dy = target[1] - cur[1];
    let d = (dx * dx + dy * dy).sqrt();
    let s = if d > max_lin { max_lin / d } else { 1.0 };
    let dth = wrap_angle(target[2] - cur[2]).clamp(-max_ang, max_ang);
    [cur[0] + s * dx, cur[1] + s * dy, cur[2] + dth]
}

fn lerp3(a: [f64; 3], b: [f64; 3], t: f64) -> [f64; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

fn close_to(a: [f64; 3], b: [f64; 3], lin: f64, ang: f64) -> bool {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt() < lin
        && wrap_angle(a[2] - b[2]).abs() < ang
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    PreGrasp,
    Approach,
    Close { step: usize },
    Act,
}

/// Scripted expert: smooth, rate-limited joint targets from privileged state.
#[derive(Debug, Clone)]
pub struct Expert {
    kind: TaskKind,
    phase: Phase,
    base_cmd: [f64; 3],
    fingers_cmd: [f64; 3],
    /// Reorient: which end of the bar the hand holds (+1 or -1), fixed at pre-grasp.
    bar_side: f64,
    /// Relocate: push direction, fixed when a grasp starts.
    push_dir: Option<[f64; 2]>,
    /// Reorient: the grasp pose, fixed when the approach starts (never chase a pushed bar).
    grasp_fixed: Option<[f64; 3]>,
    steps_in_phase: usize,
}

/// Base speed limits per control step.
const MAX_LIN_STEP_M: f64 = 0.011;
const MAX_ANG_STEP_RAD: f64 = 0.09;
const CLOSE_STEPS: usize = 6;

impl Expert {
    pub fn new(kind: TaskKind) -> Self {
        Self {
            kind,
            phase: Phase::PreGrasp,
            base_cmd: [HOME[0], HOME[1], HOME[2]],
            fingers_cmd: [HOME[3], HOME[4], HOME[5]],
            bar_side: 1.0,
            push_dir: None,
            grasp_fixed: None,
            steps_in_phase: 0,
        }
    }

    /// Starts over from the pre-grasp phase (after the object was moved).
    pub fn regrasp(&mut self) {
        self.push_dir = None;
        self.grasp_fixed = None;
        self.set_phase(Phase::PreGrasp);
    }

    fn set_phase(&mut self, p: Phase) {
        self.phase = p;
        self.steps_in_phase = 0;
    }

    /// Target base pose and finger pose for the grasp, and the stand-off direction.
    fn grasp_pose(&mut self, world: &World, goal: Option<&[f64]>) -> ([f64; 3], [f64; 2]) {
        let p = world.object_pose();
        match (self.kind, world.shape()) {
            (TaskKind::Relocate, ObjectShape::Disc { radius_m }) => {
                let g = goal.map_or([p.x_m, p.y_m + 0.1], |g| [g[0], g[1]]);
                let dir = *self.push_dir.get_or_insert_with(|| {
                    let d = [g[0] - p.x_m, g[1] - p.y_m];
                    let n = (d[0] * d[0] + d[1] * d[1]).sqrt().max(1e-9);
                    [d[0] / n, d[1] / n]
                });
                let off = PALM_HALF[1] + radius_m + 0.006;
                let yaw = (-dir[0]).atan2(dir[1]);
                ([p.x_m - dir[0] * off, p.y_m - dir[1] * off, yaw], dir)
            }
            (TaskKind::Reorient, ObjectShape::Bar { half_len_m, .. }) => {
                if self.phase == Phase::PreGrasp && self.steps_in_phase == 0 {
                    // Hold the end that lets the hand face away from its home (forward).
                    self.bar_side = if p.theta_rad.sin() >= 0.0 { 1.0 } else { -1.0 };
                }
                let u = [
                    self.bar_side * p.theta_rad.cos(),
                    self.bar_side * p.theta_rad.sin(),
                ];
                let off = half_len_m + PALM_HALF[1] + 0.012;
                let yaw = (-u[0]).atan2(u[1]);
                ([p.x_m - u[0] * off, p.y_m - u[1] * off, yaw], u)
            }
            (
                TaskKind::Open,
                ObjectShape::Door {
                    half_len_m,
                    half_width_m,
                },
            ) => {
                let hinge = world.hinge_pose().unwrap_or_default();
                let phi = door_angle(world) + hinge.theta_rad;
                let rho = 1.5 * half_len_m;
                let n = [-phi.sin(), phi.cos()];
                let off = 0.036 + half_width_m;
                let c = [hinge.x_m + rho * phi.cos(), hinge.y_m + rho * phi.sin()];
                ([c[0] - n[0] * off, c[1] - n[1] * off, phi], n)
            }
            _ => ([p.x_m, p.y_m, 0.0], [0.0, 1.0]),
        }
    }

    /// The next joint targets.
    pub fn act(&mut self, world: &World, goal: Option<&[f64]>) -> [f64; D_Q] {
        let (mut grasp, dir) = self.grasp_pose(world, goal);
        if self.kind == TaskKind::Reorient && self.phase != Phase::PreGrasp {
            grasp = *self.grasp_fixed.get_or_insert(grasp);
        }
        let contact_fingers = match self.kind {
            TaskKind::Relocate => FINGERS_CAGE,
            TaskKind::Reorient => FINGERS_PINCH,
            TaskKind::Open => FINGERS_FIST,
        };
        let approach_fingers = match self.kind {
            TaskKind::Open => FINGERS_FIST,
            _ => FINGERS_OPEN,
        };
        self.steps_in_phase += 1;
        match self.phase {
            Phase::PreGrasp => {
                let standoff = 0.11;
                let pre = [
                    grasp[0] - dir[0] * standoff,
                    grasp[1] - dir[1] * standoff,
                    grasp[2],
                ];
                self.base_cmd = approach(self.base_cmd, pre, MAX_LIN_STEP_M, MAX_ANG_STEP_RAD);
                // Travel with the fingers straight; open them once at the stand-off.
                let near = close_to(self.base_cmd, pre, 0.02, 0.2);
                let fingers = if near {
                    approach_fingers
                } else {
                    FINGERS_TRAVEL
                };
                self.fingers_cmd = approach_finger(self.fingers_cmd, fingers, 0.15);
                if close_to(self.base_cmd, pre, 1e-4, 1e-3)
                    && close_to(q_base(world), pre, 0.006, 0.06)
                    && close_to(self.fingers_cmd, approach_fingers, 1e-3, 1e-3)
                {
                    self.set_phase(Phase::Approach);
                }
            }
            Phase::Approach => {
                self.base_cmd =
                    approach(self.base_cmd, grasp, 0.6 * MAX_LIN_STEP_M, MAX_ANG_STEP_RAD);
                if close_to(self.base_cmd, grasp, 1e-4, 1e-3)
                    && close_to(q_base(world), grasp, 0.005, 0.06)
                    || self.steps_in_phase > 25
                {
                    self.set_phase(if self.kind == TaskKind::Open {
                        Phase::Act
                    } else {
                        Phase::Close { step: 0 }
                    });
                }
            }
            Phase::Close { step } => {
                let t = (step + 1) as f64 / CLOSE_STEPS as f64;
                self.fingers_cmd = lerp3(approach_fingers, contact_fingers, t.min(1.0));
                self.phase = Phase::Close { step: step + 1 };
                if step + 1 >= CLOSE_STEPS + 2 {
                    self.set_phase(Phase::Act);
                }
            }
            Phase::Act => match self.kind {
                TaskKind::Relocate => {
                    let g = goal.map_or([0.0, 0.0], |g| [g[0], g[1]]);
                    let p = world.object_pose();
                    // Keep the palm behind the puck along the line to the goal.
                    let off = [grasp[0] - p.x_m, grasp[1] - p.y_m];
                    let target = [g[0] + off[0], g[1] + off[1], self.base_cmd[2]];
                    self.base_cmd = approach(self.base_cmd, target, 0.8 * MAX_LIN_STEP_M, 0.0);
                }
                TaskKind::Reorient => {
                    // Turn the hand about the bar's centre.
                    // Closed loop on the bar's angle: the grip may slip a little.
                    let p = world.object_pose();
                    let err = axis_angle_diff(goal.map_or(p.theta_rad, |g| g[0]), p.theta_rad);
                    let yaw = self.base_cmd[2] + (0.8 * err).clamp(-0.05, 0.05);
                    let d = ((grasp[0] - p.x_m).powi(2) + (grasp[1] - p.y_m).powi(2)).sqrt();
                    let target = [p.x_m + d * yaw.sin(), p.y_m - d * yaw.cos(), yaw];
                    self.base_cmd = approach(self.base_cmd, target, MAX_LIN_STEP_M, 0.06);
                }
                TaskKind::Open => {
                    // Push ahead of the door's current angle.
                    let lead = 0.25;
                    let hinge = world.hinge_pose().unwrap_or_default();
                    let phi = (door_angle(world) + lead).min(1.5) + hinge.theta_rad;
                    let rho = ((grasp[0] + dir[0] * 0.04 - hinge.x_m).powi(2)
                        + (grasp[1] + dir[1] * 0.04 - hinge.y_m).powi(2))
                    .sqrt();
                    let n = [-phi.sin(), phi.cos()];
                    let c = [hinge.x_m + rho * phi.cos(), hinge.y_m + rho * phi.sin()];
                    let target = [c[0] - n[0] * 0.042, c[1] - n[1] * 0.042, phi];
                    self.base_cmd = approach(self.base_cmd, target, 0.7 * MAX_LIN_STEP_M, 0.05);
                }
            },
        }
        for (i, x) in self.base_cmd.iter_mut().enumerate() {
            *x = x.clamp(JOINT_LIMITS[i].0, JOINT_LIMITS[i].1);
        }
        let mut a = [0.0; D_Q];
        a[..3].copy_from_slice(&self.base_cmd);
        a[3..6].copy_from_slice(&self.fingers_cmd);
        a[6..9].copy_from_slice(&self.fingers_cmd);
        a
    }
}

fn approach_finger(cur: [f64; 3], target: [f64; 3], max_step: f64) -> [f64; 3] {
    let mut out = cur;
    for i in 0..3 {
        out[i] += (target[i] - cur[i]).clamp(-max_step, max_step);
    }
    out
}

fn q_base(world: &World) -> [f64; 3] {
    let q = world.q();
    [q[0], q[1], q[2]]
}
