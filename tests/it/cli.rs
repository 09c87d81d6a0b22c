//! The `kubm` command line, run as a user would: generate, summarise, import
//! tracks, and fail clearly on bad input.

use std::path::{Path, PathBuf};

use crate::common::{fails, kubm, ok, s};

fn npy(shape: &[usize], descr: &str, body: Vec<u8>) -> Vec<u8> {
    kubm::recording::npy::encode_npy(descr, shape, &body)
}

fn tracks_npy(t: usize, n: usize) -> Vec<u8> {
    let body = (0..t * n * 2)
        .flat_map(|i| (10.0 + (i % 97) as f32 * 0.5).to_le_bytes())
        .collect();
    npy(&[1, t, n, 2], "<f4", body)
}

#[test]
fn generate_then_info() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("open.mcap");
    let msg = ok(&[
        "sim",
        "generate",
        "--task",
        "open",
        "--episodes",
        "3",
        "--steps",
        "40",
        "--test-fraction",
        "0.34",
        "--image-size",
        "96",
        "--out",
        s(&out),
    ]);
    assert!(msg.contains("wrote 3 episodes of open"), "{msg}");
    // stderr is a pipe here: progress comes as plain lines, not a bar.
    let again = kubm(&[
        "sim",
        "generate",
        "--task",
        "open",
        "--episodes",
        "3",
        "--steps",
        "40",
        "--image-size",
        "96",
        "--out",
        s(&dir.path().join("again.mcap")),
    ]);
    let progress = String::from_utf8_lossy(&again.stderr);
    assert!(
        progress.contains("sim open: 3/3 (100%) after"),
        "{progress}"
    );
    assert!(progress.contains("sim open: done, 3 in"), "{progress}");
    assert!(
        !progress.contains('\r') && !progress.contains("\u{1b}["),
        "no terminal codes: {progress:?}"
    );
    let info = ok(&["info", s(&out), "--episodes"]);
    for needle in [
        "episodes: 3",
        "steps: 120",
        "task open: 3 episodes (2 train, 1 test)",
        "base_yaw",
        "right_j3",
        "camera: 96x96 px",
        "/kubm/joint_commands",
        "sensor_msgs/msg/CompressedImage",
        "kubm_msgs/msg/TrackedPoints",
        "made by: kubm sim generate --task open --episodes 3",
    ] {
        assert!(info.contains(needle), "`{needle}` missing from:\n{info}");
    }
    assert!(
        ok(&[
            "--quiet",
            "sim",
            "generate",
            "--task",
            "relocate",
            "--episodes",
            "1",
            "--steps",
            "5",
            "--out",
            s(&out)
        ])
        .is_empty()
    );
}

#[test]
fn bad_input_fails_with_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing.mcap");
    let err = fails(&["info", s(&missing)]);
    assert!(err.contains("missing.mcap"), "{err}");

    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"this is not an mcap file at all").unwrap();
    let err = fails(&["info", s(&junk)]);
    assert!(err.contains("junk.mcap") && err.contains("MCAP"), "{err}");

    let err = fails(&["sim", "generate", "--task", "juggle", "--out", s(&junk)]);
    assert!(err.contains("juggle") && err.contains("relocate"), "{err}");
    let err = fails(&[
        "sim",
        "generate",
        "--task",
        "open",
        "--perturb",
        "goal@3",
        "--out",
        s(&junk),
    ]);
    assert!(err.contains("no goal"), "{err}");
    // Nothing was written over the junk file.
    assert_eq!(
        std::fs::read(&junk).unwrap(),
        b"this is not an mcap file at all"
    );
}

