"""The twin view's pure part: what the bus has shown, turned into a snapshot a page can draw.

TwinModel builds on gateway.monitor.MonitorView (the bus decoded into the gateway's status, setpoints, rod
readings, the joystick, DM1 frames, rates and rejected frames) and adds what a drawing needs:

  - the crane's linkage from the raw rod extensions (the sensors' view) through the kinematic layer's forward
    map, every hinge from the machine file (`linkage`), and the gateway's own estimated CGD from GatewayStatus;
  - the reachable workspace (the boom x arm stroke rectangle mapped to CGD positions) and the coordinator's
    reach and height limits (`scene`);
  - the CGD's trail over the last TRAIL_S, and the line the coordinator holds, reconstructed from the stick
    the way the coordinator starts and re-latches it (`next_line`; the line itself is not on the bus);
  - rod velocities and accelerations from the sensor readings (a quadratic fit over ROD_FIT_S), with their
    limits; spool setpoints and the speed cap, as plot samples;
  - active DTCs from the last complete DM1 with the fault's name, text and recovery (gateway.safety), and the
    wall-clock time each first reached the viewer.

No bus, no clock of its own, no threads: feed() frames with their bus time (and the host's wall time when the
viewer got them), snapshot() the state. The shell (sources, server) owns the threads.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from ..actuators import ACTUATORS
from ..codec import GatewayDatabase
from ..config import GatewayConfig, frame_database
from ..coordinator import Line, pose_from_rods, shape_stick
from ..j1939 import PGN_DM1, PGN_TP_CM, PGN_TP_DT, Dm1Message, parse_id, read_dm1s
from ..kinematics.cylinders import joint_angles_from_lengths
from ..kinematics.geometry import CHILD_LINK, LINK_ARM, LINK_BOOM, PARENT_LINK, Machine
from ..kinematics.inverse import forward
from ..kinematics.modes import Mode, Recommendation
from ..monitor import MonitorView
from ..protocol import CGD_SPEED_M_S, UNFAV_SIGNALS, ActiveMode, SpeedMode, State

TRAIL_S = 8.0
"""How much of the CGD's path the view keeps behind it."""
TRAIL_STEP_M = 0.004
"""A trail point is kept when the CGD moved at least this far from the last one (or TRAIL_DT_S passed)."""
TRAIL_DT_S = 0.25
HISTORY_S = 30.0
"""How far back the plot samples reach (/api/history)."""
PLOT_S = 20.0
"""The span the page's plots show."""
SAMPLE_DT_S = 0.05
"""Plot samples are taken at most this often, in bus time (20 per second)."""
ROD_FIT_S = 0.3
"""Rod velocity and acceleration: a quadratic fit over the readings of this last stretch of bus time."""
ROD_KEEP_S = 0.6
REST_SPEED_M_S = 0.005
"""The CGD is at rest (the coordinator drops its held line) below this speed with the stick at neutral."""
TIME_BACK_S = 0.5
"""Bus time going back by more than this is a new recording (another bench session): the history restarts."""
WORKSPACE_EDGE_SAMPLES = 48
SENSOR_INDEX: dict[str, int] = {a.sensor_message: i for i, a in enumerate(ACTUATORS)}
"""The rod sensor's DBC message name -> its cylinder index (MonitorView names each frame it saw)."""
HEAD_OUTLINE_M: tuple[tuple[float, float], ...] = ((-0.25, 0.05), (0.25, 0.05), (0.32, -0.75), (-0.32, -0.75))
"""The felling head's outline in the CGD frame (origin A): illustrative, the machine file has no head shape."""
CARRIER_OUTLINE_M: tuple[tuple[float, float], ...] = ((-1.2, -1.3), (2.2, -1.3), (2.2, -2.0), (-1.2, -2.0))
"""The carrier under the turntable, base frame: illustrative, the machine file has no carrier."""

