#!/usr/bin/env python3
"""The Adroit hand tasks on MuJoCo behind the kubm bridge protocol.

The paper's benchmark (door, relocate, hammer, pen reorientation; the
`gymnasium-robotics` models, simulated with `mujoco`) as a robot kubm streams
plans to. The protocol, its safety rules, the watchdog and the stop come from
`bridges/python/kubm_bridge.py`; this file is the robot driver:

- joints: the hand's position actuators, in the model's actuator order, named
  after the joint each one drives; commands are the actuators' targets
  (`command_space = position_target`): the arm servos settle at a different
  number than their target, so plans are checked against the last command;
- the camera: the model's `fixed` view, rendered off screen (`MUJOCO_GL=egl`)
  at `--frame-size` (0: no frames);
- the tracker: `--points` points (256) sampled once (fixed seed) on the
  surfaces of the object's geoms, carried with the object, projected into the
  camera, hidden when a ray from the camera meets another geom first or the
  point leaves the image, and listed in the flow grid's order (docs/guide/recordings.md, "Point tracks");
- the task: `info["success"]` of gymnasium-robotics every tick, the episode's
  length and the paper's per-episode criterion (more than N successful ticks);
- reset by seed (the environment's own randomisation), perturbations at a
  tick (the object or the goal moved by the task's range, a camera
  blackout), and scripted experts (`experts.py`) that drive an episode for
  demonstrations.

    MUJOCO_GL=egl python3 adroit_bridge.py --task door --token secret --listen 127.0.0.1:50051
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "python"))
sys.path.insert(0, HERE)

import kubm_bridge  # noqa: E402
from experts import EXPERTS  # noqa: E402

# Per task: the environment, the object bodies the tracker follows (with the
# share of points on each), the episode length, the paper's criterion (more
# than this many successful ticks), and what a perturbation does.
TASKS = {
    "door": dict(env="AdroitHandDoor-v1", bodies=[("latch", 0.5), ("door", 0.5)], steps=200, criterion=25),
    "relocate": dict(env="AdroitHandRelocate-v1", bodies=[("Object", 1.0)], steps=200, criterion=25),
    "hammer": dict(env="AdroitHandHammer-v1", bodies=[("Object", 1.0)], steps=200, criterion=25),
    "pen": dict(env="AdroitHandPen-v1", bodies=[("Object", 1.0)], steps=100, criterion=10),
}

TRACKER_SEED = 7
GRID_SIDE = 16


def grid_order(uv: np.ndarray) -> np.ndarray:
    """The order kubm's flow grid expects (src/features/flow.rs `grid_order`):
    rows of 16 along the longer image extent of the set, each row sorted across."""
    spread = uv.max(axis=0) - uv.min(axis=0)
    rows, across = (0, 1) if spread[0] >= spread[1] else (1, 0)
    order = np.argsort(uv[:, rows], kind="stable")
    for s in range(0, len(order), GRID_SIDE):
        chunk = order[s : s + GRID_SIDE]
        order[s : s + GRID_SIDE] = chunk[np.argsort(uv[chunk, across], kind="stable")]
    return order


def sample_surface(model, geom: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """`n` points on the surface of a primitive geom, in the geom's frame."""
    import mujoco

    t, size = int(model.geom_type[geom]), model.geom_size[geom]
    if t == mujoco.mjtGeom.mjGEOM_SPHERE:
        d = rng.normal(size=(n, 3))
        return size[0] * d / np.linalg.norm(d, axis=1, keepdims=True)
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        h = size[:3]
        areas = np.array([h[1] * h[2], h[0] * h[2], h[0] * h[1]])
        axis = rng.choice(3, size=n, p=areas / areas.sum())
        p = rng.uniform(-1, 1, size=(n, 3)) * h
        sign = rng.choice([-1.0, 1.0], size=n)
        p[np.arange(n), axis] = sign * h[axis]
        return p
    if t in (mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_CAPSULE):
        r, half = size[0], size[1]
        theta = rng.uniform(0, 2 * np.pi, size=n)
        z = rng.uniform(-half, half, size=n)
        p = np.stack([r * np.cos(theta), r * np.sin(theta), z], axis=1)
        # The ends: caps of a cylinder, half spheres of a capsule, by area.
        side, ends = 2 * np.pi * r * 2 * half, (2 * np.pi * r * r if t == mujoco.mjtGeom.mjGEOM_CYLINDER else 4 * np.pi * r * r)
        on_end = rng.uniform(size=n) < ends / (side + ends)
        k = int(on_end.sum())
        if k:
            sign = rng.choice([-1.0, 1.0], size=k)
            if t == mujoco.mjtGeom.mjGEOM_CYLINDER:
                rho = r * np.sqrt(rng.uniform(size=k))
                phi = rng.uniform(0, 2 * np.pi, size=k)
                p[on_end] = np.stack([rho * np.cos(phi), rho * np.sin(phi), sign * half], axis=1)
            else:
                d = rng.normal(size=(k, 3))
                d = r * d / np.linalg.norm(d, axis=1, keepdims=True)
                d[:, 2] = sign * np.abs(d[:, 2]) + sign * half
                p[on_end] = d
        return p
    raise ValueError(f"geom {geom} of type {t}: only spheres, boxes, cylinders and capsules are sampled")