/// Points from a tracker that lists them in no spatial order: `--grid-order`
/// puts neighbouring points in neighbouring grid cells, the same permutation
/// at every step.
#[test]
fn import_tracks_can_put_points_in_grid_order() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec.mcap");
    ok(&[
        "sim",
        "generate",
        "--task",
        "open",
        "--episodes",
        "1",
        "--steps",
        "6",
        "--image-size",
        "160",
        "--out",
        s(&rec),
    ]);
    // A 32 x 8 patch of points 2 px apart, listed in a scrambled order,
    // moving 1 px right per step.
    let (t_len, n) = (6, 256);
    let scrambled: Vec<usize> = (0..n).map(|k| (k * 77 + 13) % n).collect();
    let at = |t: usize, k: usize| {
        let j = scrambled[k];
        [
            30.0 + 2.0 * (j % 32) as f32 + t as f32,
            60.0 + 2.0 * (j / 32) as f32,
        ]
    };
    let body = (0..t_len)
        .flat_map(|t| (0..n).flat_map(move |k| at(t, k)))
        .flat_map(f32::to_le_bytes)
        .collect();
    let tracks = dir.path().join("tracks.npy");
    std::fs::write(&tracks, npy(&[t_len, n, 2], "<f4", body)).unwrap();
    let neighbour_px = |path: &Path| {
        let r = kubm::recording::read_recording(path, &Default::default()).unwrap();
        let tr = r.episodes[0].tracks.clone().unwrap();
        let mut worst = 0.0f32;
        for t in 0..t_len {
            let p = tr.points_at(t);
            let mean = (0..n)
                .filter(|k| k % 16 != 15)
                .map(|k| (p[k][0] - p[k + 1][0]).hypot(p[k][1] - p[k + 1][1]))
                .sum::<f32>()
                / 240.0;
            worst = worst.max(mean);
        }
        (worst, tr.points_at(0)[0], tr.points_at(5)[0])
    };
    for (flag, expect_sorted) in [(false, false), (true, true)] {
        let out = dir.path().join(format!("out_{flag}.mcap"));
        let mut args = vec![
            "import-tracks",
            "--recording",
            s(&rec),
            "--tracks",
            s(&tracks),
            "--out",
            s(&out),
        ];
        if flag {
            args.push("--grid-order");
        }
        let printed = ok(&args);
        // Out of order without the flag: the command says so and names it.
        assert_eq!(printed.contains("pass --grid-order"), !flag, "{printed}");
        let (mean_px, first, last) = neighbour_px(&out);
        if expect_sorted {
            // Along the 32-point rows: 2 px apart (one row wraps at 16).
            assert!(mean_px < 3.0, "neighbours {mean_px} px apart");
            // The same point at step 0 and 5: 5 px to the right.
            assert_eq!(first, [30.0, 60.0]);
            assert_eq!(last, [35.0, 60.0]);
        } else {
            assert!(mean_px > 10.0, "scrambled neighbours {mean_px} px apart");
        }
    }
}

