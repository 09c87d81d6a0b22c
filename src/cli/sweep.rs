//! `kubm sweep`: seed sweeps on an engine that already exists. `plan` writes
//! the manifest of a campaign (`kubm::eval::campaign`); `run --index N` runs
//! one entry (each step a kubm process, skipped when its output exists, so a
//! run is idempotent and resumes where it stopped); `run` without an index
//! runs every pending entry on a local pool of `--jobs` processes; `slurm`
//! writes (and with `--submit` submits) a job-array script; `ray` writes and
//! starts a Ray driver whose tasks shell out to `kubm sweep run`; `collect`
//! builds the mean +- std tables and a plot.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};

use kubm::eval::campaign::{self, Entry, MANIFEST, Manifest, RunSummary, SUMMARY, SweepConfig};

use super::common::write_text;
use super::threads::THREADS_VAR;

#[derive(Subcommand)]
pub enum SweepCommand {
    /// Write the manifest of runs (tasks x seeds x variants; thresholds inside each run).
    #[command(after_help = "Example:\n  kubm sweep plan --config sweep.toml --out sweeps/default")]
    Plan(PlanArgs),
    /// Run one entry (--index), or every pending entry on a local pool of --jobs processes.
    #[command(
        after_help = "Examples:\n  kubm sweep run sweeps/default --index 3\n  kubm sweep run sweeps/default --jobs 2"
    )]
    Run(RunArgs),
    /// Write a Slurm job-array script for the campaign (and submit it with --submit).
    #[command(
        after_help = "Example:\n  kubm sweep slurm sweeps/default --partition cpu --time 02:00:00 --submit"
    )]
    Slurm(SlurmArgs),
    /// Write and start a Ray driver: one Ray task per entry, each running `kubm sweep run`.
    #[command(
        after_help = "Examples:\n  kubm sweep ray sweeps/default                 # a local Ray\n  \
                      kubm sweep ray sweeps/default --address 10.0.0.5:6379"
    )]
    Ray(RayArgs),
    /// Build the tables (mean +- std over seeds) and a plot from the finished runs.
    #[command(after_help = "Example:\n  kubm sweep collect sweeps/default")]
    Collect(CollectArgs),
}

