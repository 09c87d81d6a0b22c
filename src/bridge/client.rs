//! The streaming side (`kubm bridge stream`): connect to a bridge, introduce
//! the model's joints, plan from the first measured state and tracked points,
//! send the plan after the same safety rules the bridge applies, watch the
//! tracked points with the monitor while the bridge executes, and send the
//! new plan when the monitor replans. Heartbeats keep the bridge's watchdog
//! quiet; a stop request (Ctrl-C in the CLI) sends Stop. Everything that came
//! back is kept as an episode (measured joints, the commands the bridge gave,
//! tracked points) with the monitor trace, refusals, clamps and holds.

use std::time::{Duration, Instant};

use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;

use super::PROTOCOL_VERSION;
use super::proto::{self, bridge_message, client_message};
use super::safety::{self, JointLimits, PlanInput, SafetyConfig};
use crate::monitor::{Monitor, MonitorConfig, MonitorInput, MonitorTrace};
use crate::plan::{Plan, Planner};
use crate::recording::{Episode, EpisodeMeta, JointSpec, Series, Split, Tracks};

/// How to stream.
#[derive(Debug, Clone)]
pub struct StreamConfig {
    /// e.g. `http://127.0.0.1:50051`.
    pub endpoint: String,
    pub token: String,
    /// The model's joint order (sent in the hello; must equal the bridge's).
    pub joint_names: Vec<String>,
    pub task: String,
    pub monitor: MonitorConfig,
    pub safety: SafetyConfig,
    pub heartbeat_secs: f64,
    /// Give up when the bridge says nothing for this long.
    pub silence_secs: f64,
    /// Stop after this many status messages at most.
    pub max_ticks: u64,
    /// TLS to the bridge (an `https://` endpoint).
    pub tls: Option<ClientTls>,
    /// Clear a latched stop after the hello (the operator says it is safe).
    pub clear_stop: bool,
}

/// How to check the bridge's certificate.
#[derive(Debug, Clone)]
pub struct ClientTls {
    /// The CA that signed the bridge's certificate, PEM.
    pub ca_pem: Vec<u8>,
    /// The name the certificate must be for (default: the endpoint's host).
    pub domain: Option<String>,
}

/// Why streaming failed.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    #[error("cannot reach the bridge at {endpoint}: {reason}")]
    Connect { endpoint: String, reason: String },
    #[error("the bridge refused ({rule}): {reason}")]
    Refused { rule: String, reason: String },
    #[error("the plan failed the local safety check: {0}")]
    Unsafe(#[from] safety::Refusal),
    /// The bridge was stopped (latched) when the session began.
    #[error("the bridge is stopped: {0}")]
    Stopped(String),
    #[error("the bridge broke the protocol: {0}")]
    Protocol(String),
    #[error("the bridge went away: {0}")]
    Closed(String),
    #[error(transparent)]
    Monitor(#[from] crate::monitor::MonitorError),
}

/// Everything a session did.
#[derive(Debug, Clone)]
pub struct StreamReport {
    pub episode: Episode,
    pub trace: Option<MonitorTrace>,
    pub refusals: Vec<proto::Refusal>,
    pub clamps: Vec<proto::Clamp>,
    /// Tick and reason of every change to holding or stopped.
    pub holds: Vec<(u64, String)>,
    /// Plans sent: (plan id, sequence, tick).
    pub plans_sent: Vec<(u64, u64, u64)>,
    /// Per plan sent: seconds from sending it to the first status that
    /// reports it ramping or executing.
    pub plan_latency_secs: Vec<(u64, f64)>,
    /// Heartbeat round trips (seconds), from the bridge's acknowledgements.
    pub heartbeat_rtt_secs: Vec<f64>,
    pub end: SessionEnd,
}

/// How a session ended.
#[derive(Debug, Clone, PartialEq)]
pub enum SessionEnd {
    /// The bridge ran the plan to its end.
    PlanFinished,
    /// The bridge's task is over.
    TaskOver,
    /// The tick budget ran out (Hold sent); `confirmed`: a status reported
    /// the bridge holding within a second.
    MaxTicks { confirmed: bool },
    /// Stopped on request (Ctrl-C; Stop sent); `confirmed`: a status
    /// reported the bridge stopped within a second.
    Interrupted { confirmed: bool },
    /// The bridge held or stopped on its own (watchdog, fault, e-stop): the
    /// session ends and the robot stays held.
    Held {
        cause: proto::HoldCause,
        reason: String,
    },
}

impl SessionEnd {
    /// Whether the session did what it was started for (or was stopped on purpose).
    pub fn is_clean(&self) -> bool {
        !matches!(self, SessionEnd::Held { .. })
    }
}

impl std::fmt::Display for SessionEnd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SessionEnd::PlanFinished => write!(f, "the plan finished"),
            SessionEnd::TaskOver => write!(f, "the bridge's task is over"),
            SessionEnd::MaxTicks { confirmed: true } => {
                write!(f, "the tick limit was reached; the bridge holds")
            }
            SessionEnd::MaxTicks { confirmed: false } => write!(
                f,
                "the tick limit was reached; hold sent, not confirmed by the bridge"
            ),
            SessionEnd::Interrupted { confirmed: true } => {
                write!(f, "interrupted; the bridge stopped")
            }
            SessionEnd::Interrupted { confirmed: false } => {
                write!(f, "interrupted; stop sent, not confirmed by the bridge")
            }
            SessionEnd::Held { reason, .. } => write!(f, "the bridge held: {reason}"),
        }
    }
}