STATE_TEXT: dict[State, str] = {
    State.INIT: "starting up",
    State.WAIT_NEUTRAL: "waiting for the joystick at neutral",
    State.READY: "ready: press enable to move",
    State.ACTIVE: "active: the gateway moves the crane",
    State.FAULT: "fault: valves neutral until recovered",
}
FLAG_TEXT: dict[Mode, str] = {
    Mode.ROD_ACCEL: "rod acceleration at its limit",
    Mode.ROD_JERK: "rod jerk at its limit",
    Mode.MAX_REACH: "approaching maximum reach",
    Mode.MIN_REACH: "approaching minimum reach",
    Mode.STROKE_END: "a rod near its stroke end",
    Mode.PUMP_FLOW: "pump flow at its limit",
    Mode.SINGULARITY: "near a singular pose",
    Mode.VELOCITY_RATIO: "cylinders out of step (velocity ratio)",
}
"""The unfavourable modes as the paper names them, one line each."""
RECOMMENDATION_TEXT: dict[Recommendation, str] = {
    Recommendation.NONE: "No advice: move as you like",
    Recommendation.REDUCE_SPEED: "Reduce speed: the rods accelerate near their limit",
    Recommendation.APPROACHING_MAX_REACH: "Approaching maximum reach: the head slows down",
    Recommendation.APPROACHING_MIN_REACH: "Approaching minimum reach: the head slows down",
    Recommendation.STROKE_END: "A cylinder is near its end stop",
    Recommendation.PUMP_FLOW_LIMIT: "Pump flow limit: the motion is scaled down",
    Recommendation.NEAR_SINGULARITY: "Near a singular pose: the motion is slowed",
    Recommendation.CYLINDERS_OUT_OF_STEP: "Cylinders out of step: check the hydraulics",
    Recommendation.RELEASE_TO_NEUTRAL: "Release the joystick to neutral",
    Recommendation.PRESS_ENABLE: "Press the enable button to move",
    Recommendation.FAULT: "Fault: motion stopped, see the trouble codes",
}
"""What the cab display would say for each recommendation code of GatewayStatus."""


def _fault_table() -> dict[tuple[int, int], tuple[str, str, str]]:
    """(spn, fmi) -> (name, text, recovery) of every gateway fault, from gateway.safety (its docs/faults.md table)."""
    from .. import safety

    recovery = getattr(safety, "_RECOVERY", {})
    return {(f.spn, f.fmi): (f.name, f.text, recovery.get(f.kind, "see docs/faults.md")) for f in safety.Fault}


def _named(enum: Any, value: Any) -> str:
    """An enum member's name for a bus value, or '?N' for a value the enum does not have."""
    try:
        return enum(int(value)).name
    except (ValueError, TypeError):
        return f"?{value}"


def _text(enum: Any, name: str, table: Any) -> Any:
    """The table's entry for an enum member's name; None for a bus value the enum does not have."""
    member = enum.__members__.get(name)
    return None if member is None else table.get(member)


def _finite(value: float | None, digits: int = 6) -> float | None:
    """A JSON-safe number: rounded, None for NaN, infinity or nothing."""
    if value is None or not math.isfinite(value):
        return None
    return round(float(value), digits)


def _pt(x: float, y: float) -> list[float]:
    """A point as JSON, at the tenth of a millimetre."""
    return [round(float(x), 4), round(float(y), 4)]


def _on_link(pose: tuple[float, float, float, float], local: Sequence[float]) -> tuple[float, float]:
    """World position of a point fixed in a link: (origin x, origin y, cos, sin) applied to its local (x, y)."""
    ox, oy, c, s = pose
    return ox + c * local[0] - s * local[1], oy + s * local[0] + c * local[1]


def _foot(machine: Machine, link: int, local: Sequence[float]) -> tuple[float, float]:
    """Where a hinge's bracket meets its link's axis (link frame): the nearest axis point of the boom or arm,
    the link's origin for the turntable and the CGD frame."""
    length = {LINK_BOOM: machine.boom_length_m, LINK_ARM: machine.arm_length_m}.get(link)
    return (0.0, 0.0) if length is None else (min(max(local[0], 0.0), length), 0.0)


