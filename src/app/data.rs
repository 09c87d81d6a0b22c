//! What the viewer shows, loaded off the UI thread: the episodes of the opened
//! recordings and, with a model, each episode's plan from its first frame, the
//! points the plan predicts at every step and the monitor's error trace. The
//! UI only reads this; threshold changes recompute triggers from the stored
//! errors, which is cheap.

use std::path::{Path, PathBuf};

use crate::eval::tune::{ErrorTrace, perturbation_step, replay_monitor, replay_recorded};
use crate::model::{ModelMeta, load_model};
use crate::monitor::{MonitorConfig, MonitorTrace};
use crate::monitor::{TriggerRule, triggers};
use crate::plan::{Plan, Planner};
use crate::recording::{Episode, IndexedRecording, Overlay, ReadConfig, read_recording};

/// A trained model, ready for planning and monitoring.
#[derive(Clone)]
pub struct ViewModel {
    pub dir: PathBuf,
    pub meta: ModelMeta,
    pub planner: Planner,
    /// Eigenvalues of K as (re, im).
    pub eigenvalues: Vec<(f64, f64)>,
}

/// The model's view of one episode.
pub struct EpisodePrediction {
    /// The first plan (from the first frame).
    pub plan: Plan,
    /// The first plan's predicted points per step (pixels); empty without a
    /// flow decoder.
    pub points_px: Vec<Vec<[f32; 2]>>,
    /// After a replan, the points of the plan followed at each step (`None`
    /// while the first plan is followed).
    pub replanned_px: Vec<Option<Vec<[f32; 2]>>>,
    pub trace: ErrorTrace,
    /// Everything the monitor did: every step, plan and replan.
    pub monitor: MonitorTrace,
    /// The episode was run by this model in closed loop (its commands are the
    /// model's); otherwise it is a recording the monitor was replayed over.
    pub closed_loop: bool,
}

impl EpisodePrediction {
    /// The view of a monitor trace over `ep`: the first plan's points, and
    /// after each replan the followed plan's points.
    pub fn from_trace(
        planner: &Planner,
        monitor: MonitorTrace,
        ep: &Episode,
        closed_loop: bool,
    ) -> Result<Self, String> {
        let plan = monitor
            .plans
            .first()
            .map(|p| p.plan.clone())
            .ok_or_else(|| "the monitor made no plan".to_string())?;
        let points_px = planner.plan_points(&plan).unwrap_or_default();
        let replanned_px = monitor
            .steps
            .iter()
            .map(|s| {
                if s.plan_id == 0 {
                    return None;
                }
                let p = monitor.plans.iter().find(|p| p.id == s.plan_id)?;
                let i = s.plan_index.min(p.plan.horizon.checked_sub(1)?);
                planner.decode_points(p.plan.feature(i))
            })
            .collect();
        let trace = ErrorTrace {
            errors: monitor.errors(),
            event_step: perturbation_step(ep),
        };
        Ok(Self {
            plan,
            points_px,
            replanned_px,
            trace,
            monitor,
            closed_loop,
        })
    }

    /// The points of the plan the monitor compared with the tracker at step `t`.
    pub fn monitored_px(&self, t: usize) -> Option<&[[f32; 2]]> {
        match self.replanned_px.get(t) {
            Some(Some(p)) => Some(p),
            _ => self.points_px.get(t).map(Vec::as_slice),
        }
    }
}

