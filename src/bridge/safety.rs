//! The safety rules every plan passes before it reaches a robot, the same on
//! the sending side and at the bridge: finite values, position limits,
//! velocity, acceleration and jerk limits along the plan (finite differences
//! over `dt`), the largest step from the measured state to the first point,
//! plan expiry and stale robot state. A violation either refuses the plan or,
//! where the rule allows it, clamps it; every clamp is reported with the
//! step, joint, rule and values, never applied silently.

use serde::{Deserialize, Serialize};

/// Limits of one joint, as the bridge describes its robot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointLimits {
    pub name: String,
    pub position_min: f64,
    pub position_max: f64,
    /// Largest speed (unit/s); `f64::INFINITY` for none.
    pub velocity_max: f64,
    pub acceleration_max: f64,
    pub jerk_max: f64,
}

/// Checks a robot's limits before anything is planned or executed against
/// them: at least one joint, names unique, finite position limits with
/// `min < max`, and velocity, acceleration and jerk limits above 0 (infinite
/// means none). A NaN limit would pass every comparison, so it is refused.
pub fn check_limits(limits: &[JointLimits]) -> Result<(), String> {
    if limits.is_empty() {
        return Err("the robot has no joints".into());
    }
    for (i, l) in limits.iter().enumerate() {
        if limits[..i].iter().any(|o| o.name == l.name) {
            return Err(format!("joint `{}` is named twice", l.name));
        }
        if !(l.position_min.is_finite()
            && l.position_max.is_finite()
            && l.position_min < l.position_max)
        {
            return Err(format!(
                "joint `{}`: position limits [{}, {}]: expected finite numbers, min < max",
                l.name, l.position_min, l.position_max
            ));
        }
        for (what, v) in [
            ("velocity_max", l.velocity_max),
            ("acceleration_max", l.acceleration_max),
            ("jerk_max", l.jerk_max),
        ] {
            let positive = v > 0.0;
            if !positive {
                return Err(format!(
                    "joint `{}`: {what} {v}: expected a number above 0 (inf for none)",
                    l.name
                ));
            }
        }
    }
    Ok(())
}

/// What to do with a plan that breaks a limit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ViolationPolicy {
    /// Refuse the whole plan.
    Refuse,
    /// Clamp positions into their limits and rate-limit the motion so speed
    /// and acceleration hold; refuse what clamping cannot fix (non-finite
    /// values, jerk, expiry, stale state, too large a first step).
    Clamp,
}

/// The rules' settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SafetyConfig {
    pub policy: ViolationPolicy,
    /// Largest distance of the plan's first point from the measured joints,
    /// per joint (on by default; `None` turns it off).
    pub max_step_from_measured: Option<f64>,
    /// Oldest measured state a plan may start from, seconds.
    pub max_state_age_secs: f64,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        Self {
            policy: ViolationPolicy::Refuse,
            max_step_from_measured: Some(0.2),
            max_state_age_secs: 0.2,
        }
    }
}

/// Which rule a refusal or clamp comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Rule {
    Shape,
    Finite,
    Position,
    Velocity,
    Acceleration,
    Jerk,
    FirstStep,
    Expired,
    StaleState,
}

impl Rule {
    pub fn name(self) -> &'static str {
        match self {
            Rule::Shape => "shape",
            Rule::Finite => "finite",
            Rule::Position => "position",
            Rule::Velocity => "velocity",
            Rule::Acceleration => "acceleration",
            Rule::Jerk => "jerk",
            Rule::FirstStep => "first_step",
            Rule::Expired => "expired",
            Rule::StaleState => "stale_state",
        }
    }
}

/// A value changed to keep a limit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Clamp {
    pub step: usize,
    pub joint: String,
    pub rule: Rule,
    pub requested: f64,
    pub applied: f64,
}

/// Why a plan was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("plan refused ({}): {reason}", rule.name())]
pub struct Refusal {
    pub rule: Rule,
    pub reason: String,
}

