//! The bridge's session rules without sockets or clocks: `BridgeCore` driven
//! message by message and tick by tick against a fake two-joint robot that
//! goes exactly where it is commanded, with the time given by the test.

use kubm::bridge::PROTOCOL_VERSION;
use kubm::bridge::proto::{self, bridge_message, client_message};
use kubm::bridge::safety::{JointLimits, SafetyConfig};
use kubm::bridge::session::{BridgeCore, CoreConfig, Now, Robot, RobotState, check_hello};

const DT: f64 = 0.05;

/// Two joints in [-1, 1], 1 unit/s: a command moves the joint there at once.
struct FakeRobot {
    limits: Vec<JointLimits>,
    q: Vec<f64>,
    steps_left: usize,
    acted: Vec<Vec<f64>>,
}

impl FakeRobot {
    fn new() -> Self {
        let joint = |name: &str| JointLimits {
            name: name.into(),
            position_min: -1.0,
            position_max: 1.0,
            velocity_max: 1.0,
            acceleration_max: f64::INFINITY,
            jerk_max: f64::INFINITY,
        };
        Self {
            limits: vec![joint("a"), joint("b")],
            q: vec![0.0, 0.0],
            steps_left: 1000,
            acted: Vec::new(),
        }
    }
}

impl Robot for FakeRobot {
    fn name(&self) -> &str {
        "fake"
    }
    fn limits(&self) -> &[JointLimits] {
        &self.limits
    }
    fn control_dt_secs(&self) -> f64 {
        DT
    }
    fn observe(&mut self) -> RobotState {
        RobotState {
            position: self.q.clone(),
            goal: None,
            points_px: vec![[1.0, 2.0]],
            visible: vec![true],
        }
    }
    fn act(&mut self, command: &[f64]) {
        self.q = command.to_vec();
        self.acted.push(command.to_vec());
        self.steps_left = self.steps_left.saturating_sub(1);
    }
    fn done(&self) -> bool {
        self.steps_left == 0
    }
    fn success(&self) -> bool {
        false
    }
}

/// Tick `k` of the session: 50 ms apart, wall clock starting at 1 s.
fn at(k: usize) -> Now {
    Now {
        wall_ns: 1_000_000_000 + (k as f64 * DT * 1e9) as i64,
        monotonic_secs: k as f64 * DT,
    }
}

fn config() -> CoreConfig {
    CoreConfig {
        token: "secret".into(),
        safety: SafetyConfig::default(),
        watchdog_secs: 0.3,
        idle_secs: 2.0,
    }
}

fn msg(kind: client_message::Kind) -> proto::ClientMessage {
    proto::ClientMessage { kind: Some(kind) }
}

/// A plan from the robot's start, moving both joints by `per_step` a step.
fn plan(id: u64, sequence: u64, steps: usize, per_step: f64) -> proto::PlanSegment {
    proto::PlanSegment {
        plan_id: id,
        sequence,
        start: Some(proto::plan_segment::Start::StartOnReceipt(true)),
        dt_secs: DT,
        steps: steps as u32,
        positions: (0..steps)
            .flat_map(|t| [t as f64 * per_step, t as f64 * per_step])
            .collect(),
        velocities: Vec::new(),
        valid_until_ns: 0,
        splice_index: 0,
    }
}

fn status(out: &[proto::BridgeMessage]) -> &proto::Status {
    out.iter()
        .find_map(|m| match &m.kind {
            Some(bridge_message::Kind::Status(s)) => Some(s),
            _ => None,
        })
        .expect("a tick reports a status")
}

fn refusals(out: &[proto::BridgeMessage]) -> Vec<&proto::Refusal> {
    out.iter()
        .filter_map(|m| match &m.kind {
            Some(bridge_message::Kind::Refusal(r)) => Some(r),
            _ => None,
        })
        .collect()
}

fn mode(s: &proto::Status) -> proto::Mode {
    proto::Mode::try_from(s.mode).unwrap()
}

fn cause(s: &proto::Status) -> proto::HoldCause {
    proto::HoldCause::try_from(s.hold_cause).unwrap()
}

