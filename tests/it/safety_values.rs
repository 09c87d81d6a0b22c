//! Safety values that would switch themselves off (NaN, infinite, zero,
//! negative, the wrong length) are refused before anything runs, naming the
//! flag or key: the bridge's watchdog and token, thresholds and debounce on
//! every command, monitor settings files, step counts, robot limits.

use kubm::bridge::safety::{JointLimits, check_limits};
use kubm::monitor::{MAX_HORIZON, MAX_MOTION_STEPS, MonitorConfig};

use crate::common::{fails, s};

#[test]
fn monitor_settings_are_checked_key_by_key() {
    assert!(MonitorConfig::default().validate(9).is_ok());
    type Change = Box<dyn Fn(&mut MonitorConfig)>;
    let cases: Vec<(Change, &str)> = vec![
        (Box::new(|c| c.rule.threshold = f64::NAN), "rule.threshold"),
        (
            Box::new(|c| c.rule.threshold = f64::INFINITY),
            "rule.threshold",
        ),
        (Box::new(|c| c.rule.threshold = -1.0), "rule.threshold"),
        (Box::new(|c| c.rule.debounce = 0), "rule.debounce"),
        (Box::new(|c| c.horizon = 0), "horizon"),
        (Box::new(|c| c.horizon = MAX_HORIZON + 1), "horizon"),
        (Box::new(|c| c.motion_steps = 0), "motion_steps"),
        (
            Box::new(|c| c.motion_steps = MAX_MOTION_STEPS + 1),
            "motion_steps",
        ),
        (
            Box::new(|c| c.splice.max_step_delta = vec![f64::NAN]),
            "splice.max_step_delta",
        ),
        (
            Box::new(|c| c.splice.max_step_delta = vec![0.0]),
            "splice.max_step_delta",
        ),
        (
            Box::new(|c| c.splice.max_step_delta = vec![0.01, 0.01]),
            "splice.max_step_delta",
        ),
    ];
    for (change, key) in cases {
        let mut cfg = MonitorConfig::default();
        change(&mut cfg);
        let err = cfg.validate(9).unwrap_err().to_string();
        assert!(err.contains(key), "{cfg:?}: {err}");
    }
    // A list of the wrong length says how long it must be.
    let mut cfg = MonitorConfig::default();
    cfg.splice.max_step_delta = vec![0.01, 0.01];
    let err = cfg.validate(9).unwrap_err().to_string();
    assert!(
        err.contains("2 values") && err.contains("exactly one per joint (9)"),
        "{err}"
    );
    // One value per joint is fine; so is no limit at all.
    let mut cfg = MonitorConfig::default();
    cfg.splice.max_step_delta = vec![0.1; 9];
    assert!(cfg.validate(9).is_ok());
    cfg.splice.max_step_delta.clear();
    assert!(cfg.validate(9).is_ok());
}

#[test]
fn robot_limits_that_compare_as_nothing_are_refused() {
    let good = JointLimits {
        name: "a".into(),
        position_min: -1.0,
        position_max: 1.0,
        velocity_max: 1.0,
        acceleration_max: f64::INFINITY,
        jerk_max: f64::INFINITY,
    };
    assert!(check_limits(std::slice::from_ref(&good)).is_ok());
    assert!(check_limits(&[]).is_err());
    let bad = [
        JointLimits {
            velocity_max: f64::NAN,
            ..good.clone()
        },
        JointLimits {
            velocity_max: 0.0,
            ..good.clone()
        },
        JointLimits {
            position_max: f64::INFINITY,
            ..good.clone()
        },
        JointLimits {
            position_min: 2.0,
            ..good.clone()
        },
        JointLimits {
            jerk_max: -1.0,
            ..good.clone()
        },
    ];
    for l in bad {
        let err = check_limits(std::slice::from_ref(&l)).unwrap_err();
        assert!(err.contains("joint `a`"), "{l:?}: {err}");
    }
    let err = check_limits(&[good.clone(), good]).unwrap_err();
    assert!(err.contains("twice"), "{err}");
}