#[test]
fn import_tracks_attaches_and_checks_shapes() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec.mcap");
    ok(&[
        "sim",
        "generate",
        "--task",
        "reorient",
        "--episodes",
        "2",
        "--steps",
        "12",
        "--image-size",
        "64",
        "--out",
        s(&rec),
    ]);

    let tracks = dir.path().join("tracks.npy");
    std::fs::write(&tracks, tracks_npy(12, 32)).unwrap();
    let vis = dir.path().join("visibility.npy");
    std::fs::write(
        &vis,
        npy(
            &[12, 32],
            "|b1",
            (0..12 * 32).map(|i| u8::from(i % 3 != 0)).collect(),
        ),
    )
    .unwrap();
    let out = dir.path().join("out.mcap");
    let msg = ok(&[
        "import-tracks",
        "--recording",
        s(&rec),
        "--episode",
        "1",
        "--tracks",
        s(&tracks),
        "--visibility",
        s(&vis),
        "--out",
        s(&out),
    ]);
    assert!(
        msg.contains("attached 32 points x 12 steps to episode 1"),
        "{msg}"
    );
    let info = ok(&["info", s(&out), "--episodes"]);
    let lines: Vec<&str> = info.lines().filter(|l| l.contains("reorient  ")).collect();
    assert_eq!(lines.len(), 2, "{info}");
    assert!(
        lines[0].trim_end().ends_with("256"),
        "episode 0 keeps its 256 points: {}",
        lines[0]
    );
    assert!(
        lines[1].contains(" 32"),
        "episode 1 has the imported 32 points: {}",
        lines[1]
    );

    // Wrong number of steps.
    let short = dir.path().join("short.npy");
    std::fs::write(&short, tracks_npy(11, 32)).unwrap();
    let err = fails(&[
        "import-tracks",
        "--recording",
        s(&rec),
        "--tracks",
        s(&short),
        "--out",
        s(&out),
    ]);
    assert!(
        err.contains("short.npy") && err.contains("11 steps") && err.contains("12 steps"),
        "{err}"
    );
    // Wrong shape.
    let bad = dir.path().join("bad.npy");
    std::fs::write(&bad, npy(&[12, 32, 3], "<f4", vec![0; 12 * 32 * 3 * 4])).unwrap();
    let err = fails(&[
        "import-tracks",
        "--recording",
        s(&rec),
        "--tracks",
        s(&bad),
        "--out",
        s(&out),
    ]);
    assert!(
        err.contains("bad.npy") && err.contains("[T, N, 2]") && err.contains("[12, 32, 3]"),
        "{err}"
    );
    // Visibility that does not match.
    let err = fails(&[
        "import-tracks",
        "--recording",
        s(&rec),
        "--tracks",
        s(&tracks),
        "--visibility",
        s(&short),
        "--out",
        s(&out),
    ]);
    assert!(
        err.contains("short.npy") && err.contains("visibility"),
        "{err}"
    );
    // NaN in the tracks.
    let mut body: Vec<u8> = (0..12 * 32 * 2)
        .flat_map(|_| 1.0f32.to_le_bytes())
        .collect();
    body[40..44].copy_from_slice(&f32::NAN.to_le_bytes());
    let nan = dir.path().join("nan.npy");
    std::fs::write(&nan, npy(&[12, 32, 2], "<f4", body)).unwrap();
    let err = fails(&[
        "import-tracks",
        "--recording",
        s(&rec),
        "--tracks",
        s(&nan),
        "--out",
        s(&out),
    ]);
    assert!(err.contains("nan.npy") && err.contains("finite"), "{err}");
    // Episode out of range.
    let err = fails(&[
        "import-tracks",
        "--recording",
        s(&rec),
        "--episode",
        "7",
        "--tracks",
        s(&tracks),
        "--out",
        s(&out),
    ]);
    assert!(
        err.contains("--episode 7") && err.contains("2 episodes"),
        "{err}"
    );
}

#[test]
fn help_has_examples() {
    for cmd in [
        &["sim", "generate", "--help"][..],
        &["info", "--help"],
        &["import-tracks", "--help"],
    ] {
        let h = ok(cmd);
        assert!(h.contains("Examples:"), "{cmd:?}: {h}");
    }
}

fn samples() -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("recordings");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    v.sort();
    v
}

/// The committed samples record the command that made them; running it again
/// must give the same bytes.
#[test]
fn committed_samples_regenerate_byte_for_byte() {
    let files = samples();
    assert_eq!(files.len(), 3, "one sample per task in recordings/");
    let dir = tempfile::tempdir().unwrap();
    for f in files {
        let rec = kubm::recording::read_recording(&f, &Default::default()).unwrap();
        let cmd = rec
            .info
            .get("generator")
            .expect("generator recorded")
            .clone();
        let args: Vec<&str> = cmd.split_whitespace().collect();
        assert_eq!(&args[..3], ["kubm", "sim", "generate"]);
        let out = dir.path().join(f.file_name().unwrap());
        let mut full: Vec<&str> = args[1..].to_vec();
        full.extend(["--quiet", "--out", s(&out)]);
        ok(&full);
        let a = std::fs::read(&f).unwrap();
        let b = std::fs::read(&out).unwrap();
        assert!(
            a == b,
            "{} does not regenerate byte for byte ({} vs {} bytes)",
            f.display(),
            a.len(),
            b.len()
        );
    }
}