#[test]
fn hello_rules() {
    let robot = FakeRobot::new();
    let hello = |version, token: &str, joints: &[&str]| proto::Hello {
        protocol_version: version,
        token: token.into(),
        joint_names: joints.iter().map(|j| j.to_string()).collect(),
        ..Default::default()
    };
    assert!(
        check_hello(
            &hello(PROTOCOL_VERSION, "secret", &["a", "b"]),
            "secret",
            &robot.limits
        )
        .is_ok()
    );
    let err = check_hello(
        &hello(PROTOCOL_VERSION + 1, "secret", &["a", "b"]),
        "secret",
        &robot.limits,
    );
    assert!(err.unwrap_err().contains("protocol version"));
    let err = check_hello(
        &hello(PROTOCOL_VERSION, "guess", &["a", "b"]),
        "secret",
        &robot.limits,
    );
    assert_eq!(err.unwrap_err(), "wrong token");
    let err = check_hello(
        &hello(PROTOCOL_VERSION, "secret", &["b", "a"]),
        "secret",
        &robot.limits,
    );
    assert!(err.unwrap_err().contains("joint order"));
}

#[test]
fn a_first_plan_ramps_then_runs_to_its_end_and_holds() {
    let mut robot = FakeRobot::new();
    let mut core = BridgeCore::new(config(), &mut robot, None, at(0)).unwrap();
    let out = core.tick(&mut robot, at(1));
    assert_eq!(mode(status(&out)), proto::Mode::Idle);
    // Starts 0.1 away from the measured joints: a ramp at a quarter of the
    // speed limit (0.0125 per tick) takes 8 ticks.
    let mut p = plan(7, 1, 10, 0.02);
    for v in p.positions.iter_mut() {
        *v += 0.1;
    }
    assert!(
        core.on_message(msg(client_message::Kind::Plan(p)), at(1))
            .is_empty()
    );
    let mut ramping = 0;
    let mut k = 2;
    loop {
        core.on_message(
            msg(client_message::Kind::Heartbeat(Default::default())),
            at(k),
        );
        let out = core.tick(&mut robot, at(k));
        let s = status(&out);
        match mode(s) {
            proto::Mode::Ramping => ramping += 1,
            proto::Mode::Executing => assert_eq!(s.executing_plan_id, 7),
            proto::Mode::Holding => {
                assert_eq!(cause(s), proto::HoldCause::PlanFinished);
                break;
            }
            other => panic!("tick {k}: {other:?}"),
        }
        k += 1;
        assert!(k < 100, "the plan never finished");
    }
    assert_eq!(ramping, (0.1f64 / (0.25 * 1.0 * DT)).ceil() as usize);
    // It holds at the plan's last point, and stays there.
    let last = 0.1 + 9.0 * 0.02;
    assert!((robot.q[0] - last).abs() < 1e-9, "{:?}", robot.q);
    let out = core.tick(&mut robot, at(k + 1));
    assert!((status(&out).command[0] - last).abs() < 1e-9);
}

#[test]
fn the_watchdog_holds_a_silent_client_but_not_a_talking_one() {
    for talking in [true, false] {
        let mut robot = FakeRobot::new();
        let mut core = BridgeCore::new(config(), &mut robot, None, at(0)).unwrap();
        core.on_message(
            msg(client_message::Kind::Plan(plan(1, 1, 60, 0.001))),
            at(0),
        );
        let mut held_at = None;
        for k in 1..40 {
            if talking {
                core.on_message(
                    msg(client_message::Kind::Heartbeat(Default::default())),
                    at(k),
                );
            }
            let out = core.tick(&mut robot, at(k));
            if mode(status(&out)) == proto::Mode::Holding {
                assert_eq!(cause(status(&out)), proto::HoldCause::Watchdog);
                held_at = Some(k);
                break;
            }
        }
        if talking {
            assert_eq!(held_at, None);
        } else {
            // The first tick with more than 0.3 s of silence holds.
            assert_eq!(held_at, (1..).find(|&k| at(k).monotonic_secs > 0.3));
        }
    }
}

#[test]
fn a_nan_watchdog_holds_at_once() {
    let mut robot = FakeRobot::new();
    let cfg = CoreConfig {
        watchdog_secs: f64::NAN,
        ..config()
    };
    let mut core = BridgeCore::new(cfg, &mut robot, None, at(0)).unwrap();
    core.on_message(
        msg(client_message::Kind::Plan(plan(1, 1, 20, 0.001))),
        at(1),
    );
    let out = core.tick(&mut robot, at(1));
    assert_eq!(cause(status(&out)), proto::HoldCause::Watchdog);
}

