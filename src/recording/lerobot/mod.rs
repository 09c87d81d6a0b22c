//! LeRobot datasets (codebase version 3.0), in and out: most open
//! robot-learning data ships in this layout, so kubm reads it into episodes
//! ([`import_dataset`]) and writes episodes as a dataset LeRobot's loader
//! opens ([`export_dataset`]).
//!
//! A v3.0 dataset is a folder: `meta/info.json` (features, fps, path
//! templates), `meta/episodes/chunk-*/file-*.parquet` (one row per episode:
//! its rows in the data files and its span in each video file),
//! `meta/tasks.parquet`, `data/chunk-*/file-*.parquet` (one row per frame)
//! and `videos/<key>/chunk-*/file-*.mp4` (many episodes per file). Videos are
//! decoded and encoded by ffmpeg.

mod columns;
mod info;
mod read;
mod video;
mod write;

use std::path::PathBuf;

pub use info::{DatasetInfo, Feature};
pub use read::{ImportOptions, ImportSummary, import_dataset};
pub use video::VideoCodec;
pub use write::{ExportOptions, ExportSummary, export_dataset};

/// The codebase version read and written.
pub const CODEBASE_VERSION: &str = "v3.0";
/// Extra per-frame feature holding tracked points, `[x0, y0, x1, y1, ...]` in pixels.
pub const FEATURE_POINTS: &str = "observation.tracks.points_px";
/// Extra per-frame feature holding each tracked point's visibility.
pub const FEATURE_VISIBLE: &str = "observation.tracks.visible";
/// Extra per-frame feature holding the episode's goal.
pub const FEATURE_GOAL: &str = "observation.goal";
/// kubm's own description of the joints and camera (LeRobot has no place for limits).
pub const KUBM_META: &str = "meta/kubm.json";

/// Why a dataset could not be read or written. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum LeRobotError {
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
    #[error("{}: not a readable Parquet file: {cause}", path.display())]
    Parquet {
        path: PathBuf,
        cause: parquet::errors::ParquetError,
    },
    #[error("{}: episode {episode}: {cause}", path.display())]
    Episode {
        path: PathBuf,
        episode: usize,
        cause: super::InvalidEpisode,
    },
    #[error("cannot run {program} (Debian package `ffmpeg`): {cause}; datasets with video need it")]
    NoFfmpeg {
        program: &'static str,
        cause: std::io::Error,
    },
    #[error("{}: {program} failed ({status}): {stderr}", path.display())]
    Ffmpeg {
        path: PathBuf,
        program: &'static str,
        status: String,
        stderr: String,
    },
}

impl LeRobotError {
    pub(crate) fn invalid(
        path: impl Into<PathBuf>,
        field: impl Into<String>,
        expected: impl Into<String>,
    ) -> Self {
        LeRobotError::Invalid {
            path: path.into(),
            field: field.into(),
            expected: expected.into(),
        }
    }

    pub(crate) fn io(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> Self {
        let path = path.into();
        move |cause| LeRobotError::Io { path, cause }
    }

    pub(crate) fn parquet(
        path: impl Into<PathBuf>,
    ) -> impl FnOnce(parquet::errors::ParquetError) -> Self {
        let path = path.into();
        move |cause| LeRobotError::Parquet { path, cause }
    }
}