/// A plan to check: `positions` is `steps x joints`, row-major.
#[derive(Debug, Clone, Copy)]
pub struct PlanInput<'a> {
    pub positions: &'a [f64],
    pub dt_secs: f64,
    /// The plan must not start after this time (bridge clock, ns).
    pub valid_until_ns: Option<i64>,
    pub now_ns: i64,
    /// Measured joints and how old they are, seconds.
    pub measured: Option<(&'a [f64], f64)>,
}

/// The plan as it may be executed, with what was clamped.
#[derive(Debug, Clone, PartialEq)]
pub struct Checked {
    pub positions: Vec<f64>,
    pub clamps: Vec<Clamp>,
}

fn refuse(rule: Rule, reason: String) -> Refusal {
    Refusal { rule, reason }
}

/// Checks a plan against the limits; returns it (clamped where the policy
/// allows) or the first rule it breaks.
pub fn check_plan(
    limits: &[JointLimits],
    cfg: &SafetyConfig,
    plan: &PlanInput<'_>,
) -> Result<Checked, Refusal> {
    check_input(limits, cfg, plan)?;
    let j = limits.len();
    let steps = plan.positions.len() / j;
    let mut p = plan.positions.to_vec();
    let mut clamps = Vec::new();
    let clamp_mode = cfg.policy == ViolationPolicy::Clamp;
    clamp_positions(limits, &mut p, steps, clamp_mode, &mut clamps)?;
    limit_motion(limits, &mut p, steps, plan.dt_secs, clamp_mode, &mut clamps)?;
    check_jerk(limits, &p, steps, plan.dt_secs)?;
    Ok(Checked {
        positions: p,
        clamps,
    })
}

/// Shape, finite values, expiry, and the measured state: fresh, and close
/// to the plan's first point.
fn check_input(
    limits: &[JointLimits],
    cfg: &SafetyConfig,
    plan: &PlanInput<'_>,
) -> Result<(), Refusal> {
    let j = limits.len();
    if j == 0 || plan.positions.is_empty() || !plan.positions.len().is_multiple_of(j) {
        return Err(refuse(
            Rule::Shape,
            format!(
                "{} positions do not form rows of {j} joints",
                plan.positions.len()
            ),
        ));
    }
    if !(plan.dt_secs.is_finite() && plan.dt_secs > 0.0) {
        return Err(refuse(
            Rule::Shape,
            format!("dt {} s: expected a positive number", plan.dt_secs),
        ));
    }
    if let Some((i, v)) = plan
        .positions
        .iter()
        .enumerate()
        .find(|(_, v)| !v.is_finite())
    {
        return Err(refuse(
            Rule::Finite,
            format!("step {} joint {}: {v}", i / j, limits[i % j].name),
        ));
    }
    if let Some(until) = plan.valid_until_ns
        && plan.now_ns > until
    {
        return Err(refuse(
            Rule::Expired,
            format!(
                "valid until {until} ns, now {} ns ({:.3} s late)",
                plan.now_ns,
                (plan.now_ns - until) as f64 * 1e-9
            ),
        ));
    }
    if let Some((q, age)) = plan.measured {
        if q.len() != j {
            return Err(refuse(
                Rule::Shape,
                format!("measured state has {} joints, the robot {j}", q.len()),
            ));
        }
        if !(age.is_finite() && age <= cfg.max_state_age_secs) {
            return Err(refuse(
                Rule::StaleState,
                format!(
                    "measured state is {age:.3} s old (at most {:.3} s)",
                    cfg.max_state_age_secs
                ),
            ));
        }
        if let Some(max) = cfg.max_step_from_measured {
            for (k, l) in limits.iter().enumerate() {
                let d = (plan.positions[k] - q[k]).abs();
                if d > max {
                    return Err(refuse(
                        Rule::FirstStep,
                        format!(
                            "joint {}: first point {:.4} is {d:.4} from the measured {:.4} (at most {max})",
                            l.name, plan.positions[k], q[k]
                        ),
                    ));
                }
            }
        }
    } else if cfg.max_step_from_measured.is_some() {
        return Err(refuse(
            Rule::StaleState,
            "no measured state to check the first point against".into(),
        ));
    }
    Ok(())
}

