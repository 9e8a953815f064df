"""Link impairment: what a lossy, late network does to a stream of messages (pure, no I/O).

One :class:`ImpairedChannel` sits at the receiving end of one link in one direction:

    peer:J>I     VesselState of vessel J as agent I receives it (Zenoh)
    to_hull:I    HIL_ACTUATOR_CONTROLS from agent I as hull I receives them (MAVLink)
    from_hull:I  ODOMETRY from hull I as agent I receives it (MAVLink)

Every message is offered with its stamp (the simulation time it describes, on the control
grid) and the receiver's present time; the channel either drops it or schedules it for
``now + delay + jitter`` and hands it out when the receiver's clock gets there:

- delay ``delay_s`` and jitter ``jitter_s`` drawn from ``jitter``: ``uniform`` on
  [-jitter_s, +jitter_s] or ``normal`` with standard deviation jitter_s; a negative total is
  clipped to 0 (a message never arrives before it was sent);
- independent loss with probability ``loss`` per message;
- burst loss, Gilbert-Elliott: a two-state chain stepped once per control period of the
  stamp, good -> bad with probability ``p_enter``, bad -> good with ``p_exit``, losing a
  message with ``loss_good`` / ``loss_bad`` in each state. Long-run loss
  pi_bad loss_bad + (1 - pi_bad) loss_good with pi_bad = p_enter / (p_enter + p_exit);
  mean burst length 1 / p_exit periods;
- reordering: with jitter, a later message may overtake an earlier one (``reorder``, the
  default, as netem does); ``reorder = false`` keeps first-in first-out;
- outages: every message stamped within [from_s, to_s) is lost (a link that drops and comes
  back).

A message is lost when any of the three says so. Lockstep runs give the channel simulation
time (``now`` = the stamp when the message is sent, the receiver's tick when it asks), so a
200 ms delay is exactly two 0.1 s control periods. Realtime runs give it wall-clock seconds
(monotonic), on top of whatever the real transport adds.

Reproducible from one seed: the random numbers for a message are a counter-based draw from
BLAKE2b of (seed, link, step of the stamp), so they do not depend on arrival order, process
or platform, and the in-process simulator draws exactly what the processes draw.
"""

from __future__ import annotations

import hashlib
import heapq
import math
import struct
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from .clock import step_of
from .config import ConfigError, from_mapping

KINDS = ("peer", "to_hull", "from_hull")
JITTER_DISTRIBUTIONS = ("uniform", "normal")
_EPS_S = 1e-9  # a delivery due "at" t is due at t despite float rounding
_GE_MAX_STEPS = 512  # a longer gap in stamps: the burst chain restarts from its stationary law


class ImpairmentError(ValueError):
    """An impairment specification that cannot be used, with what is wrong."""


@dataclass(frozen=True)
class Burst:
    """Gilbert-Elliott burst loss, stepped once per control period."""

    p_enter: float  # good -> bad, per period
    p_exit: float  # bad -> good, per period
    loss_bad: float = 1.0
    loss_good: float = 0.0

    def __post_init__(self) -> None:
        for name in ("p_enter", "p_exit", "loss_bad", "loss_good"):
            _probability(name, getattr(self, name))
        if self.p_enter + self.p_exit <= 0:
            raise ImpairmentError("burst: p_enter + p_exit must be positive")

    @property
    def stationary_bad(self) -> float:
        return self.p_enter / (self.p_enter + self.p_exit)

    @property
    def mean_loss(self) -> float:
        pi = self.stationary_bad
        return pi * self.loss_bad + (1 - pi) * self.loss_good


@dataclass(frozen=True)
class LinkImpairment:
    delay_s: float = 0.0
    jitter_s: float = 0.0
    jitter: str = "uniform"
    loss: float = 0.0
    burst: Burst | None = None
    reorder: bool = True
    outages: tuple[tuple[float, float], ...] = ()

    def __post_init__(self) -> None:
        for name in ("delay_s", "jitter_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ImpairmentError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.jitter not in JITTER_DISTRIBUTIONS:
            raise ImpairmentError(f"jitter {self.jitter!r}: one of {', '.join(JITTER_DISTRIBUTIONS)}")
        _probability("loss", self.loss)
        for window in self.outages:
            if len(window) != 2 or not all(math.isfinite(v) for v in window) or window[1] < window[0]:
                raise ImpairmentError(f"outage {window!r}: expected [from_s, to_s] with from_s <= to_s")

    @property
    def is_null(self) -> bool:
        return self == LinkImpairment()

    def to_spec(self) -> str:
        """The ``key=value,...`` text :func:`parse_spec` reads back (only what differs from default)."""
        changed = {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) != f.default}
        return format_settings(changed)


