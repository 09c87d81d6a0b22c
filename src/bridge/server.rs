//! The reference bridge (`kubm bridge serve --sim TASK`): the built-in
//! simulator stands in for the robot (camera, tracker and all) behind the full
//! protocol. One session at a time: the hello is checked (token, protocol
//! version, joint order), the robot description goes back, and then a control
//! loop at the simulator's rate runs the accepted plan, interpolated to the
//! control period, after the safety rules; it ramps slowly to a first plan,
//! holds on the watchdog, on request, when a plan ends and when the client
//! goes away, and latches a stop until it is cleared. Every tick it reports
//! its status and the tracked points.

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use tokio::sync::mpsc;
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use super::PROTOCOL_VERSION;
use super::proto::{self, bridge_message, client_message};
use super::safety::{self, JointLimits, PlanInput, SafetyConfig};
use crate::eval::closed_loop::Scenario;
use crate::sim::Env;
use crate::sim::tasks::TaskKind;
use crate::sim::world::{D_Q, JOINT_LIMITS, JOINT_NAMES};

/// How the reference bridge runs.
#[derive(Debug, Clone)]
pub struct SimBridgeConfig {
    pub task: TaskKind,
    pub scenario: Scenario,
    pub seed: u64,
    pub steps: usize,
    /// Shared secret a client must present.
    pub token: String,
    pub safety: SafetyConfig,
    /// No heartbeat or plan for this long: hold position.
    pub watchdog_secs: f64,
}

impl SimBridgeConfig {
    pub fn new(task: TaskKind, token: impl Into<String>) -> Self {
        Self {
            task,
            scenario: Scenario::Nominal,
            seed: 1000,
            steps: 100,
            token: token.into(),
            safety: SafetyConfig::default(),
            watchdog_secs: 0.3,
        }
    }

    /// The simulated robot's scene: one episode of the task and scenario
    /// (without rendering: the bridge sends tracked points, not frames).
    fn env(&self) -> Env {
        Env::new(
            &self
                .scenario
                .sim_config(self.task, 1, self.seed, self.steps),
            0,
        )
    }
}

/// The limits the simulated hand reports: its position limits, 4 units/s
/// (0.2 per 50 ms step, the monitor's splice limit), 160 units/s^2 and
/// 20 000 units/s^3.
pub fn sim_limits() -> Vec<JointLimits> {
    JOINT_NAMES
        .iter()
        .zip(JOINT_LIMITS)
        .map(|(n, (lo, hi))| JointLimits {
            name: n.to_string(),
            position_min: lo,
            position_max: hi,
            velocity_max: 4.0,
            acceleration_max: 160.0,
            jerk_max: 20_000.0,
        })
        .collect()
}

/// The simulated robot as a bridge written elsewhere presents it (the
/// Python example's dry run reads this as JSON): its description and limits,
/// where it starts, and the tracked points of its first camera frame.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RobotFile {
    pub robot: String,
    pub control_rate_hz: f64,
    pub joints: Vec<JointLimits>,
    pub initial_position: Vec<f64>,
    pub goal: Vec<f64>,
    pub points_px: Vec<[f32; 2]>,
    pub visible: Vec<bool>,
}

/// The robot file of the simulator the way `cfg` sets it up.
pub fn describe_sim(cfg: &SimBridgeConfig) -> RobotFile {
    let obs = cfg.env().observe();
    RobotFile {
        robot: crate::sim::ROBOT_NAME.into(),
        control_rate_hz: 1.0 / crate::sim::DT_SECS,
        joints: sim_limits(),
        initial_position: obs.q.to_vec(),
        goal: obs.goal.unwrap_or_default(),
        points_px: obs.points_px,
        visible: obs.visible,
    }
}

/// The gRPC service.
pub struct SimBridge {
    cfg: SimBridgeConfig,
    busy: Arc<AtomicBool>,
    /// A stop outlives the session that sent it: the reason, until cleared.
    latched: Latch,
}

type Latch = Arc<std::sync::Mutex<Option<String>>>;

fn latch_get(l: &Latch) -> Option<String> {
    l.lock().unwrap_or_else(|e| e.into_inner()).clone()
}

fn latch_set(l: &Latch, v: Option<String>) {
    *l.lock().unwrap_or_else(|e| e.into_inner()) = v;
}

impl SimBridge {
    pub fn new(cfg: SimBridgeConfig) -> Self {
        Self {
            cfg,
            busy: Arc::new(AtomicBool::new(false)),
            latched: Arc::default(),
        }
    }
}