def linkage(machine: Machine, extension_m: Sequence[float]) -> dict[str, Any] | None:
    """The crane drawn from rod extensions: pivots, links, each cylinder's barrel and rod, the head; None if a
    rod length cannot close its joint's triangle (a reading no pose has)."""
    lengths = tuple(e + c.retracted_m for e, c in zip(extension_m, machine.cylinders))
    t1, t2, cgd, valid = joint_angles_from_lengths(machine, lengths)  # type: ignore[arg-type]
    if not valid:
        return None
    bx, by, ax, ay = forward(machine, float(t1), float(t2))
    poses = [(0.0, 0.0, 1.0, 0.0), (0.0, 0.0, math.cos(t1), math.sin(t1)), (bx, by, math.cos(t2), math.sin(t2)),
             (ax, ay, math.cos(cgd), math.sin(cgd))]
    cylinders = []
    for i, cyl in enumerate(machine.cylinders):
        parent, child = PARENT_LINK[i], CHILD_LINK[i]
        px, py = _on_link(poses[parent], cyl.base_local_m)
        qx, qy = _on_link(poses[child], cyl.rod_local_m)
        length = math.hypot(qx - px, qy - py)
        barrel = min(cyl.retracted_m - 0.1, length)
        ux, uy = (qx - px) / length, (qy - py) / length
        cylinders.append({"name": cyl.name, "base": _pt(px, py), "rod_end": _pt(qx, qy),
                          "base_foot": _pt(*_on_link(poses[parent], _foot(machine, parent, cyl.base_local_m))),
                          "rod_foot": _pt(*_on_link(poses[child], _foot(machine, child, cyl.rod_local_m))),
                          "barrel_end": _pt(px + ux * barrel, py + uy * barrel), "length_m": round(length, 5),
                          "extension_m": round(float(extension_m[i]), 5)})
    return {"o1": _pt(0.0, 0.0), "b": _pt(bx, by), "a": _pt(ax, ay), "theta1_rad": round(float(t1), 6),
            "theta2_rad": round(float(t2), 6), "cgd_rad": round(float(cgd), 6), "cylinders": cylinders,
            "head": [_pt(*_on_link(poses[3], p)) for p in HEAD_OUTLINE_M]}


def workspace_outline(machine: Machine, samples: int = WORKSPACE_EDGE_SAMPLES) -> list[list[float]]:
    """The CGD positions the boom and arm strokes reach: the stroke rectangle's boundary through the forward map."""
    sb, sa = (c.stroke_m for c in machine.cylinders[:2])
    u = np.linspace(0.0, 1.0, samples, endpoint=False)
    eb = np.concatenate([u * sb, np.full(samples, sb), (1 - u) * sb, np.zeros(samples)])
    ea = np.concatenate([np.zeros(samples), u * sa, np.full(samples, sa), (1 - u) * sa])
    lengths = (eb + machine.cylinders[0].retracted_m, ea + machine.cylinders[1].retracted_m,
               np.full(eb.shape, machine.cylinders[2].retracted_m))
    t1, t2, _, valid = joint_angles_from_lengths(machine, lengths)
    _, _, ax, ay = forward(machine, t1, t2)
    return [_pt(x, y) for x, y, ok in zip(ax, ay, np.broadcast_to(valid, ax.shape)) if ok]


def rod_velocity_limits_m_s(machine: Machine) -> list[float]:
    """Per cylinder, the rod speed one valve section's full flow gives when extending (the plots' limit line)."""
    q_m3_s = machine.hydraulics.valve_flow_l_min / 60_000.0
    return [round(q_m3_s / c.piston_area_m2, 4) for c in machine.cylinders]


def scene(machine: Machine, px_per_m: float = 60.0) -> dict[str, Any]:
    """What does not change while the view runs: the workspace, the limits, the drawing's scale and extent."""
    outline = workspace_outline(machine)
    a = machine.approach
    xs = [p[0] for p in outline] + [c[0] for c in CARRIER_OUTLINE_M] + [a.max_reach_m]
    ys = [p[1] for p in outline] + [c[1] for c in CARRIER_OUTLINE_M]
    top = max(ys) + 0.6
    return {
        "machine": machine.name, "source": machine.source, "px_per_m": px_per_m,
        "x_min_m": math.floor(min(xs) - 0.6), "x_max_m": math.ceil(max(xs) + 1.0),
        "y_min_m": math.floor(min(ys) - 0.4), "y_max_m": math.ceil(top),
        "workspace": outline, "carrier": [_pt(*p) for p in CARRIER_OUTLINE_M],
        "reach_m": [a.min_reach_m, a.max_reach_m],
        "height_band_m": [_finite(a.min_height_m), _finite(a.max_height_m)], "approach_height_m": a.height_m,
        "cylinders": [c.name for c in machine.cylinders],
        "stroke_m": [c.stroke_m for c in machine.cylinders],
        "rod_velocity_limit_m_s": rod_velocity_limits_m_s(machine),
        "rod_accel_limit_m_s2": list(machine.limits.rod_accel_limit_m_s2),
        "history_s": HISTORY_S, "plot_s": PLOT_S, "trail_s": TRAIL_S,
    }


