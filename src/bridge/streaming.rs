//! The streaming client's session as a state machine with no sockets:
//! [`StreamCore`] takes each message from the bridge with the time, plans from
//! the first measured state, runs the monitor over the tracked points while
//! the bridge executes, checks every plan with the bridge's own safety rules
//! before it goes out, and says what to send and when the session is over.
//! `client::stream` only moves messages and keeps time.

use super::client::{BridgeError, SessionEnd, StreamConfig, StreamEvent, StreamReport};
use super::proto::{self, bridge_message, client_message};
use super::record::EpisodeLog;
use super::safety::{self, JointLimits, PlanInput, SafetyConfig};
use crate::monitor::{Monitor, MonitorConfig, MonitorInput, PlanSource};
use crate::plan::Plan;
use crate::recording::Split;

/// What the session does after a message.
#[derive(Debug, Clone, PartialEq)]
pub enum Next {
    /// Send these (possibly none) and go on.
    Continue(Vec<proto::ClientMessage>),
    /// Send these; the session ended as `end`.
    Finish(Vec<proto::ClientMessage>, SessionEnd),
    /// The tick budget ran out: send these and Hold, wait for the bridge to
    /// confirm holding, then end with [`SessionEnd::MaxTicks`].
    HoldAndConfirm(Vec<proto::ClientMessage>),
}

/// A client message of `kind`.
pub fn message(kind: client_message::Kind) -> proto::ClientMessage {
    proto::ClientMessage { kind: Some(kind) }
}

/// The Hold request.
pub fn hold() -> proto::ClientMessage {
    message(client_message::Kind::Hold(proto::Hold {}))
}

/// The limits a robot description carries.
pub fn limits_of(robot: &proto::RobotDescription) -> Vec<JointLimits> {
    robot
        .joints
        .iter()
        .map(|j| JointLimits {
            name: j.name.clone(),
            position_min: j.position_min,
            position_max: j.position_max,
            velocity_max: j.velocity_max,
            acceleration_max: j.acceleration_max,
            jerk_max: j.jerk_max,
        })
        .collect()
}

/// A plan's joint positions from step `from` on, row-major.
fn positions_from(plan: &Plan, from: usize) -> Vec<f64> {
    (from..plan.horizon)
        .flat_map(|t| plan.action(t).iter().map(|&v| f64::from(v)))
        .collect()
}

/// The plan message for `plan` from step `from`.
/// The plan message of `positions` (rows of `d_q`), as the local check
/// passed them (clamped, with the clamp policy).
fn plan_message(
    plan_id: u64,
    sequence: u64,
    positions: Vec<f64>,
    d_q: usize,
    dt_secs: f64,
) -> proto::ClientMessage {
    message(client_message::Kind::Plan(proto::PlanSegment {
        plan_id,
        sequence,
        start: Some(proto::plan_segment::Start::StartOnReceipt(true)),
        dt_secs,
        steps: (positions.len() / d_q.max(1)) as u32,
        positions,
        velocities: Vec::new(),
        valid_until_ns: 0,
        splice_index: 0,
    }))
}

/// The bridge's rules on a plan before it is sent, from the measured joints
/// and how old they are.
fn check_local(
    limits: &[JointLimits],
    cfg: &SafetyConfig,
    positions: &[f64],
    dt_secs: f64,
    measured: &[f64],
    age_secs: f64,
) -> Result<safety::Checked, safety::Refusal> {
    safety::check_plan(
        limits,
        cfg,
        &PlanInput {
            positions,
            dt_secs,
            valid_until_ns: None,
            now_ns: 0,
            // The state is as old as the time since it arrived (planning
            // from it takes some of that).
            measured: Some((measured, age_secs)),
        },
    )
}

