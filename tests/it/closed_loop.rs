//! Closed-loop runs end to end through the command line, one smoke test per
//! built-in task: train tiny models (K-UBM, KODex, reactive), tune the
//! threshold on recordings and on simulated episodes, run `kubm eval` on every
//! scenario and check what it wrote.

use std::path::Path;

use crate::common::{fails, numeric_csv, ok, s};
use kubm::eval::closed_loop::{ExpertRunner, Scenario, run_episodes, score};
use kubm::sim::tasks::TaskKind;

fn png_size(path: &Path) -> (u32, u32) {
    let img = image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    (img.width(), img.height())
}

fn smoke(task: &str) {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("models");
    let m = root.join(task);
    let data = dir.path().join("demos.mcap");
    let gen_args = |out: &Path, extra: &[&str]| {
        let mut a = vec![
            "sim",
            "generate",
            "--task",
            task,
            "--episodes",
            "4",
            "--steps",
            "40",
            "--no-frames",
            "--test-fraction",
            "0.25",
            "--out",
        ];
        a.push(s(out));
        a.extend_from_slice(extra);
        a.iter().map(|x| x.to_string()).collect::<Vec<_>>()
    };
    let g = gen_args(&data, &[]);
    ok(&g.iter().map(String::as_str).collect::<Vec<_>>());
    let cfg = dir.path().join("train.toml");
    std::fs::write(
        &cfg,
        "[kubm]\nhidden = [32]\nlift_dim = 16\n[flow_ae]\nbatch_size = 32\nmust_beat_mean_frame = false\n",
    )
    .unwrap();
    let kubm_dir = m.join("kubm");
    ok(&[
        "train",
        "--config",
        s(&cfg),
        "--data",
        s(&data),
        "--out",
        s(&kubm_dir),
        "--epochs",
        "3",
        "--ae-epochs",
        "3",
        "--horizon",
        "5",
        "--quiet",
    ]);
    ok(&[
        "train-kodex",
        "--data",
        s(&data),
        "--flow-model",
        s(&kubm_dir),
        "--lift",
        "v2",
        "--out",
        s(&m.join("kodex")),
        "--quiet",
    ]);
    let msg = ok(&[
        "train-reactive",
        "--data",
        s(&data),
        "--flow-model",
        s(&kubm_dir),
        "--chunk",
        "5",
        "--epochs",
        "3",
        "--out",
        s(&m.join("reactive-c5")),
    ]);
    assert!(
        msg.contains("trained reactive C=5 on 120 samples from 3 demos"),
        "{msg}"
    );

    // Tuning on recordings: nominal and perturbed files.
    let nominal = dir.path().join("nominal.mcap");
    let perturbed = dir.path().join("perturbed.mcap");
    let g = gen_args(&nominal, &[]);
    ok(&g.iter().map(String::as_str).collect::<Vec<_>>());
    let g = gen_args(&perturbed, &["--perturb", "object@10"]);
    ok(&g.iter().map(String::as_str).collect::<Vec<_>>());
    let tune_dir = dir.path().join("tune");
    let msg = ok(&[
        "tune",
        "--model",
        s(&kubm_dir),
        "--nominal",
        s(&nominal),
        "--perturbed",
        s(&perturbed),
        "--out",
        s(&tune_dir),
        "--write-config",
        s(&m.join("monitor.toml")),
    ]);
    assert!(
        msg.contains("over 4 nominal and 4 perturbed episodes"),
        "{msg}"
    );
    // Several files per flag; a file without perturbations says what one is.
    let msg = ok(&[
        "tune",
        "--model",
        s(&kubm_dir),
        "--nominal",
        s(&nominal),
        s(&nominal),
        "--perturbed",
        s(&perturbed),
        "--out",
        s(&dir.path().join("tune2")),
    ]);
    assert!(
        msg.contains("over 8 nominal and 4 perturbed episodes"),
        "{msg}"
    );
    let err = fails(&[
        "tune",
        "--model",
        s(&kubm_dir),
        "--nominal",
        s(&nominal),
        "--perturbed",
        s(&nominal),
        "--out",
        s(&dir.path().join("tune3")),
    ]);
    assert!(
        err.contains("no perturbed episodes (a perturbed episode has an object_moved"),
        "{err}"
    );
    assert!(msg.contains("recommended: threshold"), "{msg}");
    let csv = std::fs::read_to_string(tune_dir.join("sweep.csv")).unwrap();
    assert!(csv.lines().count() > 4, "{csv}");
    assert_eq!(
        png_size(&tune_dir.join("sweep.png")),
        (1500, 440),
        "three panels: ratio, false triggers, delay"
    );
    let monitor = std::fs::read_to_string(m.join("monitor.toml")).unwrap();
    assert!(
        monitor.contains("threshold") && monitor.contains("debounce"),
        "{monitor}"
    );
    // And on freshly simulated episodes.
    let msg = ok(&[
        "tune",
        "--model",
        s(&kubm_dir),
        "--simulate",
        "2",
        "--at",
        "10",
    ]);
    assert!(
        msg.contains("over 2 nominal and 2 perturbed episodes"),
        "{msg}"
    );

    let out = dir.path().join("eval");
    let msg = ok(&[
        "eval",
        "--model",
        s(&root),
        "--tasks",
        task,
        "--episodes",
        "2",
        "--steps",
        "40",
        "--at",
        "10",
        "--scenario",
        "nominal,perturb,blackout",
        "--out",
        s(&out),
    ]);
    assert!(msg.contains("### Scenario: perturb"), "{msg}");
    let csv = std::fs::read_to_string(out.join("scores.csv")).unwrap();
    // expert, kubm open loop, kubm + replan, kodex open loop, reactive with and
    // without ensembling; three scenarios.
    let rows: Vec<&str> = csv.lines().skip(1).collect();
    assert_eq!(rows.len(), 3 * 6, "{csv}");
    for policy in [
        "expert",
        "kubm open loop",
        "kubm + replan",
        "kodex open loop",
        "reactive C=5",
        "reactive C=5 +ens",
    ] {
        assert!(
            rows.iter().any(|r| r.split(',').nth(2) == Some(policy)),
            "{policy} missing:\n{csv}"
        );
    }
    for r in rows.iter().filter(|r| r.contains(",blackout,kubm")) {
        assert_eq!(r.split(',').nth(8), Some("0"), "a dark step triggered: {r}");
    }
    // episodes.csv: one row per episode, whose successes make scores.csv's rates.
    let episodes = std::fs::read_to_string(out.join("episodes.csv")).unwrap();
    let mut lines = episodes.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let ep_rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(ep_rows.len(), 3 * 6 * 2, "{episodes}");
    let unit = if task == "relocate" { "m" } else { "rad" };
    for r in &ep_rows {
        assert_eq!(r.len(), header.len(), "{r:?}");
        assert_eq!(r[col("goal_error_unit")], unit, "{r:?}");
        let err: f64 = r[col("end_goal_error")].parse().unwrap();
        assert!(err.is_finite() && err >= 0.0, "{r:?}");
        let monitored =
            r[col("policy")].starts_with("kubm") || r[col("policy")] == "kodex open loop";
        assert_eq!(r[col("triggers")] != "-", monitored, "{r:?}");
        if r[col("scenario")] == "nominal" {
            assert_eq!(r[col("event_step")], "-", "{r:?}");
        } else {
            assert_eq!(r[col("event_step")], "10", "{r:?}");
        }
    }
    for row in &rows {
        let f: Vec<&str> = row.split(',').collect();
        let mine: Vec<&Vec<&str>> = ep_rows
            .iter()
            .filter(|r| r[col("scenario")] == f[1] && r[col("policy")] == f[2])
            .collect();
        assert_eq!(mine.len(), 2, "{row}");
        let rate = mine.iter().filter(|r| r[col("success")] == "1").count() as f64 / 2.0;
        assert_eq!(rate, f[4].parse::<f64>().unwrap(), "{row}");
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("| kubm + replan |"), "{md}");
    let run_json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).unwrap()).unwrap();
    assert_eq!(run_json["seed"], 1000);
    assert_eq!(run_json["event_step"], 10);
    assert!(run_json["tasks"][task]["monitor"]["rule"]["threshold"].is_number());
    // One 520 px panel per task; a row of bars per policy.
    let (w, h) = png_size(&out.join("success.png"));
    assert_eq!(w, 520);
    assert!(h >= 260, "{h}");
    for sc in ["nominal", "perturb", "blackout"] {
        let p = out.join(format!("trace_{task}_{sc}.png"));
        assert_eq!(png_size(&p), (900, 380));
    }
    // A bad monitor.toml is refused before anything is written.
    let cfg = m.join("monitor.toml");
    let good = std::fs::read_to_string(&cfg).unwrap();
    let bad: Vec<&str> = good
        .lines()
        .map(|l| {
            if l.starts_with("debounce = ") {
                "debounce = 0"
            } else {
                l
            }
        })
        .collect();
    std::fs::write(&cfg, bad.join("\n")).unwrap();
    let refused = dir.path().join("eval-refused");
    let err = fails(&[
        "eval",
        "--model",
        s(&root),
        "--tasks",
        task,
        "--episodes",
        "1",
        "--out",
        s(&refused),
    ]);
    assert!(
        err.contains("monitor.toml") && err.contains("debounce = 0"),
        "{err}"
    );
    assert!(!refused.exists(), "an output folder was written");
    std::fs::write(&cfg, good).unwrap();
}

