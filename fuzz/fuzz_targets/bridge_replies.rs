//! Whatever a bridge sends back must be taken as a step, a frame, an event
//! or a protocol error by the recording session, never a panic; an episode
//! it finishes has its series the same length.
#![no_main]

use kubm::bridge::proto::{self, BridgeMessage};
use kubm::bridge::record::{RecordConfig, RecordCore};
use libfuzzer_sys::fuzz_target;
use prost::Message;

fn robot() -> proto::RobotDescription {
    proto::RobotDescription {
        protocol_version: 1,
        robot: "fuzz".into(),
        joints: ["a", "b"]
            .iter()
            .map(|n| proto::JointLimits {
                name: n.to_string(),
                position_min: -1.0,
                position_max: 1.0,
                velocity_max: 1.0,
                acceleration_max: 10.0,
                jerk_max: 100.0,
            })
            .collect(),
        control_rate_hz: 100.0,
        can_reset: true,
        has_expert: true,
        success_ticks: Some(1),
        ..Default::default()
    }
}

fuzz_target!(|data: &[u8]| {
    let cfg = RecordConfig {
        endpoint: String::new(),
        token: String::new(),
        tls: None,
        episodes: 2,
        seed: 0,
        test_fraction: 0.5,
        perturbations: Vec::new(),
        task: None,
        heartbeat_secs: 0.1,
        silence_secs: 1.0,
        max_ticks: 50,
    };
    let Ok((mut core, _)) = RecordCore::new(&cfg, robot()) else {
        return;
    };
    // Length-prefixed messages, one byte of length each.
    let mut rest = data;
    while let Some((&n, tail)) = rest.split_first() {
        let n = (n as usize).min(tail.len());
        let (msg, tail) = tail.split_at(n);
        rest = tail;
        let Ok(BridgeMessage { kind: Some(kind) }) = BridgeMessage::decode(msg) else {
            continue;
        };
        if core.on_message(kind, &mut |_, _| {}).is_err() {
            break;
        }
    }
    for ep in core.finish() {
        let n = ep.len();
        assert_eq!(ep.q.data.len(), n * ep.q.dim);
        assert_eq!(ep.a.data.len(), n * ep.a.dim);
        assert!(ep.frames.is_empty() || ep.frames.len() == n);
        if let Some(t) = &ep.tracks {
            assert_eq!(t.steps(), n);
        }
        assert!(ep.meta.events.iter().all(|e| e.step < n));
    }
});