/// Positions within the limits (clamped, or refused).
fn clamp_positions(
    limits: &[JointLimits],
    p: &mut [f64],
    steps: usize,
    clamp_mode: bool,
    clamps: &mut Vec<Clamp>,
) -> Result<(), Refusal> {
    let j = limits.len();
    for t in 0..steps {
        for (k, l) in limits.iter().enumerate() {
            let v = p[t * j + k];
            if v < l.position_min || v > l.position_max {
                if !clamp_mode {
                    return Err(refuse(
                        Rule::Position,
                        format!(
                            "step {t} joint {}: {v:.4} outside [{}, {}]",
                            l.name, l.position_min, l.position_max
                        ),
                    ));
                }
                let c = v.clamp(l.position_min, l.position_max);
                clamps.push(Clamp {
                    step: t,
                    joint: l.name.clone(),
                    rule: Rule::Position,
                    requested: v,
                    applied: c,
                });
                p[t * j + k] = c;
            }
        }
    }
    Ok(())
}

/// Velocity and acceleration, joint by joint along the plan. With the clamp
/// policy the motion is rate-limited: each step's velocity is held within
/// the speed limit and within the acceleration limit of the last.
fn limit_motion(
    limits: &[JointLimits],
    p: &mut [f64],
    steps: usize,
    dt: f64,
    clamp_mode: bool,
    clamps: &mut Vec<Clamp>,
) -> Result<(), Refusal> {
    let j = limits.len();
    for (k, l) in limits.iter().enumerate() {
        let mut v_prev: Option<f64> = None;
        for t in 1..steps {
            let (a, b) = (p[(t - 1) * j + k], p[t * j + k]);
            let mut v = (b - a) / dt;
            let mut rule = None;
            if v.abs() > l.velocity_max * (1.0 + 1e-9) {
                rule = Some(Rule::Velocity);
            } else if let Some(vp) = v_prev
                && ((v - vp) / dt).abs() > l.acceleration_max * (1.0 + 1e-9)
            {
                rule = Some(Rule::Acceleration);
            }
            if let Some(rule) = rule {
                if !clamp_mode {
                    let what = match rule {
                        Rule::Velocity => format!("speed {:.4} > {}", v.abs(), l.velocity_max),
                        _ => format!(
                            "acceleration {:.4} > {}",
                            ((v - v_prev.unwrap_or(v)) / dt).abs(),
                            l.acceleration_max
                        ),
                    };
                    return Err(refuse(rule, format!("step {t} joint {}: {what}", l.name)));
                }
                let (lo, hi) = match v_prev {
                    Some(vp) => (
                        (vp - l.acceleration_max * dt).max(-l.velocity_max),
                        (vp + l.acceleration_max * dt).min(l.velocity_max),
                    ),
                    None => (-l.velocity_max, l.velocity_max),
                };
                v = v.clamp(lo.min(hi), hi.max(lo));
                let applied = (a + v * dt).clamp(l.position_min, l.position_max);
                clamps.push(Clamp {
                    step: t,
                    joint: l.name.clone(),
                    rule,
                    requested: b,
                    applied,
                });
                p[t * j + k] = applied;
                v = (applied - a) / dt;
            }
            v_prev = Some(v);
        }
    }
    Ok(())
}

/// Jerk: checked on the (possibly clamped) plan; never clamped.
fn check_jerk(limits: &[JointLimits], p: &[f64], steps: usize, dt: f64) -> Result<(), Refusal> {
    let j = limits.len();
    for (k, l) in limits.iter().enumerate() {
        for t in 3..steps {
            let x = |s: usize| p[s * j + k];
            let jerk = (x(t) - 3.0 * x(t - 1) + 3.0 * x(t - 2) - x(t - 3)) / (dt * dt * dt);
            if jerk.abs() > l.jerk_max * (1.0 + 1e-9) {
                return Err(refuse(
                    Rule::Jerk,
                    format!(
                        "step {t} joint {}: jerk {:.4} > {}",
                        l.name,
                        jerk.abs(),
                        l.jerk_max
                    ),
                ));
            }
        }
    }
    Ok(())
}
