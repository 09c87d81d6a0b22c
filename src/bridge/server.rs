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

use super::proto::{self, bridge_message, client_message};
use super::safety::{JointLimits, SafetyConfig};
use super::session::{self, BridgeCore, CoreConfig, Now, Robot, RobotState};
use crate::sim::Scenario;
use crate::sim::tasks::TaskKind;
use crate::sim::world::{JOINT_LIMITS, JOINT_NAMES};
use crate::sim::{Env, ExpertPolicy, Observation, Perturbation};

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

/// The simulator as the bridge's robot: the scene `kubm bridge serve` was
/// started with, or that of a reset's seed and perturbations; its scripted
/// expert is the robot's own controller.
pub struct SimRobot {
    cfg: SimBridgeConfig,
    env: Env,
    limits: Vec<JointLimits>,
    expert: ExpertPolicy,
    /// The last observation (observing fires the scene's events, so the
    /// expert reads this one).
    last: Option<Observation>,
    /// Events of `env` already reported.
    events_sent: usize,
}

impl SimRobot {
    pub fn new(cfg: &SimBridgeConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            env: cfg.env(),
            limits: sim_limits(),
            expert: ExpertPolicy::new(cfg.task),
            last: None,
            events_sent: 0,
        }
    }
}

impl Robot for SimRobot {
    fn name(&self) -> &str {
        crate::sim::ROBOT_NAME
    }
    fn limits(&self) -> &[JointLimits] {
        &self.limits
    }
    fn control_dt_secs(&self) -> f64 {
        crate::sim::DT_SECS
    }
    fn observe(&mut self) -> RobotState {
        let obs = self.env.observe();
        let state = RobotState {
            position: obs.q.to_vec(),
            goal: obs.goal.clone(),
            points_px: obs.points_px.clone(),
            visible: obs.visible.clone(),
        };
        self.last = Some(obs);
        state
    }
    fn act(&mut self, command: &[f64]) {
        self.env.act(command);
    }
    fn done(&self) -> bool {
        self.env.done()
    }
    fn success(&self) -> bool {
        self.env.success()
    }
    fn task(&self) -> Option<(String, u32)> {
        Some((self.cfg.task.name().to_string(), self.cfg.steps as u32))
    }
    fn can_reset(&self) -> bool {
        true
    }
    fn reset(&mut self, seed: u64, perturbations: &[proto::Perturbation]) -> Result<(), String> {
        use proto::perturbation::Kind;
        let mut sim = Scenario::Nominal.sim_config(self.cfg.task, 1, seed, self.cfg.steps);
        sim.perturbations = perturbations
            .iter()
            .map(|p| {
                let step = usize::try_from(p.tick).unwrap_or(usize::MAX);
                match Kind::try_from(p.kind) {
                    Ok(Kind::Object) => Ok(Perturbation::Object { step }),
                    Ok(Kind::Goal) => Ok(Perturbation::Goal { step }),
                    Ok(Kind::Blackout) => Ok(Perturbation::Blackout {
                        step,
                        until: (p.duration_ticks > 0)
                            .then(|| step.saturating_add(p.duration_ticks as usize)),
                    }),
                    _ => Err(format!("a perturbation of unknown kind {}", p.kind)),
                }
            })
            .collect::<Result<_, _>>()?;
        sim.validate().map_err(|e| e.to_string())?;
        self.env = Env::new(&sim, 0);
        self.expert = ExpertPolicy::new(self.cfg.task);
        self.last = None;
        self.events_sent = 0;
        Ok(())
    }
    fn has_expert(&self) -> bool {
        true
    }
    fn expert_command(&mut self) -> Option<Vec<f64>> {
        let obs = self.last.as_ref()?;
        Some(self.expert.act(&self.env, obs).to_vec())
    }
    fn take_events(&mut self) -> Vec<proto::Event> {
        use crate::recording::EventKind;
        use proto::event::Kind;
        let events = self.env.events();
        let new = events.get(self.events_sent..).unwrap_or_default();
        self.events_sent = events.len();
        new.iter()
            .map(|e| proto::Event {
                tick: e.step as u64,
                kind: Some(match &e.kind {
                    EventKind::ObjectMoved {
                        dx_m,
                        dy_m,
                        dz_m,
                        dtheta_rad,
                    } => Kind::ObjectMoved(proto::ObjectMoved {
                        dx_m: *dx_m,
                        dy_m: *dy_m,
                        dz_m: *dz_m,
                        dtheta_rad: *dtheta_rad,
                    }),
                    EventKind::GoalMoved { goal } => {
                        Kind::GoalMoved(proto::GoalMoved { goal: goal.clone() })
                    }
                    EventKind::Blackout { until_step } => Kind::Blackout(proto::Blackout {
                        until_tick: until_step.map_or(0, |u| u as u64),
                    }),
                }),
            })
            .collect()
    }
}