/// A K-UBM folder given to `kubm eval` directly runs with the
/// `monitor.toml` beside it (where `kubm tune --write-config` puts it) or
/// inside it, says which, and refuses one in each place before writing
/// anything.
#[test]
fn eval_of_one_model_folder_runs_with_its_monitor_toml() {
    let dir = tempfile::tempdir().unwrap();
    let model = crate::common::fixture_model_in(dir.path());
    let beside = model.parent().unwrap().join("monitor.toml");
    let inside = model.join("monitor.toml");
    let toml = "[rule]\nthreshold = 123.5\ndebounce = 2\n\n[splice]\nmax_step_delta = [0.05]\n";
    // `kubm eval` of one short nominal episode of `model`; its stderr.
    let eval = |model: &Path, out: &Path| {
        let out = crate::common::kubm(&[
            "eval",
            "--model",
            s(model),
            "--episodes",
            "1",
            "--scenario",
            "nominal",
            "--steps",
            "20",
            "--no-baselines",
            "--out",
            s(out),
        ]);
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(out.status.success(), "{err}");
        err
    };
    let ran_with = |out: &Path| -> serde_json::Value {
        let run: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).unwrap()).unwrap();
        run["tasks"]["relocate"].clone()
    };
    // None: kubm's defaults, and the run says so.
    let out = dir.path().join("eval-defaults");
    let said = eval(&model, &out);
    assert!(
        said.contains("relocate: monitor settings: kubm's defaults"),
        "{said}"
    );
    let run = ran_with(&out);
    assert_eq!(run["monitor"]["rule"]["threshold"], 8.0, "{run}");
    assert!(run["monitor_toml"].is_null(), "{run}");
    // Beside the folder, then inside it: its settings, and the file named.
    for file in [&beside, &inside] {
        std::fs::write(file, toml).unwrap();
        let out = dir.path().join(format!(
            "eval-{}",
            file.parent()
                .unwrap()
                .file_name()
                .unwrap()
                .to_str()
                .unwrap()
        ));
        let said = eval(&model, &out);
        let shown = file.to_path_buf();
        assert!(
            said.contains(&format!("relocate: monitor settings: {}", shown.display())),
            "{said}"
        );
        let run = ran_with(&out);
        assert_eq!(run["monitor"]["rule"]["threshold"], 123.5, "{run}");
        assert_eq!(run["monitor"]["rule"]["debounce"], 2, "{run}");
        assert_eq!(run["monitor"]["splice"]["max_step_delta"][0], 0.05, "{run}");
        assert_eq!(run["monitor_toml"], shown.display().to_string(), "{run}");
        std::fs::remove_file(file).unwrap();
    }
    // One in each place: refused, both named, nothing written.
    std::fs::write(&beside, toml).unwrap();
    std::fs::write(&inside, toml).unwrap();
    let refused = dir.path().join("eval-refused");
    let err = fails(&[
        "eval",
        "--model",
        s(&model),
        "--episodes",
        "1",
        "--out",
        s(&refused),
    ]);
    assert!(
        err.contains("two for the model")
            && err.contains(&beside.display().to_string())
            && err.contains(&inside.display().to_string()),
        "{err}"
    );
    assert!(!refused.exists(), "an output folder was written");
    // Through a symbolic link: the file beside the link, not beside where
    // it leads.
    std::fs::remove_file(&inside).unwrap();
    let links = dir.path().join("links");
    std::fs::create_dir(&links).unwrap();
    std::os::unix::fs::symlink(&model, links.join("kubm")).unwrap();
    std::fs::write(links.join("monitor.toml"), "[rule]\nthreshold = 55.0\n").unwrap();
    let out = dir.path().join("eval-link");
    eval(&links.join("kubm"), &out);
    let run = ran_with(&out);
    assert_eq!(run["monitor"]["rule"]["threshold"], 55.0, "{run}");
}

