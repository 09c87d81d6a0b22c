//! kubm's integration tests, one binary with a module per area (linking the
//! whole crate once instead of once per area).

mod adroit;
mod app;
mod bridge;
mod bridge_session;
mod cli;
mod closed_loop;
mod common;
mod eval;
mod features;
mod interop;
mod kodex;
mod lerobot;
mod model;
mod monitor;
mod parity;
mod plan;
mod recording;
mod safety_values;
mod sim;
mod sweep;
mod web;