#[derive(Args)]
pub struct PlanArgs {
    /// The campaign: tasks, seeds, variants, thresholds, data and evaluation sizes.
    #[arg(long)]
    config: PathBuf,
    /// Campaign folder (manifest.json, data/, runs/).
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
pub struct RunArgs {
    dir: PathBuf,
    /// The entry to run; without it, every pending entry.
    #[arg(long)]
    index: Option<usize>,
    /// Entries run at once on this machine (without --index); each gets the
    /// cores / jobs tensor threads unless RAYON_NUM_THREADS is set.
    #[arg(long, default_value_t = 1)]
    jobs: usize,
}

#[derive(Args)]
pub struct SlurmArgs {
    dir: PathBuf,
    #[arg(long)]
    partition: Option<String>,
    /// Time limit of one entry (HH:MM:SS).
    #[arg(long, default_value = "04:00:00")]
    time: String,
    #[arg(long, default_value_t = 2)]
    cpus: usize,
    /// Entries running at once (`--array=0-N%K`); all when absent.
    #[arg(long)]
    max_running: Option<usize>,
    /// Run `sbatch` on the script.
    #[arg(long)]
    submit: bool,
}

#[derive(Args)]
pub struct RayArgs {
    dir: PathBuf,
    /// A Ray cluster's address (`ray.init(address=...)`); a local Ray when absent.
    #[arg(long)]
    address: Option<String>,
    /// CPUs Ray reserves for each entry.
    #[arg(long, default_value_t = 1.0)]
    cpus_per_run: f64,
    /// Python with the `ray` package.
    #[arg(long, default_value = "python3")]
    python: String,
    /// Only write the driver.
    #[arg(long)]
    no_start: bool,
}

#[derive(Args)]
pub struct CollectArgs {
    dir: PathBuf,
}

pub fn run(c: SweepCommand, quiet: bool) -> Result<()> {
    match c {
        SweepCommand::Plan(a) => plan(a, quiet),
        SweepCommand::Run(a) => match a.index {
            Some(i) => run_entry(&a.dir, i, quiet),
            None => run_pool(&a.dir, a.jobs, quiet),
        },
        SweepCommand::Slurm(a) => slurm(a, quiet),
        SweepCommand::Ray(a) => ray(a, quiet),
        SweepCommand::Collect(a) => collect(a, quiet),
    }
}

fn plan(a: PlanArgs, quiet: bool) -> Result<()> {
    let cfg = SweepConfig::load(&a.config)?;
    let manifest = Manifest::new(cfg);
    let path = a.out.join(MANIFEST);
    if path.exists() {
        let old = Manifest::load(&a.out)?;
        if old != manifest {
            bail!(
                "{}: a different campaign is planned here; plan into another folder (its finished runs would not match)",
                path.display()
            );
        }
    }
    std::fs::create_dir_all(&a.out).with_context(|| a.out.display().to_string())?;
    write_text(&path, &serde_json::to_string_pretty(&manifest)?)?;
    if !quiet {
        let c = &manifest.config;
        outln!(
            "planned {} runs ({} variants x {} tasks x {} seeds; thresholds {:?} besides the tuned one) in {}",
            manifest.entries.len(),
            c.variants.len(),
            c.tasks.len(),
            c.seeds.len(),
            c.thresholds,
            path.display()
        )?;
    }
    Ok(())
}

/// Runs `kubm ARGS` quietly, its output appended to `log`; skipped when
/// `done` exists (the step's output).
fn step(log: &Path, done: &Path, args: &[String]) -> Result<()> {
    if done.exists() {
        return Ok(());
    }
    let exe = std::env::current_exe().context("finding the kubm executable")?;
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| log.display().to_string())?;
    let err = file.try_clone()?;
    use std::io::Write as _;
    // The thread count goes in the logged command: it changes the timings.
    let threads = std::env::var(THREADS_VAR)
        .map(|n| format!("{THREADS_VAR}={n} "))
        .unwrap_or_default();
    writeln!(&file, "$ {threads}kubm {}", args.join(" "))?;
    let status = Command::new(&exe)
        .arg("-q")
        .args(args)
        .stdout(file)
        .stderr(err)
        .status()
        .with_context(|| format!("running {}", exe.display()))?;
    if !status.success() {
        bail!(
            "`kubm {}` failed ({status}); its output is in {}",
            args.join(" "),
            log.display()
        );
    }
    if !done.exists() {
        bail!("`kubm {}` wrote no {}", args.join(" "), done.display());
    }
    Ok(())
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

fn run_entry(root: &Path, index: usize, quiet: bool) -> Result<()> {
    // Absolute, so the steps' logged commands work from any folder.
    let root = &std::path::absolute(root)?;
    let manifest = Manifest::load(root)?;
    let e = manifest.entry(index, root)?.clone();
    let dir = e.dir(root);
    if dir.join(SUMMARY).is_file() {
        if !quiet {
            outln!(
                "entry {index} ({} {} seed {}) is done",
                e.variant,
                e.task,
                e.seed
            )?;
        }
        return Ok(());
    }
    let c = &manifest.config;
    let variant = c
        .variant(&e.variant)
        .with_context(|| format!("entry {index}: variant `{}` not in the manifest", e.variant))?;
    let started = Instant::now();
    std::fs::create_dir_all(&dir).with_context(|| s(&dir))?;
    let log = dir.join("log.txt");
    // Data is shared by the entries of a task; every writer writes the same
    // file (same seed) atomically, so entries may make it concurrently.
    let data_dir = root.join("data");
    std::fs::create_dir_all(&data_dir)?;
    let data = data_dir.join(format!("{}_s{}.mcap", e.task, c.data_seed));
    let val = data_dir.join(format!("{}_val.mcap", e.task));
    let generate = |episodes: usize, seed: u64, test_fraction: Option<f64>, out: &Path| {
        let mut args: Vec<String> = vec![
            "sim".into(),
            "generate".into(),
            "--task".into(),
            e.task.clone(),
            "--episodes".into(),
            episodes.to_string(),
            "--seed".into(),
            seed.to_string(),
            "--out".into(),
            s(out),
        ];
        if let Some(f) = test_fraction {
            args.extend(["--test-fraction".into(), f.to_string()]);
        }
        if let Some(n) = c.steps {
            args.extend(["--steps".into(), n.to_string()]);
        }
        args
    };
    step(
        &log,
        &data,
        &generate(c.demos, c.data_seed, Some(0.2), &data),
    )?;
    if c.val_demos > 0 {
        step(&log, &val, &generate(c.val_demos, 7000, None, &val))?;
    }
    let models = dir.join("models");
    let m = models.join(&e.task);
    let kubm_dir = m.join("kubm");
    let mut train = vec![
        "train".into(),
        "--data".into(),
        s(&data),
        "--seed".into(),
        e.seed.to_string(),
        "--out".into(),
        s(&kubm_dir),
    ];
    if c.val_demos > 0 {
        train.extend(["--val-data".into(), s(&val)]);
    }
    if let Some(cfg) = &variant.config {
        train.extend(["--config".into(), s(cfg)]);
    }
    if let Some(n) = c.epochs {
        train.extend(["--epochs".into(), n.to_string()]);
    }
    if let Some(n) = c.ae_epochs {
        train.extend(["--ae-epochs".into(), n.to_string()]);
    }
    step(&log, &kubm_dir.join("model.json"), &train)?;
    let open_loop = dir.join("open_loop");
    step(
        &log,
        &open_loop.join("report.json"),
        &[
            "eval-open-loop".into(),
            "--model".into(),
            s(&kubm_dir),
            "--data".into(),
            s(&data),
            "--out".into(),
            s(&open_loop),
        ],
    )?;
    if variant.baselines {
        step(
            &log,
            &m.join("kodex").join("kodex.json"),
            &[
                "train-kodex".into(),
                "--data".into(),
                s(&data),
                "--flow-model".into(),
                s(&kubm_dir),
                "--lift".into(),
                "v2".into(),
                "--out".into(),
                s(&m.join("kodex")),
            ],
        )?;
        step(
            &log,
            &m.join("reactive-c10").join("reactive.json"),
            &[
                "train-reactive".into(),
                "--data".into(),
                s(&data),
                "--flow-model".into(),
                s(&kubm_dir),
                "--chunk".into(),
                "10".into(),
                "--out".into(),
                s(&m.join("reactive-c10")),
            ],
        )?;
    }
    step(
        &log,
        &m.join("monitor.toml"),
        &[
            "tune".into(),
            "--model".into(),
            s(&kubm_dir),
            "--simulate".into(),
            c.tune_episodes.to_string(),
            "--seed".into(),
            "2000".into(),
            "--out".into(),
            s(&dir.join("tune")),
            "--write-config".into(),
            s(&m.join("monitor.toml")),
        ],
    )?;
    let scenarios = c.scenarios.join(",");
    let mut evals = vec![("tuned".to_string(), None)];
    evals.extend(c.thresholds.iter().map(|t| (format!("t{t}"), Some(*t))));
    for (name, threshold) in &evals {
        let out = dir.join(format!("eval_{name}"));
        let mut args = vec![
            "eval".into(),
            "--model".into(),
            s(&models),
            "--tasks".into(),
            e.task.clone(),
            "--episodes".into(),
            c.eval_episodes.to_string(),
            "--scenario".into(),
            scenarios.clone(),
            "--seed".into(),
            "1000".into(),
            "--out".into(),
            s(&out),
        ];
        if !variant.baselines {
            args.push("--no-baselines".into());
        }
        if let Some(t) = threshold {
            args.extend(["--threshold".into(), t.to_string()]);
        }
        step(&log, &out.join("scores.csv"), &args)?;
    }
    let metrics = summarise(&dir, &e.task, &evals)?;
    let summary = RunSummary {
        entry: Some(e.clone()),
        metrics,
        wall_secs: started.elapsed().as_secs_f64(),
    };
    write_text(&dir.join(SUMMARY), &serde_json::to_string_pretty(&summary)?)?;
    if !quiet {
        outln!(
            "entry {index} ({} {} seed {}) done in {:.0} s: {}",
            e.variant,
            e.task,
            e.seed,
            summary.wall_secs,
            dir.display()
        )?;
    }
    Ok(())
}

/// The run's figures: open-loop action and point errors, K's spectral
/// radius, and per evaluation, scenario and policy the success rate, trigger
/// ratio and false triggers.
fn summarise(
    dir: &Path,
    task: &str,
    evals: &[(String, Option<f64>)],
) -> Result<BTreeMap<String, f64>> {
    let mut m = BTreeMap::new();
    let report_path = dir.join("open_loop/report.json");
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&report_path).with_context(|| s(&report_path))?,
    )
    .with_context(|| s(&report_path))?;
    if let Some(v) = report["mean_action_rmse"].as_f64() {
        m.insert("open_loop.action_rmse".into(), v);
    }
    if let Some(v) = report["spectral_radius"].as_f64() {
        m.insert("open_loop.spectral_radius".into(), v);
    }
    if let Some(v) = report["mean_point_rmse_px"]
        .as_array()
        .and_then(|a| a.last())
        .and_then(|v| v.as_f64())
    {
        m.insert("open_loop.point_rmse_end_px".into(), v);
    }
    for (name, _) in evals {
        let path = dir.join(format!("eval_{name}/scores.csv"));
        let text = std::fs::read_to_string(&path).with_context(|| s(&path))?;
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
        let col = |n: &str| header.iter().position(|h| *h == n);
        let (Some(sc), Some(po), Some(su)) = (col("scenario"), col("policy"), col("success_rate"))
        else {
            bail!(
                "{}: expected scenario, policy and success_rate columns",
                path.display()
            );
        };
        for line in lines {
            let f: Vec<&str> = line.split(',').collect();
            let key = |what: &str| format!("{name}.{}.{}.{what}", f[sc], f[po]);
            if let Some(v) = f.get(su).and_then(|v| v.parse::<f64>().ok()) {
                m.insert(key("success"), v);
            }
            for what in ["trigger_ratio", "false_triggers_per_episode"] {
                if let Some(v) = col(what)
                    .and_then(|c| f.get(c))
                    .and_then(|v| v.parse::<f64>().ok())
                {
                    m.insert(key(what), v);
                }
            }
        }
    }
    tune_prediction(dir, task, &mut m)?;
    Ok(m)
}