/// A small recording (no frames) and a small model trained on it.
struct Setup {
    task: &'static str,
    episodes: &'static str,
    steps: &'static str,
    test_fraction: &'static str,
}

impl Setup {
    /// Returns the recording, the model folder and what `kubm train` printed.
    fn train(&self, dir: &Path, toml: &str, extra: &[&str]) -> (PathBuf, PathBuf, String) {
        let rec = dir.join(format!("{}.mcap", self.task));
        let generate = [
            "sim",
            "generate",
            "--task",
            self.task,
            "--episodes",
            self.episodes,
            "--steps",
            self.steps,
        ];
        ok(&[
            &generate[..],
            &[
                "--no-frames",
                "--test-fraction",
                self.test_fraction,
                "--out",
                s(&rec),
            ],
        ]
        .concat());
        let cfg = dir.join("train.toml");
        std::fs::write(&cfg, toml).unwrap();
        let model = dir.join("model");
        let train = [
            "train",
            "--config",
            s(&cfg),
            "--data",
            s(&rec),
            "--out",
            s(&model),
        ];
        let msg = ok(&[&train[..], extra].concat());
        (rec, model, msg)
    }
}

#[test]
fn train_then_plan() {
    let dir = tempfile::tempdir().unwrap();
    let setup = Setup {
        task: "open",
        episodes: "4",
        steps: "30",
        test_fraction: "0.25",
    };
    let toml = "[kubm]\nhidden = [32]\nlift_dim = 16\n[flow_ae]\nbatch_size = 32\nmust_beat_mean_frame = false\n";
    let extra = [
        "--epochs",
        "3",
        "--ae-epochs",
        "3",
        "--horizon",
        "5",
        "--seed",
        "2",
    ];
    let (rec, model, msg) = setup.train(dir.path(), toml, &extra);
    assert!(msg.contains("trained on 3 demos (1 validation)"), "{msg}");
    for f in [
        "model.json",
        "kubm.safetensors",
        "flow_ae.safetensors",
        "train_log.csv",
        "flow_ae_log.csv",
    ] {
        assert!(model.join(f).exists(), "{f} missing");
    }
    let log = std::fs::read_to_string(model.join("train_log.csv")).unwrap();
    assert_eq!(log.lines().count(), 4, "header + 3 epochs:\n{log}");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(model.join("model.json")).unwrap()).unwrap();
    assert_eq!(meta["seed"], 2);
    assert_eq!(meta["kubm"]["horizon"], 5);
    assert_eq!(meta["d_z"], 9 + 128 + 16);

    let out = kubm(&[
        "plan",
        "--model",
        s(&model),
        "--episode",
        &format!("{}:3", s(&rec)),
        "--horizon",
        "40",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let csv = String::from_utf8(out.stdout).unwrap();
    assert_eq!(csv.lines().count(), 41);
    assert!(csv.starts_with("step,plan_base_x,"));
    let points = dir.path().join("points.csv");
    ok(&[
        "plan",
        "--model",
        s(&model),
        "--episode",
        &format!("{}:3", s(&rec)),
        "--horizon",
        "5",
        "--points-out",
        s(&points),
        "--out",
        s(&dir.path().join("p.csv")),
    ]);
    let pts = std::fs::read_to_string(&points).unwrap();
    assert_eq!(pts.lines().count(), 1 + 5 * 256);
    assert!(String::from_utf8_lossy(&out.stderr).contains("action RMSE"));

    // The KODex baseline on the same data, with the K-UBM's flow features.
    let kodex = dir.path().join("kodex");
    let msg = ok(&[
        "train-kodex",
        "--data",
        s(&rec),
        "--flow-model",
        s(&model),
        "--lift",
        "v1",
        "--out",
        s(&kodex),
    ]);
    assert!(
        msg.contains("fitted KODex V1") && msg.contains("90 pairs from 3 demos"),
        "{msg}"
    );
    let csv = ok(&[
        "plan",
        "--model",
        s(&kodex),
        "--episode",
        &format!("{}:0", s(&rec)),
        "--horizon",
        "12",
    ]);
    assert_eq!(csv.lines().count(), 13);
    let report = ok(&["eval-open-loop", "--model", s(&kodex), "--data", s(&rec)]);
    assert!(
        report.contains("mean action RMSE") && report.contains("over 1 episodes"),
        "{report}"
    );
    let err = fails(&[
        "train-kodex",
        "--data",
        s(&rec),
        "--lift",
        "v9",
        "--out",
        s(&kodex),
    ]);
    assert!(err.contains("v9"), "{err}");

    let err = fails(&[
        "plan",
        "--model",
        s(&dir.path().join("nope")),
        "--episode",
        &format!("{}:0", s(&rec)),
    ]);
    assert!(err.contains("nope") && err.contains("model.json"), "{err}");
    let err = fails(&[
        "plan",
        "--model",
        s(&model),
        "--episode",
        "just_a_file.mcap",
    ]);
    assert!(err.contains("FILE:INDEX"), "{err}");
    let err = fails(&[
        "train",
        "--data",
        s(&rec),
        "--out",
        s(&model),
        "--features",
        "pixels",
    ]);
    assert!(err.contains("pixels"), "{err}");
}

/// Three relocate episodes of `steps` (one of them test) and a tiny K-UBM
/// trained on them for 2 epochs, with `kubm` lines added to its `[kubm]`
/// config: the recording and the model folder.
fn tiny_relocate(dir: &Path, steps: &'static str, kubm: &str) -> (PathBuf, PathBuf) {
    let setup = Setup {
        task: "relocate",
        episodes: "3",
        steps,
        test_fraction: "0.34",
    };
    let toml = format!(
        "[kubm]\nhidden = [16]\nlift_dim = 8\nhorizon = 4\n{kubm}[flow_ae]\nbatch_size = 16\nmust_beat_mean_frame = false\n"
    );
    let (rec, model, _) = setup.train(dir, &toml, &["--epochs", "2", "--ae-epochs", "2"]);
    (rec, model)
}

#[test]
fn eval_open_loop_reports_and_writes_csv() {
    let dir = tempfile::tempdir().unwrap();
    let (rec, model) = tiny_relocate(dir.path(), "24", "");
    let out = dir.path().join("eval");
    let report = ok(&[
        "eval-open-loop",
        "--model",
        s(&model),
        "--data",
        s(&rec),
        "--out",
        s(&out),
    ]);
    assert!(
        report.contains("mean action RMSE") && report.contains("over 1 episodes"),
        "{report}"
    );
    assert!(
        report.contains("spectral radius") && report.contains("100%"),
        "{report}"
    );
    let png = image::open(out.join("curves.png")).unwrap();
    assert_eq!((png.width(), png.height()), (1000, 420));
    let curves = std::fs::read_to_string(out.join("curves.csv")).unwrap();
    assert_eq!(curves.lines().count(), 12);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(
        json["episodes"][0]["point_rmse_px"]
            .as_array()
            .unwrap()
            .len(),
        11
    );
    assert_eq!(
        json["eigenvalues"].as_array().unwrap().len(),
        9 + 128 + 2 + 8
    );
    // Per joint: the squared joint errors average to the action RMSE's square.
    let joints = std::fs::read_to_string(out.join("joints.csv")).unwrap();
    let rows: Vec<Vec<&str>> = joints
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert_eq!(rows.len(), 9, "{joints}");
    assert_eq!(rows[0][0], "base_x");
    let mean_sq = rows
        .iter()
        .map(|r| r[1].parse::<f64>().unwrap().powi(2))
        .sum::<f64>()
        / 9.0;
    let action = json["mean_action_rmse"].as_f64().unwrap();
    assert!(
        (mean_sq.sqrt() - action).abs() < 1e-9 * action.max(1.0),
        "{joints} vs {action}"
    );
    assert!(report.contains("mean_error"), "{report}");
    let err = fails(&[
        "eval-open-loop",
        "--model",
        s(&model),
        "--data",
        s(&rec),
        "--split",
        "val",
    ]);
    assert!(err.contains("val"), "{err}");
}

/// The viewer on `rec` with `model`, its model-health panel open, after one frame.
fn health_panel(rec: &Path, model: &Path) -> egui_kittest::Harness<'static, kubm::app::ViewerApp> {
    let session = kubm::app::data::load_session(
        &[rec.to_path_buf()],
        Some(model),
        &kubm::monitor::MonitorConfig::default(),
    )
    .unwrap();
    let state = kubm::app::UiState {
        show_health: true,
        ..kubm::app::UiState::default()
    };
    let mut h = egui_kittest::Harness::builder()
        .with_size(egui::Vec2::new(1280.0, 800.0))
        .build_ui_state(
            |ui, app: &mut kubm::app::ViewerApp| app.show(ui),
            kubm::app::ViewerApp::with_session(state, Some(session)),
        );
    h.run();
    h
}

