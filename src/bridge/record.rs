//! Demonstrations through a robot's own bridge: episodes in which the
//! bridge's controller (a scripted expert, a teleoperator) drives, recorded
//! as they come back (joints, the commands issued, tracked points, frames,
//! goal, events, the task's success). [`EpisodeLog`] turns a bridge's
//! per-tick messages into an [`Episode`] (the streaming client records with
//! it too); [`RecordCore`] is the recording session as a state machine with
//! no sockets; [`record`] moves its messages.

use std::time::{Duration, Instant};

use tokio::sync::mpsc;

use super::client::{BridgeError, ClientTls, next_message, open, send_all, spawn_heartbeats};
use super::proto::{self, bridge_message, client_message};
use super::streaming::{limits_of, message};
use crate::recording::{
    CameraSpec, Episode, EpisodeEvent, EpisodeMeta, EventKind, Frame, ImageFormat, JointSpec,
    Series, Split, Tracks,
};

/// One episode as a bridge reports it, tick by tick.
#[derive(Debug, Clone)]
pub struct EpisodeLog {
    episode: Episode,
    tracks: Tracks,
    frames: Vec<Frame>,
    frames_broken: bool,
    last_tick: Option<u64>,
    successful_ticks: usize,
    success_ticks: Option<u32>,
}

impl EpisodeLog {
    /// An empty episode of the robot `robot` describes, for `task`.
    pub fn new(robot: &proto::RobotDescription, task: &str, split: Split, seed: u64) -> Self {
        let limits = limits_of(robot);
        let d_q = limits.len();
        let camera = robot.camera.as_ref().map(|c| CameraSpec {
            width_px: c.width_px,
            height_px: c.height_px,
            fx_px: c.fx_px,
            fy_px: c.fy_px,
            cx_px: c.cx_px,
            cy_px: c.cy_px,
        });
        let episode = Episode {
            meta: EpisodeMeta {
                task: task.to_string(),
                robot: robot.robot.clone(),
                joints: limits
                    .iter()
                    .map(|l| JointSpec {
                        name: l.name.clone(),
                        lower: Some(l.position_min),
                        upper: Some(l.position_max),
                    })
                    .collect(),
                dt_secs: 1.0 / robot.control_rate_hz.max(1e-3),
                camera,
                goal: None,
                split,
                seed,
                success: false,
                events: Vec::new(),
            },
            stamps_ns: Vec::new(),
            q: Series::new(d_q),
            a: Series::new(d_q),
            frames: Vec::new(),
            tracks: None,
            features: None,
        };
        Self {
            episode,
            tracks: Tracks::default(),
            frames: Vec::new(),
            frames_broken: false,
            last_tick: None,
            successful_ticks: 0,
            success_ticks: robot.success_ticks,
        }
    }

    /// The episode so far (without its tracks and frames until [`Self::finish`]).
    pub fn episode(&self) -> &Episode {
        &self.episode
    }

    /// Records a step: the tick's status and tracked points.
    pub fn step(
        &mut self,
        s: &proto::Status,
        points: &[[f32; 2]],
        visible: &[bool],
    ) -> Result<(), BridgeError> {
        let d_q = self.episode.q.dim;
        if s.position.len() != d_q || s.command.len() != d_q {
            return Err(BridgeError::Protocol(format!(
                "status of {} positions and {} commands for {d_q} joints",
                s.position.len(),
                s.command.len()
            )));
        }
        if points.len() != visible.len() {
            return Err(BridgeError::Protocol(
                "tracked points and visibility differ in length".into(),
            ));
        }
        let ep = &mut self.episode;
        let stamp = s
            .bridge_time_ns
            .max(0)
            .max(ep.stamps_ns.last().map_or(0, |&l| l as i64 + 1)) as u64;
        ep.stamps_ns.push(stamp);
        ep.q.push(&s.position);
        ep.a.push(&s.command);
        if ep.meta.goal.is_none() && !s.goal.is_empty() {
            ep.meta.goal = Some(s.goal.clone());
        }
        self.successful_ticks += usize::from(s.task_success);
        ep.meta.success = match self.success_ticks {
            Some(n) => self.successful_ticks > n as usize,
            None => s.task_success,
        };
        if self.tracks.n_points == 0 {
            self.tracks.n_points = points.len();
        }
        if points.len() == self.tracks.n_points {
            self.tracks.points_px.extend_from_slice(points);
            self.tracks.visible.extend_from_slice(visible);
        }
        self.last_tick = Some(s.tick);
        Ok(())
    }

