//! Interoperability with the official Python MCAP stack (`mcap` and
//! `mcap-ros2-support`): it decodes every message we write, and we read a bag
//! it writes. `./check.sh` installs the Python packages
//! (tests/interop/requirements.txt).

use crate::common;

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use kubm::recording::{ReadConfig, TopicMap, read_recording, write_recording};
use kubm::sim::tasks::TaskKind;

fn python(script: &str, arg: &Path) -> String {
    python_with(script, arg, &[])
}

/// Runs `script ARG EXTRA...`.
fn python_with(script: &str, arg: &Path, extra: &[&str]) -> String {
    let script = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/interop")
        .join(script);
    let out = Command::new("python3")
        .arg(&script)
        .arg(arg)
        .args(extra)
        .output()
        .expect("python3 runs (install with ./check.sh or pip install -r tests/interop/requirements.txt)");
    assert!(
        out.status.success(),
        "{} failed (are `mcap` and `mcap-ros2-support` installed? ./check.sh installs them):\n{}",
        script.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn python_reader_decodes_every_message_we_write() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("kubm.mcap");
    let eps = common::small_episodes(TaskKind::Relocate, 2, 10);
    let eps: Vec<_> = eps
        .into_iter()
        .map(|e| common::with_features(e, 4))
        .collect();
    write_recording(&path, &eps, &TopicMap::default(), &BTreeMap::new()).unwrap();

    let out = python("read_kubm.py", &path);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["profile"], "ros2");
    for topic in [
        "/kubm/joint_states",
        "/kubm/joint_commands",
        "/kubm/camera/image/compressed",
        "/kubm/camera/camera_info",
        "/kubm/camera/tracks",
        "/kubm/camera/annotations",
        "/kubm/features",
    ] {
        assert_eq!(v["counts"][topic], 20, "{topic}: {out}");
    }
    assert_eq!(v["message_count"], 140);
    assert_eq!(
        v["schemas"]["/kubm/camera/annotations"],
        "foxglove_msgs/msg/ImageAnnotations"
    );
    let js = &v["first"]["/kubm/joint_states"];
    let names: Vec<&str> = js["name"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n.as_str().unwrap())
        .collect();
    assert_eq!(names, kubm::sim::world::JOINT_NAMES);
    let pos: Vec<f64> = js["position"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert_eq!(pos, eps[0].q.row(0));
    let cmd: Vec<f64> = v["first"]["/kubm/joint_commands"]["position"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert_eq!(cmd, eps[0].a.row(0));
    let tr = &v["first"]["/kubm/camera/tracks"];
    assert_eq!(tr["n"], 16);
    let x0 = tr["x_px"][0].as_f64().unwrap();
    assert_eq!(x0 as f32, eps[0].tracks.as_ref().unwrap().points_px[0][0]);
    assert_eq!(v["first"]["/kubm/camera/image/compressed"]["png"], true);
    assert_eq!(v["first"]["/kubm/camera/camera_info"]["width"], 64);
    assert_eq!(v["first"]["/kubm/camera/annotations"]["points"], 16);
    assert_eq!(v["first"]["/kubm/camera/annotations"]["type"], 1);
    let meta: Vec<&str> = v["metadata"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m.as_str().unwrap())
        .collect();
    assert_eq!(meta, ["kubm.recording", "kubm.episode", "kubm.episode"]);
}

/// `kubm serve` on a bag the Python MCAP stack wrote (its own chunk
/// compression, other topic names): the page's index carries the topic map,
/// and the transcoded copy the page gets reads through it to the same episode.
#[test]
fn serve_hands_the_page_a_python_bag_it_can_read() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("robot_bag.mcap");
    python("write_bag.py", &path);
    let read = ReadConfig::from_toml(
        "[topics]\njoint_states = \"/robot/joint_states\"\njoint_commands = \"/robot/joint_commands\"\n\
         image = \"/cam/color/image/compressed\"\ncamera_info = \"/cam/color/camera_info\"\n",
        Path::new("topics.toml"),
    )
    .unwrap();
    let bundle = dir.path().join("bundle");
    std::fs::create_dir_all(&bundle).unwrap();
    for f in kubm::serve::BUNDLE_FILES {
        std::fs::write(bundle.join(f), f).unwrap();
    }
    let site = kubm::serve::Site::new(&kubm::serve::ServeConfig {
        inputs: vec![path.clone()],
        bundle,
        read: read.clone(),
        ..Default::default()
    })
    .unwrap();
    let index: kubm::app::web::WebIndex =
        serde_json::from_slice(&site.respond("GET", "/api/session", false).body).unwrap();
    assert_eq!(index.read, read);
    let copy = site.respond("GET", "/api/recording/0", false);
    assert_eq!(copy.status, 200, "{}", String::from_utf8_lossy(&copy.body));
    let original = read_recording(&path, &read).unwrap();
    let episodes =
        kubm::app::web::served_episodes("robot_bag.mcap", &copy.body, &index.read).unwrap();
    assert_eq!(episodes.len(), 1);
    assert_eq!(episodes[0].0, original.episodes[0]);
}

#[test]
fn we_read_a_bag_written_by_the_python_stack() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("robot_bag.mcap");
    python("write_bag.py", &path);
    let cfg_path = dir.path().join("topics.toml");
    std::fs::write(
        &cfg_path,
        r#"
[topics]
joint_states = "/robot/joint_states"
joint_commands = "/robot/joint_commands"
image = "/cam/color/image/compressed"
camera_info = "/cam/color/camera_info"

[episode]
task = "pour"
robot = "arm3"
split = "test"
"#,
    )
    .unwrap();
    let cfg = ReadConfig::load(&cfg_path).unwrap();
    let rec = read_recording(&path, &cfg).unwrap();
    assert!(!rec.native);
    assert_eq!(rec.episodes.len(), 1);
    let e = &rec.episodes[0];
    assert_eq!(e.meta.task, "pour");
    assert_eq!(e.meta.robot, "arm3");
    assert_eq!(e.meta.split, kubm::recording::Split::Test);
    // Steps follow the 10 Hz camera; joints (50 Hz) are sampled at the frame times.
    assert_eq!(e.len(), 12);
    assert!((e.meta.dt_secs - 0.1).abs() < 1e-9);
    let names: Vec<&str> = e.meta.joints.iter().map(|j| j.name.as_str()).collect();
    assert_eq!(names, ["shoulder", "elbow", "wrist"]);
    for k in 0..12 {
        let i = 5 * k; // joint message at the frame's stamp
        assert_eq!(e.q.row(k), [0.01 * i as f64, -0.02 * i as f64, 0.5]);
        // Commands were published in another joint order; we reorder by name.
        assert_eq!(e.a.row(k), [0.01 * i as f64 + 0.005, -0.02 * i as f64, 0.5]);
    }
    let cam = e.meta.camera.as_ref().unwrap();
    assert_eq!(
        (cam.width_px, cam.height_px, cam.fx_px, cam.cy_px),
        (32, 24, 40.0, 12.0)
    );
    let img = e.frames[3].decode_rgb().unwrap();
    assert_eq!((img.width(), img.height()), (32, 24));
    assert_eq!(img.get_pixel(5, 5).0, [30, 30, 30]);

    // Without the topic map, the missing topic is named.
    let err = read_recording(&path, &ReadConfig::default())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("robot_bag.mcap") && err.contains("/kubm/joint_states"),
        "{err}"
    );

    // The viewer opens the bag through the same topic map (the real app, under Xvfb).
    let png = dir.path().join("bag.png");
    let out = Command::new("xvfb-run")
        .args(["-a", "-s", "-screen 0 1600x1000x24"])
        .arg(env!("CARGO_BIN_EXE_kubm"))
        .arg("view")
        .arg(&path)
        .arg("--topic-map")
        .arg(&cfg_path)
        .args(["--size", "900x600", "--screenshot"])
        .arg(&png)
        .output()
        .expect("xvfb-run (Debian package xvfb; ./check.sh installs it)");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(
        image::open(&png).unwrap().to_rgb8().dimensions(),
        (900, 600)
    );

    // A camera driver that stamps two frames alike: the repeated time is
    // reported as such, not as a bad period.
    let repeated = dir.path().join("repeated_stamp.mcap");
    python_with("write_bag.py", &repeated, &["--repeat-stamp", "6"]);
    let err = read_recording(&repeated, &cfg).unwrap_err().to_string();
    assert!(
        err.contains("repeated_stamp.mcap")
            && err.contains("stamps[7]")
            && err.contains("twice")
            && !err.contains("dt_secs"),
        "{err}"
    );
}