#[test]
fn the_bridge_refuses_to_start_with_an_unsafe_watchdog_or_token() {
    for (watchdog, shown) in [
        ("nan", "NaN"),
        ("inf", "inf"),
        ("0", "0"),
        ("-1", "-1"),
        ("60", "60"),
    ] {
        let err = fails(&[
            "bridge",
            "serve",
            "--sim",
            "open",
            "--listen",
            "127.0.0.1:0",
            "--token",
            "secret",
            &format!("--watchdog-secs={watchdog}"),
        ]);
        assert!(err.contains(&format!("--watchdog-secs {shown}")), "{err}");
    }
    for token in ["", "x", "abc"] {
        let err = fails(&[
            "bridge",
            "serve",
            "--sim",
            "open",
            "--listen",
            "127.0.0.1:0",
            &format!("--token={token}"),
        ]);
        assert!(err.contains("--token"), "{err}");
    }
}

#[test]
fn thresholds_debounce_and_steps_are_refused_on_every_command() {
    let dir = tempfile::tempdir().unwrap();
    let model = crate::common::tiny_model(dir.path());
    let sample = crate::common::sample_recording();
    let out = dir.path().join("out.mcap");
    let export = |extra: &str| {
        fails(&[
            "export",
            "--model",
            s(&model),
            "--data",
            s(&sample),
            "--out",
            s(&out),
            extra,
        ])
    };
    for (flag, shown) in [
        ("--threshold=nan", "--threshold NaN"),
        ("--threshold=inf", "--threshold inf"),
        ("--threshold=-1", "--threshold -1"),
        ("--debounce=0", "--debounce 0"),
    ] {
        let err = export(flag);
        assert!(err.contains(shown), "{flag}: {err}");
    }
    assert!(!out.exists());
    let rrd = dir.path().join("r.rrd");
    let err = fails(&[
        "rollout",
        "--model",
        s(&model),
        "--steps",
        "100000000000",
        "--save-rrd",
        s(&rrd),
    ]);
    assert!(err.contains("--steps 100000000000"), "{err}");
    let err = fails(&[
        "rollout",
        "--model",
        s(&model),
        "--threshold=nan",
        "--save-rrd",
        s(&rrd),
    ]);
    assert!(err.contains("--threshold NaN"), "{err}");
    assert!(!rrd.exists());
    let err = fails(&[
        "bridge",
        "stream",
        "--model",
        s(&model),
        "--endpoint",
        "http://127.0.0.1:9",
        "--token",
        "secret",
        "--threshold=nan",
    ]);
    assert!(err.contains("--threshold NaN"), "{err}");
    for (flag, shown) in [
        ("--thresholds=0", "--thresholds 0"),
        ("--max-false=nan", "--max-false NaN"),
        ("--periodic=5,x", "--periodic: `x`"),
        ("--periodic=100001", "--periodic: `100001`"),
        ("--periodic-min-gain=1.5", "--periodic-min-gain 1.5"),
        ("--blend-steps=1001", "--blend-steps: `1001`"),
        (
            "--motion-steps=0",
            "motion_steps = 0: expected 1 to 1000 steps",
        ),
        ("--motion-steps=1001", "--motion-steps 1001"),
        ("--blend-steps=-5", "--blend-steps: `-5`"),
        (
            "--max-jerk-ratio=nan",
            "`nan`: expected a finite ratio >= 1",
        ),
        (
            "--max-jerk-ratio=0.5",
            "`0.5`: expected a finite ratio >= 1",
        ),
        (
            "--max-jerk-ratio=2,inf",
            "`inf`: expected a finite ratio >= 1",
        ),
        (
            "--blend-steps=,",
            "--blend-steps: expected at least one blend length",
        ),
    ] {
        let err = fails(&["tune", "--model", s(&model), "--simulate", "2", flag]);
        assert!(err.contains(shown), "{flag}: {err}");
    }

    // A monitor.toml beside the models: checked before any episode runs.
    let root = dir.path().join("models");
    std::fs::create_dir_all(root.join("relocate")).unwrap();
    std::fs::rename(&model, root.join("relocate/kubm")).unwrap();
    for (toml, key) in [
        ("[rule]\nthreshold = nan\n", "rule.threshold"),
        ("[rule]\ndebounce = 0\n", "rule.debounce"),
        ("metric = \"motion\"\nmotion_steps = 0\n", "motion_steps"),
        (
            "[splice]\nmax_step_delta = [0.01, 0.01]\n",
            "splice.max_step_delta",
        ),
        (
            "[splice]\nmax_step_delta = [nan]\n",
            "splice.max_step_delta",
        ),
    ] {
        std::fs::write(root.join("relocate/monitor.toml"), toml).unwrap();
        let err = fails(&[
            "eval",
            "--model",
            s(&root),
            "--tasks",
            "relocate",
            "--episodes",
            "1",
            "--out",
            s(&dir.path().join("eval")),
        ]);
        assert!(
            err.contains("monitor.toml") && err.contains(key),
            "{toml}: {err}"
        );
    }
    let err = fails(&[
        "eval",
        "--model",
        s(&root),
        "--tasks",
        "relocate",
        "--steps",
        "0",
        "--out",
        s(&dir.path().join("eval")),
    ]);
    assert!(err.contains("--steps 0"), "{err}");

    // -q is quiet for the open-loop commands too.
    let model = root.join("relocate/kubm");
    let csv = dir.path().join("plan.csv");
    let episode = format!("{}:1", s(&sample));
    for args in [
        vec![
            "-q",
            "plan",
            "--model",
            s(&model),
            "--episode",
            &episode,
            "--out",
            s(&csv),
        ],
        vec![
            "-q",
            "eval-open-loop",
            "--model",
            s(&model),
            "--data",
            s(&sample),
            "--split",
            "all",
        ],
    ] {
        let out = crate::common::kubm(&args);
        assert!(
            out.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(
            out.stdout.is_empty() && out.stderr.is_empty(),
            "{args:?}: {out:?}"
        );
    }
    assert!(csv.is_file());
}

#[test]
fn a_closed_stdout_ends_the_command_quietly() {
    for args in [
        vec!["sim", "tasks"],
        vec![
            "info",
            crate::common::sample_recording().to_str().unwrap(),
            "--episodes",
        ],
    ] {
        let (reader, writer) = std::io::pipe().unwrap();
        drop(reader);
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_kubm"))
            .args(&args)
            .stdout(writer)
            .stderr(std::process::Stdio::piped())
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            out.status.success() && err.is_empty(),
            "{args:?}: {:?} {err}",
            out.status
        );
    }
}

