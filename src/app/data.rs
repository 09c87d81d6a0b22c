//! What the viewer shows, loaded off the UI thread: the episodes of the opened
//! recordings and, with a model, each episode's plan from its first frame, the
//! points the plan predicts at every step and the monitor's error trace. The
//! UI only reads this; threshold changes recompute triggers from the stored
//! errors, which is cheap.

use std::path::{Path, PathBuf};

pub use crate::eval::prediction::{
    EpisodePrediction, ViewModel, load_view_model, load_view_model_files, overlay, predict,
    predict_with,
};
use crate::monitor::MonitorConfig;
use crate::recording::{Episode, IndexedRecording, ReadConfig, StoredRun, read_recording};

/// One episode with everything derived from it.
pub struct ViewEpisode {
    /// Which file and which episode in it.
    pub file: PathBuf,
    pub index: usize,
    pub episode: Episode,
    pub prediction: Option<EpisodePrediction>,
    /// The comparison model's view of the same episode.
    pub compare: Option<EpisodePrediction>,
    /// `prediction` is the run the recording stored (as it happened), not
    /// one computed here.
    pub stored: bool,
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

/// Why `model` does not fit episode `ep` (another task, or another joint
/// set), in one line; `None` when it fits.
pub fn model_mismatch(model: &ViewModel, ep: &Episode) -> Option<String> {
    let names: Vec<&str> = ep.meta.joints.iter().map(|j| j.name.as_str()).collect();
    let known: Vec<&str> = model.meta.joint_names.iter().map(String::as_str).collect();
    let mut why = Vec::new();
    if !model.meta.task.is_empty() && model.meta.task != ep.meta.task {
        why.push(format!(
            "trained on task `{}`, this episode is `{}`",
            model.meta.task, ep.meta.task
        ));
    }
    if !known.is_empty() && known != names {
        let first = known
            .iter()
            .zip(&names)
            .position(|(a, b)| a != b)
            .map_or_else(String::new, |i| {
                format!(
                    ", first difference at joint {i}: `{}` vs `{}`",
                    known[i], names[i]
                )
            });
        why.push(format!(
            "knows {} joints, the episode has {}{first}",
            known.len(),
            names.len()
        ));
    }
    (!why.is_empty()).then(|| format!("the model ({}) {}", model.dir.display(), why.join("; it ")))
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
    read: &ReadConfig,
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
        let mut emit = |index: usize, episode: Episode, run: Option<StoredRun>| -> bool {
            let mut warnings = Vec::new();
            let e = view_episode(
                f,
                index,
                episode,
                run,
                planner_view.as_ref(),
                compare_view.as_ref(),
                monitor,
                &mut warnings,
            );
            warnings
                .into_iter()
                .all(|w| on_event(LoadEvent::Warning(w)))
                && on_event(LoadEvent::Episode(Box::new(e)))
        };
        match IndexedRecording::open(f, read).map_err(|e| e.to_string())? {
            Some(mut rec) => {
                for index in 0..rec.len() {
                    let (episode, run) = rec.episode_with_run(index).map_err(|e| e.to_string())?;
                    if !emit(index, episode, run) {
                        return Ok(());
                    }
                }
            }
            None => {
                let rec = read_recording(f, read).map_err(|e| e.to_string())?;
                let runs = rec.runs;
                for (index, (episode, run)) in rec.episodes.into_iter().zip(runs).enumerate() {
                    if !emit(index, episode, run) {
                        return Ok(());
                    }
                }
            }
        }
    }
    Ok(())
}

/// One episode with what the viewer derives from it: the run the recording
/// stored (shown as it ran) or else the model's replay, and the comparison
/// model's replay. Problems become lines in `warnings`.
#[allow(clippy::too_many_arguments)]
pub fn view_episode(
    file: &Path,
    index: usize,
    episode: Episode,
    run: Option<StoredRun>,
    model: Option<&ViewModel>,
    compare_model: Option<&ViewModel>,
    monitor: &MonitorConfig,
    warnings: &mut Vec<String>,
) -> ViewEpisode {
    // What the recording holds comes first; the model replays the rest.
    let mut stored = false;
    let from_file = match run.map(EpisodePrediction::from_stored) {
        Some(Ok(p)) => {
            stored = true;
            Some(p)
        }
        Some(Err(e)) => {
            warnings.push(format!(
                "{}:{index}: the stored run is not shown: {e}",
                file.display()
            ));
            None
        }
        None => None,
    };
    let prediction = match (model, from_file) {
        (_, Some(p)) => Some(p),
        (None, None) => None,
        (Some(m), None) => match predict(m, monitor, &episode) {
            Ok(p) => Some(p),
            Err(e) => {
                warnings.push(format!("{}:{index}: no prediction: {e}", file.display()));
                None
            }
        },
    };
    // The comparison model's problems are its own warnings too.
    let compare = compare_model.and_then(|m| match predict(m, monitor, &episode) {
        Ok(p) => Some(p),
        Err(e) => {
            warnings.push(format!(
                "{}:{index}: no prediction of the comparison model: {e}",
                file.display()
            ));
            None
        }
    });
    ViewEpisode {
        file: file.to_path_buf(),
        index,
        episode,
        prediction,
        compare,
        stored,
    }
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
    load_progressively(
        files,
        model_dir,
        compare_dir,
        monitor,
        &ReadConfig::default(),
        |ev| {
            match ev {
                LoadEvent::Models(m) => {
                    session.model = m.model;
                    session.compare_model = m.compare;
                }
                LoadEvent::Episode(e) => session.episodes.push(*e),
                LoadEvent::Warning(w) => session.warnings.push(w),
            }
            true
        },
    )?;
    Ok(session)
}
