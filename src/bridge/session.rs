//! The bridge's session as a state machine with no sockets and no clock of
//! its own: [`BridgeCore`] takes the client's messages and the time, asks a
//! [`Robot`] for measurements and gives it commands, and returns the messages
//! to send back. The hello (token, protocol version, joint order), plan
//! ordering and shape, start times and expiry, the safety rules, the slow
//! ramp to a first plan, holds (requested, watchdog, plan end, task over,
//! client gone) and the latched stop all live here, so they are tested
//! directly; the gRPC service in `server` only moves messages and keeps time.

use super::PROTOCOL_VERSION;
use super::proto::{self, bridge_message, client_message};
use super::safety::{self, JointLimits, PlanInput, SafetyConfig};

/// What a robot measures at one control tick.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RobotState {
    /// Measured joint positions.
    pub position: Vec<f64>,
    /// The task's goal, when it has one.
    pub goal: Option<Vec<f64>>,
    /// Tracked object points (pixels) and their visibility.
    pub points_px: Vec<[f32; 2]>,
    pub visible: Vec<bool>,
}

/// The robot behind a bridge: what it is, what it measures, and how it takes
/// a command. Each tick the core calls [`Robot::act`] once (unless the task
/// is over) and then [`Robot::observe`] once.
pub trait Robot {
    fn name(&self) -> &str;
    /// Joint names and limits, in the robot's joint order.
    fn limits(&self) -> &[JointLimits];
    fn control_dt_secs(&self) -> f64;
    /// The current measurement (may advance the robot's own events).
    fn observe(&mut self) -> RobotState;
    /// Moves toward joint targets for one control period.
    fn act(&mut self, command: &[f64]);
    /// The robot's task is over (an episode's end); it takes no more commands.
    fn done(&self) -> bool;
    /// The task's own success rule holds.
    fn success(&self) -> bool;
    /// The task's name and its episode's length in ticks, where it has them.
    fn task(&self) -> Option<(String, u32)> {
        None
    }
    /// Whether [`Robot::reset`] works.
    fn can_reset(&self) -> bool {
        false
    }
    /// A new episode: the scene of `seed`, with `perturbations` at their
    /// ticks (tick t is the measurement after the t-th command).
    fn reset(&mut self, _seed: u64, _perturbations: &[proto::Perturbation]) -> Result<(), String> {
        Err("this robot cannot reset its scene".into())
    }
    /// Whether the robot has a controller of its own ([`Robot::expert_command`]).
    fn has_expert(&self) -> bool {
        false
    }
    /// Its own controller's command for this tick.
    fn expert_command(&mut self) -> Option<Vec<f64>> {
        None
    }
    /// What the task did to the scene since the last call.
    fn take_events(&mut self) -> Vec<proto::Event> {
        Vec::new()
    }
}

/// The time as the core sees it: wall-clock nanoseconds (for plan start
/// times, expiry and stamps) and a monotonic clock in seconds (for the
/// watchdog).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Now {
    pub wall_ns: i64,
    pub monotonic_secs: f64,
}

/// How a bridge session runs.
#[derive(Debug, Clone)]
pub struct CoreConfig {
    /// Shared secret a client must present.
    pub token: String,
    pub safety: SafetyConfig,
    /// No heartbeat or plan for this long while executing: hold position.
    pub watchdog_secs: f64,
    /// Nothing from the client for this long, in any mode: the session ends
    /// (the robot held), so a silent or half-open client cannot keep the
    /// bridge's one session slot.
    pub idle_secs: f64,
}

/// The idle limit of the reference bridge's sessions, seconds.
pub const SESSION_IDLE_SECS: f64 = 5.0;

/// A plan the bridge accepted (from the point it is entered at).
#[derive(Debug, Clone)]
struct Active {
    id: u64,
    positions: Vec<f64>,
    steps: usize,
    dt_secs: f64,
    /// Control ticks since it was accepted.
    ticks: usize,
    /// Ticks of the ramp from `ramp_from` to the first point (0: none).
    ramp_ticks: usize,
    ramp_from: Vec<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    Idle,
    Executing,
    Holding,
    Stopped,
}

/// A refusal message.
pub fn refusal(plan_id: u64, sequence: u64, rule: &str, reason: String) -> proto::BridgeMessage {
    refusal_message(refuse(plan_id, sequence, rule, reason))
}

