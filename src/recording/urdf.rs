//! Joint limits from a URDF: bags carry joint names and positions but not the
//! limits the safety checks and the viewer need; the robot's URDF has them
//! (`<joint name=..><limit lower=.. upper=../></joint>`).

use std::collections::BTreeMap;
use std::path::Path;

use xml::reader::{EventReader, XmlEvent};

use super::RecordingError;

/// Largest URDF read (URDFs with meshes inline are still far below this).
const MAX_URDF_BYTES: u64 = 16 << 20;

/// `name -> [lower, upper]` of every revolute or prismatic joint with a
/// `<limit>`; continuous, fixed and other joints have none.
pub fn joint_limits(path: &Path) -> Result<BTreeMap<String, [f64; 2]>, RecordingError> {
    let bad = |reason: String| RecordingError::Config {
        path: path.to_path_buf(),
        reason,
    };
    let file = std::fs::File::open(path).map_err(|cause| RecordingError::Io {
        path: path.to_path_buf(),
        cause,
    })?;
    let size = file.metadata().map(|m| m.len()).unwrap_or(0);
    if size > MAX_URDF_BYTES {
        return Err(bad(format!(
            "a URDF of {size} bytes; at most {MAX_URDF_BYTES} are read"
        )));
    }
    let mut limits = BTreeMap::new();
    // The joint being read: its name and whether its type has limits.
    let mut joint: Option<(String, bool)> = None;
    let mut depth_in_joint = 0usize;
    for event in EventReader::new(std::io::BufReader::new(file)) {
        let event = event.map_err(|e| bad(format!("not a readable URDF (XML): {e}")))?;
        match event {
            XmlEvent::StartElement {
                name, attributes, ..
            } => {
                let attr = |key: &str| {
                    attributes
                        .iter()
                        .find(|a| a.name.local_name == key)
                        .map(|a| a.value.clone())
                };
                if joint.is_some() {
                    depth_in_joint += 1;
                }
                match name.local_name.as_str() {
                    "joint" if joint.is_none() => {
                        let jname =
                            attr("name").ok_or_else(|| bad("a <joint> without a name".into()))?;
                        let kind = attr("type").unwrap_or_default();
                        joint = Some((jname, matches!(kind.as_str(), "revolute" | "prismatic")));
                        depth_in_joint = 0;
                    }
                    "limit" if depth_in_joint == 1 => {
                        if let Some((jname, true)) = &joint {
                            let num = |key: &str| -> Result<f64, RecordingError> {
                                match attr(key) {
                                    None => Ok(0.0), // URDF's default
                                    Some(v) => v
                                        .trim()
                                        .parse::<f64>()
                                        .ok()
                                        .filter(|x| x.is_finite())
                                        .ok_or_else(|| {
                                            bad(format!(
                                                "joint `{jname}`: <limit {key}=\"{v}\">: expected a finite number"
                                            ))
                                        }),
                                }
                            };
                            let (lo, hi) = (num("lower")?, num("upper")?);
                            if lo > hi {
                                return Err(bad(format!(
                                    "joint `{jname}`: <limit lower=\"{lo}\" upper=\"{hi}\">: expected lower <= upper"
                                )));
                            }
                            limits.insert(jname.clone(), [lo, hi]);
                        }
                    }
                    _ => {}
                }
            }
            XmlEvent::EndElement { name } if joint.is_some() => {
                if depth_in_joint == 0 && name.local_name == "joint" {
                    joint = None;
                } else {
                    depth_in_joint = depth_in_joint.saturating_sub(1);
                }
            }
            _ => {}
        }
    }
    Ok(limits)
}