class RenderThread:
    """Renders the robot's camera on a thread of its own; `render` waits for
    the frame (the caller's state does not change meanwhile)."""

    def __init__(self, robot):
        import queue
        import threading

        self.robot, self.jobs = robot, queue.Queue()
        ready, self.failure = queue.Queue(), None
        threading.Thread(target=self._run, args=(ready,), daemon=True).start()
        failure = ready.get()
        if failure is not None:
            raise SystemExit(f"--frame-size {robot.frame_size}: cannot render off screen ({failure}); MUJOCO_GL=egl, or --frame-size 0")

    def _run(self, ready):
        r = self.robot
        try:
            renderer = r.mj.Renderer(r.m, r.frame_size, r.frame_size)
            self._draw(renderer)
        except Exception as e:  # noqa: BLE001 - reported to the constructor
            ready.put(repr(e))
            return
        ready.put(None)
        while True:
            done = self.jobs.get()
            try:
                done.put(self._draw(renderer))
            except Exception as e:  # noqa: BLE001 - raised in the caller
                done.put(e)

    def _draw(self, renderer):
        r = self.robot
        renderer.update_scene(r.d, camera=r.cam)
        # Without shadows, reflections and the skybox a frame takes about
        # 12 ms on Mesa's software renderer instead of 85.
        flags = renderer.scene.flags
        for f in (r.mj.mjtRndFlag.mjRND_SHADOW, r.mj.mjtRndFlag.mjRND_REFLECTION, r.mj.mjtRndFlag.mjRND_SKYBOX):
            flags[f] = 0
        return renderer.render().copy()

    def render(self) -> np.ndarray:
        import queue

        done = queue.Queue(maxsize=1)
        self.jobs.put(done)
        out = done.get()
        if isinstance(out, Exception):
            raise out
        return out