#[test]
fn sequence_numbers_must_grow_and_shapes_must_match() {
    let mut robot = FakeRobot::new();
    let mut core = BridgeCore::new(config(), &mut robot, None, at(0)).unwrap();
    assert!(
        core.on_message(msg(client_message::Kind::Plan(plan(1, 5, 10, 0.0))), at(0))
            .is_empty()
    );
    for sequence in [5, 4] {
        let out = core.on_message(
            msg(client_message::Kind::Plan(plan(2, sequence, 10, 0.0))),
            at(0),
        );
        assert_eq!(refusals(&out)[0].rule, "sequence", "{out:?}");
    }
    let mut bad = plan(3, 6, 10, 0.0);
    bad.steps = 9;
    let out = core.on_message(msg(client_message::Kind::Plan(bad)), at(0));
    assert_eq!(refusals(&out)[0].rule, "shape");
    let mut bad = plan(4, 7, 10, 0.0);
    bad.velocities = vec![0.0; 3];
    let out = core.on_message(msg(client_message::Kind::Plan(bad)), at(0));
    assert_eq!(refusals(&out)[0].rule, "shape");
}

#[test]
fn plans_that_start_later_wait_and_plans_already_over_expire() {
    let mut robot = FakeRobot::new();
    let mut core = BridgeCore::new(config(), &mut robot, None, at(0)).unwrap();
    // Starts at tick 5.
    let mut later = plan(1, 1, 20, 0.0);
    later.start = Some(proto::plan_segment::Start::StartTimeNs(at(5).wall_ns));
    core.on_message(msg(client_message::Kind::Plan(later)), at(1));
    for k in 1..5 {
        core.on_message(
            msg(client_message::Kind::Heartbeat(Default::default())),
            at(k),
        );
        assert_eq!(
            mode(status(&core.tick(&mut robot, at(k)))),
            proto::Mode::Idle
        );
    }
    let out = core.tick(&mut robot, at(5));
    assert_ne!(mode(status(&out)), proto::Mode::Idle);
    // 10 steps of 50 ms that started 1 s ago are over.
    let mut over = plan(2, 2, 10, 0.0);
    over.start = Some(proto::plan_segment::Start::StartTimeNs(
        at(6).wall_ns - 1_000_000_000,
    ));
    core.on_message(msg(client_message::Kind::Plan(over)), at(6));
    let out = core.tick(&mut robot, at(6));
    assert_eq!(refusals(&out)[0].rule, "expired", "{out:?}");
    // So is one that claims to have started at the beginning of time.
    let mut ancient = plan(3, 3, 10, 0.0);
    ancient.start = Some(proto::plan_segment::Start::StartTimeNs(i64::MIN));
    core.on_message(msg(client_message::Kind::Plan(ancient)), at(7));
    let out = core.tick(&mut robot, at(7));
    assert_eq!(refusals(&out)[0].rule, "expired", "{out:?}");
}

#[test]
fn a_stop_latches_across_sessions_until_cleared() {
    let mut robot = FakeRobot::new();
    let mut core = BridgeCore::new(config(), &mut robot, None, at(0)).unwrap();
    core.on_message(
        msg(client_message::Kind::Plan(plan(1, 1, 40, 0.001))),
        at(0),
    );
    core.tick(&mut robot, at(1));
    let stop = proto::Stop {
        reason: "operator".into(),
    };
    core.on_message(msg(client_message::Kind::Stop(stop)), at(2));
    let out = core.tick(&mut robot, at(2));
    assert_eq!(mode(status(&out)), proto::Mode::Stopped);
    assert!(status(&out).estop);
    let latched = core.latched().map(str::to_string);
    assert!(latched.as_deref().unwrap().contains("operator"));
    // Plans are refused while stopped.
    let out = core.on_message(msg(client_message::Kind::Plan(plan(2, 2, 10, 0.0))), at(3));
    assert_eq!(refusals(&out)[0].rule, "stopped");

    // The next session starts stopped; a hold does not clear it.
    let mut core = BridgeCore::new(config(), &mut robot, latched, at(0)).unwrap();
    core.on_message(msg(client_message::Kind::Hold(proto::Hold {})), at(1));
    let out = core.tick(&mut robot, at(1));
    assert_eq!(mode(status(&out)), proto::Mode::Stopped);
    assert!(status(&out).hold_reason.contains("latched"));
    core.on_message(
        msg(client_message::Kind::ClearStop(proto::ClearStop {})),
        at(2),
    );
    assert_eq!(core.latched(), None);
    let out = core.tick(&mut robot, at(2));
    assert_eq!(mode(status(&out)), proto::Mode::Holding);
    let out = core.on_message(msg(client_message::Kind::Plan(plan(3, 1, 10, 0.0))), at(3));
    assert!(refusals(&out).is_empty());
}

