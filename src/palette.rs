//! The colours every view of a run uses, so a point is the same colour in the
//! viewer, in burned-in frames and video, in Rerun and in MCAP annotations.
//! sRGB, 8 bits per channel.

/// An sRGB colour.
pub type Rgb = [u8; 3];

/// Tracked points that are visible.
pub const TRACKED: Rgb = [60, 200, 90];
/// Tracked points that are hidden.
pub const HIDDEN: Rgb = [150, 150, 150];
/// Points of the first plan.
pub const PREDICTED: Rgb = [255, 150, 30];
/// Residuals from the monitored plan's points to the tracked ones.
pub const RESIDUAL: Rgb = [230, 60, 60];
/// Points of a plan made by a replan.
pub const REPLANNED: Rgb = [220, 70, 220];
/// Perturbations and other episode events.
pub const EVENT: Rgb = [150, 80, 200];
/// Side B when two models or thresholds are compared.
pub const COMPARE: Rgb = [60, 200, 230];
/// The replan threshold line.
pub const THRESHOLD: Rgb = PREDICTED;
/// The simulator's goal marker (kept apart from the residual red).
pub const GOAL: Rgb = [40, 100, 220];
/// The monitor error curve.
pub const ERROR: Rgb = [90, 140, 255];

/// A colour as unit floats with opacity `alpha` (0..=1), as Foxglove's
/// `Color` message carries it.
pub fn unit(c: Rgb, alpha: f64) -> [f64; 4] {
    [
        f64::from(c[0]) / 255.0,
        f64::from(c[1]) / 255.0,
        f64::from(c[2]) / 255.0,
        alpha,
    ]
}