fn refuse(plan_id: u64, sequence: u64, rule: &str, reason: String) -> proto::Refusal {
    proto::Refusal {
        plan_id,
        sequence,
        rule: rule.into(),
        reason,
    }
}

fn refusal_message(r: proto::Refusal) -> proto::BridgeMessage {
    proto::BridgeMessage {
        kind: Some(bridge_message::Kind::Refusal(r)),
    }
}

/// Checks a hello against a robot's joints; the reason it is refused, if it is.
pub fn check_hello(
    hello: &proto::Hello,
    token: &str,
    joints: &[JointLimits],
) -> Result<(), String> {
    if hello.protocol_version != PROTOCOL_VERSION {
        return Err(format!(
            "protocol version {} is not spoken here (the bridge speaks {PROTOCOL_VERSION})",
            hello.protocol_version
        ));
    }
    if hello.token != token {
        return Err("wrong token".into());
    }
    let ours: Vec<&str> = joints.iter().map(|j| j.name.as_str()).collect();
    // No joints: a client that only watches (its plans are refused).
    if !hello.joint_names.is_empty() && hello.joint_names != ours {
        return Err(format!(
            "joint order {:?} differs from the robot's {:?}",
            hello.joint_names, ours
        ));
    }
    Ok(())
}

/// The robot description a bridge sends after a good hello.
pub fn describe(robot: &dyn Robot) -> proto::RobotDescription {
    let (task, episode_steps) = robot.task().unwrap_or_default();
    proto::RobotDescription {
        protocol_version: PROTOCOL_VERSION,
        robot: robot.name().into(),
        joints: robot
            .limits()
            .iter()
            .map(|l| proto::JointLimits {
                name: l.name.clone(),
                position_min: l.position_min,
                position_max: l.position_max,
                velocity_max: l.velocity_max,
                acceleration_max: l.acceleration_max,
                jerk_max: l.jerk_max,
            })
            .collect(),
        control_rate_hz: 1.0 / robot.control_dt_secs(),
        command_space: proto::CommandSpace::JointPosition as i32,
        task,
        episode_steps,
        can_reset: robot.can_reset(),
        has_expert: robot.has_expert(),
        ..Default::default()
    }
}

/// One session of a bridge, after its hello was accepted.
pub struct BridgeCore {
    cfg: CoreConfig,
    limits: Vec<JointLimits>,
    control_dt: f64,
    /// The latest measurement.
    obs: RobotState,
    mode: Mode,
    hold_reason: String,
    hold_cause: proto::HoldCause,
    hold_at: Vec<f64>,
    last_cmd: Vec<f64>,
    last_q: Vec<f64>,
    active: Option<Active>,
    last_sequence: Option<u64>,
    last_heard_secs: f64,
    client_gone: bool,
    tick: u64,
    clamps_out: Vec<proto::Clamp>,
    /// A plan to start at a later bridge time, and the plans to take this tick.
    scheduled: Option<proto::PlanSegment>,
    due: Vec<proto::PlanSegment>,
    /// A stop outlives the session that sent it: its reason, until cleared.
    latched: Option<String>,
    /// The client named no joints: it watches, its plans are refused.
    watching: bool,
    /// A reset to apply at the next tick, resets so far, and the scene's seed.
    pending_reset: Option<proto::Reset>,
    episode: u64,
    seed: u64,
    /// The robot's own controller drives this episode.
    expert: bool,
}