    /// A frame belongs to the step recorded last (it follows that tick's
    /// status and points); a frame for any other tick, or in a format we
    /// cannot store, leaves the episode without frames. The step and the
    /// frame kept, if it was.
    pub fn frame(&mut self, f: proto::Frame) -> Option<(usize, &Frame)> {
        let format = match f.format.as_str() {
            "png" => Some(ImageFormat::Png),
            "jpeg" | "jpg" => Some(ImageFormat::Jpeg),
            _ => None,
        };
        match format {
            Some(format)
                if self.last_tick == Some(f.tick)
                    && self.frames.len() + 1 == self.episode.len() =>
            {
                self.frames.push(Frame {
                    format,
                    data: f.data,
                });
                let step = self.frames.len() - 1;
                self.frames.last().map(|frame| (step, frame))
            }
            _ => {
                self.frames_broken = true;
                None
            }
        }
    }

    /// An event happens before the status of its tick: it belongs to the
    /// next step recorded.
    pub fn event(&mut self, e: proto::Event) -> Result<(), BridgeError> {
        use proto::event::Kind;
        let step = self.episode.len();
        let kind = match e.kind {
            Some(Kind::ObjectMoved(m)) => EventKind::ObjectMoved {
                dx_m: m.dx_m,
                dy_m: m.dy_m,
                dz_m: m.dz_m,
                dtheta_rad: m.dtheta_rad,
            },
            Some(Kind::GoalMoved(g)) => EventKind::GoalMoved { goal: g.goal },
            Some(Kind::Blackout(b)) => EventKind::Blackout {
                until_step: (b.until_tick > e.tick)
                    .then(|| step + (b.until_tick - e.tick) as usize),
            },
            None => {
                return Err(BridgeError::Protocol(format!(
                    "an event at tick {} of no kind",
                    e.tick
                )));
            }
        };
        let finite = match &kind {
            EventKind::ObjectMoved {
                dx_m,
                dy_m,
                dz_m,
                dtheta_rad,
            } => [dx_m, dy_m, dz_m, dtheta_rad].iter().all(|v| v.is_finite()),
            EventKind::GoalMoved { goal } => goal.iter().all(|v| v.is_finite()),
            EventKind::Blackout { .. } => true,
        };
        if !finite {
            return Err(BridgeError::Protocol(format!(
                "the {} event at tick {} has a value that is not finite",
                kind.name(),
                e.tick
            )));
        }
        self.episode.meta.events.push(EpisodeEvent { step, kind });
        Ok(())
    }

    /// The episode, with its tracks and frames where every step has them and
    /// the events that fall on one of its steps. A session that ended between
    /// a tick's points and its frame loses that last step (rather than the
    /// frames of every step).
    pub fn finish(mut self) -> Episode {
        let mut n = self.episode.len();
        if !self.frames_broken && n > 1 && self.frames.len() + 1 == n {
            n -= 1;
            let ep = &mut self.episode;
            ep.stamps_ns.truncate(n);
            ep.q.data.truncate(n * ep.q.dim);
            ep.a.data.truncate(n * ep.a.dim);
            let k = self.tracks.n_points;
            self.tracks.points_px.truncate(n * k);
            self.tracks.visible.truncate(n * k);
        }
        // An event after the last step recorded has no step to belong to.
        self.episode.meta.events.retain(|e| e.step < n);
        if self.tracks.n_points > 0 && self.tracks.steps() == n {
            self.episode.tracks = Some(self.tracks);
        }
        if !self.frames_broken && self.frames.len() == n {
            self.episode.frames = self.frames;
        }
        self.episode
    }
}

/// What to record.
#[derive(Debug, Clone)]
pub struct RecordConfig {
    pub endpoint: String,
    pub token: String,
    pub tls: Option<ClientTls>,
    /// Episodes to record; episode `i` is the scene of seed `seed + i`.
    pub episodes: usize,
    pub seed: u64,
    /// The last `round(episodes * test_fraction)` episodes are test episodes.
    pub test_fraction: f64,
    /// What the bridge's task does to each episode's scene.
    pub perturbations: Vec<proto::Perturbation>,
    /// The task name the episodes get (default: the one the bridge says).
    pub task: Option<String>,
    pub heartbeat_secs: f64,
    pub silence_secs: f64,
    /// Give up on an episode after this many ticks (the bridge's own length
    /// plus a margin, where it says one).
    pub max_ticks: u64,
}