/// What `kubm tune` predicted for the rule it wrote (its closed-loop row with
/// the written threshold, debounce, period and replan mode) as `tune.predicted.*`, and what the
/// tuned evaluation then measured minus that as `tune_gap.*`: false triggers
/// per nominal episode and the trigger ratio on perturbed episodes, both
/// with replanning. Nothing when tune ran no closed-loop check.
fn tune_prediction(dir: &Path, task: &str, m: &mut BTreeMap<String, f64>) -> Result<()> {
    let table = dir.join("tune/closed_loop.csv");
    let Ok(text) = std::fs::read_to_string(&table) else {
        return Ok(());
    };
    let config = dir.join("models").join(task).join("monitor.toml");
    let rule: toml::Value =
        toml::from_str(&std::fs::read_to_string(&config).with_context(|| s(&config))?)
            .with_context(|| s(&config))?;
    let (Some(threshold), Some(debounce)) = (
        rule.get("rule")
            .and_then(|r| r.get("threshold"))
            .and_then(|v| v.as_float()),
        rule.get("rule")
            .and_then(|r| r.get("debounce"))
            .and_then(|v| v.as_integer()),
    ) else {
        bail!(
            "{}: expected [rule] threshold and debounce",
            config.display()
        );
    };
    let period = rule
        .get("replan_every_steps")
        .and_then(|v| v.as_integer())
        .unwrap_or(0);
    let from_start = rule
        .get("replan_from_start")
        .and_then(|v| v.as_bool())
        .unwrap_or(false);
    let replans = rule.get("replan").and_then(|v| v.as_bool()).unwrap_or(true);
    let blend = rule
        .get("splice")
        .and_then(|s| s.get("blend_steps"))
        .and_then(|v| v.as_integer())
        .map_or(
            kubm::monitor::SpliceConfig::default().blend_steps as f64,
            |b| b as f64,
        );
    let shaped = rule
        .get("threshold_shape")
        .and_then(|v| v.as_array())
        .is_some_and(|v| !v.is_empty());
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |n: &str| header.iter().position(|h| *h == n);
    let num = |f: &[&str], n: &str| {
        col(n)
            .and_then(|c| f.get(c))
            .and_then(|v| v.parse::<f64>().ok())
    };
    let row = lines.map(|l| l.split(',').collect::<Vec<_>>()).find(|f| {
        num(f, "threshold").is_some_and(|t| (t - threshold).abs() <= 1e-9 * threshold.abs())
            && num(f, "debounce") == Some(debounce as f64)
            && num(f, "replan_every_steps").unwrap_or(0.0) == period as f64
            && num(f, "replan_from_start").unwrap_or(0.0) == f64::from(u8::from(from_start))
            && num(f, "shaped").unwrap_or(0.0) == f64::from(u8::from(shaped))
            && num(f, "replan").unwrap_or(1.0) == f64::from(u8::from(replans))
            && num(f, "blend_steps").is_none_or(|b| b == blend)
    });
    let Some(row) = row else {
        bail!(
            "{}: no row for the written rule (threshold {threshold}, debounce {debounce}, replan_every_steps {period}, replan_from_start {from_start}, splice blend_steps {blend} from {})",
            table.display(),
            config.display()
        );
    };
    for (what, measured) in [
        (
            "false_triggers_per_episode",
            "tuned.nominal.kubm + replan.false_triggers_per_episode",
        ),
        ("trigger_ratio", "tuned.perturb.kubm + replan.trigger_ratio"),
        ("nominal_success", "tuned.nominal.kubm + replan.success"),
        ("perturbed_success", "tuned.perturb.kubm + replan.success"),
    ] {
        let Some(predicted) = num(&row, what) else {
            continue;
        };
        m.insert(format!("tune.predicted.{what}"), predicted);
        if let Some(v) = m.get(measured).copied() {
            m.insert(format!("tune_gap.{what}"), v - predicted);
        }
    }
    Ok(())
}

