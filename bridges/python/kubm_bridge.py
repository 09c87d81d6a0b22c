#!/usr/bin/env python3
"""A minimal kubm hardware bridge in Python (grpcio).

It speaks protocol v1 of proto/kubm/bridge/v1/bridge.proto, the same as
`kubm bridge serve`, and applies the same rules to every plan before anything
moves: the hello (token, protocol version, joint order), sequence numbers,
finite values, position, velocity, acceleration and jerk limits along the
plan, the largest first step from the measured joints, plan expiry; then at
every control tick a slow ramp to a new plan's first point, a watchdog that
holds when the client goes quiet, a stop that latches until cleared, and a
last clamp of every command into the limits and the speed limit.

The robot is a `RobotDriver`. `--dry-run` uses `DryRunRobot`, which takes the
commands as the measured state and reports fixed tracked points from a robot
file (`kubm bridge describe --sim TASK --out robot.json`). For a real robot,
implement `RobotDriver` around your driver and pass `--driver module:Class`.
A driver may also have a camera (frames), a task (success, goal, an episode
that ends), take resets by seed with perturbations, and have its own
controller that drives an episode (for demonstrations); `bridges/adroit`
builds its MuJoCo bridge on this module that way.

    python3 kubm_bridge.py --dry-run --robot robot.json --token secret --listen 127.0.0.1:50051
    python3 kubm_bridge.py ... --tls-cert bridge.pem --tls-key bridge.key   # over TLS
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import queue
import shutil
import sys
import tempfile
import threading
import time
from concurrent import futures

import grpc

PROTOCOL_VERSION = 1
MAX_WATCHDOG_SECS = 5.0
HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_PROTO_ROOT = os.path.normpath(os.path.join(HERE, "..", "..", "proto"))


def load_protocol(proto_root: str):
    """Generates the message and service modules from the schema (grpc_tools)."""
    from grpc_tools import protoc

    out = tempfile.mkdtemp(prefix="kubm-bridge-proto-")
    schema = os.path.join(proto_root, "kubm", "bridge", "v1", "bridge.proto")
    if not os.path.isfile(schema):
        raise SystemExit(f"--proto {proto_root}: no kubm/bridge/v1/bridge.proto under it")
    wkt = os.path.join(os.path.dirname(protoc.__file__), "_proto")
    rc = protoc.main(
        ["protoc", f"-I{proto_root}", f"-I{wkt}", f"--python_out={out}", f"--grpc_python_out={out}", schema]
    )
    if rc != 0:
        raise SystemExit(f"{schema}: protoc failed ({rc})")
    sys.path.insert(0, out)
    try:
        pb = importlib.import_module("kubm.bridge.v1.bridge_pb2")
        rpc = importlib.import_module("kubm.bridge.v1.bridge_pb2_grpc")
    finally:
        # The modules are loaded; the generated files are not needed again.
        sys.path.remove(out)
        shutil.rmtree(out, ignore_errors=True)
    return pb, rpc


# ---- The robot.


class RobotDriver:
    """What the bridge needs of a robot. Call your robot's driver here."""

    def description(self) -> dict:
        """{"robot": name, "control_rate_hz": f, "joints": [{"name", "position_min",
        "position_max", "velocity_max", "acceleration_max", "jerk_max"}, ...]}"""
        raise NotImplementedError

    def read_state(self) -> tuple[list[float], list[float], int]:
        """Measured joint positions, velocities and their time (ns, bridge clock)."""
        raise NotImplementedError

    def command(self, position: list[float]) -> None:
        """Sends one joint position target to the low-level controller."""
        raise NotImplementedError

    def tracked_points(self):
        """(x_px, y_px, visible) from the camera pipeline, or None without one."""
        return None

    def goal(self) -> list[float]:
        return []

    def estop(self) -> bool:
        """Whether the robot's own emergency stop is pressed."""
        return False

    # Optional: what a robot with a camera, a task or a reset routine adds.
    # `description()` may then also hold "command_space" ("joint_position" or
    # "position_target"), "max_first_step", "max_plan_steps", "camera" ({"width_px",
    # "height_px", "fx_px", "fy_px", "cx_px", "cy_px"}), "task", "episode_steps",
    # "can_reset" and "has_expert".

    def initial_command(self) -> list[float]:
        """The command that holds the robot where it is now. For position
        targets that is not the measured state (servos settle away from their
        targets); the first step of a plan is checked against it."""
        return self.read_state()[0]

    def frame(self):
        """(format, bytes) of this tick's camera image ("png" or "jpeg"), or None."""
        return None

    def take_events(self) -> list[dict]:
        """What the task did to the scene since the last call: dicts with "kind"
        ("object_moved": dx_m, dy_m, dz_m, dtheta_rad; "goal_moved": goal;
        "blackout": until_tick) and "tick"."""
        return []

    def task_success(self) -> bool:
        """The task's own success rule this tick."""
        return False

    def task_over(self) -> bool:
        """The task's episode has ended (the bridge then holds)."""
        return False

    def reset(self, seed: int, perturbations: list[dict]) -> None:
        """A new episode: the scene of `seed`; perturbations are dicts with
        "kind" ("object", "goal", "blackout"), "tick" and "duration_ticks"."""
        raise NotImplementedError

    def expert_command(self) -> list[float]:
        """This tick's command from the robot's own controller (Reset.expert)."""
        raise NotImplementedError


