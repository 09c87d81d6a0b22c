//! `kubm sweep`: a tiny campaign planned, run on the local pool, resumed,
//! collected into mean +- std; the Slurm script run the way a job array runs
//! it, and submitted to a stand-in `sbatch` that records its arguments; the
//! Ray driver against a Ray head started on 127.0.0.1.

use crate::common::{fails, ok, s};

use std::path::Path;
use std::process::Command;

/// A campaign small enough for the tests: the open task, seeds 1 and 2, a
/// tiny network, a few short episodes.
fn tiny_campaign(dir: &Path) -> std::path::PathBuf {
    std::fs::write(
        dir.join("tiny.toml"),
        "[kubm]\nhidden = [32]\nlift_dim = 16\nkoopman_refit = \"off\"\nhorizon = 5\n\
         [flow_ae]\nbatch_size = 8\nlr = 0.01\nmust_beat_mean_frame = false\n",
    )
    .unwrap();
    std::fs::write(
        dir.join("sweep.toml"),
        "tasks = [\"open\"]\nseeds = [1, 2]\ndemos = 6\nval_demos = 2\neval_episodes = 2\n\
         tune_episodes = 2\nepochs = 2\nae_epochs = 2\nsteps = 30\nscenarios = [\"nominal\", \"perturb\"]\n\
         thresholds = [5.0]\n\n[[variants]]\nname = \"tiny\"\nconfig = \"tiny.toml\"\n",
    )
    .unwrap();
    let campaign = dir.join("campaign");
    let printed = ok(&[
        "sweep",
        "plan",
        "--config",
        s(&dir.join("sweep.toml")),
        "--out",
        s(&campaign),
    ]);
    assert!(printed.contains("planned 2 runs"), "{printed}");
    campaign
}

