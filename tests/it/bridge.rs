//! The hardware bridge. The safety rules plans pass before they reach a
//! robot: every rule refuses with its name and the step and joint, and the
//! clamp policy reports every change it makes and leaves a plan inside every
//! limit. The protocol on loopback, the same checks against every bridge (the
//! reference one around the simulator, the Python bridge in its dry run, and
//! the MuJoCo Adroit bridge, whose commands are position targets): hellos,
//! refused plans, the watchdog, the stop latch, expiry, a lost segment. `kubm bridge stream` end to end against each (recorded to MCAP
//! and logged live to Rerun), over TLS, and through a link that delays or
//! stalls.

use crate::common;

use kubm::bridge::safety::*;

fn limits() -> Vec<JointLimits> {
    ["base_x", "finger"]
        .iter()
        .map(|n| JointLimits {
            name: n.to_string(),
            position_min: -1.0,
            position_max: 1.0,
            velocity_max: 2.0,
            acceleration_max: 20.0,
            jerk_max: 1000.0,
        })
        .collect()
}

/// A smooth plan: joint 0 eases from 0 to `to`, joint 1 stays at 0.
fn smooth(steps: usize, to: f64) -> Vec<f64> {
    (0..steps)
        .flat_map(|t| {
            let s = t as f64 / (steps - 1) as f64;
            [to * (3.0 * s * s - 2.0 * s * s * s), 0.0]
        })
        .collect()
}

fn input(p: &[f64]) -> PlanInput<'_> {
    PlanInput {
        positions: p,
        dt_secs: 0.05,
        valid_until_ns: None,
        now_ns: 0,
        measured: Some((&[0.0, 0.0], 0.01)),
    }
}

#[test]
fn a_plan_inside_every_limit_passes_unchanged() {
    let p = smooth(40, 0.5);
    let c = check_plan(&limits(), &SafetyConfig::default(), &input(&p)).unwrap();
    assert_eq!(c.positions, p);
    assert!(c.clamps.is_empty());
}

#[test]
fn each_rule_refuses_with_its_reason() {
    let cfg = SafetyConfig::default();
    let l = limits();
    let refused = |p: &[f64], f: &dyn Fn(&mut PlanInput)| {
        let mut i = input(p);
        f(&mut i);
        check_plan(&l, &cfg, &i).unwrap_err()
    };
    let mut p = smooth(20, 0.5);
    p[7] = f64::NAN;
    let e = refused(&p, &|_| {});
    assert_eq!(e.rule, Rule::Finite);
    assert!(e.reason.contains("step 3 joint finger"), "{e}");

    let p = smooth(40, 1.5);
    let e = refused(&p, &|_| {});
    assert_eq!(e.rule, Rule::Position, "{e}");
    assert!(e.to_string().contains("plan refused (position)"), "{e}");

    // 0.5 in 5 steps of 50 ms: speeds up to 3 units/s.
    let e = refused(&smooth(6, 0.5), &|_| {});
    assert_eq!(e.rule, Rule::Velocity, "{e}");

    // A sudden change of direction within the speed limit.
    let mut p = vec![0.0; 2 * 10];
    for t in 0..10 {
        p[2 * t] = if t < 5 {
            0.09 * t as f64
        } else {
            0.36 - 0.09 * (t - 4) as f64
        };
    }
    let e = refused(&p, &|_| {});
    assert_eq!(e.rule, Rule::Acceleration, "{e}");

    let e = refused(&smooth(40, 0.5), &|i| {
        i.measured = Some((&[0.5, 0.0], 0.01))
    });
    assert_eq!(e.rule, Rule::FirstStep, "{e}");
    assert!(e.reason.contains("joint base_x"), "{e}");

    let e = refused(&smooth(40, 0.5), &|i| i.measured = Some((&[0.0, 0.0], 1.5)));
    assert_eq!(e.rule, Rule::StaleState, "{e}");
    let e = refused(&smooth(40, 0.5), &|i| i.measured = None);
    assert_eq!(e.rule, Rule::StaleState, "{e}");

    let e = refused(&smooth(40, 0.5), &|i| {
        i.valid_until_ns = Some(1_000);
        i.now_ns = 2_000_000;
    });
    assert_eq!(e.rule, Rule::Expired, "{e}");

    let e = refused(&[0.0, 0.0, 0.1], &|_| {});
    assert_eq!(e.rule, Rule::Shape, "{e}");
    let e = refused(&smooth(10, 0.1), &|i| i.dt_secs = 0.0);
    assert_eq!(e.rule, Rule::Shape, "{e}");
}

#[test]
fn jerk_is_refused_even_when_clamping() {
    let mut l = limits();
    // The smooth plan's jerk is about 0.81 units/s^3.
    l[0].jerk_max = 0.5;
    let cfg = SafetyConfig {
        policy: ViolationPolicy::Clamp,
        ..SafetyConfig::default()
    };
    let e = check_plan(&l, &cfg, &input(&smooth(40, 0.5))).unwrap_err();
    assert_eq!(e.rule, Rule::Jerk, "{e}");
}

#[test]
fn clamping_reports_every_change_and_ends_inside_the_limits() {
    let cfg = SafetyConfig {
        policy: ViolationPolicy::Clamp,
        ..SafetyConfig::default()
    };
    let mut l = limits();
    l[0].jerk_max = f64::INFINITY;
    // Too far and too fast: 1.5 in 10 steps.
    let p = smooth(10, 1.5);
    let c = check_plan(&l, &cfg, &input(&p)).unwrap();
    assert!(!c.clamps.is_empty());
    assert!(c.clamps.iter().any(|c| c.rule == Rule::Position));
    assert!(c.clamps.iter().any(|c| c.rule == Rule::Velocity));
    // Every clamp names a step and joint whose value really changed.
    for cl in &c.clamps {
        assert_eq!(cl.joint, "base_x");
        assert_ne!(cl.requested, cl.applied);
    }
    // The result keeps every limit: checking it again with Refuse passes.
    let again = check_plan(&l, &SafetyConfig::default(), &input(&c.positions)).unwrap();
    assert!(again.clamps.is_empty());
    for t in 1..10 {
        let v = (c.positions[2 * t] - c.positions[2 * (t - 1)]) / 0.05;
        assert!(v.abs() <= 2.0 + 1e-9, "step {t}: speed {v}");
    }
}

