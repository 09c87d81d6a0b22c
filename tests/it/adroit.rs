//! The paper's benchmark through the bridge: the MuJoCo Adroit bridge
//! (`bridges/adroit`) on loopback. Demonstrations recorded from its scripted
//! expert (frames, 256 tracked points, commands that are position targets
//! and differ from the measured joints, the task's success), a tiny model
//! trained on them and streamed back with a perturbation, and the recording
//! of that run with the bridge's event, and `kubm bridge eval` through it.
//! The protocol checks of `bridge.rs` run against this bridge too
//! (`on_every_bridge!`).

use std::path::Path;
use std::process::{Child, Command, Stdio};

use crate::common;

const SCRIPT: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/bridges/adroit/adroit_bridge.py"
);

/// Whether the Python here has MuJoCo, gymnasium-robotics and grpcio (the
/// test command installs them; without them these tests say so and pass).
fn available() -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import mujoco, gymnasium_robotics, grpc"])
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        eprintln!(
            "skipped: python3 cannot import mujoco, gymnasium_robotics and grpc (pip install -r bridges/adroit/requirements.txt)"
        );
    }
    ok
}

/// A running Adroit bridge.
pub struct AdroitBridge {
    child: Child,
    pub endpoint: String,
    pub joint_names: Vec<String>,
}

