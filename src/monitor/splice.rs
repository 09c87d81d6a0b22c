//! Switching from one plan to the next without a jump: find the point of the
//! new plan closest to where the robot is, blend onto the new plan over a few
//! steps, then follow it; every command is also held within a per-step change
//! limit, so no splice can ask the joints to leap.
//!
//! The blend runs from the outgoing plan, still advancing, onto the new one
//! with a quintic smoothstep weight, so the command keeps its velocity and
//! acceleration through the splice ([`BlendShape::Smooth`]). Blending from
//! the last command held still, with a linear weight, stops the motion for a
//! step and then restarts it: a jerk spike of the size of the motion's
//! velocity divided by the step time squared at every replan
//! ([`BlendShape::Linear`], kept for comparison). Both keep the command
//! moving the old plan's way during the blend, the first on the old plan's
//! course and the second from where the command stopped; a replan after a
//! perturbation needs the opposite. [`BlendShape::MinJerk`] leaves the last
//! commands' motion (position, velocity, acceleration) for the new plan's at
//! the blend's end along a quintic, the path with the least jerk between the
//! two.

use serde::{Deserialize, Serialize};

use crate::plan::Plan;

/// How a new plan takes over.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SpliceConfig {
    /// Steps over which the command moves from the last command onto the new
    /// plan (0: switch at once).
    pub blend_steps: usize,
    /// How many leading steps of the new plan are searched for the point
    /// closest to the current joint state.
    pub search_steps: usize,
    /// Largest change of a commanded joint between consecutive steps (joint
    /// units, rad or m): one value shared by all joints, or exactly one per joint; empty
    /// turns the limit off.
    pub max_step_delta: Vec<f64>,
    /// What the blend starts from and how its weight rises.
    pub blend: BlendShape,
}

/// How a splice blends onto a new plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BlendShape {
    /// From the outgoing plan, still advancing, with weight
    /// `6s^5 - 15s^4 + 10s^3` (zero velocity and acceleration at both ends).
    #[default]
    Smooth,
    /// From the last command held still, with weight rising linearly.
    Linear,
    /// From the last commands' position, velocity and acceleration to the new
    /// plan's at the blend's last step along a quintic (the least-jerk path
    /// between the two motions): nothing of the old plan's course is kept
    /// and nothing of the new plan is delayed.
    MinJerk,
}

impl Default for SpliceConfig {
    fn default() -> Self {
        Self {
            blend_steps: 10,
            search_steps: 20,
            max_step_delta: vec![0.2],
            blend: BlendShape::Smooth,
        }
    }
}

/// The quintic smoothstep on [0, 1].
fn smoothstep(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (s * (6.0 * s - 15.0) + 10.0)
}

/// What the follower was about to command when it switched, for the smooth
/// blend: the commands it would have given from the switch on (its own blend
/// in progress included, so a replan during a blend continues from the
/// blended commands, not from the bare plan it was leaving).
#[derive(Debug, Clone)]
struct Outgoing {
    start_step: usize,
    commands: Vec<Vec<f64>>,
}

impl Outgoing {
    fn action(&self, step: usize) -> Option<&[f64]> {
        self.commands
            .get(step.checked_sub(self.start_step)?)
            .map(Vec::as_slice)
    }
}

/// Index of the plan step (among the first `search_steps`) whose action is
/// closest to `q` in the Euclidean norm.
pub fn closest_index(plan: &Plan, q: &[f64], search_steps: usize) -> usize {
    let n = plan.horizon.min(search_steps.max(1));
    (0..n)
        .map(|k| {
            let d: f64 = plan
                .action(k)
                .iter()
                .zip(q)
                .map(|(&a, &b)| (f64::from(a) - b).powi(2))
                .sum();
            (k, d)
        })
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map_or(0, |(k, _)| k)
}

/// Follows one plan at a time, blending onto each new one.
#[derive(Debug, Clone)]
pub struct Follower {
    plan: Plan,
    plan_id: usize,
    /// Episode step at which `offset` is the plan index.
    start_step: usize,
    offset: usize,
    blend_from: Option<Vec<f64>>,
    outgoing: Option<Outgoing>,
    blend_steps: usize,
    blend: BlendShape,
    last_command: Option<Vec<f64>>,
    /// The two commands before the last (oldest first): the motion a
    /// [`BlendShape::MinJerk`] blend leaves from.
    earlier: Vec<Vec<f64>>,
    transit: Option<Transit>,
    max_step_delta: Vec<f64>,
}

