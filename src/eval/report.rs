//! Closed-loop results as a Markdown report (one table per scenario, like the
//! paper's reactivity table), a CSV with every policy variant and one with
//! every episode. Reactive variants collapse into their best row plus the
//! spread over all of them.

use super::closed_loop::{EpisodeRun, PolicyScore};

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

/// The header of `episodes.csv`: one row per closed-loop episode, to find
/// the scenes a policy fails in and how (`end_goal_error`: how far the object
/// ended from the success condition, in `goal_error_unit`; `triggers` and
/// `first_trigger_step` count every trigger of the monitor, before or after
/// an event).
pub const EPISODES_CSV_HEADER: &str = "task,scenario,policy,episode,success,end_goal_error,\
goal_error_unit,event_step,triggers,first_trigger_step,replans,jerk_arm,jerk_hand\n";

/// `episodes.csv` rows of one policy's runs of a task and scenario.
pub fn episodes_csv_rows(
    task: &str,
    scenario: &str,
    policy: &str,
    goal_error_unit: &str,
    runs: &[EpisodeRun],
) -> String {
    let mut out = String::new();
    for r in runs {
        let triggers = r.trace.as_ref().map(|t| t.trigger_steps());
        out.push_str(&format!(
            "{task},{scenario},{policy},{},{},{},{goal_error_unit},{},{},{},{},{},{}\n",
            r.index,
            u8::from(r.success),
            opt(r.end_goal_error, 5),
            r.event_step.map_or("-".into(), |s| s.to_string()),
            triggers
                .as_ref()
                .map_or("-".into(), |t| t.len().to_string()),
            triggers
                .as_ref()
                .and_then(|t| t.first())
                .map_or("-".into(), |s| s.to_string()),
            r.trace
                .as_ref()
                .map_or("-".into(), |t| t.replans.len().to_string()),
            r.jerk_arm,
            r.jerk_hand,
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
        // The spread only when there is more than one variant.
        let spread = (reactive.len() > 1).then_some((lo, hi, reactive.len()));
        out.push((best, spread));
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

/// The open-loop report (`kubm eval-open-loop`) as text: the table printed
/// to the terminal and the files written beside it.
pub struct OpenLoopText {
    /// The terminal table: per episode, then the curves, spectrum and jerk split.
    pub table: String,
    pub episodes_csv: String,
    /// Per joint: RMSE and mean error over every step.
    pub joints_csv: String,
    pub curves_csv: String,
    pub eigenvalues_csv: String,
}

/// Formats an open-loop report.
pub fn open_loop_text(report: &super::open_loop::OpenLoopReport) -> OpenLoopText {
    use super::open_loop::PERCENTILES;
    use std::fmt::Write;
    let mut table = String::new();
    let _ = writeln!(
        table,
        "{:>4} {:>5} {:>11} {:>13} {:>13} {:>13} {:>13} {:>10} {:>10}",
        "ep",
        "steps",
        "action_rmse",
        "jerk_arm_plan",
        "jerk_arm_demo",
        "jerk_hand_plan",
        "jerk_hand_demo",
        "pts_px@50",
        "pts_px@100"
    );
    let mut episodes_csv = String::from(
        "episode,steps,action_rmse,plan_jerk_arm,demo_jerk_arm,plan_jerk_hand,demo_jerk_hand\n",
    );
    for e in &report.episodes {
        let pt = |i: usize| {
            e.point_rmse_px
                .get(i)
                .map_or("-".to_string(), |v| format!("{v:.2}"))
        };
        let _ = writeln!(
            table,
            "{:>4} {:>5} {:>11.4} {:>13.1} {:>13.1} {:>13.1} {:>13.1} {:>10} {:>10}",
            e.index,
            e.steps,
            e.action_rmse,
            e.plan_jerk_arm,
            e.demo_jerk_arm,
            e.plan_jerk_hand,
            e.demo_jerk_hand,
            pt(5),
            pt(10)
        );
        let _ = writeln!(
            episodes_csv,
            "{},{},{},{},{},{},{}",
            e.index,
            e.steps,
            e.action_rmse,
            e.plan_jerk_arm,
            e.demo_jerk_arm,
            e.plan_jerk_hand,
            e.demo_jerk_hand
        );
    }
    let _ = writeln!(
        table,
        "mean action RMSE: {:.4} over {} episodes",
        report.mean_action_rmse,
        report.episodes.len()
    );
    let mut joints_csv = String::from("joint,rmse,mean_error\n");
    let _ = writeln!(table, "{:>16} {:>10} {:>11}", "joint", "rmse", "mean_error");
    for ((j, r), m) in report
        .joint_names
        .iter()
        .zip(&report.joint_rmse)
        .zip(&report.joint_mean_error)
    {
        let _ = writeln!(table, "{j:>16} {r:>10.4} {m:>+11.4}");
        let _ = writeln!(joints_csv, "{j},{r},{m}");
    }
    let mut curves_csv = String::from("percentile,point_rmse_px,feature_cosine\n");
    let _ = writeln!(
        table,
        "{:>10} {:>14} {:>14}",
        "percentile", "point_rmse_px", "feature_cos"
    );
    for (i, p) in PERCENTILES.iter().enumerate() {
        let r = report.mean_point_rmse_px.get(i).copied();
        let c = report.mean_feature_cosine.get(i).copied();
        let f = |v: Option<f64>, d: usize| v.map_or("-".to_string(), |v| format!("{v:.d$}"));
        let _ = writeln!(table, "{:>9}% {:>14} {:>14}", p, f(r, 2), f(c, 4));
        let _ = writeln!(
            curves_csv,
            "{p},{},{}",
            r.map(|v| v.to_string()).unwrap_or_default(),
            c.map(|v| v.to_string()).unwrap_or_default()
        );
    }
    let top: Vec<String> = report
        .eigenvalues
        .iter()
        .take(6)
        .map(|(re, im)| format!("{re:.4}{im:+.4}i"))
        .collect();
    let _ = writeln!(
        table,
        "spectral radius {:.5}; largest eigenvalues {}",
        report.spectral_radius,
        top.join(", ")
    );
    if let Some(m) = report.spectral_form_mismatch {
        let used = if m <= f64::from(crate::plan::SPECTRAL_TOLERANCE) {
            "the monitor replans in it"
        } else {
            "above the tolerance: the monitor replans by rollout"
        };
        let _ = writeln!(
            table,
            "spectral form: plans in K's eigenbasis differ from the rollout by {m:.2e} of the largest value over {} steps ({used})",
            crate::plan::SPECTRAL_CHECK_STEPS
        );
    }
    let _ = writeln!(
        table,
        "jerk split: arm/base joints {:?}, the rest hand",
        report.arm_joints
    );
    let mut eigenvalues_csv = String::from("re,im,modulus\n");
    for (re, im) in &report.eigenvalues {
        let _ = writeln!(eigenvalues_csv, "{re},{im},{}", re.hypot(*im));
    }
    OpenLoopText {
        table,
        episodes_csv,
        joints_csv,
        curves_csv,
        eigenvalues_csv,
    }
}

/// A plan as CSV: per step the planned commands and, where the episode has
/// them, the demonstrated ones; with the RMSE of plan vs demonstration and
/// the number of steps compared.
pub fn plan_csv(
    plan: &crate::plan::Plan,
    joint_names: &[String],
    episode: &crate::recording::Episode,
    horizon: usize,
) -> (String, Option<(f64, usize)>) {
    use std::fmt::Write;
    let mut csv = String::from("step");
    for j in joint_names {
        let _ = write!(csv, ",plan_{j}");
    }
    for j in joint_names {
        let _ = write!(csv, ",demo_{j}");
    }
    csv.push('\n');
    let mut sq = 0.0;
    let mut count = 0usize;
    for t in 0..horizon {
        let _ = write!(csv, "{}", t + 1);
        for v in plan.action(t) {
            let _ = write!(csv, ",{v}");
        }
        // Plan step t + 1 is the demo's command a_t (the model starts from a_{-1} = q_0).
        if t < episode.len() {
            for (p, d) in plan.action(t).iter().zip(episode.a.row(t)) {
                let _ = write!(csv, ",{d}");
                sq += (f64::from(*p) - d).powi(2);
                count += 1;
            }
        }
        csv.push('\n');
    }
    let rmse = (count > 0).then(|| ((sq / count as f64).sqrt(), count / joint_names.len().max(1)));
    (csv, rmse)
}

/// Predicted object points as CSV: step, point, x_px, y_px.
pub fn points_csv(points: &[Vec<[f32; 2]>]) -> String {
    use std::fmt::Write;
    let mut csv = String::from("step,point,x_px,y_px\n");
    for (t, pts) in points.iter().enumerate() {
        for (k, p) in pts.iter().enumerate() {
            let _ = writeln!(csv, "{},{k},{},{}", t + 1, p[0], p[1]);
        }
    }
    csv
}