/// The first-step limit: the flag's, which may not exceed the robot's;
/// else the robot's; else the client's default.
fn first_step_limit(
    cfg: &StreamConfig,
    robot: &proto::RobotDescription,
) -> Result<Option<f64>, BridgeError> {
    let theirs = robot.max_first_step;
    if !(theirs.is_finite() && theirs >= 0.0) {
        return Err(BridgeError::Protocol(format!(
            "the robot's max_first_step {theirs}: expected a finite number at least 0"
        )));
    }
    let theirs = (theirs > 0.0).then_some(theirs);
    match (cfg.max_first_step, theirs) {
        (Some(ours), Some(theirs)) if ours > theirs => Err(BridgeError::Protocol(format!(
            "a first step of {ours} was asked for; the robot allows at most {theirs}"
        ))),
        (Some(ours), _) => Ok(Some(ours)),
        (None, Some(theirs)) => Ok(Some(theirs)),
        (None, None) => Ok(cfg.safety.max_step_from_measured),
    }
}

/// The planning horizon: the flag's, which may not exceed the robot's
/// longest plan; else the monitor's, cut to the bridge's episode length and
/// the robot's longest plan.
fn plan_steps_limit(
    cfg: &StreamConfig,
    robot: &proto::RobotDescription,
) -> Result<usize, BridgeError> {
    let theirs = (robot.max_plan_steps > 0).then_some(robot.max_plan_steps as usize);
    match (cfg.max_plan_steps, theirs) {
        (Some(ours), Some(theirs)) if ours > theirs => Err(BridgeError::Protocol(format!(
            "plans of {ours} steps were asked for; the robot takes at most {theirs}"
        ))),
        (Some(ours), _) => Ok(ours),
        (None, theirs) => {
            // No longer than the bridge's episode, where it has one.
            let mut ours = cfg.monitor.horizon;
            if robot.episode_steps > 0 {
                ours = ours.min(robot.episode_steps as usize);
            }
            Ok(theirs.map_or(ours, |t| ours.min(t)))
        }
    }
}

/// One streaming session, after the bridge described its robot.
pub struct StreamCore<'a> {
    planner: &'a (dyn PlanSource + 'a),
    cfg: &'a StreamConfig,
    limits: Vec<JointLimits>,
    /// The client's rules with the robot's first-step limit and command space.
    safety: SafetyConfig,
    /// The monitor's settings with the robot's longest plan.
    monitor_cfg: MonitorConfig,
    /// Commands are position targets: plans are checked against the last
    /// command, not the measured joints.
    position_targets: bool,
    /// What came back, step by step.
    log: EpisodeLog,
    /// The reset to send first, if any, and whether the bridge's statuses are
    /// of the episode it started (always, without a reset).
    reset: Option<proto::Reset>,
    started: bool,
    control_dt: f64,
    report: StreamReport,
    /// Plans sent and not yet seen running: (plan id, seconds when sent).
    pending: Vec<(u64, f64)>,
    monitor: Option<Monitor<'a, dyn PlanSource + 'a>>,
    /// The latest status and when it arrived (seconds).
    last_status: Option<(proto::Status, f64)>,
    sequence: u64,
    replans_sent: usize,
    step: usize,
    last_mode: proto::Mode,
}