def rod_rates(samples: Sequence[tuple[float, float]], now_s: float, fit_s: float = ROD_FIT_S
              ) -> tuple[float | None, float | None]:
    """Rod velocity and acceleration at the last reading: a quadratic least-squares fit over fit_s of readings."""
    pts = [(t, e) for t, e in samples if t >= now_s - fit_s]
    if len(pts) < 5 or pts[-1][0] - pts[0][0] < fit_s * 0.5:
        return None, None
    t = np.array([p[0] for p in pts]) - pts[-1][0]
    e = np.array([p[1] for p in pts])
    c2, c1, _ = np.polyfit(t, e, 2)
    return float(c1), float(2.0 * c2)


def next_line(line: Line | None, stick: tuple[float, float], at: tuple[float, float], speed_m_s: float,
              relatch_rad: float) -> Line | None:
    """The coordinator's held line after this stick, reconstructed: a motion from rest starts one at the CGD
    along the stick, a turn beyond relatch_rad starts a new one, a let-go stick keeps it until the CGD rests."""
    m = math.hypot(*stick)
    if m == 0.0:
        return None if speed_m_s < REST_SPEED_M_S else line
    ux, uy = stick[0] / m, stick[1] / m
    if line is None or ux * line.ux + uy * line.uy < math.cos(relatch_rad):
        return Line(at[0], at[1], ux, uy)
    return line


def fault_entries(dm1: Dm1Message | None, first_seen: dict[tuple[int, int], tuple[float, float]]
                  ) -> list[dict[str, Any]]:
    """The active DTCs of the last DM1 with name, text and recovery, and when each first reached the viewer."""
    if dm1 is None:
        return []
    table = _fault_table()
    out = []
    for d in dm1.dtcs:
        name, text, recovery = table.get((d.spn, d.fmi), (f"SPN {d.spn}", "unknown trouble code", "-"))
        t_s, wall_s = first_seen.get((d.spn, d.fmi), (dm1.t_s, math.nan))
        out.append({"spn": d.spn, "fmi": d.fmi, "occurrence": d.occurrence, "name": name, "text": text,
                    "recovery": recovery, "since_t_s": _finite(t_s), "since_wall_s": _finite(wall_s)})
    return out