/// One episode with everything derived from it.
pub struct ViewEpisode {
    /// Which file and which episode in it.
    pub file: PathBuf,
    pub index: usize,
    pub episode: Episode,
    pub prediction: Option<EpisodePrediction>,
    /// The comparison model's view of the same episode.
    pub compare: Option<EpisodePrediction>,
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
    /// A second model shown beside the first.
    pub compare_model: Option<ViewModel>,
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

/// The model's plan, predicted points and error trace for one episode
/// (the monitor replayed with the plan never replaced).
pub fn predict(
    model: &ViewModel,
    monitor: &MonitorConfig,
    ep: &Episode,
) -> Result<EpisodePrediction, String> {
    predict_with(model, monitor, ep, false)
}

/// As [`predict`]; with `replan`, the monitor replans on its triggers as it
/// would live, and the prediction holds every plan it made (the recorded
/// commands stay what was executed).
pub fn predict_with(
    model: &ViewModel,
    monitor: &MonitorConfig,
    ep: &Episode,
    replan: bool,
) -> Result<EpisodePrediction, String> {
    // Checks joints, points, feature and goal against the model before planning.
    crate::plan::initial_state(&model.meta, &model.planner, ep).map_err(|e| e.to_string())?;
    let trace = if replan {
        replay_monitor(&model.planner, monitor, ep)
    } else {
        replay_recorded(&model.planner, monitor, ep)
    }
    .map_err(|e| e.to_string())?;
    EpisodePrediction::from_trace(&model.planner, trace, ep, false)
}

/// The models of a session.
pub struct LoadedModels {
    pub model: Option<ViewModel>,
    pub compare: Option<ViewModel>,
}

/// What the loader reports, in order: the model (once), each episode as it
/// is read and planned, then the end.
pub enum LoadEvent {
    /// The model and the comparison model.
    Models(Box<LoadedModels>),
    Episode(Box<ViewEpisode>),
    /// Problems with single episodes (one line each).
    Warning(String),
}

/// Reads recordings and a model, calling `on_event` with the model and then
/// with each episode and its prediction as soon as it is ready; recordings
/// with indexes are opened without reading them whole, so the first episode
/// of a large file arrives in milliseconds. Stops early when `on_event`
/// returns `false`. Problems with single episodes become warnings; an
/// unreadable file or model is an error.
pub fn load_progressively(
    files: &[PathBuf],
    model_dir: Option<&Path>,
    compare_dir: Option<&Path>,
    monitor: &MonitorConfig,
    mut on_event: impl FnMut(LoadEvent) -> bool,
) -> Result<(), String> {
    let model = model_dir.map(load_view_model).transpose()?;
    let compare = compare_dir.map(load_view_model).transpose()?;
    // The models go to the caller; planning here uses copies.
    let planner_view = model.clone();
    let compare_view = compare.clone();
    if !on_event(LoadEvent::Models(Box::new(LoadedModels { model, compare }))) {
        return Ok(());
    }
    for f in files {
        let mut emit = |index: usize, episode: Episode| -> bool {
            let prediction = match &planner_view {
                Some(m) => match predict(m, monitor, &episode) {
                    Ok(p) => Some(p),
                    Err(e) => {
                        if !on_event(LoadEvent::Warning(format!(
                            "{}:{index}: no prediction: {e}",
                            f.display()
                        ))) {
                            return false;
                        }
                        None
                    }
                },
                None => None,
            };
            // The comparison model's problems are its own warnings too.
            let compare = match &compare_view {
                Some(m) => match predict(m, monitor, &episode) {
                    Ok(p) => Some(p),
                    Err(e) => {
                        if !on_event(LoadEvent::Warning(format!(
                            "{}:{index}: no prediction of the comparison model: {e}",
                            f.display()
                        ))) {
                            return false;
                        }
                        None
                    }
                },
                None => None,
            };
            on_event(LoadEvent::Episode(Box::new(ViewEpisode {
                file: f.clone(),
                index,
                episode,
                prediction,
                compare,
            })))
        };
        match IndexedRecording::open(f, &ReadConfig::default()).map_err(|e| e.to_string())? {
            Some(mut rec) => {
                for index in 0..rec.len() {
                    let episode = rec.episode(index).map_err(|e| e.to_string())?;
                    if !emit(index, episode) {
                        return Ok(());
                    }
                }
            }
            None => {
                let rec = read_recording(f, &ReadConfig::default()).map_err(|e| e.to_string())?;
                for (index, episode) in rec.episodes.into_iter().enumerate() {
                    if !emit(index, episode) {
                        return Ok(());
                    }
                }
            }
        }
    }
    Ok(())
}

/// Reads recordings and a model, computing every episode's prediction (all
/// of [`load_progressively`] at once).
pub fn load_session(
    files: &[PathBuf],
    model_dir: Option<&Path>,
    monitor: &MonitorConfig,
) -> Result<Session, String> {
    load_session_compare(files, model_dir, None, monitor)
}

/// [`load_session`] with a second model to compare with.
pub fn load_session_compare(
    files: &[PathBuf],
    model_dir: Option<&Path>,
    compare_dir: Option<&Path>,
    monitor: &MonitorConfig,
) -> Result<Session, String> {
    let mut session = Session::default();
    load_progressively(files, model_dir, compare_dir, monitor, |ev| {
        match ev {
            LoadEvent::Models(m) => {
                session.model = m.model;
                session.compare_model = m.compare;
            }
            LoadEvent::Episode(e) => session.episodes.push(*e),
            LoadEvent::Warning(w) => session.warnings.push(w),
        }
        true
    })?;
    Ok(session)
}

/// The overlay an annotated recording carries for `ep` at `rule`: predicted
/// (and replanned) points, and per step the monitor error, visible count and whether it fired.
pub fn overlay(ep: &Episode, pred: &EpisodePrediction, rule: &TriggerRule) -> Overlay {
    let fired = triggers(&pred.trace.errors, rule);
    let tracks = ep.tracks.as_ref();
    Overlay {
        predicted_px: pred.points_px.clone(),
        replanned_px: pred.replanned_px.clone(),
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
