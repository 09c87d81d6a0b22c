//! What several commands share: the value types of their flags (clap
//! `ValueEnum`s mapped onto the library's types), progress, and reading
//! recordings and episodes named on the command line.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::ValueEnum;

use kubm::model::FeatureSource;
use kubm::model::kodex::LiftVariant;
use kubm::monitor::{BlendShape, ErrorMetric};
use kubm::recording::{self, Episode, ReadConfig, Split};
use kubm::sim::Scenario;
use kubm::sim::tasks::TaskKind;

/// A built-in task.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum TaskArg {
    Relocate,
    Reorient,
    Open,
}

impl From<TaskArg> for TaskKind {
    fn from(t: TaskArg) -> Self {
        match t {
            TaskArg::Relocate => TaskKind::Relocate,
            TaskArg::Reorient => TaskKind::Reorient,
            TaskArg::Open => TaskKind::Open,
        }
    }
}

/// What happens during a closed-loop episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ScenarioArg {
    Nominal,
    /// The object moves once.
    Perturb,
    /// The goal moves once.
    PerturbGoal,
    /// The camera goes dark.
    Blackout,
}

impl ScenarioArg {
    /// The scenario with its event at step `at`.
    pub fn at(self, at: usize) -> Scenario {
        match self {
            ScenarioArg::Nominal => Scenario::Nominal,
            ScenarioArg::Perturb => Scenario::Perturb {
                step: at,
                goal: false,
            },
            ScenarioArg::PerturbGoal => Scenario::Perturb {
                step: at,
                goal: true,
            },
            ScenarioArg::Blackout => Scenario::Blackout { step: at },
        }
    }
}

/// Which episodes of a recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum SplitArg {
    Test,
    Train,
    All,
}

impl SplitArg {
    pub fn split(self) -> Option<Split> {
        match self {
            SplitArg::Test => Some(Split::Test),
            SplitArg::Train => Some(Split::Train),
            SplitArg::All => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            SplitArg::Test => "test",
            SplitArg::Train => "train",
            SplitArg::All => "all",
        }
    }
}

/// Where the visual features come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FeaturesArg {
    /// The flow autoencoder's features of the tracked points.
    Flow,
    /// Per-step feature vectors stored in the recording.
    External,
}

impl From<FeaturesArg> for FeatureSource {
    fn from(f: FeaturesArg) -> Self {
        match f {
            FeaturesArg::Flow => FeatureSource::Flow,
            FeaturesArg::External => FeatureSource::External,
        }
    }
}

/// A KODex lift.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LiftArg {
    V1,
    V2,
    V3,
}

impl From<LiftArg> for LiftVariant {
    fn from(l: LiftArg) -> Self {
        match l {
            LiftArg::V1 => LiftVariant::V1,
            LiftArg::V2 => LiftVariant::V2,
            LiftArg::V3 => LiftVariant::V3,
        }
    }
}

/// The monitor's error metric.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum MetricArg {
    /// Distance between the centroids of predicted and tracked points (px).
    Centroid,
    /// Mean distance of each visible point to its prediction (px).
    MeanPoint,
    /// 1 - cosine similarity of the features.
    Cosine,
    /// Mean distance of each visible point's motion over the last
    /// `motion_steps` steps to its predicted motion (px): blind to the plan's
    /// slow drift, not to a sudden move.
    Motion,
}

impl From<MetricArg> for ErrorMetric {
    fn from(m: MetricArg) -> Self {
        match m {
            MetricArg::Centroid => ErrorMetric::Centroid,
            MetricArg::MeanPoint => ErrorMetric::MeanPoint,
            MetricArg::Cosine => ErrorMetric::Cosine,
            MetricArg::Motion => ErrorMetric::Motion,
        }
    }
}

/// How a splice blends onto a new plan (`splice.blend`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum BlendArg {
    /// From the outgoing plan, still advancing, with a quintic smoothstep weight.
    Smooth,
    /// From the last command held still, with weight rising linearly.
    Linear,
    /// From the last commands' motion to the new plan's at the blend's end
    /// along a quintic (the least jerk between the two).
    MinJerk,
}

impl From<BlendArg> for BlendShape {
    fn from(b: BlendArg) -> Self {
        match b {
            BlendArg::Smooth => BlendShape::Smooth,
            BlendArg::Linear => BlendShape::Linear,
            BlendArg::MinJerk => BlendShape::MinJerk,
        }
    }
}

/// Progress on stderr: a bar on a terminal, plain lines otherwise, nothing when quiet.
pub fn progress(len: u64, quiet: bool, what: &str) -> super::progress::Progress {
    super::progress::Progress::new(len, quiet, what)
}

/// How to read recordings: the default topics, or a topic map (TOML) for
/// bags recorded with other topic names.
pub fn read_config(topic_map: Option<&Path>) -> Result<ReadConfig> {
    Ok(match topic_map {
        Some(p) => ReadConfig::load(p)?,
        None => ReadConfig::default(),
    })
}

/// Every episode of `files`, in order.
pub fn read_all(files: &[PathBuf], cfg: &ReadConfig) -> Result<Vec<Episode>> {
    let mut episodes = Vec::new();
    for f in files {
        episodes.extend(recording::read_recording(f, cfg)?.episodes);
    }
    Ok(episodes)
}