#[test]
fn refit_koopman_is_the_least_squares_k_on_the_trained_lift() {
    let dir = tempfile::tempdir().unwrap();
    let (rec, model) = tiny_relocate(dir.path(), "30", "koopman_refit = \"off\"\n");
    let out = dir.path().join("refit");
    let said = ok(&[
        "refit-koopman",
        "--model",
        s(&model),
        "--data",
        s(&rec),
        "--out",
        s(&out),
    ]);
    assert!(
        said.contains("on 2 train demos") && said.contains(", 60 pairs"),
        "{said}"
    );
    // A model folder like any other: it loads (manifest checked), records the
    // refit, keeps the lift and the autoencoder, and plans.
    let (a, b) = (
        kubm::model::load_model(&model).unwrap(),
        kubm::model::load_model(&out).unwrap(),
    );
    let r = b.meta.koopman_refit.as_ref().unwrap();
    assert_eq!((r.pairs, r.ridge), (60, 1e-6));
    for name in ["lift.0.weight", "lift.2.bias", "encoder.0.weight"] {
        assert_eq!(a.values(name).unwrap(), b.values(name).unwrap(), "{name}");
    }
    assert!(
        std::fs::read_to_string(out.join("train_log.csv"))
            .unwrap()
            .lines()
            .count()
            == 3
    );
    ok(&["eval-open-loop", "--model", s(&out), "--data", s(&rec)]);
    // The viewer's health panel says the loss curve is the trained K's.
    use egui_kittest::kittest::Queryable;
    health_panel(&rec, &out).get_by_label_contains("K refitted by least squares on 60 pairs");

    // Least squares: over the train episodes' state pairs, the refitted K's
    // one-step residual is below the trained K's and rises when K moves.
    let planner = kubm::plan::Planner::from_model(&a).unwrap();
    let refit = kubm::plan::Planner::from_model(&b).unwrap();
    let rec_read = kubm::recording::read_recording(&rec, &Default::default()).unwrap();
    let mut pairs = Vec::new();
    for ep in rec_read
        .episodes
        .iter()
        .filter(|e| e.meta.split == kubm::recording::Split::Train)
    {
        // The modified data set: xi_0 = [q_0, phi_0], xi_{t+1} = [a_t, phi_t].
        let mut prev: Option<nalgebra::DVector<f32>> = None;
        for t in 0..=ep.len() {
            let q: Vec<f32> = if t == 0 { ep.q.row(0) } else { ep.a.row(t - 1) }
                .iter()
                .map(|&v| v as f32)
                .collect();
            let frame = t.saturating_sub(1);
            let phi = planner
                .flow_feature(ep.tracks.as_ref().unwrap().points_at(frame))
                .unwrap();
            let goal: Vec<f32> = ep.meta.goal.iter().flatten().map(|&g| g as f32).collect();
            let z = planner.latent(&planner.behavioral_state(&q, &phi, &goal));
            if let Some(p) = prev.replace(z.clone()) {
                pairs.push((p, z));
            }
        }
    }
    assert!(!pairs.is_empty());
    let residual = |k: &nalgebra::DMatrix<f32>| -> f64 {
        pairs
            .iter()
            .map(|(z0, z1)| f64::from((k * z0 - z1).norm_squared()))
            .sum()
    };
    let (k_trained, k_refit) = (planner.koopman().clone(), refit.koopman().clone());
    let best = residual(&k_refit);
    assert!(
        best < residual(&k_trained),
        "{best} vs {}",
        residual(&k_trained)
    );
    let mut rng = kubm::rng::Rng::new(7);
    for _ in 0..5 {
        let e = nalgebra::DMatrix::<f32>::from_fn(k_refit.nrows(), k_refit.ncols(), |_, _| {
            1e-3 * rng.uniform(-0.5, 0.5) as f32
        });
        assert!(
            residual(&(&k_refit + e)) > best,
            "the refit is not a minimum"
        );
    }

    // The training option does the same refit after training: the same seed
    // gives the same lift, so the same K.
    let dir2 = tempfile::tempdir().unwrap();
    let (_, trained) = tiny_relocate(
        dir2.path(),
        "30",
        "koopman_refit = true\nkoopman_refit_ridges = [1e-6]\n",
    );
    let c = kubm::model::load_model(&trained).unwrap();
    assert_eq!(c.meta.koopman_refit.as_ref().map(|r| r.pairs), Some(60));
    let (kc, kb) = (
        c.values("koopman.weight").unwrap(),
        b.values("koopman.weight").unwrap(),
    );
    let scale = kb.iter().fold(1.0f32, |m, v| m.max(v.abs()));
    let worst = kc
        .iter()
        .zip(&kb)
        .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
    assert!(
        worst < 1e-3 * scale,
        "K of the training option differs by {worst} (scale {scale})"
    );
    assert_ne!(
        c.values("koopman.weight").unwrap(),
        a.values("koopman.weight").unwrap()
    );

    // Bad input: a negative ridge; data whose states are not the model's.
    let err = fails(&[
        "refit-koopman",
        "--model",
        s(&model),
        "--data",
        s(&rec),
        "--ridge=-1",
        "--out",
        s(&dir.path().join("x")),
    ]);
    assert!(err.contains("ridge -1"), "{err}");
    let other = dir.path().join("open.mcap");
    ok(&[
        "sim",
        "generate",
        "--task",
        "open",
        "--episodes",
        "1",
        "--steps",
        "5",
        "--no-frames",
        "--out",
        s(&other),
    ]);
    let err = fails(&[
        "refit-koopman",
        "--model",
        s(&model),
        "--data",
        s(&other),
        "--out",
        s(&dir.path().join("y")),
    ]);
    assert!(err.contains("values, the model"), "{err}");
    // A recording without tracked points: the file, episode and step are named.
    let bare = dir.path().join("bare.mcap");
    let read = kubm::recording::read_recording(&rec, &Default::default()).unwrap();
    let mut untracked = read.episodes[0].clone();
    untracked.tracks = None;
    kubm::recording::write_recording(
        &bare,
        &[untracked],
        &Default::default(),
        &Default::default(),
    )
    .unwrap();
    let err = fails(&[
        "refit-koopman",
        "--model",
        s(&model),
        "--data",
        s(&bare),
        "--out",
        s(&dir.path().join("z")),
    ]);
    assert!(
        err.contains("bare.mcap, episode 0, step 0") && err.contains("no tracked points"),
        "{err}"
    );
    assert!(!dir.path().join("y").join("model.json").exists());
}

