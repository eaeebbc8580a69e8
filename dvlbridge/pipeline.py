"""One ensemble in, the MAVLink frames to send out: the bridge's per-ensemble sequence (sans-IO).

:class:`Pipeline` is the only place where an ensemble becomes a velocity:
solve (:class:`~dvlbridge.velocity.VelocitySolver`), hand two-beam
ensembles to the repair chain, finish the repaired beams, map the DVL's clock
to the vehicle's, choose the attitude, rotate to NED and encode. The daemon,
the benchmark and the evaluation all drive this object; none of them repeats
the sequence.

It does no I/O and starts no thread. Two-beam ensembles are handled in two
steps so that the caller decides where the repair runs::

    step = pipeline.receive(ensemble, arrival_us, now_s)
    if isinstance(step, RepairNeeded):
        result = pipeline.chain.repair(step.request, step.time_s)
        step = pipeline.complete(step, result, now_s)
    # send step.messages, then pipeline.flush_log(); then pipeline.shadow_round(),
    # and while no ensemble waits: pipeline.chain.prepare(pipeline.ahead()) and round.step()

:meth:`Pipeline.handle` does the first part, in the calling thread; the daemon
makes the same calls, timing each, and runs the prepare and the shadow steps
on its inference thread. ``arrival_us`` is the vehicle clock
(CLOCK_REALTIME, microseconds) when the ensemble's bytes arrived; ``now_s`` a
monotonic clock, for the attitude's age and the distance sensor's boot time.

:meth:`Pipeline.ahead` is the beam history a repair of the next ensemble would
start from: the caller hands it to :meth:`RepairChain.prepare` after sending, so
that the networks' history parts are ready if the next ensemble needs a repair.

With shadow scoring (``[repair] shadow``), each measured or repaired
ensemble brings a :class:`~dvlbridge.repair.shadow.ShadowRound`. Even its
bookkeeping waits until the messages are sent: :meth:`Pipeline.shadow_round`
observes the ensemble then and hands the round over, and the caller runs it
one step (a stage call, or the trust verdict the next repair will want) at a
time, and abandons it when the next ensemble arrives, so it never delays a
real repair. The next :meth:`Pipeline.receive` observes what a caller left. The shadow
clock is the ensemble's own time (the DVL's RTC, in seconds), the same
``time_s`` the chain gets with a repair.
"""

from __future__ import annotations

import functools
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import structlog

from dvlbridge.config import Config
from dvlbridge.frames import Ensemble
from dvlbridge.geometry import PAPER_BEAM_ANGLE_DEG, Array, BeamGeometry
from dvlbridge.mavlink_out import MavlinkEncoder
from dvlbridge.repair.base import RepairRequest, StageRunner
from dvlbridge.repair.chain import RepairChain, RepairFailure, RepairResult, build_chain
from dvlbridge.repair.shadow import ShadowRound, ShadowSettings
from dvlbridge.velocity import (
    MEASURED,
    Attitude,
    BodyVelocity,
    ClockState,
    MeasurementClock,
    NoVelocity,
    PendingRepair,
    SolverState,
    VelocityEstimate,
    VelocitySolver,
    to_ned,
)

log = structlog.get_logger("dvlbridge")


def configured_chain(config: Config, runner: StageRunner) -> RepairChain:
    """The repair chain a configuration names, its network stages run by ``runner``.

    The geometry given here is only the model-based stages' default: every
    request carries the geometry of its own ensemble (with ``beam_angle_deg =
    "auto"``, from the fixed leader), and those stages solve with that. It also
    decides whether ``repair.geometry_mismatch`` is logged for the networks.
    """
    dvl = config.dvl
    geometry = BeamGeometry.create(
        dvl.layout, dvl.beam_angle_deg or PAPER_BEAM_ANGLE_DEG, dvl.convex is not False
    )
    return build_chain(
        config.repair.order,
        config.budget_s,
        runner,
        config.models_path,
        geometry=geometry,
        shadow=ShadowSettings() if config.repair.shadow else None,
    )


@dataclass
class PipelineStats:
    """What the pipeline counted; the daemon logs it in its ``stats`` event."""

    ensembles: int = 0
    velocities_sent: int = 0
    stages: Counter[str] = field(default_factory=Counter)
    no_velocity: Counter[str] = field(default_factory=Counter)
    budget_misses: int = 0
    attitude_fallbacks: int = 0


