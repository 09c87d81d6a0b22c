//! LeRobot v3.0 datasets: one written by an independent writer (Hugging Face
//! `datasets`, pandas, pyarrow and ffmpeg's SVT-AV1, tests/interop/lerobot_v3.py)
//! imports; a recording exported by kubm opens the way LeRobot's loader opens
//! datasets and imports back to the same episodes; every broken dataset is
//! refused with the file and field named, and nothing is written.

use crate::common::{fails, ok, s, sample_recording};

use std::path::Path;
use std::process::Command;

use kubm::recording::lerobot::{ExportOptions, ImportOptions, export_dataset, import_dataset};
use kubm::recording::{ReadConfig, read_recording};

/// Runs tests/interop/lerobot_v3.py; returns its JSON output.
fn lerobot_py(args: &[&str]) -> serde_json::Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/interop/lerobot_v3.py");
    let out = Command::new("python3")
        .arg(&script)
        .args(args)
        .output()
        .expect("python3 runs (./check.sh installs datasets, pandas and pyarrow)");
    assert!(
        out.status.success(),
        "lerobot_v3.py {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("lerobot_v3.py prints JSON")
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-6 * (1.0 + a.abs())
}

#[test]
fn a_dataset_written_by_the_python_stack_imports() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    lerobot_py(&["write", s(&ds)]);
    let theirs = lerobot_py(&["read", s(&ds)]);

    let out = dir.path().join("ds.mcap");
    let printed = ok(&["import", "lerobot", s(&ds), "--out", s(&out)]);
    assert!(
        printed.contains("imported 3 episodes (125 steps"),
        "{printed}"
    );
    assert!(printed.contains("no joint limits"), "{printed}");
    let rec = read_recording(&out, &ReadConfig::default()).unwrap();
    assert_eq!(rec.episodes.len(), 3);
    let lengths: Vec<usize> = rec.episodes.iter().map(|e| e.len()).collect();
    assert_eq!(lengths, [40, 55, 30]);
    for (i, ep) in rec.episodes.iter().enumerate() {
        assert_eq!(ep.meta.task, theirs["tasks"][i].as_str().unwrap());
        assert_eq!(ep.meta.robot, "so100_follower");
        assert!(close(ep.meta.dt_secs, 0.1));
        let names: Vec<&str> = ep.meta.joints.iter().map(|j| j.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "shoulder", "elbow", "wrist", "finger_a", "finger_b", "finger_c"
            ]
        );
        for (k, x) in ep.q.row(0).iter().enumerate() {
            assert!(close(*x, theirs["first_state"][i][k].as_f64().unwrap()));
        }
        let last = ep.a.row(ep.len() - 1);
        for (k, x) in last.iter().enumerate() {
            assert!(close(*x, theirs["last_action"][i][k].as_f64().unwrap()));
        }
        assert_eq!(ep.meta.success, theirs["success"][i].as_bool().unwrap());
        assert_eq!(ep.frames.len(), ep.len(), "a frame per step");
        // The writer draws a green square at x = 4 + t: the frames are the
        // episode's own, in order (not another episode's span of the video).
        let cam = ep.meta.camera.as_ref().unwrap();
        assert_eq!((cam.width_px, cam.height_px), (96, 64));
        for t in [0, 7, ep.len() - 1] {
            let rgb = ep.frames[t].decode_rgb().unwrap();
            let red = f64::from(rgb.get_pixel(2, 2)[0]);
            assert!(
                (red - (40.0 + 60.0 * i as f64)).abs() < 12.0,
                "episode {i} step {t}: red {red}"
            );
            let x = 4 + (t % 40) as u32;
            assert!(
                rgb.get_pixel(x + 8, 18)[1] > 150,
                "episode {i} step {t}: square missing"
            );
            assert!(rgb.get_pixel(x.saturating_sub(3), 40)[1] < 100);
        }
    }
    // info.json's splits: 0:2 train, 2:3 test.
    let splits: Vec<String> = rec
        .episodes
        .iter()
        .map(|e| e.meta.split.to_string())
        .collect();
    assert_eq!(splits, ["train", "train", "test"]);

    // Frames stored as PNG in the Parquet files (`image` features) import too,
    // and a selection of episodes keeps the listed ones.
    let img = dir.path().join("img");
    lerobot_py(&["write", s(&img), "--images"]);
    let opts = ImportOptions {
        episodes: Some(vec![2, 0]),
        ..ImportOptions::default()
    };
    let (eps, summary) = import_dataset(&img, &opts).unwrap();
    assert_eq!(summary.camera.as_deref(), Some("observation.images.top"));
    assert_eq!(eps.iter().map(|e| e.len()).collect::<Vec<_>>(), [30, 40]);
    let rgb = eps[0].frames[3].decode_rgb().unwrap();
    assert_eq!(
        rgb.get_pixel(2, 2)[0],
        160,
        "PNG frames are stored losslessly"
    );
}

