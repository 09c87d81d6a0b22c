//! The physics of the built-in tasks: a planar hand on a moving base, seen from
//! above, pushing and grasping objects on a table, simulated with rapier2d.
//!
//! World frame: metres, x right, y forward (up in the camera image), angles
//! counter-clockwise. Gravity is off (it points into the table); table friction
//! is modelled as linear and angular damping on the objects.

use rapier2d::prelude::*;

/// Joint order of the hand: base x, base y, base yaw, then two fingers of three
/// joints each, proximal to distal. Finger angles are positive when flexing
/// towards the palm's centre line.
pub const JOINT_NAMES: [&str; 9] = [
    "base_x", "base_y", "base_yaw", "left_j1", "left_j2", "left_j3", "right_j1", "right_j2",
    "right_j3",
];
/// Position limits, in the order of [`JOINT_NAMES`] (metres and radians).
pub const JOINT_LIMITS: [(f64, f64); 9] = [
    (-0.25, 0.25),
    (-0.25, 0.25),
    (-3.1, 3.1),
    (-0.8, 1.4),
    (0.0, 1.6),
    (0.0, 1.6),
    (-0.8, 1.4),
    (0.0, 1.6),
    (0.0, 1.6),
];
pub const D_Q: usize = 9;

/// Palm half extents (local x across, local y forward), metres.
pub const PALM_HALF: [f64; 2] = [0.035, 0.014];
/// Finger bases on the palm's front edge, local x.
pub const FINGER_X: [f64; 2] = [-0.026, 0.026];
/// Finger link lengths, proximal to distal.
pub const LINK_LEN: [f64; 3] = [0.032, 0.028, 0.024];
pub const LINK_RADIUS: f64 = 0.0065;

/// Physics steps per control step.
pub const SUBSTEPS: usize = 10;

/// What sits on the table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ObjectShape {
    /// A puck of this radius.
    Disc { radius_m: f64 },
    /// A bar (the "pen") of these half extents, long along its local x.
    Bar { half_len_m: f64, half_width_m: f64 },
    /// A door panel hinged at its local -x end, long along its local x.
    Door { half_len_m: f64, half_width_m: f64 },
}

/// A planar pose.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pose2 {
    pub x_m: f64,
    pub y_m: f64,
    pub theta_rad: f64,
}

impl Pose2 {
    pub fn new(x_m: f64, y_m: f64, theta_rad: f64) -> Self {
        Self {
            x_m,
            y_m,
            theta_rad,
        }
    }
    /// Maps a point from this pose's local frame into the world.
    pub fn apply(&self, p: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.theta_rad.sin_cos();
        [
            self.x_m + c * p[0] - s * p[1],
            self.y_m + s * p[0] + c * p[1],
        ]
    }
    /// Maps a world point into this pose's local frame.
    pub fn inverse_apply(&self, p: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.theta_rad.sin_cos();
        let d = [p[0] - self.x_m, p[1] - self.y_m];
        [c * d[0] + s * d[1], -s * d[0] + c * d[1]]
    }
}

/// One rigid part of the hand, for drawing and occlusion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HandPart {
    /// The palm: a box with these half extents at this pose.
    Palm { pose: Pose2, half: [f64; 2] },
    /// A finger link: a capsule between two world points.
    Link {
        a: [f64; 2],
        b: [f64; 2],
        radius_m: f64,
    },
}

/// How far the hand's visible body reaches past its contact shape, metres. The
/// contact shapes are the cross-section at the object's height; seen from above,
/// fingers and palm are wider (finger pads curl over the object's top), so they
/// hide points this close to them. The camera draws the hand this wide too.
pub const VISUAL_MARGIN_M: f64 = 0.006;

impl HandPart {
    /// True if the world point lies under this part's visible body (seen from above).
    pub fn covers(&self, p: [f64; 2]) -> bool {
        match *self {
            HandPart::Palm { pose, half } => {
                let l = pose.inverse_apply(p);
                l[0].abs() <= half[0] + VISUAL_MARGIN_M && l[1].abs() <= half[1] + VISUAL_MARGIN_M
            }
            HandPart::Link { a, b, radius_m } => {
                segment_distance(p, a, b) <= radius_m + VISUAL_MARGIN_M
            }
        }
    }
}