@dataclass(frozen=True, eq=False)
class RepairNeeded:
    """Two beams are missing: run ``request`` through the chain, then :meth:`Pipeline.complete`."""

    pending: PendingRepair
    arrival_us: int

    @property
    def request(self) -> RepairRequest:
        return self.pending.request

    @property
    def time_s(self) -> float:
        """The ensemble's time (s): the chain's clock for outage ages."""
        return ensemble_time_s(self.pending.ensemble)


def ensemble_time_s(ensemble: Ensemble) -> float:
    """The ensemble's RTC time in seconds: the clock of the chain's shadow scoring."""
    return ensemble.variable.time.timestamp()


@dataclass(frozen=True, eq=False)
class Outputs:
    """What one ensemble produced: frames to send, in order, and why."""

    ensemble_number: int
    messages: tuple[bytes, ...]
    estimate: VelocityEstimate | None = None
    reason: NoVelocity | None = None
    #: For a two-beam ensemble: what the chain was asked, and what it answered.
    request: RepairRequest | None = None
    repair: RepairResult | RepairFailure | None = None


@dataclass(frozen=True, eq=False)
class _Unobserved:
    """An ensemble's velocity that the shadow scorer has not yet seen."""

    ensemble: Ensemble
    body: BodyVelocity
    request: RepairRequest | None  # what the chain was asked, for a repaired ensemble


@dataclass(frozen=True, eq=False)
class PipelineState:
    """What :meth:`Pipeline.save` keeps: the solver's history, the clock mapping, the output
    state. The chain's state (its shadow scores, its counts) is not in it."""

    solver: SolverState
    clock: ClockState
    discontinuity: bool
    velocity_ok: bool | None
    reset_counter: int