class DryRunRobot(RobotDriver):
    """No hardware: the commanded position becomes the measured one."""

    def __init__(self, robot_file: str):
        try:
            with open(robot_file, encoding="utf-8") as f:
                self.file = json.load(f)
        except (OSError, ValueError) as e:
            raise SystemExit(f"--robot {robot_file}: {e}")
        for key in ("robot", "control_rate_hz", "joints", "initial_position"):
            if key not in self.file:
                raise SystemExit(f"--robot {robot_file}: no `{key}` field")
        keys = ("name", "position_min", "position_max", "velocity_max", "acceleration_max", "jerk_max")
        for k, joint in enumerate(self.file["joints"]):
            missing = [key for key in keys if key not in joint]
            if missing:
                raise SystemExit(f"--robot {robot_file}: joints[{k}] has no {', '.join(missing)}")
        if len(self.file["initial_position"]) != len(self.file["joints"]):
            raise SystemExit(f"--robot {robot_file}: initial_position and joints differ in length")
        self.q = [float(v) for v in self.file["initial_position"]]
        self.qd = [0.0] * len(self.q)
        self.stamp_ns = time.time_ns()

    def description(self) -> dict:
        return self.file

    def read_state(self):
        return list(self.q), list(self.qd), self.stamp_ns

    def command(self, position):
        now = time.time_ns()
        dt = max((now - self.stamp_ns) * 1e-9, 1e-6)
        self.qd = [(p - q) / dt for p, q in zip(position, self.q)]
        self.q = list(position)
        self.stamp_ns = now

    def tracked_points(self):
        pts = self.file.get("points_px") or []
        vis = self.file.get("visible") or [True] * len(pts)
        return [p[0] for p in pts], [p[1] for p in pts], vis

    def goal(self):
        return self.file.get("goal") or []


# ---- The rules (the same as src/bridge/safety.rs, refuse policy).


class Refused(Exception):
    def __init__(self, rule: str, reason: str):
        super().__init__(reason)
        self.rule, self.reason = rule, reason


