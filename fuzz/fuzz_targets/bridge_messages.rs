//! Any bytes a client sends the bridge must decode to a message or an error,
//! and a decoded hello or plan must be answered by the checks, never a
//! panic; a plan they pass stays inside the position limits.
#![no_main]

use kubm::bridge::proto::{ClientMessage, client_message::Kind};
use kubm::bridge::safety::{PlanInput, SafetyConfig, ViolationPolicy, check_plan};
use kubm::bridge::server::{check_hello, sim_limits};
use libfuzzer_sys::fuzz_target;
use prost::Message;

fuzz_target!(|data: &[u8]| {
    let Ok(m) = ClientMessage::decode(data) else {
        return;
    };
    match m.kind {
        Some(Kind::Hello(h)) => {
            let _ = check_hello(&h, "token");
        }
        Some(Kind::Plan(p)) => {
            let limits = sim_limits();
            let measured = vec![0.0; limits.len()];
            for policy in [ViolationPolicy::Refuse, ViolationPolicy::Clamp] {
                let cfg = SafetyConfig {
                    policy,
                    ..SafetyConfig::default()
                };
                let input = PlanInput {
                    positions: &p.positions,
                    dt_secs: p.dt_secs,
                    valid_until_ns: (p.valid_until_ns != 0).then_some(p.valid_until_ns),
                    now_ns: 0,
                    measured: Some((&measured, 0.0)),
                };
                if let Ok(c) = check_plan(&limits, &cfg, &input) {
                    for (i, v) in c.positions.iter().enumerate() {
                        let l = &limits[i % limits.len()];
                        assert!(*v >= l.position_min && *v <= l.position_max);
                    }
                }
            }
        }
        _ => {}
    }
});
