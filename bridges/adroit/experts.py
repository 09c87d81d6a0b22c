"""Scripted experts for the Adroit tasks, from the simulator's privileged state.

They play the role of the paper's RL experts: each one, every control step,
turns the true object and goal poses into target joint positions for the
hand's position actuators. Motion comes from damped least-squares inverse
kinematics of the grasp site on the arm joints (run on the target
configuration, not the lagging measured one), and fixed finger synergies
(wrapped around a ball or a handle) blended in at a bounded rate. The
targets hold the arm against gravity and damp its servos, which alone ring;
the bridge's last-line speed limit applies to them like to any plan.
"""

from __future__ import annotations

import mujoco
import numpy as np


class Kinematics:
    """Joint bookkeeping of one Adroit model: actuators, their joints, IK."""

    def __init__(self, model):
        m = self.m = model
        self.joint_ids = m.actuator_trnid[:, 0].copy()
        self.names = [m.joint(j).name for j in self.joint_ids]
        self.index = {n: i for i, n in enumerate(self.names)}
        self.qadr = m.jnt_qposadr[self.joint_ids]
        self.dadr = m.jnt_dofadr[self.joint_ids]
        self.ctrl_lo = m.actuator_ctrlrange[:, 0].copy()
        self.ctrl_hi = m.actuator_ctrlrange[:, 1].copy()
        # A position actuator (gain kp, bias -kb * q) settles where
        # q = ctrl * kp / kb: the target and the joint are different numbers.
        self.ctrl_per_joint = -m.actuator_biasprm[:, 1] / m.actuator_gainprm[:, 0]
        self.still = mujoco.MjData(m)

    def joints(self, data) -> np.ndarray:
        return data.qpos[self.qadr].copy()

    def ctrl_for(self, q_desired: np.ndarray, data=None) -> np.ndarray:
        """The targets that hold `q_desired`: with `data`, including the force
        that holds the arm against gravity at the current state (without it
        the vertical slide sags by more than its whole range)."""
        ctrl = q_desired * self.ctrl_per_joint
        if data is not None:
            # Gravity alone: the bias force at the same pose, standing still.
            g = self.still
            g.qpos[:] = data.qpos
            g.qvel[:] = 0.0
            mujoco.mj_forward(self.m, g)
            ctrl = ctrl + g.qfrc_bias[self.dadr] / self.m.actuator_gainprm[:, 0]
            # Damping up to 0.9 of critical where the servo alone rings (the
            # arm's slides: ratio about 0.3), bounded so that a control period
            # of delay cannot make it unstable.
            full = np.zeros((self.m.nv, self.m.nv))
            mujoco.mj_fullM(self.m, g, full)
            inertia = np.diag(full)[self.dadr]
            kb = -self.m.actuator_biasprm[:, 1]
            dt = self.m.opt.timestep * 5
            extra = np.clip(1.8 * np.sqrt(kb * inertia) - self.m.dof_damping[self.dadr], 0.0, 0.3 * inertia / dt)
            ctrl = ctrl - extra * data.qvel[self.dadr] / self.m.actuator_gainprm[:, 0]
        return np.clip(ctrl, self.ctrl_lo, self.ctrl_hi)

    def ik(self, data, site, p_des, joints, R_des=None, w_rot=0.3, damping=0.05, max_dq=0.1):
        """One damped least-squares step of `joints` toward the site pose."""
        m = self.m
        jacp = np.zeros((3, m.nv))
        jacr = np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, data, jacp, jacr, site)
        cols = [self.dadr[self.index[j]] for j in joints]
        e = np.asarray(p_des, float) - data.site_xpos[site]
        J = jacp[:, cols]
        if R_des is not None:
            R = data.site_xmat[site].reshape(3, 3)
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, (R_des @ R.T).flatten())
            w = np.zeros(3)
            mujoco.mju_quat2Vel(w, quat, 1.0)
            J = np.vstack([J, w_rot * jacr[:, cols]])
            e = np.concatenate([e, w_rot * w])
        dq = J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(len(e)), e)
        biggest = np.abs(dq).max()
        if biggest > max_dq:
            dq *= max_dq / biggest
        return dq