#[test]
fn relocate_runs_closed_loop() {
    smoke("relocate");
}

#[test]
fn reorient_runs_closed_loop() {
    smoke("reorient");
}

#[test]
fn open_runs_closed_loop() {
    smoke("open");
}

#[test]
fn expert_succeeds_closed_loop_and_scores_are_sane() {
    let task = TaskKind::Open;
    let sc = Scenario::Perturb {
        step: 15,
        goal: false,
    };
    let mut expert = ExpertRunner::new(task);
    let runs = run_episodes(&mut expert, task, sc, 4, 7, 100, |_| {}).unwrap();
    let s = score("expert", task, sc, &runs);
    assert_eq!(s.episodes, 4);
    assert_eq!(s.success_rate, 1.0);
    assert!(s.trigger_ratio.is_none(), "the expert has no monitor");
    assert!(s.jerk_arm > 0.0 && s.jerk_hand > 0.0);
    assert_eq!(runs[0].commands.len(), 100 * 9);
    assert_eq!(runs[0].event_step, Some(15));
    for r in &runs {
        assert_eq!(r.end_goal_error, Some(0.0), "the door ends open: {r:?}");
    }
}

#[test]
fn the_goal_error_measures_the_distance_to_the_success_condition() {
    use kubm::sim::Env;
    use kubm::sim::tasks::{OPEN_ANGLE_RAD, RELOCATE_TOL_M, REORIENT_TOL_RAD};
    for task in TaskKind::ALL {
        let cfg = Scenario::Nominal.sim_config(task, 3, 11, 100);
        for i in 0..3 {
            // Before anything moves: the door is shut, the bar is 30-65 degrees off
            // its goal, the puck 6-12 cm from it.
            let env = Env::new(&cfg, i);
            let start = env.goal_error().unwrap();
            match task {
                TaskKind::Open => assert!((start - OPEN_ANGLE_RAD).abs() < 1e-9, "{start}"),
                TaskKind::Reorient => assert!(
                    (30f64.to_radians() - 1e-9..=65f64.to_radians() + 1e-9).contains(&start),
                    "{start}"
                ),
                TaskKind::Relocate => {
                    assert!((0.06 - 1e-9..=0.12 + 1e-9).contains(&start), "{start}")
                }
            }
        }
        // The expert ends every successful episode inside the tolerance.
        let mut expert = ExpertRunner::new(task);
        let runs = run_episodes(&mut expert, task, Scenario::Nominal, 3, 11, 100, |_| {}).unwrap();
        let tol = match task {
            TaskKind::Relocate => RELOCATE_TOL_M,
            TaskKind::Reorient => REORIENT_TOL_RAD,
            TaskKind::Open => 1e-9,
        };
        for r in runs.iter().filter(|r| r.success) {
            let e = r.end_goal_error.unwrap();
            assert!(e < tol, "{task:?}: ends {e} from the goal after succeeding");
        }
        assert!(runs.iter().any(|r| r.success), "{task:?}");
    }
}

#[test]
fn bad_eval_and_tune_input_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let err = fails(&[
        "eval",
        "--model",
        s(dir.path()),
        "--tasks",
        "open",
        "--out",
        s(&dir.path().join("o")),
    ]);
    assert!(err.contains("no model for task `open`"), "{err}");
    let err = fails(&[
        "eval",
        "--model",
        s(dir.path()),
        "--tasks",
        "fly",
        "--out",
        s(dir.path()),
    ]);
    // clap names the flag, the value and the possible values.
    assert!(
        err.contains("--tasks") && err.contains("'fly'") && err.contains("relocate"),
        "{err}"
    );
    let err = fails(&[
        "eval",
        "--model",
        s(dir.path()),
        "--scenario",
        "storm",
        "--out",
        s(dir.path()),
    ]);
    assert!(
        err.contains("--scenario") && err.contains("'storm'") && err.contains("blackout"),
        "{err}"
    );
    let err = fails(&["tune", "--model", s(dir.path()), "--simulate", "2"]);
    assert!(err.contains("model.json"), "{err}");
}

