//! The simulated point tracker: like segmentation plus a point tracker, it
//! samples points on the object in the first frame and reports where they are
//! in every later frame, with pixel noise, marking points under the hand (or
//! outside the image) as not visible.

use super::camera::project;
use super::world::{ObjectShape, World};
use crate::recording::CameraSpec;
use crate::rng::Rng;

/// Samples `n` points uniformly on the object's top face, in its local frame,
/// in grid order ([`crate::features::flow::grid_order`]), fixed in the
/// object's frame so the order moves with the object.
pub fn sample_object_points(shape: ObjectShape, n: usize, rng: &mut Rng) -> Vec<[f64; 2]> {
    let points: Vec<[f64; 2]> = (0..n)
        .map(|_| match shape {
            ObjectShape::Disc { radius_m } => {
                let r = radius_m * 0.95 * rng.unit().sqrt();
                let a = rng.uniform(0.0, std::f64::consts::TAU);
                [r * a.cos(), r * a.sin()]
            }
            ObjectShape::Bar {
                half_len_m,
                half_width_m,
            }
            | ObjectShape::Door {
                half_len_m,
                half_width_m,
            } => [
                rng.uniform(-half_len_m, half_len_m) * 0.97,
                rng.uniform(-half_width_m, half_width_m) * 0.9,
            ],
        })
        .collect();
    let order = crate::features::flow::grid_order(&points);
    order.into_iter().map(|k| points[k]).collect()
}

/// Tracks a fixed set of object points through an episode.
#[derive(Debug, Clone)]
pub struct Tracker {
    local_points: Vec<[f64; 2]>,
    noise_px: f64,
    rng: Rng,
    last_px: Vec<[f32; 2]>,
}

impl Tracker {
    pub fn new(shape: ObjectShape, n_points: usize, noise_px: f64, mut rng: Rng) -> Self {
        let local_points = sample_object_points(shape, n_points, &mut rng);
        Self {
            local_points,
            noise_px,
            rng,
            last_px: vec![[0.0, 0.0]; n_points],
        }
    }

    /// Observes the points now. During a blackout the tracker reports nothing:
    /// every point is not visible and keeps its last reported position.
    pub fn observe(
        &mut self,
        world: &World,
        cam: &CameraSpec,
        blackout: bool,
    ) -> (Vec<[f32; 2]>, Vec<bool>) {
        let n = self.local_points.len();
        if blackout {
            return (self.last_px.clone(), vec![false; n]);
        }
        let pose = world.object_pose();
        let hand = world.hand_parts();
        let mut pts = Vec::with_capacity(n);
        let mut vis = Vec::with_capacity(n);
        for &lp in &self.local_points {
            let pw = pose.apply(lp);
            let px = project(cam, pw);
            let u = px[0] + self.noise_px * self.rng.normal();
            let v = px[1] + self.noise_px * self.rng.normal();
            let inside =
                u >= 0.0 && v >= 0.0 && u < f64::from(cam.width_px) && v < f64::from(cam.height_px);
            let covered = hand.iter().any(|h| h.covers(pw));
            pts.push([u as f32, v as f32]);
            vis.push(inside && !covered);
        }
        self.last_px.clone_from(&pts);
        (pts, vis)
    }
}