impl BridgeCore {
    /// A session on `robot` starting at `now`; `latched` is a stop left by an
    /// earlier session (the session then starts stopped). Refused when the
    /// robot's limits are unusable ([`safety::check_limits`]) or its
    /// measurement does not fit them.
    pub fn new(
        cfg: CoreConfig,
        robot: &mut dyn Robot,
        latched: Option<String>,
        now: Now,
    ) -> Result<Self, String> {
        safety::check_limits(robot.limits())?;
        let obs = robot.observe();
        if obs.position.len() != robot.limits().len() || obs.position.iter().any(|v| !v.is_finite())
        {
            return Err(format!(
                "the robot measures {} joint positions ({:?}) for {} joints",
                obs.position.len(),
                obs.position,
                robot.limits().len()
            ));
        }
        let mut core = Self {
            cfg,
            limits: robot.limits().to_vec(),
            control_dt: robot.control_dt_secs(),
            hold_at: obs.position.clone(),
            last_cmd: obs.position.clone(),
            last_q: obs.position.clone(),
            obs,
            mode: Mode::Idle,
            hold_reason: String::new(),
            hold_cause: proto::HoldCause::Unspecified,
            active: None,
            last_sequence: None,
            last_heard_secs: now.monotonic_secs,
            client_gone: false,
            tick: 0,
            clamps_out: Vec::new(),
            scheduled: None,
            due: Vec::new(),
            latched: None,
            watching: false,
            pending_reset: None,
            episode: 0,
            seed: 0,
            expert: false,
        };
        if let Some(why) = latched {
            core.mode = Mode::Stopped;
            core.hold_reason = format!("{why} (latched; clear the stop to move)");
            core.hold_cause = proto::HoldCause::Stop;
            core.latched = Some(why);
        }
        Ok(core)
    }

    /// The client only watches (its hello named no joints): plans are refused.
    pub fn watch_only(&mut self) {
        self.watching = true;
    }

    /// The stop latched now (kept by the bridge for the next session).
    pub fn latched(&self) -> Option<&str> {
        self.latched.as_deref()
    }

    /// The client closed its stream or went away: the next tick holds, and
    /// the session ends after it.
    pub fn client_gone(&mut self) {
        self.client_gone = true;
    }

    /// Whether the session is over (after the tick that reported it).
    pub fn is_over(&self) -> bool {
        self.client_gone
    }

    fn hold_here(&mut self, cause: proto::HoldCause, reason: String) {
        self.expert = false;
        self.mode = Mode::Holding;
        self.hold_cause = cause;
        self.hold_reason = reason;
        self.hold_at = self.obs.position.clone();
        self.active = None;
    }

    /// Takes one message from the client; returns what to send back.
    pub fn on_message(&mut self, m: proto::ClientMessage, now: Now) -> Vec<proto::BridgeMessage> {
        self.last_heard_secs = now.monotonic_secs;
        let mut out = Vec::new();
        match m.kind {
            Some(client_message::Kind::Heartbeat(_)) | None => {}
            Some(client_message::Kind::Hello(_)) => {
                out.push(refusal(0, 0, "hello", "a session has one hello".into()));
            }
            Some(client_message::Kind::Stop(s)) => {
                self.mode = Mode::Stopped;
                self.hold_at = self.obs.position.clone();
                self.hold_reason = format!("stopped by the client: {}", s.reason);
                self.hold_cause = proto::HoldCause::Stop;
                self.latched = Some(self.hold_reason.clone());
                self.active = None;
                self.scheduled = None;
                self.due.clear();
            }
            Some(client_message::Kind::ClearStop(_)) => {
                self.latched = None;
                if self.mode == Mode::Stopped {
                    self.mode = Mode::Holding;
                    self.hold_reason = "stop cleared; holding".into();
                    self.hold_cause = proto::HoldCause::Requested;
                }
            }
            Some(client_message::Kind::Hold(_)) => {
                if self.mode != Mode::Stopped {
                    self.hold_here(proto::HoldCause::Requested, "hold requested".into());
                    self.scheduled = None;
                    self.due.clear();
                }
            }
            Some(client_message::Kind::Plan(p)) => {
                if let Err(r) = self.receive_plan(p, now) {
                    out.push(refusal_message(r));
                }
            }
            Some(client_message::Kind::Reset(r)) => {
                if self.mode == Mode::Stopped {
                    out.push(refusal(
                        0,
                        0,
                        "stopped",
                        "the bridge is stopped; clear the stop first".into(),
                    ));
                } else {
                    // Applied at the next tick, with the robot at hand.
                    self.pending_reset = Some(r);
                }
            }
        }
        out
    }

