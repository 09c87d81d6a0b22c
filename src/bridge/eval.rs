//! Closed-loop evaluation through a bridge that resets (a simulator behind
//! the protocol, or a robot with a reset routine): each episode is a
//! streaming session started with `Reset { seed, perturbations }`, scored
//! like `kubm eval` scores the built-in simulator's episodes (success by the
//! bridge's criterion, trigger ratio, delay, false triggers, replans, jerk,
//! time per step), and the bridge's own controller gives the reference row.

use tokio::sync::watch;

use super::client::{BridgeError, StreamConfig, StreamReport, stream};
use super::proto;
use super::record::{RecordConfig, record};
use crate::eval::closed_loop::EpisodeRun;
use crate::eval::open_loop::{is_arm_joint, rms_jerk};
use crate::eval::tune::perturbation_step;
use crate::monitor::PlanSource;
use crate::recording::{Episode, EventKind};

/// One episode through the bridge: the score's view and everything the
/// session reported, or why the policy's plan never ran (then the episode
/// counts as a failure with no steps).
#[derive(Debug, Clone)]
pub struct BridgeRun {
    pub run: EpisodeRun,
    pub report: Option<StreamReport>,
    pub refused: Option<String>,
}

/// The scene-changing event of an episode: its first perturbation or
/// blackout.
pub fn event_step(ep: &Episode) -> Option<usize> {
    let blackout = ep
        .meta
        .events
        .iter()
        .find(|e| matches!(e.kind, EventKind::Blackout { .. }))
        .map(|e| e.step);
    match (perturbation_step(ep), blackout) {
        (Some(p), Some(b)) => Some(p.min(b)),
        (p, b) => p.or(b),
    }
}

/// The score's view of an episode that ran.
pub fn episode_run(
    index: usize,
    episode: &Episode,
    trace: Option<crate::monitor::MonitorTrace>,
    policy_secs: f64,
) -> EpisodeRun {
    let d = episode.a.dim;
    let arm: Vec<usize> = (0..d)
        .filter(|&j| {
            episode
                .meta
                .joints
                .get(j)
                .is_some_and(|s| is_arm_joint(&s.name))
        })
        .collect();
    let hand: Vec<usize> = (0..d).filter(|j| !arm.contains(j)).collect();
    let commands: Vec<f32> = episode.a.data.iter().map(|&v| v as f32).collect();
    EpisodeRun {
        index,
        success: episode.meta.success,
        steps: episode.len(),
        commands: episode.a.data.clone(),
        event_step: event_step(episode),
        trace,
        policy_secs,
        jerk_arm: rms_jerk(&commands, d, &arm, episode.meta.dt_secs),
        jerk_hand: rms_jerk(&commands, d, &hand, episode.meta.dt_secs),
        end_goal_error: None,
    }
}

/// Streams `planner` through episodes `seed..seed + episodes` of the
/// bridge's task, each after a reset with `perturbations`; `progress` sees
/// each episode as it ends.
pub async fn run_episodes(
    planner: &dyn PlanSource,
    template: &StreamConfig,
    episodes: usize,
    seed: u64,
    perturbations: &[proto::Perturbation],
    mut progress: impl FnMut(usize, &BridgeRun),
) -> Result<Vec<BridgeRun>, BridgeError> {
    // Never sent: evaluation is not interrupted from here.
    let (_keep, stop) = watch::channel(false);
    let mut out = Vec::with_capacity(episodes);
    for i in 0..episodes {
        let cfg = StreamConfig {
            reset: Some(proto::Reset {
                seed: seed + i as u64,
                expert: false,
                perturbations: perturbations.to_vec(),
            }),
            ..template.clone()
        };
        let run = match stream(planner, &cfg, stop.clone(), &mut |_| {}).await {
            Ok(mut report) => {
                report.episode.meta.seed = seed + i as u64;
                let run = episode_run(i, &report.episode, report.trace.clone(), report.policy_secs);
                BridgeRun {
                    run,
                    report: Some(report),
                    refused: None,
                }
            }
            // The policy's first plan broke a rule: a failed episode.
            Err(e @ (BridgeError::Unsafe(_) | BridgeError::Refused { .. })) => BridgeRun {
                run: EpisodeRun {
                    index: i,
                    success: false,
                    steps: 0,
                    commands: Vec::new(),
                    event_step: None,
                    trace: None,
                    policy_secs: 0.0,
                    jerk_arm: 0.0,
                    jerk_hand: 0.0,
                    end_goal_error: None,
                },
                report: None,
                refused: Some(e.to_string()),
            },
            Err(e) => return Err(e),
        };
        progress(i, &run);
        out.push(run);
    }
    Ok(out)
}

/// The bridge's own controller on the same scenes: the reference row.
pub async fn expert_runs(
    template: &RecordConfig,
    mut progress: impl FnMut(usize, &EpisodeRun),
) -> Result<Vec<EpisodeRun>, BridgeError> {
    let mut runs = Vec::new();
    let episodes = record(template, &mut |i, ep| {
        let run = episode_run(i, ep, None, 0.0);
        progress(i, &run);
        runs.push(run);
    })
    .await?;
    debug_assert_eq!(episodes.len(), runs.len());
    Ok(runs)
}