/// Threads each of `jobs` parallel entries gets: the machine's cores shared
/// out, at least one; `None` when the user already chose with
/// `RAYON_NUM_THREADS`. Without this every entry starts a pool as wide as the
/// machine and the pools fight: two 2-thread trainings on 2 cores took 2.5x as
/// long as two 1-thread ones.
fn threads_per_job(jobs: usize) -> Option<usize> {
    if super::threads::user_chose() {
        return None;
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    Some((cores / jobs.max(1)).max(1))
}

fn run_pool(root: &Path, jobs: usize, quiet: bool) -> Result<()> {
    if jobs == 0 {
        bail!("--jobs: expected at least 1");
    }
    let manifest = Manifest::load(root)?;
    let pending: Vec<&Entry> = manifest
        .entries
        .iter()
        .filter(|e| !e.dir(root).join(SUMMARY).is_file())
        .collect();
    let exe = std::env::current_exe().context("finding the kubm executable")?;
    let threads = threads_per_job(jobs);
    let started = Instant::now();
    let total = pending.len();
    let mut queue = pending.into_iter();
    let mut running: Vec<(usize, std::process::Child)> = Vec::new();
    let mut failed = Vec::new();
    let mut finished = 0;
    loop {
        while running.len() < jobs
            && let Some(e) = queue.next()
        {
            let mut cmd = Command::new(&exe);
            cmd.args(["-q", "sweep", "run"])
                .arg(root)
                .args(["--index", &e.index.to_string()]);
            if let Some(n) = threads {
                cmd.env(THREADS_VAR, n.to_string());
            }
            let child = cmd
                .spawn()
                .with_context(|| format!("starting entry {}", e.index))?;
            running.push((e.index, child));
        }
        if running.is_empty() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(200));
        let mut still = Vec::new();
        for (index, mut child) in running {
            match child.try_wait()? {
                Some(status) => {
                    finished += 1;
                    if !status.success() {
                        failed.push(index);
                    }
                    if !quiet {
                        // A line per entry, on a terminal or not.
                        eprintln!(
                            "sweep: {finished}/{total} entries after {:.0} s (entry {index} {})",
                            started.elapsed().as_secs_f64(),
                            if status.success() { "done" } else { "failed" }
                        );
                    }
                }
                None => still.push((index, child)),
            }
        }
        running = still;
    }
    if !quiet {
        outln!(
            "ran {total} entries with --jobs {jobs} in {:.0} s ({} failed)",
            started.elapsed().as_secs_f64(),
            failed.len()
        )?;
    }
    if !failed.is_empty() {
        bail!(
            "entries {failed:?} failed; their logs are in {}/runs/*/log.txt, and `kubm sweep run {} --index N` resumes one",
            root.display(),
            root.display()
        );
    }
    Ok(())
}

