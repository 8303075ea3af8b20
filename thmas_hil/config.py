"""Configuration: one YAML file per system, validated in full before anything runs.

The paper's symbols map to keys as follows (see docs/user-guide.md): N -> ``system.N``, T_s ->
``system.Ts``, M -> ``system.M`` (eq. 11), w -> ``plant.w`` or derived for an MMC
(w = i N T_s / C, Sec. 4.1), k_fb -> ``control.k_fb`` (eq. 23), sigma(m) and u_L(m) ->
``supervisor.profile`` (eq. 1), x_i(0) -> ``initial.x``.
"""

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Self

import yaml
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    model_validator,
)

from thmas_hil.algorithm.leader import leader_reference
from thmas_hil.algorithm.schedulers import SCHEDULERS
from thmas_hil.algorithm.topology import TOPOLOGIES
from thmas_hil.errors import ConfigError
from thmas_hil.protocol.frames import MAX_MODULES, gain_refusal
from thmas_hil.protocol.objects import HEARTBEAT_TIME, WATCHDOG_TIME, default_s

__all__ = ["Config", "ConfigError", "load", "parse"]


PositiveFloat = Annotated[float, Field(gt=0)]
#: the most steps a run may be given (31 years at 1 kHz); what a run holds of them is checked
#: against this machine's memory where it would be allocated
MAX_STEPS = 10**12
#: a config file is a few KB; anything this long is refused unread
MAX_CONFIG_BYTES = 1 << 20


def _carried(k_fb: float) -> float:
    if (why := gain_refusal(k_fb)) is not None:
        raise ValueError(why)
    return k_fb


#: a feedback gain: positive, and one that GAIN's float32 carries as it is
Gain = Annotated[float, Field(gt=0), AfterValidator(_carried)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


class SystemConfig(_Strict):
    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_-]+$")
    N: int = Field(ge=1, le=MAX_MODULES)
    Ts: PositiveFloat
    M: int = Field(ge=1)
    steps: int = Field(ge=1, le=MAX_STEPS)


class IntegratorPlant(_Strict):
    """The paper's single integrator x(k+1) = x(k) + w q u (eq. 2)."""

    kind: Literal["integrator"]
    w: PositiveFloat


class PumpPlant(_Strict):
    """Pump flow Q driven by armature current, w = pump constant (Sec. 4.2, eq. 31)."""

    kind: Literal["pump"]
    w: PositiveFloat


class MmcPlant(_Strict):
    """Full-bridge submodule capacitor; w = |i_arm| N Ts / C (Sec. 4.1), i_arm = i_dc +
    i_ac sin(2 pi f_ac t + phase)."""

    kind: Literal["mmc"]
    C: PositiveFloat
    i_arm: float
    i_ac: float = 0.0
    f_ac: PositiveFloat = 50.0
    #: phase of the AC arm current (degrees), e.g. 0 / -120 / 120 for phases a, b, c
    phase: float = 0.0

    @model_validator(mode="after")
    def _current_flows(self) -> Self:
        if self.i_arm == 0.0 and self.i_ac == 0.0:
            raise ValueError("i_arm and i_ac are both 0: the capacitors can never be balanced")
        return self


Plant = Annotated[IntegratorPlant | PumpPlant | MmcPlant, Field(discriminator="kind")]


def _one_of(registry: dict[str, Any], what: str) -> AfterValidator:
    def check(name: str) -> str:
        if name not in registry:
            raise ValueError(f"unknown {what} {name!r}; expected one of {sorted(registry)}")
        return name

    return AfterValidator(check)


#: the choices are the registries' keys (schedulers.SCHEDULERS, topology.TOPOLOGIES)
TopologyName = Annotated[str, _one_of(TOPOLOGIES, "topology")]
SchedulerName = Annotated[str, _one_of(SCHEDULERS, "scheduler")]


class ControlConfig(_Strict):
    k_fb: Gain
    quantised: bool
    topology: TopologyName = "ring"
    scheduler: SchedulerName = "paper"
    allow_unstable_gain: bool = False


class InitialConfig(_Strict):
    x: list[float] = Field(min_length=1)


class ProfileEntry(_Strict):
    """One change of the higher layer: at period ``m`` (or the first boundary at or after
    time ``t``), set sigma and/or the reference (``x_L``, or ``v_C_sum_ref`` for an MMC)."""

    m: int | None = Field(default=None, ge=0)
    t: float | None = Field(default=None, ge=0)
    sigma: int | None = Field(default=None, ge=1)
    x_L: float | None = None
    v_C_sum_ref: float | None = None
    k_fb: Gain | None = None

    @model_validator(mode="after")
    def _one_time(self) -> Self:
        if (self.m is None) == (self.t is None):
            raise ValueError("give exactly one of m (period index) or t (seconds)")
        if self.x_L is not None and self.v_C_sum_ref is not None:
            raise ValueError("give x_L or v_C_sum_ref, not both")
        return self