    /// Checks a plan's order and shape and files it to start now or later.
    fn receive_plan(&mut self, p: proto::PlanSegment, now: Now) -> Result<(), proto::Refusal> {
        if self.watching {
            return Err(refuse(
                p.plan_id,
                p.sequence,
                "hello",
                "a client that named no joints only watches".into(),
            ));
        }
        if self.expert {
            return Err(refuse(
                p.plan_id,
                p.sequence,
                "expert",
                "the robot's own controller drives this episode".into(),
            ));
        }
        if self.mode == Mode::Stopped {
            return Err(refuse(
                p.plan_id,
                p.sequence,
                "stopped",
                "the bridge is stopped; clear the stop first".into(),
            ));
        }
        if let Some(last) = self.last_sequence.filter(|&s| p.sequence <= s) {
            return Err(refuse(
                p.plan_id,
                p.sequence,
                "sequence",
                format!(
                    "sequence {} after {last}: out of order or repeated",
                    p.sequence
                ),
            ));
        }
        self.last_sequence = Some(p.sequence);
        let d_q = self.limits.len().max(1);
        let rows = p.positions.len() / d_q;
        if p.steps as usize != rows
            || !p.positions.len().is_multiple_of(d_q)
            || (!p.velocities.is_empty() && p.velocities.len() != p.positions.len())
        {
            return Err(refuse(
                p.plan_id,
                p.sequence,
                "shape",
                format!(
                    "{} steps with {} positions and {} velocities for {d_q} joints",
                    p.steps,
                    p.positions.len(),
                    p.velocities.len()
                ),
            ));
        }
        match p.start {
            // Later: it waits (a newer plan replaces it).
            Some(proto::plan_segment::Start::StartTimeNs(t)) if t > now.wall_ns => {
                self.scheduled = Some(p);
            }
            _ => {
                self.scheduled = None;
                self.due.push(p);
            }
        }
        Ok(())
    }

    /// Accepts a due plan after the safety rules, or says why not.
    fn accept(&mut self, p: proto::PlanSegment, now: Now) -> Result<(), proto::Refusal> {
        let d_q = self.limits.len();
        // A plan that started in the past is entered where it is now (or at
        // its splice index, if that is later).
        let late_steps = match p.start {
            Some(proto::plan_segment::Start::StartTimeNs(t))
                if p.dt_secs.is_finite() && p.dt_secs > 0.0 =>
            {
                (now.wall_ns.saturating_sub(t).max(0) as f64 * 1e-9 / p.dt_secs).floor() as usize
            }
            _ => 0,
        };
        if late_steps >= p.steps as usize {
            return Err(refuse(
                p.plan_id,
                p.sequence,
                "expired",
                format!(
                    "its {} steps of {} s ended before it arrived ({} steps late)",
                    p.steps, p.dt_secs, late_steps
                ),
            ));
        }
        // The first-step rule applies to where the plan is entered.
        let entered = (p.splice_index as usize)
            .max(late_steps)
            .min(p.steps.saturating_sub(1) as usize);
        let positions = if entered > 0 && p.positions.len() >= (entered + 1) * d_q {
            &p.positions[entered * d_q..]
        } else {
            &p.positions[..]
        };
        let input = PlanInput {
            positions,
            dt_secs: p.dt_secs,
            valid_until_ns: (p.valid_until_ns != 0).then_some(p.valid_until_ns),
            now_ns: now.wall_ns,
            measured: Some((&self.obs.position, 0.0)),
        };
        let checked = safety::check_plan(&self.limits, &self.cfg.safety, &input)
            .map_err(|r| refuse(p.plan_id, p.sequence, r.rule.name(), r.reason))?;
        for c in &checked.clamps {
            self.clamps_out.push(proto::Clamp {
                plan_id: p.plan_id,
                step: (c.step + entered) as u32,
                joint: c.joint.clone(),
                rule: c.rule.name().into(),
                requested: c.requested,
                applied: c.applied,
            });
        }
        let steps = checked.positions.len() / d_q.max(1);
        // A first plan (or one after a hold) starts with a ramp at a quarter
        // of the speed limit.
        let ramp_ticks = if self.mode == Mode::Executing {
            0
        } else {
            self.limits
                .iter()
                .enumerate()
                .map(|(k, l)| {
                    let d = (checked.positions[k] - self.last_cmd[k]).abs();
                    (d / (0.25 * l.velocity_max * self.control_dt)).ceil() as usize
                })
                .max()
                .unwrap_or(0)
        };
        self.active = Some(Active {
            id: p.plan_id,
            positions: checked.positions,
            steps,
            dt_secs: p.dt_secs,
            ticks: 0,
            ramp_ticks,
            ramp_from: self.last_cmd.clone(),
        });
        self.mode = Mode::Executing;
        self.hold_reason.clear();
        self.hold_cause = proto::HoldCause::Unspecified;
        Ok(())
    }