/// What the recording session does after a message.
#[derive(Debug, Clone, PartialEq)]
pub enum RecordNext {
    Continue(Vec<proto::ClientMessage>),
    /// Every episode is in.
    Done,
}

/// The recording session, after the bridge described its robot.
pub struct RecordCore<'a> {
    cfg: &'a RecordConfig,
    robot: proto::RobotDescription,
    task: String,
    done: Vec<Episode>,
    /// The episode being recorded, once the bridge reports it.
    log: Option<EpisodeLog>,
    /// The bridge's episode counter of the reset sent last.
    awaiting: u64,
    last_status: Option<proto::Status>,
}

impl<'a> RecordCore<'a> {
    /// A recording session on the robot `robot` describes; it must reset and
    /// drive itself. Returns the messages that start the first episode.
    pub fn new(
        cfg: &'a RecordConfig,
        robot: proto::RobotDescription,
    ) -> Result<(Self, Vec<proto::ClientMessage>), BridgeError> {
        if !robot.can_reset || !robot.has_expert {
            return Err(BridgeError::Protocol(format!(
                "the bridge ({}) cannot record demonstrations: it says can_reset {} and has_expert {} (both are needed)",
                robot.robot, robot.can_reset, robot.has_expert
            )));
        }
        if !(0.0..=1.0).contains(&cfg.test_fraction) {
            return Err(BridgeError::Protocol(format!(
                "test fraction {}: expected 0 to 1",
                cfg.test_fraction
            )));
        }
        let task = cfg.task.clone().unwrap_or_else(|| robot.task.clone());
        let mut core = Self {
            cfg,
            robot,
            task,
            done: Vec::new(),
            log: None,
            awaiting: 0,
            last_status: None,
        };
        let first = core.reset();
        Ok((core, vec![first]))
    }

    fn split_of(&self, i: usize) -> Split {
        let test = (self.cfg.episodes as f64 * self.cfg.test_fraction).round() as usize;
        if i >= self.cfg.episodes.saturating_sub(test) {
            Split::Test
        } else {
            Split::Train
        }
    }

    /// The reset that starts episode `self.done.len()`.
    fn reset(&mut self) -> proto::ClientMessage {
        self.awaiting += 1;
        self.log = None;
        self.last_status = None;
        message(client_message::Kind::Reset(proto::Reset {
            seed: self.cfg.seed + self.done.len() as u64,
            expert: true,
            perturbations: self.cfg.perturbations.clone(),
        }))
    }

    /// The episodes recorded so far.
    pub fn episodes(&self) -> &[Episode] {
        &self.done
    }

    /// Every episode recorded.
    pub fn finish(self) -> Vec<Episode> {
        self.done
    }