class DemandEntry(_Strict):
    """The demand policy's total target (e.g. the pumps' total flow Q*) from period m (or
    the first boundary at or after t) on."""

    m: int | None = Field(default=None, ge=0)
    t: float | None = Field(default=None, ge=0)
    total: float

    @model_validator(mode="after")
    def _one_time(self) -> Self:
        if (self.m is None) == (self.t is None):
            raise ValueError("give exactly one of m (period index) or t (seconds)")
        return self


class NlmConfig(_Strict):
    """Nearest-level modulation of each arm (``supervisor.policy: nlm``, algorithm/modulation)."""

    #: DC-link voltage (V): the arm's capacitor-voltage sum target, x_L = V_dc / N (eq. 29)
    V_dc: PositiveFloat
    #: peak AC phase voltage (V), at the plant's f_ac
    V_ac: PositiveFloat


class SupervisorConfig(_Strict):
    """The higher layer f(m) (eq. 1): ``profile`` replays the profile; ``demand`` sets
    x_L = total / N and picks sigma = N while the error exceeds ``band`` (fast tracking),
    ``sigma_min`` once it is inside (fewer switchings, the switching algorithm keeps the
    working time balanced)."""

    profile: list[ProfileEntry] = Field(min_length=1)
    policy: Literal["profile", "demand", "nlm"] = "profile"
    nlm: NlmConfig | None = None
    demand: list[DemandEntry] = Field(default_factory=list)
    band: PositiveFloat | None = None
    sigma_min: int = Field(default=1, ge=1)


class ArmConfig(_Strict):
    """One arm of a three-phase MMC: its own bus and gateway; N, the modules and the plant are
    the config's (the plant's AC arm current taking the leg's phase, + 180 degrees below)."""

    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_-]+$")
    #: the leg's phase (degrees): 0, -120, 120 for phases a, b, c
    leg: float = 0.0
    side: Literal["upper", "lower"]
    #: this arm's bus, INTERFACE:CHANNEL (e.g. socketcan:vcan3); none: the run's (``run`` on
    #: its virtual default: a channel of its own per arm; on a real bus: that bus, shared)
    bus: str | None = Field(default=None, pattern=r"^[A-Za-z0-9_]+:\S+$")
    #: added to this arm's frame IDs (arms on one bus need ID ranges apart); none: can.id_offset
    id_offset: int | None = Field(default=None, ge=0, le=126)


class MetricsConfig(_Strict):
    #: consensus band for the settling step, in state units (default: 1e-3 |x_L| continuous,
    #: 1.5 w quantised).
    tolerance: PositiveFloat | None = None


class SweepConfig(_Strict):
    """The grid ``thmas-hil compare`` runs (each of its options overrides one list; an empty
    list: the config's own choice)."""

    scheduler: list[SchedulerName] = Field(default_factory=list)
    topology: list[TopologyName] = Field(default_factory=list)
    sigma: list[Annotated[int, Field(ge=1)]] = Field(default_factory=list)
    k_fb: list[Gain] = Field(default_factory=list)
    seeds: int = Field(default=10, ge=1)


class FaultConfig(_Strict):
    """One injected fault of one emulated module, active for steps [from_step, to_step).

    kinds: ``dropout`` (sends nothing), ``late`` (frames delayed by ``delay`` s), ``stuck``
    (measures and reports its state frozen at from_step), ``noise`` (Gaussian measurement
    noise of std ``value``), ``offset`` (measurement offset ``value``), ``corrupt`` (each frame
    sent is corrupted with probability ``probability``).
    """

    module: int = Field(ge=1)
    kind: Literal["dropout", "late", "stuck", "noise", "offset", "corrupt"]
    from_step: int = Field(default=0, ge=0)
    to_step: int | None = Field(default=None, ge=1)
    value: float = 0.0
    delay: float = Field(default=0.0, ge=0)
    probability: float = Field(default=1.0, ge=0, le=1)
    seed: int = 0