impl<'a> StreamCore<'a> {
    /// A session on the robot `robot` describes; its joints must be the model's.
    pub fn new(
        planner: &'a (dyn PlanSource + 'a),
        cfg: &'a StreamConfig,
        robot: &proto::RobotDescription,
    ) -> Result<Self, BridgeError> {
        let limits = limits_of(robot);
        safety::check_limits(&limits)
            .map_err(|e| BridgeError::Protocol(format!("the robot's limits: {e}")))?;
        let names: Vec<String> = limits.iter().map(|l| l.name.clone()).collect();
        if names != cfg.joint_names {
            return Err(BridgeError::Protocol(format!(
                "the robot's joints {names:?} differ from the model's {:?}",
                cfg.joint_names
            )));
        }
        let space = proto::CommandSpace::try_from(robot.command_space)
            .unwrap_or(proto::CommandSpace::Unspecified);
        let position_targets = space == proto::CommandSpace::PositionTarget;
        let safety = SafetyConfig {
            max_step_from_measured: first_step_limit(cfg, robot)?,
            ..cfg.safety.clone()
        };
        let mut monitor_cfg = cfg.monitor.clone();
        monitor_cfg.horizon = plan_steps_limit(cfg, robot)?;
        if position_targets {
            monitor_cfg.replan_from_command = true;
            monitor_cfg.splice_from_command = true;
        }
        // K's eigenbasis now, not at the first replan.
        planner.prepare();
        let control_dt = 1.0 / robot.control_rate_hz.max(1e-3);
        if cfg.reset.is_some() && !robot.can_reset {
            return Err(BridgeError::Protocol(format!(
                "a reset was asked for; the bridge ({}) cannot reset its scene",
                robot.robot
            )));
        }
        let seed = cfg.reset.as_ref().map_or(0, |r| r.seed);
        let log = EpisodeLog::new(robot, &cfg.task, Split::Test, seed);
        let episode = log.episode().clone();
        Ok(Self {
            planner,
            cfg,
            limits,
            safety,
            monitor_cfg,
            position_targets,
            log,
            reset: cfg.reset.clone(),
            started: cfg.reset.is_none(),
            control_dt,
            report: StreamReport {
                episode,
                trace: None,
                refusals: Vec::new(),
                clamps: Vec::new(),
                holds: Vec::new(),
                plans_sent: Vec::new(),
                plan_latency_secs: Vec::new(),
                heartbeat_rtt_secs: Vec::new(),
                policy_secs: 0.0,
                local_clamps: 0,
                end: SessionEnd::PlanFinished,
            },
            pending: Vec::new(),
            monitor: None,
            last_status: None,
            sequence: 0,
            replans_sent: 0,
            step: 0,
            last_mode: proto::Mode::Unspecified,
        })
    }

    /// What to send before anything else: the reset, if one was asked for.
    pub fn start_messages(&self) -> Vec<proto::ClientMessage> {
        self.reset
            .iter()
            .map(|r| message(client_message::Kind::Reset(r.clone())))
            .collect()
    }

    /// The control period of the robot, seconds.
    pub fn control_dt_secs(&self) -> f64 {
        self.control_dt
    }

    /// Everything the session did, ended as `end`.
    pub fn finish(mut self, end: SessionEnd) -> StreamReport {
        self.report.end = end;
        self.report.trace = self.monitor.map(Monitor::into_trace);
        self.report.episode = self.log.finish();
        self.report
    }

    /// Takes one message from the bridge at `now_secs` (on the session's
    /// clock, the one heartbeats are stamped with).
    pub fn on_message(
        &mut self,
        m: bridge_message::Kind,
        now_secs: f64,
        observe: &mut dyn FnMut(StreamEvent<'_>),
    ) -> Result<Next, BridgeError> {
        match m {
            bridge_message::Kind::Robot(_) => {
                Err(BridgeError::Protocol("a second robot description".into()))
            }
            bridge_message::Kind::Refusal(r) => {
                let first = r.plan_id == 0 && self.replans_sent == 0;
                observe(StreamEvent::Refused(&r));
                self.report.refusals.push(r.clone());
                if first {
                    return Err(BridgeError::Refused {
                        rule: r.rule,
                        reason: r.reason,
                    });
                }
                Ok(Next::Continue(Vec::new()))
            }
            bridge_message::Kind::HeartbeatAck(a) => {
                let rtt_ns = (now_secs * 1e9) as i64 - a.client_time_ns;
                self.report.heartbeat_rtt_secs.push(rtt_ns as f64 * 1e-9);
                Ok(Next::Continue(Vec::new()))
            }
            bridge_message::Kind::Status(s) => {
                self.on_status(s, now_secs, observe);
                Ok(Next::Continue(Vec::new()))
            }
            bridge_message::Kind::Points(p) => self.on_points(&p, now_secs, observe),
            bridge_message::Kind::Frame(f) => {
                if self.started
                    && let Some((step, frame)) = self.log.frame(f)
                {
                    observe(StreamEvent::Frame { step, frame });
                }
                Ok(Next::Continue(Vec::new()))
            }
            bridge_message::Kind::Event(e) => {
                if self.started {
                    self.log.event(e)?;
                }
                Ok(Next::Continue(Vec::new()))
            }
        }
    }

    fn on_status(
        &mut self,
        s: proto::Status,
        now_secs: f64,
        observe: &mut dyn FnMut(StreamEvent<'_>),
    ) {
        if !self.started {
            // The scene before our reset.
            if s.episode < 1 {
                return;
            }
            self.started = true;
        }
        let mode = proto::Mode::try_from(s.mode).unwrap_or(proto::Mode::Unspecified);
        if mode != self.last_mode && matches!(mode, proto::Mode::Holding | proto::Mode::Stopped) {
            observe(StreamEvent::Held {
                tick: s.tick,
                reason: &s.hold_reason,
            });
            self.report.holds.push((s.tick, s.hold_reason.clone()));
        }
        if matches!(mode, proto::Mode::Ramping | proto::Mode::Executing) {
            let latency = &mut self.report.plan_latency_secs;
            self.pending.retain(|&(id, sent)| {
                let running = id == s.executing_plan_id;
                if running {
                    latency.push((id, now_secs - sent));
                }
                !running
            });
        }
        self.last_mode = mode;
        self.report.clamps.extend(s.clamps.iter().cloned());
        self.last_status = Some((s, now_secs));
    }

    /// Records a step (the last status with these points) and runs the
    /// monitor on it.
    fn on_points(
        &mut self,
        p: &proto::TrackedPoints,
        now_secs: f64,
        observe: &mut dyn FnMut(StreamEvent<'_>),
    ) -> Result<Next, BridgeError> {
        let Some((s, status_secs)) = self.last_status.take() else {
            return Ok(Next::Continue(Vec::new()));
        };
        let points: Vec<[f32; 2]> = p.x_px.iter().zip(&p.y_px).map(|(&x, &y)| [x, y]).collect();
        self.log.step(&s, &points, &p.visible)?;
        let mode = proto::Mode::try_from(s.mode).unwrap_or(proto::Mode::Unspecified);
        let age_secs = now_secs - status_secs;
        let started = std::time::Instant::now();
        let (send, monitored) =
            self.monitor_step(&s, mode, &points, &p.visible, now_secs, age_secs, observe)?;
        self.report.policy_secs += started.elapsed().as_secs_f64();
        observe(StreamEvent::Step {
            episode: self.log.episode(),
            trace: self.monitor.as_ref().map(Monitor::trace),
            monitored,
            status: &s,
            points_px: &points,
            visible: &p.visible,
        });
        let next = self.after_step(&s, mode, send);
        self.last_status = Some((s, status_secs));
        Ok(next)
    }

    /// Plans first, then monitors while the bridge executes and sends what a
    /// replan made; returns the messages to send and whether the monitor
    /// looked at this step.
    #[allow(clippy::too_many_arguments)]
    fn monitor_step(
        &mut self,
        s: &proto::Status,
        mode: proto::Mode,
        points: &[[f32; 2]],
        visible: &[bool],
        now_secs: f64,
        age_secs: f64,
        observe: &mut dyn FnMut(StreamEvent<'_>),
    ) -> Result<(Vec<proto::ClientMessage>, bool), BridgeError> {
        let input = MonitorInput {
            step: self.step,
            q: &s.position,
            points_px: points,
            visible,
            feature: None,
            goal: &s.goal,
        };
        let mut send = Vec::new();
        match self.monitor.as_mut() {
            // A latched stop: nothing is planned until it is cleared (with
            // clear_stop, the bridge clears it in a tick).
            None if mode == proto::Mode::Stopped => {
                if !self.cfg.clear_stop {
                    return Err(BridgeError::Stopped(s.hold_reason.clone()));
                }
                Ok((send, false))
            }
            None => {
                // The first plan, from the first measured state.
                let m = Monitor::start(self.planner, self.monitor_cfg.clone(), &input)?;
                let plan = m.current_plan().clone();
                let checked = check_local(
                    &self.limits,
                    &self.safety,
                    &positions_from(&plan, 0),
                    self.control_dt,
                    self.reference(s),
                    age_secs,
                )?;
                self.monitor = Some(m);
                send.push(self.send_plan(0, checked, s.tick, now_secs, observe));
                Ok((send, false))
            }
            Some(m) if mode == proto::Mode::Executing => {
                m.step(&input)?;
                self.step += 1;
                if m.trace().replans.len() > self.replans_sent {
                    self.replans_sent = m.trace().replans.len();
                    let last = m
                        .trace()
                        .plans
                        .last()
                        .map(|r| (r.id as u64, r.splice_index, r.plan.clone()));
                    if let Some((id, splice, plan)) = last {
                        send.extend(self.replan(id, splice, &plan, s, now_secs, age_secs, observe));
                    }
                }
                Ok((send, true))
            }
            Some(_) => Ok((send, false)),
        }
    }

    /// A replan's plan after the local check: the message to send, or none
    /// when the check held it back (the bridge keeps the plan it has, and the
    /// monitor goes back to it).
    #[allow(clippy::too_many_arguments)]
    fn replan(
        &mut self,
        id: u64,
        splice: usize,
        plan: &Plan,
        s: &proto::Status,
        now_secs: f64,
        age_secs: f64,
        observe: &mut dyn FnMut(StreamEvent<'_>),
    ) -> Option<proto::ClientMessage> {
        let checked = check_local(
            &self.limits,
            &self.safety,
            &positions_from(plan, splice),
            self.control_dt,
            self.reference(s),
            age_secs,
        );
        match checked {
            Ok(checked) => Some(self.send_plan(id, checked, s.tick, now_secs, observe)),
            Err(e) => {
                if let Some(m) = self.monitor.as_mut() {
                    m.reject_last_replan();
                }
                let refusal = proto::Refusal {
                    plan_id: id,
                    sequence: 0,
                    rule: format!("local {}", e.rule.name()),
                    reason: e.reason,
                };
                observe(StreamEvent::Refused(&refusal));
                self.report.refusals.push(refusal);
                None
            }
        }
    }

    /// What a plan's first point is compared with: the measured joints, or
    /// the last command when commands are position targets.
    fn reference<'s>(&self, s: &'s proto::Status) -> &'s [f64] {
        if self.position_targets {
            &s.command
        } else {
            &s.position
        }
    }

    fn send_plan(
        &mut self,
        id: u64,
        checked: safety::Checked,
        tick: u64,
        now_secs: f64,
        observe: &mut dyn FnMut(StreamEvent<'_>),
    ) -> proto::ClientMessage {
        self.sequence += 1;
        let sequence = self.sequence;
        self.pending.push((id, now_secs));
        self.report.plans_sent.push((id, sequence, tick));
        observe(StreamEvent::PlanSent {
            plan_id: id,
            sequence,
            tick,
        });
        self.report.local_clamps += checked.clamps.len();
        plan_message(
            id,
            sequence,
            checked.positions,
            self.limits.len(),
            self.control_dt,
        )
    }

    /// Once our plan has run, a hold ends the session; a stop does at any
    /// time after planning; so does the tick budget.
    fn after_step(
        &self,
        s: &proto::Status,
        mode: proto::Mode,
        send: Vec<proto::ClientMessage>,
    ) -> Next {
        let ran = !self.report.plan_latency_secs.is_empty();
        let stopped = self.monitor.is_some() && mode == proto::Mode::Stopped;
        if stopped || (ran && mode == proto::Mode::Holding) {
            let cause =
                proto::HoldCause::try_from(s.hold_cause).unwrap_or(proto::HoldCause::Unspecified);
            let end = match cause {
                proto::HoldCause::PlanFinished => SessionEnd::PlanFinished,
                proto::HoldCause::TaskOver => SessionEnd::TaskOver,
                _ => SessionEnd::Held {
                    cause,
                    reason: s.hold_reason.clone(),
                },
            };
            let mut send = send;
            // Done: the bridge holds (a Stop would latch).
            if end.is_clean() {
                send.push(hold());
            }
            return Next::Finish(send, end);
        }
        if s.tick >= self.cfg.max_ticks {
            return Next::HoldAndConfirm(send);
        }
        Next::Continue(send)
    }
}