#[test]
fn commands_stay_within_limits_and_the_speed_limit_whatever_the_plan() {
    let mut robot = FakeRobot::new();
    let cfg = CoreConfig {
        safety: SafetyConfig {
            policy: kubm::bridge::safety::ViolationPolicy::Clamp,
            max_step_from_measured: None,
            ..SafetyConfig::default()
        },
        ..config()
    };
    let mut core = BridgeCore::new(cfg, &mut robot, None, at(0)).unwrap();
    // Far outside the limits, and far too fast.
    let out = core.on_message(msg(client_message::Kind::Plan(plan(1, 1, 30, 0.5))), at(0));
    assert!(refusals(&out).is_empty(), "{out:?}");
    let mut last = vec![0.0, 0.0];
    for k in 1..60 {
        core.on_message(
            msg(client_message::Kind::Heartbeat(Default::default())),
            at(k),
        );
        let out = core.tick(&mut robot, at(k));
        let cmd = &status(&out).command;
        for (c, l) in cmd.iter().zip(&last) {
            assert!((-1.0..=1.0).contains(c), "tick {k}: {cmd:?}");
            assert!(
                (c - l).abs() <= 1.0 * DT + 1e-12,
                "tick {k}: {cmd:?} after {last:?}"
            );
        }
        last = cmd.clone();
    }
}

#[test]
fn the_client_leaving_holds_and_ends_the_session() {
    let mut robot = FakeRobot::new();
    let mut core = BridgeCore::new(config(), &mut robot, None, at(0)).unwrap();
    core.on_message(
        msg(client_message::Kind::Plan(plan(1, 1, 40, 0.001))),
        at(0),
    );
    core.tick(&mut robot, at(1));
    assert!(!core.is_over());
    core.client_gone();
    let out = core.tick(&mut robot, at(2));
    assert_eq!(cause(status(&out)), proto::HoldCause::ClientGone);
    assert!(core.is_over());
}

#[test]
fn a_client_that_says_hello_and_then_nothing_loses_the_session() {
    let mut robot = FakeRobot::new();
    let mut core = BridgeCore::new(config(), &mut robot, None, at(0)).unwrap();
    let mut over_at = None;
    for k in 1..100 {
        let out = core.tick(&mut robot, at(k));
        if core.is_over() {
            assert_eq!(cause(status(&out)), proto::HoldCause::ClientGone);
            over_at = Some(k);
            break;
        }
    }
    // Idle for more than 2 s at 50 ms a tick.
    assert_eq!(over_at, (1..).find(|&k| at(k).monotonic_secs > 2.0));
}

#[test]
fn a_robot_whose_task_is_over_takes_no_more_commands() {
    let mut robot = FakeRobot::new();
    robot.steps_left = 3;
    let mut core = BridgeCore::new(config(), &mut robot, None, at(0)).unwrap();
    core.on_message(
        msg(client_message::Kind::Plan(plan(1, 1, 40, 0.001))),
        at(0),
    );
    let mut causes = Vec::new();
    for k in 1..6 {
        core.on_message(
            msg(client_message::Kind::Heartbeat(Default::default())),
            at(k),
        );
        causes.push(cause(status(&core.tick(&mut robot, at(k)))));
    }
    assert_eq!(robot.acted.len(), 3);
    assert_eq!(causes[3], proto::HoldCause::TaskOver, "{causes:?}");
}

mod streaming {
    //! The streaming client's session without sockets: `StreamCore` fed the
    //! bridge's messages for the relocate sample's robot.

    use kubm::bridge::client::{BridgeError, SessionEnd, StreamConfig};
    use kubm::bridge::proto::{self, bridge_message, client_message};
    use kubm::bridge::safety::SafetyConfig;
    use kubm::bridge::server::{SimBridgeConfig, SimRobot, describe_sim, sim_limits};
    use kubm::bridge::streaming::{Next, StreamCore};
    use kubm::monitor::MonitorConfig;
    use kubm::plan::Planner;
    use kubm::sim::tasks::TaskKind;

    /// The simulated relocate robot as the bridge describes it.
    fn robot() -> proto::RobotDescription {
        let sim = SimRobot::new(&SimBridgeConfig::new(TaskKind::Relocate, ""));
        kubm::bridge::session::describe(&sim)
    }

    fn config(planner_joints: Vec<String>) -> StreamConfig {
        StreamConfig {
            endpoint: "http://unused".into(),
            token: "t".into(),
            joint_names: planner_joints,
            task: "relocate".into(),
            monitor: MonitorConfig::default(),
            safety: SafetyConfig::default(),
            heartbeat_secs: 0.1,
            silence_secs: 2.0,
            max_ticks: 3,
            tls: None,
            clear_stop: false,
            max_first_step: None,
            max_plan_steps: None,
            reset: None,
        }
    }

