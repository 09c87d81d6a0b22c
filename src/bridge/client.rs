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
use super::safety::{self, SafetyConfig};
use super::streaming::{Next, StreamCore, hold, message};
use crate::monitor::PlanSource;
use crate::monitor::{MonitorConfig, MonitorTrace};
use crate::recording::Episode;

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
    /// Largest distance of a plan's first point from the joints (or the last
    /// command), per joint; `None`: the robot's, else `safety`'s.
    pub max_first_step: Option<f64>,
    /// Steps per plan; `None`: the monitor's horizon, cut to the robot's
    /// longest plan.
    pub max_plan_steps: Option<usize>,
    /// Start a new episode first (a bridge that can reset: a simulator).
    pub reset: Option<proto::Reset>,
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
    /// The bridge went away mid-session; what the session recorded until
    /// then (its end says why).
    #[error("{error}")]
    Lost {
        error: Box<BridgeError>,
        partial: Box<StreamReport>,
    },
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
    /// Seconds spent planning and monitoring (the policy's share of each
    /// step), summed over the session.
    pub policy_secs: f64,
    /// Values the client's own check clamped before sending (clamp policy).
    pub local_clamps: usize,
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
    /// The bridge went away or fell silent mid-session.
    Lost { reason: String },
}

impl SessionEnd {
    /// Whether the session did what it was started for (or was stopped on purpose).
    pub fn is_clean(&self) -> bool {
        !matches!(self, SessionEnd::Held { .. } | SessionEnd::Lost { .. })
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
            SessionEnd::Lost { reason } => write!(f, "the session was lost: {reason}"),
        }
    }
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
    /// The camera frame of step `step` arrived (after that step's status).
    Frame {
        step: usize,
        frame: &'a crate::recording::Frame,
    },
}

