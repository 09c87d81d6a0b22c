//! Built-in planar dexterous tasks.
pub mod rng; pub mod world;
pub mod tasks;