    /// The status and points of the simulated relocate robot at its start.
    fn step(mode: proto::Mode, tick: u64) -> (bridge_message::Kind, bridge_message::Kind) {
        let file = describe_sim(&SimBridgeConfig::new(TaskKind::Relocate, ""));
        let status = proto::Status {
            mode: mode as i32,
            position: file.initial_position.clone(),
            command: file.initial_position.clone(),
            goal: file.goal.clone(),
            tick,
            bridge_time_ns: tick as i64 * 50_000_000,
            hold_reason: if mode == proto::Mode::Stopped {
                "stopped by the client: earlier".into()
            } else {
                String::new()
            },
            ..Default::default()
        };
        let points = proto::TrackedPoints {
            x_px: file.points_px.iter().map(|p| p[0]).collect(),
            y_px: file.points_px.iter().map(|p| p[1]).collect(),
            visible: file.visible.clone(),
            ..Default::default()
        };
        (
            bridge_message::Kind::Status(status),
            bridge_message::Kind::Points(points),
        )
    }

    fn planner() -> (tempfile::TempDir, Planner) {
        let dir = tempfile::tempdir().unwrap();
        let model = kubm::model::load_model(&crate::common::tiny_model(dir.path())).unwrap();
        let planner = Planner::from_model(&model).unwrap();
        (dir, planner)
    }

    #[test]
    fn plans_from_the_first_measured_state_then_holds_at_the_tick_budget() {
        let (_dir, planner) = planner();
        let names: Vec<String> = sim_limits().iter().map(|l| l.name.clone()).collect();
        let cfg = config(names.clone());
        let mut core = StreamCore::new(&planner, &cfg, &robot()).unwrap();
        let mut events = 0;
        let mut observe = |_: kubm::bridge::client::StreamEvent<'_>| events += 1;
        let (status, points) = step(proto::Mode::Idle, 1);
        assert_eq!(
            core.on_message(status, 0.0, &mut observe).unwrap(),
            Next::Continue(Vec::new())
        );
        // The first points after a status: the first plan goes out, checked.
        let Next::Continue(sent) = core.on_message(points, 0.01, &mut observe).unwrap() else {
            panic!("the first step ends nothing");
        };
        let [
            proto::ClientMessage {
                kind: Some(client_message::Kind::Plan(plan)),
            },
        ] = sent.as_slice()
        else {
            panic!("one plan: {sent:?}");
        };
        assert_eq!((plan.plan_id, plan.sequence), (0, 1));
        assert_eq!(plan.positions.len(), plan.steps as usize * names.len());
        // At the tick budget the session asks to hold and confirm.
        let (status, points) = step(proto::Mode::Executing, 3);
        core.on_message(status, 0.1, &mut observe).unwrap();
        let next = core.on_message(points, 0.11, &mut observe).unwrap();
        assert!(matches!(next, Next::HoldAndConfirm(_)), "{next:?}");
        assert!(events >= 3);
        let report = core.finish(SessionEnd::MaxTicks { confirmed: true });
        assert_eq!(report.episode.len(), 2);
        assert_eq!(report.plans_sent.len(), 1);
        // Ramping or executing plan 0 was seen 0.09 s after it was sent.
        assert_eq!(report.plan_latency_secs.len(), 1);
    }

    /// The first plan of `core` after a status whose commands are the
    /// measured joints plus `offset` on every joint.
    fn first_plan(core: &mut StreamCore, offset: f64) -> Result<Next, BridgeError> {
        let (mut status, points) = step(proto::Mode::Idle, 1);
        if let bridge_message::Kind::Status(s) = &mut status {
            s.command.iter_mut().for_each(|c| *c += offset);
        }
        core.on_message(status, 0.0, &mut |_| {})?;
        core.on_message(points, 0.01, &mut |_| {})
    }

    #[test]
    fn position_targets_are_checked_against_the_last_command() {
        let (_dir, planner) = planner();
        let names: Vec<String> = sim_limits().iter().map(|l| l.name.clone()).collect();
        let cfg = config(names.clone());
        let joint_robot = robot();
        let mut target_robot = robot();
        target_robot.command_space = proto::CommandSpace::PositionTarget as i32;
        // Commands 0.05 from the joints: both spaces plan, the whole plan
        // (its row 0 is the command for the current step).
        let mut lengths = Vec::new();
        for r in [&joint_robot, &target_robot] {
            let mut core = StreamCore::new(&planner, &cfg, r).unwrap();
            let Next::Continue(sent) = first_plan(&mut core, 0.05).unwrap() else {
                panic!("a plan goes out");
            };
            let Some(client_message::Kind::Plan(p)) = &sent[0].kind else {
                panic!("{sent:?}");
            };
            lengths.push(p.steps);
        }
        assert_eq!(lengths[0], lengths[1], "{lengths:?}");
        // Commands 0.3 from the joints: the joint-position robot's first step
        // is checked against the joints and passes; the position-target
        // robot's against the last command, and is refused.
        let mut core = StreamCore::new(&planner, &cfg, &joint_robot).unwrap();
        assert!(matches!(first_plan(&mut core, 0.3), Ok(Next::Continue(_))));
        let mut core = StreamCore::new(&planner, &cfg, &target_robot).unwrap();
        let err = first_plan(&mut core, 0.3).unwrap_err();
        assert!(err.to_string().contains("first_step"), "{err}");
    }