/// A [`BlendShape::MinJerk`] blend: per joint the position, velocity and
/// acceleration (per step, per step squared) it leaves and the ones it
/// reaches `steps` steps later.
#[derive(Debug, Clone)]
struct Transit {
    /// Episode step of the blend's first command.
    start_step: usize,
    steps: usize,
    from: [Vec<f64>; 3],
    to: [Vec<f64>; 3],
}

impl Transit {
    /// The command `k` steps after the last one before the blend (1 to
    /// `steps`; at `steps` it is the plan's): quintic Hermite interpolation.
    fn command(&self, k: usize) -> Vec<f64> {
        let t = self.steps as f64;
        let s = (k as f64 / t).clamp(0.0, 1.0);
        let (s2, s3) = (s * s, s * s * s);
        let (s4, s5) = (s3 * s, s3 * s2);
        let h = [
            1.0 - 10.0 * s3 + 15.0 * s4 - 6.0 * s5,
            (s - 6.0 * s3 + 8.0 * s4 - 3.0 * s5) * t,
            (0.5 * s2 - 1.5 * s3 + 1.5 * s4 - 0.5 * s5) * t * t,
            10.0 * s3 - 15.0 * s4 + 6.0 * s5,
            (-4.0 * s3 + 7.0 * s4 - 3.0 * s5) * t,
            (0.5 * s3 - s4 + 0.5 * s5) * t * t,
        ];
        let [p0, v0, a0] = &self.from;
        let [p1, v1, a1] = &self.to;
        (0..p0.len())
            .map(|j| {
                h[0] * p0[j]
                    + h[1] * v0[j]
                    + h[2] * a0[j]
                    + h[3] * p1[j]
                    + h[4] * v1[j]
                    + h[5] * a1[j]
            })
            .collect()
    }
}

/// Position, velocity and acceleration at `p` from the point one step before
/// it (`q`) and two (`r`), by backward differences; what is missing counts
/// as standing still.
fn motion_at(p: &[f64], q: Option<&[f64]>, r: Option<&[f64]>) -> [Vec<f64>; 3] {
    let still = vec![0.0; p.len()];
    let v = q.map_or_else(
        || still.clone(),
        |q| p.iter().zip(q).map(|(a, b)| a - b).collect(),
    );
    let a = match (q, r) {
        (Some(q), Some(r)) => p
            .iter()
            .zip(q)
            .zip(r)
            .map(|((a, b), c)| a - 2.0 * b + c)
            .collect(),
        _ => still,
    };
    [p.to_vec(), v, a]
}

impl Follower {
    /// Starts on `plan` at `step` with plan index 0 and no blend.
    pub fn new(plan: Plan, plan_id: usize, step: usize, cfg: &SpliceConfig) -> Self {
        Self {
            plan,
            plan_id,
            start_step: step,
            offset: 0,
            blend_from: None,
            outgoing: None,
            blend_steps: 0,
            blend: cfg.blend,
            last_command: None,
            earlier: Vec::new(),
            transit: None,
            max_step_delta: cfg.max_step_delta.clone(),
        }
    }

    /// The plan followed, as given (the monitor gives it the actions only).
    pub fn plan(&self) -> &Plan {
        &self.plan
    }
    pub fn plan_id(&self) -> usize {
        self.plan_id
    }
    /// The command issued last.
    pub fn last_command(&self) -> Option<&[f64]> {
        self.last_command.as_deref()
    }

    /// The plan index that stands for episode `step` (held at the last step
    /// once the plan runs out).
    pub fn index_at(&self, step: usize) -> usize {
        let i = self.offset + step.saturating_sub(self.start_step);
        i.min(self.plan.horizon.saturating_sub(1))
    }