/// `kubm tune` of the model in `model` on 4 simulated scene pairs from seed
/// 2000, with the debounce values `debounce`, `verify` closed-loop candidates
/// and then `rest`, writing its tables to `out` and its recommendation to
/// `config`; its standard output.
fn tune_simulated(
    model: &Path,
    out: &Path,
    config: &Path,
    debounce: &str,
    verify: &str,
    rest: &[&str],
) -> String {
    let mut args = vec![
        "tune",
        "--model",
        s(model),
        "--simulate",
        "4",
        "--seed",
        "2000",
        "--debounce",
        debounce,
        "--verify",
        verify,
    ];
    args.extend_from_slice(rest);
    args.extend(["--out", s(out), "--write-config", s(config)]);
    ok(&args)
}

/// `kubm tune` starts from the model's own `monitor.toml`: its runs use the
/// robot's settings there (rate limit, splice search, visibility floor,
/// replan state), the file it rewrites keeps them beside what tune chose
/// (the metric's window too), and `kubm eval` then measures its row (the
/// rate limit of 0.001 per step binds: at kubm's default of 0.2 the arm's
/// jerk is 4-8x higher on these scenes). The settings tune chooses (rule,
/// period) are not taken from the file.
#[test]
fn tune_keeps_the_models_own_settings_and_runs_with_them() {
    let dir = tempfile::tempdir().unwrap();
    let model = crate::common::fixture_model_in(dir.path());
    let monitor = dir.path().join("relocate").join("monitor.toml");
    std::fs::write(
        &monitor,
        "min_visible = 5\nreplan_from_command = false\nhorizon = 60\nreplan_every_steps = 3\n\
         [rule]\nthreshold = 999.0\n[splice]\nmax_step_delta = [0.001]\nsearch_steps = 7\n",
    )
    .unwrap();
    let tune_out = dir.path().join("tune");
    let said = tune_simulated(
        &model,
        &tune_out,
        &monitor,
        "1",
        "2",
        &[
            "--metric",
            "motion",
            "--motion-steps",
            "3",
            "--periodic",
            "0",
            "--replan",
            "on",
            "--replan-from-start",
            "off",
            "--threshold-shape",
            "off",
            "--blend-steps",
            "10",
        ],
    );
    assert!(said.contains("closed loop with replanning"), "{said}");
    let cfg = crate::common::read_monitor_toml(&monitor);
    assert_eq!(cfg.splice.max_step_delta, vec![0.001]);
    assert_eq!(cfg.splice.search_steps, 7);
    assert_eq!(cfg.min_visible, 5);
    assert!(!cfg.replan_from_command);
    assert_eq!(cfg.horizon, 60);
    assert_eq!(cfg.metric, kubm::monitor::ErrorMetric::Motion);
    assert_eq!(cfg.motion_steps, 3);
    assert_eq!(cfg.replan_every_steps, 0, "a period tune did not choose");
    assert!(cfg.rule.threshold < 999.0, "{cfg:?}");
    let verified = std::fs::read_to_string(tune_out.join("closed_loop.csv")).unwrap();
    let (header, table) = numeric_csv(&verified);
    let row = written_row(&header, &table, &cfg, cfg.replan).expect("the written rule ran");
    eval_measures_the_row(
        dir.path(),
        &dir.path().join("eval"),
        &header,
        row,
        &verified,
    );
}

/// `kubm tune --objective success` writes the closed-loop row with the highest
/// mean success within the false-trigger budget (over both threshold
/// families, the periods and the regrasp replan), unless the plan alone does
/// better, and the written settings are what that row ran.
#[test]
fn the_success_objective_keeps_the_best_closed_loop_row() {
    let dir = tempfile::tempdir().unwrap();
    let kubm_dir = dir.path().join("kubm");
    crate::common::train_tiny(dir.path(), &kubm_dir, 3);
    let out = dir.path().join("tune");
    let monitor = dir.path().join("monitor.toml");
    let said = tune_simulated(
        &kubm_dir,
        &out,
        &monitor,
        "1,2",
        "2",
        &[
            "--periodic",
            "3",
            "--objective",
            "success",
            "--max-false",
            "2",
        ],
    );
    assert!(said.contains("objective success: threshold"), "{said}");
    let cfg = crate::common::read_monitor_toml(&monitor);
    let text = std::fs::read_to_string(out.join("closed_loop.csv")).unwrap();
    let (header, table) = numeric_csv(&text);
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let score = |r: &Vec<f64>| r[col("nominal_success")] + r[col("perturbed_success")];
    let within = |r: &&Vec<f64>| r[col("false_triggers_per_episode")] <= 2.0 + 1e-12;
    let best = table
        .iter()
        .filter(|r| r[col("replan")] == 1.0)
        .filter(within)
        .map(score)
        .fold(f64::NEG_INFINITY, f64::max);
    // Regrasp rows ran for both families (with and without a shape).
    let regrasp_shapes: std::collections::BTreeSet<u8> = table
        .iter()
        .filter(|r| r[col("replan_from_start")] == 1.0 && r[col("replan")] == 1.0)
        .map(|r| r[col("shaped")] as u8)
        .collect();
    assert_eq!(regrasp_shapes.len(), 2, "{text}");
    let kept = written_row(&header, &table, &cfg, true)
        .expect("the written settings ran closed loop with replanning");
    assert!((score(kept) - best).abs() < 1e-12, "{text}\n{cfg:?}");
    let alone = table.iter().find(|r| r[col("replan")] == 0.0).unwrap();
    assert_eq!(cfg.replan, score(kept) >= score(alone) - 1e-9, "{text}");
}