class ModulesConfig(_Strict):
    """The emulated module boards (firmware_model)."""

    #: no valid SYNC for this long (s) -> safe state (bypass, n = 0); object 2003h (ms)
    watchdog: float = Field(default=default_s(WATCHDOG_TIME), ge=0.001, le=65.535)
    #: period (s) of the boards' CANopen heartbeats; object 1017h (ms)
    heartbeat: float = Field(default=default_s(HEARTBEAT_TIME), ge=0.001, le=65.535)
    #: start operational without waiting for NMT START (a board with no gateway NMT)
    autostart: bool = False
    #: the emulated boards' firmware: the Python reference or the C core (firmware_model/c)
    impl: Literal["python", "c"] = "python"
    faults: list[FaultConfig] = Field(default_factory=list)


class RealtimeConfig(_Strict):
    """How the real-time loop is run (Linux real-time practice, as cyclictest does it)."""

    #: SCHED_FIFO priority of the loop thread (1..99) when permitted; None: normal scheduling
    priority: int | None = Field(default=50, ge=1, le=99)
    #: lock the process's memory (mlockall): no page fault in the loop
    lock_memory: bool = True
    #: CPUs the loop thread may run on (e.g. [1]); None: any
    cpus: list[Annotated[int, Field(ge=0)]] | None = Field(default=None, min_length=1)
    #: freeze the garbage collector's heap after setup and collect only in slack time
    gc_in_slack: bool = True
    #: emulated boards (run / gateway --with-modules) in a process of their own, so they do
    #: not share the loop's interpreter lock; "thread" only when told to
    boards: Literal["process", "thread"] = "process"


class GatewayConfig(_Strict):
    """The leader on the bus (thmas-hil gateway)."""

    #: lockstep: next step as soon as every live module answered; realtime: fixed period
    mode: Literal["lockstep", "realtime"] = "lockstep"
    #: real-time step period (s); default system.Ts
    period: PositiveFloat | None = None
    #: lockstep: longest wait (s) for the states of a step (long: a busy host must not make a
    #: module late; its boards' watchdog is fed meanwhile, see modules.watchdog)
    step_timeout: PositiveFloat = 1.0
    #: a module missing its state this many steps in a row is lost (taken out of Phi)
    lost_after: int = Field(default=3, ge=1)
    #: a lost module answering this many steps in a row rejoins
    rejoin_after: int = Field(default=5, ge=1)
    #: keep the run's trajectory in memory ((5N + 8) bytes a step) for its summary; off for
    #: unbounded runs (telemetry and the recorder still see every step)
    keep_trajectory: bool = True
    #: after the live modules answered, how long (s) to wait for lost ones (to rejoin)
    rejoin_grace: PositiveFloat = 0.002
    #: attempts per frame when the bus refuses a send (ENOBUFS, bus-off), with a backoff
    #: that doubles from 100 us (14: 0.8 s in all; at most 20, 105 s)
    send_attempts: int = Field(default=14, ge=1, le=20)
    #: with a supervisor (gateway --zenoh): once it has been gone this long (s; its token
    #: undeclared or its link lost), every module to safe state until it is back (then START);
    #: until then the decisions it sent hold. Lockstep holds its step meanwhile (the states
    #: do not move: the run stays the simulation's), real time steps on with no module
    #: active. None: never; hold its decisions.
    supervisor_timeout: PositiveFloat | None = 2.0
    #: a frame on the gateway's own IDs (SYNC, NMT, REF, GAIN) that it did not send: always
    #: counted and reported; ``stop`` also ends the run (every module to safe state)
    on_foreign_frame: Literal["count", "stop"] = "count"
    #: c: on a SocketCAN socket or the socket pair of boards in a process of their own, the
    #: frames most of a step is in C (thmas_hil/apps/c/thmas_gateway.c: a STATE of the step
    #: that passes every check taken, SYNC / REF / GAIN sent), every other one as python
    #: takes and sends them all (the reference); in real time, the steps in C too, a stretch
    #: up to each period boundary (thmas_hil/apps/c/thmas_loop.c: the leader, the pace, the
    #: frames, the answers; telemetry from their records on a thread of its own)
    impl: Literal["python", "c"] = "c"
    realtime: RealtimeConfig = RealtimeConfig()