    /// Switches to `plan` at `step`, entering it at `splice_index`.
    pub fn switch(
        &mut self,
        plan: Plan,
        plan_id: usize,
        step: usize,
        splice_index: usize,
        cfg: &SpliceConfig,
    ) {
        self.blend = cfg.blend;
        self.blend_steps = cfg.blend_steps;
        self.max_step_delta.clone_from(&cfg.max_step_delta);
        self.transit = None;
        match cfg.blend {
            BlendShape::Linear => {
                self.blend_from = self.last_command.clone();
                self.outgoing = None;
            }
            BlendShape::MinJerk => {
                self.blend_from = None;
                self.outgoing = None;
                let steps = cfg.blend_steps;
                if let Some(last) = self.last_command.as_deref().filter(|_| steps > 0) {
                    let before = |k: usize| {
                        let n = self.earlier.len();
                        n.checked_sub(k)
                            .and_then(|i| self.earlier.get(i))
                            .map(Vec::as_slice)
                    };
                    let from = motion_at(last, before(1), before(2));
                    // The plan's motion where the blend ends (its index for
                    // the blend's last step), by the same differences.
                    let end = (splice_index + steps - 1).min(plan.horizon.saturating_sub(1));
                    let action = |k: Option<usize>| -> Option<Vec<f64>> {
                        k.filter(|&k| k < plan.horizon)
                            .map(|k| plan.action(k).iter().map(|&v| f64::from(v)).collect())
                    };
                    let to = match action(Some(end)) {
                        Some(p) => {
                            let (q, r) = (action(end.checked_sub(1)), action(end.checked_sub(2)));
                            motion_at(&p, q.as_deref(), r.as_deref())
                        }
                        None => from.clone(),
                    };
                    self.transit = Some(Transit {
                        start_step: step,
                        steps,
                        from,
                        to,
                    });
                }
            }
            // Without a command yet there is nothing to blend from.
            BlendShape::Smooth => {
                self.blend_from = None;
                self.outgoing = if self.last_command.is_some() && cfg.blend_steps > 0 {
                    let mut old = self.clone();
                    Some(Outgoing {
                        start_step: step,
                        commands: (step..step + cfg.blend_steps)
                            .map(|s| old.command(s))
                            .collect(),
                    })
                } else {
                    None
                };
            }
        }
        self.plan = plan;
        self.plan_id = plan_id;
        self.start_step = step;
        self.offset = splice_index;
    }

    /// The joint command for episode `step` (call once per step, in order).
    pub fn command(&mut self, step: usize) -> Vec<f64> {
        let d_q = self.plan.d_q;
        let mut cmd: Vec<f64> = if self.plan.horizon == 0 {
            self.last_command.clone().unwrap_or_else(|| vec![0.0; d_q])
        } else {
            self.plan
                .action(self.index_at(step))
                .iter()
                .map(|&v| f64::from(v))
                .collect()
        };
        if let Some(t) = &self.transit {
            match step.checked_sub(t.start_step) {
                Some(into) if into < t.steps => cmd = t.command(into + 1),
                Some(_) => self.transit = None,
                None => {}
            }
        }
        let into = step.saturating_sub(self.start_step);
        if let Some(from) = &self.blend_from {
            if into < self.blend_steps {
                let alpha = (into + 1) as f64 / self.blend_steps as f64;
                for (c, &f) in cmd.iter_mut().zip(from) {
                    *c = f + alpha * (*c - f);
                }
            } else {
                self.blend_from = None;
            }
        }
        if let Some(out) = &self.outgoing {
            match out.action(step) {
                Some(old) if into < self.blend_steps => {
                    let w = smoothstep((into + 1) as f64 / (self.blend_steps + 1) as f64);
                    for (c, &o) in cmd.iter_mut().zip(old) {
                        *c = o + w * (*c - o);
                    }
                }
                _ => self.outgoing = None,
            }
        }
        if let Some(last) = &self.last_command {
            let limits = &self.max_step_delta;
            for (j, (c, &l)) in cmd.iter_mut().zip(last).enumerate() {
                let limit = if limits.len() == 1 {
                    limits.first()
                } else {
                    limits.get(j)
                };
                if let Some(&m) = limit {
                    *c = c.clamp(l - m.abs(), l + m.abs());
                }
            }
        }
        if let Some(last) = self.last_command.replace(cmd.clone()) {
            if self.earlier.len() == 2 {
                self.earlier.remove(0);
            }
            self.earlier.push(last);
        }
        cmd
    }
}