fn summary(campaign: &Path, entry: &str) -> serde_json::Value {
    let path = campaign.join("runs").join(entry).join("summary.json");
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn a_campaign_runs_on_the_local_pool_resumes_and_collects_mean_and_std() {
    let dir = tempfile::tempdir().unwrap();
    let campaign = tiny_campaign(dir.path());
    let printed = ok(&["sweep", "run", s(&campaign), "--jobs", "2"]);
    assert!(printed.contains("ran 2 entries with --jobs 2"), "{printed}");
    let (a, b) = (
        summary(&campaign, "0000-tiny-open-s1"),
        summary(&campaign, "0001-tiny-open-s2"),
    );
    let key = "open_loop.action_rmse";
    let (x, y) = (
        a["metrics"][key].as_f64().unwrap(),
        b["metrics"][key].as_f64().unwrap(),
    );
    assert_ne!(x, y, "two seeds, two models");
    // Two jobs share the cores: each entry's tensor pool gets half of them.
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        (cores / 2).max(1).to_string()
    });
    let log = std::fs::read_to_string(campaign.join("runs/0000-tiny-open-s1/log.txt")).unwrap();
    assert!(
        log.contains(&format!("$ RAYON_NUM_THREADS={threads} kubm train ")),
        "{log}"
    );
    for m in [
        "tuned.perturb.kubm + replan.success",
        "t5.nominal.kubm + replan.false_triggers_per_episode",
    ] {
        assert!(a["metrics"][m].is_number(), "{m}: {a}");
    }

    // Done entries are not run again; a lost step is redone, nothing else.
    let again = ok(&["sweep", "run", s(&campaign), "--index", "0"]);
    assert!(again.contains("is done"), "{again}");
    let run1 = campaign.join("runs/0001-tiny-open-s2");
    let model_time = std::fs::metadata(run1.join("models/open/kubm/model.json"))
        .unwrap()
        .modified()
        .unwrap();
    std::fs::remove_file(run1.join("summary.json")).unwrap();
    std::fs::remove_dir_all(run1.join("eval_t5")).unwrap();
    ok(&["sweep", "run", s(&campaign), "--jobs", "1"]);
    assert_eq!(
        std::fs::metadata(run1.join("models/open/kubm/model.json"))
            .unwrap()
            .modified()
            .unwrap(),
        model_time,
        "the model is kept"
    );
    assert!(run1.join("eval_t5/scores.csv").is_file());
    assert_eq!(
        summary(&campaign, "0001-tiny-open-s2")["metrics"][key].as_f64(),
        Some(y)
    );

    // Tune's prediction for the rule it wrote, and eval's figure minus it.
    let m = &a["metrics"];
    for what in ["false_triggers_per_episode", "trigger_ratio"] {
        let predicted = m[format!("tune.predicted.{what}")].as_f64().unwrap();
        let gap = m[format!("tune_gap.{what}")].as_f64().unwrap();
        let scenario = if what == "trigger_ratio" {
            "perturb"
        } else {
            "nominal"
        };
        let measured = m[format!("tuned.{scenario}.kubm + replan.{what}")]
            .as_f64()
            .unwrap();
        assert!((measured - predicted - gap).abs() < 1e-12, "{what}: {m}");
    }
    // A summary written without them gets them back from the run's files.
    let path = campaign.join("runs/0000-tiny-open-s1/summary.json");
    let mut old: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    old["metrics"]
        .as_object_mut()
        .unwrap()
        .retain(|k, _| !k.starts_with("tune.") && !k.starts_with("tune_gap."));
    std::fs::write(&path, old.to_string()).unwrap();

    let printed = ok(&["sweep", "collect", s(&campaign)]);
    assert!(printed.contains("2 of 2 runs finished"), "{printed}");
    assert!(
        printed.contains("added tune's predictions to 1 summaries"),
        "{printed}"
    );
    assert_eq!(
        summary(&campaign, "0000-tiny-open-s1")["metrics"],
        a["metrics"]
    );
    let mean = (x + y) / 2.0;
    let std = ((x - mean).powi(2) + (y - mean).powi(2)).sqrt(); // n - 1 = 1
    let csv = std::fs::read_to_string(campaign.join("results.csv")).unwrap();
    let row = csv
        .lines()
        .find(|l| l.starts_with(&format!("tiny,open,{key},")))
        .unwrap();
    let f: Vec<f64> = row.split(',').skip(3).map(|v| v.parse().unwrap()).collect();
    assert!(
        (f[0] - mean).abs() < 1e-12 && (f[1] - std).abs() < 1e-12 && f[2] == 2.0,
        "{row}"
    );
    let png = image::open(campaign.join("results.png")).unwrap();
    assert!(png.width() > 400);

    // Bad campaigns and indices are refused with the file and field named.
    let err = fails(&["sweep", "run", s(&campaign), "--index", "7"]);
    assert!(
        err.contains("manifest.json") && err.contains("0 to 1 (2 entries), found 7"),
        "{err}"
    );
    let plan_fails = |name: &str, text: &str, out: &Path| {
        let config = dir.path().join(name);
        std::fs::write(&config, text).unwrap();
        fails(&["sweep", "plan", "--config", s(&config), "--out", s(out)])
    };
    let err = plan_fails(
        "bad.toml",
        "tasks = [\"juggle\"]\nseeds = [1]\n",
        &dir.path().join("x"),
    );
    assert!(
        err.contains("bad.toml") && err.contains("found `juggle`"),
        "{err}"
    );
    let err = plan_fails("other.toml", "tasks = [\"open\"]\nseeds = [9]\n", &campaign);
    assert!(
        err.contains("a different campaign is planned here"),
        "{err}"
    );
}