    /// Takes the plans that are due (a scheduled one whose start has come).
    fn take_due(&mut self, now: Now) -> Vec<proto::BridgeMessage> {
        if let Some(p) = self.scheduled.take_if(|p| {
            matches!(p.start, Some(proto::plan_segment::Start::StartTimeNs(t)) if t <= now.wall_ns)
        }) {
            self.due.push(p);
        }
        let mut out = Vec::new();
        for p in std::mem::take(&mut self.due) {
            if let Err(r) = self.accept(p, now) {
                out.push(refusal_message(r));
            }
        }
        out
    }

    /// The target this tick: the accepted plan advanced one control period
    /// per tick (interpolated when its dt differs), after a ramp at a quarter
    /// of the speed limit to its first point. Returns the target, whether it
    /// ramps, and the plan index.
    fn target(&mut self) -> (Vec<f64>, bool, usize) {
        let control_dt = self.control_dt;
        let d_q = self.limits.len();
        let (Some(a), Mode::Executing) = (&mut self.active, self.mode) else {
            return (self.hold_at.clone(), false, 0);
        };
        let row = |a: &Active, i: usize| a.positions[i * d_q..(i + 1) * d_q].to_vec();
        if a.ramp_ticks > 0 && a.ticks < a.ramp_ticks {
            a.ticks += 1;
            let s = a.ticks as f64 / a.ramp_ticks as f64;
            let target = a
                .ramp_from
                .iter()
                .zip(row(a, 0))
                .map(|(f, p)| f + (p - f) * s)
                .collect();
            return (target, true, 0);
        }
        let done = a.ticks - a.ramp_ticks;
        a.ticks += 1;
        let pos = done as f64 * control_dt / a.dt_secs;
        let i0 = (pos.floor() as usize).min(a.steps - 1);
        let i1 = (i0 + 1).min(a.steps - 1);
        let f = (pos - i0 as f64).clamp(0.0, 1.0);
        let (r0, r1) = (row(a, i0), row(a, i1));
        let target = r0.iter().zip(&r1).map(|(x, y)| x + (y - x) * f).collect();
        if pos >= (a.steps - 1) as f64 {
            let (id, last) = (a.id, row(a, a.steps - 1));
            self.mode = Mode::Holding;
            self.hold_reason = format!("plan {id} finished; holding");
            self.hold_cause = proto::HoldCause::PlanFinished;
            self.hold_at = last;
        }
        (target, false, i0)
    }

    /// One control tick: takes due plans, applies the holds, commands the
    /// robot (within its limits and the speed limit from the last command,
    /// whatever happened before), measures it, and returns what to send:
    /// refusals, the status and the tracked points.
    pub fn tick(&mut self, robot: &mut dyn Robot, now: Now) -> Vec<proto::BridgeMessage> {
        let mut out = Vec::new();
        if let Some(r) = self.pending_reset.take()
            && let Err(why) = self.reset(robot, &r)
        {
            out.push(refusal(0, 0, "reset", why));
        }
        out.extend(self.take_due(now));
        if self.client_gone && self.mode != Mode::Stopped {
            self.hold_here(
                proto::HoldCause::ClientGone,
                "the client went away; holding".into(),
            );
        }
        let silent_secs = now.monotonic_secs - self.last_heard_secs;
        // Heard from within the limit; a NaN limit is never met, so it holds.
        let heard_recently = silent_secs <= self.cfg.watchdog_secs;
        if self.mode == Mode::Executing && !heard_recently {
            self.hold_here(
                proto::HoldCause::Watchdog,
                format!("watchdog: nothing from the client for {silent_secs:.2} s"),
            );
        }
        let heard_lately = silent_secs <= self.cfg.idle_secs;
        if !heard_lately && !self.client_gone {
            if self.mode != Mode::Stopped {
                self.hold_here(
                    proto::HoldCause::ClientGone,
                    format!("nothing from the client for {silent_secs:.1} s; the session ends"),
                );
            }
            self.client_gone = true;
        }
        let (mut target, ramping, index) = self.target();
        if self.expert && self.mode == Mode::Executing {
            match robot.expert_command() {
                Some(c) if c.len() == target.len() && c.iter().all(|v| v.is_finite()) => target = c,
                _ => self.hold_here(
                    proto::HoldCause::Fault,
                    "the robot's own controller gave no usable command".into(),
                ),
            }
        }
        let control_dt = self.control_dt;
        let cmd: Vec<f64> = target
            .iter()
            .zip(&self.last_cmd)
            .zip(&self.limits)
            .map(|((t, prev), l)| {
                let step = l.velocity_max * control_dt;
                t.clamp(prev - step, prev + step)
                    .clamp(l.position_min, l.position_max)
            })
            .collect();
        if !robot.done() {
            robot.act(&cmd);
            self.obs = robot.observe();
        } else if self.mode == Mode::Executing {
            self.mode = Mode::Holding;
            self.hold_reason = "the episode is over; holding".into();
            self.hold_cause = proto::HoldCause::TaskOver;
        }
        self.last_cmd = cmd.clone();
        let velocity: Vec<f64> = self
            .obs
            .position
            .iter()
            .zip(&self.last_q)
            .map(|(a, b)| (a - b) / control_dt)
            .collect();
        self.last_q = self.obs.position.clone();
        self.tick += 1;
        // What the task did this tick comes before the tick's status.
        out.extend(
            robot
                .take_events()
                .into_iter()
                .map(|e| proto::BridgeMessage {
                    kind: Some(bridge_message::Kind::Event(e)),
                }),
        );
        out.push(self.status(robot, now, cmd, velocity, ramping, index));
        out.push(proto::BridgeMessage {
            kind: Some(bridge_message::Kind::Points(proto::TrackedPoints {
                stamp_ns: now.wall_ns,
                x_px: self.obs.points_px.iter().map(|p| p[0]).collect(),
                y_px: self.obs.points_px.iter().map(|p| p[1]).collect(),
                visible: self.obs.visible.clone(),
            })),
        });
        out
    }