    fn names_again() -> Vec<String> {
        sim_limits().iter().map(|l| l.name.clone()).collect()
    }

    #[test]
    fn the_robots_first_step_and_plan_limits_bound_the_flags() {
        let (_dir, planner) = planner();
        let names: Vec<String> = sim_limits().iter().map(|l| l.name.clone()).collect();
        let mut r = robot();
        r.command_space = proto::CommandSpace::PositionTarget as i32;
        r.max_first_step = 0.1;
        r.max_plan_steps = 20;
        // The robot's values replace the client's defaults.
        let cfg = config(names.clone());
        let mut core = StreamCore::new(&planner, &cfg, &r).unwrap();
        let Next::Continue(sent) = first_plan(&mut core, 0.0).unwrap() else {
            panic!("a plan goes out");
        };
        let Some(client_message::Kind::Plan(p)) = &sent[0].kind else {
            panic!("{sent:?}");
        };
        assert_eq!(p.steps, 20, "the robot's longest plan");
        let mut core = StreamCore::new(&planner, &cfg, &r).unwrap();
        let err = first_plan(&mut core, 0.15).unwrap_err();
        assert!(
            err.to_string().contains("first_step"),
            "0.15 > the robot's 0.1: {err}"
        );
        // Flags may tighten them, not loosen them.
        let mut cfg = config(names);
        cfg.max_first_step = Some(0.5);
        let err = StreamCore::new(&planner, &cfg, &r).err().unwrap();
        assert!(
            err.to_string().contains("the robot allows at most 0.1"),
            "{err}"
        );
        cfg.max_first_step = None;
        cfg.max_plan_steps = Some(50);
        let err = StreamCore::new(&planner, &cfg, &r).err().unwrap();
        assert!(err.to_string().contains("takes at most 20"), "{err}");
        // A robot's first-step limit that compares as nothing is refused.
        for bad in [f64::NAN, -0.1, f64::INFINITY] {
            let mut r = r.clone();
            r.max_first_step = bad;
            let err = StreamCore::new(&planner, &config(names_again()), &r)
                .err()
                .unwrap();
            assert!(err.to_string().contains("max_first_step"), "{bad}: {err}");
        }
        cfg.max_plan_steps = Some(10);
        let mut core = StreamCore::new(&planner, &cfg, &r).unwrap();
        let Next::Continue(sent) = first_plan(&mut core, 0.0).unwrap() else {
            panic!("a plan goes out");
        };
        let Some(client_message::Kind::Plan(p)) = &sent[0].kind else {
            panic!("{sent:?}");
        };
        assert_eq!(p.steps, 10);
    }

    #[test]
    fn refuses_another_robot_a_latched_stop_and_malformed_statuses() {
        let (_dir, planner) = planner();
        let names: Vec<String> = sim_limits().iter().map(|l| l.name.clone()).collect();
        let mut wrong = names.clone();
        wrong.swap(0, 1);
        let cfg = config(wrong);
        assert!(matches!(
            StreamCore::new(&planner, &cfg, &robot()),
            Err(BridgeError::Protocol(_))
        ));

        let cfg = config(names);
        let mut core = StreamCore::new(&planner, &cfg, &robot()).unwrap();
        let (status, points) = step(proto::Mode::Stopped, 1);
        core.on_message(status, 0.0, &mut |_| {}).unwrap();
        let err = core.on_message(points, 0.0, &mut |_| {}).unwrap_err();
        assert!(matches!(err, BridgeError::Stopped(_)), "{err}");

        let mut core = StreamCore::new(&planner, &cfg, &robot()).unwrap();
        let (mut status, points) = step(proto::Mode::Idle, 1);
        if let bridge_message::Kind::Status(s) = &mut status {
            s.position.pop();
        }
        core.on_message(status, 0.0, &mut |_| {}).unwrap();
        let err = core.on_message(points, 0.0, &mut |_| {}).unwrap_err();
        assert!(err.to_string().contains("positions"), "{err}");
    }

