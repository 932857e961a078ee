"""The gateway's cycle as a pure step: received frames in, frames to send out; no bus, no clock.

    decode (codec) -> integrity events and counters -> Kalman filters (estimator) -> the twin's check of each
    rod against the spools sent (plausibility) -> pose -> candidate command (coordinator) -> supervisor
    (safety) -> setpoints, neutral unless ACTIVE
    -> final actuator clamp -> valve frames every cycle, status / counters / DM1 on their periods.

The runner (gateway.runtime) owns the bus and the clock and calls step() once per cycle; the bench, the
tests and the soak run call the same step() with a simulated clock.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Iterable, Sequence

from . import adaptation as ad
from . import addressing, answers, safety
from . import coordinator as co
from . import plausibility as pl
from . import talkers as tk
from . import transport as tp
from .actuators import ACTUATORS
from .calibration import Calibration, calibrated_valves, twin_problem, value_problem
from .codec import (
    ActiveMode, ButtonState, CounterCheck, CounterResult, Frame, GatewayDatabase, JoystickFrame, Rejected,
    RejectReason, SensorFrame, SpeedMode, ValveState,
)
from .config import GatewayConfig, config_problem, frame_database, frame_problem
from .estimator import CylinderEstimator
from .j1939 import (
    PGN_DM1, PGN_TP_CM, PGN_TP_DT, BamIn, bam_frames, bam_receive, dm1_payload, make_id, parse_dm1, parse_id,
)
from .kinematics import modes
from .kinematics.geometry import Machine

LOG = logging.getLogger("gateway")
RxFrame = tuple  # (arbitration id, data, extended) or (arbitration id, data, extended, receive time s)
REJECT_LOG_INTERVAL_S = 1.0
"""Each reject reason is logged at most once per this interval, with the running count (never silently)."""
FOREIGN_IDS_LOGGED = 256
"""Foreign ids (UNKNOWN_ID: other nodes' traffic on a shared bus, normal) are logged once each at DEBUG, up to
this many ids (bounded: a flood of random ids cannot grow the set); they are always counted."""
STATE_LOG_BURST = 5
"""State and fault-set changes logged back to back before the budget below applies (a normal fault, its
acknowledgement and recovery fit in it)."""
STATE_LOG_INTERVAL_S = 1.0
"""After a burst, at most one state line per this interval; the changes skipped are counted in the next line,
which always shows the state as it is then (a flapping input cannot flood the journal)."""
REJECTED_KEPT = 256
"""How many of the latest rejected frames the core keeps for inspection (bounded: no growth under a flood)."""
JOYSTICK_ERROR_RAW = 1022
JOYSTICK_NOT_AVAILABLE_RAW = 1023
SCHEDULE_EPS_S = 1e-9
"""A periodic frame is due when now is within this of its time: 0.31 + 0.1 is 0.41000000000000003 in floats,
and a log's 0.410000 must replay as the cycle it was (gateway replay)."""
STROKE_TOLERANCE_M = 0.005
"""A rod reading this far outside 0..stroke is a position outside the stroke (sensor or mechanics fault)."""
BAM_WAITING_MAX = 4
"""Broadcast answers (to global requests) waiting for the BAM in progress to end; more are dropped and counted."""
_NETWORK_PF = frozenset({addressing.PGN_ADDRESS_CLAIMED >> 8, addressing.PGN_REQUEST >> 8, PGN_TP_CM >> 8,
                         PGN_TP_DT >> 8, PGN_DM1 >> 8})
"""PDU formats of the frames the core handles before the DBC decode: Address Claimed, Request, TP.CM (a CTS or
end-of-message acknowledgement for the gateway's RTS/CTS answer; the joystick's DM1 BAM), TP.DT and DM1 (the
joystick's own diagnostics)."""

_EVENT_OF_REJECT = {
    RejectReason.WRONG_LENGTH: safety.EventKind.WRONG_LENGTH,
    RejectReason.BAD_CHECKSUM: safety.EventKind.BAD_CHECKSUM,
    RejectReason.OUT_OF_RANGE: safety.EventKind.OUT_OF_RANGE,
    RejectReason.NOT_AVAILABLE: safety.EventKind.NOT_AVAILABLE,
    RejectReason.INCONSISTENT: safety.EventKind.OUT_OF_RANGE,
}
_SOURCE_OF_MESSAGE = {"BJM1": safety.Source.JOYSTICK,
                      **{a.sensor_message: src for a, src in zip(ACTUATORS, safety.CYLINDERS)}}


@dataclass
class CycleReport:
    """What one cycle decided, for the status frame, the log, the bench and the tests."""

    now_s: float
    state: safety.State
    mode: ActiveMode
    spool_permille: tuple[float, float, float]
    pose: co.Pose | None
    speed_cap: float
    flags: int
    recommendation: int
    active_faults: frozenset[safety.Fault]
    caps: dict[str, float]
    cgd_velocity_m_s: tuple[float, float]


def _all_finite(command: co.Command, pose: co.Pose | None, out: co.Output | None) -> bool:
    """NaN or infinity anywhere in what the cycle read or computed (inputs, pose, command) is a fault."""
    values = [command.x, command.y, command.stand]
    if pose is not None:
        values += [*pose.extension_m, *pose.rod_velocity_m_s, pose.x_m, pose.y_m, pose.cgd_rad]
    if out is not None:
        values += [*out.spool_permille, *out.rod_velocity_m_s, *out.cgd_velocity_m_s]
    return all(map(math.isfinite, values))


def _joystick_condition(d: JoystickFrame, watched_buttons: tuple[int, ...]) -> tuple[bool, bool]:
    """(error, not available) of one BJM1: a position 1022 or an invalid frame is an error, 1023 not available;
    an out-of-range position is neither (it is an integrity event of its own). A watched button (the enable
    and the mode toggle) reporting 10 is an error and 11 not available: a state that is neither pressed nor
    released, so it can never make a rising edge."""
    raws = (d.x_raw, d.y_raw)
    states = [d.buttons[n - 1] for n in watched_buttons]
    not_available = JOYSTICK_NOT_AVAILABLE_RAW in raws or ButtonState.NOT_AVAILABLE in states
    error = (JOYSTICK_ERROR_RAW in raws or ButtonState.ERROR in states
             or (not d.valid and not not_available and d.reason is not RejectReason.OUT_OF_RANGE))
    return error, not_available


@dataclass
class _JoystickSeen:
    frame: JoystickFrame | None = None
    at_s: float | None = None
    error: bool = False
    not_available: bool = False


@dataclass
class _StateLog:
    """The state-change log's budget: a burst of STATE_LOG_BURST lines, then one per STATE_LOG_INTERVAL_S."""

    tokens: float = STATE_LOG_BURST
    last_s: float | None = None
    skipped: int = 0

    def due(self, now_s: float, changed: bool) -> int | None:
        """None: log nothing now; else log the current state, with this many changes skipped before it."""
        if self.last_s is not None:
            self.tokens = min(STATE_LOG_BURST, self.tokens + max(now_s - self.last_s, 0.0) / STATE_LOG_INTERVAL_S)
        self.last_s = now_s
        if not changed and not self.skipped:
            return None
        if self.tokens < 1.0:
            self.skipped += int(changed)
            return None
        self.tokens -= 1.0
        skipped, self.skipped = self.skipped - (0 if changed else 1), 0
        return max(skipped, 0)


@dataclass
class GatewayCore:
    """State of the running gateway between cycles, and the step that advances it."""

    config: GatewayConfig
    machine: Machine
    db: GatewayDatabase = field(init=False)
    counters: dict[RejectReason, int] = field(init=False)
    report: CycleReport | None = field(init=False, default=None)
    talkers: dict[safety.Source, tk.TalkerState] = field(
        init=False, default_factory=lambda: {s: tk.TalkerState() for s in safety.Source})
    """Each input's second-talker detector (gateway.talkers), fed every frame of the source that decodes."""
    learned: Calibration | None = None
    """What an earlier run learned (the learned file, gateway.learned): the coordinator and its learners start from
    it; a fault still resets a rod to the calibration's or the machine file's valve. Ignored, with an error line,
    where it lies beyond the twin's tolerances."""

    def __post_init__(self) -> None:
        cfg = self.config
        self.db = frame_database(cfg)
        self.coordinator = co.Coordinator(self.machine, cfg.coordination,
                                          calibrated_valves(self.machine, cfg.calibration))
        self._offsets_m = cfg.calibration.offsets_m() if cfg.calibration and cfg.calibration.has_offsets else None
        """The calibration's sensor zero offsets, subtracted from every reading (None: no calibrated offset)."""
        self.counters = {r: 0 for r in RejectReason}
        n = len(ACTUATORS)
        self.config_problem = config_problem(cfg, self.machine) or frame_problem(self.db, self.machine)
        """Why the config is unusable (a hard bound left, the machine's limit crossed), or None: CONFIG, no motion."""
        if self.config_problem is not None:
            LOG.error("%s: CONFIG fault, no motion", self.config_problem)
        est_cfg = dataclasses.replace(cfg.estimator, timeout_s=cfg.safety.sensor_timeout_s)
        self.estimators = [CylinderEstimator(est_cfg) for _ in range(n)]
        self.counter_checks = [CounterCheck() for _ in range(n)]
        self.last_sensor: list[tuple[float, float] | None] = [None] * n
        self.reading_age_s = [0.0] * n
        """How long before its cycle each rod's latest reading was received (0 without receive times)."""
        self.commanded_rods: tuple[float, ...] = (0.0,) * n
        self.twin_cfg = cfg.twin
        self.rod_models = pl.rod_models(self.machine)
        self.twins = [pl.RodTwin() for _ in range(n)]
        self.twin_verdicts: tuple[pl.RodVerdict, ...] = (pl.QUIET,) * n
        self._twin_windows = pl.window_cycles(self.twin_cfg, cfg.loop.cycle_s)
        tol = self.twin_cfg.deadband_tolerance_permille
        self._open_speeds = [(m.deadband_speed_m_s(1.0, tol), m.deadband_speed_m_s(-1.0, tol))
                             for m in self.rod_models]
        self._sent_spools: tuple[int, ...] = (0,) * n
        """The spools of the last valve frames: what the valves hold until this cycle's frames."""
        valves = self.coordinator.valves
        learned = None
        if self.learned is not None and cfg.adaptation.enabled:
            problem = value_problem(self.learned) or twin_problem(self.learned, self.twin_cfg.gain_tolerance, tol,
                                                                  self.machine)
            if problem is None:
                learned = calibrated_valves(self.machine, self.learned)
            else:
                LOG.error("%s: not used, the coordinator learns from its starting valves again", problem)
        self._model_valves = tuple(m.valve for m in self.rod_models)
        """The machine file's valves (the twin's), for the learner's pump margin."""
        self.learners = (ad.learners(self.machine.cylinders, self._model_valves, valves,
                                     self.twin_cfg.gain_tolerance, tol, learned) if cfg.adaptation.enabled else ())
        """Each rod's online valve learner (gateway.adaptation); empty when [adaptation] enabled = false."""
        self.learned_twins: list[pl.RodTwin | None] = [None] * n
        """Each rod's second check against its learned valve (adaptation.learned_check); None until its learner has
        converged, and again after a fault of the rod."""
        self._learned_checks: list[ad.LearnedCheck | None] = [None] * n
        self._learned_models = self.rod_models
        """The valves the coordinator plans with, as the learned check's rod models."""
        self._learned_valves = self._model_valves
        """The same valves, for the learned check's pump margin."""
        self.learned_verdicts: tuple[pl.RodVerdict, ...] = (pl.QUIET,) * n
        self._learned_pending = False
        """Learned since the coordinator last took the learners' valves: it takes them at rest, so that
        a line is planned with one model from its start to its stop (a model changing under the path hold's
        integral would make the CGD wander off the line while the integral unwinds)."""
        self.learned_version = 0
        """How often the coordinator has taken learned valves (the shell writes the learned file when it grows)."""
        if learned is not None:
            self._apply_learned()
        self.supervisor = safety.SupervisorState()
        self._last_inputs: safety.CycleInputs | None = None
        """The last cycle's supervisor inputs (a non-finite clock reading is judged with them)."""
        self.co_state = co.CoordinatorState()
        self.mode = ActiveMode.COORDINATED
        self.joystick = _JoystickSeen()
        self.last_cycle_s: float | None = None
        self.valve_counter = 0
        self.next_status_s = 0.0
        self.next_counters_s = 0.0
        self.next_dm1_s = 0.0
        self.pending_tp: deque[tuple[float, Frame]] = deque()
        self.rejected_log: deque[tuple[float, Rejected]] = deque(maxlen=REJECTED_KEPT)
        self._reject_logged_s: dict[RejectReason, float] = {}
        self._foreign_logged: set[int] = set()
        self._state_log = _StateLog()
        self.frames_received = 0
        self.clock_steps_back = 0
        """Cycles whose time lay before the previous cycle's (each one a CLOCK fault)."""
        self.advisories: set[safety.Fault] = set()
        """Conditions the shell reports that the DM1 must carry without stopping the machine (the frame log
        failing: runtime sets Fault.LOG_FAILED)."""
        self._watched_buttons = (cfg.buttons.enable, cfg.buttons.mode_toggle)
        # Whether any joystick frame of this cycle, not only the latest, reported error (1022) / n.a. (1023).
        self._js_error = False
        self._js_not_available = False
        net = cfg.j1939
        self.name = net.name
        """The gateway's J1939 NAME ([j1939]): what it claims its address with."""
        self.claim = addressing.ClaimState(cfg.addresses.gateway_sa)
        self._claim_out: list[Frame] = []
        self._claim_logged = (self.claim.phase, self.claim.address)
        self._requests: list[answers.Request] = []
        self.requests_dropped = 0
        """Requests not answered: beyond answers.REQUESTS_PER_CYCLE in a cycle, or broadcast answers beyond
        BAM_WAITING_MAX waiting."""
        self.tp_session: tp.Session | None = None
        self._bam_waiting: deque[tuple[int, bytes]] = deque()
        self._bam_current: tuple[int, bytes] | None = None
        """The broadcast answer (PGN, payload) whose BAM packets are pending; None for DM1's own."""
        self._software: bytes | None = None
        """SOFT's payload, built at the first request for it (it reads the DBC file once more for its hash)."""
        self._component = net.component_id()
        self.names = addressing.NameWatch(cfg.addresses.input_names())
        """The inputs' configured NAMEs against the Address Claimed frames seen (gateway.addressing)."""
        self._source_of_sa = {cfg.addresses.joystick_sa: safety.Source.JOYSTICK,
                              **dict(zip(cfg.sensor_sas, safety.CYLINDERS))}
        self._name_logged: dict[int, str] = {}
        self.joystick_dtcs_active = False
        """The joystick's own DM1 reports an active DTC (J1939-73): a joystick error (JOYSTICK_ERROR)."""
        self._js_bam: BamIn | None = None

    def receive_filters(self) -> list[dict[str, int | bool]]:
        """python-can filters (kernel filters on SocketCAN) that pass exactly what the gateway consumes: the joystick's
        BJM1 and DM1 (any priority), the sensors' messages, Address Claimed from anyone, Requests and TP.CM to the
        gateway or to all, the joystick's BAM, and every frame from the gateway's own address (its broadcast-manager
        echoes, and anyone else sending as the gateway)."""
        pgn_sa = 0x03FFFFFF                         # data page, PF, PS, SA: everything but the priority
        js, gw = self.db.joystick_sa, self.db.gateway_sa
        wanted = [((self.db.ids["BJM1"] & pgn_sa), pgn_sa), ((PGN_DM1 << 8) | js, pgn_sa),
                  *(((self.db.ids[a.sensor_message] & pgn_sa), pgn_sa) for a in ACTUATORS),
                  (addressing.PGN_ADDRESS_CLAIMED << 8, 0x00FF0000),
                  *(((addressing.PGN_REQUEST | da) << 8, 0x00FFFF00) for da in (gw, 0xFF)),
                  *(((PGN_TP_CM | da) << 8, 0x00FFFF00) for da in (gw, 0xFF)),
                  (((PGN_TP_DT | 0xFF) << 8) | js, 0x00FFFFFF),
                  (gw, 0xFF)]
        return [{"can_id": can_id, "can_mask": mask, "extended": True} for can_id, mask in wanted]

    def _receive(self, now_s: float, dt_s: float, frames: Iterable[RxFrame]) -> list[safety.IntegrityEvent]:
        """Decode every received frame; count every rejected one; feed sensors to their filters."""
        events: list[safety.IntegrityEvent] = []
        self._js_error = self._js_not_available = False
        for frame in frames:
            arbitration_id, data, is_extended = frame[0], frame[1], frame[2]
            self.frames_received += 1
            if is_extended and (arbitration_id >> 16) & 0xFF in _NETWORK_PF and self._network(now_s, arbitration_id,
                                                                                             data):
                continue
            d = self.db.decode(arbitration_id, data, is_extended)
            if isinstance(d, Rejected):
                self.counters[d.reason] += 1
                self.rejected_log.append((now_s, d))
                self._log_reject(now_s, arbitration_id, d)
                source = _SOURCE_OF_MESSAGE.get(d.message_name or "")
                kind = _EVENT_OF_REJECT.get(d.reason)
                if source is not None and kind is not None:
                    events.append(safety.integrity_event(source, kind))
                    if source in safety.CYLINDERS:
                        self.counter_checks[safety.CYLINDERS.index(source)].reset()
            elif isinstance(d, JoystickFrame):
                self.joystick = _JoystickSeen(d, now_s, *_joystick_condition(d, self._watched_buttons))
                self._js_error |= self.joystick.error
                self._js_not_available |= self.joystick.not_available
                self._talker(safety.Source.JOYSTICK, now_s, tk.JoystickContent(d.x, d.y, d.buttons))
                if d.reason is RejectReason.OUT_OF_RANGE:
                    self.counters[RejectReason.OUT_OF_RANGE] += 1
                    events.append(safety.integrity_event(safety.Source.JOYSTICK, safety.EventKind.OUT_OF_RANGE))
                elif not d.valid:
                    self.counters[RejectReason.NOT_AVAILABLE if d.reason is RejectReason.NOT_AVAILABLE
                                  else RejectReason.INCONSISTENT] += 1
                else:
                    events.append(safety.integrity_event(safety.Source.JOYSTICK, safety.EventKind.GOOD))
            elif isinstance(d, SensorFrame):
                self._talker(safety.CYLINDERS[int(d.cylinder)], now_s, d.counter)
                age = min(max(now_s - frame[3], 0.0), dt_s) if len(frame) > 3 else 0.0  # type: ignore[misc]
                events.append(self._sensor(now_s, d, age))
            else:
                self.counters[RejectReason.OTHER_SOURCE] += 1
        return events

    def _network(self, now_s: float, arbitration_id: int, data: bytes) -> bool:
        """The joystick's DM1 (or its BAM), an Address Claimed, a Request or a TP.CM for the gateway's RTS/CTS answer:
        True if it was the gateway's to handle (else it is decoded and counted like any foreign frame)."""
        pf = (arbitration_id >> 16) & 0xFF
        sa = arbitration_id & 0xFF
        if sa == self.db.joystick_sa and self._joystick_dm1(now_s, arbitration_id, data):
            return True
        if pf == addressing.PGN_ADDRESS_CLAIMED >> 8:
            self.names = addressing.note_claim(self.names, sa, data)
            self.claim, out = addressing.on_claim(self.claim, self.name, now_s, sa, data)
            self._claim_out += out
            return True
        da = (arbitration_id >> 8) & 0xFF
        if pf == addressing.PGN_REQUEST >> 8:
            req = answers.parse_request(arbitration_id, data)
            if req is None or not (req.is_global or (da == self.claim.address and self.claim.phase is not
                                                     addressing.ClaimPhase.LOST)):
                return False
            if len(self._requests) < answers.REQUESTS_PER_CYCLE:
                self._requests.append(req)
            else:
                self.requests_dropped += 1
            return True
        if self.tp_session is not None and da == self.tp_session.sa:
            self.tp_session, out = tp.on_cm(self.tp_session, sa, data, now_s)
            self._claim_out += out
            return True
        return False

    def _joystick_dm1(self, now_s: float, arbitration_id: int, data: bytes) -> bool:
        """The joystick's own DM1 (a frame, or a BAM reassembled): an active DTC in it is a joystick error until a
        DM1 without one comes. True if the frame was part of it."""
        pgn = parse_id(arbitration_id).pgn
        if pgn in (PGN_TP_CM, PGN_TP_DT):
            self._js_bam, done = bam_receive(self._js_bam, pgn, data, now_s)
            if done is None or done[0] != PGN_DM1:
                return pgn == PGN_TP_DT or self._js_bam is not None
            data = done[1]
        elif pgn != PGN_DM1 or len(data) < 6:
            return False
        dtcs = parse_dm1(data)[1]
        if bool(dtcs) != self.joystick_dtcs_active:
            LOG.log(logging.ERROR if dtcs else logging.INFO, "t=%.3f s the joystick's DM1 %s", now_s,
                    "reports " + ", ".join(f"SPN {d.spn} FMI {d.fmi}" for d in dtcs) + ": JOYSTICK_ERROR"
                    if dtcs else "reports no active DTC any more")
        self.joystick_dtcs_active = bool(dtcs)
        return True

    def _log_reject(self, now_s: float, arbitration_id: int, d: Rejected) -> None:
        """Log a rejected frame, at most once per reason and interval, with the count so far; a foreign id once,
        at DEBUG (a shared machine bus carries the engine's and others' frames all the time)."""
        if d.reason is RejectReason.UNKNOWN_ID:
            if arbitration_id not in self._foreign_logged and len(self._foreign_logged) < FOREIGN_IDS_LOGGED:
                self._foreign_logged.add(arbitration_id)
                LOG.debug("foreign frame %#010x (not for the gateway); %d UNKNOWN_ID so far", arbitration_id,
                          self.counters[d.reason])
            return
        last = self._reject_logged_s.get(d.reason)
        if last is None or now_s - last >= REJECT_LOG_INTERVAL_S:
            self._reject_logged_s[d.reason] = now_s
            LOG.warning("rejected frame %#010x (%s): %s: %s; %d %s so far", arbitration_id,
                        d.message_name or "unknown", d.reason.name, d.detail, self.counters[d.reason], d.reason.name)

    def _sensor(self, now_s: float, d: SensorFrame, age_s: float = 0.0) -> safety.IntegrityEvent:
        """Counter check, then the Kalman update; a replayed counter is stale data and is not used. age_s: how long
        before now_s the frame was received (the twin matches the reading at that time)."""
        i = int(d.cylinder)
        source = safety.CYLINDERS[i]
        result = self.counter_checks[i].check(d.counter)
        if result in (CounterResult.REPEAT, CounterResult.JUMP):
            self.counters[RejectReason.BAD_COUNTER] += 1
            if result is CounterResult.REPEAT:
                return safety.integrity_event(source, safety.EventKind.BAD_COUNTER)
        est = self.estimators[i]
        if not math.isfinite(d.rod_m):
            return safety.integrity_event(source, safety.EventKind.OUT_OF_RANGE)
        rod = d.rod_m if self._offsets_m is None else d.rod_m - self._offsets_m[i]
        if not math.isfinite(rod):                      # a non-finite offset (a calibration built in code: CONFIG)
            return safety.integrity_event(source, safety.EventKind.OUT_OF_RANGE)
        self.last_sensor[i] = (rod, now_s)
        self.reading_age_s[i] = age_s
        if not est.initialised:
            est.reset(rod, now_s)
        else:
            est.update(rod, now_s)
        kind = safety.EventKind.BAD_COUNTER if result is CounterResult.JUMP else safety.EventKind.GOOD
        return safety.integrity_event(source, kind)

    def _talker(self, source: safety.Source, now_s: float, item: tk.JoystickContent | int) -> None:
        """Two talkers at one address (gateway.talkers): account one frame of source; the journal names what was
        seen when it is detected."""
        st = self.talkers[source]
        if st.params is None:
            st.params = safety.talker_params(self.config.safety, source, self.config.loop.cycle_s,
                                             joystick_on_change=self.config.joystick.on_change)
        if source is safety.Source.JOYSTICK:
            found = tk.frame(st, now_s, item, tk.joystick_excursion, "BJM1 frames",
                             "that flip out and back within one frame")
            who = "the joystick"
        else:
            a = ACTUATORS[safety.CYLINDERS.index(source)]
            found = tk.frame(st, now_s, item, tk.counters_interleave, a.sensor_message + " frames",
                             "whose counters interleave")
            who = f"the {a.name} sensor"
        if found:
            LOG.warning("another node sends as %s: %s", who, st.evidence)

    def _inputs(self, now_s: float, events: list[safety.IntegrityEvent], command_finite: bool,
                compute_ok: bool, clock_ok: bool) -> safety.CycleInputs:
        """Assemble what the supervisor checks this cycle."""
        js = self.joystick.frame
        b = self.config.buttons
        if js is None:
            joystick = safety.JoystickInput()
        else:
            joystick = safety.JoystickInput(
                age_s=now_s - self.joystick.at_s,
                error=self.joystick.error or self._js_error or self.joystick_dtcs_active,
                not_available=self.joystick.not_available or self._js_not_available,
                neutral=js.valid and js.neutral, enable_pressed=js.pressed(b.enable),
                mode_toggle_pressed=js.pressed(b.mode_toggle),
                second_talker=tk.present(self.talkers[safety.Source.JOYSTICK], now_s))
        sensors = []
        for est, cyl, verdict, learned, src in zip(self.estimators, self.machine.cylinders, self.twin_verdicts,
                                                   self.learned_verdicts, safety.CYLINDERS):
            rod = est.rod_m
            in_stroke = (not est.initialised) or (-STROKE_TOLERANCE_M <= rod <= cyl.stroke_m + STROKE_TOLERANCE_M)
            sensors.append(safety.SensorInput(age_s=est.age_s(now_s), innovation_fault=est.innovation_fault,
                                              in_stroke=in_stroke,
                                              responding=not (verdict.alarm or learned.alarm),
                                              agrees_with_twin=verdict.agrees,
                                              second_talker=tk.present(self.talkers[src], now_s)))
        self._last_inputs = safety.CycleInputs(
            now_s, joystick, tuple(sensors), tuple(events),  # type: ignore[arg-type]
            command_finite=command_finite, compute_ok=compute_ok, clock_ok=clock_ok,
            config_ok=self.config_problem is None, address_ok=self.claim.on_preferred, can_send=self.claim.may_send,
            **self._name_check(now_s), advisories=frozenset(self.advisories))
        return self._last_inputs

    def _name_check(self, now_s: float) -> dict[str, frozenset[safety.Source] | bool]:
        """The supervisor's name_faults and names_pending; each problem's line once in the journal."""
        if not self.names.expected:
            return {}
        problems, pending = addressing.name_problems(self.names, now_s)
        for sa, why in problems.items():
            if self._name_logged.get(sa) != why:
                LOG.error("t=%.3f s %s: NAME_%s", now_s, why, self._source_of_sa[sa].name)
        self._name_logged = problems
        return {"name_faults": frozenset(self._source_of_sa[sa] for sa in problems), "names_pending": pending}

    def _check_twin(self, now_s: float, dt_s: float) -> None:
        """The twin as a second channel (gateway.plausibility): each rod's reading against what the spools held
        over the last cycle predict; a rod with a latched fault is also checked for agreement with the twin."""
        cfg = self.twin_cfg
        spools = self._sent_spools
        pump_l_min = self.machine.hydraulics.pump_capacity_l_min(self.config.diverter)
        targets = pl.target_velocities(self.rod_models, spools, pump_l_min)
        latched_sources = {f.source for f in self.supervisor.active}
        readings = tuple(last[0] if last is not None and last[1] == now_s else None for last in self.last_sensor)
        verdicts = []
        for i, (twin, source) in enumerate(zip(self.twins, safety.CYLINDERS)):
            s = spools[i]
            open_speed = 0.0 if s == 0 else self._open_speeds[i][0 if s > 0 else 1]
            verdicts.append(pl.step(twin, cfg, dt_s, targets[i], open_speed, readings[i], now_s,
                                    source in latched_sources, self._twin_windows, self.reading_age_s[i]))
        self.twin_verdicts = tuple(verdicts)
        if self.learners:
            self._check_learned(now_s, dt_s, spools, readings, pump_l_min, latched_sources)
            self._adapt(now_s, dt_s, spools, readings, pump_l_min, latched_sources)

    def _check_learned(self, now_s: float, dt_s: float, spools: tuple[int, ...], readings: tuple[float | None, ...],
                       pump_l_min: float, latched: set[safety.Source]) -> None:
        """The second check: each rod whose learner has converged against the valve the coordinator plans with,
        within the learner's spread where the learner learns, the twin's tolerances elsewhere (an alarm is the
        twin's: NOT_RESPONDING). A fault of the rod ends it until the rod's learner has converged again."""
        if not any(self.learned_twins):
            return
        targets = pl.target_velocities(self._learned_models, spools, pump_l_min)
        cfg = self.config.adaptation
        pump_limited = ad.near_pump_limit(self._learned_valves, spools, pump_l_min, cfg)
        verdicts = list(self.learned_verdicts)
        for i, source in enumerate(safety.CYLINDERS):
            if source in latched:                    # ended, and not stepped: its windows hold the fault
                self.learned_twins[i] = self._learned_checks[i] = None
                verdicts[i] = pl.QUIET
        for i, (twin, check) in enumerate(zip(self.learned_twins, self._learned_checks)):
            if twin is None or check is None:
                continue
            tcfg, open_speed = ad.learned_rule(check, self.learners[i], cfg, self.twin_cfg, self._open_speeds[i],
                                               float(spools[i]), twin.reading_m, pump_limited)
            v = pl.step(twin, tcfg, dt_s, targets[i], open_speed, readings[i], now_s, False,
                        self._twin_windows, self.reading_age_s[i])
            if v.alarm:                              # once: the alarm latches the rod's fault, which ends this check
                LOG.error("t=%.3f s the %s rod disagrees with its learned valve (ratio %.2f against the learner's "
                          "spread; %.2f against the machine file's): NOT_RESPONDING", now_s, ACTUATORS[i].name,
                          v.ratio, self.twin_verdicts[i].ratio)
            verdicts[i] = v
        self.learned_verdicts = tuple(verdicts)

    def _adapt(self, now_s: float, dt_s: float, spools: tuple[int, ...], readings: tuple[float | None, ...],
               pump_l_min: float, latched: set[safety.Source]) -> None:
        """Feed each rod's valve learner the cycle's spools and reading (gateway.adaptation); at rest after any
        learning the coordinator takes the valves as learned. A rod with a latched fault is reset to the starting
        model."""
        cfg, twin = self.config.adaptation, self.twin_cfg
        fit = self.supervisor.state == safety.State.ACTIVE and not self.supervisor.active
        if fit and any(spools):
            fit = not ad.near_pump_limit(self._model_valves, spools, pump_l_min, cfg)
        learned = False
        for i, (learner, source) in enumerate(zip(self.learners, safety.CYLINDERS)):
            if source in latched:
                if learner.updates or learner.reading_m is not None:
                    ad.reset(learner)
                    learner.updates = 0
                    learned = True
                continue
            alarm = self.twin_verdicts[i].alarm or self.learned_verdicts[i].alarm
            learned |= ad.step(learner, cfg, twin.lag_s, twin.gain_tolerance, twin.deadband_tolerance_permille,
                               dt_s, float(spools[i]), readings[i], now_s, fit and not alarm,
                               self.reading_age_s[i])
        self._learned_pending |= learned
        if self._learned_pending and self.co_state.line is None:
            self._learned_pending = False
            self._apply_learned()

    def _apply_learned(self) -> None:
        """The coordinator with the learners' valves (the twin keeps the machine file's); the learned check with
        them for each rod whose learner has converged."""
        self.learned_version += 1
        valves = tuple(ad.valve(learner, model.valve.min_flow_l_min)
                       for learner, model in zip(self.learners, self.rod_models))
        self.coordinator = self.coordinator.with_valves(valves)
        self._learned_models = tuple(pl.RodModel(v, c) for v, c in zip(valves, self.machine.cylinders))
        self._learned_valves = valves
        verdicts = list(self.learned_verdicts)
        for i, learner in enumerate(self.learners):
            check = ad.learned_check(learner, self.config.adaptation, self.twin_cfg)
            self._learned_checks[i] = check
            if check is None:
                self.learned_twins[i] = None
                verdicts[i] = pl.QUIET
            elif self.learned_twins[i] is None:      # from the twin's rod velocity: manual mode arms it mid-motion
                self.learned_twins[i] = pl.RodTwin(v_model_m_s=self.twins[i].v_model_m_s)
        self.learned_verdicts = tuple(verdicts)

    def adopt_learners(self, learners: Sequence[ad.RodLearner]) -> None:
        """Start from learners that converged earlier (what they estimate and how sure they are), and plan and
        check with them at once: a gateway that has worked this machine for a while in this run (the fault
        campaign's warm cases). The learned file carries no spread: `gateway run` starts unconverged. Nothing
        with [adaptation] enabled = false."""
        if not self.learners:
            return
        for mine, theirs in zip(self.learners, learners):
            mine.sides = [dataclasses.replace(side) for side in theirs.sides]
            mine.updates = theirs.updates
        self._apply_learned()

    def _pose(self) -> co.Pose | None:
        """The filtered pose, or None until every sensor has been seen."""
        if not all(e.initialised for e in self.estimators):
            return None
        ext = tuple(e.rod_m for e in self.estimators)
        vel = tuple(e.velocity_m_s for e in self.estimators)
        return co.pose_from_rods(self.machine, ext, vel)  # type: ignore[arg-type]

    def _command(self) -> co.Command:
        """The operator's lever command from the latest valid joystick frame (neutral otherwise)."""
        js = self.joystick.frame
        if js is None or not js.valid:
            return co.Command(0.0, 0.0)
        b = self.config.buttons
        stand = float(js.pressed(b.stand_extend)) - float(js.pressed(b.stand_retract))
        return co.Command(js.x, js.y, stand)

    def _candidate(self, pose: co.Pose | None, command: co.Command,
                   dt_s: float) -> tuple[co.CoordinatorState, co.Output | None, bool]:
        """The command the coordinator would send if motion were allowed; (state, output, compute_ok)."""
        if pose is None or not pose.valid or self.supervisor.state != safety.State.ACTIVE:
            return co.reset(self.co_state), None, pose is None or pose.valid
        try:
            if self.mode == ActiveMode.MANUAL:
                return (*self.coordinator.manual(self.co_state, pose, command, dt_s, self.config.diverter), True)
            return (*self.coordinator.coordinated(self.co_state, pose, command, dt_s, self.config.diverter), True)
        except (ArithmeticError, ValueError):
            return co.reset(self.co_state), None, False

    def step(self, now_s: float, frames: Iterable[RxFrame]) -> list[Frame]:
        """One gateway cycle at time now_s (s, monotonic) with the frames received since the last one: (id, data,
        extended), or with the receive time on now_s's clock as a fourth item (the twin then matches each reading
        at the time it arrived instead of the cycle's: a late cycle or a late sensor cannot look like motion)."""
        if not math.isfinite(now_s):
            return self._clock_fault(now_s)
        clock_ok = self.last_cycle_s is None or now_s >= self.last_cycle_s
        if not clock_ok:
            self._clock_went_back(now_s)
        dt = self.config.loop.cycle_s if self.last_cycle_s is None else max(0.0, now_s - self.last_cycle_s)
        self.last_cycle_s = now_s
        if self.claim.phase is addressing.ClaimPhase.UNCLAIMED:
            self.claim, self._claim_out = addressing.start(self.claim.preferred, self.name, now_s)
        for est in self.estimators:
            est.predict(dt)
        events = self._receive(now_s, dt, frames)
        self.claim = addressing.tick(self.claim, now_s)
        self._check_twin(now_s, dt)
        pose = self._pose()
        command = self._command()
        new_co, out, compute_ok = self._candidate(pose, command, dt)
        finite = _all_finite(command, pose, out)
        inputs = self._inputs(now_s, events, finite, compute_ok, clock_ok)
        self.supervisor, decision = safety.step(self.supervisor, inputs, self.config.safety)
        if decision.reset_estimators:
            for est, last in zip(self.estimators, self.last_sensor):
                if last is not None:
                    est.reset(last[0], last[1])
            for c in self.counter_checks:
                c.reset()
        if decision.toggle_mode:
            self.mode = ActiveMode.MANUAL if self.mode == ActiveMode.COORDINATED else ActiveMode.COORDINATED
        # what goes to the valves: the coordinator's output where motion is allowed this cycle, else neutral
        applied = out if decision.motion_allowed and finite else None
        spools = self._clamp(pose, applied.spool_permille) if applied is not None else co.NEUTRAL
        self.co_state = new_co if applied is not None else co.reset(self.co_state)
        self.commanded_rods = tuple(applied.rod_velocity_m_s) if applied is not None else (0.0,) * len(ACTUATORS)
        state = decision.state
        changed = (self.report is None or state != self.report.state
                   or decision.active_faults != self.report.active_faults)
        skipped = self._state_log.due(now_s, changed)
        if skipped is not None:
            faults = ", ".join(f"{f.name} (SPN {f.spn} FMI {f.fmi})" for f in sorted(decision.active_faults,
                                                                                    key=lambda f: f.spn))
            LOG.log(logging.WARNING if decision.active_faults else logging.INFO, "t=%.3f s state %s, faults: %s%s",
                    now_s, state.name, faults or "none",
                    f" ({skipped} changes before this one not logged)" if skipped else "")
        if applied is None:
            cap, flags, rec, caps, cgd_v = 0.0, 0, int(decision.recommendation), {}, (0.0, 0.0)
        else:
            cap, flags, rec = applied.speed_cap, applied.flags, int(applied.recommendation)
            caps, cgd_v = dict(applied.caps), applied.cgd_velocity_m_s
        self.report = CycleReport(now_s, state, self.mode, spools, pose, cap, flags, rec, decision.active_faults,
                                  caps, cgd_v)
        return self._network_out(now_s, decision, self._transmit(now_s, decision, spools, state, pose, cap, flags,
                                                                 rec))

    def _network_out(self, now_s: float, decision: safety.Decision, out: list[Frame]) -> list[Frame]:
        """What may go out: claim frames always; the cycle's frames and the answers to requests only from a claimed
        address, and valve setpoints only from the configured one (the valve controllers accept them from it)."""
        frames, self._claim_out = self._claim_out, []
        self._log_claim(now_s)
        requests, self._requests = self._requests, []
        c = self.claim
        if not c.may_send:
            self._sent_spools = (0,) * len(ACTUATORS)
            for req in requests:
                if req.pgn == addressing.PGN_ADDRESS_CLAIMED:
                    frames += addressing.answer_claim_request(c, self.name)
            return frames
        if not c.on_preferred:
            self._sent_spools = (0,) * len(ACTUATORS)
            out = [Frame((f.arbitration_id & ~0xFF) | c.address, f.data) for f in out[len(ACTUATORS):]]
        else:
            self.names, ask = addressing.ask(self.names, c.address, now_s)
            out += ask
        frames += out
        for req in requests:
            frames += self._answer(now_s, req, decision)
        if self.tp_session is not None:
            self.tp_session, more = tp.tick(self.tp_session, now_s)
            frames += more
        if not self.pending_tp and self._bam_waiting:
            pgn, payload = self._bam_waiting.popleft()
            frames += self._start_bam(now_s, pgn, payload)
        return frames

    def _log_claim(self, now_s: float) -> None:
        """One journal line per change of the address claim (lost or moved: an error, it stops the machine)."""
        key = (self.claim.phase, self.claim.address)
        if key == self._claim_logged:
            return
        self._claim_logged = key
        lost = not self.claim.on_preferred and self.claim.phase is not addressing.ClaimPhase.UNCLAIMED
        LOG.log(logging.ERROR if lost else logging.INFO, "t=%.3f s %s", now_s, addressing.describe(self.claim))

    def _answer(self, now_s: float, req: answers.Request, decision: safety.Decision) -> list[Frame]:
        """The answer to one Request: the message (one frame, BAM or RTS/CTS), an ACK for DM3 / DM11, a NACK for
        what the gateway does not support (never to a global request, J1939-21)."""
        sa = self.claim.address
        pgn = req.pgn
        ack = [] if req.is_global else [answers.ack_frame(answers.AckControl.ACK, pgn, req.requester, sa)]
        if pgn == addressing.PGN_ADDRESS_CLAIMED:
            return addressing.answer_claim_request(self.claim, self.name)
        if pgn == answers.PGN_DM3:
            self.supervisor = safety.clear_previously_active(self.supervisor)
            LOG.warning("t=%.3f s DM3 from %#04x: previously active DTCs cleared", now_s, req.requester)
            return ack
        if pgn == answers.PGN_DM11:
            self.supervisor, cleared = safety.clear_active(self.supervisor, decision.present_faults)
            LOG.warning("t=%.3f s DM11 from %#04x: cleared %s (still present: %s; state %s stays until the "
                        "operator's neutral -> enable)", now_s, req.requester,
                        ", ".join(sorted(f.name for f in cleared)) or "nothing",
                        ", ".join(sorted(f.name for f in decision.present_faults)) or "none", decision.state.name)
            return ack
        if pgn == PGN_DM1:
            payload = dm1_payload(decision.lamps, decision.dtcs)
        elif pgn == answers.PGN_DM2:
            payload = dm1_payload(decision.lamps, safety.previously_active_dtcs(self.supervisor))
        elif pgn == answers.PGN_SOFT:
            if self._software is None:
                self._software = answers.software_id(answers.software_fields(str(self.db.dbc_path),
                                                                             self.db.db.version or ""))
            payload = self._software
        elif pgn == answers.PGN_CI:
            payload = self._component
        else:
            return [] if req.is_global else [answers.ack_frame(answers.AckControl.NACK, pgn, req.requester, sa)]
        if len(payload) <= 8:
            return [Frame(make_id(answers.ACK_PRIORITY, pgn, sa), payload.ljust(8, b"\xff"))]
        if req.is_global:
            if len(self._bam_waiting) < BAM_WAITING_MAX:
                self._bam_waiting.append((pgn, payload))
            else:
                self.requests_dropped += 1
            return []
        if self.tp_session is not None:
            return [answers.ack_frame(answers.AckControl.CANNOT_RESPOND, pgn, req.requester, sa)]
        self.tp_session, frames = tp.open_session(pgn, payload, sa, req.requester, now_s)
        return frames

    def _start_bam(self, now_s: float, pgn: int, payload: bytes) -> list[Frame]:
        """Announce a broadcast answer now; its packets go out at the BAM gap from the next cycles."""
        frames = bam_frames(pgn, payload, self.claim.address)
        self._bam_current = (pgn, payload)
        self.pending_tp = deque((now_s + k * self.config.loop.bam_gap_s, f) for k, f in enumerate(frames[1:], 1))
        return frames[:1]

    def _clock_went_back(self, now_s: float) -> None:
        """The clock reads earlier than the last cycle: count it, and re-anchor what is scheduled on the old time
        base. Data stamped on it now lies in the future, and a future age is stale (safety._stale), so nothing old
        passes for fresh; the supervisor raises CLOCK this cycle (neutral, recovery by neutral + enable)."""
        self.clock_steps_back += 1
        LOG.error("clock went back %.6f s (t=%.6f s after %.6f s): CLOCK fault", self.last_cycle_s - now_s,
                  now_s, self.last_cycle_s)
        self.next_status_s = self.next_counters_s = self.next_dm1_s = now_s
        self.tp_session = None
        self.pending_tp = deque((now_s + k * self.config.loop.bam_gap_s, f)
                                for k, (_, f) in enumerate(self.pending_tp))

    def _clock_fault(self, now_s: float) -> list[Frame]:
        """A non-finite clock reading: nothing can be timed, so NOT_FINITE, neutral, and the frames wait. The inputs
        are the last cycle's as they were then (a bad time stamp says nothing about them: no timeouts)."""
        last = self._last_inputs
        inputs = (safety.CycleInputs(now_s, command_finite=False) if last is None else
                  dataclasses.replace(last, now_s=now_s, events=(), command_finite=False))
        self.supervisor, decision = safety.step(self.supervisor, inputs, self.config.safety)
        self.co_state = co.reset(self.co_state)
        self.commanded_rods = (0.0,) * len(ACTUATORS)
        state = decision.state
        self.report = CycleReport(now_s, state, self.mode, co.NEUTRAL, None, 0.0, 0, int(modes.Recommendation.FAULT),
                                  decision.active_faults, {}, (0.0, 0.0))
        return self.neutral_frames()

    def neutral_frames(self) -> list[Frame]:
        """Valve frames commanding neutral with the fail-safe bit: what the gateway sends when it stops (nothing
        when it does not hold its configured address: another node owns it, J1939-81)."""
        self._sent_spools = (0,) * len(ACTUATORS)
        if not (self.claim.may_send and self.claim.on_preferred):
            return []
        frames = [self.db.encode_valve(i, 0, ValveState.BLOCK, True, self.valve_counter) for i in range(len(ACTUATORS))]
        self.valve_counter = (self.valve_counter + 1) % 16
        return frames

    def _clamp(self, pose: co.Pose | None, spools: tuple[float, ...]) -> tuple[float, float, float]:
        """Last line of defence: within +/-1000 and never driving a rod further into an end stop."""
        out = []
        for i, s in enumerate(spools):
            s = max(-1000.0, min(1000.0, s))
            if pose is not None:
                ext = pose.extension_m[i]
                if (s > 0 and ext >= self.machine.cylinders[i].stroke_m) or (s < 0 and ext <= 0.0):
                    s = 0.0
            out.append(s)
        return tuple(out)  # type: ignore[return-value]

    def _transmit(self, now_s: float, decision: safety.Decision, spools: tuple[float, ...], state: safety.State,
                  pose: co.Pose | None, cap: float, flags: int, rec: int) -> list[Frame]:
        """Valve frames every cycle; status, counters, DM1 (and BAM packets) when they fall due."""
        frames: list[Frame] = []
        failsafe = state == safety.State.FAULT
        step = self.db.spool_step_permille              # what the valve runs: the spool at the wire's resolution
        self._sent_spools = tuple(step * round(s / step) for s in spools)
        for i, s in enumerate(self._sent_spools):
            vs = ValveState.EXTEND if s > 0 else ValveState.RETRACT if s < 0 else ValveState.BLOCK
            frames.append(self.db.encode_valve(i, s, vs, failsafe and s == 0, self.valve_counter))
        self.valve_counter = (self.valve_counter + 1) % 16
        lp = self.config.loop
        if now_s + SCHEDULE_EPS_S >= self.next_status_s:
            self.next_status_s = now_s + lp.status_period_s
            x = pose.x_m if pose is not None and pose.valid else None
            y = pose.y_m if pose is not None and pose.valid else None
            speed = SpeedMode.DIVERTER if self.config.diverter else SpeedMode.STANDARD
            frames.append(self.db.encode_status(state, self.mode, speed, min(max(cap, 0.0), 1.0), x, y,
                                                flags & 0xFF, rec))  # type: ignore[arg-type]
        if now_s + SCHEDULE_EPS_S >= self.next_counters_s:
            self.next_counters_s = now_s + lp.counters_period_s
            frames.append(self.db.encode_counters(self.counters))
        if decision.dm1_changed or now_s + SCHEDULE_EPS_S >= self.next_dm1_s:
            self.next_dm1_s = now_s + lp.dm1_period_s
            dm1 = self.db.encode_dm1(decision.lamps, list(decision.dtcs))
            frames.append(dm1[0])
            if len(dm1) > 1 or self._bam_current is None:
                # a new DM1 ends the last DM1's BAM; a DM1 BAM also ends a broadcast answer's, which is sent again
                if self.pending_tp and self._bam_current is not None:
                    self._bam_waiting.appendleft(self._bam_current)
                self._bam_current = None
                self.pending_tp = deque((now_s + k * lp.bam_gap_s, f) for k, f in enumerate(dm1[1:], start=1))
        while self.pending_tp and self.pending_tp[0][0] <= now_s + SCHEDULE_EPS_S:
            frames.append(self.pending_tp.popleft()[1])
        return frames