# Finger targets (joint radians) of the synergies: open, and wrapped around
# a ball.
OPEN = {}
BALL = {
    **{f"{f}J{k}": v for f in ("FF", "MF", "RF", "LF") for k, v in ((2, 1.6), (1, 1.6), (0, 1.2))},
    "THJ4": 1.0,
    "THJ3": 1.3,
    "THJ2": 0.2,
    "THJ1": 0.5,
    "THJ0": -0.8,
}

ARM6 = ["ARTx", "ARTy", "ARTz", "ARRx", "ARRy", "ARRz"]


class Expert:
    """Target joints kept by the expert. Inverse kinematics runs on the
    target configuration (a scratch copy of the state with the joints at their
    targets), not on the measured one: the servos lag and sag under load, and
    feeding that back through the IK makes the arm oscillate."""

    def __init__(self, kin: Kinematics, model, site: str):
        self.kin, self.m = kin, model
        self.site = model.site(site).id
        self.q_target = None
        self.tick = 0
        self.R0 = None
        self.scratch = mujoco.MjData(model)
        jr = model.jnt_range[kin.joint_ids]
        self.q_lo, self.q_hi = jr[:, 0], jr[:, 1]

    def move_site(self, data, p_des, joints, w_rot=0.05, max_dq=0.006):
        s = self.scratch
        s.qpos[:] = data.qpos
        s.qpos[self.kin.qadr] = self.q_target
        mujoco.mj_kinematics(self.m, s)
        mujoco.mj_comPos(self.m, s)
        dq = self.kin.ik(s, self.site, p_des, joints, self.R0, w_rot=w_rot, max_dq=max_dq)
        # A joint at a limit that the step pushes further drops out, and the
        # others make up for it.
        pinned = [
            j
            for j, v in zip(joints, dq)
            if (v < 0 and self.q_target[self.kin.index[j]] <= self.q_lo[self.kin.index[j]] + 1e-6)
            or (v > 0 and self.q_target[self.kin.index[j]] >= self.q_hi[self.kin.index[j]] - 1e-6)
        ]
        if pinned:
            joints = [j for j in joints if j not in pinned]
            dq = self.kin.ik(s, self.site, p_des, joints, self.R0, w_rot=w_rot, max_dq=max_dq)
        for j, v in zip(joints, dq):
            i = self.kin.index[j]
            self.q_target[i] = np.clip(self.q_target[i] + v, self.q_lo[i], self.q_hi[i])

    def blend_fingers(self, want: dict, rate: float = 0.03):
        """Fingers toward a synergy, `rate` of each joint's range per tick."""
        for name, i in self.kin.index.items():
            if name in ARM6 or name.startswith("WR"):
                continue
            goal = want.get(name, 0.0)
            step = rate * (self.q_hi[i] - self.q_lo[i])
            self.q_target[i] += np.clip(goal - self.q_target[i], -step, step)

    def act(self, data) -> np.ndarray:
        if self.q_target is None:
            self.q_target = self.kin.joints(data)
            self.R0 = data.site_xmat[self.site].reshape(3, 3).copy()
        self.step(data)
        self.tick += 1
        return self.kin.ctrl_for(self.commanded(data), data)

    def commanded(self, data) -> np.ndarray:
        """The joints the servos are sent to, from the targets kept."""
        return self.q_target

    def step(self, data):
        raise NotImplementedError