fn segment_distance(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let ab = [b[0] - a[0], b[1] - a[1]];
    let ap = [p[0] - a[0], p[1] - a[1]];
    let len2 = ab[0] * ab[0] + ab[1] * ab[1];
    let t = if len2 > 0.0 {
        ((ap[0] * ab[0] + ap[1] * ab[1]) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let d = [ap[0] - t * ab[0], ap[1] - t * ab[1]];
    (d[0] * d[0] + d[1] * d[1]).sqrt()
}

/// Wraps an angle to (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    let t = a.rem_euclid(std::f64::consts::TAU);
    if t > std::f64::consts::PI {
        t - std::f64::consts::TAU
    } else {
        t
    }
}

const HAND_GROUP: Group = Group::GROUP_1;
const OBJECT_GROUP: Group = Group::GROUP_2;

fn hand_groups() -> InteractionGroups {
    InteractionGroups::new(HAND_GROUP, OBJECT_GROUP, InteractionTestMode::And)
}
fn object_groups() -> InteractionGroups {
    InteractionGroups::new(OBJECT_GROUP, HAND_GROUP, InteractionTestMode::And)
}

fn v(p: [f64; 2]) -> Vector {
    Vector::new(p[0] as f32, p[1] as f32)
}

/// Base PD gains (per unit mass / inertia): stiffness 1/s^2 and damping 1/s.
const BASE_KP: f64 = 600.0;
const BASE_KD: f64 = 45.0;
const FINGER_KP: f32 = 3000.0;
const FINGER_KD: f32 = 110.0;

/// The simulated scene: hand, object and the low-level joint controller.
pub struct World {
    pw: PhysicsWorld,
    palm: RigidBodyHandle,
    links: [[RigidBodyHandle; 3]; 2],
    finger_joints: [[ImpulseJointHandle; 3]; 2],
    object: RigidBodyHandle,
    hinge: Option<RigidBodyHandle>,
    shape: ObjectShape,
    target: [f64; D_Q],
}

impl World {
    /// Builds the scene with the hand at `home` (joint positions) and the object at `object`.
    /// For a door, `object` is the hinge pose (the panel starts closed along it).
    pub fn new(shape: ObjectShape, object: Pose2, home: &[f64; D_Q]) -> Self {
        let mut pw = PhysicsWorld::new();
        pw.gravity = Vector::ZERO;
        pw.integration_parameters.dt = 0.005;

        let base = Pose2::new(home[0], home[1], home[2]);
        let palm = pw.bodies.insert(
            RigidBodyBuilder::dynamic()
                .translation(v([base.x_m, base.y_m]))
                .rotation(base.theta_rad as f32)
                .can_sleep(false),
        );
        let palm_collider = ColliderBuilder::cuboid(PALM_HALF[0] as f32, PALM_HALF[1] as f32)
            .density(400.0)
            .friction(0.6)
            .collision_groups(hand_groups());
        pw.colliders
            .insert_with_parent(palm_collider, palm, &mut pw.bodies);

        // Fingers start straight; the controller then drives them to `home`.
        let mut links = [[palm; 3]; 2];
        let mut finger_joints = [[ImpulseJointHandle::invalid(); 3]; 2];
        for f in 0..2 {
            let mut parent = palm;
            let mut parent_anchor = [FINGER_X[f], PALM_HALF[1]];
            let mut y_local = PALM_HALF[1];
            for (l, &len) in LINK_LEN.iter().enumerate() {
                let center_local = [FINGER_X[f], y_local + len / 2.0];
                y_local += len;
                let c = base.apply(center_local);
                let body = pw.bodies.insert(
                    RigidBodyBuilder::dynamic()
                        .translation(v(c))
                        .rotation(base.theta_rad as f32)
                        .can_sleep(false),
                );
                let col = ColliderBuilder::capsule_y((len / 2.0) as f32, LINK_RADIUS as f32)
                    .density(300.0)
                    .friction(1.0)
                    .collision_groups(hand_groups());
                pw.colliders.insert_with_parent(col, body, &mut pw.bodies);
                let (lo, hi) = JOINT_LIMITS[3 + 3 * f + l];
                let sign = finger_sign(f);
                let limits = if sign > 0.0 {
                    [lo as f32, hi as f32]
                } else {
                    [-hi as f32, -lo as f32]
                };
                let joint = RevoluteJointBuilder::new()
                    .local_anchor1(v(parent_anchor))
                    .local_anchor2(v([0.0, -len / 2.0]))
                    .limits(limits)
                    .motor_model(MotorModel::AccelerationBased)
                    .motor_position(0.0, FINGER_KP, FINGER_KD);
                finger_joints[f][l] = pw.impulse_joints.insert(parent, body, joint, true);
                links[f][l] = body;
                parent = body;
                parent_anchor = [0.0, len / 2.0];
            }
        }

        let (object_body, hinge) = match shape {
            ObjectShape::Disc { radius_m } => {
                let collider = ColliderBuilder::ball(radius_m as f32);
                (table_object(&mut pw, object, collider), None)
            }
            ObjectShape::Bar {
                half_len_m,
                half_width_m,
            } => {
                let collider = ColliderBuilder::cuboid(half_len_m as f32, half_width_m as f32);
                (table_object(&mut pw, object, collider), None)
            }
            ObjectShape::Door {
                half_len_m,
                half_width_m,
            } => {
                let hinge_body = pw.bodies.insert(
                    RigidBodyBuilder::fixed()
                        .translation(v([object.x_m, object.y_m]))
                        .rotation(object.theta_rad as f32),
                );
                let center = object.apply([half_len_m, 0.0]);
                let b = pw.bodies.insert(
                    RigidBodyBuilder::dynamic()
                        .translation(v(center))
                        .rotation(object.theta_rad as f32)
                        .angular_damping(4.0)
                        .can_sleep(false),
                );
                let c = ColliderBuilder::cuboid(half_len_m as f32, half_width_m as f32)
                    .density(60.0)
                    .friction(0.8)
                    .collision_groups(object_groups());
                pw.colliders.insert_with_parent(c, b, &mut pw.bodies);
                let joint = RevoluteJointBuilder::new()
                    .local_anchor1(Vector::ZERO)
                    .local_anchor2(v([-half_len_m, 0.0]))
                    .limits([-0.05, 2.2]);
                pw.impulse_joints.insert(hinge_body, b, joint, true);
                (b, Some(hinge_body))
            }
        };

        let mut world = Self {
            pw,
            palm,
            links,
            finger_joints,
            object: object_body,
            hinge,
            shape,
            target: *home,
        };
        world.set_targets(home);
        for _ in 0..40 {
            world.physics_step();
        }
        world
    }

    pub fn shape(&self) -> ObjectShape {
        self.shape
    }

    /// Sets commanded joint positions (clamped to the joint limits).
    pub fn set_targets(&mut self, a: &[f64]) {
        for (i, (&x, &(lo, hi))) in a.iter().zip(JOINT_LIMITS.iter()).enumerate() {
            self.target[i] = x.clamp(lo, hi);
        }
        for f in 0..2 {
            for l in 0..3 {
                let t = (finger_sign(f) * self.target[3 + 3 * f + l]) as f32;
                if let Some(j) = self
                    .pw
                    .impulse_joints
                    .get_mut(self.finger_joints[f][l], true)
                {
                    j.data
                        .set_motor_position(JointAxis::AngX, t, FINGER_KP, FINGER_KD);
                }
            }
        }
    }

    fn physics_step(&mut self) {
        let palm = &mut self.pw.bodies[self.palm];
        let p = palm.translation();
        let vel = palm.linvel();
        let th = f64::from(palm.rotation().angle());
        let w = f64::from(palm.angvel());
        let m = f64::from(palm.mass());
        let inertia = f64::from(palm.mass_properties().local_mprops.principal_inertia());
        let ex = self.target[0] - f64::from(p.x);
        let ey = self.target[1] - f64::from(p.y);
        let eth = wrap_angle(self.target[2] - th);
        let fx = m * (BASE_KP * ex - BASE_KD * f64::from(vel.x));
        let fy = m * (BASE_KP * ey - BASE_KD * f64::from(vel.y));
        // The fingers add inertia about the palm; scale the yaw gain for them.
        let tq = 2.5 * inertia * (BASE_KP * eth - BASE_KD * w);
        palm.reset_forces(false);
        palm.reset_torques(false);
        palm.add_force(Vector::new(fx as f32, fy as f32), true);
        palm.add_torque(tq as f32, true);
        self.pw.step();
    }

    /// Advances one control step.
    pub fn step(&mut self) {
        for _ in 0..SUBSTEPS {
            self.physics_step();
        }
    }

    fn body_pose(&self, h: RigidBodyHandle) -> Pose2 {
        let b = &self.pw.bodies[h];
        let t = b.translation();
        Pose2::new(
            f64::from(t.x),
            f64::from(t.y),
            f64::from(b.rotation().angle()),
        )
    }

    /// Measured joint positions.
    pub fn q(&self) -> [f64; D_Q] {
        let base = self.body_pose(self.palm);
        let mut q = [0.0; D_Q];
        q[0] = base.x_m;
        q[1] = base.y_m;
        q[2] = base.theta_rad;
        for f in 0..2 {
            let mut parent = base.theta_rad;
            for l in 0..3 {
                let th = self.body_pose(self.links[f][l]).theta_rad;
                q[3 + 3 * f + l] = finger_sign(f) * wrap_angle(th - parent);
                parent = th;
            }
        }
        q
    }

    /// Pose of the object (for a door: of the panel's centre; its angle is the opening angle).
    pub fn object_pose(&self) -> Pose2 {
        self.body_pose(self.object)
    }

    /// The hinge pose of a door.
    pub fn hinge_pose(&self) -> Option<Pose2> {
        self.hinge.map(|h| self.body_pose(h))
    }

    /// The hand's parts in world coordinates.
    pub fn hand_parts(&self) -> [HandPart; 7] {
        let palm = HandPart::Palm {
            pose: self.body_pose(self.palm),
            half: PALM_HALF,
        };
        let mut out = [palm; 7];
        for f in 0..2 {
            for l in 0..3 {
                let pose = self.body_pose(self.links[f][l]);
                let h = LINK_LEN[l] / 2.0;
                out[1 + 3 * f + l] = HandPart::Link {
                    a: pose.apply([0.0, -h]),
                    b: pose.apply([0.0, h]),
                    radius_m: LINK_RADIUS,
                };
            }
        }
        out
    }

    /// Moves the object (for a door: the whole door with its hinge) by a world offset and turn.
    pub fn move_object(&mut self, dx_m: f64, dy_m: f64, dtheta_rad: f64) {
        let mut moved = vec![self.object];
        moved.extend(self.hinge);
        let pivot = self.hinge_pose().unwrap_or_else(|| self.object_pose());
        for h in moved {
            let p = self.body_pose(h);
            let rel =
                Pose2::new(0.0, 0.0, dtheta_rad).apply([p.x_m - pivot.x_m, p.y_m - pivot.y_m]);
            let np = Pose2::new(
                pivot.x_m + rel[0] + dx_m,
                pivot.y_m + rel[1] + dy_m,
                p.theta_rad + dtheta_rad,
            );
            let b = &mut self.pw.bodies[h];
            b.set_position(Pose::new(v([np.x_m, np.y_m]), np.theta_rad as f32), true);
            b.set_linvel(Vector::ZERO, true);
            b.set_angvel(0.0, true);
        }
    }
}

/// A free object sliding on the table: table friction is damping.
fn table_object(pw: &mut PhysicsWorld, pose: Pose2, collider: ColliderBuilder) -> RigidBodyHandle {
    let b = pw.bodies.insert(
        RigidBodyBuilder::dynamic()
            .translation(v([pose.x_m, pose.y_m]))
            .rotation(pose.theta_rad as f32)
            .linear_damping(5.0)
            .angular_damping(5.0)
            .can_sleep(false),
    );
    let c = collider
        .density(30.0)
        .friction(0.8)
        .collision_groups(object_groups());
    pw.colliders.insert_with_parent(c, b, &mut pw.bodies);
    b
}

fn finger_sign(f: usize) -> f64 {
    // Left finger flexes clockwise (towards +x), right finger counter-clockwise.
    if f == 0 { -1.0 } else { 1.0 }
}