/// Episode `index` of a recording, or an error naming the file and how many
/// episodes it has.
pub fn read_episode(path: &Path, index: usize, cfg: &ReadConfig) -> Result<Episode> {
    let rec = recording::read_recording(path, cfg)?;
    let count = rec.episodes.len();
    rec.episodes.into_iter().nth(index).with_context(|| {
        format!(
            "{}: episode {index} does not exist (the file has {count})",
            path.display()
        )
    })
}

/// Parses `FILE:INDEX`.
pub fn episode_ref(s: &str) -> Result<(PathBuf, usize)> {
    let (file, idx) = s
        .rsplit_once(':')
        .with_context(|| format!("--episode `{s}`: expected FILE:INDEX"))?;
    let idx = idx
        .parse()
        .with_context(|| format!("--episode `{s}`: `{idx}` is not an episode index"))?;
    Ok((PathBuf::from(file), idx))
}

/// Writes a text output whole or not at all, naming it on failure.
pub fn write_text(path: &Path, text: &str) -> Result<()> {
    kubm::files::write_atomic(path, text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// The command line as typed, for the provenance of what a command writes.
pub fn command_line() -> String {
    std::env::args().collect::<Vec<_>>().join(" ")
}

/// Monitor settings from a `monitor.toml`, checked for a robot of `d_q` joints.
pub fn read_monitor_config(path: &Path, d_q: usize) -> Result<kubm::monitor::MonitorConfig> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    kubm::monitor::MonitorConfig::from_toml(&text, d_q)
        .with_context(|| format!("{}", path.display()))
}

/// The monitor settings of a K-UBM folder for a robot of `d_q` joints: its
/// `monitor.toml` ([`kubm::monitor::monitor_toml_of`]) or kubm's defaults, and the file
/// they came from.
pub fn model_monitor(
    model: &Path,
    d_q: usize,
) -> Result<(kubm::monitor::MonitorConfig, Option<PathBuf>)> {
    match kubm::monitor::monitor_toml_of(model)? {
        Some(path) => Ok((read_monitor_config(&path, d_q)?, Some(path))),
        None => Ok((kubm::monitor::MonitorConfig::default(), None)),
    }
}

/// Where a command's monitor settings came from, for its output.
pub fn monitor_origin(path: Option<&Path>) -> String {
    path.map_or_else(
        || "monitor settings: kubm's defaults".to_string(),
        |p| format!("monitor settings: {}", p.display()),
    )
}

/// A command's monitor settings: `base` (the defaults or a `monitor.toml`)
/// with the `--threshold` and `--debounce` flags over it, checked for a robot
/// of `d_q` joints; an unusable value is refused naming its flag or key.
pub fn monitor_settings(
    mut base: kubm::monitor::MonitorConfig,
    threshold: Option<f64>,
    debounce: Option<usize>,
    d_q: usize,
) -> Result<kubm::monitor::MonitorConfig> {
    if let Some(t) = threshold {
        if !(t.is_finite() && t >= 0.0) {
            anyhow::bail!("--threshold {t}: expected a finite number >= 0");
        }
        base.rule.threshold = t;
    }
    if let Some(d) = debounce {
        if d == 0 {
            anyhow::bail!("--debounce 0: expected a whole number >= 1");
        }
        base.rule.debounce = d;
    }
    base.validate(d_q)?;
    Ok(base)
}

/// A `--steps` value: 1 to [`kubm::monitor::MAX_HORIZON`] control steps.
pub fn check_steps(steps: usize) -> Result<()> {
    let max = kubm::monitor::MAX_HORIZON;
    if !(1..=max).contains(&steps) {
        anyhow::bail!("--steps {steps}: expected 1 to {max} control steps");
    }
    Ok(())
}

/// An output folder made for a long run: created (with its parents) at once,
/// so an unusable `--out` fails before the run, and removed again when the
/// run ends without writing anything into it (a bridge that cannot be
/// reached, a run that fails half-way), so a failure leaves no empty folder.
pub struct OutputDir {
    /// The folders this made, innermost first.
    made: Vec<PathBuf>,
}

impl OutputDir {
    pub fn create(dir: &Path, flag: &str) -> Result<Self> {
        let made = dir
            .ancestors()
            .take_while(|d| !d.as_os_str().is_empty() && !d.exists())
            .map(Path::to_path_buf)
            .collect();
        std::fs::create_dir_all(dir).with_context(|| format!("{flag} {}", dir.display()))?;
        Ok(Self { made })
    }
}

impl Drop for OutputDir {
    fn drop(&mut self) {
        // Only an empty folder goes (`remove_dir` refuses any other), and
        // its parent only once it is gone.
        for dir in &self.made {
            if std::fs::remove_dir(dir).is_err() {
                break;
            }
        }
    }
}

/// Fails before any training when `dir` cannot take the model's files.
pub fn ensure_writable(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("{}: cannot create the model folder", dir.display()))?;
    tempfile::tempfile_in(dir)
        .with_context(|| format!("{}: cannot write into the model folder", dir.display()))?;
    Ok(())
}
