//! Seed sweeps: the paper reports every figure as mean and standard
//! deviation over seeds and variants, so a result is a campaign of runs, not
//! one. This module plans a campaign from a `sweep.toml` (tasks x seeds x
//! training variants; the monitor thresholds are evaluated inside each run,
//! which trains once), lays out one folder per run, and collects the runs'
//! summaries into mean +- std tables. Running a step is the caller's (the
//! `kubm sweep` command spawns kubm itself, one process per step, on a local
//! pool, a Slurm job array or Ray).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// Why a campaign could not be planned or collected. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum CampaignError {
    #[error("{}: {cause}", path.display())]
    Io {
        path: PathBuf,
        cause: std::io::Error,
    },
    #[error("{}: `{field}`: expected {expected}", path.display())]
    Invalid {
        path: PathBuf,
        field: String,
        expected: String,
    },
}

fn invalid(path: &Path, field: impl Into<String>, expected: impl Into<String>) -> CampaignError {
    CampaignError::Invalid {
        path: path.to_path_buf(),
        field: field.into(),
        expected: expected.into(),
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CampaignError + '_ {
    move |cause| CampaignError::Io {
        path: path.to_path_buf(),
        cause,
    }
}

/// A training variant: a name and the training config's TOML (kubm's
/// defaults when empty), plus whether to fit the baselines on its autoencoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Variant {
    pub name: String,
    /// Training config file (as `kubm train --config` reads), relative to sweep.toml.
    #[serde(default)]
    pub config: Option<PathBuf>,
    /// Also fit KODex (V2) and the reactive baseline (chunk 10) and evaluate them.
    #[serde(default)]
    pub baselines: bool,
}

/// `sweep.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepConfig {
    pub tasks: Vec<String>,
    pub seeds: Vec<u64>,
    #[serde(default = "default_variants")]
    pub variants: Vec<Variant>,
    /// Replan thresholds evaluated besides the tuned one (the metric's unit).
    #[serde(default)]
    pub thresholds: Vec<f64>,
    /// Demonstrations per task (a fifth of them test), generated with `data_seed`.
    #[serde(default = "default_demos")]
    pub demos: usize,
    /// Validation demonstrations per task (seed 7000), for the validation loss and the choice of K.
    #[serde(default = "default_val_demos")]
    pub val_demos: usize,
    #[serde(default)]
    pub data_seed: u64,
    /// Closed-loop episodes per scenario (scenes from seed 1000).
    #[serde(default = "default_eval_episodes")]
    pub eval_episodes: usize,
    #[serde(default = "default_scenarios")]
    pub scenarios: Vec<String>,
    /// Simulated episodes the threshold is tuned on (`kubm tune --simulate`).
    #[serde(default = "default_tune_episodes")]
    pub tune_episodes: usize,
    /// K-UBM epochs (the config's or kubm's default when absent).
    #[serde(default)]
    pub epochs: Option<usize>,
    /// Flow autoencoder epochs (the config's or kubm's default when absent).
    #[serde(default)]
    pub ae_epochs: Option<usize>,
    /// Steps of each simulated demonstration (the simulator's default when absent).
    #[serde(default)]
    pub steps: Option<usize>,
}

fn default_variants() -> Vec<Variant> {
    vec![Variant {
        name: "default".into(),
        config: None,
        baselines: false,
    }]
}
fn default_demos() -> usize {
    50
}
fn default_val_demos() -> usize {
    10
}
fn default_eval_episodes() -> usize {
    // Cheap next to training (about 20 s a run here) and tight enough to
    // compare: a 50 % success rate is +-5 points (one standard error) at 100
    // episodes, +-11 at 20.
    100
}
fn default_tune_episodes() -> usize {
    50
}
fn default_scenarios() -> Vec<String> {
    vec!["nominal".into(), "perturb".into(), "blackout".into()]
}

impl SweepConfig {
    /// Reads and checks `sweep.toml`; variant configs become absolute paths.
    pub fn load(path: &Path) -> Result<Self, CampaignError> {
        let text = std::fs::read_to_string(path).map_err(io(path))?;
        let mut cfg: SweepConfig = toml::from_str(&text)
            .map_err(|e| invalid(path, "sweep.toml", format!("a sweep config ({e})")))?;
        let base = path.parent().unwrap_or(Path::new("."));
        for v in &mut cfg.variants {
            if let Some(c) = &v.config {
                let abs = base.join(c);
                if !abs.is_file() {
                    return Err(invalid(
                        path,
                        format!("variants.{}.config", v.name),
                        format!("a training config file, {} does not exist", abs.display()),
                    ));
                }
                v.config = Some(std::path::absolute(&abs).unwrap_or(abs));
            }
        }
        cfg.check(path)?;
        Ok(cfg)
    }