#[test]
fn the_slurm_script_runs_an_entry_as_a_job_array_task_and_submits() {
    let dir = tempfile::tempdir().unwrap();
    let campaign = tiny_campaign(dir.path());
    // A stand-in sbatch on PATH: it records its arguments and answers as Slurm does.
    let bin = dir.path().join("bin");
    std::fs::create_dir(&bin).unwrap();
    let record = dir.path().join("sbatch.args");
    let fake = bin.join("sbatch");
    std::fs::write(
        &fake,
        format!(
            "#!/bin/sh\necho \"$@\" > {}\necho \"Submitted batch job 4242\"\n",
            s(&record)
        ),
    )
    .unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&fake, std::fs::Permissions::from_mode(0o755)).unwrap();
    let path = format!("{}:{}", s(&bin), std::env::var("PATH").unwrap_or_default());
    let out = Command::new(env!("CARGO_BIN_EXE_kubm"))
        .args([
            "sweep",
            "slurm",
            s(&campaign),
            "--partition",
            "cpu",
            "--max-running",
            "1",
            "--submit",
        ])
        .env("PATH", &path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let printed = String::from_utf8_lossy(&out.stdout);
    assert!(printed.contains("Submitted batch job 4242"), "{printed}");
    let script_path = std::path::absolute(campaign.join("sweep.sbatch")).unwrap();
    assert_eq!(
        std::fs::read_to_string(&record).unwrap().trim(),
        s(&script_path)
    );
    let script = std::fs::read_to_string(&script_path).unwrap();
    for line in [
        "#SBATCH --array=0-1%1",
        "#SBATCH --partition=cpu",
        "#SBATCH --cpus-per-task=2",
        "--index \"$SLURM_ARRAY_TASK_ID\"",
    ] {
        assert!(script.contains(line), "{line} not in:\n{script}");
    }
    // What a node of the array does for task 1.
    let status = Command::new("bash")
        .arg(&script_path)
        .env("SLURM_ARRAY_TASK_ID", "1")
        .status()
        .unwrap();
    assert!(status.success());
    assert!(
        campaign
            .join("runs/0001-tiny-open-s2/summary.json")
            .is_file()
    );
    assert!(
        !campaign
            .join("runs/0000-tiny-open-s1/summary.json")
            .exists(),
        "only task 1 ran"
    );

    // No sbatch at all: the refusal says what is missing.
    let out = Command::new(env!("CARGO_BIN_EXE_kubm"))
        .args(["sweep", "slurm", s(&campaign), "--submit"])
        .env("PATH", "/nonexistent")
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("running sbatch (is Slurm installed here?)")
    );
}

/// Stops the Ray head on drop, so a failing test does not leave it running.
struct RayHead {
    temp: std::path::PathBuf,
    token: std::path::PathBuf,
}

impl Drop for RayHead {
    fn drop(&mut self) {
        let _ = Command::new("ray")
            .args(["stop", "--force"])
            .env("RAY_AUTH_TOKEN_PATH", &self.token)
            .output();
        let _ = std::fs::remove_dir_all(&self.temp);
    }
}

#[test]
fn the_ray_driver_runs_the_entries_on_a_ray_head_on_loopback() {
    let dir = tempfile::tempdir().unwrap();
    let campaign = tiny_campaign(dir.path());
    // Ray's session folder path must stay short (it holds Unix sockets).
    let temp = std::path::PathBuf::from(format!("/tmp/kubm-ray-{}", std::process::id()));
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    // Ray's token authentication, with a token of the test's own (the
    // head, the driver and its workers all read it through RAY_AUTH_TOKEN_PATH).
    let token = dir.path().join("ray_token");
    let secret: String = (0..32)
        .map(|i| {
            format!(
                "{:02x}",
                (std::process::id() as usize * 31 + i * 97 + port as usize) % 256
            )
        })
        .collect();
    std::fs::write(&token, secret).unwrap();
    let head = Command::new("ray")
        .args([
            "start",
            "--head",
            "--node-ip-address",
            "127.0.0.1",
            "--port",
            &port.to_string(),
        ])
        .args([
            "--num-cpus",
            "2",
            "--include-dashboard",
            "false",
            "--disable-usage-stats",
        ])
        .arg(format!("--temp-dir={}", temp.display()))
        .env("RAY_AUTH_TOKEN_PATH", &token)
        .output()
        .expect("the `ray` CLI runs (./check.sh installs the ray package)");
    let _guard = RayHead {
        temp,
        token: token.clone(),
    };
    assert!(
        head.status.success(),
        "ray start: {}",
        String::from_utf8_lossy(&head.stderr)
    );
    let address = format!("127.0.0.1:{port}");
    let out = Command::new(env!("CARGO_BIN_EXE_kubm"))
        .args(["sweep", "ray", s(&campaign), "--address", &address])
        .env("RAY_AUTH_TOKEN_PATH", &token)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let printed = String::from_utf8_lossy(&out.stdout);
    let report: serde_json::Value = serde_json::from_str(printed.trim()).unwrap();
    assert_eq!(report["entries"], 2, "{report}");
    assert_eq!(report["failed"], serde_json::json!([]));
    assert_eq!(report["nodes"], 1);
    for e in ["0000-tiny-open-s1", "0001-tiny-open-s2"] {
        assert!(summary(&campaign, e)["metrics"]["open_loop.action_rmse"].is_number());
    }
}
