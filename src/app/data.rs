//! What the viewer shows, loaded off the UI thread: the episodes of the opened
//! recordings and, with a model, each episode's plan from its first frame, the
//! points the plan predicts at every step and the monitor's error trace. The
//! UI only reads this; threshold changes recompute triggers from the stored
//! errors, which is cheap.

use std::path::{Path, PathBuf};

use crate::eval::tune::{ErrorTrace, perturbation_step, replay_recorded};
use crate::model::{ModelMeta, load_model};
use crate::monitor::MonitorConfig;
use crate::monitor::{TriggerRule, triggers};
use crate::plan::{Plan, Planner};
use crate::recording::{Episode, Overlay, ReadConfig, read_recording};

/// A trained model, ready for planning and monitoring.
pub struct ViewModel {
    pub dir: PathBuf,
    pub meta: ModelMeta,
    pub planner: Planner,
    /// Eigenvalues of K as (re, im).
    pub eigenvalues: Vec<(f64, f64)>,
}

/// The model's view of one episode.
pub struct EpisodePrediction {
    pub plan: Plan,
    /// Predicted points per step (pixels); empty without a flow decoder.
    pub points_px: Vec<Vec<[f32; 2]>>,
    pub trace: ErrorTrace,
}

/// One episode with everything derived from it.
pub struct ViewEpisode {
    /// Which file and which episode in it.
    pub file: PathBuf,
    pub index: usize,
    pub episode: Episode,
    pub prediction: Option<EpisodePrediction>,
}

impl ViewEpisode {
    pub fn label(&self) -> String {
        let name = self.file.file_name().map_or_else(
            || self.file.display().to_string(),
            |n| n.to_string_lossy().into(),
        );
        format!("{name}:{}", self.index)
    }
}

/// Everything loaded.
#[derive(Default)]
pub struct Session {
    pub episodes: Vec<ViewEpisode>,
    pub model: Option<ViewModel>,
    /// Problems met while loading (one line each), shown in the app.
    pub warnings: Vec<String>,
}

/// Loads a model folder for viewing.
pub fn load_view_model(dir: &Path) -> Result<ViewModel, String> {
    let m = load_model(dir).map_err(|e| e.to_string())?;
    let planner = Planner::from_model(&m).map_err(|e| e.to_string())?;
    let k = planner.koopman();
    let eigenvalues = crate::plan::spectral::eigenvalues(k.nrows(), |i, j| f64::from(k[(i, j)]));
    Ok(ViewModel {
        dir: dir.to_path_buf(),
        meta: m.meta,
        planner,
        eigenvalues,
    })
}

/// The model's plan, predicted points and error trace for one episode.
pub fn predict(
    model: &ViewModel,
    monitor: &MonitorConfig,
    ep: &Episode,
) -> Result<EpisodePrediction, String> {
    // Checks joints, points, feature and goal against the model before planning.
    crate::plan::initial_state(&model.meta, &model.planner, ep).map_err(|e| e.to_string())?;
    let replay = replay_recorded(&model.planner, monitor, ep).map_err(|e| e.to_string())?;
    let trace = ErrorTrace {
        errors: replay.errors(),
        event_step: perturbation_step(ep),
    };
    // The monitor's first plan is the episode's open-loop plan.
    let plan = replay
        .plans
        .into_iter()
        .next()
        .map(|p| p.plan)
        .ok_or_else(|| "the monitor made no plan".to_string())?;
    let points_px = model.planner.plan_points(&plan).unwrap_or_default();
    Ok(EpisodePrediction {
        plan,
        points_px,
        trace,
    })
}

/// Reads recordings and a model, computing every episode's prediction.
/// Problems with single episodes become warnings; an unreadable file or model
/// is an error.
pub fn load_session(
    files: &[PathBuf],
    model_dir: Option<&Path>,
    monitor: &MonitorConfig,
) -> Result<Session, String> {
    let model = model_dir.map(load_view_model).transpose()?;
    let mut session = Session {
        model,
        ..Session::default()
    };
    for f in files {
        let rec = read_recording(f, &ReadConfig::default()).map_err(|e| e.to_string())?;
        for (index, episode) in rec.episodes.into_iter().enumerate() {
            let prediction = match &session.model {
                Some(m) => match predict(m, monitor, &episode) {
                    Ok(p) => Some(p),
                    Err(e) => {
                        session
                            .warnings
                            .push(format!("{}:{index}: no prediction: {e}", f.display()));
                        None
                    }
                },
                None => None,
            };
            session.episodes.push(ViewEpisode {
                file: f.clone(),
                index,
                episode,
                prediction,
            });
        }
    }
    Ok(session)
}

/// The overlay an annotated recording carries for `ep` at `rule`: predicted
/// points, and per step the monitor error, visible count and whether it fired.
pub fn overlay(ep: &Episode, pred: &EpisodePrediction, rule: &TriggerRule) -> Overlay {
    let fired = triggers(&pred.trace.errors, rule);
    let tracks = ep.tracks.as_ref();
    Overlay {
        predicted_px: pred.points_px.clone(),
        monitor: pred
            .trace
            .errors
            .iter()
            .enumerate()
            .map(|(t, &e)| {
                let visible =
                    tracks.map_or(0, |tr| tr.visible_at(t).iter().filter(|&&v| v).count());
                (e, visible as u32, fired.contains(&t))
            })
            .collect(),
        threshold: rule.threshold,
    }
}
