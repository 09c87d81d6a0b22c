//! Closed-loop results as a Markdown report (one table per scenario, like the
//! paper's reactivity table) and a CSV with every policy variant. Reactive
//! variants collapse into their best row plus the spread over all of them.

use super::closed_loop::PolicyScore;

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "-".into(), |x| format!("{x:.digits$}"))
}

/// The CSV of every score.
pub fn scores_csv(scores: &[PolicyScore]) -> String {
    let mut out = String::from(
        "task,scenario,policy,episodes,success_rate,trigger_ratio,detection_delay_steps,\
         false_triggers_per_episode,blackout_triggers,replans_per_episode,jerk_arm,jerk_hand,us_per_step\n",
    );
    for s in scores {
        out.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            s.task,
            s.scenario,
            s.policy,
            s.episodes,
            s.success_rate,
            opt(s.trigger_ratio, 4),
            opt(s.detection_delay_steps, 3),
            opt(s.false_triggers_per_episode, 4),
            s.blackout_triggers.map_or("-".into(), |v| v.to_string()),
            opt(s.replans_per_episode, 3),
            s.jerk_arm,
            s.jerk_hand,
            s.us_per_step
        ));
    }
    out
}

/// Rows shown for one task and scenario: every non-reactive policy, then the
/// best reactive variant with the success spread over all variants.
/// Success range (lowest, highest) over `count` reactive variants.
type Spread = Option<(f64, f64, usize)>;

fn shown_rows<'a>(rows: &[&'a PolicyScore]) -> Vec<(&'a PolicyScore, Spread)> {
    let (reactive, other): (Vec<&PolicyScore>, Vec<&PolicyScore>) =
        rows.iter().partition(|s| s.policy.starts_with("reactive"));
    let mut out: Vec<_> = other.into_iter().map(|s| (s, None)).collect();
    if let Some(best) = reactive
        .iter()
        .max_by(|a, b| a.success_rate.total_cmp(&b.success_rate))
    {
        let lo = reactive.iter().map(|s| s.success_rate).fold(1.0, f64::min);
        let hi = reactive.iter().map(|s| s.success_rate).fold(0.0, f64::max);
        out.push((best, Some((lo, hi, reactive.len()))));
    }
    out
}

/// The Markdown tables, one per scenario, rows by task and policy.
pub fn scores_markdown(scores: &[PolicyScore]) -> String {
    let mut scenarios: Vec<&str> = Vec::new();
    let mut tasks: Vec<&str> = Vec::new();
    for s in scores {
        if !scenarios.contains(&s.scenario.as_str()) {
            scenarios.push(&s.scenario);
        }
        if !tasks.contains(&s.task.as_str()) {
            tasks.push(&s.task);
        }
    }
    let mut md = String::new();
    for sc in scenarios {
        md.push_str(&format!("### Scenario: {sc}\n\n"));
        md.push_str(
            "| task | policy | success | trigger ratio | delay (steps) | false triggers / ep | \
             replans / ep | jerk arm | jerk hand | us / step |\n",
        );
        md.push_str("|---|---|---|---|---|---|---|---|---|---|\n");
        for task in &tasks {
            let rows: Vec<&PolicyScore> = scores
                .iter()
                .filter(|s| s.scenario == sc && s.task == *task)
                .collect();
            for (s, spread) in shown_rows(&rows) {
                let name = match spread {
                    Some((lo, hi, n)) => format!(
                        "{} (best of {n}; success {:.0}-{:.0} %)",
                        s.policy,
                        100.0 * lo,
                        100.0 * hi
                    ),
                    None => s.policy.clone(),
                };
                let false_col = match (s.false_triggers_per_episode, s.blackout_triggers) {
                    (Some(f), Some(b)) => format!("{f:.2} (dark: {b})"),
                    (f, _) => opt(f, 2),
                };
                md.push_str(&format!(
                    "| {} | {} | {:.0} % | {} | {} | {} | {} | {:.1} | {:.1} | {:.0} |\n",
                    s.task,
                    name,
                    100.0 * s.success_rate,
                    s.trigger_ratio
                        .map_or_else(|| "-".into(), |r| format!("{:.0} %", 100.0 * r)),
                    opt(s.detection_delay_steps, 1),
                    false_col,
                    opt(s.replans_per_episode, 2),
                    s.jerk_arm,
                    s.jerk_hand,
                    s.us_per_step
                ));
            }
        }
        md.push('\n');
    }
    md
}