    /// Starts a new episode on `robot`: ticks from 0, holding where it is
    /// (or driven by its own controller).
    fn reset(&mut self, robot: &mut dyn Robot, r: &proto::Reset) -> Result<(), String> {
        if r.expert && !robot.has_expert() {
            return Err("this robot has no controller of its own".into());
        }
        robot.reset(r.seed, &r.perturbations)?;
        self.obs = robot.observe();
        // Events of the scene's set-up are not the episode's.
        robot.take_events();
        self.tick = 0;
        self.episode += 1;
        self.seed = r.seed;
        self.expert = r.expert;
        self.active = None;
        self.scheduled = None;
        self.due.clear();
        self.hold_at = self.obs.position.clone();
        self.last_cmd = self.obs.position.clone();
        self.last_q = self.obs.position.clone();
        self.hold_reason.clear();
        self.hold_cause = proto::HoldCause::Unspecified;
        self.mode = if r.expert {
            Mode::Executing
        } else {
            Mode::Idle
        };
        Ok(())
    }

    fn status(
        &mut self,
        robot: &dyn Robot,
        now: Now,
        command: Vec<f64>,
        velocity: Vec<f64>,
        ramping: bool,
        index: usize,
    ) -> proto::BridgeMessage {
        let mode = match (self.mode, ramping) {
            (Mode::Executing, true) => proto::Mode::Ramping,
            (Mode::Executing, false) => proto::Mode::Executing,
            (Mode::Idle, _) => proto::Mode::Idle,
            (Mode::Holding, _) => proto::Mode::Holding,
            (Mode::Stopped, _) => proto::Mode::Stopped,
        };
        let status = proto::Status {
            bridge_time_ns: now.wall_ns,
            mode: mode as i32,
            executing_plan_id: self.active.as_ref().map_or(0, |a| a.id),
            executing_index: index as u32,
            position: self.obs.position.clone(),
            velocity,
            measured_time_ns: now.wall_ns,
            clamps: std::mem::take(&mut self.clamps_out),
            faults: Vec::new(),
            estop: self.mode == Mode::Stopped,
            hold_reason: self.hold_reason.clone(),
            hold_cause: self.hold_cause as i32,
            goal: self.obs.goal.clone().unwrap_or_default(),
            task_success: robot.success(),
            command,
            tick: self.tick,
            seed: self.seed,
            episode: self.episode,
            expert: self.expert,
        };
        proto::BridgeMessage {
            kind: Some(bridge_message::Kind::Status(status)),
        }
    }
}