def check_plan(limits, positions, dt, measured, max_step, valid_until_ns, now_ns, what="measured"):
    """Raises Refused with the first rule the plan breaks. `measured` is what
    the first point is compared with: the measured joints, or the last command
    (`what="last command"`) for position targets."""
    j = len(limits)
    if j == 0 or not positions or len(positions) % j:
        raise Refused("shape", f"{len(positions)} positions do not form rows of {j} joints")
    if not (math.isfinite(dt) and dt > 0):
        raise Refused("shape", f"dt {dt} s: expected a positive number")
    steps = len(positions) // j
    for i, v in enumerate(positions):
        if not math.isfinite(v):
            raise Refused("finite", f"step {i // j} joint {limits[i % j]['name']}: {v}")
    if valid_until_ns and now_ns > valid_until_ns:
        late = (now_ns - valid_until_ns) * 1e-9
        raise Refused("expired", f"valid until {valid_until_ns} ns, now {now_ns} ns ({late:.3} s late)")
    if len(measured) != j:
        raise Refused("shape", f"measured state has {len(measured)} joints, the robot {j}")
    if max_step is not None:
        for k, lim in enumerate(limits):
            d = abs(positions[k] - measured[k])
            if d > max_step:
                raise Refused(
                    "first_step",
                    f"joint {lim['name']}: first point {positions[k]:.4f} is {d:.4f} "
                    f"from the {what} {measured[k]:.4f} (at most {max_step})",
                )
    x = lambda t, k: positions[t * j + k]  # noqa: E731
    for t in range(steps):
        for k, lim in enumerate(limits):
            v = x(t, k)
            if v < lim["position_min"] or v > lim["position_max"]:
                raise Refused(
                    "position",
                    f"step {t} joint {lim['name']}: {v:.4f} outside [{lim['position_min']}, {lim['position_max']}]",
                )
    tol = 1 + 1e-9
    for k, lim in enumerate(limits):
        v_prev = None
        for t in range(1, steps):
            v = (x(t, k) - x(t - 1, k)) / dt
            if abs(v) > lim["velocity_max"] * tol:
                raise Refused("velocity", f"step {t} joint {lim['name']}: speed {abs(v):.4f} > {lim['velocity_max']}")
            if v_prev is not None and abs((v - v_prev) / dt) > lim["acceleration_max"] * tol:
                a = abs((v - v_prev) / dt)
                raise Refused(
                    "acceleration", f"step {t} joint {lim['name']}: acceleration {a:.4f} > {lim['acceleration_max']}"
                )
            v_prev = v
        for t in range(3, steps):
            jerk = (x(t, k) - 3 * x(t - 1, k) + 3 * x(t - 2, k) - x(t - 3, k)) / dt**3
            if abs(jerk) > lim["jerk_max"] * tol:
                raise Refused("jerk", f"step {t} joint {lim['name']}: jerk {abs(jerk):.4f} > {lim['jerk_max']}")


# ---- The bridge.


def last_line(target, last_cmd, limits, dt):
    """The command the robot gets for `target`: at most one tick of each
    joint's speed limit from the last command, inside its position limits."""
    cmd = []
    for t, prev, lim in zip(target, last_cmd, limits):
        step = lim["velocity_max"] * dt
        v = min(max(t, prev - step), prev + step)
        cmd.append(min(max(v, lim["position_min"]), lim["position_max"]))
    return cmd