/// `kubm tune --max-jerk-ratio R` never writes settings that replan with
/// more than R times the plan alone's RMS arm jerk, nominal or perturbed:
/// with the budget set below the jerk of what tune keeps without one, it
/// writes a smoother blend or period, or monitors only and says why.
#[test]
fn a_jerk_budget_passes_over_rows_that_replan_too_roughly() {
    let dir = tempfile::tempdir().unwrap();
    let kubm_dir = dir.path().join("kubm");
    crate::common::train_tiny(dir.path(), &kubm_dir, 3);
    let tune = |name: &str, extra: &[String]| {
        let out = dir.path().join(name);
        let monitor = dir.path().join(format!("{name}.toml"));
        let mut rest = vec![
            "--periodic",
            "0",
            "--threshold-shape",
            "off",
            "--replan-from-start",
            "on",
            // Switching at once is the roughest splice.
            "--blend-steps",
            "0,10",
            "--objective",
            "success",
            "--max-false",
            "2",
        ];
        rest.extend(extra.iter().map(String::as_str));
        let said = tune_simulated(&kubm_dir, &out, &monitor, "1,2", "2", &rest);
        let cfg = crate::common::read_monitor_toml(&monitor);
        let text = std::fs::read_to_string(out.join("closed_loop.csv")).unwrap();
        (said, cfg, text)
    };
    // The plan alone's jerk: its rows (replan = 0) from a run that may monitor only.
    let (_, _, probe) = tune("probe", &[]);
    let (header, table) = numeric_csv(&probe);
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let alone = table.iter().find(|r| r[col("replan")] == 0.0).unwrap();
    let (alone_nominal, alone_perturbed) = (
        alone[col("nominal_jerk_arm")],
        alone[col("perturbed_jerk_arm")],
    );
    assert!(alone_nominal > 0.0 && alone_perturbed > 0.0, "{probe}");
    let ratio = |r: &Vec<f64>| {
        (r[col("nominal_jerk_arm")] / alone_nominal)
            .max(r[col("perturbed_jerk_arm")] / alone_perturbed)
    };
    let written = |table: &[Vec<f64>], cfg| written_row(&header, table, cfg, true).cloned();
    // Without a budget, replanning as the success objective chooses, well
    // above the plan alone's jerk.
    let (_, free_cfg, free_text) = tune("free", &["--replan".into(), "on".into()]);
    let table = numeric_csv(&free_text).1;
    assert!(free_cfg.replan, "{free_text}");
    let free_kept = written(&table, &free_cfg).expect("the free run's written row");
    assert!(ratio(&free_kept) > 1.2, "{free_text}\n{free_cfg:?}");
    // A budget between the plan alone and what the free run kept.
    let budget = (1.0 + ratio(&free_kept)) / 2.0;
    let (said, cfg, text) = tune("budget", &["--max-jerk-ratio".into(), budget.to_string()]);
    assert!(said.contains("jerk budget: "), "{said}");
    // It states the plan alone's jerk as the table has it, to three
    // significant figures whatever the jerk's scale.
    let stated: f64 = said
        .split("RMS arm jerk (")
        .nth(1)
        .and_then(|rest| rest.split(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no plan-alone jerk in {said}"));
    assert!(
        (stated - alone_nominal).abs() <= 5e-3 * alone_nominal,
        "{stated} against {alone_nominal}: {said}"
    );
    let (header2, table) = numeric_csv(&text);
    assert_eq!(header2, header);
    if cfg.replan {
        let kept = written(&table, &cfg).expect("the written settings ran with replanning");
        assert!(ratio(&kept) <= budget * (1.0 + 1e-9), "{text}\n{cfg:?}");
    } else {
        assert!(
            said.contains("above the jerk budget") || said.contains("does not win"),
            "{said}"
        );
    }
    // The free run's choice is not written again.
    assert!(
        !cfg.replan || written(&table, &cfg).is_some_and(|r| r != free_kept),
        "{text}\n{cfg:?}"
    );
}

/// `kubm tune --simulate` recommends from closed-loop runs with replanning,
/// so on the same scenes `kubm eval` measures exactly the figures tune gave.
#[test]
fn tune_figures_are_what_eval_measures_on_the_same_scenes() {
    let dir = tempfile::tempdir().unwrap();
    let task_dir = crate::common::tiny_relocate_task(dir.path());
    let root = dir.path().join("models");
    let tune_out = dir.path().join("tune");
    let monitor = task_dir.join("monitor.toml");
    let said = tune_simulated(
        &task_dir.join("kubm"),
        &tune_out,
        &monitor,
        "1,3",
        "2",
        &[
            "--periodic",
            "2,5",
            "--periodic-min-gain",
            "0",
            "--replan-from-start",
            "on",
        ],
    );
    assert!(said.contains("closed loop with replanning"), "{said}");
    assert!(
        said.contains("with a replan every 2 steps as well") && said.contains("every 5 steps"),
        "{said}"
    );
    // The kept settings ran with each blend length of the default list.
    for b in [10, 20, 40] {
        assert!(
            said.contains(&format!("the splice blending over {b} steps")),
            "{said}"
        );
    }
    let cfg = crate::common::read_monitor_toml(&monitor);
    let verified = std::fs::read_to_string(tune_out.join("closed_loop.csv")).unwrap();
    let (header, table) = numeric_csv(&verified);
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let shaped = f64::from(u8::from(!cfg.threshold_shape.is_empty()));
    let row = written_row(&header, &table, &cfg, cfg.replan).expect(
        "the written rule (shape, period, replan mode and blend) is one of those run closed loop",
    );
    let default_blend = kubm::monitor::SpliceConfig::default().blend_steps as f64;
    let rows = |period_set: bool, from_start: f64, of_shape: Option<f64>| {
        table
            .iter()
            .filter(|r| {
                (r[col("replan_every_steps")] != 0.0) == period_set
                    && r[col("replan_from_start")] == from_start
                    && r[col("replan")] == 1.0
                    && r[col("blend_steps")] == default_blend
                    && of_shape.is_none_or(|s| r[col("shaped")] == s)
            })
            .count()
    };
    // Periodic rows are the kept rule with a period: two of them. The
    // regrasp replan runs every candidate rule of the kept shape again;
    // the candidates ran with and without a shape.
    assert_eq!(rows(true, 0.0, None), 2, "{verified}");
    assert_eq!(
        rows(false, 1.0, None) + rows(true, 1.0, None),
        rows(false, 0.0, Some(shaped)),
        "{verified}"
    );
    assert!(rows(false, 0.0, Some(1.0 - shaped)) > 0, "{verified}");
    // Replanning is kept only when it wins against the plan alone (the same
    // rule, triggers recorded, no replan); a tie monitors only.
    let alone = table
        .iter()
        .find(|r| r[col("replan")] == 0.0)
        .expect("the plan alone ran");
    // The kept settings ran with every blend length; the best is what was
    // compared with the plan alone.
    let mean = |r: &Vec<f64>| r[col("nominal_success")] + r[col("perturbed_success")];
    let replanning = table
        .iter()
        .filter(|r| {
            r[col("replan")] == 1.0
                && (0..col("replan")).all(|c| r[c] == row[c])
                && (col("replan") + 1..=col("replan_from_start")).all(|c| r[c] == row[c])
        })
        .map(mean)
        .fold(f64::NEG_INFINITY, f64::max);
    assert!(replanning.is_finite(), "{verified}");
    if cfg.replan {
        // The written rule's rows, one per blend length: the written blend
        // has the best mean success (ties: the longest).
        let same = |r: &&Vec<f64>| {
            r[col("replan")] == 1.0
                && (0..col("replan")).all(|c| r[c] == row[c])
                && (col("replan") + 1..=col("replan_from_start")).all(|c| r[c] == row[c])
        };
        let blends: Vec<(f64, f64)> = table
            .iter()
            .filter(same)
            .map(|r| (r[col("blend_steps")], mean(r)))
            .collect();
        assert_eq!(blends.len(), 3, "{verified}");
        let longest_best = blends
            .iter()
            .filter(|(_, m)| *m >= replanning - 1e-9)
            .map(|(b, _)| *b)
            .fold(f64::NEG_INFINITY, f64::max);
        assert_eq!(cfg.splice.blend_steps as f64, longest_best, "{verified}");
    }
    assert_eq!(cfg.replan, replanning > mean(alone) + 1e-9, "{verified}");
    assert_eq!(
        !cfg.replan,
        said.contains("the recommendation monitors only"),
        "{said}"
    );
    assert_eq!(
        cfg.replan_every_steps != 0,
        said.contains("; kept: `replan_every_steps`"),
        "{said}"
    );
    // `on`: the regrasp replan and its best rule are what tune writes (and
    // what eval must then reproduce).
    assert!(cfg.replan_from_start, "{said}");
    assert!(said.contains("; kept: `replan_from_start`"), "{said}");
    eval_measures_the_row(&root, &dir.path().join("eval"), &header, row, &verified);
}

/// A monitor-only recommendation (`--replan off`, or auto when replanning
/// loses) picks its rule from every candidate run the way it will run, the
/// plan alone with triggers recorded: the highest trigger ratio within the
/// false-trigger budget, and `kubm eval` then measures those figures.
#[test]
fn a_monitor_only_rule_is_chosen_on_monitor_only_runs() {
    let dir = tempfile::tempdir().unwrap();
    let task_dir = crate::common::tiny_relocate_task(dir.path());
    let root = dir.path().join("models");
    let tune_out = dir.path().join("tune");
    let monitor = task_dir.join("monitor.toml");
    let max_false = 0.5;
    let said = tune_simulated(
        &task_dir.join("kubm"),
        &tune_out,
        &monitor,
        "1,3",
        "3",
        &[
            "--periodic",
            "4",
            "--replan",
            "off",
            "--max-false",
            &max_false.to_string(),
        ],
    );
    assert!(
        said.contains("monitor only, the rule chosen again"),
        "{said}"
    );
    let cfg = crate::common::read_monitor_toml(&monitor);
    assert!(!cfg.replan && cfg.replan_every_steps == 0 && !cfg.replan_from_start);
    let text = std::fs::read_to_string(tune_out.join("closed_loop.csv")).unwrap();
    let (header, table) = numeric_csv(&text);
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let alone: Vec<&Vec<f64>> = table.iter().filter(|r| r[col("replan")] == 0.0).collect();
    // Every candidate of both families ran without replanning.
    let with_replan = table
        .iter()
        .filter(|r| {
            r[col("replan")] == 1.0
                && r[col("replan_every_steps")] == 0.0
                && r[col("replan_from_start")] == 0.0
        })
        .count();
    assert_eq!(alone.len(), with_replan, "{text}");
    let shaped = f64::from(u8::from(!cfg.threshold_shape.is_empty()));
    let row = alone
        .iter()
        .find(|r| {
            r[col("threshold")] == cfg.rule.threshold
                && r[col("debounce")] as usize == cfg.rule.debounce
                && r[col("shaped")] == shaped
        })
        .expect("the written rule ran monitor only");
    let false_of = |r: &&Vec<f64>| r[col("false_triggers_per_episode")];
    let within: Vec<&&Vec<f64>> = alone.iter().filter(|r| false_of(r) <= max_false).collect();
    if within.is_empty() {
        let fewest = alone.iter().map(false_of).fold(f64::INFINITY, f64::min);
        assert_eq!(false_of(row), fewest, "{text}");
    } else {
        let best = within
            .iter()
            .map(|r| r[col("trigger_ratio")])
            .fold(f64::NEG_INFINITY, f64::max);
        assert!(false_of(row) <= max_false, "{text}\n{cfg:?}");
        assert_eq!(row[col("trigger_ratio")], best, "{text}\n{cfg:?}");
    }
    // Success does not depend on a rule that only watches.
    let first = alone[0];
    assert!(alone.iter().all(|r| {
        r[col("nominal_success")] == first[col("nominal_success")]
            && r[col("perturbed_success")] == first[col("perturbed_success")]
    }));
    eval_measures_the_row(&root, &dir.path().join("eval"), &header, row, &text);
}

/// The row of tune's `closed_loop.csv` (`header`, `table`) that ran the
/// written settings `cfg` (rule, threshold shape, period, regrasp, blend),
/// with replanning or monitoring only.
fn written_row<'a>(
    header: &[String],
    table: &'a [Vec<f64>],
    cfg: &kubm::monitor::MonitorConfig,
    replan: bool,
) -> Option<&'a Vec<f64>> {
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let flag = |b: bool| f64::from(u8::from(b));
    table.iter().find(|r| {
        r[col("threshold")] == cfg.rule.threshold
            && r[col("debounce")] as usize == cfg.rule.debounce
            && r[col("replan_every_steps")] as usize == cfg.replan_every_steps
            && r[col("replan_from_start")] == flag(cfg.replan_from_start)
            && r[col("shaped")] == flag(!cfg.threshold_shape.is_empty())
            && r[col("replan")] == flag(replan)
            && blend_matches(r[col("blend_steps")], cfg)
    })
}

