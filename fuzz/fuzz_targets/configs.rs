//! Any text given as a training config, a monitor config or a topic map must
//! parse to a config or an error, never a panic; a config that passes its
//! checks holds only usable values, and a monitor config written back reads
//! back the same (as `kubm tune` writes it).
//!
//! Input: one byte choosing the kind and, for the monitor, the joint count;
//! the rest is the file's text.
#![no_main]

use std::path::Path;

use kubm::model::TrainConfig;
use kubm::monitor::MonitorConfig;
use kubm::recording::ReadConfig;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&kind, rest)) = data.split_first() else {
        return;
    };
    let Ok(text) = std::str::from_utf8(rest) else {
        return;
    };
    match kind % 3 {
        0 => {
            if let Ok(cfg) = TrainConfig::from_toml(text) {
                assert!(cfg.validate().is_ok());
            }
        }
        1 => {
            let d_q = 1 + usize::from(kind / 3) % 30;
            if let Ok(cfg) = MonitorConfig::from_toml(text, d_q) {
                let rule = &cfg.rule;
                assert!(rule.threshold.is_finite() && rule.threshold >= 0.0);
                assert!(rule.debounce >= 1);
                assert!((1..=kubm::monitor::MAX_HORIZON).contains(&cfg.horizon));
                let written = toml::to_string(&cfg).expect("a checked config serializes");
                let again = MonitorConfig::from_toml(&written, d_q).expect("reads back");
                assert_eq!(again, cfg, "{written}");
            }
        }
        _ => {
            if let Ok(cfg) = ReadConfig::from_toml(text, Path::new("topics.toml")) {
                // What the checks promise a bag's reader.
                for [lo, hi] in cfg.episode.limits.values() {
                    assert!(lo.is_finite() && hi.is_finite() && lo <= hi);
                }
                let seg = &cfg.segment;
                assert!(seg.gap_secs.is_none_or(|g| g.is_finite() && g > 0.0));
                for [a, b] in &seg.ranges_secs {
                    assert!(a.is_finite() && b.is_finite() && *a >= 0.0 && a <= b);
                }
                let goals = cfg.episodes.iter().filter_map(|o| o.goal.as_ref());
                for g in goals.chain(cfg.episode.goal.as_ref()) {
                    assert!(!g.is_empty() && g.iter().all(|x| x.is_finite()));
                }
            }
        }
    }
});
