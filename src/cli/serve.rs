//! `kubm serve`: the viewer as a web page on loopback, with the recordings
//! and model folders given.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};
use clap::Args;

#[derive(Args)]
pub struct ServeArgs {
    /// Recordings (.mcap) and folders of them (searched recursively; symlinks
    /// out of a folder are not followed).
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// K-UBM model folder: planning runs in the browser on its weights.
    #[arg(long)]
    model: Option<PathBuf>,
    /// A second model folder shown beside the first.
    #[arg(long, requires = "model")]
    compare_model: Option<PathBuf>,
    /// Address to listen on (port 0: any free port).
    #[arg(long, default_value = "127.0.0.1:8080")]
    listen: SocketAddr,
    /// Allow an address other than loopback: whoever reaches it sees the
    /// recordings and models served.
    #[arg(long)]
    public: bool,
    /// The built browser bundle (default: web/dist of this source tree,
    /// made by scripts/web-build.sh).
    #[arg(long, env = "KUBM_WEB_BUNDLE")]
    bundle: Option<PathBuf>,
    /// Topic map (TOML) for bags recorded with other topic names.
    #[arg(long)]
    topic_map: Option<PathBuf>,
}

/// Where scripts/web-build.sh puts the bundle.
const DEFAULT_BUNDLE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/web/dist");

pub fn serve(a: ServeArgs) -> Result<()> {
    let read = super::common::read_config(a.topic_map.as_deref())?;
    let site = kubm::serve::Site::new(&kubm::serve::ServeConfig {
        inputs: a.inputs,
        model: a.model,
        compare_model: a.compare_model,
        bundle: a.bundle.unwrap_or_else(|| PathBuf::from(DEFAULT_BUNDLE)),
        read,
    })?;
    for s in &site.skipped {
        eprintln!("warning: {s}");
    }
    if !a.listen.ip().is_loopback() && a.public {
        eprintln!(
            "warning: listening on {} (not loopback): anyone who can reach it sees these recordings and models",
            a.listen
        );
    }
    let n = site.recording_names().len();
    kubm::serve::serve(Arc::new(site), a.listen, a.public, |addr| {
        // Scripts wait for this line (the port, when 0 was asked for).
        let noun = if n == 1 { "recording" } else { "recordings" };
        println!("serving {n} {noun} at http://{addr}/");
    })
    .context("kubm serve")?;
    Ok(())
}