fn limits_of(robot: &proto::RobotDescription) -> Vec<JointLimits> {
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

/// What a session does, as it happens (for live views such as Rerun).
#[derive(Debug, Clone, Copy)]
pub enum StreamEvent<'a> {
    /// A status and its tracked points became step `episode.len() - 1`.
    /// `monitored`: the monitor looked at this step (its trace's last step).
    Step {
        episode: &'a Episode,
        trace: Option<&'a MonitorTrace>,
        monitored: bool,
        status: &'a proto::Status,
        points_px: &'a [[f32; 2]],
        visible: &'a [bool],
    },
    /// A plan went to the bridge.
    PlanSent {
        plan_id: u64,
        sequence: u64,
        tick: u64,
    },
    /// The bridge refused a plan, or the local check held one back.
    Refused(&'a proto::Refusal),
    /// The bridge started holding or stopped.
    Held { tick: u64, reason: &'a str },
}

/// Streams `planner`'s plans to the bridge until its plan ends, the bridge
/// holds for good, or `stop` turns true; `observe` sees each event as it
/// happens.
pub async fn stream(
    planner: &Planner,
    cfg: &StreamConfig,
    mut stop: watch::Receiver<bool>,
    observe: &mut dyn FnMut(StreamEvent<'_>),
) -> Result<StreamReport, BridgeError> {
    let connect_err = |reason: String| BridgeError::Connect {
        endpoint: cfg.endpoint.clone(),
        reason,
    };
    let mut endpoint = tonic::transport::Endpoint::from_shared(cfg.endpoint.clone())
        .map_err(|e| connect_err(error_chain(&e)))?;
    if let Some(t) = &cfg.tls {
        let mut tls = tonic::transport::ClientTlsConfig::new()
            .ca_certificate(tonic::transport::Certificate::from_pem(&t.ca_pem));
        if let Some(d) = &t.domain {
            tls = tls.domain_name(d.clone());
        }
        endpoint = endpoint
            .tls_config(tls)
            .map_err(|e| connect_err(error_chain(&e)))?;
    }
    let channel = endpoint
        .connect()
        .await
        .map_err(|e| connect_err(error_chain(&e)))?;
    let mut client = proto::bridge_client::BridgeClient::new(channel);
    let (tx, rx) = mpsc::channel::<proto::ClientMessage>(256);
    let msg = |kind| proto::ClientMessage { kind: Some(kind) };
    let closed = |_| BridgeError::Closed("the session stream closed".into());
    tx.send(msg(client_message::Kind::Hello(proto::Hello {
        protocol_version: PROTOCOL_VERSION,
        token: cfg.token.clone(),
        joint_names: cfg.joint_names.clone(),
        plan_rate_hz: 0.0,
        heartbeat_period_secs: cfg.heartbeat_secs,
        client: format!("kubm {}", env!("CARGO_PKG_VERSION")),
    })))
    .await
    .map_err(closed)?;
    let mut inbound = client
        .session(ReceiverStream::new(rx))
        .await
        .map_err(|e| connect_err(e.message().to_string()))?
        .into_inner();
    let silence = Duration::from_secs_f64(cfg.silence_secs);
    let robot = match next_message(&mut inbound, silence).await? {
        Some(bridge_message::Kind::Robot(r)) => r,
        Some(bridge_message::Kind::Refusal(r)) => {
            return Err(BridgeError::Refused {
                rule: r.rule,
                reason: r.reason,
            });
        }
        None => return Err(BridgeError::Closed("the bridge closed the session".into())),
        Some(_) => {
            return Err(BridgeError::Protocol(
                "the first message was not the robot description".into(),
            ));
        }
    };
    let limits = limits_of(&robot);
    let names: Vec<String> = limits.iter().map(|l| l.name.clone()).collect();
    if names != cfg.joint_names {
        return Err(BridgeError::Protocol(format!(
            "the robot's joints {names:?} differ from the model's {:?}",
            cfg.joint_names
        )));
    }
    if cfg.clear_stop {
        tx.send(msg(client_message::Kind::ClearStop(proto::ClearStop {})))
            .await
            .map_err(closed)?;
    }
    let d_q = names.len();
    let control_dt = 1.0 / robot.control_rate_hz.max(1e-3);

    // Heartbeats on their own task until the session ends, stamped on a
    // clock local to this session (the acknowledgement echoes the stamp).
    let origin = Instant::now();
    let hb_tx = tx.clone();
    let period = Duration::from_secs_f64(cfg.heartbeat_secs.max(0.01));
    let heartbeat = tokio::spawn(async move {
        let mut seq = 0u64;
        loop {
            tokio::time::sleep(period).await;
            seq += 1;
            let m = proto::ClientMessage {
                kind: Some(client_message::Kind::Heartbeat(proto::Heartbeat {
                    sequence: seq,
                    client_time_ns: origin.elapsed().as_nanos() as i64,
                })),
            };
            if hb_tx.send(m).await.is_err() {
                return;
            }
        }
    });

    let mut report = StreamReport {
        episode: Episode {
            meta: EpisodeMeta {
                task: cfg.task.clone(),
                robot: robot.robot.clone(),
                joints: limits
                    .iter()
                    .map(|l| JointSpec {
                        name: l.name.clone(),
                        lower: Some(l.position_min),
                        upper: Some(l.position_max),
                    })
                    .collect(),
                dt_secs: control_dt,
                camera: None,
                goal: None,
                split: Split::Test,
                seed: 0,
                success: false,
                events: Vec::new(),
            },
            stamps_ns: Vec::new(),
            q: Series::new(d_q),
            a: Series::new(d_q),
            frames: Vec::new(),
            tracks: None,
            features: None,
        },
        trace: None,
        refusals: Vec::new(),
        clamps: Vec::new(),
        holds: Vec::new(),
        plans_sent: Vec::new(),
        plan_latency_secs: Vec::new(),
        heartbeat_rtt_secs: Vec::new(),
        end: SessionEnd::PlanFinished,
    };
    // Plans sent and not yet seen running: (plan id, when sent).
    let mut pending: Vec<(u64, Instant)> = Vec::new();
    let mut tracks = Tracks::default();
    let mut monitor: Option<Monitor<Planner>> = None;
    let mut last_status: Option<(proto::Status, Instant)> = None;
    let mut sequence = 0u64;
    let mut replans_sent = 0usize;
    let mut step = 0usize;
    let mut last_mode = proto::Mode::Unspecified;
    let result = loop {
        let m = tokio::select! {
            m = next_message(&mut inbound, silence) => m,
            _ = stop.changed() => {
                let _ = tx
                    .send(msg(client_message::Kind::Stop(proto::Stop {
                        reason: "interrupted".into(),
                    })))
                    .await;
                let confirmed = confirm_mode(&mut inbound, proto::Mode::Stopped).await;
                report.end = SessionEnd::Interrupted { confirmed };
                break Ok(());
            }
        };
        let m = match m {
            Ok(Some(m)) => m,
            Ok(None) => break Err(BridgeError::Closed("the bridge closed the session".into())),
            Err(e) => break Err(e),
        };
        match m {
            bridge_message::Kind::Robot(_) => {
                break Err(BridgeError::Protocol("a second robot description".into()));
            }
            bridge_message::Kind::Refusal(r) => {
                let first = r.plan_id == 0 && replans_sent == 0;
                observe(StreamEvent::Refused(&r));
                report.refusals.push(r.clone());
                if first {
                    break Err(BridgeError::Refused {
                        rule: r.rule,
                        reason: r.reason,
                    });
                }
            }
            bridge_message::Kind::HeartbeatAck(a) => {
                let rtt_ns = origin.elapsed().as_nanos() as i64 - a.client_time_ns;
                report.heartbeat_rtt_secs.push(rtt_ns as f64 * 1e-9);
            }
            bridge_message::Kind::Status(s) => {
                let mode = proto::Mode::try_from(s.mode).unwrap_or(proto::Mode::Unspecified);
                if mode != last_mode && matches!(mode, proto::Mode::Holding | proto::Mode::Stopped)
                {
                    observe(StreamEvent::Held {
                        tick: s.tick,
                        reason: &s.hold_reason,
                    });
                    report.holds.push((s.tick, s.hold_reason.clone()));
                }
                if matches!(mode, proto::Mode::Ramping | proto::Mode::Executing) {
                    pending.retain(|&(id, sent)| {
                        let running = id == s.executing_plan_id;
                        if running {
                            report
                                .plan_latency_secs
                                .push((id, sent.elapsed().as_secs_f64()));
                        }
                        !running
                    });
                }
                last_mode = mode;
                report.clamps.extend(s.clamps.iter().cloned());
                report.episode.meta.success = s.task_success;
                if report.episode.meta.goal.is_none() && !s.goal.is_empty() {
                    report.episode.meta.goal = Some(s.goal.clone());
                }
                last_status = Some((s, Instant::now()));
            }
            bridge_message::Kind::Points(p) => {
                let Some((s, status_at)) = &last_status else {
                    continue;
                };
                let status_at = *status_at;
                if s.position.len() != d_q || s.command.len() != d_q {
                    break Err(BridgeError::Protocol(format!(
                        "status of {} positions and {} commands for {d_q} joints",
                        s.position.len(),
                        s.command.len()
                    )));
                }
                let points: Vec<[f32; 2]> =
                    p.x_px.iter().zip(&p.y_px).map(|(&x, &y)| [x, y]).collect();
                if points.len() != p.visible.len() {
                    break Err(BridgeError::Protocol(
                        "tracked points and visibility differ in length".into(),
                    ));
                }
                // Record the step.
                let stamp = s
                    .bridge_time_ns
                    .max(0)
                    .max(report.episode.stamps_ns.last().map_or(0, |&l| l as i64 + 1))
                    as u64;
                report.episode.stamps_ns.push(stamp);
                report.episode.q.push(&s.position);
                report.episode.a.push(&s.command);
                if tracks.n_points == 0 {
                    tracks.n_points = points.len();
                }
                if points.len() == tracks.n_points {
                    tracks.points_px.extend_from_slice(&points);
                    tracks.visible.extend_from_slice(&p.visible);
                }
                let mode = proto::Mode::try_from(s.mode).unwrap_or(proto::Mode::Unspecified);
                let input = MonitorInput {
                    step,
                    q: &s.position,
                    points_px: &points,
                    visible: &p.visible,
                    feature: None,
                    goal: &s.goal,
                };
                let mut monitored = false;
                match monitor.as_mut() {
                    // A latched stop: nothing is planned until it is cleared
                    // (with clear_stop, the bridge clears it in a tick).
                    None if mode == proto::Mode::Stopped => {
                        if !cfg.clear_stop {
                            break Err(BridgeError::Stopped(s.hold_reason.clone()));
                        }
                    }
                    None => {
                        // The first plan, from the first measured state.
                        let m = Monitor::start(planner, cfg.monitor.clone(), &input)?;
                        let plan = m.current_plan().clone();
                        let positions = positions_from(&plan, 0);
                        check_local(
                            &limits,
                            &cfg.safety,
                            &positions,
                            control_dt,
                            (&s.position, status_at),
                        )?;
                        sequence += 1;
                        send_plan(&tx, 0, sequence, &plan, 0, control_dt).await?;
                        pending.push((0, Instant::now()));
                        report.plans_sent.push((0, sequence, s.tick));
                        observe(StreamEvent::PlanSent {
                            plan_id: 0,
                            sequence,
                            tick: s.tick,
                        });
                        monitor = Some(m);
                    }
                    Some(m) if mode == proto::Mode::Executing => {
                        m.step(&input)?;
                        step += 1;
                        monitored = true;
                        let replans = &m.trace().replans;
                        if replans.len() > replans_sent {
                            replans_sent = replans.len();
                            let last = m
                                .trace()
                                .plans
                                .last()
                                .map(|r| (r.id as u64, r.splice_index, r.plan.clone()));
                            if let Some((id, splice_index, plan)) = last {
                                // The same rules as the bridge, before sending.
                                let positions = positions_from(&plan, splice_index);
                                match check_local(
                                    &limits,
                                    &cfg.safety,
                                    &positions,
                                    control_dt,
                                    (&s.position, status_at),
                                ) {
                                    Ok(_) => {
                                        sequence += 1;
                                        send_plan(
                                            &tx,
                                            id,
                                            sequence,
                                            &plan,
                                            splice_index,
                                            control_dt,
                                        )
                                        .await?;
                                        pending.push((id, Instant::now()));
                                        report.plans_sent.push((id, sequence, s.tick));
                                        observe(StreamEvent::PlanSent {
                                            plan_id: id,
                                            sequence,
                                            tick: s.tick,
                                        });
                                    }
                                    // Not sent; the bridge keeps the plan it
                                    // has, and the monitor goes back to it.
                                    Err(e) => {
                                        m.reject_last_replan();
                                        let refusal = proto::Refusal {
                                            plan_id: id,
                                            sequence: 0,
                                            rule: format!("local {}", e.rule.name()),
                                            reason: e.reason,
                                        };
                                        observe(StreamEvent::Refused(&refusal));
                                        report.refusals.push(refusal);
                                    }
                                }
                            }
                        }
                    }
                    Some(_) => {}
                }
                observe(StreamEvent::Step {
                    episode: &report.episode,
                    trace: monitor.as_ref().map(Monitor::trace),
                    monitored,
                    status: s,
                    points_px: &points,
                    visible: &p.visible,
                });
                // Once our plan has run, a hold ends the session; a stop
                // does at any time after planning.
                let ran = !report.plan_latency_secs.is_empty();
                let stopped = monitor.is_some() && mode == proto::Mode::Stopped;
                if stopped || (ran && mode == proto::Mode::Holding) {
                    let cause = proto::HoldCause::try_from(s.hold_cause)
                        .unwrap_or(proto::HoldCause::Unspecified);
                    report.end = match cause {
                        proto::HoldCause::PlanFinished => SessionEnd::PlanFinished,
                        proto::HoldCause::TaskOver => SessionEnd::TaskOver,
                        _ => SessionEnd::Held {
                            cause,
                            reason: s.hold_reason.clone(),
                        },
                    };
                    // Done: the bridge holds (a Stop would latch).
                    if report.end.is_clean() {
                        let _ = tx
                            .send(msg(client_message::Kind::Hold(proto::Hold {})))
                            .await;
                    }
                    break Ok(());
                }
                if s.tick >= cfg.max_ticks {
                    let _ = tx
                        .send(msg(client_message::Kind::Hold(proto::Hold {})))
                        .await;
                    let confirmed = confirm_mode(&mut inbound, proto::Mode::Holding).await;
                    report.end = SessionEnd::MaxTicks { confirmed };
                    break Ok(());
                }
            }
        }
    };
    heartbeat.abort();
    report.trace = monitor.map(Monitor::into_trace);
    if tracks.steps() == report.episode.len() && tracks.n_points > 0 {
        report.episode.tracks = Some(tracks);
    }
    result.map(|()| report)
}

/// An error and its causes, `: `-separated (transport errors say little on
/// their own: the cause is in the source chain).
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut out = e.to_string();
    let mut source = e.source();
    while let Some(cause) = source {
        let text = cause.to_string();
        if !out.contains(&text) {
            out.push_str(": ");
            out.push_str(&text);
        }
        source = cause.source();
    }
    out
}

/// The `q`-quantile (0..=1) of `values` by nearest rank; `None` when empty.
pub fn quantile(values: &[f64], q: f64) -> Option<f64> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let rank = (q.clamp(0.0, 1.0) * v.len() as f64).ceil() as usize;
    Some(v[rank.saturating_sub(1).min(v.len() - 1)])
}

/// The bridge's rules on a plan before it is sent, from the measured joints
/// and when they arrived.
fn check_local(
    limits: &[JointLimits],
    cfg: &SafetyConfig,
    positions: &[f64],
    dt_secs: f64,
    (measured, received): (&[f64], Instant),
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
            measured: Some((measured, received.elapsed().as_secs_f64())),
        },
    )
}