    /// Takes one message from the bridge; `finished` sees each episode as
    /// it completes.
    pub fn on_message(
        &mut self,
        m: bridge_message::Kind,
        finished: &mut dyn FnMut(usize, &Episode),
    ) -> Result<RecordNext, BridgeError> {
        let none = RecordNext::Continue(Vec::new());
        match m {
            bridge_message::Kind::Robot(_) => {
                Err(BridgeError::Protocol("a second robot description".into()))
            }
            bridge_message::Kind::Refusal(r) => Err(BridgeError::Refused {
                rule: r.rule,
                reason: r.reason,
            }),
            bridge_message::Kind::HeartbeatAck(_) => Ok(none),
            bridge_message::Kind::Status(s) => {
                if s.episode < self.awaiting {
                    // The scene before our reset.
                    return Ok(none);
                }
                if s.episode > self.awaiting {
                    return Err(BridgeError::Protocol(format!(
                        "the bridge is at episode {} after {} resets",
                        s.episode, self.awaiting
                    )));
                }
                let mode = proto::Mode::try_from(s.mode).unwrap_or(proto::Mode::Unspecified);
                if mode == proto::Mode::Stopped {
                    return Err(BridgeError::Stopped(s.hold_reason.clone()));
                }
                if self.log.is_none() {
                    let i = self.done.len();
                    let seed = self.cfg.seed + i as u64;
                    if s.seed != seed || !s.expert {
                        return Err(BridgeError::Protocol(format!(
                            "after a reset to seed {seed} with the expert driving, the bridge reports seed {} (expert {})",
                            s.seed, s.expert
                        )));
                    }
                    self.log = Some(EpisodeLog::new(
                        &self.robot,
                        &self.task,
                        self.split_of(i),
                        seed,
                    ));
                }
                let over = mode == proto::Mode::Holding;
                let cause = proto::HoldCause::try_from(s.hold_cause)
                    .unwrap_or(proto::HoldCause::Unspecified);
                if over && cause != proto::HoldCause::TaskOver {
                    return Err(BridgeError::Protocol(format!(
                        "the bridge held during a demonstration: {}",
                        s.hold_reason
                    )));
                }
                let late = s.tick > self.cfg.max_ticks;
                self.last_status = Some(s);
                if over || late {
                    return self.end_episode(finished, late);
                }
                Ok(none)
            }
            bridge_message::Kind::Points(p) => {
                let (Some(s), Some(log)) = (self.last_status.as_ref(), self.log.as_mut()) else {
                    return Ok(none);
                };
                let points: Vec<[f32; 2]> =
                    p.x_px.iter().zip(&p.y_px).map(|(&x, &y)| [x, y]).collect();
                log.step(s, &points, &p.visible)?;
                Ok(none)
            }
            bridge_message::Kind::Frame(f) => {
                if let Some(log) = self.log.as_mut() {
                    let _ = log.frame(f);
                }
                Ok(none)
            }
            bridge_message::Kind::Event(e) => {
                if let Some(log) = self.log.as_mut() {
                    log.event(e)?;
                }
                Ok(none)
            }
        }
    }

    fn end_episode(
        &mut self,
        finished: &mut dyn FnMut(usize, &Episode),
        late: bool,
    ) -> Result<RecordNext, BridgeError> {
        let Some(log) = self.log.take() else {
            return Ok(RecordNext::Continue(Vec::new()));
        };
        if late {
            return Err(BridgeError::Protocol(format!(
                "episode {} ran past {} ticks without the bridge ending it",
                self.done.len(),
                self.cfg.max_ticks
            )));
        }
        let episode = log.finish();
        if episode.is_empty() {
            return Err(BridgeError::Protocol(format!(
                "episode {} ended with no step recorded",
                self.done.len()
            )));
        }
        finished(self.done.len(), &episode);
        self.done.push(episode);
        if self.done.len() >= self.cfg.episodes {
            return Ok(RecordNext::Done);
        }
        Ok(RecordNext::Continue(vec![self.reset()]))
    }
}

/// Records `cfg.episodes` demonstrations from the bridge at `cfg.endpoint`;
/// `finished` sees each episode as it completes.
pub async fn record(
    cfg: &RecordConfig,
    finished: &mut dyn FnMut(usize, &Episode),
) -> Result<Vec<Episode>, BridgeError> {
    let silence = Duration::from_secs_f64(cfg.silence_secs);
    let (tx, mut inbound, robot) = open(
        &cfg.endpoint,
        &cfg.token,
        cfg.tls.as_ref(),
        &[],
        cfg.heartbeat_secs,
        silence,
    )
    .await?;
    let (mut core, first) = RecordCore::new(cfg, robot)?;
    send_all(&tx, first).await?;
    let heartbeat = spawn_heartbeats(tx.clone(), Instant::now(), cfg.heartbeat_secs);
    let result = run(&mut core, &tx, &mut inbound, silence, finished).await;
    heartbeat.abort();
    result.map(|()| core.finish())
}

async fn run(
    core: &mut RecordCore<'_>,
    tx: &mpsc::Sender<proto::ClientMessage>,
    inbound: &mut tonic::Streaming<proto::BridgeMessage>,
    silence: Duration,
    finished: &mut dyn FnMut(usize, &Episode),
) -> Result<(), BridgeError> {
    loop {
        let Some(m) = next_message(inbound, silence).await? else {
            return Err(BridgeError::Closed(format!(
                "the bridge closed the session after {} episodes",
                core.episodes().len()
            )));
        };
        match core.on_message(m, finished)? {
            RecordNext::Continue(out) => send_all(tx, out).await?,
            RecordNext::Done => {
                let _ = send_all(tx, [super::streaming::hold()]).await;
                return Ok(());
            }
        }
    }
}
