//! What `kubm serve` tells the viewer page it serves, and what the page does
//! with the bytes it fetches: the index of recordings and model folders (with
//! the URL of each), and the step from a fetched recording to the viewer's
//! episodes. Shared by the server and the browser build, so both agree on
//! one format; fetching itself is the browser build's.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::data::{LoadEvent, ViewModel, view_episode};
use crate::model::ModelFiles;
use crate::monitor::MonitorConfig;
use crate::recording::{Episode, ReadConfig, StoredRun, read_recording_bytes};

/// The page's index (`GET /api/session`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WebIndex {
    /// Format of this index.
    pub version: u32,
    pub recordings: Vec<WebRecording>,
    pub model: Option<WebModel>,
    /// A second model to compare with.
    pub compare_model: Option<WebModel>,
    /// How the recordings are read (a topic map for bags recorded elsewhere).
    pub read: ReadConfig,
}

/// The index's format.
pub const WEB_INDEX_VERSION: u32 = 1;

/// One recording: served as an MCAP file with uncompressed chunks (the
/// browser build has no Zstandard decoder), gzipped on the wire.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WebRecording {
    /// The file's name as given to `kubm serve` (relative to its folder
    /// argument), shown in the episode list and in errors.
    pub name: String,
    pub url: String,
    /// Size of the file on disk.
    pub bytes: u64,
}

/// One model folder: its files by name, each with its URL.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WebModel {
    /// The folder's name (shown, and named in errors).
    pub dir: String,
    pub files: BTreeMap<String, String>,
}

/// A model folder from its fetched files.
pub fn model_from_files(dir: &str, files: BTreeMap<String, Vec<u8>>) -> Result<ViewModel, String> {
    super::data::load_view_model_files(ModelFiles::Memory {
        dir: dir.into(),
        files,
    })
}

/// The episodes of one fetched recording (`name` as in the index), each
/// with the run it stored; an unreadable recording is an error naming it.
pub fn served_episodes(
    name: &str,
    bytes: &[u8],
    read: &ReadConfig,
) -> Result<Vec<(Episode, Option<StoredRun>)>, String> {
    let rec = read_recording_bytes(bytes, Path::new(name), read).map_err(|e| e.to_string())?;
    Ok(rec.episodes.into_iter().zip(rec.runs).collect())
}

/// The viewer's events for episode `index` of recording `name`: its
/// warnings, then the episode with the stored run or the models' replays.
pub fn episode_events(
    name: &str,
    index: usize,
    (episode, run): (Episode, Option<StoredRun>),
    model: Option<&ViewModel>,
    compare: Option<&ViewModel>,
    monitor: &MonitorConfig,
) -> Vec<LoadEvent> {
    let mut warnings = Vec::new();
    let e = view_episode(
        Path::new(name),
        index,
        episode,
        run,
        model,
        compare,
        monitor,
        &mut warnings,
    );
    let mut out: Vec<LoadEvent> = warnings.into_iter().map(LoadEvent::Warning).collect();
    out.push(LoadEvent::Episode(Box::new(e)));
    out
}
