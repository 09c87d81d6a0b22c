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

/// Everything the user set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct UiState {
    pub rule: TriggerRule,
    pub layers: Layers,
    /// Index into the session's episodes.
    pub episode: usize,
    pub frame: usize,
    pub playing: bool,
    /// Playback speed, in multiples of the recording's rate.
    pub speed: f32,
    /// Joint shown in the joint plot.
    pub joint: usize,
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
            layers: Layers::default(),
            episode: 0,
            frame: 0,
            playing: false,
            speed: 1.0,
            joint: 0,
            zoom: 1.0,
            view_center_px: None,
            compare_threshold: None,
            sim: SimSettings::default(),
            show_health: false,
        }
    }
}