class ZenohConfig(_Strict):
    """Telemetry out and commands in (thmas-hil gateway --zenoh, supervisor, record)."""

    #: gateway name -> the endpoint it listens on; the supervisor connects to each
    gateways: dict[str, str] = Field(default_factory=lambda: {"gw0": "tcp/127.0.0.1:7447"})
    #: more endpoints every session connects to (Zenoh routers)
    connect: list[str] = Field(default_factory=list)
    #: a ``thmas-hil router`` every app goes through: it listens here (with the access
    #: control), gateways, supervisor and recorder connect to it as clients
    router: str | None = None
    #: network interfaces (by name) on which listen endpoints may be, besides loopback: a
    #: gateway's or router's endpoint elsewhere is refused unless its address is one of these
    #: interfaces' (said with a warning); the unspecified address never is
    interfaces: list[str] = Field(default_factory=list)
    #: a Zenoh JSON5 config file every session starts from (scouting stays off)
    config_file: str | None = None
    #: ``user:password`` dictionary file (or THMAS_ZENOH_CREDENTIALS); none: no authentication
    credentials: str | None = None
    #: publish telemetry every n-th step, JSON telemetry every n-th published sample
    telemetry_every: int = Field(default=1, ge=1)
    json_every: int = Field(default=50, ge=1)
    #: telemetry samples waiting for the link at most; more are dropped and counted
    queue: int = Field(default=10000, ge=1)


@dataclass(frozen=True)
class BusSpec:
    """A bus as ``INTERFACE:CHANNEL`` (``virtual:hil``, ``socketcan:vcan0``); either part may
    be missing (python-can's own configuration fills it in): the one parser of that form."""

    interface: str | None
    channel: str | None

    @classmethod
    def parse(cls, text: str | None) -> "BusSpec":
        if not text:
            return cls(None, None)
        interface, _, channel = text.partition(":")
        return cls(interface or None, channel or None)

    def __str__(self) -> str:
        return f"{self.interface or '(config)'}:{self.channel or '(config)'}"


class CanConfig(_Strict):
    #: python-can interface and channel of the bus (the command line's -i / -c win; neither:
    #: python-can's own configuration, else an in-process virtual bus)
    interface: str | None = None
    channel: str | None = None
    #: module i is CANopen node id_offset + i (N + id_offset <= 127), and the gateway's frames
    #: move with it, so systems sharing one bus never collide
    id_offset: int = Field(default=0, ge=0, le=126)
    #: the bus's (nominal) bit rate (bit/s): a real-time period must carry a step's frames
    bitrate: int = Field(default=1_000_000, ge=10_000, le=1_000_000)
    #: a CAN FD network: the protocol's own frames (SYNC, REF, GAIN, SAFE, STATE) are CAN FD
    #: frames with bit rate switching, CiA 301's stay classic (the DBC's ThmasFrameFormat);
    #: every board and the gateway must be set alike
    fd: bool = False
    #: CAN FD's data-phase bit rate (bit/s), with ``fd``
    data_bitrate: int = Field(default=5_000_000, ge=10_000, le=8_000_000)

    @model_validator(mode="after")
    def _rates(self) -> Self:
        if self.fd and self.data_bitrate < self.bitrate:
            raise ValueError(
                f"can.data_bitrate {self.data_bitrate} is below can.bitrate {self.bitrate}: "
                "CAN FD's data phase is at least as fast as its arbitration"
            )
        return self


