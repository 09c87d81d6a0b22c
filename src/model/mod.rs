//! Behavioral models: the Koopman unified behavioral model (K-UBM) with its
//! training and checkpoints, and the data set built from recordings.

pub mod checkpoint;
pub mod dataset;
pub mod fused;
pub mod kodex;
pub mod kubm;
pub mod manifest;
pub mod reactive;
pub mod refit;
pub mod stable;
pub mod step;
pub mod train;

pub use checkpoint::{
    KoopmanRefit, LoadedModel, ModelKind, ModelMeta, Provenance, load_model, load_model_files,
    read_train_log, read_train_log_files, save_model, save_with_koopman,
};
pub use dataset::{DemoSet, FeatureSource};
pub use kubm::{Kubm, KubmConfig, RefitMode};
pub use manifest::ModelFiles;
pub use train::{KubmEpoch, TrainConfig, TrainEvent, TrainOutcome, train};

/// Why a model could not be trained, saved or loaded.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("tensor computation failed: {0}")]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Feature(#[from] crate::features::FeatureError),
    #[error("data: {0}")]
    Data(String),
    #[error(transparent)]
    NonFinitePlan(#[from] crate::plan::NonFinitePlan),
    #[error("config: {0}")]
    Config(String),
    #[error("{}: {reason}", path.display())]
    Checkpoint {
        path: std::path::PathBuf,
        reason: String,
    },
    #[error("{}: {cause}", path.display())]
    Io {
        path: std::path::PathBuf,
        cause: std::io::Error,
    },
}