/// Whether a `blend_steps` cell of tune's `closed_loop.csv` is the written
/// splice's (empty, NaN here, on rows that do not replan: any blend).
fn blend_matches(cell: f64, cfg: &kubm::monitor::MonitorConfig) -> bool {
    cell.is_nan() || cell == cfg.splice.blend_steps as f64
}

/// `kubm eval` of the models under `root` on tune's scenes (4 per scenario
/// from seed 2000) measures the figures of `row` of tune's `closed_loop.csv`
/// (its `header`) for the written settings.
fn eval_measures_the_row(root: &Path, out: &Path, header: &[String], row: &[f64], table: &str) {
    ok(&[
        "eval",
        "--model",
        s(root),
        "--tasks",
        "relocate",
        "--episodes",
        "4",
        "--seed",
        "2000",
        "--scenario",
        "nominal,perturb",
        "--no-baselines",
        "--out",
        s(out),
        "-q",
    ]);
    let scores = std::fs::read_to_string(out.join("scores.csv")).unwrap();
    let field = |scenario: &str, column: usize| {
        crate::common::eval_score(&scores, "relocate", scenario, "kubm + replan", column)
    };
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    // scores.csv: success_rate is column 4, trigger_ratio 5,
    // false_triggers_per_episode 7, jerk_arm 10.
    let close = |a: f64, b: f64| (a - b).abs() < 1e-3;
    let close_rel = |a: f64, b: f64| (a - b).abs() <= 1e-6 * a.abs().max(1.0);
    assert!(
        close(field("perturb", 5), row[col("trigger_ratio")])
            && close(field("nominal", 7), row[col("false_triggers_per_episode")])
            && close(field("nominal", 4), row[col("nominal_success")])
            && close(field("perturb", 4), row[col("perturbed_success")])
            && close_rel(field("nominal", 10), row[col("nominal_jerk_arm")])
            && close_rel(field("perturb", 10), row[col("perturbed_jerk_arm")]),
        "{scores}\n{table}"
    );
}