class Config(_Strict):
    #: the file it was read from (for messages), not a key: set once, while it is validated
    #: (:func:`parse`'s ``source``)
    _source: str = PrivateAttr(default="<config>")
    system: SystemConfig
    plant: Plant
    control: ControlConfig
    initial: InitialConfig
    supervisor: SupervisorConfig
    metrics: MetricsConfig = MetricsConfig()
    sweep: SweepConfig = SweepConfig()
    can: CanConfig = CanConfig()
    modules: ModulesConfig = ModulesConfig()
    gateway: GatewayConfig = GatewayConfig()
    zenoh: ZenohConfig = ZenohConfig()
    #: the arms of a three-phase converter (each its own bus and gateway); none: one arm
    arms: list[ArmConfig] = Field(default_factory=list)

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        n = self.system.N
        if len(self.initial.x) != n:
            raise ValueError(f"initial.x has {len(self.initial.x)} values; expected N = {n}")
        first = self.supervisor.profile[0]
        if self.period_of(first) != 0 or first.sigma is None or self.reference_of(first) is None:
            raise ValueError(
                "supervisor.profile[0] must be at m = 0 (or t = 0) and set sigma "
                "and a reference (x_L or v_C_sum_ref)"
            )
        seen: dict[int, int] = {}
        for i, entry in enumerate(self.supervisor.profile):
            m = self.period_of(entry)
            if m in seen:
                raise ValueError(
                    f"supervisor.profile[{i}] is for period m = {m} again (as profile[{seen[m]}]):"
                    " give each period one entry"
                )
            seen[m] = i
            if entry.sigma is not None and entry.sigma > n:
                raise ValueError(f"supervisor.profile[{i}].sigma = {entry.sigma} exceeds N = {n}")
            if entry.v_C_sum_ref is not None and self.plant.kind != "mmc":
                raise ValueError(
                    f"supervisor.profile[{i}].v_C_sum_ref is for plant kind mmc; use x_L"
                )
        if self.supervisor.policy == "nlm" and (
            self.supervisor.nlm is None or not isinstance(self.plant, MmcPlant)
        ):
            raise ValueError("supervisor.policy nlm needs supervisor.nlm and plant kind mmc")
        for i, sigma in enumerate(self.sweep.sigma):
            if sigma > n:
                raise ValueError(f"sweep.sigma[{i}] = {sigma} exceeds N = {n}")
        names = [a.name for a in self.arms]
        if len(set(names)) != len(names):
            raise ValueError(f"arms: names must differ, got {names}")
        for i, fault in enumerate(self.modules.faults):
            if fault.module > n:
                raise ValueError(f"modules.faults[{i}].module = {fault.module} exceeds N = {n}")
        return self

    def model_post_init(self, context: Any) -> None:
        if isinstance(context, dict) and isinstance(context.get("source"), str):
            self._source = context["source"]

    @property
    def source(self) -> str:
        """Where it was read from (a file, ``<config>``; an arm's names the arm too)."""
        return self._source

    def derive(self, note: str | None = None, **sections: Any) -> "Config":
        """The one way to a changed config: ``cfg.derive(gateway={"step_timeout": 5.0})``
        merges each mapping into its section (anything else replaces the section) and
        validates the whole again; its source is this one's, with ``note`` in parentheses."""
        data = self.model_dump(mode="json")
        for key, value in sections.items():
            data[key] = {**data[key], **value} if isinstance(value, dict) else value
        return parse(data, f"{self._source} ({note})" if note else self._source)

    def period_of(self, entry: ProfileEntry) -> int:
        """Period index m of a profile entry (the first boundary k = mM at or after t)."""
        if entry.m is not None:
            return entry.m
        assert entry.t is not None
        return math.ceil(entry.t / (self.system.M * self.system.Ts) - 1e-9)

    def reference_of(self, entry: ProfileEntry) -> float | None:
        """u_L(m): x_L directly, or x_L = v_C_sum_ref / N for an MMC (eq. 29)."""
        if entry.v_C_sum_ref is not None:
            return leader_reference(entry.v_C_sum_ref, self.system.N)
        return entry.x_L


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2's floats: ``1e-6`` and ``4e-4`` are numbers (YAML
    1.1 wants a dot and a signed exponent, and reads them as strings)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def load(path: str | Path) -> Config:
    """Read and validate a YAML config; every problem names the file and the key path."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as e:
        raise ConfigError(f"{p}: cannot read config: {e.strerror}") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{p}: a config is at most {MAX_CONFIG_BYTES} bytes")
    try:
        data = yaml.load(raw.decode("utf-8"), Loader=_Loader)
    except yaml.YAMLError as e:
        raise ConfigError(f"{p}: not valid YAML: {e}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: not UTF-8 text") from None
    except (ValueError, OverflowError, RecursionError, MemoryError) as e:
        # PyYAML builds numbers and nesting Python refuses (a 5000-digit integer, 20,000
        # nested lists): still a bad config, in one line
        text = str(e) or type(e).__name__
        raise ConfigError(f"{p}: not a usable config: {text[:120]}") from None
    return parse(data, source=str(p))


def parse(data: Any, source: str = "<config>") -> Config:
    """Validate already-loaded data (a mapping) as a :class:`Config` read from ``source``."""
    if not isinstance(data, dict):
        raise ConfigError(
            f"{source}: expected a mapping at the top level, got {type(data).__name__}"
        )
    try:
        return Config.model_validate(data, context={"source": source})
    except ValidationError as e:
        raise ConfigError(f"{source}: " + "; ".join(_describe(err) for err in e.errors())) from None


def key_path(loc: tuple[str | int, ...]) -> str:
    """``("supervisor", "profile", 0, "sigma")`` -> ``supervisor.profile[0].sigma``."""
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _describe(err: Any) -> str:
    path = key_path(tuple(err["loc"])) or "(top level)"
    kind = err["type"]
    got = err.get("input")
    if kind == "extra_forbidden":
        return f"{path}: unknown key"
    if kind == "missing":
        return f"{path}: missing key"
    if kind == "finite_number":
        return f"{path}: expected a finite number, got {got!r}"
    msg = err["msg"].removeprefix("Value error, ")
    return f"{path}: {msg} (got {got!r})" if not isinstance(got, dict | list) else f"{path}: {msg}"