def format_settings(values: Mapping[str, Any]) -> str:
    """``key=value,...`` for settings as :func:`parse_spec` reads them."""
    parts = []
    for key, value in values.items():
        if key == "burst":
            parts.append(f"burst={value.p_enter!r}/{value.p_exit!r}/{value.loss_bad!r}/{value.loss_good!r}")
        elif key == "outages":
            parts.append("outages=" + ";".join(f"{a!r}-{b!r}" for a, b in value))
        elif key == "reorder":
            parts.append(f"reorder={'yes' if value else 'no'}")
        elif key == "jitter":
            parts.append(f"jitter={value}")
        else:
            parts.append(f"{key}={float(value)!r}")
    return ",".join(parts)


def _probability(name: str, value: Any) -> None:
    if not (isinstance(value, int | float) and not isinstance(value, bool) and 0.0 <= value <= 1.0):
        raise ImpairmentError(f"{name} must be a probability in [0, 1], got {value!r}")


# ---------------------------------------------------------------------------------------
# which links a target names


@dataclass(frozen=True)
class Target:
    """``peer``, ``peer:J>I`` (J or I may be ``*``), ``to_hull``, ``to_hull:I``, ``from_hull[:I]``."""

    kind: str
    sender: int | None = None  # peer links only; None = any
    receiver: int | None = None  # peer: the receiving vessel; hull links: the vessel

    @property
    def specificity(self) -> int:
        return (self.sender is not None) + (self.receiver is not None)

    def matches(self, kind: str, sender: int | None, receiver: int) -> bool:
        return (
            self.kind == kind
            and (self.sender is None or self.sender == sender)
            and (self.receiver is None or self.receiver == receiver)
        )

    def __str__(self) -> str:
        if self.kind == "peer":
            if self.sender is None and self.receiver is None:
                return "peer"
            return f"peer:{_star(self.sender)}>{_star(self.receiver)}"
        return self.kind if self.receiver is None else f"{self.kind}:{self.receiver}"


def _star(value: int | None) -> str:
    return "*" if value is None else str(value)


def parse_target(text: str) -> Target:
    text = text.strip()
    kind, _, rest = text.partition(":")
    if kind not in KINDS:
        raise ImpairmentError(f"link {text!r}: starts with one of {', '.join(KINDS)}")
    if not rest:
        return Target(kind)
    try:
        if kind == "peer":
            sender, sep, receiver = rest.partition(">")
            if not sep:
                raise ValueError
            return Target(kind, _id_or_any(sender), _id_or_any(receiver))
        return Target(kind, None, _id_or_any(rest))
    except ValueError:
        shape = "peer:SENDER>RECEIVER (ids or *)" if kind == "peer" else f"{kind}:VESSEL"
        raise ImpairmentError(f"link {text!r}: expected {shape}") from None


def _id_or_any(text: str) -> int | None:
    text = text.strip()
    if text == "*":
        return None
    value = int(text)
    if value < 0:
        raise ValueError
    return value


# ---------------------------------------------------------------------------------------
# the configuration of a run: targets -> partial link settings, merged by specificity

_FIELDS = {f.name for f in fields(LinkImpairment)}


@dataclass(frozen=True)
class ImpairmentConfig:
    """A run's impairment: a seed and settings per target, later and more specific ones winning."""

    seed: int = 0
    rules: tuple[tuple[Target, Mapping[str, Any]], ...] = ()

    @property
    def is_null(self) -> bool:
        return not self.rules

    def link(self, kind: str, sender: int | None, receiver: int) -> LinkImpairment:
        """The settings of one link (the default, unimpaired, where no rule names it)."""
        merged: dict[str, Any] = {}
        chosen = sorted((t.specificity, i) for i, (t, _) in enumerate(self.rules) if t.matches(kind, sender, receiver))
        for _, i in chosen:
            merged.update(self.rules[i][1])
        return LinkImpairment(**merged)

    def with_rules(self, more: Iterable[tuple[Target, Mapping[str, Any]]]) -> ImpairmentConfig:
        return replace(self, rules=self.rules + tuple(more))

    def to_specs(self) -> list[str]:
        """One ``TARGET:key=value,...`` per rule (what ``--impair`` takes)."""
        return [f"{target}:{format_settings(values)}" for target, values in self.rules if values]

    def describe(self) -> dict[str, Any]:
        """JSON-ready: the seed and each rule's settings (for summaries and recordings)."""
        return {
            "seed": self.seed,
            "specs": self.to_specs(),
            "rules": {str(t): _json_ready(LinkImpairment(**v)) for t, v in self.rules},
        }


