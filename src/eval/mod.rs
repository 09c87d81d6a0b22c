//! Evaluation of trained models against demonstrations.

pub mod open_loop;
pub mod plot;
