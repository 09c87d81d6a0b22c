//! What a model makes of a recorded episode, for every face that shows it
//! (the viewer, `kubm export`, `kubm demo`): the plan from the first frame,
//! the points each plan predicts, the monitor replayed over the recording,
//! and the overlay an annotated recording carries.

use std::path::{Path, PathBuf};

use crate::eval::tune::{ErrorTrace, perturbation_step, replay_monitor, replay_recorded};
use crate::model::ModelMeta;
use crate::monitor::{MonitorConfig, MonitorTrace, TriggerRule, triggers};
use crate::plan::{Plan, Planner};
use crate::recording::{Episode, Overlay};

/// A trained model, ready for planning, monitoring and viewing.
#[derive(Clone)]
pub struct ViewModel {
    pub dir: PathBuf,
    pub meta: ModelMeta,
    pub planner: Planner,
    /// Eigenvalues of K as (re, im).
    pub eigenvalues: Vec<(f64, f64)>,
    /// The training log (`train_log.csv`): empty when the folder has none;
    /// an error message when it cannot be read (the model still loads).
    pub train_log: Result<Vec<crate::model::KubmEpoch>, String>,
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

    /// What an annotated recording stores of this prediction, so that it
    /// shows without the model.
    pub fn to_stored(&self, rule: &TriggerRule) -> crate::recording::StoredRun {
        crate::recording::StoredRun {
            version: crate::recording::STORED_RUN_VERSION,
            closed_loop: self.closed_loop,
            threshold: rule.threshold,
            event_step: self.trace.event_step,
            predicted_px: self.points_px.clone(),
            replanned_px: self.replanned_px.clone(),
            monitor: self.monitor.clone(),
        }
    }

    /// The prediction a recording stored (see [`Self::to_stored`]).
    pub fn from_stored(run: crate::recording::StoredRun) -> Result<Self, String> {
        let plan = run
            .monitor
            .plans
            .first()
            .map(|p| p.plan.clone())
            .ok_or_else(|| "the stored run has no plan".to_string())?;
        Ok(Self {
            plan,
            points_px: run.predicted_px,
            replanned_px: run.replanned_px,
            trace: ErrorTrace {
                errors: run.monitor.errors(),
                event_step: run.event_step,
            },
            monitor: run.monitor,
            closed_loop: run.closed_loop,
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

/// Loads a K-UBM model folder with its planner and the eigenvalues of K.
pub fn load_view_model(dir: &Path) -> Result<ViewModel, String> {
    load_view_model_files(crate::model::ModelFiles::Dir(dir.to_path_buf()))
}

/// [`load_view_model`] on a model folder's files from wherever they are
/// (the browser build fetches them).
pub fn load_view_model_files(files: crate::model::ModelFiles) -> Result<ViewModel, String> {
    let m = crate::model::load_model_files(files.clone()).map_err(|e| e.to_string())?;
    let planner = Planner::from_model(&m).map_err(|e| e.to_string())?;
    // The eigenbasis is built here (off the UI thread on the desktop); clones
    // share it, and its eigenvalues are the spectrum shown (K is decomposed
    // once; only when that fails are the eigenvalues computed alone).
    let eigenvalues = match planner.spectral() {
        Some(s) => s.eigenvalues().iter().map(|c| (c.re, c.im)).collect(),
        None => {
            let k = planner.koopman();
            crate::plan::spectral::eigenvalues(k.nrows(), |i, j| f64::from(k[(i, j)]))
        }
    };
    let train_log = crate::model::read_train_log_files(&files)
        .map(Option::unwrap_or_default)
        .map_err(|e| e.to_string());
    Ok(ViewModel {
        dir: files.dir().to_path_buf(),
        meta: m.meta,
        planner,
        eigenvalues,
        train_log,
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
        run: Some(Box::new(pred.to_stored(rule))),
    }
}