    fn check(&self, path: &Path) -> Result<(), CampaignError> {
        if self.tasks.is_empty() || self.seeds.is_empty() || self.variants.is_empty() {
            return Err(invalid(
                path,
                "tasks, seeds, variants",
                "at least one of each",
            ));
        }
        for t in &self.tasks {
            if crate::sim::tasks::TaskKind::from_name(t).is_none() {
                return Err(invalid(
                    path,
                    "tasks",
                    format!("built-in tasks (relocate, reorient, open), found `{t}`"),
                ));
            }
        }
        let mut names = std::collections::BTreeSet::new();
        for v in &self.variants {
            let ok = !v.name.is_empty()
                && v.name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
            if !ok || !names.insert(&v.name) {
                return Err(invalid(
                    path,
                    "variants.name",
                    format!(
                        "distinct names of letters, digits, - and _, found `{}`",
                        v.name
                    ),
                ));
            }
        }
        if let Some(t) = self
            .thresholds
            .iter()
            .find(|t| !(t.is_finite() && **t >= 0.0))
        {
            return Err(invalid(
                path,
                "thresholds",
                format!("finite values >= 0, found {t}"),
            ));
        }
        for s in &self.scenarios {
            if !["nominal", "perturb", "perturb-goal", "blackout"].contains(&s.as_str()) {
                return Err(invalid(
                    path,
                    "scenarios",
                    format!("nominal, perturb, perturb-goal or blackout, found `{s}`"),
                ));
            }
        }
        if self.demos < 5 || self.eval_episodes == 0 || self.tune_episodes == 0 {
            return Err(invalid(
                path,
                "demos, eval_episodes, tune_episodes",
                "at least 5 demos and one episode each",
            ));
        }
        Ok(())
    }

    /// Every run of the campaign, in a fixed order (variant, task, seed).
    pub fn entries(&self) -> Vec<Entry> {
        let mut out = Vec::new();
        for v in &self.variants {
            for t in &self.tasks {
                for &seed in &self.seeds {
                    out.push(Entry {
                        index: out.len(),
                        variant: v.name.clone(),
                        task: t.clone(),
                        seed,
                    });
                }
            }
        }
        out
    }

    pub fn variant(&self, name: &str) -> Option<&Variant> {
        self.variants.iter().find(|v| v.name == name)
    }
}

/// One run: a variant trained on one task with one seed, then tuned and evaluated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Entry {
    pub index: usize,
    pub variant: String,
    pub task: String,
    pub seed: u64,
}

impl Entry {
    /// The run's own folder under the campaign folder.
    pub fn dir(&self, root: &Path) -> PathBuf {
        root.join("runs").join(format!(
            "{:04}-{}-{}-s{}",
            self.index, self.variant, self.task, self.seed
        ))
    }
}

/// The campaign's `manifest.json`: the config and every entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub config: SweepConfig,
    pub entries: Vec<Entry>,
}

/// Name of the manifest in a campaign folder.
pub const MANIFEST: &str = "manifest.json";
/// Name of a finished run's summary in its folder.
pub const SUMMARY: &str = "summary.json";

impl Manifest {
    pub fn new(config: SweepConfig) -> Self {
        let entries = config.entries();
        Self { config, entries }
    }

    pub fn load(root: &Path) -> Result<Self, CampaignError> {
        let path = root.join(MANIFEST);
        let text = std::fs::read_to_string(&path).map_err(io(&path))?;
        serde_json::from_str(&text).map_err(|e| {
            invalid(
                &path,
                "manifest",
                format!("a manifest `kubm sweep plan` wrote ({e})"),
            )
        })
    }

    pub fn entry(&self, index: usize, root: &Path) -> Result<&Entry, CampaignError> {
        self.entries.get(index).ok_or_else(|| {
            invalid(
                &root.join(MANIFEST),
                "--index",
                format!(
                    "0 to {} ({} entries), found {index}",
                    self.entries.len().saturating_sub(1),
                    self.entries.len()
                ),
            )
        })
    }
}

/// What a finished run measured: metric name to value.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct RunSummary {
    pub entry: Option<Entry>,
    pub metrics: BTreeMap<String, f64>,
    pub wall_secs: f64,
}

/// Mean and sample standard deviation (n - 1; 0 for one value).
pub fn mean_std(values: &[f64]) -> (f64, f64) {
    let n = values.len();
    if n == 0 {
        return (f64::NAN, f64::NAN);
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    if n == 1 {
        return (mean, 0.0);
    }
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    (mean, var.sqrt())
}

/// One cell of the collected table.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Cell {
    pub mean: f64,
    pub std: f64,
    pub n: usize,
}