/// Whatever plan comes in, the checker never panics, and a plan it passes
/// (refuse or clamp policy) keeps every limit it checks: positions, speed,
/// acceleration and jerk along the plan, and the first step from the
/// measured joints. 20 000 random plans: smooth ones near the limits, noisy
/// ones, odd shapes, non-finite values and odd time steps.
#[test]
fn no_plan_that_passes_breaks_a_limit() {
    let lim = limits();
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let (mut passed, mut clamped) = (0, 0);
    for k in 0..20_000 {
        let steps = 1 + (next() * 30.0) as usize;
        let amp = next() * 1.5;
        let noise = if k % 3 == 0 { next() * 0.2 } else { 0.0 };
        let mut p: Vec<f64> = (0..steps * 2)
            .map(|i| amp * ((i / 2) as f64 * 0.2).sin() * 0.3 + noise * (next() - 0.5))
            .collect();
        if k % 97 == 0 {
            p.push(0.0); // not whole rows
        }
        if k % 89 == 0 {
            p[0] = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY][k % 3];
        }
        let dt_secs = match k % 50 {
            0 => 0.0,
            1 => -0.05,
            2 => f64::NAN,
            _ => 0.01 + next() * 0.1,
        };
        let measured = [next() * 0.4 - 0.2, next() * 0.4 - 0.2];
        let cfg = SafetyConfig {
            policy: if k % 2 == 0 {
                ViolationPolicy::Refuse
            } else {
                ViolationPolicy::Clamp
            },
            ..SafetyConfig::default()
        };
        let plan = PlanInput {
            positions: &p,
            dt_secs,
            valid_until_ns: None,
            now_ns: 0,
            measured: Some((&measured, 0.0)),
        };
        let Ok(checked) = check_plan(&lim, &cfg, &plan) else {
            continue;
        };
        passed += 1;
        clamped += usize::from(!checked.clamps.is_empty());
        let x = &checked.positions;
        assert_eq!(x.len(), steps * 2);
        let tol = 1.0 + 1e-6;
        for (j, l) in lim.iter().enumerate() {
            let at = |t: usize| x[t * 2 + j];
            assert!(
                (at(0) - measured[j]).abs() <= 0.2 + 1e-12,
                "plan {k}: first step"
            );
            let mut v_prev = None;
            for t in 0..steps {
                assert!(at(t).is_finite() && at(t) >= l.position_min && at(t) <= l.position_max);
                if t > 0 {
                    let v = (at(t) - at(t - 1)) / dt_secs;
                    assert!(
                        v.abs() <= l.velocity_max * tol,
                        "plan {k} step {t}: speed {v}"
                    );
                    if let Some(vp) = v_prev {
                        let a: f64 = (v - vp) / dt_secs;
                        assert!(
                            a.abs() <= l.acceleration_max * tol,
                            "plan {k} step {t}: acc {a}"
                        );
                    }
                    v_prev = Some(v);
                }
                if t >= 3 {
                    let jerk =
                        (at(t) - 3.0 * at(t - 1) + 3.0 * at(t - 2) - at(t - 3)) / dt_secs.powi(3);
                    assert!(
                        jerk.abs() <= l.jerk_max * tol,
                        "plan {k} step {t}: jerk {jerk}"
                    );
                }
            }
        }
    }
    // Both outcomes were exercised.
    assert!(passed > 1000 && passed < 19_000, "{passed} passed");
    assert!(clamped > 100, "{clamped} clamped");
}

// ---- The protocol on loopback: the reference bridge in-process, raw clients.

use kubm::bridge::proto::{self, bridge_message, client_message};
use kubm::bridge::server::SimBridgeConfig;
use kubm::sim::tasks::TaskKind;
use kubm::sim::world::JOINT_NAMES;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

async fn start_bridge(cfg: SimBridgeConfig) -> String {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(kubm::bridge::server::serve(
        listener,
        cfg,
        None,
        std::future::pending(),
    ));
    format!("http://{addr}")
}

/// A bridge process (`kubm bridge serve` or the Python example), killed when
/// dropped, also when a test fails.
struct BridgeProcess {
    child: std::process::Child,
    endpoint: String,
    _dir: Option<tempfile::TempDir>,
}

impl BridgeProcess {
    fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for BridgeProcess {
    fn drop(&mut self) {
        self.kill();
    }
}

/// The Python example bridge in its dry run of the simulated `task` robot.
fn python_bridge(task: TaskKind, extra: &[&str]) -> BridgeProcess {
    let dir = tempfile::tempdir().unwrap();
    let robot = dir.path().join("robot.json");
    let file = kubm::bridge::server::describe_sim(&SimBridgeConfig::new(task, ""));
    std::fs::write(&robot, serde_json::to_string(&file).unwrap()).unwrap();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/bridges/python/kubm_bridge.py");
    let mut cmd = std::process::Command::new("python3");
    cmd.args([script, "--dry-run", "--robot", common::s(&robot)])
        .args(["--listen", "127.0.0.1:0", "--token", "secret"])
        .args(extra);
    let (child, endpoint) = spawn_listening(cmd);
    BridgeProcess {
        child,
        endpoint,
        _dir: Some(dir),
    }
}

/// Starts a bridge process and reads the address from its first line
/// (`listening on ADDR ...`).
/// `kubm bridge record` of `episodes` episodes from seed `seed` into `out`
/// (token `secret`), checked to have written them; its output.
pub fn record(
    endpoint: &str,
    episodes: u32,
    seed: u64,
    out: &std::path::Path,
    extra: &[&str],
) -> String {
    let (episodes, seed) = (episodes.to_string(), seed.to_string());
    let mut args = vec![
        "bridge",
        "record",
        "--endpoint",
        endpoint,
        "--token",
        "secret",
        "--episodes",
        &episodes,
        "--seed",
        &seed,
        "--out",
        common::s(out),
    ];
    args.extend_from_slice(extra);
    let printed = common::ok(&args);
    assert!(
        printed.contains(&format!("wrote {episodes} episodes")),
        "{printed}"
    );
    printed
}

pub fn spawn_listening(mut cmd: std::process::Command) -> (std::process::Child, String) {
    use std::io::BufRead;
    let mut child = cmd
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let Some(addr) = line
        .strip_prefix("listening on ")
        .and_then(|l| l.split_whitespace().next())
    else {
        let _ = child.kill();
        let mut err = String::new();
        let _ = std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut err);
        panic!("no address in {line:?}: {err}");
    };
    (child, format!("http://{addr}"))
}

fn hello(token: &str, joints: Vec<String>) -> proto::ClientMessage {
    proto::ClientMessage {
        kind: Some(client_message::Kind::Hello(proto::Hello {
            protocol_version: kubm::bridge::PROTOCOL_VERSION,
            token: token.into(),
            joint_names: joints,
            plan_rate_hz: 0.0,
            heartbeat_period_secs: 0.1,
            client: "test".into(),
        })),
    }
}

fn joints() -> Vec<String> {
    JOINT_NAMES.iter().map(|s| s.to_string()).collect()
}