    #[test]
    fn a_first_plan_that_fails_the_local_check_is_not_sent() {
        let (_dir, planner) = planner();
        let names: Vec<String> = sim_limits().iter().map(|l| l.name.clone()).collect();
        let cfg = config(names);
        let mut core = StreamCore::new(&planner, &cfg, &robot()).unwrap();
        let (status, points) = step(proto::Mode::Idle, 1);
        core.on_message(status, 0.0, &mut |_| {}).unwrap();
        // The status arrived a second ago: too old to plan from.
        let err = core.on_message(points, 1.0, &mut |_| {}).unwrap_err();
        assert!(matches!(err, BridgeError::Unsafe(_)), "{err}");
    }
}

mod record {
    //! Recording demonstrations without sockets: `RecordCore` fed what a
    //! bridge that resets and drives itself sends.

    use kubm::bridge::client::BridgeError;
    use kubm::bridge::proto::{self, bridge_message, client_message};
    use kubm::bridge::record::{RecordConfig, RecordCore, RecordNext};
    use kubm::recording::{EventKind, Split};

    fn robot(can_reset: bool) -> proto::RobotDescription {
        proto::RobotDescription {
            protocol_version: 1,
            robot: "two-joint test robot".into(),
            joints: ["a", "b"]
                .iter()
                .map(|n| proto::JointLimits {
                    name: n.to_string(),
                    position_min: -1.0,
                    position_max: 1.0,
                    velocity_max: 1.0,
                    acceleration_max: 10.0,
                    jerk_max: 100.0,
                })
                .collect(),
            control_rate_hz: 100.0,
            command_space: proto::CommandSpace::PositionTarget as i32,
            camera: Some(proto::CameraInfo {
                width_px: 8,
                height_px: 8,
                fx_px: 8.0,
                fy_px: 8.0,
                cx_px: 4.0,
                cy_px: 4.0,
            }),
            task: "test-task".into(),
            episode_steps: 3,
            can_reset,
            has_expert: can_reset,
            success_ticks: Some(1),
            ..Default::default()
        }
    }

    fn config(episodes: usize) -> RecordConfig {
        RecordConfig {
            endpoint: "http://unused".into(),
            token: "t".into(),
            tls: None,
            episodes,
            seed: 10,
            test_fraction: 0.5,
            perturbations: vec![proto::Perturbation {
                kind: proto::perturbation::Kind::Object as i32,
                tick: 2,
                duration_ticks: 0,
            }],
            task: None,
            heartbeat_secs: 0.1,
            silence_secs: 1.0,
            max_ticks: 100,
        }
    }

    fn status(
        episode: u64,
        seed: u64,
        tick: u64,
        success: bool,
        over: bool,
    ) -> bridge_message::Kind {
        bridge_message::Kind::Status(proto::Status {
            mode: if over {
                proto::Mode::Holding
            } else {
                proto::Mode::Executing
            } as i32,
            hold_cause: if over {
                proto::HoldCause::TaskOver
            } else {
                proto::HoldCause::Unspecified
            } as i32,
            position: vec![0.1 * tick as f64, 0.0],
            // Position targets: not the joints.
            command: vec![0.1 * tick as f64 + 0.5, 0.0],
            goal: vec![1.0, 2.0],
            task_success: success,
            tick,
            seed,
            episode,
            expert: true,
            bridge_time_ns: tick as i64 * 10_000_000,
            ..Default::default()
        })
    }

    fn points() -> bridge_message::Kind {
        bridge_message::Kind::Points(proto::TrackedPoints {
            x_px: vec![1.0, 2.0],
            y_px: vec![3.0, 4.0],
            visible: vec![true, false],
            ..Default::default()
        })
    }

    fn frame(tick: u64) -> bridge_message::Kind {
        bridge_message::Kind::Frame(proto::Frame {
            tick,
            format: "png".into(),
            data: vec![tick as u8],
        })
    }

    /// One episode of three ticks: success on ticks 2 and 3 (more than the
    /// criterion's 1), the object moved before tick 2's status.
    fn episode(core: &mut RecordCore, n: u64, seed: u64) -> Vec<RecordNext> {
        let mut out = Vec::new();
        let mut seen = |_: usize, _: &kubm::recording::Episode| {};
        for tick in 1..=3 {
            if tick == 2 {
                let moved = proto::Event {
                    tick,
                    kind: Some(proto::event::Kind::ObjectMoved(proto::ObjectMoved {
                        dx_m: 0.1,
                        dy_m: 0.0,
                        dz_m: 0.0,
                        dtheta_rad: 0.0,
                    })),
                };
                core.on_message(bridge_message::Kind::Event(moved), &mut seen)
                    .unwrap();
            }
            out.push(
                core.on_message(status(n, seed, tick, tick >= 2, false), &mut seen)
                    .unwrap(),
            );
            out.push(core.on_message(points(), &mut seen).unwrap());
            out.push(core.on_message(frame(tick), &mut seen).unwrap());
        }
        out.push(
            core.on_message(status(n, seed, 4, false, true), &mut seen)
                .unwrap(),
        );
        out
    }