class RelocateExpert(Expert):
    """Above the ball, down onto it, close the hand, carry it to the target.
    Each phase ends when its pose is reached (or its time is up)."""

    def __init__(self, kin, model):
        super().__init__(kin, model, "S_grasp")
        self.obj = model.body("Object").id
        self.target = model.site("target").id
        self.phase, self.since = "above", 0
        # Ticks to close the hand; the carry's largest joint step per tick;
        # how far below the ball's centre the grasp site goes (a deeper,
        # firmer grasp). Chosen on seeds 0-19.
        self.close_ticks, self.carry_dq, self.grip = 20, 0.010, 0.03

    def next(self, phase):
        self.phase, self.since = phase, self.tick

    def step(self, data):
        ball, goal = data.xpos[self.obj].copy(), data.site_xpos[self.target].copy()
        # Where the targets put the hand (the servos follow a little later).
        site = self.scratch.site_xpos[self.site]
        age = self.tick - self.since
        if self.phase == "above":
            want = ball + [0.0, 0.0, 0.10]
            self.move_site(data, want, ARM6, max_dq=0.012)
            if np.linalg.norm((site - want)[:2]) < 0.01 or age > 60:
                self.next("down")
        elif self.phase == "down":
            want = ball + [0.0, 0.0, -0.005 - self.grip]
            self.move_site(data, want, ARM6, max_dq=0.008)
            if (np.linalg.norm(site - want) < 0.01 and age > 15) or age > 40:
                self.next("close")
        elif self.phase == "close":
            self.move_site(data, ball + [0.0, 0.0, -0.005], ARM6, max_dq=0.004)
            self.blend_fingers(BALL)
            if age > self.close_ticks:
                self.next("carry")
        else:
            self.blend_fingers(BALL)
            self.move_site(data, goal, ARM6, max_dq=self.carry_dq)