#[test]
fn a_model_folder_whose_parts_come_from_different_saves_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let sample = crate::common::sample_recording();
    let train =
        |out: &std::path::Path, epochs: usize| crate::common::train_tiny(dir.path(), out, epochs);
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    // A temporary file a killed save left behind is cleaned up by the next save.
    std::fs::create_dir_all(&a).unwrap();
    let stale = a.join(".kubm.safetensors.x1y2z3.tmp");
    std::fs::write(&stale, b"half a file").unwrap();
    train(&a, 2);
    train(&b, 3);
    assert!(!stale.exists());
    assert!(a.join("manifest.json").is_file());
    let episode = format!("{}:1", s(&sample));
    crate::common::ok(&["plan", "--model", s(&a), "--episode", &episode]);
    // The new weights of a retrain that was killed before its metadata.
    std::fs::copy(b.join("kubm.safetensors"), a.join("kubm.safetensors")).unwrap();
    let err = fails(&["plan", "--model", s(&a), "--episode", &episode]);
    assert!(
        err.contains("kubm.safetensors") && err.contains("different saves"),
        "{err}"
    );

    // Training into a folder that cannot take files fails before training.
    let file = dir.path().join("not-a-folder");
    std::fs::write(&file, b"").unwrap();
    let err = fails(&[
        "train",
        "--data",
        s(&sample),
        "--out",
        s(&file.join("model")),
    ]);
    assert!(err.contains("model folder"), "{err}");
}