class AdroitRobot(kubm_bridge.RobotDriver):
    """One Adroit task as the robot behind a bridge."""

    def __init__(
        self,
        task: str,
        frame_size: int = 128,
        n_points: int = 256,
        seed: int = 0,
        camera: str = "fixed",
        episode_steps: int | None = None,
    ):
        import gymnasium as gym
        import gymnasium_robotics
        import mujoco

        from experts import Kinematics, make_expert

        if task not in TASKS:
            raise SystemExit(f"--task {task}: expected one of {', '.join(TASKS)}")
        if n_points <= 0:
            raise SystemExit(f"--points {n_points}: expected at least 1")
        if frame_size < 0 or frame_size > 1024:
            raise SystemExit(f"--frame-size {frame_size}: expected 0 (no frames) to 1024")
        gym.register_envs(gymnasium_robotics)
        self.mj = mujoco
        self.task, self.spec = task, TASKS[task]
        self.env = gym.make(self.spec["env"])
        self.u = self.env.unwrapped
        self.m, self.d = self.u.model, self.u.data
        self.kin = Kinematics(self.m)
        self.make_expert = make_expert
        self.episode_steps = self.spec["steps"] if episode_steps is None else episode_steps
        if self.episode_steps < 1:
            raise SystemExit(f"--episode-steps {self.episode_steps}: expected at least 1")
        m = self.m
        # The camera: intrinsics of a square image from the vertical field of view.
        self.cam = m.camera(camera).id
        self.frame_size = frame_size
        self.image_px = frame_size if frame_size else 128
        f = 0.5 * self.image_px / math.tan(math.radians(m.cam_fovy[self.cam]) / 2)
        self.intrinsics = dict(
            width_px=self.image_px, height_px=self.image_px, fx_px=f, fy_px=f, cx_px=self.image_px / 2, cy_px=self.image_px / 2
        )
        # One rendering thread with the EGL context (a context belongs to the
        # thread that made it), made and warmed before the bridge listens: a
        # context and the software renderer's first frame take 2-4 s, which a
        # session's first tick would otherwise wait for.
        self.renderer = RenderThread(self) if frame_size else None
        # The tracked points, on the object's geoms, in each geom's frame.
        rng = np.random.default_rng(TRACKER_SEED)
        self.geom_of, local = [], []
        counts = [int(round(share * n_points)) for _, share in self.spec["bodies"]]
        counts[-1] = n_points - sum(counts[:-1])
        for (body, _), count in zip(self.spec["bodies"], counts):
            bid = m.body(body).id
            geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == bid and m.geom_rgba[g, 3] > 0]
            areas = np.array([self._area(g) for g in geoms])
            pick = rng.choice(len(geoms), size=count, p=areas / areas.sum())
            for gi, g in enumerate(geoms):
                k = int((pick == gi).sum())
                if k:
                    local.append(sample_surface(m, g, k, rng))
                    self.geom_of += [g] * k
        self.geom_of = np.array(self.geom_of)
        self.local = np.concatenate(local)
        self.order = None
        self.limits = self._limits()
        self.reset(seed, [])

    def _area(self, g: int) -> float:
        t, s = int(self.m.geom_type[g]), self.m.geom_size[g]
        mj = self.mj.mjtGeom
        if t == mj.mjGEOM_SPHERE:
            return 4 * math.pi * s[0] ** 2
        if t == mj.mjGEOM_BOX:
            return 8 * (s[0] * s[1] + s[1] * s[2] + s[0] * s[2])
        return 2 * math.pi * s[0] * 2 * s[1] + 2 * math.pi * s[0] ** 2

    def _limits(self):
        """Position limits from the actuators' control ranges; speed, acceleration and
        jerk limits scaled to each range (the whole range in 0.25 s at most)."""
        out = []
        for name, lo, hi in zip(self.kin.names, self.kin.ctrl_lo, self.kin.ctrl_hi):
            span = float(hi - lo)
            out.append(
                dict(
                    name=name,
                    position_min=float(lo),
                    position_max=float(hi),
                    velocity_max=4.0 * span,
                    acceleration_max=400.0 * span,
                    jerk_max=40000.0 * span,
                )
            )
        return out

    # ---- The driver interface.

    def description(self):
        return dict(
            robot=f"adroit-hand ({self.spec['env']})",
            control_rate_hz=1.0 / self.u.dt,
            joints=self.limits,
            command_space="position_target",
            camera=self.intrinsics,
            task=f"adroit-{self.task}",
            episode_steps=self.episode_steps,
            can_reset=True,
            has_expert=self.task in EXPERTS,
            success_ticks=self.spec["criterion"],
        )

    def reset(self, seed, perturbations):
        for p in perturbations:
            if p["kind"] == "goal" and self.task not in ("relocate", "pen"):
                raise ValueError(f"the {self.task} task has no goal to move")
            if p["tick"] < 1 or p["tick"] > self.episode_steps:
                raise ValueError(f"a perturbation at tick {p['tick']}: expected 1 to {self.episode_steps}")
        self.env.reset(seed=int(seed))
        self.rng = np.random.default_rng(int(seed) + 1_000_003)
        self.tick, self.successes, self.success = 0, 0, False
        self.perturbations = list(perturbations)
        self.events, self.dark_until = [], None
        self.cmd = self.kin.ctrl_for(self.kin.joints(self.d), self.d)
        self.expert = self.make_expert(self.task, self.kin, self.m) if self.task in EXPERTS else None
        self.stamp_ns = time.time_ns()
        self.order = None
        self.order = grid_order(self._project()[0])

    def read_state(self):
        return self.kin.joints(self.d).tolist(), self.d.qvel[self.kin.dadr].tolist(), self.stamp_ns

    def initial_command(self):
        return self.cmd.tolist()

    def command(self, position):
        if self.task_over():
            return
        ctrl = np.clip(np.asarray(position, float), self.kin.ctrl_lo, self.kin.ctrl_hi)
        self.cmd = ctrl
        a = (ctrl - self.u.act_mean) / self.u.act_rng
        _, _, _, _, info = self.u.step(a)
        self.tick += 1
        self.success = bool(info.get("success", False))
        self.successes += self.success
        self.stamp_ns = time.time_ns()
        for p in [p for p in self.perturbations if p["tick"] == self.tick]:
            self._perturb(p)

    def expert_command(self):
        if self.expert is None:
            return self.cmd.tolist()
        return self.expert.act(self.d).tolist()

    def task_success(self):
        return self.success

    def task_over(self):
        return self.tick >= self.episode_steps

    def episode_success(self):
        """The paper's criterion: more than `criterion` successful ticks."""
        return self.successes > self.spec["criterion"]

    def goal(self):
        if self.task == "relocate":
            return self.d.site_xpos[self.u.target_obj_site_id].tolist()
        if self.task == "pen":
            return self.m.body_quat[self.u.target_obj_body_id].tolist()
        return []

    def take_events(self):
        out, self.events = self.events, []
        return out

    def tracked_points(self):
        uv, vis = self._project()
        if self.dark_until is not None and (self.dark_until == 0 or self.tick < self.dark_until):
            vis = np.zeros_like(vis)
        return uv[:, 0].tolist(), uv[:, 1].tolist(), vis.tolist()

    def frame(self):
        if not self.frame_size:
            return None
        from PIL import Image

        if self.dark_until is not None and (self.dark_until == 0 or self.tick < self.dark_until):
            rgb = np.zeros((self.frame_size, self.frame_size, 3), np.uint8)
        else:
            rgb = self.renderer.render()
        buf = io.BytesIO()
        Image.fromarray(rgb).save(buf, format="PNG", compress_level=1)
        return "png", buf.getvalue()

    # ---- The tracker and the perturbations.

    def _project(self):
        """Image positions (px) and visibility of the tracked points now, in grid order."""
        d, mj = self.d, self.mj
        R = d.geom_xmat[self.geom_of].reshape(-1, 3, 3)
        world = d.geom_xpos[self.geom_of] + np.einsum("nij,nj->ni", R, self.local)
        cam_pos = d.cam_xpos[self.cam]
        cam_R = d.cam_xmat[self.cam].reshape(3, 3)
        rel = (world - cam_pos) @ cam_R  # camera frame: x right, y up, looking along -z
        depth = -rel[:, 2]
        k = self.intrinsics
        with np.errstate(divide="ignore", invalid="ignore"):
            u = k["cx_px"] + k["fx_px"] * rel[:, 0] / depth
            v = k["cy_px"] - k["fy_px"] * rel[:, 1] / depth
        inside = (depth > 1e-3) & (u >= 0) & (u < k["width_px"]) & (v >= 0) & (v < k["height_px"])
        vis = np.zeros(len(world), bool)
        idx = np.flatnonzero(inside)
        if len(idx):
            # One call casts every ray from the camera (a Python loop of
            # mj_ray took most of the tracker's time).
            vec = world[idx] - cam_pos
            dist = np.linalg.norm(vec, axis=1)
            unit = np.ascontiguousarray((vec / dist[:, None]).reshape(-1))
            geomid = np.zeros(len(idx), np.int32)
            hit = np.zeros(len(idx))
            mj.mj_multiRay(self.m, d, cam_pos.copy(), unit, None, True, -1, geomid, hit, None, len(idx), 10.0)
            vis[idx] = (hit < 0) | (geomid == self.geom_of[idx]) | (hit >= dist - 2e-3)
        uv = np.stack([np.nan_to_num(u, nan=-1.0), np.nan_to_num(v, nan=-1.0)], axis=1).astype(np.float32)
        if self.order is not None:
            uv, vis = uv[self.order], vis[self.order]
        return uv, vis

    def _perturb(self, p):
        m, u = self.m, self.u
        if p["kind"] == "blackout":
            self.dark_until = 0 if p["duration_ticks"] == 0 else self.tick + p["duration_ticks"]
            self.events.append(dict(kind="blackout", tick=self.tick, until_tick=self.dark_until))
            return
        if p["kind"] == "goal":
            if self.task == "relocate":
                site = u.target_obj_site_id
                old = m.site_pos[site].copy()
                # The paper's range: the goal moves 0.36 +- 0.14 m; kept inside the env's goal box.
                for _ in range(100):
                    new = np.array([self.rng.uniform(-0.2, 0.2), self.rng.uniform(-0.2, 0.2), self.rng.uniform(0.15, 0.35)])
                    if np.linalg.norm(new - old) >= 0.2:
                        break
                m.site_pos[site] = new
            else:
                # The paper's reorientation goal change: about 58 degrees.
                from gymnasium_robotics.utils.rotations import euler2quat

                e = np.array([self.rng.uniform(-1, 1), self.rng.uniform(-1, 1), 0.0])
                m.body_quat[u.target_obj_body_id] = euler2quat(e)
            self.mj.mj_forward(m, self.d)
            self.events.append(dict(kind="goal_moved", tick=self.tick, goal=self.goal()))
            return
        # The object moves: the door frame (paper: 0.18 +- 0.05 m), the ball, the nail board.
        delta = self.rng.normal(size=3)
        delta[2] = 0.0
        delta *= max(self.rng.normal(0.181, 0.046), 0.05) / np.linalg.norm(delta)
        if self.task == "door":
            body = m.body("frame").id
            new = m.body_pos[body] + delta
            new[0] = np.clip(new[0], -0.3, -0.2)
            new[1] = np.clip(new[1], 0.25, 0.35)
            delta = new - m.body_pos[body]
            m.body_pos[body] = new
        elif self.task == "relocate":
            body = u.obj_body_id
            delta *= 0.1 / max(np.linalg.norm(delta), 1e-9)
            m.body_pos[body] += delta
        elif self.task == "hammer":
            body = m.body("nail_board").id
            delta *= 0.062 / max(np.linalg.norm(delta), 1e-9)
            m.body_pos[body] += delta
        else:
            body = u.obj_body_id
            delta *= 0.05 / max(np.linalg.norm(delta), 1e-9)
            m.body_pos[body] += delta
        self.mj.mj_forward(m, self.d)
        self.events.append(dict(kind="object_moved", tick=self.tick, dx_m=delta[0], dy_m=delta[1], dz_m=delta[2], dtheta_rad=0.0))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    kubm_bridge.add_server_args(ap)
    ap.add_argument("--task", default="door", help=f"one of {', '.join(TASKS)}")
    ap.add_argument("--frame-size", type=int, default=128, help="camera image side, px (0: no frames)")
    ap.add_argument("--points", type=int, default=256, help="tracked points on the object")
    ap.add_argument("--seed", type=int, default=0, help="the scene until the first reset")
    ap.add_argument("--camera", default="fixed", help="the model's camera to render and project with")
    ap.add_argument("--episode-steps", type=int, help="ticks per episode (default: the task's, e.g. 200)")
    ap.add_argument("--describe", action="store_true", help="print the robot description as JSON and exit")
    args = ap.parse_args(argv)
    if not args.describe:
        kubm_bridge.check_server_args(args)
    if args.task not in TASKS:
        raise SystemExit(f"--task {args.task}: expected one of {', '.join(TASKS)}")
    robot = AdroitRobot(args.task, args.frame_size, args.points, args.seed, args.camera, args.episode_steps)
    if args.describe:
        json.dump(robot.description(), sys.stdout, indent=1)
        print()
        return 0
    pb, rpc = kubm_bridge.load_protocol(args.proto)
    return kubm_bridge.serve(args, pb, rpc, robot, f"MuJoCo {args.task}")


if __name__ == "__main__":
    sys.exit(main())