fn slurm(a: SlurmArgs, quiet: bool) -> Result<()> {
    let manifest = Manifest::load(&a.dir)?;
    let n = manifest.entries.len();
    let root = std::path::absolute(&a.dir)?;
    let exe = std::env::current_exe()?;
    let array = match a.max_running {
        Some(k) => format!("0-{}%{k}", n - 1),
        None => format!("0-{}", n - 1),
    };
    let mut script = String::from("#!/bin/bash\n");
    script.push_str(&format!(
        "#SBATCH --job-name=kubm-sweep\n#SBATCH --array={array}\n"
    ));
    script.push_str(&format!(
        "#SBATCH --cpus-per-task={}\n#SBATCH --time={}\n",
        a.cpus, a.time
    ));
    if let Some(p) = &a.partition {
        script.push_str(&format!("#SBATCH --partition={p}\n"));
    }
    script.push_str(&format!(
        "#SBATCH --output={}/runs/slurm-%A_%a.out\n",
        root.display()
    ));
    script.push_str("set -euo pipefail\n");
    script.push_str(&format!("export RAYON_NUM_THREADS={}\n", a.cpus));
    script.push_str(&format!(
        "exec {} -q sweep run {} --index \"$SLURM_ARRAY_TASK_ID\"\n",
        shell_quote(&exe.display().to_string()),
        shell_quote(&root.display().to_string())
    ));
    std::fs::create_dir_all(root.join("runs"))?;
    let path = root.join("sweep.sbatch");
    write_text(&path, &script)?;
    if !quiet {
        outln!("wrote {} (array {array})", path.display())?;
    }
    if a.submit {
        let out = Command::new("sbatch")
            .arg(&path)
            .output()
            .context("running sbatch (is Slurm installed here?)")?;
        if !out.status.success() {
            bail!(
                "sbatch failed ({}): {}",
                out.status,
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
        if !quiet {
            outln!("{}", String::from_utf8_lossy(&out.stdout).trim())?;
        }
    }
    Ok(())
}

fn shell_quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', "'\\''"))
}

/// The Ray driver: one remote task per pending entry, each shelling out to
/// `kubm sweep run DIR --index N`; exits non-zero when any failed.
const RAY_DRIVER: &str = r#""""kubm sweep on Ray: one task per entry, each runs `kubm sweep run DIR --index N`.
Written by `kubm sweep ray`; run it with the python that has `ray`."""
import json, os, subprocess, sys, time
import ray

KUBM, ROOT, ADDRESS, CPUS = sys.argv[1], sys.argv[2], sys.argv[3] or None, float(sys.argv[4])
ray.init(address=ADDRESS, include_dashboard=False, log_to_driver=False)

@ray.remote(num_cpus=CPUS)
def run(index):
    # One tensor thread per reserved CPU, as `kubm sweep run --jobs` does.
    env = dict(os.environ, RAYON_NUM_THREADS=os.environ.get("RAYON_NUM_THREADS", str(max(1, int(CPUS)))))
    p = subprocess.run([KUBM, "-q", "sweep", "run", ROOT, "--index", str(index)], capture_output=True, text=True, env=env)
    return index, p.returncode, p.stderr[-2000:]

manifest = json.load(open(f"{ROOT}/manifest.json"))
todo = [e["index"] for e in manifest["entries"]]
start = time.time()
failed = []
pending = [run.remote(i) for i in todo]
while pending:
    done, pending = ray.wait(pending, num_returns=1)
    index, code, err = ray.get(done[0])
    if code != 0:
        failed.append(index)
        print(f"entry {index} failed: {err}", file=sys.stderr)
    print(f"sweep on ray: {len(todo) - len(pending)}/{len(todo)} entries after {time.time() - start:.0f} s", file=sys.stderr)
print(json.dumps({"entries": len(todo), "failed": failed, "secs": time.time() - start, "nodes": len(ray.nodes())}))
sys.exit(1 if failed else 0)
"#;

fn ray(a: RayArgs, quiet: bool) -> Result<()> {
    let manifest = Manifest::load(&a.dir)?;
    let root = std::path::absolute(&a.dir)?;
    let path = root.join("ray_driver.py");
    write_text(&path, RAY_DRIVER)?;
    if a.no_start {
        if !quiet {
            outln!(
                "wrote {} ({} entries)",
                path.display(),
                manifest.entries.len()
            )?;
        }
        return Ok(());
    }
    let exe = std::env::current_exe()?;
    let out = Command::new(&a.python)
        .arg(&path)
        .arg(&exe)
        .arg(&root)
        .arg(a.address.as_deref().unwrap_or(""))
        .arg(a.cpus_per_run.to_string())
        .stderr(if quiet {
            std::process::Stdio::null()
        } else {
            std::process::Stdio::inherit()
        })
        .output()
        .with_context(|| {
            format!(
                "running {} (with the `ray` package: pip install ray)",
                a.python
            )
        })?;
    let printed = String::from_utf8_lossy(&out.stdout);
    if !out.status.success() {
        bail!("the Ray driver failed ({}): {}", out.status, printed.trim());
    }
    if !quiet {
        outln!("{}", printed.trim())?;
    }
    Ok(())
}

fn collect(a: CollectArgs, quiet: bool) -> Result<()> {
    let manifest = Manifest::load(&a.dir)?;
    let refreshed = refresh_summaries(&a.dir, &manifest)?;
    if refreshed > 0 && !quiet {
        outln!("added tune's predictions to {refreshed} summaries written before they were kept")?;
    }
    let got = campaign::collect(&a.dir, &manifest)?;
    if got.finished == 0 {
        bail!(
            "{}: no finished runs yet ({} pending); run them with `kubm sweep run {}`",
            a.dir.display(),
            got.pending.len(),
            a.dir.display()
        );
    }
    let metrics = got.metrics();
    let md = format!(
        "# Sweep results\n\n{} of {} runs finished (pending: {:?}); {:.0} s of run time. Cells: mean +- sample std (runs).\n\n{}",
        got.finished,
        manifest.entries.len(),
        got.pending,
        got.run_secs,
        got.markdown(&metrics)
    );
    write_text(&a.dir.join("results.md"), &md)?;
    write_text(&a.dir.join("results.csv"), &got.csv())?;
    write_text(
        &a.dir.join("results.json"),
        &serde_json::to_string_pretty(&got.json())?,
    )?;
    let plot = a.dir.join("results.png");
    success_plot(&got, &plot)?;
    if !quiet {
        outln!("{md}")?;
        outln!(
            "wrote results.md, results.csv, results.json and results.png to {}",
            a.dir.display()
        )?;
    }
    Ok(())
}

/// Finished runs whose summary predates `tune.predicted.*` get it from the
/// run's own files (the other figures and the wall time are kept).
fn refresh_summaries(root: &Path, manifest: &Manifest) -> Result<usize> {
    let mut n = 0;
    for e in &manifest.entries {
        let dir = e.dir(root);
        let path = dir.join(SUMMARY);
        let Ok(text) = std::fs::read_to_string(&path) else {
            continue;
        };
        let mut summary: RunSummary = serde_json::from_str(&text).with_context(|| s(&path))?;
        if summary.metrics.keys().any(|k| k.starts_with("tune.")) {
            continue;
        }
        let before = summary.metrics.len();
        tune_prediction(&dir, &e.task, &mut summary.metrics)?;
        if summary.metrics.len() > before {
            write_text(&path, &serde_json::to_string_pretty(&summary)?)?;
            n += 1;
        }
    }
    Ok(n)
}

/// Closed-loop success of K-UBM at the tuned threshold per task and
/// scenario: bars of the mean with the standard deviation over seeds.
fn success_plot(got: &campaign::Collected, path: &Path) -> Result<()> {
    let mut bars: Vec<(String, f64, f64)> = Vec::new();
    for ((variant, task), row) in &got.rows {
        for (metric, cell) in row {
            if let Some(rest) = metric.strip_prefix("tuned.")
                && let Some((scenario, tail)) = rest.split_once('.')
                && tail.ends_with(".success")
                && tail.starts_with("kubm")
            {
                bars.push((
                    format!(
                        "{variant}/{task}/{scenario}/{}",
                        tail.trim_end_matches(".success")
                    ),
                    cell.mean,
                    cell.std,
                ));
            }
        }
    }
    let series: Vec<kubm::eval::plot::Bar> = bars
        .iter()
        .map(|(label, mean, std)| kubm::eval::plot::Bar {
            label: label.clone(),
            value: *mean,
            error: *std,
        })
        .collect();
    kubm::eval::plot::bar_chart(
        path,
        "closed-loop success (mean +- std over seeds)",
        &series,
    )
    .with_context(|| path.display().to_string())?;
    Ok(())
}