#[test]
fn training_configs_that_would_train_nothing_or_diverge_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let sample = crate::common::sample_recording();
    let out = dir.path().join("model");
    let cfg = dir.path().join("train.toml");
    for (toml, key) in [
        ("[kubm]\nlr_lift = nan\n", "kubm.lr_lift"),
        ("[kubm]\nlr_koopman = inf\n", "kubm.lr_koopman"),
        ("[kubm]\nepochs = 0\n", "kubm.epochs"),
        ("[kubm]\nclip_grad_norm = -1.0\n", "kubm.clip_grad_norm"),
        ("[kubm]\nhidden = [100000000]\n", "kubm.hidden"),
        ("[kubm]\nlift_dim = 1000000000\n", "kubm.lift_dim"),
        (
            "[flow_ae]\nhidden_channels = 0\n",
            "flow_ae.hidden_channels",
        ),
        ("[flow_ae]\nlr = nan\n", "flow_ae.lr"),
        ("[flow_ae]\nlr_decay = 1.5\n", "flow_ae.lr_decay"),
    ] {
        std::fs::write(&cfg, toml).unwrap();
        let err = fails(&[
            "train",
            "--config",
            s(&cfg),
            "--data",
            s(&sample),
            "--out",
            s(&out),
        ]);
        assert!(
            err.contains("train.toml") && err.contains(key),
            "{toml}: {err}"
        );
    }
    let err = fails(&[
        "train",
        "--data",
        s(&sample),
        "--out",
        s(&out),
        "--epochs",
        "0",
    ]);
    assert!(err.contains("kubm.epochs = 0"), "{err}");
    assert!(!out.join("model.json").exists());
    let err = fails(&[
        "plan",
        "--model",
        s(&out),
        "--episode",
        &format!("{}:0", s(&sample)),
        "--horizon",
        "100000000000",
    ]);
    assert!(err.contains("--horizon 100000000000"), "{err}");
}

#[test]
fn weights_and_metadata_planning_cannot_use_are_refused_on_load() {
    let dir = tempfile::tempdir().unwrap();
    let model = crate::common::tiny_model(dir.path());
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        for part in ["model.json", "kubm.safetensors", "flow_ae.safetensors"] {
            let mode = std::fs::metadata(model.join(part))
                .unwrap()
                .permissions()
                .mode();
            assert_eq!(mode & 0o777, 0o644, "{part}");
        }
    }
    // Edited by hand: no manifest, so every value is checked on its own.
    std::fs::remove_file(model.join("manifest.json")).unwrap();
    let meta_path = model.join("model.json");
    let original = std::fs::read_to_string(&meta_path).unwrap();
    for (key, value, shown) in [
        ("scale", serde_json::json!(1e308), "scale"),
        ("scale", serde_json::json!(-2.0), "scale"),
        ("image_width_px", serde_json::json!(0), "image_width_px 0"),
        ("dt_secs", serde_json::json!(0.0), "dt_secs 0"),
        (
            "joint_names",
            serde_json::json!(["only_one"]),
            "joint_names",
        ),
    ] {
        std::fs::write(&meta_path, &original).unwrap();
        crate::common::edit_json(&meta_path, key, value);
        let err = kubm::model::load_model(&model).unwrap_err().to_string();
        assert!(
            err.contains("model.json") && err.contains(shown),
            "{key}: {err}"
        );
    }
    std::fs::write(&meta_path, &original).unwrap();
    assert!(kubm::model::load_model(&model).is_ok());

    // A NaN in K, and integer weights.
    let path = model.join("kubm.safetensors");
    let tensors = candle_core::safetensors::load(&path, &candle_core::Device::Cpu).unwrap();
    let k = &tensors[kubm::model::kubm::KOOPMAN_NAME];
    let mut values = k.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    values[3] = f32::NAN;
    let mut bad = tensors.clone();
    bad.insert(
        kubm::model::kubm::KOOPMAN_NAME.into(),
        candle_core::Tensor::from_vec(values, k.dims(), &candle_core::Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&bad, &path).unwrap();
    let err = kubm::model::load_model(&model).unwrap_err().to_string();
    assert!(
        err.contains("koopman.weight") && err.contains("finite"),
        "{err}"
    );
    let mut bad = tensors.clone();
    bad.insert(
        kubm::model::kubm::KOOPMAN_NAME.into(),
        k.to_dtype(candle_core::DType::I64).unwrap(),
    );
    candle_core::safetensors::save(&bad, &path).unwrap();
    let err = kubm::model::load_model(&model).unwrap_err().to_string();
    assert!(
        err.contains("koopman.weight") && err.contains("floating-point"),
        "{err}"
    );
}