/// What `kubm eval` runs as "kubm open loop" is exactly the plan
/// `eval-open-loop` scores: the commands executed in the simulator are the
/// plan from the recorded first observation of the same scene.
#[test]
fn the_open_loop_policy_executes_the_open_loop_plan() {
    use kubm::eval::closed_loop::{MonitoredRunner, record_run};
    use kubm::monitor::MonitorConfig;
    let dir = tempfile::tempdir().unwrap();
    let model_dir = crate::common::tiny_model(dir.path());
    let m = kubm::model::load_model(&model_dir).unwrap();
    let planner = kubm::plan::Planner::from_model(&m).unwrap();
    let steps = 40;
    let cfg = Scenario::Nominal.sim_config(TaskKind::Relocate, 2, 1000, steps);
    let open = MonitorConfig {
        replan: false,
        replan_on_goal_change: false,
        horizon: steps,
        ..MonitorConfig::default()
    };
    for index in 0..2 {
        let expert = kubm::eval::closed_loop::record_run(
            &mut ExpertRunner::new(TaskKind::Relocate),
            &cfg,
            index,
            |_, _, _| true,
        )
        .unwrap();
        let mut runner = MonitoredRunner::new("kubm open loop", &planner, open.clone());
        let run = record_run(&mut runner, &cfg, index, |_, _, _| true).unwrap();
        let xi0 = kubm::plan::initial_state(&m.meta, &planner, &expert.episode).unwrap();
        let plan = planner.plan(&xi0, steps);
        let mut worst = 0.0f64;
        let mut moved = 0.0f64;
        for t in 0..steps {
            for (j, &p) in plan.action(t).iter().enumerate() {
                worst = worst.max((run.episode.a.row(t)[j] - f64::from(p)).abs());
                moved = moved.max((run.episode.a.row(t)[j] - run.episode.a.row(0)[j]).abs());
            }
        }
        assert!(
            moved > 1e-3,
            "scene {index}: the plan does not move ({moved})"
        );
        assert!(
            worst < 1e-4,
            "scene {index}: executed commands differ from the plan by {worst}"
        );
    }
}

/// A replan period is kept only when it pays on both scenarios, by the gain
/// asked for; the best such period wins.
#[test]
fn a_replan_period_is_kept_only_when_it_raises_success_on_both_scenarios() {
    use kubm::eval::tune::{VerifiedPoint, recommend_period};
    let point = |nominal: f64, perturbed: f64| VerifiedPoint {
        threshold: 50.0,
        debounce: 1,
        trigger_ratio: 0.0,
        false_triggers_per_episode: 0.0,
        mean_delay_steps: None,
        nominal_success: nominal,
        perturbed_success: perturbed,
        nominal_jerk_arm: 0.0,
        perturbed_jerk_arm: 0.0,
    };
    let rule = point(0.2, 0.1);
    // Reorient-like: both periods pay, every 10 pays most.
    let runs = [(5, point(0.5, 0.5)), (10, point(0.6, 0.52))];
    assert_eq!(recommend_period(&rule, &runs, 0.1), Some(10));
    // Relocate-like: the period raises perturbed success but loses nominal.
    let runs = [(5, point(0.1, 0.4))];
    assert_eq!(recommend_period(&rule, &runs, 0.1), None);
    // A gain below the one asked for is not enough; exactly the gain is.
    let runs = [(5, point(0.25, 0.15))];
    assert_eq!(recommend_period(&rule, &runs, 0.1), None);
    assert_eq!(recommend_period(&rule, &runs, 0.05), Some(5));
    assert_eq!(recommend_period(&rule, &[], 0.0), None);
}

