//! Evaluation of trained models against demonstrations.

pub mod campaign;
pub mod closed_loop;
pub mod mean_plan;
pub mod open_loop;
pub mod plot;
pub mod prediction;
pub mod reactive_plan;
pub mod report;
pub mod tune;