#[test]
fn a_plan_that_is_not_finite_never_leaves_the_process() {
    // Finite weights whose Koopman matrix grows without bound: K x 4 overflows
    // f32 within 100 steps.
    let dir = tempfile::tempdir().unwrap();
    let model = hand_edited_tiny_model(dir.path());
    let path = model.join("kubm.safetensors");
    let mut tensors = candle_core::safetensors::load(&path, &candle_core::Device::Cpu).unwrap();
    let name = kubm::model::kubm::KOOPMAN_NAME;
    let k = (&tensors[name] * 4.0).unwrap();
    tensors.insert(name.into(), k);
    candle_core::safetensors::save(&tensors, &path).unwrap();
    assert!(
        kubm::model::load_model(&model).is_ok(),
        "finite weights load"
    );

    let sample = crate::common::sample_recording();
    let episode = format!("{}:1", s(&sample));
    let csv = dir.path().join("plan.csv");
    let err = fails(&[
        "plan",
        "--model",
        s(&model),
        "--episode",
        &episode,
        "--horizon",
        "1000",
        "--out",
        s(&csv),
    ]);
    assert!(err.contains("not finite") && err.contains("step "), "{err}");
    assert!(!csv.exists(), "no CSV of a diverged plan is written");
    let err = fails(&["eval-open-loop", "--model", s(&model), "--data", s(&sample)]);
    assert!(err.contains("not finite"), "{err}");
    let rrd = dir.path().join("replay.rrd");
    let err = fails(&[
        "rollout",
        "--model",
        s(&model),
        "--data",
        s(&sample),
        "--episode",
        "1",
        "--save-rrd",
        s(&rrd),
    ]);
    assert!(err.contains("not finite"), "{err}");
    assert!(!rrd.exists(), "no recording of a diverged plan is written");

    // The library check itself: where the first bad value is.
    let plan = kubm::plan::Plan {
        horizon: 3,
        d_q: 2,
        d_feat: 1,
        actions: vec![0.0, 1.0, 2.0, 3.0, 4.0, f32::INFINITY],
        features: vec![0.0; 3],
    };
    let e = plan.check_finite().unwrap_err();
    assert_eq!((e.step, e.what, e.index), (3, "action", 1));
    let plan = kubm::plan::Plan {
        actions: vec![0.0; 6],
        features: vec![0.0, f32::NAN, 0.0],
        ..plan
    };
    let e = plan.check_finite().unwrap_err();
    assert_eq!((e.step, e.what, e.index), (2, "feature", 0));
}

#[test]
fn a_model_of_an_unknown_task_is_named_as_such() {
    let dir = tempfile::tempdir().unwrap();
    let model = hand_edited_tiny_model(dir.path());
    crate::common::edit_json(
        &model.join("model.json"),
        "task",
        serde_json::json!("juggle"),
    );
    let rrd = dir.path().join("r.rrd");
    let err = fails(&["rollout", "--model", s(&model), "--save-rrd", s(&rrd)]);
    assert!(
        err.contains("model's task `juggle` is not a built-in task") && err.contains("--task"),
        "{err}"
    );
    let out = dir.path().join("eval");
    let err = fails(&[
        "eval",
        "--model",
        s(&model),
        "--episodes",
        "1",
        "--out",
        s(&out),
    ]);
    assert!(
        err.contains("model's task `juggle` is not a built-in task") && err.contains("--tasks"),
        "{err}"
    );
}