def rot_y(angle: float) -> np.ndarray:
    """The rotation by `angle` about the world's y axis (the latch's axis)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def fingers(j2: float, j1: float, j0: float, **thumb) -> dict:
    """The four fingers' flexion at joints 2, 1 and 0 (the thumb's by name)."""
    out = {f"{f}J{k}": v for f in ("FF", "MF", "RF", "LF") for k, v in ((2, j2), (1, j1), (0, j0))}
    out.update(thumb)
    return out


# Fingers bent down from the knuckles (a hook that clears the bar from above),
# and closed around the bar.
HOOK = fingers(0.3, 1.2, 1.0)
GRIP = fingers(1.0, 1.3, 1.0)


class DoorExpert(Expert):
    """Over the handle with the fingers hooked, down onto it, the fingers
    closed, the lever turned down about the latch's axis until the bolt clears
    the frame, the door pulled along its arc, then let go while still moving
    so that it swings open the rest of the way.

    The door's handle travels about 0.45 m along its arc, further than the
    arm's rotations reach while holding it: the pull gives the door speed, the
    fingers start opening at 0.3 rad (the weak finger servos take a while, and
    fingers still around the bar brake the door), and the hand lets go at
    0.55 rad, moving on along the door's path and sliding along the lever
    toward its hub, out of the bar's way (fingers left around the bar brake
    the door to a stop short of open). The door arm's servos are slow (gain
    500 against 200 of stiffness and 20 of damping): the arm's targets lead
    the measured joints by twice their lag, and phases end on the measured
    hand, not the targets. Chosen on seeds 0-99 (the release on seeds 0-49,
    with the bridge's speed limit)."""

    ARM = ["ARTz", "ARRx", "ARRy", "ARRz", "WRJ1", "WRJ0"]
    # The arm's targets lead the measured joints by this many times their lag.
    BOOST = 2.0
    # Where the grasp site goes, from the handle's site: above it, then on it.
    ABOVE = np.array([0.0, -0.01, 0.07])
    ON = np.array([0.0, -0.01, -0.012])
    TOLERANCE_M = 0.015
    CLOSE_TICKS = 10
    # The lever turns at most this fast and this far ahead of the latch.
    TURN_RAD_PER_TICK, TURN_LEAD_RAD, TURN_MAX_RAD = 0.06, 0.25, 1.5
    # The bolt clears the frame past about 1.2 rad.
    UNLATCHED_RAD = 1.3
    # Pull: a target this far along the door's arc each tick; let go past this angle.
    PULL_M, RELEASE_RAD = 0.25, 0.55
    # The fingers open from this angle on, this share of their range per tick.
    LOOSEN_RAD, LOOSEN_RATE = 0.3, 0.3
    # After letting go: along the door's path, and along the lever toward
    # its hub, per tick.
    FOLLOW_M, SLIDE_M = 0.15, 0.2

    def __init__(self, kin, model):
        super().__init__(kin, model, "S_grasp")
        self.handle = model.site("S_handle").id
        self.latch_joint = model.joint("latch").id
        self.hinge_joint = model.joint("door_hinge").id
        self.latch = model.jnt_qposadr[self.latch_joint]
        self.hinge = model.jnt_qposadr[self.hinge_joint]
        self.arm = [kin.index[j] for j in self.ARM]
        self.phase, self.since, self.theta = "above", 0, 0.0
        self.grip0 = self.R_start = None

    def commanded(self, data) -> np.ndarray:
        q = self.q_target.copy()
        q[self.arm] += self.BOOST * (self.q_target[self.arm] - self.kin.joints(data)[self.arm])
        return q

    def next(self, phase):
        self.phase, self.since = phase, self.tick

    def step(self, data):
        h = data.site_xpos[self.handle].copy()
        pivot = data.xanchor[self.latch_joint].copy()
        planned = self.scratch.site_xpos[self.site]
        measured = data.site_xpos[self.site]
        latch, hinge = data.qpos[self.latch], data.qpos[self.hinge]
        age = self.tick - self.since
        if self.phase in ("above", "down"):
            # Over the handle, then down onto it, the fingers hooked; each ends
            # when the measured hand is there (or its time is up).
            offset, max_dq, timeout, then = (self.ABOVE, 0.02, 80, "down") if self.phase == "above" else (self.ON, 0.012, 40, "close")
            want = h + offset
            self.move_site(data, want, self.ARM, max_dq=max_dq)
            self.blend_fingers(HOOK, rate=0.05)
            if np.linalg.norm(measured - want) < self.TOLERANCE_M or age > timeout:
                self.next(then)
        elif self.phase == "close":
            self.move_site(data, h + self.ON, self.ARM, max_dq=0.004)
            self.blend_fingers(GRIP, rate=0.05)
            if age > self.CLOSE_TICKS:
                self.next("turn")
                self.grip0, self.R_start = planned - pivot, self.R0.copy()
        elif self.phase == "turn":
            # The grasp and the hand's orientation turn with the lever.
            self.theta = min(self.theta + self.TURN_RAD_PER_TICK, latch + self.TURN_LEAD_RAD, self.TURN_MAX_RAD)
            self.R0 = rot_y(self.theta) @ self.R_start
            self.move_site(data, pivot + rot_y(self.theta) @ self.grip0, self.ARM, w_rot=0.3, max_dq=0.05)
            self.blend_fingers(GRIP, rate=0.05)
            if latch > self.UNLATCHED_RAD:
                self.next("pull")
        elif self.phase == "pull":
            along = np.array([np.sin(hinge), -np.cos(hinge), 0.0])
            self.move_site(data, planned + self.PULL_M * along, self.ARM, w_rot=0.0, max_dq=0.08)
            if hinge > self.LOOSEN_RAD:
                self.blend_fingers(OPEN, rate=self.LOOSEN_RATE)
            else:
                self.blend_fingers(GRIP, rate=0.05)
            if hinge > self.RELEASE_RAD:
                self.next("release")
        else:
            # The door's direction of motion at the handle, from the hinge.
            r = h[:2] - data.xanchor[self.hinge_joint][:2]
            r /= np.linalg.norm(r)
            along = np.array([-r[1], r[0], 0.0])
            # The lever's direction in the door's plane, from its hub to the
            # handle: the hand slides along it toward the hub, out of the
            # bar's way (fingers left around the bar brake the door to a stop
            # short of open).
            lever = h - pivot
            lever -= along * (lever @ along)
            lever /= np.linalg.norm(lever)
            want = planned + self.FOLLOW_M * along - self.SLIDE_M * lever
            self.move_site(data, want, self.ARM, w_rot=0.0, max_dq=0.08)
            self.blend_fingers(OPEN, rate=0.15)


EXPERTS = {"relocate": RelocateExpert, "door": DoorExpert}


def make_expert(task: str, kin: Kinematics, model):
    """The scripted expert of `task`; ValueError for a task without one."""
    if task not in EXPERTS:
        raise ValueError(f"no scripted expert for the {task} task (there are: {', '.join(EXPERTS)})")
    return EXPERTS[task](kin, model)