/// Of the kept settings run with each splice blend length, tune keeps the
/// highest mean success within the false-trigger budget, the longest blend of
/// a tie (its commands are the smoothest).
#[test]
fn the_longest_blend_of_the_best_success_within_the_budget_is_kept() {
    use kubm::eval::tune::{VerifiedPoint, recommend_blend};
    let point = |nominal: f64, perturbed: f64, false_triggers: f64| VerifiedPoint {
        threshold: 50.0,
        debounce: 1,
        trigger_ratio: 0.0,
        false_triggers_per_episode: false_triggers,
        mean_delay_steps: None,
        nominal_success: nominal,
        perturbed_success: perturbed,
        nominal_jerk_arm: 0.0,
        perturbed_jerk_arm: 0.0,
    };
    // 10 and 20 tie on the mean (0.58 + 0.40 against 0.60 + 0.38): the longer.
    let runs = [
        (10, point(0.58, 0.40, 0.0)),
        (20, point(0.60, 0.38, 0.1)),
        (40, point(0.48, 0.40, 0.0)),
    ];
    assert_eq!(recommend_blend(&runs, 0.1), Some(20));
    // Over the budget, a better blend is not kept.
    let mut more = runs.to_vec();
    more.push((60, point(0.70, 0.70, 0.5)));
    assert_eq!(recommend_blend(&more, 0.2), Some(20));
    assert_eq!(recommend_blend(&more, 0.5), Some(60));
    assert_eq!(recommend_blend(&runs, 0.05), Some(10));
    assert_eq!(recommend_blend(&runs[1..2], 0.0), None);
    assert_eq!(recommend_blend(&[], 1.0), None);
}

/// The reactive baseline as a plan source (how it runs through a bridge):
/// each plan is the network's chunk from the previous and the current
/// observation the monitor handed it, the current one twice at an
/// episode's first step, the last command held past the chunk.
#[test]
fn the_reactive_plan_source_reads_the_last_two_observations() {
    use kubm::eval::reactive_plan::ReactivePlans;
    use kubm::monitor::PlanSource;
    let dir = tempfile::tempdir().unwrap();
    let model = crate::common::tiny_model(dir.path());
    let reactive = dir.path().join("reactive-c4");
    let sample = crate::common::sample_recording();
    ok(&[
        "train-reactive",
        "--data",
        s(&sample),
        "--flow-model",
        s(&model),
        "--chunk",
        "4",
        "--epochs",
        "2",
        "--out",
        s(&reactive),
        "--quiet",
    ]);
    let planner =
        kubm::plan::Planner::from_model(&kubm::model::load_model(&model).unwrap()).unwrap();
    let policy = kubm::plan::reactive::ReactivePolicy::load(&reactive).unwrap();
    let source = ReactivePlans::new(&policy, &planner).expect("the same flow model");
    let r = kubm::recording::read_recording(&sample, &Default::default()).unwrap();
    let ep = &r.episodes[0];
    let tracks = ep.tracks.as_ref().unwrap();
    let obs = |t: usize| {
        (
            ep.q.row(t).to_vec(),
            source.observe_feature(tracks.points_at(t)).unwrap(),
        )
    };
    let goal: Vec<f64> = ep.meta.goal.clone().unwrap_or_default();
    let d_q = policy.meta.d_q;
    let first_rows = |plan: &kubm::plan::Plan| -> Vec<f64> {
        (0..4)
            .flat_map(|k| {
                plan.action(k)
                    .iter()
                    .map(|&v| f64::from(v))
                    .collect::<Vec<_>>()
            })
            .collect()
    };
    let close = |a: &[f64], b: &[f64]| {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-5, "{x} vs {y}");
        }
    };
    let (q0, f0) = obs(0);
    let (q1, f1) = obs(1);
    let (q5, f5) = obs(5);
    source.observe(true, &q0, &f0);
    let plan = source.plan_from(&q0, &f0, &goal, 9);
    assert_eq!((plan.horizon, plan.d_q, plan.d_feat), (9, d_q, 0));
    close(
        &first_rows(&plan),
        &policy.predict(&q0, &f0, &q0, &f0, &goal),
    );
    // Past the chunk the last command holds.
    assert_eq!(plan.action(8), plan.action(3));
    source.observe(false, &q1, &f1);
    let plan = source.plan_from(&q1, &f1, &goal, 9);
    let want = policy.predict(&q0, &f0, &q1, &f1, &goal);
    close(&first_rows(&plan), &want);
    assert_ne!(
        want,
        policy.predict(&q1, &f1, &q1, &f1, &goal),
        "the history matters"
    );
    // A new episode starts the history again.
    source.observe(true, &q5, &f5);
    let plan = source.plan_from(&q5, &f5, &goal, 9);
    close(
        &first_rows(&plan),
        &policy.predict(&q5, &f5, &q5, &f5, &goal),
    );
    // It predicts no points: the monitor has nothing to compare for it.
    assert!(source.predicted_points(&[]).is_none());
    let cfg = source.monitor_config(&kubm::monitor::MonitorConfig::default());
    assert_eq!(cfg.replan_every_steps, 4);
    assert!(cfg.replan && !cfg.replan_from_command);
}