impl Drop for AdroitBridge {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The Adroit bridge of `task` on a free loopback port with token `secret`
/// (frames off, 32 points unless `extra` says otherwise); `None` when MuJoCo
/// is not installed.
pub fn bridge(task: &str, extra: &[&str]) -> Option<AdroitBridge> {
    if !available() {
        return None;
    }
    let description = Command::new("python3")
        .args([SCRIPT, "--task", task, "--frame-size", "0", "--describe"])
        .env("MUJOCO_GL", "egl")
        .output()
        .unwrap();
    assert!(
        description.status.success(),
        "{}",
        String::from_utf8_lossy(&description.stderr)
    );
    let d: serde_json::Value = serde_json::from_slice(&description.stdout).unwrap();
    let joint_names = d["joints"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| j["name"].as_str().unwrap().to_string())
        .collect();
    let mut cmd = Command::new("python3");
    cmd.args([SCRIPT, "--task", task, "--listen", "127.0.0.1:0"])
        .args(["--token", "secret", "--frame-size", "0", "--points", "32"])
        .args(extra)
        .env("MUJOCO_GL", "egl");
    let (child, endpoint) = crate::bridge::spawn_listening(cmd);
    Some(AdroitBridge {
        child,
        endpoint,
        joint_names,
    })
}

fn tiny_train(dir: &Path, data: &Path, out: &Path) {
    let cfg = dir.join("train.toml");
    std::fs::write(
        &cfg,
        "[kubm]\nhidden = [32]\nlift_dim = 16\nkoopman_refit = \"off\"\n[flow_ae]\nbatch_size = 32\nlr = 0.01\nmust_beat_mean_frame = false\n",
    )
    .unwrap();
    common::ok(&[
        "train",
        "--config",
        common::s(&cfg),
        "--data",
        common::s(data),
        "--out",
        common::s(out),
        "--epochs",
        "3",
        "--ae-epochs",
        "10",
        "--horizon",
        "5",
        "--quiet",
    ]);
}

#[test]
fn record_demonstrations_train_and_stream_back_with_a_perturbation() {
    let Some(b) = bridge("relocate", &["--frame-size", "32", "--points", "256"]) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let demos = dir.path().join("demos.mcap");
    crate::bridge::record(&b.endpoint, 2, 3, &demos, &["--test-fraction", "0.5"]);
    let r = kubm::recording::read_recording(&demos, &Default::default()).unwrap();
    assert_eq!(r.episodes.len(), 2);
    for (i, ep) in r.episodes.iter().enumerate() {
        assert_eq!(ep.meta.seed, 3 + i as u64);
        assert_eq!(ep.meta.task, "adroit-relocate");
        assert_eq!(ep.len(), 200, "the task's episode length");
        assert_eq!(ep.d_q(), 30);
        assert_eq!(ep.frames.len(), ep.len(), "a frame per step");
        let img = ep.frames[0].decode_rgb().unwrap();
        assert_eq!(img.dimensions(), (32, 32));
        let cam = ep.meta.camera.as_ref().expect("the camera's intrinsics");
        assert_eq!((cam.width_px, cam.height_px), (32, 32));
        let tracks = ep.tracks.as_ref().expect("tracked points");
        assert_eq!(tracks.n_points, 256);
        assert!(
            tracks.visible_at(0).iter().any(|&v| v),
            "some points are seen at the start"
        );
        assert_eq!(ep.meta.goal.as_ref().map(Vec::len), Some(3), "the target");
        // Commands are position targets: the vertical slide's holds the arm
        // against gravity, well away from the joint it drives.
        let gap = (0..ep.len())
            .map(|t| (ep.a.row(t)[1] - ep.q.row(t)[1]).abs())
            .fold(0.0, f64::max);
        assert!(gap > 0.05, "commands and joints differ by {gap}");
    }
    assert_eq!(
        r.episodes
            .iter()
            .map(|e| e.meta.split.to_string())
            .collect::<Vec<_>>(),
        ["train", "test"]
    );
    let model = dir.path().join("model");
    tiny_train(dir.path(), &demos, &model);
    let run = dir.path().join("run.mcap");
    let out = common::ok(&[
        "bridge",
        "stream",
        "--model",
        common::s(&model),
        "--endpoint",
        &b.endpoint,
        "--token",
        "secret",
        "--reset-seed",
        "7",
        "--perturb",
        "object@20",
        "--max-ticks",
        "60",
        "--record",
        common::s(&run),
        "--save-rrd",
        common::s(&dir.path().join("run.rrd")),
    ]);
    assert!(!out.contains("refused"), "{out}");
    // The live Rerun log has the bridge's frames too (they follow their
    // step's status).
    let printed = common::verified_rrd(&dir.path().join("run.rrd"));
    for entity in ["/camera/image", "/camera/tracked", "/bridge/mode"] {
        assert!(printed.contains(entity), "{entity} missing");
    }
    let r = kubm::recording::read_recording(&run, &Default::default()).unwrap();
    let ep = &r.episodes[0];
    assert!(ep.len() >= 40, "{} steps", ep.len());
    assert_eq!(ep.frames.len(), ep.len(), "the frames came back");
    let moved: Vec<_> = ep
        .meta
        .events
        .iter()
        .filter(|e| e.kind.name() == "object_moved")
        .collect();
    assert_eq!(moved.len(), 1, "{:?}", ep.meta.events);
    assert!(
        (18..=21).contains(&moved[0].step),
        "the event at step {}",
        moved[0].step
    );
    if let kubm::recording::EventKind::ObjectMoved { dx_m, dy_m, .. } = moved[0].kind {
        let d = dx_m.hypot(dy_m);
        assert!((0.05..=0.3).contains(&d), "moved by {d} m");
    }
    let log: serde_json::Value = serde_json::from_str(&r.info["bridge_log"]).unwrap();
    assert!(
        log["refusals"].as_array().unwrap().is_empty(),
        "position targets pass the first-step check against the last command: {log}"
    );

    // Closed-loop evaluation through the same bridge: the expert, the model
    // open loop and with replanning, and the mean of the training commands,
    // on the same two perturbed scenes.
    let results = dir.path().join("eval");
    let out = common::bridge_eval(
        &model,
        &b.endpoint,
        "2",
        "20",
        &[
            "--perturb",
            "object@30",
            "--expert",
            "--mean-of",
            common::s(&demos),
        ],
        &results,
    );
    assert!(out.contains("wrote report.md"), "{out}");
    let run: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(results.join("run.json")).unwrap()).unwrap();
    let scores = run["scores"].as_array().unwrap();
    let names: Vec<&str> = scores
        .iter()
        .map(|s| s["policy"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "expert",
            "kubm open loop",
            "kubm + replan",
            "mean of training commands"
        ]
    );
    for s in scores {
        assert_eq!(s["episodes"], 2);
        assert_eq!(s["scenario"], "object@30");
        let rate = s["success_rate"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&rate), "{s}");
        assert!(s["jerk_arm"].as_f64().unwrap() > 0.0, "{s}");
    }
    // The monitored rows are scored against the bridge's event.
    assert!(scores[0]["trigger_ratio"].is_null());
    for s in &scores[1..3] {
        let ratio = s["trigger_ratio"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&ratio), "{s}");
        assert!(s["us_per_step"].as_f64().unwrap() > 0.0, "{s}");
    }
    let replan = &run["refusals"]["kubm + replan"];
    assert_eq!(replan["refusals"], 0, "{run}");
    assert!(
        replan["episodes_refused"].as_array().unwrap().is_empty(),
        "{run}"
    );
    let md = std::fs::read_to_string(results.join("report.md")).unwrap();
    assert!(md.contains("kubm + replan"), "{md}");
}

#[test]
fn the_door_expert_opens_the_door_through_the_bridge() {
    let Some(b) = bridge("door", &[]) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let demos = dir.path().join("door.mcap");
    crate::bridge::record(&b.endpoint, 2, 0, &demos, &[]);
    let r = kubm::recording::read_recording(&demos, &Default::default()).unwrap();
    for ep in &r.episodes {
        assert_eq!(ep.meta.task, "adroit-door");
        assert_eq!(ep.d_q(), 28);
        assert!(
            ep.meta.success,
            "seed {}: the door did not stay open past 1.35 rad for 25 ticks",
            ep.meta.seed
        );
    }
}