#[test]
fn train_and_refit_choose_k_on_separate_validation_demos() {
    let dir = tempfile::tempdir().unwrap();
    let val = dir.path().join("val.mcap");
    ok(&[
        "sim",
        "generate",
        "--task",
        "relocate",
        "--episodes",
        "2",
        "--steps",
        "30",
        "--seed",
        "9",
        "--no-frames",
        "--out",
        s(&val),
    ]);
    let setup = Setup {
        task: "relocate",
        episodes: "3",
        steps: "30",
        test_fraction: "0.34",
    };
    let toml = "[kubm]\nhidden = [16]\nlift_dim = 8\nhorizon = 4\n[flow_ae]\nbatch_size = 16\nmust_beat_mean_frame = false\n";
    let (rec, model, said) = setup.train(
        dir.path(),
        toml,
        &["--epochs", "2", "--ae-epochs", "2", "--val-data", s(&val)],
    );
    // The default: K chosen among the trained one and four ridges, on the
    // two validation demos (the recording's test demo is left alone).
    assert!(
        said.contains("(2 validation)") && said.contains("on 2 validation demos"),
        "{said}"
    );
    let m = kubm::model::load_model(&model).unwrap();
    let sel = m.meta.koopman_selection.as_ref().unwrap();
    assert!(
        sel.on_validation && sel.holdout_demos == 2 && sel.candidates.len() == 5,
        "{sel:?}"
    );
    assert_eq!(sel.candidates[0].ridge, None);
    let best = sel
        .candidates
        .iter()
        .map(|c| c.holdout_mse)
        .fold(f64::INFINITY, f64::min);
    let kept = sel
        .candidates
        .iter()
        .find(|c| c.ridge == sel.kept_ridge)
        .unwrap();
    assert_eq!(kept.holdout_mse, best);
    assert_eq!(
        m.meta.koopman_refit.as_ref().map(|r| r.ridge),
        sel.kept_ridge
    );
    // The viewer's health panel says how K was chosen.
    use egui_kittest::kittest::Queryable;
    health_panel(&rec, &model)
        .get_by_label_contains("of 5 candidates, by open-loop mse on 2 validation demos");

    // The command: several ridges and the trained K, scored on the same demos.
    let out = dir.path().join("refit");
    let said = ok(&[
        "refit-koopman",
        "--model",
        s(&model),
        "--data",
        s(&rec),
        "--val-data",
        s(&val),
        "--ridge",
        "1e-6",
        "1",
        "--keep-trained-if-better",
        "--out",
        s(&out),
    ]);
    assert!(
        said.contains("of 3 candidates") && said.contains("2 validation demos"),
        "{said}"
    );
    let r = kubm::model::load_model(&out).unwrap();
    assert_eq!(
        r.meta.koopman_selection.as_ref().unwrap().candidates.len(),
        3
    );
    // Bad input: validation demos of another task, a validation recording that
    // does not exist, a ridge that is no number.
    let door = dir.path().join("door.mcap");
    ok(&[
        "sim",
        "generate",
        "--task",
        "open",
        "--episodes",
        "1",
        "--steps",
        "10",
        "--no-frames",
        "--out",
        s(&door),
    ]);
    let err = fails(&[
        "train",
        "--data",
        s(&rec),
        "--val-data",
        s(&door),
        "--out",
        s(&dir.path().join("m3")),
    ]);
    assert!(
        err.contains("--val-data") && err.contains("door.mcap, episode 0") && err.contains("goal"),
        "{err}"
    );
    assert!(!dir.path().join("m3").exists());
    let err = fails(&[
        "refit-koopman",
        "--model",
        s(&model),
        "--data",
        s(&rec),
        "--val-data",
        s(&door),
        "--ridge",
        "1e-6",
        "1",
        "--out",
        s(&dir.path().join("r3")),
    ]);
    assert!(
        err.contains("door.mcap: the data's behavioural state"),
        "{err}"
    );
    assert!(
        !dir.path().join("r3").exists(),
        "no folder for a refit that cannot run"
    );
    let err = fails(&[
        "train",
        "--data",
        s(&rec),
        "--val-data",
        s(&dir.path().join("nope.mcap")),
        "--out",
        s(&dir.path().join("m2")),
    ]);
    assert!(err.contains("nope.mcap"), "{err}");
    let err = fails(&[
        "refit-koopman",
        "--model",
        s(&model),
        "--data",
        s(&rec),
        "--ridge",
        "1e-6",
        "inf",
        "--out",
        s(&dir.path().join("r2")),
    ]);
    assert!(err.contains("--ridge inf"), "{err}");
    assert!(!dir.path().join("r2").exists());
}