@dataclass
class TwinModel:
    """Everything the view knows: a MonitorView fed with every frame, and the view's own history."""

    machine: Machine
    config: GatewayConfig = field(default_factory=GatewayConfig)
    db: GatewayDatabase | None = None
    view: MonitorView = field(init=False)
    rods: list[deque] = field(init=False)
    trail: deque = field(init=False)
    samples: deque = field(init=False)
    line: Line | None = field(init=False, default=None)
    dm1: Dm1Message | None = field(init=False, default=None)
    first_seen: dict[tuple[int, int], tuple[float, float]] = field(init=False, default_factory=dict)
    status_pose: tuple[float, float] | None = field(init=False, default=None)
    status_wall_s: float | None = field(init=False, default=None)
    frame_wall_s: float | None = field(init=False, default=None)
    frames: int = field(init=False, default=0)
    last_sample_t_s: float = field(init=False, default=-math.inf)

    def __post_init__(self) -> None:
        if self.db is None:
            self.db = frame_database(self.config)
        self.reset()

    def reset(self) -> None:
        """Forget everything seen (a seek back in a log, a new bench session); the database is kept."""
        self.view = MonitorView(self.db)  # type: ignore[arg-type]
        self.rods = [deque() for _ in ACTUATORS]
        self.trail = deque()
        self.samples = deque()
        self.line = None
        self.dm1 = None
        self.first_seen = {}
        self.status_pose = None
        self.status_wall_s = None
        self.frame_wall_s = None
        self.frames = 0
        self.last_sample_t_s = -math.inf

    def feed(self, t_s: float, arbitration_id: int, data: bytes, is_extended: bool = True,
             wall_s: float | None = None) -> None:
        """One frame seen on the bus at bus time t_s, reaching the viewer at host wall time wall_s."""
        if self.frames and t_s < self.view.last_t_s - TIME_BACK_S:
            self.reset()
        v = self.view
        had_status, had_js, had_rejected = v.status, v.joystick, sum(v.rejected.values())
        v.feed(t_s, arbitration_id, data, is_extended)
        self.frames += 1
        self.frame_wall_s = wall_s
        if v.status is not had_status:
            self._on_status(wall_s)
        i = SENSOR_INDEX.get(v.seen[-1][1]) if v.seen else None
        if i is not None and i in v.rods_m and sum(v.rejected.values()) == had_rejected:
            q = self.rods[i]
            q.append((t_s, v.rods_m[i]))
            while q and q[0][0] < t_s - ROD_KEEP_S:
                q.popleft()
        if v.joystick is not had_js:
            self._on_stick()
        if is_extended and parse_id(arbitration_id).pgn in (PGN_DM1, PGN_TP_CM, PGN_TP_DT):
            self._on_dm1_frame(t_s, wall_s)
        if t_s - self.last_sample_t_s >= SAMPLE_DT_S:
            self.last_sample_t_s = t_s
            self._sample(t_s)

    def _on_status(self, wall_s: float | None) -> None:
        """A GatewayStatus arrived: remember the sensors' CGD at that moment (the disagreement's other side)."""
        self.status_wall_s = wall_s
        pose = self.sensor_pose()
        self.status_pose = None if pose is None else (pose.x_m, pose.y_m)

    def _on_stick(self) -> None:
        """A joystick frame: follow the coordinator's held line while ACTIVE in coordinated mode."""
        s, js = self.view.status, self.view.joystick
        pose = self.sensor_pose()
        if (s is None or js is None or pose is None or int(s["GatewayState"]) != State.ACTIVE
                or int(s["ActiveMode"]) != ActiveMode.COORDINATED or not js.valid):
            self.line = None
            return
        c = self.config.coordination
        stick = shape_stick(js.x, js.y, c.deadband, c.expo)
        self.line = next_line(self.line, stick, (pose.x_m, pose.y_m), self._cgd_speed_m_s(), c.path_relatch_rad)

    def _on_dm1_frame(self, t_s: float, wall_s: float | None) -> None:
        """A DM1 or transport frame: when it completes a DM1 from the gateway, that DM1 is the active list."""
        done = read_dm1s(list(self.view.dm1_frames), self.view.db.gateway_sa)
        if not done or done[-1].t_s != t_s:
            return
        self.dm1 = done[-1]
        keys = {(d.spn, d.fmi) for d in self.dm1.dtcs}
        self.first_seen = {k: v for k, v in self.first_seen.items() if k in keys}
        for k in keys:
            self.first_seen.setdefault(k, (t_s, math.nan if wall_s is None else wall_s))

    def sensor_pose(self) -> Any:
        """The pose the raw rod readings give (coordinator.pose_from_rods), None until all three were seen."""
        rods = self.view.rods_m
        if len(rods) < len(ACTUATORS):
            return None
        ext = tuple(rods[i] for i in range(len(ACTUATORS)))
        return pose_from_rods(self.machine, ext, (0.0, 0.0, 0.0))  # type: ignore[arg-type]

    def _cgd_speed_m_s(self) -> float:
        """The CGD's speed over the last trail points (for the held line's rest test)."""
        if len(self.trail) < 2:
            return 0.0
        (t0, x0, y0), (t1, x1, y1) = self.trail[-2], self.trail[-1]
        pose = self.sensor_pose()
        if pose is not None and self.view.last_t_s > t1:
            t0, x0, y0, t1, x1, y1 = t1, x1, y1, self.view.last_t_s, pose.x_m, pose.y_m
        return math.hypot(x1 - x0, y1 - y0) / max(t1 - t0, 1e-3)

    def _sample(self, t_s: float) -> None:
        """A plot sample and a trail point at bus time t_s."""
        rates = [rod_rates(q, t_s) for q in self.rods]
        s = self.view.status
        spools = [self.view.spools.get(i) for i in range(len(ACTUATORS))]
        self.samples.append({"t_s": round(t_s, 4), "rod_velocity_m_s": [_finite(v) for v, _ in rates],
                             "rod_accel_m_s2": [_finite(a) for _, a in rates], "spool_permille": spools,
                             "speed_cap": None if s is None else _finite(float(s["SpeedCapFactor"]), 4)})
        while self.samples and self.samples[0]["t_s"] < t_s - HISTORY_S:
            self.samples.popleft()
        pose = self.sensor_pose()
        if pose is not None and pose.valid:
            last = self.trail[-1] if self.trail else None
            if last is None or math.hypot(pose.x_m - last[1], pose.y_m - last[2]) >= TRAIL_STEP_M \
                    or t_s - last[0] >= TRAIL_DT_S:
                self.trail.append((t_s, pose.x_m, pose.y_m))
        while self.trail and self.trail[0][0] < t_s - TRAIL_S:
            self.trail.popleft()

    def snapshot(self) -> dict[str, Any]:
        """The view as JSON-ready data: the /api/state document (without seq and the source's playback)."""
        v, s = self.view, self.view.status
        pose = self.sensor_pose()
        ext = [_finite(v.rods_m.get(i)) for i in range(len(ACTUATORS))]
        est = None
        flags: list[str] = []
        doc: dict[str, Any] = {"t_s": _finite(v.last_t_s, 4), "frames": self.frames,
                               "frame_wall_s": _finite(self.frame_wall_s), "status_wall_s": _finite(self.status_wall_s)}
        if s is None:
            doc.update(state=None, state_text="no GatewayStatus seen yet", mode=None, speed_mode=None,
                       speed_mode_m_s=None, speed_cap=None, recommendation=None, recommendation_text=None)
        else:
            state, speed_mode = _named(State, s["GatewayState"]), _named(SpeedMode, s["SpeedMode"])
            rec = _named(Recommendation, s["Recommendation"])
            x, y = s["CgdX"], s["CgdY"]
            if x > -32000 and y > -32000:
                est = (x / 1e3, y / 1e3)
            flags = [Mode(1 << i).name for i, n in enumerate(UNFAV_SIGNALS) if s.get(n)]  # type: ignore[misc]
            doc.update(state=state, state_text=_text(State, state, STATE_TEXT),
                       mode=_named(ActiveMode, s["ActiveMode"]), speed_mode=speed_mode,
                       speed_mode_m_s=_text(SpeedMode, speed_mode, CGD_SPEED_M_S),
                       speed_cap=_finite(float(s["SpeedCapFactor"]), 4), recommendation=rec,
                       recommendation_text=_text(Recommendation, rec, RECOMMENDATION_TEXT))
        disagreement = None
        if est is not None and self.status_pose is not None:
            disagreement = math.hypot(est[0] - self.status_pose[0], est[1] - self.status_pose[1])
        rates = [rod_rates(q, v.last_t_s) for q in self.rods]
        js = v.joystick
        line = self.line
        doc.update(
            cgd_x_m=None if est is None else est[0], cgd_y_m=None if est is None else est[1],
            sensor_cgd_x_m=None if pose is None else _finite(pose.x_m), sensor_cgd_y_m=None if pose is None
            else _finite(pose.y_m), pose_disagreement_m=_finite(disagreement),
            extension_m=ext, linkage=None if pose is None else linkage(self.machine, pose.extension_m),
            flags=flags, flags_text=[FLAG_TEXT[Mode[f]] for f in flags],
            active_faults=fault_entries(self.dm1, self.first_seen),
            lamps=None if self.dm1 is None else {"amber": self.dm1.lamps.amber_warning, "red": self.dm1.lamps.red_stop},
            spool_permille=[v.spools.get(i) for i in range(len(ACTUATORS))],
            rod_velocity_m_s=[_finite(r[0]) for r in rates], rod_accel_m_s2=[_finite(r[1]) for r in rates],
            joystick=None if js is None else {"x": round(js.x, 3), "y": round(js.y, 3), "valid": js.valid,
                                              "buttons": list(js.buttons[:4])},
            trail=[_pt(x, y) for _, x, y in self.trail],
            held_line=None if line is None else {"x0_m": round(line.x0_m, 4), "y0_m": round(line.y0_m, 4),
                                                 "ux": round(line.ux, 6), "uy": round(line.uy, 6)},
            sample=self.samples[-1] if self.samples else None,
            frame_rates=self._rates(), rejected=dict(sorted(v.rejected.items())))
        return doc

    def _rates(self) -> dict[str, float]:
        """Frames per second per message over MonitorView's rate window."""
        seen = self.view.seen
        if len(seen) < 2:
            return {}
        span = max(seen[-1][0] - seen[0][0], 1e-3)
        counts: dict[str, int] = {}
        for _, name in seen:
            counts[name] = counts.get(name, 0) + 1
        return {n: round(c / span, 1) for n, c in sorted(counts.items())}

    def history(self) -> list[dict[str, Any]]:
        """The plot samples of the last HISTORY_S (a page that opens late back-fills its plots from these)."""
        return list(self.samples)