def _json_ready(spec: LinkImpairment) -> dict[str, Any]:
    d = asdict(spec)
    d["outages"] = [list(w) for w in spec.outages]
    return d


def parse_spec(text: str) -> tuple[Target, dict[str, Any]]:
    """``TARGET:key=value,key=value`` (the ``--impair`` option), e.g. ``peer:delay_s=0.2,loss=0.2``,
    ``peer:1>2:jitter_s=0.05,jitter=normal``, ``to_hull:3:outages=20-25``,
    ``from_hull:burst=0.05/0.5`` (p_enter/p_exit[/loss_bad[/loss_good]])."""
    head, sep, params = text.rpartition(":")
    if not sep or "=" not in params:
        raise ImpairmentError(f"--impair {text!r}: expected TARGET:key=value[,key=value...], e.g. peer:delay_s=0.2")
    target = parse_target(head)
    values: dict[str, Any] = {}
    for item in params.split(","):
        key, eq, raw = item.partition("=")
        key, raw = key.strip(), raw.strip()
        if not eq or key not in _FIELDS:
            raise ImpairmentError(f"--impair {text!r}: unknown setting {key!r}; known: {', '.join(sorted(_FIELDS))}")
        values[key] = _parse_value(key, raw, text)
    LinkImpairment(**values)  # validate now, naming the option
    return target, values


def _parse_value(key: str, raw: str, text: str) -> Any:
    try:
        if key == "jitter":
            return raw
        if key == "reorder":
            if raw.lower() in ("1", "yes", "true", "on"):
                return True
            if raw.lower() in ("0", "no", "false", "off"):
                return False
            raise ValueError
        if key == "burst":
            parts = [float(p) for p in raw.split("/")]
            if not 2 <= len(parts) <= 4:
                raise ValueError
            return Burst(*parts)
        if key == "outages":
            windows = []
            for w in raw.split(";"):
                a, _, b = w.partition("-")
                windows.append((float(a), float(b)))
            return tuple(windows)
        return float(raw)
    except (ValueError, TypeError):
        raise ImpairmentError(f"--impair {text!r}: cannot read {key}={raw!r}") from None


@dataclass(frozen=True)
class _ImpairmentTable:
    seed: int = 0
    links: dict[str, LinkImpairment] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.seed < 0:
            raise ImpairmentError("seed must be an integer >= 0")


def from_table(table: Mapping[str, Any], where: str) -> ImpairmentConfig:
    """The ``[impairment]`` table of a scenario, read strictly (bridge.config)::

    [impairment]
    seed = 7
    [impairment.links]
    "peer" = { delay_s = 0.2, loss = 0.2 }
    "peer:1>2" = { jitter_s = 0.05, jitter = "normal" }
    "to_hull:3" = { outages = [[20.0, 25.0]] }
    "from_hull" = { burst = [0.05, 0.5] }

    A rule sets only the settings it names (a later rule for the same link changes those alone).
    """
    try:
        raw = from_mapping(_ImpairmentTable, dict(table), where=f"{where}: impairment")
    except ConfigError as exc:
        raise ImpairmentError(str(exc)) from None
    rules = []
    for name, spec in raw.links.items():
        given = table["links"][name]
        rules.append((parse_target(name), {key: getattr(spec, key) for key in given}))
    return ImpairmentConfig(seed=raw.seed, rules=tuple(rules))


# ---------------------------------------------------------------------------------------
# the channel


def link_name(kind: str, sender: int | None, receiver: int) -> str:
    return f"peer:{sender}>{receiver}" if kind == "peer" else f"{kind}:{receiver}"


def uniforms(seed: int, link: str, step: int) -> tuple[float, ...]:
    """Eight independent uniforms in [0, 1) for one message: a counter-based draw (BLAKE2b)."""
    digest = hashlib.blake2b(f"{seed}|{link}|{step}".encode(), digest_size=64).digest()
    return tuple((v >> 11) * (1.0 / (1 << 53)) for v in struct.unpack("<8Q", digest))