/// Collected results: (variant, task) -> metric -> cell, and what is missing.
#[derive(Debug, Clone, Default)]
pub struct Collected {
    pub rows: BTreeMap<(String, String), BTreeMap<String, Cell>>,
    pub finished: usize,
    pub pending: Vec<usize>,
    /// Sum of the finished runs' wall times.
    pub run_secs: f64,
}

/// Reads every finished run's summary under `root`.
pub fn collect(root: &Path, manifest: &Manifest) -> Result<Collected, CampaignError> {
    let mut values: BTreeMap<(String, String), BTreeMap<String, Vec<f64>>> = BTreeMap::new();
    let mut out = Collected::default();
    for e in &manifest.entries {
        let path = e.dir(root).join(SUMMARY);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(err) if err.kind() == std::io::ErrorKind::NotFound => {
                out.pending.push(e.index);
                continue;
            }
            Err(cause) => return Err(CampaignError::Io { path, cause }),
        };
        let s: RunSummary = serde_json::from_str(&text)
            .map_err(|err| invalid(&path, "summary", format!("a run summary ({err})")))?;
        out.finished += 1;
        out.run_secs += s.wall_secs;
        let row = values
            .entry((e.variant.clone(), e.task.clone()))
            .or_default();
        for (k, v) in s.metrics {
            if v.is_finite() {
                row.entry(k).or_default().push(v);
            }
        }
    }
    for (key, metrics) in values {
        let row = metrics
            .into_iter()
            .map(|(k, v)| {
                let (mean, std) = mean_std(&v);
                (
                    k,
                    Cell {
                        mean,
                        std,
                        n: v.len(),
                    },
                )
            })
            .collect();
        out.rows.insert(key, row);
    }
    Ok(out)
}

impl Collected {
    /// Metric names over every row, in order.
    pub fn metrics(&self) -> Vec<String> {
        let mut m: Vec<String> = self.rows.values().flat_map(|r| r.keys().cloned()).collect();
        m.sort();
        m.dedup();
        m
    }

    /// A Markdown table: a row per metric, a column per variant and task,
    /// cells `mean +- std (n)`.
    pub fn markdown(&self, metrics: &[String]) -> String {
        let mut s = String::from("| metric |");
        for (variant, task) in self.rows.keys() {
            s.push_str(&format!(" {variant} / {task} |"));
        }
        s.push_str("\n| --- |");
        s.push_str(&" --- |".repeat(self.rows.len()));
        s.push('\n');
        for m in metrics {
            s.push_str(&format!("| {m} |"));
            for row in self.rows.values() {
                match row.get(m) {
                    Some(c) => {
                        s.push_str(&format!(" {} +- {} ({}) |", fmt(c.mean), fmt(c.std), c.n))
                    }
                    None => s.push_str(" - |"),
                }
            }
            s.push('\n');
        }
        s
    }

    /// The rows as JSON: `{finished, pending, run_secs, rows: [{variant, task, metrics}]}`.
    pub fn json(&self) -> serde_json::Value {
        let rows: Vec<serde_json::Value> = self
            .rows
            .iter()
            .map(|((variant, task), metrics)| {
                serde_json::json!({"variant": variant, "task": task, "metrics": metrics})
            })
            .collect();
        serde_json::json!({
            "finished": self.finished,
            "pending": self.pending,
            "run_secs": self.run_secs,
            "rows": rows,
        })
    }

    /// `variant,task,metric,mean,std,n` rows.
    pub fn csv(&self) -> String {
        let mut s = String::from("variant,task,metric,mean,std,n\n");
        for ((variant, task), row) in &self.rows {
            for (m, c) in row {
                s.push_str(&format!(
                    "{variant},{task},{m},{},{},{}\n",
                    c.mean, c.std, c.n
                ));
            }
        }
        s
    }
}

fn fmt(x: f64) -> String {
    if x == 0.0 || (x.abs() >= 0.01 && x.abs() < 1e4) {
        format!("{x:.3}")
    } else {
        format!("{x:.2e}")
    }
}

#[cfg(test)]
mod tests {
    use super::mean_std;

    #[test]
    fn sample_standard_deviation() {
        let (m, s) = mean_std(&[2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]);
        assert_eq!(m, 5.0);
        assert!((s - 2.138_089_935_299_395).abs() < 1e-12);
        assert_eq!(mean_std(&[3.0]), (3.0, 0.0));
    }
}