/// Checks a hello against the simulated robot; the reason it is refused, if it is.
pub fn check_hello(hello: &proto::Hello, token: &str) -> Result<(), String> {
    session::check_hello(hello, token, &sim_limits())
}

/// The session's clock: wall time and time since the session began.
struct Clock(Instant);

impl Clock {
    fn now(&self) -> Now {
        Now {
            wall_ns: now_ns(),
            monotonic_secs: self.0.elapsed().as_secs_f64(),
        }
    }
}

/// The hello, within 5 s; `None` when the session ends before it (a
/// refusal has then been sent).
async fn read_hello(
    inbound: &mut Streaming<proto::ClientMessage>,
    tx: &mpsc::Sender<Result<proto::BridgeMessage, Status>>,
    token: &str,
) -> Option<proto::Hello> {
    let first = tokio::time::timeout(Duration::from_secs(5), inbound.message()).await;
    let refused = match first {
        Ok(Ok(Some(proto::ClientMessage {
            kind: Some(client_message::Kind::Hello(h)),
        }))) => match check_hello(&h, token) {
            Ok(()) => return Some(h),
            Err(reason) => reason,
        },
        Ok(Ok(Some(_))) => "the first message must be a hello".into(),
        _ => return None,
    };
    let _ = tx.send(Ok(session::refusal(0, 0, "hello", refused))).await;
    None
}

/// Forwards the client's messages to the session loop; heartbeats are
/// acknowledged right away, for the client's link latency. `None` when the
/// client closed or went away.
fn spawn_reader(
    mut inbound: Streaming<proto::ClientMessage>,
    ack_tx: mpsc::Sender<Result<proto::BridgeMessage, Status>>,
) -> mpsc::Receiver<Option<proto::ClientMessage>> {
    let (in_tx, in_rx) = mpsc::channel::<Option<proto::ClientMessage>>(1024);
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
                _ => {
                    let _ = in_tx.send(None).await;
                    return;
                }
            }
        }
    });
    in_rx
}

/// One session: the hello, the robot description, then a control tick at
/// the robot's rate with everything the client sent since the last one.
async fn run_session(
    cfg: SimBridgeConfig,
    mut inbound: Streaming<proto::ClientMessage>,
    tx: mpsc::Sender<Result<proto::BridgeMessage, Status>>,
    latched: Latch,
) {
    let Some(hello) = read_hello(&mut inbound, &tx, &cfg.token).await else {
        return;
    };
    let mut robot = SimRobot::new(&cfg);
    let robot_msg = proto::BridgeMessage {
        kind: Some(bridge_message::Kind::Robot(session::describe(&robot))),
    };
    if tx.send(Ok(robot_msg)).await.is_err() {
        return;
    }
    let mut in_rx = spawn_reader(inbound, tx.clone());
    let clock = Clock(Instant::now());
    let core_cfg = CoreConfig {
        token: cfg.token.clone(),
        safety: cfg.safety.clone(),
        watchdog_secs: cfg.watchdog_secs,
        idle_secs: session::SESSION_IDLE_SECS,
    };
    let mut state = match BridgeCore::new(core_cfg, &mut robot, latch_get(&latched), clock.now()) {
        Ok(state) => state,
        Err(reason) => {
            let _ = tx.send(Ok(session::refusal(0, 0, "robot", reason))).await;
            return;
        }
    };
    if hello.joint_names.is_empty() {
        state.watch_only();
    }
    let mut interval = tokio::time::interval(Duration::from_secs_f64(robot.control_dt_secs()));
    interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        interval.tick().await;
        // Everything the client sent since the last tick.
        let mut out = Vec::new();
        while let Ok(m) = in_rx.try_recv() {
            match m {
                Some(m) => out.extend(state.on_message(m, clock.now())),
                None => {
                    state.client_gone();
                    break;
                }
            }
        }
        out.extend(state.tick(&mut robot, clock.now()));
        latch_set(&latched, state.latched().map(str::to_string));
        for m in out {
            if tx.send(Ok(m)).await.is_err() {
                return;
            }
        }
        if state.is_over() {
            return;
        }
    }
}
