//! The viewer's persisted state: what the user chose (threshold, layers,
//! selection, playback), kept apart from runtime handles so it can be saved
//! and restored with serde.

use serde::{Deserialize, Serialize};

use crate::monitor::TriggerRule;

/// Which overlays the frame view draws.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct Layers {
    /// Tracked points the tracker marks visible (green dots).
    pub tracked: bool,
    /// Tracked points the tracker marks hidden (grey rings).
    pub hidden: bool,
    /// Points the first plan predicts (orange dots).
    pub predicted: bool,
    /// After a replan, the points of the plan followed now (magenta dots).
    pub replanned: bool,
    /// A line from each predicted point to its tracked point (red).
    pub residuals: bool,
    /// The comparison model's points (cyan).
    pub compare: bool,
}

impl Default for Layers {
    fn default() -> Self {
        Self {
            tracked: true,
            hidden: true,
            predicted: true,
            replanned: true,
            residuals: true,
            compare: true,
        }
    }
}

/// One layer of the frame view.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layer {
    Tracked,
    Hidden,
    Predicted,
    Replanned,
    Residuals,
    Compare,
}

impl Layers {
    pub fn get_mut(&mut self, layer: Layer) -> &mut bool {
        match layer {
            Layer::Tracked => &mut self.tracked,
            Layer::Hidden => &mut self.hidden,
            Layer::Predicted => &mut self.predicted,
            Layer::Replanned => &mut self.replanned,
            Layer::Residuals => &mut self.residuals,
            Layer::Compare => &mut self.compare,
        }
    }
}

/// The closed-loop run the app starts (the Simulate panel).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SimSettings {
    /// relocate, reorient or open.
    pub task: String,
    pub seed: u64,
    /// nominal, perturb, perturb-goal or blackout.
    pub scenario: String,
    /// Step of the perturbation or blackout.
    pub at: usize,
    pub steps: usize,
    /// Pace the run at the control rate (off: as fast as it computes).
    pub realtime: bool,
}

impl Default for SimSettings {
    fn default() -> Self {
        Self {
            task: "open".into(),
            seed: 1000,
            scenario: "perturb".into(),
            at: 15,
            steps: 100,
            realtime: true,
        }
    }
}

/// How residuals between the monitored plan's points and the tracked ones are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ResidualMode {
    /// One line between the two centroids (what the default metric compares).
    #[default]
    Centroid,
    /// A line per point pair (points are paired by index).
    PerPoint,
    /// Each predicted point coloured by its own error (green to red at twice the threshold).
    ErrorColour,
}

impl ResidualMode {
    pub const ALL: [ResidualMode; 3] = [
        ResidualMode::Centroid,
        ResidualMode::PerPoint,
        ResidualMode::ErrorColour,
    ];
    pub fn name(self) -> &'static str {
        match self {
            ResidualMode::Centroid => "centroids",
            ResidualMode::PerPoint => "per point",
            ResidualMode::ErrorColour => "error colour",
        }
    }
}

/// Order of the episode list.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeSort {
    /// As loaded (file, then episode index).
    #[default]
    Loaded,
    /// Most triggers at the current rule first.
    Triggers,
    /// Most replans first (closed-loop runs).
    Replans,
    /// Failures first.
    Outcome,
}

impl EpisodeSort {
    pub const ALL: [EpisodeSort; 4] = [
        EpisodeSort::Loaded,
        EpisodeSort::Triggers,
        EpisodeSort::Replans,
        EpisodeSort::Outcome,
    ];
    pub fn name(self) -> &'static str {
        match self {
            EpisodeSort::Loaded => "as loaded",
            EpisodeSort::Triggers => "triggers",
            EpisodeSort::Replans => "replans",
            EpisodeSort::Outcome => "failures first",
        }
    }
}

/// Which episodes the list shows; `None` in a field: any.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct EpisodeList {
    pub sort: EpisodeSort,
    /// Only this split.
    pub split: Option<crate::recording::Split>,
    /// Only successes (`true`) or failures (`false`).
    pub success: Option<bool>,
    /// Only episodes with at least one trigger at the current rule.
    pub triggered: bool,
    /// Only episodes that replanned (closed-loop runs).
    pub replanned: bool,
}

/// Everything the user set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct UiState {
    pub rule: TriggerRule,
    /// How the threshold grows along an episode (`monitor.toml`'s
    /// `threshold_shape`; empty: `rule.threshold` at every step).
    pub threshold_shape: Vec<f64>,
    pub layers: Layers,
    /// Index into the session's episodes.
    pub episode: usize,
    pub frame: usize,
    pub playing: bool,
    /// Playback speed, in multiples of the recording's rate.
    pub speed: f32,
    /// Joint shown in the joint plot (the first of `joints` when several are picked).
    pub joint: usize,
    /// Further joints drawn in the joint plot beside `joint`.
    pub extra_joints: Vec<usize>,
    /// Height of each plot the bottom panel opens with, points (drag the
    /// panel's top edge to change it; egui keeps the dragged size).
    pub plot_height: f32,
    /// How the episode list is ordered and which episodes it shows.
    pub episode_list: EpisodeList,
    /// The tuning window (per-episode table, sweep curve, monitor.toml) is shown.
    pub show_tuning: bool,
    pub residual_mode: ResidualMode,
    /// Frame view magnification (1: the frame fits the panel).
    pub zoom: f32,
    /// Image point (pixels) at the centre of the frame view; `None`: the
    /// image centre.
    pub view_center_px: Option<[f32; 2]>,
    /// A second threshold to compare with (same debounce and cooldown).
    pub compare_threshold: Option<f64>,
    pub sim: SimSettings,
    /// The model-health panel is shown.
    pub show_health: bool,
}

impl Default for UiState {
    fn default() -> Self {
        Self {
            rule: TriggerRule::default(),
            threshold_shape: Vec::new(),
            layers: Layers::default(),
            episode: 0,
            frame: 0,
            playing: false,
            speed: 1.0,
            joint: 0,
            extra_joints: Vec::new(),
            plot_height: 180.0,
            episode_list: EpisodeList::default(),
            show_tuning: false,
            residual_mode: ResidualMode::default(),
            zoom: 1.0,
            view_center_px: None,
            compare_threshold: None,
            sim: SimSettings::default(),
            show_health: false,
        }
    }
}
