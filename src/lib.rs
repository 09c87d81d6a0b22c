//! kubm: Koopman Unified Behavioral Models for visuo-motor dexterity.
//!
//! The modules follow the data: recording -> features -> model -> plan ->
//! monitor -> eval -> { viz, app, bridge }. A module imports only modules to
//! its left; `sim` sits beside `recording` (it makes recordings, and the
//! scenes closed-loop evaluation runs in), and `rng`, `files` and `palette`
//! serve everyone. `docs/ARCHITECTURE.md` says what each module owns.

#[cfg(feature = "viewer")]
pub mod app;
#[cfg(feature = "bridge")]
pub mod bridge;
pub mod eval;
pub mod features;
pub mod files;
pub mod model;
pub mod monitor;
pub mod palette;
pub mod plan;
pub mod recording;
pub mod rng;
#[cfg(feature = "serve")]
pub mod serve;
pub mod sim;
pub mod viz;