/// Waits up to a second for a status in `mode` (after a Stop or Hold).
async fn confirm_mode(
    inbound: &mut tonic::Streaming<proto::BridgeMessage>,
    mode: proto::Mode,
) -> bool {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(1);
    loop {
        let left = deadline.saturating_duration_since(tokio::time::Instant::now());
        match next_message(inbound, left).await {
            Ok(Some(bridge_message::Kind::Status(s))) if s.mode == mode as i32 => return true,
            Ok(Some(_)) => {}
            _ => return false,
        }
    }
}

/// The next message of the session, or an error after `silence` without one.
async fn next_message(
    inbound: &mut tonic::Streaming<proto::BridgeMessage>,
    silence: Duration,
) -> Result<Option<bridge_message::Kind>, BridgeError> {
    match tokio::time::timeout(silence, inbound.message()).await {
        Err(_) => Err(BridgeError::Closed(format!(
            "nothing from the bridge for {:.1} s",
            silence.as_secs_f64()
        ))),
        Ok(Err(e)) => Err(BridgeError::Closed(e.message().to_string())),
        Ok(Ok(m)) => Ok(m.and_then(|m| m.kind)),
    }
}

async fn send_plan(
    tx: &mpsc::Sender<proto::ClientMessage>,
    plan_id: u64,
    sequence: u64,
    plan: &Plan,
    from: usize,
    dt_secs: f64,
) -> Result<(), BridgeError> {
    let positions = positions_from(plan, from);
    let steps = plan.horizon.saturating_sub(from) as u32;
    tx.send(proto::ClientMessage {
        kind: Some(client_message::Kind::Plan(proto::PlanSegment {
            plan_id,
            sequence,
            start: Some(proto::plan_segment::Start::StartOnReceipt(true)),
            dt_secs,
            steps,
            positions,
            velocities: Vec::new(),
            valid_until_ns: 0,
            splice_index: 0,
        })),
    })
    .await
    .map_err(|_| BridgeError::Closed("the session stream closed".into()))
}