/// A bridge's TLS identity: its certificate chain and private key, PEM.
#[derive(Debug, Clone)]
pub struct ServerTls {
    pub cert_pem: Vec<u8>,
    pub key_pem: Vec<u8>,
}

/// Serves the reference bridge on `listener` until `shutdown` resolves,
/// over TLS when `tls` is given.
pub async fn serve(
    listener: tokio::net::TcpListener,
    cfg: SimBridgeConfig,
    tls: Option<&ServerTls>,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<(), tonic::transport::Error> {
    let mut builder = tonic::transport::Server::builder();
    if let Some(t) = tls {
        let identity = tonic::transport::Identity::from_pem(&t.cert_pem, &t.key_pem);
        builder =
            builder.tls_config(tonic::transport::ServerTlsConfig::new().identity(identity))?;
    }
    builder
        .add_service(proto::bridge_server::BridgeServer::new(SimBridge::new(cfg)))
        .serve_with_incoming_shutdown(
            // Small messages go out at once (no Nagle delay).
            tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true)),
            shutdown,
        )
        .await
}

type Outbound = Pin<Box<dyn Stream<Item = Result<proto::BridgeMessage, Status>> + Send>>;

#[tonic::async_trait]
impl proto::bridge_server::Bridge for SimBridge {
    type SessionStream = Outbound;