async fn open_session(
    endpoint: &str,
    first: proto::ClientMessage,
) -> (
    mpsc::Sender<proto::ClientMessage>,
    tonic::Streaming<proto::BridgeMessage>,
) {
    let mut client = proto::bridge_client::BridgeClient::connect(endpoint.to_string())
        .await
        .unwrap();
    let (tx, rx) = mpsc::channel(64);
    tx.send(first).await.unwrap();
    let inbound = client
        .session(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    (tx, inbound)
}

async fn next_kind(
    inbound: &mut tonic::Streaming<proto::BridgeMessage>,
) -> Option<bridge_message::Kind> {
    tokio::time::timeout(std::time::Duration::from_secs(3), inbound.message())
        .await
        .expect("the bridge answers within 3 s")
        .ok()
        .flatten()
        .and_then(|m| m.kind)
}

/// The next status (skipping tracked points), and refusals seen on the way.
async fn next_status(
    inbound: &mut tonic::Streaming<proto::BridgeMessage>,
    refusals: &mut Vec<proto::Refusal>,
) -> proto::Status {
    loop {
        match next_kind(inbound).await {
            Some(bridge_message::Kind::Status(s)) => return s,
            Some(bridge_message::Kind::Refusal(r)) => refusals.push(r),
            Some(_) => {}
            None => panic!("the session ended"),
        }
    }
}

/// A plan for the bridge under a protocol check (rows of its joints).
fn plan_of(b: &Target, plan_id: u64, sequence: u64, positions: Vec<f64>) -> proto::ClientMessage {
    let mut m = plan_msg(plan_id, sequence, positions);
    if let Some(client_message::Kind::Plan(p)) = &mut m.kind {
        p.steps = (p.positions.len() / b.names.len()) as u32;
    }
    m
}

fn plan_msg(plan_id: u64, sequence: u64, positions: Vec<f64>) -> proto::ClientMessage {
    proto::ClientMessage {
        kind: Some(client_message::Kind::Plan(proto::PlanSegment {
            plan_id,
            sequence,
            start: Some(proto::plan_segment::Start::StartOnReceipt(true)),
            dt_secs: 0.05,
            steps: (positions.len() / JOINT_NAMES.len()) as u32,
            positions,
            velocities: Vec::new(),
            valid_until_ns: 0,
            splice_index: 0,
        })),
    }
}

fn heartbeat(seq: u64) -> proto::ClientMessage {
    proto::ClientMessage {
        kind: Some(client_message::Kind::Heartbeat(proto::Heartbeat {
            sequence: seq,
            client_time_ns: 0,
        })),
    }
}

/// `steps` rows holding `q`.
fn hold_plan(q: &[f64], steps: usize) -> Vec<f64> {
    (0..steps).flat_map(|_| q.iter().copied()).collect()
}

/// A bridge under a protocol check: where it listens and its joints.
pub struct Target {
    pub endpoint: String,
    pub names: Vec<String>,
}

/// Runs the protocol check `$name(target)` as three tests: `$name::reference`
/// against the reference bridge in-process, `$name::python` against the
/// Python bridge's dry run (both with the simulated open-door robot), and
/// `$name::adroit` against the MuJoCo Adroit door bridge, whose commands are
/// position targets.
macro_rules! on_every_bridge {
    ($name:ident) => {
        mod $name {
            #[tokio::test]
            async fn reference() {
                let cfg = super::SimBridgeConfig::new(super::TaskKind::Open, "secret");
                let endpoint = super::start_bridge(cfg).await;
                super::$name(&super::Target {
                    endpoint,
                    names: super::joints(),
                })
                .await;
            }

            #[tokio::test]
            async fn python() {
                let py = super::python_bridge(super::TaskKind::Open, &[]);
                let target = super::Target {
                    endpoint: py.endpoint.clone(),
                    names: super::joints(),
                };
                super::$name(&target).await;
            }

            #[tokio::test]
            async fn adroit() {
                let Some(b) = crate::adroit::bridge("door", &["--episode-steps", "100000"]) else {
                    return;
                };
                let target = super::Target {
                    endpoint: b.endpoint.clone(),
                    names: b.joint_names.clone(),
                };
                super::$name(&target).await;
            }
        }
    };
}

on_every_bridge!(hellos_with_a_wrong_token_version_or_joint_order_are_refused_with_a_reason);

async fn hellos_with_a_wrong_token_version_or_joint_order_are_refused_with_a_reason(b: &Target) {
    let mut reversed = b.names.clone();
    reversed.reverse();
    let mut old = hello("secret", b.names.clone());
    if let Some(client_message::Kind::Hello(h)) = &mut old.kind {
        h.protocol_version = 0;
    }
    for (msg, expect) in [
        (hello("guess", b.names.clone()), "wrong token"),
        (hello("secret", reversed), "joint order"),
        (old, "protocol version 0"),
    ] {
        let (_tx, mut inbound) = open_session(&b.endpoint, msg).await;
        match next_kind(&mut inbound).await {
            Some(bridge_message::Kind::Refusal(r)) => {
                assert_eq!(r.rule, "hello");
                assert!(r.reason.contains(expect), "{}", r.reason);
            }
            other => panic!("expected a refusal, got {other:?}"),
        }
        assert!(next_kind(&mut inbound).await.is_none(), "the session ends");
    }
}

on_every_bridge!(nan_out_of_limit_and_out_of_order_plans_are_refused_and_nothing_moves);

async fn nan_out_of_limit_and_out_of_order_plans_are_refused_and_nothing_moves(b: &Target) {
    let (tx, mut inbound) = open_session(&b.endpoint, hello("secret", b.names.clone())).await;
    let Some(bridge_message::Kind::Robot(robot)) = next_kind(&mut inbound).await else {
        panic!("no robot description");
    };
    assert_eq!(robot.joints.len(), b.names.len());
    let mut refusals = Vec::new();
    let s = next_status(&mut inbound, &mut refusals).await;
    let q0 = s.command.clone();
    let held = s.command.clone();
    // NaN.
    let mut p = hold_plan(&q0, 10);
    p[13] = f64::NAN;
    tx.send(plan_of(b, 1, 1, p)).await.unwrap();
    // Beyond a position limit.
    let mut p = hold_plan(&q0, 10);
    for t in 5..10 {
        p[t * b.names.len()] = robot.joints[0].position_max + 1.0;
    }
    tx.send(plan_of(b, 2, 2, p)).await.unwrap();
    // Too fast for the speed limit: one step of 50 ms at 1.5 times the
    // limit, on a joint with room for it inside its position limits.
    let mut p = hold_plan(&q0, 10);
    let (k, jump) = robot
        .joints
        .iter()
        .enumerate()
        .map(|(k, j)| (k, 1.5 * j.velocity_max * 0.05, j.position_max - q0[k]))
        .find(|&(_, jump, room)| jump < room)
        .map(|(k, jump, _)| (k, jump))
        .expect("a joint with room to move");
    for t in 5..10 {
        p[t * b.names.len() + k] += jump;
    }
    tx.send(plan_of(b, 3, 3, p)).await.unwrap();
    // Out of order.
    tx.send(plan_of(b, 4, 2, hold_plan(&q0, 10))).await.unwrap();
    for _ in 0..6 {
        tx.send(heartbeat(1)).await.unwrap();
        let s = next_status(&mut inbound, &mut refusals).await;
        // Nothing was executed: the command stays the hold position.
        assert_ne!(s.mode, proto::Mode::Executing as i32);
        assert_eq!(s.command, held, "the command changed");
    }
    // Refusals made in one control tick may come in any order.
    refusals.sort_by_key(|r| r.plan_id);
    let rules: Vec<&str> = refusals.iter().map(|r| r.rule.as_str()).collect();
    assert_eq!(
        rules,
        ["finite", "position", "velocity", "sequence"],
        "{refusals:?}"
    );
    let j = b.names.len();
    let at = format!("step {} joint {}", 13 / j, b.names[13 % j]);
    assert!(refusals[0].reason.contains(&at), "{}", refusals[0].reason);
}

on_every_bridge!(the_watchdog_holds_when_the_client_goes_quiet_and_stop_latches);

async fn the_watchdog_holds_when_the_client_goes_quiet_and_stop_latches(b: &Target) {
    let (tx, mut inbound) = open_session(&b.endpoint, hello("secret", b.names.clone())).await;
    let _ = next_kind(&mut inbound).await;
    let mut refusals = Vec::new();
    let s = next_status(&mut inbound, &mut refusals).await;
    // A slow plan: the base moves 0.1 over 2 s.
    let q0 = s.command.clone();
    let p: Vec<f64> = (0..40)
        .flat_map(|t| {
            let mut q = q0.clone();
            q[0] += 0.1 * t as f64 / 39.0;
            q
        })
        .collect();
    tx.send(plan_of(b, 1, 1, p)).await.unwrap();
    let mut executing = false;
    let mut held = None;
    // No heartbeats from here: within 0.3 s and some slack it holds.
    let until = std::time::Instant::now() + std::time::Duration::from_secs(2);
    while std::time::Instant::now() < until {
        let s = next_status(&mut inbound, &mut refusals).await;
        executing |=
            s.mode == proto::Mode::Executing as i32 || s.mode == proto::Mode::Ramping as i32;
        if s.mode == proto::Mode::Holding as i32 {
            held = Some(s);
            break;
        }
    }
    assert!(executing, "the plan ran");
    let held = held.expect("the watchdog held");
    assert!(
        held.hold_reason.contains("watchdog"),
        "{}",
        held.hold_reason
    );
    // Stop latches: a plan is refused until the stop is cleared.
    let stop = proto::ClientMessage {
        kind: Some(client_message::Kind::Stop(proto::Stop {
            reason: "test".into(),
        })),
    };
    tx.send(stop).await.unwrap();
    let s = status_in_mode(&mut inbound, &mut refusals, proto::Mode::Stopped).await;
    assert!(s.estop);
    tx.send(plan_of(b, 2, 2, hold_plan(&s.command, 10)))
        .await
        .unwrap();
    let s = next_status(&mut inbound, &mut refusals).await;
    let s = if refusals.is_empty() {
        next_status(&mut inbound, &mut refusals).await
    } else {
        s
    };
    assert_eq!(s.mode, proto::Mode::Stopped as i32);
    assert_eq!(refusals.last().map(|r| r.rule.as_str()), Some("stopped"));
    let clear = proto::ClientMessage {
        kind: Some(client_message::Kind::ClearStop(proto::ClearStop {})),
    };
    tx.send(clear).await.unwrap();
    status_in_mode(&mut inbound, &mut refusals, proto::Mode::Holding).await;
    // The client goes away: the session ends and the bridge takes a new one.
    drop(tx);
    drop(inbound);
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    let (_tx, mut again) = open_session(&b.endpoint, hello("secret", b.names.clone())).await;
    assert!(matches!(
        next_kind(&mut again).await,
        Some(bridge_message::Kind::Robot(_))
    ));
}

/// The first status in `mode` after a command that changes it (statuses
/// already on the way come first; up to 100 are read).
async fn status_in_mode(
    inbound: &mut tonic::Streaming<proto::BridgeMessage>,
    refusals: &mut Vec<proto::Refusal>,
    mode: proto::Mode,
) -> proto::Status {
    for _ in 0..100 {
        let s = next_status(inbound, refusals).await;
        if s.mode == mode as i32 {
            return s;
        }
    }
    panic!("no status in mode {mode:?} among the next 100");
}

on_every_bridge!(after_a_dropped_segment_a_plan_that_assumed_it_is_refused);

/// Plan 1 runs; plan 2 (sequence 2) is lost on the way; plan 3 continues
/// from where plan 2 would have taken the hand. The bridge refuses plan 3
/// (its first point is far from the measured joints) and plan 1 goes on.
async fn after_a_dropped_segment_a_plan_that_assumed_it_is_refused(b: &Target) {
    let (tx, mut inbound) = open_session(&b.endpoint, hello("secret", b.names.clone())).await;
    let _ = next_kind(&mut inbound).await;
    let mut refusals = Vec::new();
    let s = next_status(&mut inbound, &mut refusals).await;
    let q0 = s.command.clone();
    let yaw = |to: f64, steps: usize| -> Vec<f64> {
        (0..steps)
            .flat_map(|t| {
                let mut q = q0.clone();
                q[2] += to * t as f64 / (steps - 1) as f64;
                q
            })
            .collect()
    };
    tx.send(plan_of(b, 1, 1, yaw(0.1, 40))).await.unwrap();
    for _ in 0..4 {
        tx.send(heartbeat(1)).await.unwrap();
        next_status(&mut inbound, &mut refusals).await;
    }
    // Plan 2 would have turned the base by 0.35; plan 3 starts there.
    let from_plan_2: Vec<f64> = yaw(0.35, 20).split_off(19 * b.names.len());
    tx.send(plan_of(b, 3, 3, hold_plan(&from_plan_2, 10)))
        .await
        .unwrap();
    let mut still_plan_1 = 0;
    for _ in 0..4 {
        tx.send(heartbeat(2)).await.unwrap();
        let s = next_status(&mut inbound, &mut refusals).await;
        if s.executing_plan_id == 1 {
            still_plan_1 += 1;
        }
    }
    assert_eq!(refusals.len(), 1, "{refusals:?}");
    assert_eq!(
        (refusals[0].sequence, refusals[0].rule.as_str()),
        (3, "first_step")
    );
    assert!(
        refusals[0].reason.contains(&b.names[2]),
        "{}",
        refusals[0].reason
    );
    assert_eq!(still_plan_1, 4, "plan 1 kept running");
}

on_every_bridge!(a_plan_waits_for_its_start_time_and_a_past_one_is_refused);

fn start_at(mut m: proto::ClientMessage, t_ns: i64) -> proto::ClientMessage {
    if let Some(client_message::Kind::Plan(p)) = &mut m.kind {
        p.start = Some(proto::plan_segment::Start::StartTimeNs(t_ns));
    }
    m
}

async fn a_plan_waits_for_its_start_time_and_a_past_one_is_refused(b: &Target) {
    let (tx, mut inbound) = open_session(&b.endpoint, hello("secret", b.names.clone())).await;
    let _ = next_kind(&mut inbound).await;
    let mut refusals = Vec::new();
    let s = next_status(&mut inbound, &mut refusals).await;
    let q = s.command.clone();
    // Its 10 steps of 50 ms ended half a second ago.
    let past = start_at(
        plan_of(b, 1, 1, hold_plan(&q, 10)),
        s.bridge_time_ns - 1_000_000_000,
    );
    tx.send(past).await.unwrap();
    // Says 5 steps, carries 10.
    let mut wrong = plan_of(b, 2, 2, hold_plan(&q, 10));
    if let Some(client_message::Kind::Plan(p)) = &mut wrong.kind {
        p.steps = 5;
    }
    tx.send(wrong).await.unwrap();
    // Starts 0.6 s from now.
    let start = s.bridge_time_ns + 600_000_000;
    tx.send(start_at(plan_of(b, 3, 3, hold_plan(&q, 40)), start))
        .await
        .unwrap();
    let mut ran_at = None;
    let until = std::time::Instant::now() + std::time::Duration::from_secs(2);
    while std::time::Instant::now() < until {
        tx.send(heartbeat(1)).await.unwrap();
        let s = next_status(&mut inbound, &mut refusals).await;
        let running =
            s.mode == proto::Mode::Executing as i32 || s.mode == proto::Mode::Ramping as i32;
        if running && s.executing_plan_id == 3 {
            ran_at = Some(s.bridge_time_ns);
            break;
        }
        assert_ne!(s.mode, proto::Mode::Executing as i32, "nothing else runs");
    }
    let ran_at = ran_at.expect("plan 3 started");
    assert!(
        ran_at >= start,
        "started {} ms early",
        (start - ran_at) / 1_000_000
    );
    assert!(
        ran_at < start + 200_000_000,
        "started {} ms late",
        (ran_at - start) / 1_000_000
    );
    refusals.sort_by_key(|r| r.plan_id);
    let rules: Vec<(u64, &str)> = refusals
        .iter()
        .map(|r| (r.plan_id, r.rule.as_str()))
        .collect();
    assert_eq!(rules, [(1, "expired"), (2, "shape")], "{refusals:?}");
    assert!(
        refusals[0].reason.contains("steps late"),
        "{}",
        refusals[0].reason
    );
}

on_every_bridge!(a_stop_stays_latched_across_sessions_until_cleared);

async fn a_stop_stays_latched_across_sessions_until_cleared(b: &Target) {
    let stop = proto::ClientMessage {
        kind: Some(client_message::Kind::Stop(proto::Stop {
            reason: "operator".into(),
        })),
    };
    {
        let (tx, mut inbound) = open_session(&b.endpoint, hello("secret", b.names.clone())).await;
        let _ = next_kind(&mut inbound).await;
        tx.send(stop).await.unwrap();
        let mut refusals = Vec::new();
        let mut s = next_status(&mut inbound, &mut refusals).await;
        if s.mode != proto::Mode::Stopped as i32 {
            s = next_status(&mut inbound, &mut refusals).await;
        }
        assert_eq!(s.mode, proto::Mode::Stopped as i32);
    }
    // A new session (the first client went away) starts stopped.
    let (tx, mut inbound) = open_session(&b.endpoint, hello("secret", b.names.clone())).await;
    assert!(matches!(
        next_kind(&mut inbound).await,
        Some(bridge_message::Kind::Robot(_))
    ));
    let mut refusals = Vec::new();
    let s = next_status(&mut inbound, &mut refusals).await;
    assert_eq!(s.mode, proto::Mode::Stopped as i32);
    assert!(s.estop);
    assert!(
        s.hold_reason.contains("operator") && s.hold_reason.contains("latched"),
        "{}",
        s.hold_reason
    );
    tx.send(plan_of(b, 1, 1, hold_plan(&s.command, 10)))
        .await
        .unwrap();
    for _ in 0..2 {
        tx.send(heartbeat(1)).await.unwrap();
        let s = next_status(&mut inbound, &mut refusals).await;
        assert_eq!(s.mode, proto::Mode::Stopped as i32);
    }
    assert_eq!(
        refusals.iter().map(|r| r.rule.as_str()).collect::<Vec<_>>(),
        ["stopped"]
    );
    let clear = proto::ClientMessage {
        kind: Some(client_message::Kind::ClearStop(proto::ClearStop {})),
    };
    tx.send(clear).await.unwrap();
    tx.send(plan_of(b, 2, 2, hold_plan(&s.command, 10)))
        .await
        .unwrap();
    let mut ran = false;
    for _ in 0..4 {
        tx.send(heartbeat(2)).await.unwrap();
        let s = next_status(&mut inbound, &mut refusals).await;
        ran |= s.executing_plan_id == 2 && s.mode != proto::Mode::Stopped as i32;
    }
    assert!(ran, "after ClearStop the plan runs: {refusals:?}");
}

/// The expert's joint commands of a demonstration, sent as one plan to the
/// simulated robot of the same scene, do the task: the bridge ramps,
/// interpolates and checks without spoiling a good plan.
#[tokio::test]
async fn an_experts_joints_sent_as_one_plan_open_the_door() {
    let demo_cfg =
        kubm::eval::closed_loop::Scenario::Nominal.sim_config(TaskKind::Open, 1, 1000, 100);
    let demo = kubm::sim::generate_episode(&demo_cfg, 0).unwrap();
    assert!(demo.meta.success, "the expert opens the door");
    let mut cfg = SimBridgeConfig::new(TaskKind::Open, "secret");
    // Room for the ramp to the first point.
    cfg.steps = 130;
    let endpoint = start_bridge(cfg).await;
    let (tx, mut inbound) = open_session(&endpoint, hello("secret", joints())).await;
    let _ = next_kind(&mut inbound).await;
    let mut refusals = Vec::new();
    next_status(&mut inbound, &mut refusals).await;
    let positions: Vec<f64> = (0..demo.len())
        .flat_map(|t| demo.a.row(t).to_vec())
        .collect();
    tx.send(plan_msg(1, 1, positions)).await.unwrap();
    let mut done = None;
    for _ in 0..140 {
        tx.send(heartbeat(1)).await.unwrap();
        let s = next_status(&mut inbound, &mut refusals).await;
        if s.task_success || s.mode == proto::Mode::Holding as i32 {
            done = Some(s);
            break;
        }
    }
    assert!(refusals.is_empty(), "{refusals:?}");
    let s = done.expect("the plan ended");
    assert!(s.task_success, "the door is open: {}", s.hold_reason);
}

// ---- The two commands end to end, as processes.

fn serve(args: &[&str]) -> BridgeProcess {
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_kubm"));
    cmd.args([
        "bridge",
        "serve",
        "--listen",
        "127.0.0.1:0",
        "--token",
        "secret",
    ])
    .args(args);
    let (child, endpoint) = spawn_listening(cmd);
    BridgeProcess {
        child,
        endpoint,
        _dir: None,
    }
}

#[test]
fn stream_a_model_to_the_simulated_bridge_replan_and_record() {
    let dir = tempfile::tempdir().unwrap();
    let model = common::tiny_model(dir.path());
    let mut bridge = serve(&[
        "--sim",
        "relocate",
        "--scenario",
        "perturb",
        "--at",
        "15",
        "--steps",
        "60",
    ]);
    let endpoint = bridge.endpoint.clone();
    let rec = dir.path().join("bridge.mcap");
    let rrd = dir.path().join("bridge.rrd");
    let mut args = stream_args(&model, &endpoint, "secret");
    args.extend(["--threshold", "0.5", "--record", common::s(&rec)]);
    args.extend(["--save-rrd", common::s(&rrd)]);
    let out = common::ok(&args);
    bridge.kill();
    assert!(out.contains("0 refusals"), "{out}");
    let replans = common::replan_count(&out);
    assert!(replans > 0, "{out}");
    // The recording reads back: measured joints, the commands the bridge
    // gave (inside every limit), tracked points, the log.
    let r = kubm::recording::read_recording(&rec, &Default::default()).unwrap();
    let ep = &r.episodes[0];
    assert!(ep.len() >= 55, "{} steps", ep.len());
    assert!(ep.tracks.is_some());
    assert_commands_within_limits(ep);
    let log: serde_json::Value = serde_json::from_str(&r.info["bridge_log"]).unwrap();
    assert_eq!(log["replans"].as_array().unwrap().len(), replans);
    // At least one replan went over the bridge (more than the first plan sent).
    assert!(log["plans_sent"].as_array().unwrap().len() > 1, "{log}");
    // The live Rerun log reads back with the rerun CLI.
    let printed = common::verified_rrd(&rrd);
    for entity in [
        "/camera/tracked",
        "/camera/predicted",
        "/camera/replanned",
        "/monitor/error",
        "/joints/base_x/measured",
        "/bridge/mode",
        "/events",
    ] {
        assert!(printed.contains(entity), "{entity} missing");
    }
}

/// The commands in a recording from the bridge stay inside the position
/// limits and the speed limit.
fn assert_commands_within_limits(ep: &kubm::recording::Episode) {
    let limits = kubm::bridge::server::sim_limits();
    for t in 0..ep.len() {
        for (k, l) in limits.iter().enumerate() {
            let c = ep.a.row(t)[k];
            assert!(c >= l.position_min && c <= l.position_max);
            if t > 0 {
                let v = (c - ep.a.row(t - 1)[k]).abs() / 0.05;
                assert!(v <= l.velocity_max + 1e-6, "step {t} joint {k}: {v}");
            }
        }
    }
}

#[test]
fn stream_a_model_to_the_python_bridge_in_its_dry_run() {
    let dir = tempfile::tempdir().unwrap();
    let model = common::tiny_model(dir.path());
    let py = python_bridge(TaskKind::Relocate, &[]);
    let err = common::fails(&stream_args(&model, &py.endpoint, "guess"));
    assert!(
        err.contains("the bridge refused (hello): wrong token"),
        "{err}"
    );
    let rec = dir.path().join("py.mcap");
    let mut args = stream_args(&model, &py.endpoint, "secret");
    args.extend(["--max-ticks", "40", "--record", common::s(&rec)]);
    let out = common::ok(&args);
    assert!(
        out.contains("the tick limit was reached") || out.contains("the plan finished"),
        "{out}"
    );
    let r = kubm::recording::read_recording(&rec, &Default::default()).unwrap();
    let ep = &r.episodes[0];
    assert!(ep.len() >= 10, "{} steps", ep.len());
    assert!(
        ep.tracks.is_some(),
        "the dry run's tracked points came back"
    );
    assert_commands_within_limits(ep);
    // The hand moved along the plan (the dry run measures what it commands).
    let moved = (0..ep.q.dim)
        .map(|k| (ep.q.row(ep.len() - 1)[k] - ep.q.row(0)[k]).abs())
        .fold(0.0, f64::max);
    assert!(moved > 1e-3, "the hand did not move ({moved})");
    let log: serde_json::Value = serde_json::from_str(&r.info["bridge_log"]).unwrap();
    assert!(!log["plans_sent"].as_array().unwrap().is_empty(), "{log}");
    assert!(
        !log["heartbeat_rtt_secs"].as_array().unwrap().is_empty(),
        "the Python bridge acknowledged heartbeats: {log}"
    );
}

/// `kubm bridge stream` runs with the `monitor.toml` beside the model
/// folder, as `kubm eval` and `kubm bridge eval` do, and records which; a bad
/// one is refused before anything connects.
#[test]
fn stream_runs_with_the_monitor_toml_beside_the_model() {
    let dir = tempfile::tempdir().unwrap();
    let model = common::fixture_model_in(dir.path());
    let toml = model.parent().unwrap().join("monitor.toml");
    std::fs::write(
        &toml,
        "[rule]\nthreshold = 123.5\n[splice]\nmax_step_delta = [0.05]\n",
    )
    .unwrap();
    let mut bridge = serve(&["--sim", "relocate", "--steps", "40"]);
    let rec = dir.path().join("bridge.mcap");
    let mut args = stream_args(&model, &bridge.endpoint, "secret");
    args.extend(["--max-ticks", "20", "--record", common::s(&rec)]);
    let out = common::kubm(&args);
    bridge.kill();
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{said}");
    let shown = toml.clone();
    assert!(
        said.contains(&format!("monitor settings: {}", shown.display())),
        "{said}"
    );
    let r = kubm::recording::read_recording(&rec, &Default::default()).unwrap();
    let log: serde_json::Value = serde_json::from_str(&r.info["bridge_log"]).unwrap();
    assert_eq!(log["monitor"]["rule"]["threshold"], 123.5, "{log}");
    assert_eq!(log["monitor"]["splice"]["max_step_delta"][0], 0.05, "{log}");
    assert_eq!(log["monitor_toml"], shown.display().to_string(), "{log}");
    // A splice limit for 2 joints on a 9-joint robot: refused, naming the
    // file and the key, with no bridge to reach.
    std::fs::write(&toml, "[splice]\nmax_step_delta = [0.1, 0.2]\n").unwrap();
    let err = common::fails(&stream_args(&model, "http://127.0.0.1:9", "secret"));
    assert!(
        err.contains(&shown.display().to_string()) && err.contains("splice.max_step_delta"),
        "{err}"
    );
}

fn tls_fixture(name: &str) -> String {
    format!("{}/tests/fixtures/tls/{name}", env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn over_tls_the_client_checks_the_bridges_certificate() {
    let dir = tempfile::tempdir().unwrap();
    let model = common::tiny_model(dir.path());
    let (cert, key) = (tls_fixture("bridge.pem"), tls_fixture("bridge.key"));
    let (ca, other_ca) = (tls_fixture("ca.pem"), tls_fixture("other_ca.pem"));
    let bridge = serve(&["--sim", "relocate", "--tls-cert", &cert, "--tls-key", &key]);
    let endpoint = bridge.endpoint.clone();
    let https = endpoint.replace("http://", "https://");
    let py = python_bridge(
        TaskKind::Relocate,
        &["--tls-cert", &cert, "--tls-key", &key],
    );
    let py_https = py.endpoint.replace("http://", "https://");
    for endpoint in [&https, &py_https] {
        let mut args = stream_args(&model, endpoint, "secret");
        args.extend([
            "--tls-ca",
            &ca,
            "--tls-domain",
            "localhost",
            "--max-ticks",
            "10",
        ]);
        let out = common::ok(&args);
        assert!(out.contains("the tick limit was reached"), "{out}");
        // A certificate from a CA the client does not trust: no session.
        let mut args = stream_args(&model, endpoint, "secret");
        args.extend(["--tls-ca", &other_ca, "--tls-domain", "localhost"]);
        let err = common::fails(&args);
        assert!(err.contains("cannot reach the bridge at https://"), "{err}");
        assert!(err.contains("certificate"), "{err}");
    }
    // https without a CA, and a CA for plain http: refused before connecting.
    let err = common::fails(&stream_args(&model, &https, "secret"));
    assert!(err.contains("pass --tls-ca FILE"), "{err}");
    let mut args = stream_args(&model, &endpoint, "secret");
    args.extend(["--tls-ca", &ca]);
    assert!(common::fails(&args).contains("is not https://"));
    // Plain text to a TLS bridge gets nowhere, with an error, not a hang.
    let err = common::fails(&stream_args(&model, &endpoint, "secret"));
    assert!(err.contains("the bridge"), "{err}");
}

#[test]
fn ctrl_c_sends_stop_holds_the_robot_and_fails_saying_so() {
    let dir = tempfile::tempdir().unwrap();
    let model = common::tiny_model(dir.path());
    let mut bridge = serve(&["--sim", "relocate", "--steps", "200"]);
    let endpoint = bridge.endpoint.clone();
    let mut args = stream_args(&model, &endpoint, "secret");
    args.extend(["--max-ticks", "150"]);
    let client = std::process::Command::new(env!("CARGO_BIN_EXE_kubm"))
        .args(&args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(2000));
    let sent = std::process::Command::new("kill")
        .args(["-INT", &client.id().to_string()])
        .status()
        .unwrap();
    assert!(sent.success());
    let out = client.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    // Interrupted is not done: the exit says so, after the bridge stopped.
    assert!(!out.status.success(), "{stdout}{stderr}");
    assert!(
        stdout.contains("interrupted; the bridge stopped"),
        "{stdout}"
    );
    assert!(stderr.contains("interrupted"), "{stderr}");
    // The stop stays latched at the bridge: the next session is refused
    // until the operator clears it.
    let err = common::fails(&stream_args(&model, &endpoint, "secret"));
    assert!(
        err.contains("the bridge is stopped: stopped by the client: interrupted"),
        "{err}"
    );
    assert!(err.contains("--clear-stop"), "{err}");
    let mut args = stream_args(&model, &endpoint, "secret");
    args.extend(["--clear-stop", "--max-ticks", "10"]);
    let out = common::ok(&args);
    assert!(
        out.contains("the tick limit was reached; the bridge holds"),
        "{out}"
    );
    bridge.kill();
}

/// `kubm bridge stream` with a model, endpoint and token.
fn stream_args<'a>(model: &'a std::path::Path, endpoint: &'a str, token: &'a str) -> Vec<&'a str> {
    vec![
        "bridge",
        "stream",
        "--model",
        common::s(model),
        "--endpoint",
        endpoint,
        "--token",
        token,
    ]
}

/// The reference bridge resets to a seed's scene with perturbations, its
/// scripted expert drives episodes for `kubm bridge record`, and `kubm
/// bridge eval` runs through it: the same scenes and outcomes as the
/// simulator run directly.
#[test]
fn the_reference_bridge_resets_records_its_expert_and_evaluates() {
    use kubm::recording::EventKind;
    use kubm::sim::{Env, ExpertPolicy};
    let dir = tempfile::tempdir().unwrap();
    let b = serve(&["--sim", "relocate", "--steps", "60"]);
    let demos = dir.path().join("demos.mcap");
    record(&b.endpoint, 2, 1000, &demos, &["--perturb", "object@20"]);
    let r = kubm::recording::read_recording(&demos, &Default::default()).unwrap();
    for (i, ep) in r.episodes.iter().enumerate() {
        assert_eq!(ep.len(), 60, "the simulator's episode");
        assert_eq!(ep.meta.task, "relocate");
        assert!(ep.tracks.is_some());
        // The same scene and perturbation run directly.
        let cfg = kubm::sim::Scenario::Perturb {
            step: 20,
            goal: false,
        }
        .sim_config(TaskKind::Relocate, 1, 1000 + i as u64, 60);
        let mut env = Env::new(&cfg, 0);
        let mut expert = ExpertPolicy::new(TaskKind::Relocate);
        let first = env.observe();
        assert_eq!(ep.q.row(0).len(), first.q.len());
        let mut obs = first;
        while !env.done() {
            let cmd = expert.act(&env, &obs);
            env.act(&cmd);
            obs = env.observe();
        }
        let direct = &env.events()[0];
        let recorded = &ep.meta.events[0];
        assert_eq!(
            recorded.step, 19,
            "tick 20 is the 20th step recorded (step 19)"
        );
        match (&direct.kind, &recorded.kind) {
            (EventKind::ObjectMoved { dx_m: a, .. }, EventKind::ObjectMoved { dx_m: b, .. }) => {
                assert_eq!(a, b, "the same perturbation")
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(ep.meta.success, env.success(), "episode {i}");
    }
    let model = common::tiny_model(dir.path());
    let reactive = dir.path().join("reactive-c5");
    common::ok(&[
        "train-reactive",
        "--data",
        common::s(&demos),
        "--flow-model",
        common::s(&model),
        "--chunk",
        "5",
        "--epochs",
        "3",
        "--out",
        common::s(&reactive),
    ]);
    let results = dir.path().join("eval");
    common::bridge_eval(
        &model,
        &b.endpoint,
        "2",
        "1000",
        &[
            "--reactive",
            common::s(&reactive),
            "--perturb",
            "object@20",
            "--expert",
        ],
        &results,
    );
    let run: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(results.join("run.json")).unwrap()).unwrap();
    let scores = run["scores"].as_array().unwrap();
    let expert_rate = r.episodes.iter().filter(|e| e.meta.success).count() as f64 / 2.0;
    assert_eq!(scores[0]["policy"], "expert");
    assert_eq!(scores[0]["success_rate"].as_f64(), Some(expert_rate));
    assert_eq!(scores[0]["task"], "relocate");
    assert!(scores[2]["trigger_ratio"].as_f64().is_some(), "{run}");
    // The reactive baseline ran through the same client, unmonitored.
    let r5 = scores.last().unwrap();
    assert_eq!(r5["policy"], "reactive C=5", "{run}");
    assert_eq!(r5["episodes"], 2);
    assert!(
        r5["trigger_ratio"].is_null(),
        "no monitor, no trigger ratio: {r5}"
    );
    assert!(r5["us_per_step"].as_f64().unwrap() > 0.0, "{r5}");
    let report = std::fs::read_to_string(results.join("report.md")).unwrap();
    assert!(report.contains("reactive C=5"), "{report}");
    // A reset the scene cannot take is refused with the simulator's reason.
    let err = common::fails(&[
        "bridge",
        "record",
        "--endpoint",
        &b.endpoint,
        "--token",
        "secret",
        "--episodes",
        "1",
        "--perturb",
        "goal@500",
        "--out",
        common::s(&dir.path().join("x.mcap")),
    ]);
    assert!(
        err.contains("the bridge refused (reset)") && err.contains("step 500"),
        "{err}"
    );
}

/// `kubm tune --bridge` runs its episodes through a bridge that resets, and
/// the row it recommends is what `kubm bridge eval` then measures on the same
/// scenes; a missing token or bridge is a clear error.
#[test]
fn tune_through_a_bridge_predicts_what_bridge_eval_measures() {
    let dir = tempfile::tempdir().unwrap();
    let model = common::tiny_model(dir.path());
    let config = model.parent().unwrap().join("monitor.toml");
    let tune_out = dir.path().join("tune");
    let b = serve(&["--sim", "relocate", "--steps", "40"]);
    let tune = |endpoint: &str, token: &[&str]| {
        let mut args = vec![
            "tune",
            "--model",
            common::s(&model),
            "--simulate",
            "2",
            "--bridge",
            endpoint,
            "--perturb",
            "object@10",
            "--seed",
            "1000",
            "--verify",
            "2",
            "--periodic",
            "0",
            "--replan-from-start",
            "off",
            "--threshold-shape",
            "off",
            "--blend-steps",
            "10",
            "--debounce",
            "1",
            "--thresholds",
            "20",
            "--max-false",
            "1",
            "--clamp",
            "--out",
            common::s(&tune_out),
            "--write-config",
            common::s(&config),
        ];
        args.extend_from_slice(token);
        common::kubm(&args)
    };
    let err = |out: std::process::Output| {
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let e = err(tune(&b.endpoint, &[]));
    assert!(e.contains("give --token"), "{e}");
    assert!(!config.exists());
    let out = tune(&b.endpoint, &["--token", "secret"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = String::from_utf8(out.stdout).unwrap();
    assert!(out.contains("through the bridge (object@10)"), "{out}");
    let cfg: kubm::monitor::MonitorConfig =
        toml::from_str(&std::fs::read_to_string(&config).unwrap()).unwrap();
    let text = std::fs::read_to_string(tune_out.join("closed_loop.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let rows: Vec<Vec<f64>> = lines
        .map(|l| {
            l.split(',')
                .map(|v| v.parse().unwrap_or(f64::NAN))
                .collect()
        })
        .collect();
    let row = rows
        .iter()
        .rev()
        .find(|r| {
            r[col("threshold")] == cfg.rule.threshold
                && r[col("debounce")] as usize == cfg.rule.debounce
                && r[col("replan")] == f64::from(u8::from(cfg.replan))
        })
        .unwrap_or_else(|| panic!("no row of the written rule {cfg:?}\n{text}"));
    // The same scenes through the same bridge, scored by bridge eval.
    let measure = |scenario: &[&str], name: &str| {
        let out = dir.path().join(name);
        common::bridge_eval(&model, &b.endpoint, "2", "1000", scenario, &out);
        std::fs::read_to_string(out.join("scores.csv")).unwrap()
    };
    let nominal = measure(&[], "eval-nominal");
    let perturbed = measure(&["--perturb", "object@10"], "eval-perturbed");
    let field = |scores: &str, scenario: &str, column: usize| {
        common::eval_score(scores, "relocate", scenario, "kubm + replan", column)
    };
    // scores.csv: success_rate is column 4, trigger_ratio 5,
    // false_triggers_per_episode 7.
    let close = |a: f64, b: f64| (a - b).abs() < 1e-3;
    assert!(
        close(field(&perturbed, "object@10", 5), row[col("trigger_ratio")])
            && close(
                field(&nominal, "nominal", 7),
                row[col("false_triggers_per_episode")]
            )
            && close(field(&nominal, "nominal", 4), row[col("nominal_success")])
            && close(
                field(&perturbed, "object@10", 4),
                row[col("perturbed_success")]
            ),
        "{nominal}\n{perturbed}\n{text}\n{cfg:?}"
    );
    // No bridge: a clear error, and the settings written before stay.
    let before = std::fs::read_to_string(&config).unwrap();
    drop(b);
    let e = err(tune("http://127.0.0.1:1", &["--token", "secret"]));
    assert!(e.contains("cannot reach the bridge at"), "{e}");
    assert_eq!(std::fs::read_to_string(&config).unwrap(), before);
}

#[test]
fn a_wrong_token_or_a_dead_bridge_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let model = common::tiny_model(dir.path());
    let mut bridge = serve(&["--sim", "relocate"]);
    let endpoint = bridge.endpoint.clone();
    let err = common::fails(&stream_args(&model, &endpoint, "guess"));
    assert!(
        err.contains("the bridge refused (hello): wrong token"),
        "{err}"
    );
    // The bridge dies mid-stream: the client says so and fails.
    let endpoint2 = endpoint.clone();
    let model2 = model.clone();
    let client =
        std::thread::spawn(move || common::kubm(&stream_args(&model2, &endpoint2, "secret")));
    std::thread::sleep(std::time::Duration::from_millis(1500));
    bridge.kill();
    let out = client.join().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("the bridge went away"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    // Nothing listening at all.
    let err = common::fails(&stream_args(&model, &endpoint, "secret"));
    assert!(err.contains("cannot reach the bridge at"), "{err}");
    // An evaluation against no bridge fails the same way and leaves no
    // output folder behind; a folder that was there stays.
    let out_dir = tempfile::tempdir().unwrap();
    for (out, existed) in [
        (out_dir.path().join("eval/new"), false),
        (out_dir.path().to_path_buf(), true),
    ] {
        let err = common::fails(&[
            "bridge",
            "eval",
            "--model",
            common::s(&model),
            "--endpoint",
            &endpoint,
            "--token",
            "secret",
            "--episodes",
            "1",
            "--expert",
            "--out",
            common::s(&out),
        ]);
        assert!(err.contains("cannot reach the bridge at"), "{err}");
        assert_eq!(out.exists(), existed, "{}", out.display());
        assert!(!out_dir.path().join("eval").exists());
    }
}

on_every_bridge!(a_plan_delivered_after_its_valid_until_is_refused_as_expired);

async fn a_plan_delivered_after_its_valid_until_is_refused_as_expired(b: &Target) {
    let (tx, mut inbound) = open_session(&b.endpoint, hello("secret", b.names.clone())).await;
    let _ = next_kind(&mut inbound).await;
    let mut refusals = Vec::new();
    let s = next_status(&mut inbound, &mut refusals).await;
    // Valid until 50 ms before the bridge's last status: it arrives too late.
    let mut late = plan_of(b, 1, 1, hold_plan(&s.command, 10));
    if let Some(client_message::Kind::Plan(p)) = &mut late.kind {
        p.valid_until_ns = s.bridge_time_ns - 50_000_000;
    }
    tx.send(late).await.unwrap();
    // One valid a second ahead runs.
    let mut fresh = plan_of(b, 2, 2, hold_plan(&s.command, 10));
    if let Some(client_message::Kind::Plan(p)) = &mut fresh.kind {
        p.valid_until_ns = s.bridge_time_ns + 1_000_000_000;
    }
    tx.send(fresh).await.unwrap();
    let mut ran = false;
    for _ in 0..6 {
        tx.send(heartbeat(1)).await.unwrap();
        let s = next_status(&mut inbound, &mut refusals).await;
        ran |= s.executing_plan_id == 2;
    }
    assert_eq!(refusals.len(), 1, "{refusals:?}");
    assert_eq!(refusals[0].rule, "expired");
    assert!(
        refusals[0].reason.contains("s late"),
        "{}",
        refusals[0].reason
    );
    assert!(ran, "the plan within its time ran");
}

// ---- Faults on the link: a proxy between the client and the bridge.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// A TCP proxy on loopback that delays every chunk by `delay` each way and,
/// while `stall` is set, holds back what the client sends (a link that
/// drops packets until it recovers; TCP delivers them late, in a burst).
struct Link {
    endpoint: String,
    stall: Arc<AtomicBool>,
}

async fn link(to: &str, delay: std::time::Duration) -> Link {
    let to = to.trim_start_matches("http://").to_string();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let endpoint = format!("http://{}", listener.local_addr().unwrap());
    let stall = Arc::new(AtomicBool::new(false));
    let stall2 = stall.clone();
    tokio::spawn(async move {
        while let Ok((inbound, _)) = listener.accept().await {
            let Ok(outbound) = tokio::net::TcpStream::connect(&to).await else {
                continue;
            };
            let _ = (inbound.set_nodelay(true), outbound.set_nodelay(true));
            let (ir, iw) = inbound.into_split();
            let (or, ow) = outbound.into_split();
            tokio::spawn(pipe(ir, ow, delay, Some(stall2.clone())));
            tokio::spawn(pipe(or, iw, delay, None));
        }
    });
    Link { endpoint, stall }
}

async fn pipe(
    mut from: tokio::net::tcp::OwnedReadHalf,
    mut to: tokio::net::tcp::OwnedWriteHalf,
    delay: std::time::Duration,
    stall: Option<Arc<AtomicBool>>,
) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let (tx, mut rx) = mpsc::unbounded_channel::<(tokio::time::Instant, Vec<u8>)>();
    tokio::spawn(async move {
        while let Some((at, bytes)) = rx.recv().await {
            tokio::time::sleep_until(at).await;
            while stall.as_ref().is_some_and(|s| s.load(Ordering::SeqCst)) {
                tokio::time::sleep(std::time::Duration::from_millis(5)).await;
            }
            if to.write_all(&bytes).await.is_err() {
                return;
            }
        }
    });
    let mut buf = vec![0u8; 64 * 1024];
    while let Ok(n) = from.read(&mut buf).await {
        if n == 0
            || tx
                .send((tokio::time::Instant::now() + delay, buf[..n].to_vec()))
                .is_err()
        {
            return;
        }
    }
}

/// `kubm bridge stream` off the test's runtime; its output.
async fn stream_process(args: Vec<String>) -> std::process::Output {
    tokio::task::spawn_blocking(move || {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        common::kubm(&args)
    })
    .await
    .unwrap()
}

fn owned(args: &[&str]) -> Vec<String> {
    args.iter().map(|s| s.to_string()).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_link_delays_everything_and_nothing_breaks_a_limit() {
    let dir = tempfile::tempdir().unwrap();
    let model = common::tiny_model(dir.path());
    let mut cfg = SimBridgeConfig::new(TaskKind::Relocate, "secret");
    cfg.steps = 40;
    let bridge = start_bridge(cfg).await;
    // 120 ms each way: a round trip of 0.24 s, under the 0.3 s watchdog.
    let slow = link(&bridge, std::time::Duration::from_millis(120)).await;
    let rec = dir.path().join("slow.mcap");
    let mut args = stream_args(&model, &slow.endpoint, "secret");
    args.extend(["--record", common::s(&rec)]);
    let out = stream_process(owned(&args)).await;
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r = kubm::recording::read_recording(&rec, &Default::default()).unwrap();
    let ep = &r.episodes[0];
    assert_commands_within_limits(ep);
    let log: serde_json::Value = serde_json::from_str(&r.info["bridge_log"]).unwrap();
    let rtt: Vec<f64> = log["heartbeat_rtt_secs"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|v| v.as_f64())
        .collect();
    assert!(!rtt.is_empty());
    // The delay shows in the measured round trips.
    assert!(rtt.iter().all(|&s| s >= 0.24), "{rtt:?}");
    let first_plan = log["plan_latency_secs"][0][1].as_f64().unwrap();
    assert!(
        first_plan >= 0.12,
        "the first plan ran {first_plan} s after sending"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_link_trips_the_watchdog_and_the_client_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let model = common::tiny_model(dir.path());
    let mut cfg = SimBridgeConfig::new(TaskKind::Relocate, "secret");
    cfg.steps = 200;
    let bridge = start_bridge(cfg).await;
    let link = link(&bridge, std::time::Duration::ZERO).await;
    let rec = dir.path().join("stall.mcap");
    let mut args = stream_args(&model, &link.endpoint, "secret");
    args.extend(["--record", common::s(&rec), "--max-ticks", "150"]);
    let client = tokio::spawn(stream_process(owned(&args)));
    // Mid-plan, the client's messages stop getting through for 0.8 s.
    tokio::time::sleep(std::time::Duration::from_millis(1500)).await;
    link.stall.store(true, Ordering::SeqCst);
    tokio::time::sleep(std::time::Duration::from_millis(800)).await;
    link.stall.store(false, Ordering::SeqCst);
    let out = client.await.unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(!err.contains("panicked"), "{err}");
    assert!(
        err.contains("the bridge held: watchdog: nothing from the client for"),
        "{err}"
    );
    assert!(err.contains("the robot held"), "{err}");
    // The session up to the hold was recorded, inside every limit.
    let r = kubm::recording::read_recording(&rec, &Default::default()).unwrap();
    let ep = &r.episodes[0];
    assert_commands_within_limits(ep);
    let log: serde_json::Value = serde_json::from_str(&r.info["bridge_log"]).unwrap();
    assert!(log["end"].as_str().unwrap().contains("watchdog"), "{log}");
    // The hold came during the stall: after 1.5 s (30 ticks) of the session.
    let holds = log["holds"].as_array().unwrap();
    let tick = holds.last().and_then(|h| h[0].as_u64()).unwrap();
    assert!(tick > 25, "held at tick {tick}: {log}");
}

#[test]
fn the_recording_survives_a_bridge_that_dies_mid_session() {
    let dir = tempfile::tempdir().unwrap();
    let model = common::tiny_model(dir.path());
    let mut bridge = serve(&["--sim", "relocate", "--steps", "400"]);
    let endpoint = bridge.endpoint.clone();
    let rec = dir.path().join("lost.mcap");
    let mut args = stream_args(&model, &endpoint, "secret");
    args.extend(["--max-ticks", "300", "--record", common::s(&rec)]);
    let client = std::process::Command::new(env!("CARGO_BIN_EXE_kubm"))
        .args(&args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(2000));
    bridge.kill();
    let out = client.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains("the bridge went away"), "{stderr}");
    assert!(stderr.contains("recorded until then"), "{stderr}");
    let r = kubm::recording::read_recording(&rec, &Default::default()).unwrap();
    assert!(r.episodes[0].len() > 5, "{} steps", r.episodes[0].len());
    let log: serde_json::Value = serde_json::from_str(&r.info["bridge_log"]).unwrap();
    assert!(
        log["end"]
            .as_str()
            .unwrap()
            .contains("the session was lost"),
        "{log}"
    );
}