    #[test]
    fn records_episodes_the_bridge_drives_with_frames_events_and_its_criterion() {
        let cfg = config(2);
        let (mut core, first) = RecordCore::new(&cfg, robot(true)).unwrap();
        let Some(client_message::Kind::Reset(r)) = &first[0].kind else {
            panic!("starts with a reset: {first:?}");
        };
        assert_eq!((r.seed, r.expert, r.perturbations.len()), (10, true, 1));
        // The scene before the reset is not recorded.
        let mut seen = |_: usize, _: &kubm::recording::Episode| {};
        core.on_message(status(0, 0, 57, false, false), &mut seen)
            .unwrap();
        core.on_message(points(), &mut seen).unwrap();
        let first_episode = episode(&mut core, 1, 10);
        let Some(RecordNext::Continue(next)) = first_episode.last() else {
            panic!("{first_episode:?}");
        };
        let Some(client_message::Kind::Reset(r)) = &next[0].kind else {
            panic!("the next reset: {next:?}");
        };
        assert_eq!(r.seed, 11);
        assert_eq!(episode(&mut core, 2, 11).last(), Some(&RecordNext::Done));
        let eps = core.finish();
        assert_eq!(eps.len(), 2);
        for (i, ep) in eps.iter().enumerate() {
            assert_eq!(ep.len(), 3, "the hold after the episode is not a step");
            assert_eq!(ep.meta.seed, 10 + i as u64);
            assert_eq!(ep.meta.task, "test-task");
            assert!(ep.meta.success, "2 successful ticks > 1");
            assert_eq!(ep.meta.goal, Some(vec![1.0, 2.0]));
            assert_eq!(ep.frames.len(), 3);
            assert_eq!(ep.frames[2].data, vec![3]);
            assert_eq!(ep.tracks.as_ref().unwrap().visible_at(0), [true, false]);
            assert_eq!(ep.a.row(0), [0.6, 0.0], "the commands, not the joints");
            assert_eq!(ep.q.row(0), [0.1, 0.0]);
            assert_eq!(ep.meta.events.len(), 1);
            assert_eq!(ep.meta.events[0].step, 1, "before tick 2's status: step 1");
            assert!(
                matches!(ep.meta.events[0].kind, EventKind::ObjectMoved { dx_m, .. } if dx_m == 0.1)
            );
        }
        assert_eq!(eps[0].meta.split, Split::Train);
        assert_eq!(eps[1].meta.split, Split::Test);
    }

    #[test]
    fn a_bridge_that_cannot_reset_or_reports_another_scene_is_an_error() {
        let cfg = config(1);
        let err = RecordCore::new(&cfg, robot(false)).err().unwrap();
        assert!(
            err.to_string().contains("cannot record demonstrations"),
            "{err}"
        );
        let (mut core, _) = RecordCore::new(&cfg, robot(true)).unwrap();
        let err = core
            .on_message(status(1, 99, 1, false, false), &mut |_, _| {})
            .unwrap_err();
        assert!(matches!(err, BridgeError::Protocol(_)), "{err}");
        assert!(err.to_string().contains("seed 99"), "{err}");
        let (mut core, _) = RecordCore::new(&cfg, robot(true)).unwrap();
        let mut held = status(1, 10, 1, false, true);
        if let bridge_message::Kind::Status(s) = &mut held {
            s.hold_cause = proto::HoldCause::Watchdog as i32;
            s.hold_reason = "watchdog: nothing for 0.31 s".into();
        }
        let err = core.on_message(held, &mut |_, _| {}).unwrap_err();
        assert!(
            err.to_string()
                .contains("held during a demonstration: watchdog"),
            "{err}"
        );
        let (mut core, _) = RecordCore::new(&cfg, robot(true)).unwrap();
        let refusal = bridge_message::Kind::Refusal(proto::Refusal {
            rule: "reset".into(),
            reason: "the door task has no goal to move".into(),
            ..Default::default()
        });
        let err = core.on_message(refusal, &mut |_, _| {}).unwrap_err();
        assert!(err.to_string().contains("no goal to move"), "{err}");
    }
}
