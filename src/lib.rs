//! kubm: Koopman Unified Behavioral Models for visuo-motor dexterity.
//!
//! The modules follow the data: recordings -> features -> model -> plan ->
//! monitor -> { view, export, bridge }. A module depends only on modules to
//! its left; `sim` produces recordings, `rng` serves everyone.

pub mod app;
pub mod bridge;
pub mod eval;
pub mod features;
pub mod model;
pub mod monitor;
pub mod plan;
pub mod recording;
pub mod rng;
pub mod sim;
pub mod viz;