@dataclass
class ChannelCounters:
    offered: int = 0
    lost: int = 0  # all causes
    lost_outage: int = 0
    lost_burst: int = 0
    delivered: int = 0


@dataclass
class ImpairedChannel:
    """One link, one direction; see the module docstring."""

    spec: LinkImpairment
    seed: int
    link: str
    period_s: float
    counters: ChannelCounters = field(default_factory=ChannelCounters)

    def __post_init__(self) -> None:
        self._queue: list[tuple[float, int, Any]] = []
        self._order = 0
        self._last_delivery = -math.inf
        self._bad = False
        self._chain_step: int | None = None
        self._null = self.spec.is_null  # once, not per message: the unimpaired path stays cheap

    @property
    def is_null(self) -> bool:
        """The link passes every message on at once, in order (its spec is the null one)."""
        return self._null

    def offer(self, stamp_s: float, now: float, item: Any) -> bool:
        """Hand a message to the link; False if it was lost. Receivers drop repeats before this."""
        step = step_of(stamp_s, self.period_s)
        self.counters.offered += 1
        spec = self.spec
        if self._null:
            self._push(now, item)
            return True
        u = uniforms(self.seed, self.link, step)
        lost = u[0] < spec.loss
        if spec.burst is not None and self._burst_loses(step, u):
            lost = True
            self.counters.lost_burst += 1
        if any(a <= stamp_s < b for a, b in spec.outages):
            lost = True
            self.counters.lost_outage += 1
        if lost:
            self.counters.lost += 1
            return False
        delay = spec.delay_s + self._jitter(u[3], u[4])
        due = now + max(0.0, delay)
        if not spec.reorder:
            due = max(due, self._last_delivery)
        self._last_delivery = max(self._last_delivery, due)
        self._push(due, item)
        return True

    def due(self, now: float) -> list[Any]:
        """Messages whose time has come, in the order they arrive."""
        if not self._queue:
            return []
        out = []
        while self._queue and self._queue[0][0] <= now + _EPS_S:
            out.append(heapq.heappop(self._queue)[2])
        self.counters.delivered += len(out)
        return out

    def next_due(self) -> float | None:
        return self._queue[0][0] if self._queue else None

    def _push(self, due: float, item: Any) -> None:
        heapq.heappush(self._queue, (due, self._order, item))
        self._order += 1

    def _jitter(self, u1: float, u2: float) -> float:
        j = self.spec.jitter_s
        if j == 0:
            return 0.0
        if self.spec.jitter == "uniform":
            return j * (2.0 * u1 - 1.0)
        return j * math.sqrt(-2.0 * math.log(1.0 - u1)) * math.cos(2.0 * math.pi * u2)  # Box-Muller

    def _burst_loses(self, step: int, u: tuple[float, ...]) -> bool:
        """Step the Gilbert-Elliott chain to ``step`` (one transition per period) and draw in its state."""
        b = self.spec.burst
        last = self._chain_step
        if last is None or step - last > _GE_MAX_STEPS:
            self._bad = u[1] < b.stationary_bad  # start (or restart) from the stationary law
        elif step > last:
            for s in range(last + 1, step + 1):
                v = u[1] if s == step else uniforms(self.seed, self.link, s)[1]
                self._bad = v < (1 - b.p_exit if self._bad else b.p_enter)
        # step <= last (a message overtaken in realtime): the chain stays where it is
        self._chain_step = step if last is None else max(last, step)
        return u[2] < (b.loss_bad if self._bad else b.loss_good)


def add_arguments(parser, examples: str) -> None:
    """``--impair`` and ``--impair-seed`` on a process's command line (agent, hull)."""
    parser.add_argument(
        "--impair",
        action="append",
        default=[],
        metavar="LINK:SETTINGS",
        help=f"impair a link into this process, applied here at the receiver (docs/delay.md): {examples}; "
        "lockstep in simulation seconds, realtime in wall seconds; rules for other links are ignored; repeatable",
    )
    parser.add_argument("--impair-seed", type=int, default=0, help="seed of the impairment's random draws (default 0)")


def from_arguments(args) -> ImpairmentConfig:
    """The configuration :func:`add_arguments` collected (raises :class:`ImpairmentError`)."""
    return ImpairmentConfig(seed=args.impair_seed, rules=tuple(parse_spec(spec) for spec in args.impair))
