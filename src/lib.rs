//! kubm: Koopman Unified Behavioral Models for visuo-motor dexterity.
//!
//! The modules follow the data: recordings -> features -> model -> plan ->
//! monitor -> { view, export, bridge }. A module depends only on modules to
//! its left.

pub mod recording;
pub mod sim;