#[test]
fn broken_datasets_are_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    for (case, expect) in [
        (
            "missing-info",
            vec!["meta/info.json", "every LeRobot dataset has one"],
        ),
        (
            "v2.1",
            vec![
                "codebase_version",
                "\"v3.0\", found \"v2.1\"",
                "convert_dataset_v21_to_v30",
            ],
        ),
        (
            "short-video",
            vec![
                "file-000.mp4",
                "30 frames of episode 2",
                "found 18",
                "shorter than the episode",
            ],
        ),
        (
            "length-mismatch",
            vec![
                "file-000.parquet",
                "60 rows of episode 1",
                "found 55",
                "mismatched lengths",
            ],
        ),
        (
            "action-dim",
            vec!["features.action.shape", "6 values", "found 4", "--action"],
        ),
    ] {
        let ds = dir.path().join(case);
        lerobot_py(&["write", s(&ds), "--bad", case]);
        let err = fails(&["import", "lerobot", s(&ds), "--out", s(&out)]);
        for e in expect {
            assert!(err.contains(e), "{case}: `{e}` not in: {err}");
        }
        assert!(!out.exists(), "{case}: nothing is written");
    }
    let ds = dir.path().join("good");
    lerobot_py(&["write", s(&ds)]);
    for (args, expect) in [
        (
            vec!["--episodes", "1,9"],
            "episode 9 (the dataset has 3 episodes",
        ),
        (vec!["--episodes", "3-1"], "runs backwards"),
        (
            vec!["--camera", "observation.state"],
            "video or image, found float32",
        ),
        (
            vec!["--state", "observation.joints"],
            "a feature named `observation.joints`",
        ),
    ] {
        let mut all = vec!["import", "lerobot", s(&ds), "--out", s(&out)];
        all.extend(args);
        let err = fails(&all);
        assert!(err.contains(expect), "`{expect}` not in: {err}");
        assert!(!out.exists());
    }
    let err = fails(&["import", "lerobot", s(dir.path()), "--out", s(&out)]);
    assert!(err.contains("meta/info.json"), "{err}");
}

