//! Checks that a `ros2msg` schema found in a file has the field layout our
//! decoders expect, so a same-named type with another definition (an old or
//! custom variant) is refused by name instead of being misread.

use std::collections::BTreeMap;

/// Field list `(type, name)` of each message defined in a `ros2msg` text, keyed by
/// short type name (`JointState`, `Header`, ...). The first section is keyed `""`.
fn parse(text: &str) -> BTreeMap<String, Vec<(String, String)>> {
    let mut out = BTreeMap::new();
    let mut current = String::new();
    let mut fields = Vec::new();
    for raw in text.lines() {
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.starts_with("==") && line.chars().all(|c| c == '=') {
            out.insert(std::mem::take(&mut current), std::mem::take(&mut fields));
            continue;
        }
        if let Some(name) = line.strip_prefix("MSG:") {
            current = short_type(name.trim());
            continue;
        }
        let mut parts = line.split_whitespace();
        let (Some(ty), Some(name)) = (parts.next(), parts.next()) else {
            continue;
        };
        if name.contains('=') || parts.next().is_some_and(|p| p.starts_with('=')) {
            continue; // a constant
        }
        fields.push((short_type(ty), name.to_string()));
    }
    out.insert(current, fields);
    out
}

/// `sensor_msgs/msg/JointState` -> `JointState`, `float64[]` stays as is.
fn short_type(ty: &str) -> String {
    match ty.rsplit_once('/') {
        Some((_, last)) => last.to_string(),
        None => ty.to_string(),
    }
}

fn base_type(ty: &str) -> &str {
    ty.split('[').next().unwrap_or(ty)
}

/// Compares the layout of `found` with `expected`: the main message's fields, and
/// those of every nested type that `found` defines. Returns what differs.
pub fn check_layout(found: &str, expected: &str) -> Result<(), String> {
    if found.trim().is_empty() {
        return Ok(());
    }
    let f = parse(found);
    let e = parse(expected);
    let mut todo = vec![String::new()];
    let mut seen = Vec::new();
    while let Some(name) = todo.pop() {
        if seen.contains(&name) {
            continue;
        }
        seen.push(name.clone());
        let (Some(ef), Some(ff)) = (e.get(&name), f.get(&name)) else {
            continue;
        };
        if ef != ff {
            let show = |v: &[(String, String)]| {
                v.iter()
                    .map(|(t, n)| format!("{t} {n}"))
                    .collect::<Vec<_>>()
                    .join("; ")
            };
            let what = if name.is_empty() {
                "the message".to_string()
            } else {
                format!("nested type {name}")
            };
            return Err(format!(
                "{what} has fields [{}], expected [{}]",
                show(ff),
                show(ef)
            ));
        }
        for (ty, _) in ef {
            let b = base_type(ty);
            if e.contains_key(b) {
                todo.push(b.to_string());
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recording::msgs::{JointState, RosMessage};

    #[test]
    fn our_schema_matches_itself_and_comments_do_not_matter() {
        let ours = JointState::schema_text();
        assert!(check_layout(&ours, &ours).is_ok());
        let commented = ours.replace(
            "string[] name\n",
            "# names\nstring[] name  # one per joint\n",
        );
        assert!(check_layout(&commented, &ours).is_ok());
    }

    #[test]
    fn a_changed_field_is_named() {
        let ours = JointState::schema_text();
        let other = ours.replace("float64[] effort", "float32[] effort");
        let e = check_layout(&other, &ours).unwrap_err();
        assert!(
            e.contains("float32[] effort") && e.contains("float64[] effort"),
            "{e}"
        );
        let ros1_header = ours.replace(
            "builtin_interfaces/Time stamp",
            "uint32 seq\nbuiltin_interfaces/Time stamp",
        );
        let e = check_layout(&ros1_header, &ours).unwrap_err();
        assert!(e.contains("nested type Header"), "{e}");
    }
}