/// Streams `planner`'s plans to the bridge until its plan ends, the bridge
/// holds for good, or `stop` turns true; `observe` sees each event as it
/// happens. The session's logic is [`StreamCore`]; this moves its messages.
pub async fn stream(
    planner: &dyn PlanSource,
    cfg: &StreamConfig,
    mut stop: watch::Receiver<bool>,
    observe: &mut dyn FnMut(StreamEvent<'_>),
) -> Result<StreamReport, BridgeError> {
    let silence = Duration::from_secs_f64(cfg.silence_secs);
    let (tx, mut inbound, robot) = open(
        &cfg.endpoint,
        &cfg.token,
        cfg.tls.as_ref(),
        &cfg.joint_names,
        cfg.heartbeat_secs,
        silence,
    )
    .await?;
    let mut core = StreamCore::new(planner, cfg, &robot)?;
    send_all(&tx, core.start_messages()).await?;
    if cfg.clear_stop {
        send_all(
            &tx,
            [message(client_message::Kind::ClearStop(
                proto::ClearStop {},
            ))],
        )
        .await?;
    }
    // Heartbeats on their own task until the session ends, stamped on a
    // clock local to this session (the acknowledgement echoes the stamp).
    let origin = Instant::now();
    let heartbeat = spawn_heartbeats(tx.clone(), origin, cfg.heartbeat_secs);
    let result = loop {
        let m = tokio::select! {
            m = next_message(&mut inbound, silence) => m,
            _ = stop.changed() => {
                let stop = proto::Stop { reason: "interrupted".into() };
                let _ = tx.send(message(client_message::Kind::Stop(stop))).await;
                let confirmed = confirm_mode(&mut inbound, proto::Mode::Stopped).await;
                break Ok(SessionEnd::Interrupted { confirmed });
            }
        };
        let m = match m {
            Ok(Some(m)) => m,
            Ok(None) => break Err(BridgeError::Closed("the bridge closed the session".into())),
            Err(e) => break Err(e),
        };
        match core.on_message(m, origin.elapsed().as_secs_f64(), observe) {
            Ok(Next::Continue(out)) => {
                if let Err(e) = send_all(&tx, out).await {
                    break Err(e);
                }
            }
            Ok(Next::Finish(out, end)) => {
                let _ = send_all(&tx, out).await;
                break Ok(end);
            }
            Ok(Next::HoldAndConfirm(out)) => {
                let _ = send_all(&tx, out.into_iter().chain([hold()])).await;
                let confirmed = confirm_mode(&mut inbound, proto::Mode::Holding).await;
                break Ok(SessionEnd::MaxTicks { confirmed });
            }
            Err(e) => break Err(e),
        }
    };
    heartbeat.abort();
    match result {
        Ok(end) => Ok(core.finish(end)),
        // Keep what came back before the bridge went away.
        Err(e @ BridgeError::Closed(_)) => {
            let end = SessionEnd::Lost {
                reason: e.to_string(),
            };
            Err(BridgeError::Lost {
                error: Box::new(e),
                partial: Box::new(core.finish(end)),
            })
        }
        Err(e) => Err(e),
    }
}

/// Opens a session and reads the robot description (or the refusal of the
/// hello).
pub(super) async fn open(
    endpoint: &str,
    token: &str,
    tls: Option<&ClientTls>,
    joint_names: &[String],
    heartbeat_secs: f64,
    silence: Duration,
) -> Result<
    (
        mpsc::Sender<proto::ClientMessage>,
        tonic::Streaming<proto::BridgeMessage>,
        proto::RobotDescription,
    ),
    BridgeError,
> {
    let (tx, mut inbound) = connect(endpoint, token, tls, joint_names, heartbeat_secs).await?;
    match next_message(&mut inbound, silence).await? {
        Some(bridge_message::Kind::Robot(r)) => Ok((tx, inbound, r)),
        Some(bridge_message::Kind::Refusal(r)) => Err(BridgeError::Refused {
            rule: r.rule,
            reason: r.reason,
        }),
        None => Err(BridgeError::Closed("the bridge closed the session".into())),
        Some(_) => Err(BridgeError::Protocol(
            "the first message was not the robot description".into(),
        )),
    }
}

/// Opens the session: connects (over TLS when configured) and sends the
/// hello (with no joints: a client that only watches); returns the outgoing
/// queue and the incoming stream.
async fn connect(
    endpoint_url: &str,
    token: &str,
    tls: Option<&ClientTls>,
    joint_names: &[String],
    heartbeat_secs: f64,
) -> Result<
    (
        mpsc::Sender<proto::ClientMessage>,
        tonic::Streaming<proto::BridgeMessage>,
    ),
    BridgeError,
> {
    let connect_err = |reason: String| BridgeError::Connect {
        endpoint: endpoint_url.to_string(),
        reason,
    };
    let mut endpoint = tonic::transport::Endpoint::from_shared(endpoint_url.to_string())
        .map_err(|e| connect_err(error_chain(&e)))?;
    if let Some(t) = tls {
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
    let hello = proto::Hello {
        protocol_version: PROTOCOL_VERSION,
        token: token.to_string(),
        joint_names: joint_names.to_vec(),
        plan_rate_hz: 0.0,
        heartbeat_period_secs: heartbeat_secs,
        client: format!("kubm {}", env!("CARGO_PKG_VERSION")),
    };
    send_all(&tx, [message(client_message::Kind::Hello(hello))]).await?;
    let inbound = client
        .session(ReceiverStream::new(rx))
        .await
        .map_err(|e| connect_err(e.message().to_string()))?
        .into_inner();
    Ok((tx, inbound))
}

pub(super) fn spawn_heartbeats(
    tx: mpsc::Sender<proto::ClientMessage>,
    origin: Instant,
    period_secs: f64,
) -> tokio::task::JoinHandle<()> {
    let period = Duration::from_secs_f64(period_secs.max(0.01));
    tokio::spawn(async move {
        let mut seq = 0u64;
        loop {
            tokio::time::sleep(period).await;
            seq += 1;
            let m = message(client_message::Kind::Heartbeat(proto::Heartbeat {
                sequence: seq,
                client_time_ns: origin.elapsed().as_nanos() as i64,
            }));
            if tx.send(m).await.is_err() {
                return;
            }
        }
    })
}

pub(super) async fn send_all(
    tx: &mpsc::Sender<proto::ClientMessage>,
    messages: impl IntoIterator<Item = proto::ClientMessage>,
) -> Result<(), BridgeError> {
    for m in messages {
        tx.send(m)
            .await
            .map_err(|_| BridgeError::Closed("the session stream closed".into()))?;
    }
    Ok(())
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
pub(super) async fn next_message(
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