#[test]
fn an_exported_recording_opens_as_lerobot_opens_it_and_imports_back() {
    let dir = tempfile::tempdir().unwrap();
    let sample = sample_recording();
    let ds = dir.path().join("relocate");
    let printed = ok(&[
        "export",
        "--format",
        "lerobot",
        "--data",
        s(&sample),
        "--out",
        s(&ds),
    ]);
    assert!(
        printed.contains("2 episodes, 200 frames at 20 fps, 200 video frames"),
        "{printed}"
    );
    assert!(
        printed.contains("observation.tracks.points_px"),
        "{printed}"
    );

    // LeRobot's way: features cast by `datasets`, tasks through pandas,
    // every frame's video timestamp within 0.1 ms of a frame.
    let theirs = lerobot_py(&["read", s(&ds)]);
    assert_eq!(theirs["episodes"], 2);
    assert_eq!(theirs["frames"], 200);
    assert_eq!(theirs["video_frames_checked"], 200);
    assert_eq!(theirs["tasks"], serde_json::json!(["relocate", "relocate"]));
    let columns = theirs["columns"].as_array().unwrap();
    for c in [
        "observation.state",
        "action",
        "observation.tracks.points_px",
        "observation.tracks.visible",
        "next.done",
    ] {
        assert!(columns.iter().any(|x| x == c), "{c} missing: {columns:?}");
    }
    assert!(
        theirs["stats"]
            .as_array()
            .unwrap()
            .iter()
            .any(|x| x == "observation.images.camera")
    );

    let original = read_recording(&sample, &ReadConfig::default()).unwrap();
    let (back, summary) = import_dataset(&ds, &ImportOptions::default()).unwrap();
    assert!(
        summary.notes.is_empty(),
        "kubm's own notes fill every gap: {:?}",
        summary.notes
    );
    assert_eq!(back.len(), original.episodes.len());
    for (a, b) in original.episodes.iter().zip(&back) {
        assert_eq!(
            a.meta.joints, b.meta.joints,
            "limits come back from meta/kubm.json"
        );
        assert_eq!(a.meta.camera, b.meta.camera, "intrinsics too");
        assert_eq!(
            (a.meta.split, a.meta.seed, a.meta.success),
            (b.meta.split, b.meta.seed, b.meta.success)
        );
        assert_eq!(a.meta.events, b.meta.events);
        assert_eq!(a.meta.task, b.meta.task);
        let (ga, gb) = (a.meta.goal.as_ref().unwrap(), b.meta.goal.as_ref().unwrap());
        assert!(ga.iter().zip(gb).all(|(x, y)| (x - y).abs() < 1e-6));
        assert_eq!(a.len(), b.len());
        // State and action are float32 in LeRobot.
        let worst =
            a.q.data
                .iter()
                .zip(&b.q.data)
                .chain(a.a.data.iter().zip(&b.a.data))
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f64::max);
        assert!(worst < 1e-6, "q/a differ by {worst}");
        let (ta, tb) = (a.tracks.as_ref().unwrap(), b.tracks.as_ref().unwrap());
        assert_eq!(ta.n_points, tb.n_points);
        assert_eq!(ta.visible, tb.visible);
        assert_eq!(
            ta.points_px, tb.points_px,
            "points are float32 on both sides"
        );
        // The video is lossy (AV1 at LeRobot's crf 30): the frames stay close.
        let mut diff = 0.0;
        let mut n = 0.0;
        for (fa, fb) in a.frames.iter().zip(&b.frames) {
            let (ia, ib) = (fa.decode_rgb().unwrap(), fb.decode_rgb().unwrap());
            assert_eq!(ia.dimensions(), ib.dimensions());
            diff += ia
                .as_raw()
                .iter()
                .zip(ib.as_raw())
                .map(|(x, y)| (f64::from(*x) - f64::from(*y)).abs())
                .sum::<f64>();
            n += ia.as_raw().len() as f64;
        }
        let mean = diff / n;
        assert!(mean < 6.0, "mean absolute pixel error {mean:.2}");
    }

    // A dataset is never written over another, and H.264 works as well.
    let err = fails(&[
        "export",
        "--format",
        "lerobot",
        "--data",
        s(&sample),
        "--out",
        s(&ds),
    ]);
    assert!(err.contains("does not exist yet"), "{err}");
    let h264 = dir.path().join("h264");
    let first_only = vec![original.episodes[1].clone()];
    let opts = ExportOptions {
        codec: kubm::recording::lerobot::VideoCodec::H264,
        ..ExportOptions::default()
    };
    let summary = export_dataset(&first_only, &h264, &opts).unwrap();
    assert_eq!((summary.episodes, summary.video_frames), (1, 100));
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(h264.join("meta/info.json")).unwrap())
            .unwrap();
    assert_eq!(
        info["features"]["observation.images.camera"]["info"]["video.codec"],
        "h264"
    );
    assert_eq!(info["splits"], serde_json::json!({"test": "0:1"}));
    assert_eq!(lerobot_py(&["read", s(&h264)])["video_frames_checked"], 100);
    // Several recordings make one dataset; tasks of other joints are refused.
    let twice = dir.path().join("twice");
    let printed = ok(&[
        "export",
        "--format",
        "lerobot",
        "--data",
        s(&sample),
        s(&sample),
        "--episodes",
        "1-3",
        "--out",
        s(&twice),
    ]);
    assert!(printed.contains("3 episodes, 300 frames"), "{printed}");
    // Two tasks of one hand make one dataset with two tasks.
    let open = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("recordings/open_sample.mcap");
    let mixed = dir.path().join("mixed");
    ok(&[
        "export",
        "--format",
        "lerobot",
        "--data",
        s(&sample),
        s(&open),
        "--out",
        s(&mixed),
    ]);
    assert_eq!(
        lerobot_py(&["read", s(&mixed)])["tasks"],
        serde_json::json!(["relocate", "relocate", "open", "open"])
    );
    // Episodes of other joints cannot share the state and action features.
    let mut other = original.episodes.clone();
    other[1].meta.joints[0].name = "elbow".into();
    let err = export_dataset(&other, &dir.path().join("other"), &ExportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("episode 1: joints") && err.contains("the joints of episode 0"),
        "{err}"
    );
    let err = fails(&[
        "export",
        "--format",
        "mcap",
        "--model",
        "m",
        "--data",
        s(&sample),
        s(&sample),
        "--out",
        "x.mcap",
    ]);
    assert!(err.contains("only --format lerobot takes several"), "{err}");
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "no temporary folders left behind");
}