#[test]
fn baseline_descriptions_planning_cannot_use_are_refused_on_load() {
    let dir = tempfile::tempdir().unwrap();
    let flow = crate::common::tiny_model(dir.path());
    let sample = crate::common::sample_recording();
    let kodex = dir.path().join("kodex");
    let reactive = dir.path().join("reactive");
    crate::common::ok(&[
        "train-kodex",
        "--data",
        s(&sample),
        "--flow-model",
        s(&flow),
        "--lift",
        "v1",
        "--out",
        s(&kodex),
        "-q",
    ]);
    crate::common::ok(&[
        "train-reactive",
        "--data",
        s(&sample),
        "--flow-model",
        s(&flow),
        "--chunk",
        "2",
        "--epochs",
        "1",
        "--out",
        s(&reactive),
        "-q",
    ]);
    // Edited by hand: no manifest, so each value is checked on its own.
    for (folder, file, key, value, shown) in [
        (&kodex, "kodex.json", "n_o", serde_json::json!(7), "n_o 7"),
        (
            &kodex,
            "kodex.json",
            "n_h",
            serde_json::json!(u64::MAX),
            "n_h",
        ),
        (
            &kodex,
            "kodex.json",
            "scale",
            serde_json::json!(0.0),
            "scale 0",
        ),
        (
            &kodex,
            "kodex.json",
            "dt_secs",
            serde_json::json!(-1.0),
            "dt_secs -1",
        ),
        (
            &reactive,
            "reactive.json",
            "d_feat",
            serde_json::json!(u64::MAX),
            "d_feat",
        ),
        (
            &reactive,
            "reactive.json",
            "joint_names",
            serde_json::json!(["a"]),
            "joint_names",
        ),
    ] {
        std::fs::remove_file(folder.join("manifest.json")).ok();
        let path = folder.join(file);
        let original = crate::common::edit_json(&path, key, value);
        let err = fails(&[
            "plan",
            "--model",
            s(folder),
            "--episode",
            &format!("{}:1", s(&sample)),
        ]);
        let err = if folder == &reactive {
            kubm::plan::reactive::ReactivePolicy::load(folder)
                .err()
                .map(|e| e.to_string())
                .unwrap_or(err)
        } else {
            err
        };
        assert!(err.contains(file) && err.contains(shown), "{key}: {err}");
        std::fs::write(&path, original).unwrap();
    }
    // Standardisation that divides by zero or flips signs.
    let path = reactive.join("reactive.json");
    let original = std::fs::read_to_string(&path).unwrap();
    for (key, index, value) in [
        ("input_std", 3, 0.0),
        ("output_std", 0, -1.0),
        ("input_std", 5, -0.5),
    ] {
        let mut meta: serde_json::Value = serde_json::from_str(&original).unwrap();
        meta[key][index] = serde_json::json!(value);
        std::fs::write(&path, meta.to_string()).unwrap();
        let err = kubm::plan::reactive::ReactivePolicy::load(&reactive)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            err.contains("reactive.json") && err.contains(key),
            "{key}: {err}"
        );
    }
    std::fs::write(&path, original).unwrap();
    assert!(kubm::plan::reactive::ReactivePolicy::load(&reactive).is_ok());
}

#[test]
fn training_into_a_folder_that_cannot_take_files_fails_before_training() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("a_file");
    std::fs::write(&file, "not a folder").unwrap();
    let out = file.join("model");
    let sample = crate::common::sample_recording();
    let started = std::time::Instant::now();
    let train = [
        "train",
        "--data",
        s(&sample),
        "--out",
        s(&out),
        "--epochs",
        "500",
    ];
    let kodex = ["train-kodex", "--data", s(&sample), "--out", s(&out)];
    for args in [&train[..], &kodex[..]] {
        let err = fails(args);
        assert!(
            err.contains("a_file/model") && err.contains("cannot create the model folder"),
            "{}: {err}",
            args[0]
        );
    }
    // 500 epochs would take minutes: the refusal comes first.
    assert!(started.elapsed().as_secs() < 60);
    assert!(!out.exists());
}