    async fn session(
        &self,
        request: Request<Streaming<proto::ClientMessage>>,
    ) -> Result<Response<Self::SessionStream>, Status> {
        // A session that just ended lets go within a control tick; a new
        // client waits up to a second for that before it is turned away.
        let mut waited = Duration::ZERO;
        while self.busy.swap(true, Ordering::SeqCst) {
            if waited >= Duration::from_secs(1) {
                return Err(Status::resource_exhausted(
                    "the bridge is in a session with another client",
                ));
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
            waited += Duration::from_millis(10);
        }
        let (tx, rx) = mpsc::channel(1024);
        let cfg = self.cfg.clone();
        let busy = self.busy.clone();
        let latched = self.latched.clone();
        let inbound = request.into_inner();
        tokio::spawn(async move {
            run_session(cfg, inbound, tx, latched).await;
            busy.store(false, Ordering::SeqCst);
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}

fn now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i64)
}

fn refusal(plan_id: u64, sequence: u64, rule: &str, reason: String) -> proto::BridgeMessage {
    proto::BridgeMessage {
        kind: Some(bridge_message::Kind::Refusal(proto::Refusal {
            plan_id,
            sequence,
            rule: rule.into(),
            reason,
        })),
    }
}

/// Checks a hello against the bridge; the reason it is refused, if it is.
pub fn check_hello(hello: &proto::Hello, token: &str) -> Result<(), String> {
    if hello.protocol_version != PROTOCOL_VERSION {
        return Err(format!(
            "protocol version {} is not spoken here (the bridge speaks {PROTOCOL_VERSION})",
            hello.protocol_version
        ));
    }
    if hello.token != token {
        return Err("wrong token".into());
    }
    let ours: Vec<&str> = JOINT_NAMES.to_vec();
    if hello.joint_names != ours {
        return Err(format!(
            "joint order {:?} differs from the robot's {:?}",
            hello.joint_names, ours
        ));
    }
    Ok(())
}

/// A plan the bridge accepted (from the point it is entered at).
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

#[derive(Clone, Copy, PartialEq, Eq)]
enum Mode {
    Idle,
    Executing,
    Holding,
    Stopped,
}

async fn run_session(
    cfg: SimBridgeConfig,
    mut inbound: Streaming<proto::ClientMessage>,
    tx: mpsc::Sender<Result<proto::BridgeMessage, Status>>,
    latched: Latch,
) {
    let send = |m: proto::BridgeMessage| {
        let tx = tx.clone();
        async move { tx.send(Ok(m)).await.is_ok() }
    };
    // The hello, within 5 s.
    let first = tokio::time::timeout(Duration::from_secs(5), inbound.message()).await;
    let hello = match first {
        Ok(Ok(Some(proto::ClientMessage {
            kind: Some(client_message::Kind::Hello(h)),
        }))) => h,
        Ok(Ok(Some(_))) => {
            send(refusal(
                0,
                0,
                "hello",
                "the first message must be a hello".into(),
            ))
            .await;
            return;
        }
        _ => return,
    };
    if let Err(reason) = check_hello(&hello, &cfg.token) {
        send(refusal(0, 0, "hello", reason)).await;
        return;
    }
    let limits = sim_limits();
    let control_dt = crate::sim::DT_SECS;
    let robot = proto::RobotDescription {
        protocol_version: PROTOCOL_VERSION,
        robot: crate::sim::ROBOT_NAME.into(),
        joints: limits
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
        control_rate_hz: 1.0 / control_dt,
    };
    if !send(proto::BridgeMessage {
        kind: Some(bridge_message::Kind::Robot(robot)),
    })
    .await
    {
        return;
    }
    // Messages from the client arrive on their own task.
    // Heartbeats are acknowledged right away, for the client's link latency.
    let (in_tx, mut in_rx) = mpsc::channel::<Option<proto::ClientMessage>>(1024);
    let ack_tx = tx.clone();
    tokio::spawn(async move {
        loop {
            match inbound.message().await {
                Ok(Some(m)) => {
                    if let Some(client_message::Kind::Heartbeat(h)) = &m.kind {
                        let ack = proto::BridgeMessage {
                            kind: Some(bridge_message::Kind::HeartbeatAck(proto::HeartbeatAck {
                                sequence: h.sequence,
                                client_time_ns: h.client_time_ns,
                                bridge_time_ns: now_ns(),
                            })),
                        };
                        if ack_tx.send(Ok(ack)).await.is_err() {
                            return;
                        }
                    }
                    if in_tx.send(Some(m)).await.is_err() {
                        return;
                    }
                }
                // The client closed or went away.
                _ => {
                    let _ = in_tx.send(None).await;
                    return;
                }
            }
        }
    });

    let mut env = cfg.env();
    let mut obs = env.observe();
    let mut mode = Mode::Idle;
    let mut hold_reason = String::new();
    let mut hold_cause = proto::HoldCause::Unspecified;
    if let Some(why) = latch_get(&latched) {
        mode = Mode::Stopped;
        hold_reason = format!("{why} (latched; clear the stop to move)");
        hold_cause = proto::HoldCause::Stop;
    }
    let mut hold_at: Vec<f64> = obs.q.to_vec();
    let mut last_cmd: Vec<f64> = obs.q.to_vec();
    let mut last_q: Vec<f64> = obs.q.to_vec();
    let mut active: Option<Active> = None;
    let mut last_sequence: Option<u64> = None;
    let mut last_heard = Instant::now();
    let mut client_gone = false;
    let mut interval = tokio::time::interval(Duration::from_secs_f64(control_dt));
    interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut tick: u64 = 0;
    let mut clamps_out: Vec<proto::Clamp> = Vec::new();
    // A plan to start at a later bridge time, and the plans to take this tick.
    let mut scheduled: Option<proto::PlanSegment> = None;
    let mut due: Vec<proto::PlanSegment> = Vec::new();
    loop {
        interval.tick().await;
        // Everything the client sent since the last tick.
        while let Ok(m) = in_rx.try_recv() {
            let Some(m) = m else {
                client_gone = true;
                break;
            };
            last_heard = Instant::now();
            match m.kind {
                Some(client_message::Kind::Heartbeat(_)) | None => {}
                Some(client_message::Kind::Hello(_)) => {
                    send(refusal(0, 0, "hello", "a session has one hello".into())).await;
                }
                Some(client_message::Kind::Stop(s)) => {
                    mode = Mode::Stopped;
                    hold_at = obs.q.to_vec();
                    hold_reason = format!("stopped by the client: {}", s.reason);
                    hold_cause = proto::HoldCause::Stop;
                    latch_set(&latched, Some(hold_reason.clone()));
                    active = None;
                    scheduled = None;
                    due.clear();
                }
                Some(client_message::Kind::ClearStop(_)) => {
                    latch_set(&latched, None);
                    if mode == Mode::Stopped {
                        mode = Mode::Holding;
                        hold_reason = "stop cleared; holding".into();
                        hold_cause = proto::HoldCause::Requested;
                    }
                }
                Some(client_message::Kind::Hold(_)) => {
                    if mode != Mode::Stopped {
                        mode = Mode::Holding;
                        hold_at = obs.q.to_vec();
                        hold_reason = "hold requested".into();
                        hold_cause = proto::HoldCause::Requested;
                        active = None;
                        scheduled = None;
                        due.clear();
                    }
                }
                Some(client_message::Kind::Plan(p)) => {
                    if mode == Mode::Stopped {
                        send(refusal(
                            p.plan_id,
                            p.sequence,
                            "stopped",
                            "the bridge is stopped; clear the stop first".into(),
                        ))
                        .await;
                        continue;
                    }
                    if last_sequence.is_some_and(|s| p.sequence <= s) {
                        send(refusal(
                            p.plan_id,
                            p.sequence,
                            "sequence",
                            format!(
                                "sequence {} after {}: out of order or repeated",
                                p.sequence,
                                last_sequence.unwrap_or(0)
                            ),
                        ))
                        .await;
                        continue;
                    }
                    last_sequence = Some(p.sequence);
                    let rows = p.positions.len() / D_Q;
                    if p.steps as usize != rows
                        || !p.positions.len().is_multiple_of(D_Q)
                        || (!p.velocities.is_empty() && p.velocities.len() != p.positions.len())
                    {
                        send(refusal(
                            p.plan_id,
                            p.sequence,
                            "shape",
                            format!(
                                "{} steps with {} positions and {} velocities for {D_Q} joints",
                                p.steps,
                                p.positions.len(),
                                p.velocities.len()
                            ),
                        ))
                        .await;
                        continue;
                    }
                    match p.start {
                        // Later: it waits (a newer plan replaces it).
                        Some(proto::plan_segment::Start::StartTimeNs(t)) if t > now_ns() => {
                            scheduled = Some(p);
                        }
                        _ => {
                            scheduled = None;
                            due.push(p);
                        }
                    }
                }
            }
        }
        if let Some(p) = scheduled.take_if(|p| {
            matches!(p.start, Some(proto::plan_segment::Start::StartTimeNs(t)) if t <= now_ns())
        }) {
            due.push(p);
        }
        for p in std::mem::take(&mut due) {
            // A plan that started in the past is entered where it is
            // now (or at its splice index, if that is later).
            let now = now_ns();
            let late_steps = match p.start {
                Some(proto::plan_segment::Start::StartTimeNs(t))
                    if p.dt_secs.is_finite() && p.dt_secs > 0.0 =>
                {
                    ((now - t).max(0) as f64 * 1e-9 / p.dt_secs).floor() as usize
                }
                _ => 0,
            };
            if late_steps >= p.steps as usize {
                send(refusal(
                    p.plan_id,
                    p.sequence,
                    "expired",
                    format!(
                        "its {} steps of {} s ended before it arrived ({} steps late)",
                        p.steps, p.dt_secs, late_steps
                    ),
                ))
                .await;
                continue;
            }
            let input = PlanInput {
                positions: &p.positions,
                dt_secs: p.dt_secs,
                valid_until_ns: (p.valid_until_ns != 0).then_some(p.valid_until_ns),
                now_ns: now,
                measured: Some((&obs.q, 0.0)),
            };
            // The first-step rule applies to where the plan is entered.
            let entered = (p.splice_index as usize)
                .max(late_steps)
                .min(p.steps.saturating_sub(1) as usize);
            let shifted: Vec<f64>;
            let input = if entered > 0 && p.positions.len() >= (entered + 1) * D_Q {
                shifted = p.positions[entered * D_Q..].to_vec();
                PlanInput {
                    positions: &shifted,
                    ..input
                }
            } else {
                input
            };
            match safety::check_plan(&limits, &cfg.safety, &input) {
                Ok(checked) => {
                    for c in &checked.clamps {
                        clamps_out.push(proto::Clamp {
                            plan_id: p.plan_id,
                            step: (c.step + entered) as u32,
                            joint: c.joint.clone(),
                            rule: c.rule.name().into(),
                            requested: c.requested,
                            applied: c.applied,
                        });
                    }
                    let steps = checked.positions.len() / D_Q;
                    // A first plan (or one after a hold) starts with a
                    // ramp at a quarter of the speed limit.
                    let ramp_ticks = if mode == Mode::Executing {
                        0
                    } else {
                        limits
                            .iter()
                            .enumerate()
                            .map(|(k, l)| {
                                let d = (checked.positions[k] - last_cmd[k]).abs();
                                (d / (0.25 * l.velocity_max * control_dt)).ceil() as usize
                            })
                            .max()
                            .unwrap_or(0)
                    };
                    active = Some(Active {
                        id: p.plan_id,
                        positions: checked.positions,
                        steps,
                        dt_secs: p.dt_secs,
                        ticks: 0,
                        ramp_ticks,
                        ramp_from: last_cmd.clone(),
                    });
                    mode = Mode::Executing;
                    hold_reason.clear();
                    hold_cause = proto::HoldCause::Unspecified;
                }
                Err(r) => {
                    send(refusal(p.plan_id, p.sequence, r.rule.name(), r.reason)).await;
                }
            }
        }
        if client_gone && mode != Mode::Stopped {
            mode = Mode::Holding;
            hold_reason = "the client went away; holding".into();
            hold_cause = proto::HoldCause::ClientGone;
            hold_at = obs.q.to_vec();
            active = None;
        }
        if mode == Mode::Executing && last_heard.elapsed().as_secs_f64() > cfg.watchdog_secs {
            mode = Mode::Holding;
            hold_cause = proto::HoldCause::Watchdog;
            hold_reason = format!(
                "watchdog: nothing from the client for {:.2} s",
                last_heard.elapsed().as_secs_f64()
            );
            hold_at = obs.q.to_vec();
            active = None;
        }
        // The target this tick: the accepted plan advanced one control
        // period per tick (interpolated when its dt differs), after a ramp at
        // a quarter of the speed limit to its first point.
        let mut ramping = false;
        let mut index = 0usize;
        let target: Vec<f64> = match (&mut active, mode) {
            (Some(a), Mode::Executing) => {
                let row = |a: &Active, i: usize| a.positions[i * D_Q..(i + 1) * D_Q].to_vec();
                if a.ramp_ticks > 0 && a.ticks < a.ramp_ticks {
                    ramping = true;
                    a.ticks += 1;
                    let s = a.ticks as f64 / a.ramp_ticks as f64;
                    a.ramp_from
                        .iter()
                        .zip(row(a, 0))
                        .map(|(f, p)| f + (p - f) * s)
                        .collect()
                } else {
                    let done = a.ticks - a.ramp_ticks;
                    a.ticks += 1;
                    let pos = done as f64 * control_dt / a.dt_secs;
                    let i0 = (pos.floor() as usize).min(a.steps - 1);
                    let i1 = (i0 + 1).min(a.steps - 1);
                    let f = (pos - i0 as f64).clamp(0.0, 1.0);
                    index = i0;
                    let (r0, r1) = (row(a, i0), row(a, i1));
                    let out = r0.iter().zip(&r1).map(|(x, y)| x + (y - x) * f).collect();
                    if pos >= (a.steps - 1) as f64 {
                        mode = Mode::Holding;
                        hold_reason = format!("plan {} finished; holding", a.id);
                        hold_cause = proto::HoldCause::PlanFinished;
                        hold_at = row(a, a.steps - 1);
                    }
                    out
                }
            }
            _ => hold_at.clone(),
        };
        // Last line of defence: within the limits and the speed limit from
        // the last command, whatever happened above.
        let cmd: Vec<f64> = target
            .iter()
            .zip(&last_cmd)
            .zip(&limits)
            .map(|((t, prev), l)| {
                let step = l.velocity_max * control_dt;
                t.clamp(prev - step, prev + step)
                    .clamp(l.position_min, l.position_max)
            })
            .collect();
        if !env.done() {
            env.act(&cmd);
            obs = env.observe();
        } else if mode == Mode::Executing {
            mode = Mode::Holding;
            hold_reason = "the episode is over; holding".into();
            hold_cause = proto::HoldCause::TaskOver;
        }
        last_cmd = cmd.clone();
        let velocity: Vec<f64> = obs
            .q
            .iter()
            .zip(&last_q)
            .map(|(a, b)| (a - b) / control_dt)
            .collect();
        last_q = obs.q.to_vec();
        tick += 1;
        let status = proto::Status {
            bridge_time_ns: now_ns(),
            mode: match (mode, ramping) {
                (Mode::Executing, true) => proto::Mode::Ramping,
                (Mode::Executing, false) => proto::Mode::Executing,
                (Mode::Idle, _) => proto::Mode::Idle,
                (Mode::Holding, _) => proto::Mode::Holding,
                (Mode::Stopped, _) => proto::Mode::Stopped,
            } as i32,
            executing_plan_id: active.as_ref().map_or(0, |a| a.id),
            executing_index: index as u32,
            position: obs.q.to_vec(),
            velocity,
            measured_time_ns: now_ns(),
            clamps: std::mem::take(&mut clamps_out),
            faults: Vec::new(),
            estop: mode == Mode::Stopped,
            hold_reason: hold_reason.clone(),
            hold_cause: hold_cause as i32,
            goal: obs.goal.clone().unwrap_or_default(),
            task_success: env.success(),
            command: cmd,
            tick,
        };
        let points = proto::TrackedPoints {
            stamp_ns: now_ns(),
            x_px: obs.points_px.iter().map(|p| p[0]).collect(),
            y_px: obs.points_px.iter().map(|p| p[1]).collect(),
            visible: obs.visible.clone(),
        };
        let ok = send(proto::BridgeMessage {
            kind: Some(bridge_message::Kind::Status(status)),
        })
        .await
            && send(proto::BridgeMessage {
                kind: Some(bridge_message::Kind::Points(points)),
            })
            .await;
        if !ok || client_gone {
            return;
        }
    }
}
