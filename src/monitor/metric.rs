//! Per-step error between what the plan predicted and what the tracker sees.
//! Only points the tracker marks visible count; how many were left out is
//! reported with every value so a trace shows when the comparison thinned out.

use serde::{Deserialize, Serialize};

/// How to compare a predicted step with an observed one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ErrorMetric {
    /// Distance (pixels) between the centroids of the predicted and observed
    /// visible points: the paper's flow-centroid error.
    Centroid,
    /// Mean distance (pixels) between each visible point and its prediction.
    MeanPoint,
    /// `1 - cos(predicted feature, observed feature)`, for any feature.
    Cosine,
    /// Mean distance (pixels) between each visible point's motion over the
    /// last `motion_steps` steps and the motion the plan predicted for it
    /// over the same steps ([`motion_error`]). A plan's slow drift away from
    /// the scene cancels out of a difference of positions; an object moved
    /// by hand does not, for `motion_steps` steps, whatever the drift.
    Motion,
}

impl ErrorMetric {
    pub const ALL: [ErrorMetric; 4] = [Self::Centroid, Self::MeanPoint, Self::Cosine, Self::Motion];

    pub fn name(self) -> &'static str {
        match self {
            Self::Centroid => "centroid",
            Self::MeanPoint => "mean-point",
            Self::Cosine => "cosine",
            Self::Motion => "motion",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == s)
    }

    /// The unit of the metric's values, for axis labels and tables.
    pub fn unit(self) -> &'static str {
        match self {
            Self::Centroid | Self::MeanPoint | Self::Motion => "px",
            Self::Cosine => "1 - cos",
        }
    }

    /// Whether the metric compares points (and so needs a flow decoder).
    pub fn uses_points(self) -> bool {
        !matches!(self, Self::Cosine)
    }
}

/// One step's comparison. `value` is `None` when there was nothing to compare
/// (fewer visible points than required, e.g. a camera blackout).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepError {
    pub value: Option<f64>,
    pub visible: usize,
    pub excluded: usize,
}

/// Both point errors of one step, over the visible points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointErrors {
    /// Centroid distance and mean per-point distance (pixels); `None` below
    /// the required number of visible points.
    pub centroid_px: Option<f64>,
    pub mean_point_px: Option<f64>,
    pub visible: usize,
    pub excluded: usize,
}

/// Compares predicted and observed points over the visible ones.
/// `min_visible` (at least 1) is the fewest visible points that give a value.
pub fn point_errors(
    predicted_px: &[[f32; 2]],
    observed_px: &[[f32; 2]],
    visible: &[bool],
    min_visible: usize,
) -> PointErrors {
    let n = predicted_px.len().min(observed_px.len()).min(visible.len());
    let count = visible[..n].iter().filter(|&&v| v).count();
    let excluded = visible.len() - count;
    if count < min_visible.max(1) {
        return PointErrors {
            centroid_px: None,
            mean_point_px: None,
            visible: count,
            excluded,
        };
    }
    let (mut pc, mut oc) = ([0.0f64; 2], [0.0f64; 2]);
    let mut dist_sum = 0.0;
    for ((p, o), _) in predicted_px[..n]
        .iter()
        .zip(&observed_px[..n])
        .zip(&visible[..n])
        .filter(|(_, v)| **v)
    {
        for k in 0..2 {
            pc[k] += f64::from(p[k]);
            oc[k] += f64::from(o[k]);
        }
        dist_sum += norm2(f64::from(p[0] - o[0]), f64::from(p[1] - o[1]));
    }
    let c = count as f64;
    PointErrors {
        centroid_px: Some(((pc[0] - oc[0]) / c).hypot((pc[1] - oc[1]) / c)),
        mean_point_px: Some(dist_sum / c),
        visible: count,
        excluded,
    }
}

/// Where the points were, and where the plan said they would be, at one step.
#[derive(Debug, Clone, Copy)]
pub struct PointsAt<'a> {
    pub predicted_px: &'a [[f32; 2]],
    pub observed_px: &'a [[f32; 2]],
    pub visible: &'a [bool],
}

/// Mean distance (pixels) between each point's observed motion from `then`
/// to `now` and its predicted motion over the same steps, over the points
/// visible at both; `None` below `min_visible` (at least 1) such points.
pub fn motion_error(now: PointsAt, then: PointsAt, min_visible: usize) -> Option<f64> {
    let n = [
        now.predicted_px.len(),
        now.observed_px.len(),
        now.visible.len(),
        then.predicted_px.len(),
        then.observed_px.len(),
        then.visible.len(),
    ]
    .into_iter()
    .min()
    .unwrap_or(0);
    let (mut sum, mut count) = (0.0f64, 0usize);
    for k in (0..n).filter(|&k| now.visible[k] && then.visible[k]) {
        let axis = |i: usize| {
            f64::from(now.observed_px[k][i] - then.observed_px[k][i])
                - f64::from(now.predicted_px[k][i] - then.predicted_px[k][i])
        };
        sum += norm2(axis(0), axis(1));
        count += 1;
    }
    (count >= min_visible.max(1)).then(|| sum / count as f64)
}

/// The length of `(x, y)`. Pixel offsets are far from overflow, so the plain
/// square root serves, at a fraction of `f64::hypot`'s cost on 256 points a
/// step.
fn norm2(x: f64, y: f64) -> f64 {
    (x * x + y * y).sqrt()
}

/// `1 - cos(a, b)`; 1 when either vector is zero.
pub fn cosine_error(predicted: &[f32], observed: &[f32]) -> f64 {
    let (mut dot, mut na, mut nb) = (0.0f64, 0.0f64, 0.0f64);
    for (&x, &y) in predicted.iter().zip(observed) {
        let (x, y) = (f64::from(x), f64::from(y));
        dot += x * y;
        na += x * x;
        nb += y * y;
    }
    if na == 0.0 || nb == 0.0 {
        1.0
    } else {
        1.0 - dot / (na.sqrt() * nb.sqrt())
    }
}
