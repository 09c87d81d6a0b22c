//! Visual features for the behavioral state: the object-flow grid and its
//! convolutional autoencoder (the paper's flow features), and access to
//! external per-step features a recording may carry.

pub mod flow;
pub mod init;

pub use flow::{
    FLOW_FEATURE_DIM, FLOW_POINTS, FlowAeConfig, FlowAeEpoch, FlowAutoencoder, GRID_SIDE,
};

/// Why features could not be computed.
#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    #[error("tensor computation failed: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("episode {episode}: {reason}")]
    Episode { episode: String, reason: String },
    #[error("{0}")]
    Config(String),
}