class Bridge:
    def __init__(self, pb, robot: RobotDriver, token: str, watchdog_secs: float, max_step: float | None):
        self.pb, self.robot, self.token = pb, robot, token
        self.watchdog_secs, self.max_step = watchdog_secs, max_step
        self.busy = threading.Lock()
        # A stop outlives the session that sent it: the reason, until cleared.
        self.latched = None
        desc = robot.description()
        self.limits = desc["joints"]
        self.names = [j["name"] for j in self.limits]
        self.control_dt = 1.0 / float(desc["control_rate_hz"])
        self.robot_name = desc["robot"]
        self.desc = desc
        space = desc.get("command_space", "joint_position")
        if space not in ("joint_position", "position_target"):
            raise SystemExit(f"the driver's command_space {space!r}: expected joint_position or position_target")
        self.position_targets = space == "position_target"
        # The robot's own first-step limit, if tighter than the flag.
        theirs = desc.get("max_first_step")
        if theirs is not None:
            if not (math.isfinite(theirs) and theirs > 0):
                raise SystemExit(f"the driver's max_first_step {theirs}: expected a finite number above 0")
            self.max_step = theirs if self.max_step is None else min(self.max_step, theirs)

    def msg(self, **kind):
        return self.pb.BridgeMessage(**kind)

    def refusal(self, plan_id, sequence, rule, reason):
        return self.msg(refusal=self.pb.Refusal(plan_id=plan_id, sequence=sequence, rule=rule, reason=reason))

    def check_hello(self, h) -> str | None:
        if h.protocol_version != PROTOCOL_VERSION:
            return (
                f"protocol version {h.protocol_version} is not spoken here "
                f"(the bridge speaks {PROTOCOL_VERSION})"
            )
        if h.token != self.token:
            return "wrong token"
        # No joints: a client that only watches (and records); its plans are refused.
        if h.joint_names and list(h.joint_names) != self.names:
            return f"joint order {list(h.joint_names)} differs from the robot's {self.names}"
        return None

    def Session(self, request_iterator, context):
        # A session that just ended lets go within a control tick; a new
        # client waits up to a second for that before it is turned away.
        if not self.busy.acquire(timeout=1.0):
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, "the bridge is in a session with another client")
        try:
            yield from self.session(request_iterator, context)
        finally:
            self.busy.release()

    def session(self, requests, context):
        pb = self.pb
        # Client messages arrive on their own thread; heartbeats are
        # acknowledged at once, everything else waits for the next tick.
        inbox: queue.Queue = queue.Queue()
        outbox: queue.Queue = queue.Queue()

        def read():
            try:
                for m in requests:
                    if m.WhichOneof("kind") == "heartbeat":
                        ack = pb.HeartbeatAck(
                            sequence=m.heartbeat.sequence,
                            client_time_ns=m.heartbeat.client_time_ns,
                            bridge_time_ns=time.time_ns(),
                        )
                        outbox.put(self.msg(heartbeat_ack=ack))
                    inbox.put(m)
            except grpc.RpcError:
                pass
            inbox.put(None)

        threading.Thread(target=read, daemon=True).start()
        # The hello, within 5 s.
        try:
            first = inbox.get(timeout=5.0)
        except queue.Empty:
            return
        if first is None:
            return
        if first.WhichOneof("kind") != "hello":
            yield self.refusal(0, 0, "hello", "the first message must be a hello")
            return
        why = self.check_hello(first.hello)
        if why:
            yield self.refusal(0, 0, "hello", why)
            return
        yield self.msg(robot=self.description_message())
        yield from self.control_loop(inbox, outbox, context, watching=not first.hello.joint_names)

    def description_message(self):
        pb, d = self.pb, self.desc
        fields = pb.JointLimits.DESCRIPTOR.fields_by_name
        camera = None
        if d.get("camera"):
            camera = pb.CameraInfo(**{k: d["camera"][k] for k in pb.CameraInfo.DESCRIPTOR.fields_by_name})
        return pb.RobotDescription(
            protocol_version=PROTOCOL_VERSION,
            robot=self.robot_name,
            joints=[pb.JointLimits(**{k: lim[k] for k in fields}) for lim in self.limits],
            control_rate_hz=1.0 / self.control_dt,
            command_space=pb.COMMAND_SPACE_POSITION_TARGET if self.position_targets else pb.COMMAND_SPACE_JOINT_POSITION,
            max_first_step=self.max_step or 0.0,
            max_plan_steps=int(d.get("max_plan_steps", 0)),
            camera=camera,
            task=d.get("task", ""),
            episode_steps=int(d.get("episode_steps", 0)),
            can_reset=bool(d.get("can_reset", False)),
            has_expert=bool(d.get("has_expert", False)),
            success_ticks=d.get("success_ticks"),
        )

    def event_message(self, e: dict):
        pb = self.pb
        kind = e["kind"]
        if kind == "object_moved":
            body = dict(object_moved=pb.ObjectMoved(**{k: float(e.get(k, 0.0)) for k in ("dx_m", "dy_m", "dz_m", "dtheta_rad")}))
        elif kind == "goal_moved":
            body = dict(goal_moved=pb.GoalMoved(goal=[float(v) for v in e["goal"]]))
        elif kind == "blackout":
            body = dict(blackout=pb.Blackout(until_tick=int(e.get("until_tick", 0))))
        else:
            raise ValueError(f"the driver reported an event of kind {kind!r}")
        return self.msg(event=pb.Event(tick=int(e["tick"]), **body))

    def control_loop(self, inbox, outbox, context, watching=False):
        pb, j, dt = self.pb, len(self.limits), self.control_dt
        q, _, _ = self.robot.read_state()
        mode, cause, reason = pb.MODE_IDLE, pb.HOLD_CAUSE_UNSPECIFIED, ""
        if self.latched:
            mode, cause, reason = pb.MODE_STOPPED, pb.HOLD_CAUSE_STOP, f"{self.latched} (latched; clear the stop to move)"
        hold_at, last_cmd = list(q), list(self.robot.initial_command())
        # The first point of a plan is checked against this (and ramped from the last command).
        reference = lambda q: last_cmd if self.position_targets else q  # noqa: E731
        what = "last command" if self.position_targets else "measured"
        expert, seed, episode = False, 0, 0
        plan = None  # dict(id, rows, dt, ticks, ramp_ticks, ramp_from)
        scheduled = None  # a plan segment to start at a later bridge time
        last_seq = None
        last_heard = time.monotonic()
        client_gone = False
        tick = 0
        next_tick = time.monotonic() + dt

        def hold(new_mode, new_cause, why, at):
            nonlocal mode, cause, reason, hold_at, plan, scheduled, expert
            mode, cause, reason, hold_at, plan, scheduled = new_mode, new_cause, why, list(at), None, None
            expert = False

        while context.is_active():
            # Acknowledgements go out as they come, until the tick is due.
            while True:
                wait = next_tick - time.monotonic()
                if wait <= 0:
                    break
                try:
                    yield outbox.get(timeout=wait)
                except queue.Empty:
                    break
            # A late tick delays the next ones (no burst to catch up).
            now = time.monotonic()
            next_tick = next_tick + dt if next_tick + dt > now else now + dt
            q, qd, stamp_ns = self.robot.read_state()
            refusals = []
            due = []
            while not client_gone:
                try:
                    m = inbox.get_nowait()
                except queue.Empty:
                    break
                if m is None:
                    client_gone = True
                    break
                last_heard = time.monotonic()
                kind = m.WhichOneof("kind")
                if kind == "hello":
                    refusals.append(self.refusal(0, 0, "hello", "a session has one hello"))
                elif kind == "stop":
                    hold(pb.MODE_STOPPED, pb.HOLD_CAUSE_STOP, f"stopped by the client: {m.stop.reason}", q)
                    self.latched = reason
                    due.clear()
                elif kind == "clear_stop" and mode == pb.MODE_STOPPED:
                    self.latched = None
                    hold(pb.MODE_HOLDING, pb.HOLD_CAUSE_REQUESTED, "stop cleared; holding", hold_at)
                elif kind == "hold" and mode != pb.MODE_STOPPED:
                    hold(pb.MODE_HOLDING, pb.HOLD_CAUSE_REQUESTED, "hold requested", q)
                    due.clear()
                elif kind == "reset":
                    r = m.reset
                    if not self.desc.get("can_reset"):
                        refusals.append(self.refusal(0, 0, "reset", "this robot cannot reset its scene"))
                        continue
                    if r.expert and not self.desc.get("has_expert"):
                        refusals.append(self.refusal(0, 0, "reset", "this robot has no controller of its own"))
                        continue
                    if mode == pb.MODE_STOPPED:
                        refusals.append(self.refusal(0, 0, "stopped", "the bridge is stopped; clear the stop first"))
                        continue
                    names = {pb.Perturbation.KIND_OBJECT: "object", pb.Perturbation.KIND_GOAL: "goal", pb.Perturbation.KIND_BLACKOUT: "blackout"}
                    bad = [p for p in r.perturbations if p.kind not in names]
                    if bad:
                        refusals.append(self.refusal(0, 0, "reset", f"a perturbation of unknown kind {bad[0].kind}"))
                        continue
                    try:
                        self.robot.reset(
                            int(r.seed),
                            [dict(kind=names[p.kind], tick=int(p.tick), duration_ticks=int(p.duration_ticks)) for p in r.perturbations],
                        )
                    except ValueError as e:
                        refusals.append(self.refusal(0, 0, "reset", str(e)))
                        continue
                    q, qd, stamp_ns = self.robot.read_state()
                    last_cmd = list(self.robot.initial_command())
                    hold(pb.MODE_IDLE, pb.HOLD_CAUSE_UNSPECIFIED, "", last_cmd)
                    expert, seed, tick = bool(r.expert), int(r.seed), 0
                    episode += 1
                    if expert:
                        mode = pb.MODE_EXECUTING
                    due.clear()
                elif kind == "plan":
                    p = m.plan
                    if expert:
                        refusals.append(
                            self.refusal(p.plan_id, p.sequence, "expert", "the robot's own controller drives this episode")
                        )
                        continue
                    if watching:
                        refusals.append(
                            self.refusal(p.plan_id, p.sequence, "hello", "a client that named no joints only watches")
                        )
                        continue
                    if mode == pb.MODE_STOPPED:
                        refusals.append(
                            self.refusal(p.plan_id, p.sequence, "stopped", "the bridge is stopped; clear the stop first")
                        )
                        continue
                    if last_seq is not None and p.sequence <= last_seq:
                        refusals.append(
                            self.refusal(
                                p.plan_id,
                                p.sequence,
                                "sequence",
                                f"sequence {p.sequence} after {last_seq}: out of order or repeated",
                            )
                        )
                        continue
                    last_seq = p.sequence
                    if p.steps * j != len(p.positions) or (p.velocities and len(p.velocities) != len(p.positions)):
                        why = f"{p.steps} steps with {len(p.positions)} positions and {len(p.velocities)} velocities for {j} joints"
                        refusals.append(self.refusal(p.plan_id, p.sequence, "shape", why))
                        continue
                    if p.WhichOneof("start") == "start_time_ns" and p.start_time_ns > time.time_ns():
                        scheduled = p  # waits; a newer plan replaces it
                    else:
                        scheduled = None
                        due.append(p)
            if scheduled is not None and scheduled.start_time_ns <= time.time_ns():
                due.append(scheduled)
                scheduled = None
            for p in due:
                # A plan that started in the past is entered where it is
                # now (or at its splice index, if that is later).
                late = 0
                if p.WhichOneof("start") == "start_time_ns" and math.isfinite(p.dt_secs) and p.dt_secs > 0:
                    late = int(max(time.time_ns() - p.start_time_ns, 0) * 1e-9 / p.dt_secs)
                if late >= p.steps:
                    why = f"its {p.steps} steps of {p.dt_secs} s ended before it arrived ({late} steps late)"
                    refusals.append(self.refusal(p.plan_id, p.sequence, "expired", why))
                    continue
                entered = min(max(p.splice_index, late), max(p.steps, 1) - 1)
                positions = list(p.positions)[entered * j :] if entered else list(p.positions)
                try:
                    check_plan(
                        self.limits,
                        positions,
                        p.dt_secs,
                        reference(q),
                        self.max_step,
                        p.valid_until_ns,
                        time.time_ns(),
                        what,
                    )
                except Refused as r:
                    refusals.append(self.refusal(p.plan_id, p.sequence, r.rule, r.reason))
                    continue
                rows = [positions[t * j : (t + 1) * j] for t in range(len(positions) // j)]
                # A first plan (or one after a hold) starts with a ramp at
                # a quarter of the speed limit.
                ramp = 0
                if mode != pb.MODE_EXECUTING:
                    ramp = max(
                        math.ceil(abs(rows[0][k] - last_cmd[k]) / (0.25 * lim["velocity_max"] * dt))
                        for k, lim in enumerate(self.limits)
                    )
                plan = dict(id=p.plan_id, rows=rows, dt=p.dt_secs, ticks=0, ramp=ramp, ramp_from=list(last_cmd))
                mode, cause, reason = pb.MODE_EXECUTING, pb.HOLD_CAUSE_UNSPECIFIED, ""
            if client_gone and mode != pb.MODE_STOPPED:
                hold(pb.MODE_HOLDING, pb.HOLD_CAUSE_CLIENT_GONE, "the client went away; holding", q)
            quiet = time.monotonic() - last_heard
            if self.robot.task_over() and mode not in (pb.MODE_STOPPED, pb.MODE_HOLDING, pb.MODE_IDLE):
                hold(pb.MODE_HOLDING, pb.HOLD_CAUSE_TASK_OVER, "the task's episode is over; holding", last_cmd)
            if mode == pb.MODE_EXECUTING and quiet > self.watchdog_secs:
                hold(pb.MODE_HOLDING, pb.HOLD_CAUSE_WATCHDOG, f"watchdog: nothing from the client for {quiet:.2f} s", q)
            if self.robot.estop() and mode != pb.MODE_STOPPED:
                hold(pb.MODE_STOPPED, pb.HOLD_CAUSE_FAULT, "the robot's e-stop is pressed", q)
            # This tick's target.
            ramping, index, plan_id = False, 0, plan["id"] if plan else 0
            target = hold_at
            if expert and mode == pb.MODE_EXECUTING:
                target = list(self.robot.expert_command())
            elif plan is not None and mode == pb.MODE_EXECUTING:
                rows = plan["rows"]
                if plan["ticks"] < plan["ramp"]:
                    ramping = True
                    plan["ticks"] += 1
                    s = plan["ticks"] / plan["ramp"]
                    target = [f + (r - f) * s for f, r in zip(plan["ramp_from"], rows[0])]
                else:
                    pos = (plan["ticks"] - plan["ramp"]) * dt / plan["dt"]
                    plan["ticks"] += 1
                    i0 = min(int(pos), len(rows) - 1)
                    i1 = min(i0 + 1, len(rows) - 1)
                    f = min(max(pos - i0, 0.0), 1.0)
                    index = i0
                    target = [a + (b - a) * f for a, b in zip(rows[i0], rows[i1])]
                    if pos >= len(rows) - 1:
                        hold(pb.MODE_HOLDING, pb.HOLD_CAUSE_PLAN_FINISHED, f"plan {plan_id} finished; holding", rows[-1])
            # The last line: inside the limits and the speed limit from the
            # last command, whatever happened above.
            cmd = last_line(target, last_cmd, self.limits, dt)
            self.robot.command(cmd)
            last_cmd = cmd
            q, qd, stamp_ns = self.robot.read_state()
            tick += 1
            for r in refusals:
                yield r
            # What the task did this tick comes before the tick's status.
            for e in self.robot.take_events():
                yield self.event_message(e)
            yield self.msg(
                status=pb.Status(
                    bridge_time_ns=time.time_ns(),
                    mode=pb.MODE_RAMPING if ramping else mode,
                    executing_plan_id=plan_id,
                    executing_index=index,
                    position=q,
                    velocity=qd,
                    measured_time_ns=stamp_ns,
                    estop=mode == pb.MODE_STOPPED,
                    hold_reason=reason,
                    hold_cause=cause,
                    goal=self.robot.goal(),
                    task_success=self.robot.task_success(),
                    command=cmd,
                    tick=tick,
                    seed=seed,
                    expert=expert,
                    episode=episode,
                )
            )
            pts = self.robot.tracked_points()
            if pts is not None:
                x, y, vis = pts
                yield self.msg(points=pb.TrackedPoints(stamp_ns=time.time_ns(), x_px=x, y_px=y, visible=vis))
            image = self.robot.frame()
            if image is not None:
                fmt, data = image
                yield self.msg(frame=pb.Frame(tick=tick, format=fmt, data=data))
            if client_gone:
                return


def make_driver(args) -> RobotDriver:
    if args.dry_run:
        if not args.robot:
            raise SystemExit("--dry-run needs --robot FILE.json (kubm bridge describe --sim TASK --out FILE.json)")
        return DryRunRobot(args.robot)
    if not args.driver:
        raise SystemExit("no robot: pass --dry-run, or --driver module:Class (a RobotDriver for your robot)")
    module, _, cls = args.driver.partition(":")
    try:
        return getattr(importlib.import_module(module), cls)()
    except (ImportError, AttributeError) as e:
        raise SystemExit(f"--driver {args.driver}: {e}")


def add_server_args(ap: argparse.ArgumentParser) -> None:
    """The flags every bridge built on this module takes (address, token, safety, TLS)."""
    ap.add_argument("--listen", default="127.0.0.1:50051", help="address (port 0: any free port; printed)")
    ap.add_argument("--token", default=os.environ.get("KUBM_BRIDGE_TOKEN"), help="shared secret (or KUBM_BRIDGE_TOKEN)")
    ap.add_argument("--watchdog-secs", type=float, default=0.3, help="hold when the client is quiet this long")
    ap.add_argument("--max-step", type=float, default=0.2, help="largest first step from the joints (or the last command)")
    ap.add_argument("--proto", default=DEFAULT_PROTO_ROOT, help="folder holding kubm/bridge/v1/bridge.proto")
    ap.add_argument("--tls-cert", help="serve over TLS with this certificate chain (PEM; with --tls-key)")
    ap.add_argument("--tls-key", help="the certificate's private key (PEM)")


def check_server_args(args) -> None:
    """Refuses a token or safety value that would not protect anything (before any robot starts)."""
    if not args.token:
        raise SystemExit("--token: an empty token would let any client in")
    for flag, value in (("--watchdog-secs", args.watchdog_secs), ("--max-step", args.max_step)):
        if not (math.isfinite(value) and value > 0):
            raise SystemExit(f"{flag} {value}: expected a finite number above 0")
    # The same bound as `kubm bridge serve`: a robot left moving on a plan for
    # longer than this after its client went quiet is not held by a watchdog.
    if args.watchdog_secs > MAX_WATCHDOG_SECS:
        raise SystemExit(f"--watchdog-secs {args.watchdog_secs}: expected at most {MAX_WATCHDOG_SECS} s")
    if bool(args.tls_cert) != bool(args.tls_key):
        raise SystemExit("--tls-cert and --tls-key go together")


def serve(args, pb, rpc, robot: RobotDriver, what: str) -> int:
    """Serves `robot` behind the protocol until interrupted; prints the address first."""
    check_server_args(args)
    bridge = Bridge(pb, robot, args.token, args.watchdog_secs, args.max_step)
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    rpc.add_BridgeServicer_to_server(bridge, server)
    if args.tls_cert:
        try:
            with open(args.tls_key, "rb") as k, open(args.tls_cert, "rb") as c:
                creds = grpc.ssl_server_credentials([(k.read(), c.read())])
        except OSError as e:
            raise SystemExit(f"--tls-cert/--tls-key: {e}")
        port = server.add_secure_port(args.listen, creds)
    else:
        port = server.add_insecure_port(args.listen)
    if port == 0:
        raise SystemExit(f"--listen {args.listen}: cannot bind")
    server.start()
    host = args.listen.rsplit(":", 1)[0]
    print(f"listening on {host}:{port} ({bridge.robot_name}, {what}{', TLS' if args.tls_cert else ''})", flush=True)
    try:
        server.wait_for_termination()
    except KeyboardInterrupt:
        server.stop(grace=0.5)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_server_args(ap)
    ap.add_argument("--dry-run", action="store_true", help="no hardware: commands become the measured state")
    ap.add_argument("--robot", help="robot file for --dry-run (kubm bridge describe)")
    ap.add_argument("--driver", help="module:Class of a RobotDriver for a real robot")
    args = ap.parse_args(argv)
    check_server_args(args)
    pb, rpc = load_protocol(args.proto)
    robot = make_driver(args)
    return serve(args, pb, rpc, robot, "dry run" if args.dry_run else args.driver)


if __name__ == "__main__":
    sys.exit(main())