#[test]
fn numpy_point_tracks_import() {
    let dir = tempfile::tempdir().unwrap();
    let npz = dir.path().join("cotracker.npz");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/interop/make_tracks.py");
    let out = Command::new("python3")
        .arg(&script)
        .arg(&npz)
        .args(["8", "24"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let tracks = kubm::recording::tracks::load_point_tracks(&npz, None).unwrap();
    check_made_tracks(&tracks);
    // The same values as NumPy saves them from other code: a Fortran-ordered
    // big-endian float64 array, and visibility as a float16 score.
    let out = Command::new("python3")
        .arg(&script)
        .arg(&npz)
        .args(["8", "24", "fortran"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (t, v) = (
        dir.path().join("cotracker_tracks.npy"),
        dir.path().join("cotracker_visibility.npy"),
    );
    assert!(
        std::fs::read(&t)
            .unwrap()
            .windows(20)
            .any(|w| w == b"'fortran_order': Tru")
    );
    let tracks = kubm::recording::tracks::load_point_tracks(&t, Some(&v)).unwrap();
    check_made_tracks(&tracks);
}

/// make_tracks.py: x = 10 + t + k, y = 20 + 2t; visible unless (t + k) % 5 == 0.
fn check_made_tracks(tracks: &kubm::recording::Tracks) {
    assert_eq!((tracks.steps(), tracks.n_points), (8, 24));
    for t in 0..8 {
        for k in 0..24 {
            assert_eq!(
                tracks.points_at(t)[k],
                [(10 + t + k) as f32, (20 + 2 * t) as f32]
            );
            assert_eq!(tracks.visible_at(t)[k], (t + k) % 5 != 0);
        }
    }
}

#[test]
fn annotated_export_reads_back_in_python_and_in_kubm() {
    let dir = tempfile::tempdir().unwrap();
    let sample = common::sample_recording();
    let model = common::tiny_model(dir.path());
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let out = dir.path().join("annotated.mcap");
    let msg = common::ok(&[
        "export",
        "--format",
        "mcap",
        "--model",
        &s(&model),
        "--data",
        &s(&sample),
        "--episode",
        "1",
        "--threshold",
        "0",
        "--debounce",
        "1",
        "--out",
        &s(&out),
    ]);
    assert!(msg.contains("100 steps"), "{msg}");

    let v: serde_json::Value = serde_json::from_str(&python("read_kubm.py", &out)).unwrap();
    assert_eq!(v["counts"]["/kubm/monitor"], 100, "{v}");
    assert_eq!(v["schemas"]["/kubm/monitor"], "kubm_msgs/msg/MonitorState");
    assert_eq!(v["counts"]["/kubm/camera/annotations"], 100);
    // Tracked points, predicted points, residual lines (pairs over visible points).
    let sets = v["first"]["/kubm/camera/annotations"]["sets"]
        .as_array()
        .unwrap();
    assert_eq!(sets.len(), 3, "{v}");
    assert_eq!(
        (sets[0][0].as_u64(), sets[0][1].as_u64()),
        (Some(1), Some(256))
    );
    assert_eq!(
        (sets[1][0].as_u64(), sets[1][1].as_u64()),
        (Some(1), Some(256))
    );
    assert_eq!(sets[2][0].as_u64(), Some(4));
    assert_eq!(sets[2][1].as_u64().unwrap() % 2, 0);
    // Threshold 0, debounce 1, cooldown 10: triggers at 0, 11, 22, ... wherever the error is positive.
    let triggered = v["counts"]["triggered"].as_u64().unwrap_or(0);
    assert!((1..=10).contains(&triggered), "{v}");
    assert_eq!(v["first"]["/kubm/monitor"]["threshold"], 0.0);

    // The stored run: one JSON message the official reader decodes.
    assert_eq!(v["counts"]["/kubm/run"], 1, "{v}");
    let run = &v["first"]["/kubm/run"];
    assert_eq!(run["encoding"], "json");
    assert_eq!(run["schema_encoding"], "jsonschema");
    assert_eq!(run["steps"], 100);
    assert_eq!(run["predicted_steps"], 100);
    assert_eq!(
        run["closed_loop"], false,
        "an export of a recording is a replay"
    );
    assert!(run["plans"].as_u64().unwrap() >= 1, "{run}");

    // kubm reads the annotated file like any recording, and its stored run.
    let rec = read_recording(&out, &ReadConfig::default()).unwrap();
    assert_eq!(rec.episodes.len(), 1);
    assert_eq!(rec.episodes[0].len(), 100);
    let stored = rec.runs[0].as_ref().expect("the stored run reads back");
    assert_eq!(stored.monitor.steps.len(), 100);
    assert_eq!(stored.threshold, 0.0);

    // The layout Foxglove and Lichtblick open it with: in a metadata record
    // and beside the file, valid against the layout schema, every panel
    // reading topics the file has.
    let layout: serde_json::Value = serde_json::from_str(&python("check_layout.py", &out)).unwrap();
    assert_eq!(
        layout["panels"],
        serde_json::json!(["Image", "Plot", "Plot", "RawMessages", "StateTransitions"]),
        "{layout}"
    );
    for topic in [
        "/kubm/camera/image/compressed",
        "/kubm/camera/annotations",
        "/kubm/monitor",
        "/kubm/joint_states",
        "/kubm/joint_commands",
        "/kubm/events",
    ] {
        assert!(
            layout["topics_read"]
                .as_array()
                .unwrap()
                .iter()
                .any(|t| t == topic),
            "{topic}: {layout}"
        );
    }
}

#[test]
fn png_and_mp4_exports_burn_the_overlays_in() {
    let dir = tempfile::tempdir().unwrap();
    let sample = common::sample_recording();
    let model = common::tiny_model(dir.path());
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let pngs = dir.path().join("frames");
    let msg = common::ok(&[
        "export",
        "--format",
        "png",
        "--model",
        &s(&model),
        "--data",
        &s(&sample),
        "--episode",
        "0",
        "--out",
        &s(&pngs),
    ]);
    assert!(msg.contains("wrote 100 annotated frames"), "{msg}");
    // The predicted points are drawn in orange where the model puts them.
    let vm = kubm::app::data::load_view_model(&model).unwrap();
    let rec = read_recording(&sample, &ReadConfig::default()).unwrap();
    let pred = kubm::app::data::predict(
        &vm,
        &kubm::monitor::MonitorConfig::default(),
        &rec.episodes[0],
    )
    .unwrap();
    let t = 30;
    let img = image::open(pngs.join(format!("frame_{t:04}.png")))
        .unwrap()
        .to_rgb8();
    assert_eq!(img.dimensions(), (160, 160 + kubm::viz::STRIP_PX));
    let orange = pred.points_px[t]
        .iter()
        .filter(|p| {
            let px = img.get_pixel(p[0].round() as u32, p[1].round() as u32).0;
            px[0] > 200 && (110..190).contains(&px[1]) && px[2] < 90
        })
        .count();
    assert!(orange > 200, "{orange} of 256 predicted points are orange");

    let mp4 = dir.path().join("episode.mp4");
    let msg = common::ok(&[
        "export",
        "--format",
        "mp4",
        "--model",
        &s(&model),
        "--data",
        &s(&sample),
        "--episode",
        "0",
        "--out",
        &s(&mp4),
    ]);
    assert!(msg.contains("100 frames at 20 fps"), "{msg}");
    let st = probe_video(&mp4);
    // Scaled up by a whole factor to at least 720 px tall.
    assert_eq!(
        (st["width"].as_u64(), st["height"].as_u64()),
        (Some(480), Some(720))
    );
    // The caption (step, time, error, threshold, monitor state) is written
    // in white on a dark box at the top left.
    let still = dir.path().join("still.png");
    let done = Command::new("ffmpeg")
        .args(["-y", "-loglevel", "error", "-ss", "1.0", "-i"])
        .arg(&mp4)
        .args(["-frames:v", "1"])
        .arg(&still)
        .status()
        .unwrap();
    assert!(done.success());
    let img = image::open(&still).unwrap().to_rgb8();
    let in_box = |white: bool| {
        (0..240u32)
            .flat_map(|x| (0..90u32).map(move |y| (x, y)))
            .filter(|&(x, y)| {
                let p = img.get_pixel(x, y).0;
                if white {
                    p.iter().all(|&c| c > 200)
                } else {
                    p.iter().all(|&c| c < 100)
                }
            })
            .count()
    };
    assert!(
        in_box(true) > 150,
        "no caption text: {} white pixels",
        in_box(true)
    );
    assert!(
        in_box(false) > 5000,
        "no caption box: {} dark pixels",
        in_box(false)
    );
}

/// The first video stream of `mp4` as ffprobe reports it; checks it is
/// H.264 with 100 frames.
fn probe_video(mp4: &Path) -> serde_json::Value {
    let probe = Command::new("ffprobe")
        .args(["-v", "error", "-count_frames", "-select_streams", "v:0"])
        .args([
            "-show_entries",
            "stream=codec_name,width,height,nb_read_frames",
        ])
        .args(["-of", "json"])
        .arg(mp4)
        .output()
        .expect("ffprobe runs (Debian package ffmpeg; ./check.sh installs it)");
    assert!(
        probe.status.success(),
        "{}",
        String::from_utf8_lossy(&probe.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&probe.stdout).unwrap();
    let st = v["streams"][0].clone();
    assert_eq!(st["codec_name"], "h264", "{v}");
    assert_eq!(st["nb_read_frames"], "100");
    st
}

#[test]
fn rollout_rrd_verifies_with_the_rerun_cli() {
    let dir = tempfile::tempdir().unwrap();
    let model = common::tiny_model(dir.path());
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let rrd = dir.path().join("rollout.rrd");
    let msg = common::ok(&[
        "rollout",
        "--model",
        &s(&model),
        "--seed",
        "3",
        "--scenario",
        "perturb",
        "--at",
        "10",
        "--steps",
        "30",
        "--threshold",
        "2",
        "--save-rrd",
        &s(&rrd),
    ]);
    assert!(msg.contains("relocate / perturb seed 3"), "{msg}");
    let printed = common::verified_rrd(&rrd);
    for entity in [
        "/camera/image",
        "/camera/tracked",
        "/camera/predicted",
        "/monitor/error",
        "/monitor/threshold",
        "/events",
        "/joints/base_x/plan",
        "/joints/base_x/executed",
        "/joints/right_j3/measured",
    ] {
        assert!(printed.contains(entity), "{entity} missing");
    }
    // A blueprint store travels with the recording.
    assert!(printed.contains("Blueprint"), "no blueprint");
    // Every time series view sets its legend: shown, in a corner, only on
    // the error view (error and threshold); the joint views' many series and
    // the one visible-point count go without.
    assert_eq!(
        printed.matches("/PlotLegend - data columns").count(),
        4,
        "{printed}"
    );
    assert_eq!(printed.matches("PlotLegend:corner").count(), 1, "{printed}");

    // The Rerun viewer renders it headless (Mesa's software Vulkan): the
    // camera view shows the simulator's table.
    let png = dir.path().join("rerun.png");
    let out = std::process::Command::new("rerun")
        .args(["--headless", "--window-size", "1280x800", "--screenshot-to"])
        .arg(&png)
        .arg(&rrd)
        .env("WGPU_BACKEND", "vulkan")
        .output()
        .expect("the rerun CLI (pip install rerun-sdk==0.36.3; ./check.sh installs it)");
    assert!(
        out.status.success(),
        "rerun --headless failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let img = image::open(&png).unwrap().to_rgb8();
    assert!(
        img.width() >= 1280 && img.height() >= 800,
        "{:?}",
        img.dimensions()
    );
    let table = img
        .pixels()
        .filter(|p| {
            let [r, g, b] = p.0;
            r.abs_diff(214) <= 6 && g.abs_diff(200) <= 6 && b.abs_diff(170) <= 6
        })
        .count();
    let share = table as f64 / f64::from(img.width() * img.height());
    assert!(
        share > 0.02,
        "the camera frame is not in the picture ({share:.4} of the pixels)"
    );
}

#[test]
fn recorded_episodes_go_to_rerun_with_the_replans() {
    let dir = tempfile::tempdir().unwrap();
    let model = common::tiny_model(dir.path());
    let sample = common::sample_recording();
    let s = |p: &Path| p.to_str().unwrap().to_string();
    // A threshold this low makes the monitor replan over the recording.
    let replay = dir.path().join("replay.rrd");
    let msg = common::ok(&[
        "rollout",
        "--model",
        &s(&model),
        "--data",
        &s(&sample),
        "--episode",
        "1",
        "--threshold",
        "0.5",
        "--save-rrd",
        &s(&replay),
    ]);
    assert!(msg.contains("episode 1 (replayed)"), "{msg}");
    let replans = common::replan_count(&msg);
    assert!(replans > 0, "{msg}");
    let printed = common::verified_rrd(&replay);
    for entity in [
        "/camera/image",
        "/camera/tracked",
        "/camera/replanned",
        "/joints/base_x/executed",
    ] {
        assert!(printed.contains(entity), "{entity} missing");
    }
    // The export writes the same kind of file; without --replan, one plan only.
    let exported = dir.path().join("export.rrd");
    let msg = common::ok(&[
        "export",
        "--format",
        "rrd",
        "--model",
        &s(&model),
        "--data",
        &s(&sample),
        "--episode",
        "1",
        "--threshold",
        "0.5",
        "--out",
        &s(&exported),
    ]);
    assert!(msg.contains("100 steps, 0 replans"), "{msg}");
    let printed = common::verified_rrd(&exported);
    assert!(printed.contains("/camera/predicted"));
    assert!(!printed.contains("/camera/replanned"));
    // Bad input names the file.
    let err = common::fails(&[
        "rollout",
        "--model",
        &s(&model),
        "--data",
        &s(&sample),
        "--episode",
        "7",
        "--save-rrd",
        &s(&replay),
    ]);
    assert!(
        err.contains("episode 7 does not exist (the file has 2)"),
        "{err}"
    );
}

#[test]
fn demo_without_a_display_writes_mcap_mp4_and_rrd_and_caches_the_model() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let cache = dir.path().join("cache");
    let run = || {
        let o = Command::new(env!("CARGO_BIN_EXE_kubm"))
            .args(["demo", "--demos", "4", "--epochs", "2", "--cache"])
            .arg(&cache)
            .arg("--out")
            .arg(&out)
            .env_remove("DISPLAY")
            .env_remove("WAYLAND_DISPLAY")
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        (
            String::from_utf8(o.stdout).unwrap(),
            String::from_utf8(o.stderr).unwrap(),
        )
    };
    let (stdout, stderr) = run();
    assert!(
        stderr.contains("generated 4 open demonstrations"),
        "{stderr}"
    );
    assert!(stderr.contains("open / perturb seed 1000"), "{stderr}");
    assert!(
        stdout.contains("no display (DISPLAY is not set)"),
        "{stdout}"
    );
    for name in ["rollout.mcap", "rollout.rrd", "rollout.mp4"] {
        assert!(
            stdout.contains(&format!("{}", out.join(name).display())),
            "{name}: {stdout}"
        );
    }
    // The run reads back as one 100-step closed-loop episode with its overlays.
    let rec = read_recording(&out.join("rollout.mcap"), &ReadConfig::default()).unwrap();
    assert_eq!(rec.episodes.len(), 1);
    assert_eq!(rec.episodes[0].len(), 100);
    assert_eq!(
        rec.episodes[0].meta.events.len(),
        1,
        "the perturbation is recorded"
    );
    let printed = common::verified_rrd(&out.join("rollout.rrd"));
    assert!(printed.contains("/camera/predicted"));
    probe_video(&out.join("rollout.mp4"));
    // A second run uses the cached model.
    let (_, stderr) = run();
    assert!(stderr.contains("using the cached model"), "{stderr}");
}

#[test]
fn a_bag_of_several_episodes_is_cut_merged_and_described_by_its_topic_map() {
    let dir = tempfile::tempdir().unwrap();
    let bag = dir.path().join("three.mcap");
    python_with("write_bag.py", &bag, &["--episodes", "3"]);
    let single = dir.path().join("one.mcap");
    python("write_bag.py", &single);
    std::fs::write(
        dir.path().join("arm3.urdf"),
        r#"<?xml version="1.0"?>
<robot name="arm3">
  <link name="base"/>
  <joint name="shoulder" type="revolute">
    <parent link="base"/><child link="l1"/>
    <limit lower="-1.5" upper="1.5" effort="10" velocity="2"/>
  </joint>
  <joint name="elbow" type="prismatic"><limit lower="-2.0" upper="0.5"/></joint>
  <joint name="wrist" type="continuous"><limit effort="3" velocity="1"/></joint>
  <joint name="tool" type="fixed"/>
</robot>"#,
    )
    .unwrap();
    let map = |segment: &str| {
        let path = dir.path().join("topics.toml");
        std::fs::write(
            &path,
            format!(
                r#"
[topics]
joint_states = "/robot/joint_states"
joint_commands = "/robot/joint_commands"
image = "/cam/color/image/compressed"
camera_info = "/cam/color/camera_info"

[episode]
task = "pour"
robot = "arm3"
goal = [0.2, -0.1]
success = true
urdf = "arm3.urdf"
limits = {{ wrist = [-3.0, 3.0] }}

[segment]
{segment}

[[episodes]]
index = 2
split = "test"
success = false
seed = 77
goal = [0.5, 0.5]
"#
            ),
        )
        .unwrap();
        path
    };
    // The three rules cut the bag alike: 2 s gaps, a marker before each
    // episode, or the episodes' own time spans.
    for segment in [
        "gap_secs = 1.0",
        "marker_topic = \"/episode_start\"",
        "ranges_secs = [[0.0, 1.1], [3.2, 4.3], [6.4, 7.5]]",
    ] {
        let cfg = ReadConfig::load(&map(segment)).unwrap();
        let rec = read_recording(&bag, &cfg).unwrap();
        assert_eq!(rec.episodes.len(), 3, "{segment}");
        for (k, e) in rec.episodes.iter().enumerate() {
            assert_eq!(e.len(), 12, "{segment}: episode {k}");
            // write_bag.py: shoulder = 0.01 i + episode.
            assert!(
                (e.q.row(0)[0] - k as f64).abs() < 1e-12,
                "{segment}: episode {k}"
            );
            let limits: Vec<(Option<f64>, Option<f64>)> =
                e.meta.joints.iter().map(|j| (j.lower, j.upper)).collect();
            assert_eq!(
                limits,
                [
                    (Some(-1.5), Some(1.5)),
                    (Some(-2.0), Some(0.5)),
                    (Some(-3.0), Some(3.0))
                ],
                "URDF limits, the topic map's over them"
            );
        }
        let (e1, e2) = (&rec.episodes[1].meta, &rec.episodes[2].meta);
        assert_eq!(
            (e1.split, e1.success, e1.seed),
            (kubm::recording::Split::Train, true, 1)
        );
        assert_eq!(e1.goal.as_deref(), Some(&[0.2, -0.1][..]));
        assert_eq!(
            (e2.split, e2.success, e2.seed),
            (kubm::recording::Split::Test, false, 77)
        );
        assert_eq!(e2.goal.as_deref(), Some(&[0.5, 0.5][..]));
    }

    // Goals from a topic (std_msgs/Float64MultiArray): the last message at or
    // before an episode's start, over the topic map's default and under an
    // [[episodes]] entry's own.
    let cfg_path = map("marker_topic = \"/episode_start\"");
    let text = std::fs::read_to_string(&cfg_path)
        .unwrap()
        .replace("[topics]\n", "[topics]\ngoal = \"/goal\"\n");
    std::fs::write(&cfg_path, text).unwrap();
    let rec = read_recording(&bag, &ReadConfig::load(&cfg_path).unwrap()).unwrap();
    let goals: Vec<Vec<f64>> = rec
        .episodes
        .iter()
        .map(|e| e.meta.goal.clone().unwrap())
        .collect();
    assert_eq!(goals, [vec![0.0, -0.2], vec![0.0, -0.2], vec![0.5, 0.5]]);

    // `kubm merge`: bags recorded at the same wall-clock times follow each
    // other in the merged recording, which reads back episode for episode.
    let cfg_path = map("gap_secs = 1.0");
    let merged = dir.path().join("merged.mcap");
    let printed = common::ok(&[
        "merge",
        common::s(&single),
        common::s(&bag),
        "--topic-map",
        common::s(&cfg_path),
        "--out",
        common::s(&merged),
    ]);
    assert!(
        printed.contains("merged 4 episodes from 2 files"),
        "{printed}"
    );
    let rec = read_recording(&merged, &ReadConfig::default()).unwrap();
    assert!(rec.native);
    assert_eq!(rec.episodes.len(), 4);
    assert!((rec.episodes[3].q.row(0)[0] - 2.0).abs() < 1e-12);
    assert_eq!(rec.episodes[3].meta.split, kubm::recording::Split::Test);
    for w in rec.episodes.windows(2) {
        assert!(w[0].stamps_ns.last() < w[1].stamps_ns.first());
    }
    let info = common::ok(&["info", common::s(&merged)]);
    assert!(info.contains("success 3/4"), "{info}");

    // Bad topic maps are refused at load, naming the key and what it expects.
    for (segment, expect) in [
        ("gap_secs = -1.0", "gap_secs: expected a positive number"),
        (
            "gap_secs = 1.0\nmarker_topic = \"/x\"",
            "give one of gap_secs, marker_topic and ranges_secs",
        ),
        (
            "ranges_secs = [[2.0, 1.0]]",
            "ranges_secs[0]: expected [start, end]",
        ),
    ] {
        let err = ReadConfig::load(&map(segment)).unwrap_err().to_string();
        assert!(err.contains("topics.toml") && err.contains(expect), "{err}");
    }
    for (text, expect) in [
        (
            "[episode]\nlimits = { wrist = [nan, 1.0] }\n",
            "limits.wrist: expected finite",
        ),
        (
            "[episode]\nlimits = { wrist = [1.0, -1.0] }\n",
            "lower <= upper",
        ),
        (
            "[episode]\ngoal = [inf]\n",
            "goal: expected a non-empty list of finite numbers",
        ),
        ("[episode]\ngoal = []\n", "goal: expected a non-empty list"),
        (
            "[segment]\ngap_secs = nan\n",
            "gap_secs: expected a positive number",
        ),
        (
            "[[episodes]]\nindex = 1\n[[episodes]]\nindex = 1\n",
            "index 1 is given twice",
        ),
    ] {
        let err = ReadConfig::from_toml(text, Path::new("nan.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("nan.toml") && err.contains(expect),
            "{text}: {err}"
        );
    }
    let cfg = ReadConfig::load(&map("ranges_secs = [[20.0, 21.0]]")).unwrap();
    let err = read_recording(&bag, &cfg).unwrap_err().to_string();
    assert!(
        err.contains("no steps there") && err.contains("three.mcap"),
        "{err}"
    );
    let cfg = ReadConfig::load(&map("marker_topic = \"/nothing\"")).unwrap();
    let err = read_recording(&bag, &cfg).unwrap_err().to_string();
    assert!(
        err.contains("/nothing") && err.contains("episode markers"),
        "{err}"
    );
    std::fs::write(
        dir.path().join("arm3.urdf"),
        r#"<robot><joint name="shoulder" type="revolute"><limit lower="1" upper="-1"/></joint></robot>"#,
    )
    .unwrap();
    let err = ReadConfig::load(&map("")).unwrap_err().to_string();
    assert!(
        err.contains("arm3.urdf") && err.contains("expected lower <= upper"),
        "{err}"
    );
}

/// The error plot's legend goes where the error and threshold leave room.
#[test]
fn the_error_legend_takes_the_freest_corner() {
    use kubm::viz::rerun_log::legend_corner;
    use rerun::external::re_sdk_types::blueprint::components::Corner2D;
    // Low at first, rising after a perturbation: top left is free.
    let rising: Vec<Option<f64>> = (0..100)
        .map(|t| Some(if t < 50 { 1.0 } else { 20.0 }))
        .collect();
    assert_eq!(legend_corner(&rising, 5.0), Corner2D::LeftTop);
    // High at first, low after a replan: top right is free.
    let falling: Vec<Option<f64>> = rising.iter().rev().copied().collect();
    assert_eq!(legend_corner(&falling, 5.0), Corner2D::RightTop);
    // Low, then rising to under a high threshold: the top is the
    // threshold's line, the bottom left the early error; bottom right is free.
    assert_eq!(legend_corner(&rising, 25.0), Corner2D::RightBottom);
    // Nothing known yet (a live stream), or no finite error: top left.
    assert_eq!(legend_corner(&[], f64::NAN), Corner2D::LeftTop);
    assert_eq!(legend_corner(&[None, None], f64::NAN), Corner2D::LeftTop);
}