#[test]
fn a_flow_autoencoder_that_does_not_beat_the_mean_frame_is_not_shipped() {
    let dir = tempfile::tempdir().unwrap();
    let sample = crate::common::sample_recording();
    // A learning rate that cannot move the weights: the loss stays where
    // the initialisation put it, above the mean frame's.
    let cfg = dir.path().join("train.toml");
    std::fs::write(
        &cfg,
        "[kubm]\nhidden = [8]\nlift_dim = 4\n[flow_ae]\nlr = 1e-12\nbatch_size = 32\n",
    )
    .unwrap();
    let out = dir.path().join("model");
    let err = fails(&[
        "train",
        "--config",
        s(&cfg),
        "--data",
        s(&sample),
        "--out",
        s(&out),
        "--epochs",
        "1",
        "--ae-epochs",
        "2",
        "--quiet",
    ]);
    assert!(
        err.contains("did not learn") && err.contains("mean frame"),
        "{err}"
    );
    assert!(!out.join("model.json").exists(), "no model is written");
    // A model that learnt records both figures.
    let model = crate::common::tiny_model(dir.path());
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(model.join("model.json")).unwrap()).unwrap();
    let (last, base) = (
        meta["flow_ae_final_mse"].as_f64().unwrap(),
        meta["flow_ae_baseline_mse"].as_f64().unwrap(),
    );
    assert!(last < base, "{last} {base}");
}

#[test]
fn arrays_are_bounded_by_what_reading_them_allocates() {
    use kubm::recording::npy::{MAX_VALUES, encode_npy, parse_npy};
    // A byte per value on disk is 8 bytes in memory: the bound is on values.
    let huge = encode_npy("|u1", &[MAX_VALUES + 1], &[]);
    let err = parse_npy(&huge).unwrap_err().to_string();
    assert!(err.contains("shape") && err.contains("values"), "{err}");
    let ok = encode_npy("|u1", &[4], &[1, 2, 3, 4]);
    assert_eq!(parse_npy(&ok).unwrap().data, vec![1.0, 2.0, 3.0, 4.0]);
}

#[test]
fn tracked_points_far_outside_the_image_are_refused() {
    let rec = kubm::recording::read_recording(
        &crate::common::sample_recording(),
        &kubm::recording::ReadConfig::default(),
    )
    .unwrap();
    let mut ep = rec.episodes[0].clone();
    assert!(ep.validate().is_ok());
    let tracks = ep.tracks.as_mut().unwrap();
    let n = tracks.n_points;
    tracks.points_px[2 * n + 5] = [1e32, 3.0];
    let err = ep.validate().unwrap_err().to_string();
    assert!(
        err.contains("tracks[step 2][point 5]") && err.contains("image sizes"),
        "{err}"
    );
    // Writing such an episode is refused, and nothing is left behind.
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bad.mcap");
    assert!(
        kubm::recording::write_recording(&out, &[ep], &Default::default(), &Default::default())
            .is_err()
    );
    assert!(std::fs::read_dir(dir.path()).unwrap().next().is_none());
}

#[test]
fn camera_frames_that_are_not_png_or_jpeg_are_refused_naming_the_file() {
    let rec = kubm::recording::read_recording(
        &crate::common::sample_recording(),
        &kubm::recording::ReadConfig::default(),
    )
    .unwrap();
    let mut ep = rec.episodes[0].clone();
    assert!(!ep.frames.is_empty());
    ep.frames[3].data = b"GIF89a, not what the message says".to_vec();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("frames.mcap");
    kubm::recording::write_recording(&path, &[ep], &Default::default(), &Default::default())
        .unwrap();
    let err = fails(&["info", s(&path)]);
    assert!(
        err.contains("frames.mcap") && err.contains("is not png") && err.contains("image"),
        "{err}"
    );
}

#[test]
fn repeated_times_are_reported_as_repeated_times() {
    let rec = kubm::recording::read_recording(
        &crate::common::sample_recording(),
        &kubm::recording::ReadConfig::default(),
    )
    .unwrap();
    let mut ep = rec.episodes[0].clone();
    ep.stamps_ns[7] = ep.stamps_ns[6];
    // What a reader derives from such times: no period at all.
    ep.meta.dt_secs = 0.0;
    let err = ep.validate().unwrap_err().to_string();
    assert!(
        err.contains("stamps[7]") && err.contains("twice") && !err.contains("dt_secs"),
        "{err}"
    );
}

/// A tiny model about to be edited by hand: without its manifest, so each
/// edited value meets its own check rather than the manifest's.
fn hand_edited_tiny_model(dir: &std::path::Path) -> std::path::PathBuf {
    let model = crate::common::tiny_model(dir);
    std::fs::remove_file(model.join("manifest.json")).unwrap();
    model
}