class Pipeline:
    """The per-ensemble sequence and its state: beam history, clock mapping, output state."""

    def __init__(
        self, config: Config, chain: RepairChain, encoder: MavlinkEncoder, *, boot_s: float = 0.0
    ) -> None:
        """``boot_s``: the monotonic time the bridge started (DISTANCE_SENSOR's boot time)."""
        self.stats = PipelineStats()
        self.encoder = encoder
        self.reset_counter = 0
        #: None before the first ensemble; then whether the last one gave a velocity.
        self.velocity_ok: bool | None = None
        self._clock = MeasurementClock()
        self._discontinuity = False
        self._autopilot: tuple[Attitude, float] | None = None  # (attitude, monotonic time)
        self._attitude_source: str | None = None
        self._boot_s = boot_s
        #: A measurement time (µs) in the autopilot's clock, None until time sync has converged
        #: (the runtime sets its estimate here); ODOMETRY carries it.
        self.autopilot_time: Callable[[int], int | None] = lambda _usec: None
        #: The debug lines held back until :meth:`flush_log`, each made only then.
        self._later: list[Callable[[], None]] = []
        #: What the last ensemble brings the shadow scorer, until :meth:`shadow_round`.
        self._unobserved: _Unobserved | None = None
        self._take(config, chain)

    def _take(self, config: Config, chain: RepairChain) -> None:
        self.config = config
        self.chain = chain
        self.solver = VelocitySolver(config.dvl)

    def reconfigure(self, config: Config, chain: RepairChain) -> None:
        """Take a new configuration and chain (a reload): a discontinuity."""
        self._take(config, chain)
        self.mark_discontinuity()

    def mark_discontinuity(self) -> None:
        """An outage, a reconnect or a reload: forget the history and the clock mapping, and
        increment ``reset_counter`` with the next velocity."""
        self._discontinuity = True
        self.solver.reset()
        self._clock.reset()
        if self.chain.shadow is not None:
            self.shadow_round()  # seen before the interruption, as it came before it
            self.chain.shadow.interrupt()

    def save(self) -> PipelineState:
        """The state to :meth:`restore` after a what-if: the evaluation asks one pipeline how
        it would repair the same moment under several masks and outages."""
        return PipelineState(
            self.solver.save(),
            self._clock.save(),
            self._discontinuity,
            self.velocity_ok,
            self.reset_counter,
        )

    def restore(self, state: PipelineState) -> None:
        """Go back to a :meth:`save`: the ensembles handled since are forgotten (but stay in
        :attr:`stats`). The chain is not restored: two-beam ensembles leave it as it was,
        while a measured one feeds its shadow scores."""
        self.solver.restore(state.solver)
        self._clock.restore(state.clock)
        self._discontinuity = state.discontinuity
        self.velocity_ok = state.velocity_ok
        self.reset_counter = state.reset_counter

    # -- attitude ------------------------------------------------------------------

    def autopilot_attitude(self, attitude: Attitude, now_s: float) -> None:
        """The autopilot's latest ATTITUDE, received at monotonic time ``now_s``."""
        self._autopilot = (attitude, now_s)

    def attitude_fresh(self, now_s: float) -> bool:
        """Whether the autopilot's attitude is recent enough to rotate by."""
        return self._autopilot is not None and (
            now_s - self._autopilot[1] <= self.config.attitude.stale_s
        )

    def _choose_attitude(self, body: BodyVelocity, now_s: float) -> Attitude:
        if self.config.attitude.source == "dvl":
            return body.dvl_attitude
        fresh = self.attitude_fresh(now_s)
        source = "autopilot" if fresh else "dvl"
        if source != self._attitude_source:
            self._attitude_source = source
            if fresh:
                log.info("attitude.autopilot")
            else:
                self.stats.attitude_fallbacks += 1
                log.warning(
                    "attitude.fallback_dvl",
                    stale_s=self.config.attitude.stale_s,
                    received=self._autopilot is not None,
                )
        if fresh and self._autopilot is not None:
            return self._autopilot[0]
        return body.dvl_attitude

    # -- the sequence --------------------------------------------------------------

    def handle(self, ensemble: Ensemble, arrival_us: int, now_s: float) -> Outputs:
        """The whole sequence in the calling thread (the repair included), its debug lines
        written."""
        outputs = self.process(ensemble, arrival_us, now_s)
        self.flush_log()
        return outputs

    def process(self, ensemble: Ensemble, arrival_us: int, now_s: float) -> Outputs:
        """The whole sequence in the calling thread (the repair included), its debug lines
        held back for :meth:`flush_log`, as the daemon writes them after sending."""
        step = self.receive(ensemble, arrival_us, now_s)
        if isinstance(step, RepairNeeded):
            step = self.complete(step, self.chain.repair(step.request, step.time_s), now_s)
        return step

    def flush_log(self) -> None:
        """Write the debug lines (``repair.done``, ``velocity.sent``, ``velocity.none``) held
        back since the last flush: the caller flushes once the ensemble's messages are sent,
        so that writing them never delays a message; the next :meth:`receive` flushes what
        a caller left."""
        later, self._later = self._later, []
        for write in later:
            write()

    def receive(self, ensemble: Ensemble, arrival_us: int, now_s: float) -> Outputs | RepairNeeded:
        """Solve what can be solved now; a two-beam ensemble comes back as :class:`RepairNeeded`."""
        self.flush_log()
        self.shadow_round()  # what a caller left: the shadow must see it before this repair
        self.stats.ensembles += 1
        step = self.solver.begin(ensemble)
        if isinstance(step, PendingRepair):
            return RepairNeeded(step, arrival_us)
        return self._finish(ensemble, step, arrival_us, now_s)

    def complete(
        self, needed: RepairNeeded, result: RepairResult | RepairFailure, now_s: float
    ) -> Outputs:
        """The chain's answer to :class:`RepairNeeded`, turned into outputs."""
        pending = needed.pending
        self.stats.budget_misses += sum(a.outcome.budget_miss for a in result.attempts)
        number = pending.ensemble.variable.ensemble_number
        step: BodyVelocity | NoVelocity
        if isinstance(result, RepairFailure):
            log.info(
                "repair.failed",
                ensemble=number,
                missing=pending.request.missing,
                history=len(pending.request.history),
                attempts=_attempts(result),
            )
            step = self.solver.repair_failed()
        else:
            step = self.solver.finish(pending, result.beams, result.stage, result.beam_sigma)
            self._later.append(functools.partial(_log_repaired, number, pending, result, step))
        return self._finish(
            pending.ensemble, step, needed.arrival_us, now_s, needed=needed, repair=result
        )

    def _finish(
        self,
        ensemble: Ensemble,
        step: BodyVelocity | NoVelocity,
        arrival_us: int,
        now_s: float,
        *,
        needed: RepairNeeded | None = None,
        repair: RepairResult | RepairFailure | None = None,
    ) -> Outputs:
        number = ensemble.variable.ensemble_number
        request = None if needed is None else needed.request
        if isinstance(step, NoVelocity):
            messages = self._no_velocity(number, step)
            return Outputs(number, messages, reason=step, request=request, repair=repair)
        usec, jump = self._clock.map(ensemble.variable.time, arrival_us)
        if jump:
            log.info("clock.rtc_discontinuity", ensemble=number)
            self.mark_discontinuity()
        estimate = to_ned(step, self._choose_attitude(step, now_s), usec)
        messages = self._velocity(estimate, now_s)
        if self.chain.shadow is not None:
            self._unobserved = _Unobserved(ensemble, step, request)
        return Outputs(number, messages, estimate=estimate, request=request, repair=repair)

    def ahead(self) -> Array | None:
        """The beam history a repair of the next ensemble would start from (``None``: empty),
        for :meth:`RepairChain.prepare` once the last ensemble's messages are sent."""
        history = self.solver.history
        return history if len(history) else None

    def shadow_round(self) -> ShadowRound | None:
        """The shadow work the last ensemble brings, if it was measured (four beams) or
        repaired: the scorer observes it now. Call it once the ensemble's messages are sent;
        ``None`` once taken, and for any other ensemble."""
        shadow, due, self._unobserved = self.chain.shadow, self._unobserved, None
        if shadow is None or due is None:
            return None
        body, request, time_s = due.body, due.request, ensemble_time_s(due.ensemble)
        if body.stage == MEASURED:
            priors = shadow.prior_interval_s
            geometry = self.solver.geometry(due.ensemble)
            work = shadow.observe(time_s, body.beams, geometry, self.solver.heave_m_s)
            if shadow.prior_interval_s != priors:
                log.info(
                    "repair.priors_interval",
                    priors_s=shadow.prior_interval_s,
                    sampling_s=round(shadow.sampling_interval_s, 3),
                )
            return work
        if request is not None:
            return shadow.after_repair(request.missing, time_s)
        return None

    def _no_velocity(self, number: int, reason: NoVelocity) -> tuple[bytes, ...]:
        self.stats.no_velocity[reason.value] += 1
        self._later.append(
            functools.partial(log.debug, "velocity.none", ensemble=number, reason=reason.value)
        )
        if self.velocity_ok is not False:
            self.velocity_ok = False
            log.warning(
                "velocity.lost", reason=reason.value, message=reason.message, ensemble=number
            )
        if reason is not NoVelocity.REPAIR_FAILED:
            # A repair that came too late is one missing sample: the beam history is still the
            # last complete beams (the solver keeps it), so the rest of the dropout is repaired.
            self.mark_discontinuity()
        return ()

    def _velocity(self, estimate: VelocityEstimate, now_s: float) -> tuple[bytes, ...]:
        encoder, mav = self.encoder, self.config.mavlink
        messages: list[bytes] = []
        if self._discontinuity:
            self._discontinuity = False
            self.reset_counter = (self.reset_counter + 1) % 256
            encoder.forget()
        if self.velocity_ok is False:
            log.info("velocity.restored", ensemble=estimate.body.ensemble_number)
        self.velocity_ok = True
        messages.append(encoder.vision_speed_estimate(estimate, self.reset_counter))
        self.stats.velocities_sent += 1
        self.stats.stages[estimate.body.stage] += 1
        if mav.vision_position_delta and (delta := encoder.vision_position_delta(estimate)):
            messages.append(delta)
        if mav.odometry:
            remote = self.autopilot_time(estimate.usec)
            messages.append(encoder.odometry(estimate, self.reset_counter, remote))
        if mav.distance_sensor:
            boot_ms = int((now_s - self._boot_s) * 1000)
            if (distance := encoder.distance_sensor(estimate, boot_ms)) is not None:
                messages.append(distance)
        self._later.append(functools.partial(_log_sent, estimate, self.reset_counter))
        return tuple(messages)


def _attempts(result: RepairResult | RepairFailure) -> list[tuple[str, str, float]]:
    """Each stage the chain tried: its name, outcome and latency (ms)."""
    return [(a.stage, str(a.outcome), round(a.latency_s * 1e3, 3)) for a in result.attempts]


def _log_repaired(
    number: int, pending: PendingRepair, result: RepairResult, body: BodyVelocity
) -> None:
    log.debug(
        "repair.done",
        ensemble=number,
        stage=result.stage,
        missing=pending.request.missing,
        latency_ms=round(result.latency_s * 1e3, 3),
        attempts=_attempts(result),
        beam_sigma=body.beam_sigma,
    )


def _log_sent(estimate: VelocityEstimate, reset_counter: int) -> None:
    log.debug(
        "velocity.sent",
        ensemble=estimate.body.ensemble_number,
        stage=estimate.body.stage,
        n_valid=estimate.body.n_valid,
        usec=estimate.usec,
        ned=[round(x, 4) for x in estimate.velocity_ned.tolist()],
        sigma=round(estimate.sigma, 5),
        attitude=estimate.attitude.source,
        reset_counter=reset_counter,
    )