/// `check_expert.py` steps an expert through the bridge's own last line
/// (speed and position limits), as fast as MuJoCo runs: the door expert
/// opens the door on the first two seeds, and bad seeds or perturbations are
/// refused with the flag named.
#[test]
fn the_expert_check_steps_an_expert_through_the_bridges_limits() {
    if !available() {
        return;
    }
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/bridges/adroit/check_expert.py"
    );
    let run = |args: &[&str]| {
        Command::new("python3")
            .arg(script)
            .args(args)
            .env("MUJOCO_GL", "egl")
            .output()
            .unwrap()
    };
    let out = run(&["--task", "door", "--seeds", "0-1", "--perturb", "object@30"]);
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{said}");
    assert!(
        said.contains("door expert: 2/2 episodes succeed (seeds 0-1, object@30;"),
        "{said}"
    );
    // The mean of the expert's commands on two seeds, sent open loop.
    let out = run(&["--task", "door", "--mean-of", "0-1", "--seeds", "2"]);
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{said}");
    assert!(
        said.contains("mean of the door expert's commands on seeds 0-1: ")
            && said.contains("/1 episodes succeed (seeds 2-2;"),
        "{said}"
    );
    for (args, expect) in [
        (vec!["--seeds", "3-1"], "--seeds 3-1: expected 0 <= A <= B"),
        (vec!["--mean-of", "a-b"], "--mean-of a-b: expected A-B"),
        (
            vec!["--perturb", "door@x"],
            "--perturb door@x: expected object@T or goal@T",
        ),
        (
            vec!["--task", "pen"],
            "--task pen: expected one with a scripted expert",
        ),
    ] {
        let out = run(&args);
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(expect), "{args:?}: {err}");
    }
}

#[test]
fn a_bridge_that_cannot_record_and_bad_perturbations_are_clear_errors() {
    // The reference bridge takes no watch-only client and cannot reset.
    let sim = common::kubm(&[
        "bridge",
        "record",
        "--endpoint",
        "http://127.0.0.1:9",
        "--token",
        "secret",
        "--episodes",
        "1",
        "--out",
        "/nonexistent/x.mcap",
    ]);
    assert!(!sim.status.success());
    let err = String::from_utf8_lossy(&sim.stderr);
    assert!(err.contains("recording from http://127.0.0.1:9"), "{err}");
    let err = common::fails(&[
        "bridge",
        "record",
        "--token",
        "secret",
        "--episodes",
        "1",
        "--out",
        "x.mcap",
        "--perturb",
        "object@0",
    ]);
    assert!(err.contains("ticks count from 1"), "{err}");
    let err = common::fails(&[
        "bridge",
        "record",
        "--token",
        "secret",
        "--episodes",
        "1",
        "--out",
        "x.mcap",
        "--perturb",
        "object@10+5",
    ]);
    assert!(err.contains("only a blackout lasts"), "{err}");
    let Some(b) = bridge("door", &[]) else {
        return;
    };
    let err = common::fails(&[
        "bridge",
        "record",
        "--endpoint",
        &b.endpoint,
        "--token",
        "secret",
        "--episodes",
        "1",
        "--out",
        "x.mcap",
        "--perturb",
        "goal@10",
    ]);
    assert!(err.contains("the door task has no goal to move"), "{err}");
}

/// The Python bridges refuse a safety value that would protect nothing
/// before any robot starts, naming the flag.
#[test]
fn python_bridges_refuse_safety_values_that_protect_nothing() {
    let python = concat!(env!("CARGO_MANIFEST_DIR"), "/bridges/python/kubm_bridge.py");
    for (flag, value, expect) in [
        (
            "--watchdog-secs",
            "nan",
            "--watchdog-secs nan: expected a finite number above 0",
        ),
        (
            "--watchdog-secs",
            "0",
            "--watchdog-secs 0.0: expected a finite number above 0",
        ),
        (
            "--watchdog-secs",
            "9",
            "--watchdog-secs 9.0: expected at most 5.0 s",
        ),
        (
            "--max-step",
            "-1",
            "--max-step -1.0: expected a finite number above 0",
        ),
        (
            "--max-step",
            "inf",
            "--max-step inf: expected a finite number above 0",
        ),
    ] {
        let mut scripts = vec![(python, vec!["--dry-run", "--robot", "/nonexistent.json"])];
        if available() {
            scripts.push((SCRIPT, vec!["--task", "door"]));
        }
        for (script, args) in scripts {
            let out = Command::new("python3")
                .arg(script)
                .args(args)
                .args(["--token", "secret", flag, value])
                .env("MUJOCO_GL", "egl")
                .output()
                .unwrap();
            assert!(!out.status.success(), "{script} {flag} {value}");
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(err.contains(expect), "{script} {flag} {value}: {err}");
        }
    }
}
