"""The recorder: every Zenoh sample under a fleet's prefix into one MCAP file.

    Zenoh fleet/<fleet>/**  --> Zenoh's own FIFO (filled on Zenoh's threads, no Python involved)
    main loop: take samples in batches, decode by key, write a channel per topic,
               close a chunk every 0.5 s

What lands where (docs/recordings.md has the full table):

| Zenoh key                                  | MCAP topic(s)                                   | encoding |
|--------------------------------------------|-------------------------------------------------|----------|
| ``.../vessel/<id>/state``                   | same key, decoded VesselState                   | json     |
| ``.../vessel/<id>/diag``                    | same key                                        | json     |
| ``.../vessel/<id>/mavlink/<dir>``           | same key: the raw frames; ``<key>/<MSG>`` decoded | mavlink2 / json |
| anything else                               | same key, payload as text and base64            | json     |

``log_time`` is the wall-clock time (ns since the Unix epoch) at which the recorder took the
sample from the queue (milliseconds after its arrival unless the recorder is behind).
``publish_time`` is the simulation time (ns since t = 0) the message carries (VesselState
``stamp_s``, diagnostics ``t``, MAVLink ``time_usec``); messages without one (heartbeats,
the start grant) get the latest simulation time seen from the same vessel.

A payload that cannot be decoded is kept, as base64 on ``<key>/_undecodable``, and counted;
it never stops the recorder and never makes the file invalid. Messages lost *before* the
recorder (a congested network, a publisher that dropped) cannot be recorded, but they are
counted: VesselState ``seq`` and the MAVLink header's sequence number are checked for gaps
on every vessel and link (``missed``).

A router that goes away and comes back: the session connects again by itself, and the
recovering subscriber (bridge.zenoh_bus) fetches what the vessels published meanwhile from
their caches. The outage is counted (``outages``, ``outage_s``), each one is listed with its
wall-clock bounds in the ``outages`` metadata record, and whatever could not be fetched is
``unrecovered``.
"""

from __future__ import annotations

import base64
import json
import math
import platform
import socket
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from bridge import diagnostics, jsonio, vessel_state
from bridge import mavlink_profile as mp
from bridge.process import StopFlag
from bridge.zenoh_bus import connected_to_router, fetch_caches, recovering_subscriber

from .mcap_file import RecordingWriter, Schema

QUEUE_LIMIT = 1 << 16  # samples Zenoh holds for the writer; when full, Zenoh applies back-pressure upstream
# How long the loop sleeps when Zenoh's queue is empty. Each wake-up costs CPU whether or not a
# sample came; at 2 ms, 500 wake-ups a second, a 16-vessel recording took 0.139-0.141 cores, at
# 20 ms 0.120-0.133 (docs/results.md). Zenoh's queue holds the samples meanwhile (16 vessels send
# about 800 a second, QUEUE_LIMIT is 65 536); a live view sees them up to 20 ms later.
IDLE_SLEEP_S = 0.02

STATE_SCHEMA = Schema.json("cbf_fleet.VesselState", vessel_state.JSON_SCHEMA)
DIAG_SCHEMA = Schema.json("cbf_fleet.AgentDiagnostics", diagnostics.JSON_SCHEMA)
RAW_SCHEMA = Schema(
    "mavlink.v2.frames",
    "mavlink-dialect",
    b"MAVLink 2 wire frames, one or more per message, common dialect (pymavlink 2.4.50)",
    "mavlink2",
)
SAMPLE_SCHEMA = Schema.json(
    "cbf_fleet.ZenohSample",
    {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "ZenohSample",
        "description": "A Zenoh sample the recorder has no decoder for (or could not decode): its key and bytes",
        "type": "object",
        "properties": {
            "key": {"type": "string"},
            "text": {"type": ["string", "null"], "description": "the payload as UTF-8, when it is"},
            "payload_b64": {"type": "string"},
            "error": {"type": ["string", "null"]},
        },
        "required": ["key", "payload_b64"],
    },
)
_MAVLINK_SCHEMAS: dict[str, Schema] = {}


def mavlink_schema(msg_type: str) -> Schema:
    schema = _MAVLINK_SCHEMAS.get(msg_type)
    if schema is None:
        schema = Schema.json(f"mavlink.common.{msg_type}", mp.message_json_schema(msg_type))
        _MAVLINK_SCHEMAS[msg_type] = schema
    return schema


@dataclass
class RecorderStats:
    received: int = 0  # samples taken from Zenoh
    dropped: int = 0  # samples the recorder itself discarded (none: Zenoh's queue pushes back instead)
    missed: int = 0  # messages lost before the recorder: gaps in VesselState / MAVLink seq of in-order streams
    written: int = 0  # MCAP messages written (a MAVLink sample gives two or more)
    undecodable: int = 0  # samples kept as raw bytes because their payload did not decode
    max_batch: int = 0  # most samples waiting at one time (how far behind the writer fell)
    flushes: int = 0
    # the link to the router (fleet up restarts a router that died): how often and how long it
    # was down, and what the publishers' caches could not give back afterwards
    outages: int = 0
    outage_s: float = 0.0
    unrecovered: int = 0  # samples Zenoh's recovery knows were published and could not fetch
    from_caches: int = 0  # samples fetched on start from what the vessels' caches held (a late recorder)
    foxglove_written: int = 0  # messages on the Foxglove channels (recordings.foxglove), within ``written``
    foxglove_errors: int = 0  # records the Foxglove messages could not be made from (the record is kept)
    cpu_s: float = 0.0  # CPU time of the recorder process while it recorded (user and system)


def run_metadata_base() -> dict[str, str]:
    """What every recording says about where it was made."""
    from importlib import metadata

    versions = {}
    for dist in ("cbf-fleet", "numpy", "osqp", "pymavlink", "eclipse-zenoh", "mcap", "rerun-sdk", "foxglove-sdk"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = "not installed"
    return {
        "host": socket.gethostname(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "versions": json.dumps(versions, sort_keys=True),
        "git_commit": _git_commit(),
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def _git_commit() -> str:
    import subprocess

    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
        return out + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


class SampleWriter:
    """Decodes one Zenoh sample by its key and writes it (pure of Zenoh: tests feed it bytes)."""

    def __init__(self, writer: RecordingWriter, fleet: str, on_record=None, foxglove=None, foxglove_live=None):
        self.writer = writer
        self.foxglove = foxglove  # recordings.foxglove.FoxgloveChannels: Foxglove's channels beside ours
        self.foxglove_live = foxglove_live  # recordings.foxglove.LiveServer: the same, served live
        self.prefix = f"fleet/{fleet}/"
        self.stats = RecorderStats()
        self.last_sim_ns: dict[int, int] = {}
        self.on_record = on_record  # live view: on_record(kind, vessel_id, record dict)
        self.live_error: str | None = None
        self.foxglove_error: str | None = None
        self._parsers: dict[str, object] = {}  # one MAVLink parser per link direction (they are costly to make)
        self._state_seq: dict[int, list[int]] = {}  # [last seq, messages in order] per stream (_sequence)
        self._link_seq: dict[tuple[str, int, int], list[int]] = {}

    def write(self, log_ns: int, key: str, payload: bytes) -> None:
        parts = key.split("/")
        vid = int(parts[3]) if len(parts) >= 5 and parts[2] == "vessel" and parts[3].isdigit() else None
        topic = "/".join(parts[4:]) if vid is not None else ""
        try:
            if topic == "state":
                self._state(log_ns, key, vid, payload)
            elif topic == "diag":
                self._diag(log_ns, key, vid, payload)
            elif topic in ("mavlink/to_hull", "mavlink/from_hull"):
                self._mavlink(log_ns, key, vid, payload)
            else:
                self._sample(log_ns, key, vid, payload, None)
        except _Undecodable as exc:
            self.stats.undecodable += 1
            self._sample(log_ns, key + "/_undecodable", vid, payload, str(exc))

    def _live(self, kind: str, vid: int | None, record: dict) -> None:
        """Hand a record to the live view; a failing view is switched off, the recording goes on."""
        if self.on_record is None:
            return
        try:
            self.on_record(kind, vid, record)
        except Exception as exc:  # the viewer is optional; the file is not
            self.on_record = None
            self.live_error = f"{type(exc).__name__}: {exc}"

    def _sim_ns(self, vid: int | None, t_s: float | None) -> int:
        if t_s is not None and math.isfinite(t_s) and 0.0 <= t_s < 1e9:
            ns = round(t_s * 1e9)
            if vid is not None:
                self.last_sim_ns[vid] = max(ns, self.last_sim_ns.get(vid, 0))
            return ns
        return self.last_sim_ns.get(vid, 0) if vid is not None else max(self.last_sim_ns.values(), default=0)

    def _put(self, topic: str, schema: Schema, log_ns: int, sim_ns: int, data: bytes) -> None:
        self.writer.write(topic, schema, log_ns, sim_ns, data)
        self.stats.written += 1

    def _state(self, log_ns, key, vid, payload) -> None:
        try:
            state = vessel_state.decode_state(payload)
        except vessel_state.StateDecodeError as exc:
            raise _Undecodable(str(exc)) from exc
        if state.id != vid:
            raise _Undecodable(f"a state of vessel {state.id} under vessel {vid}'s key")
        self._sequence(self._state_seq, vid, state.seq, None)
        record = state.to_json()
        sim_ns = self._sim_ns(vid, state.stamp_s)
        self._put(key, STATE_SCHEMA, log_ns, sim_ns, jsonio.dumps(record))
        self._live("state", vid, record)
        if self.foxglove is not None:
            self._derived(self.foxglove.on_state, vid, record, log_ns, sim_ns)

    def _diag(self, log_ns, key, vid, payload) -> None:
        try:
            record = jsonio.loads(payload)
        except (UnicodeDecodeError, ValueError, RecursionError) as exc:
            raise _Undecodable(f"not JSON: {type(exc).__name__}") from exc
        if not isinstance(record, dict) or not isinstance(record.get("t"), (int, float)):
            raise _Undecodable("diagnostics without a numeric 't'")
        data = payload
        if b"NaN" in payload or b"Infinity" in payload:  # Python's json writes these; JSON has no such tokens
            data = mp.strict_json_bytes(record)  # NaN and the infinities as null
        sim_ns = self._sim_ns(vid, float(record["t"]))
        self._put(key, DIAG_SCHEMA, log_ns, sim_ns, data)
        self._live("diag", vid, record)
        if self.foxglove is not None:
            self._derived(self.foxglove.on_diag, vid, record, log_ns, sim_ns)

    def _derived(self, derive, vid: int, record: dict, log_ns: int, sim_ns: int) -> None:
        """Foxglove's messages of one record, into the file and to the live server; a record they
        cannot be made from is counted (``foxglove_errors``) and the recording goes on."""
        try:
            messages = derive(vid, record, log_ns)
        except Exception as exc:  # a derived view; the record itself is already written
            self.stats.foxglove_errors += 1
            self.foxglove_error = f"{type(exc).__name__}: {exc}"
            return
        for m in messages:
            self._put(m.topic, m.schema, log_ns, sim_ns, m.data)
            self.stats.foxglove_written += 1
            if self.foxglove_live is not None:
                try:
                    self.foxglove_live.send(m, log_ns)
                except Exception as exc:  # the live view is optional; the file is not
                    self.foxglove_live = None
                    self.live_error = f"foxglove: {type(exc).__name__}: {exc}"

    def _mavlink(self, log_ns, key, vid, payload) -> None:
        parser = self._parsers.get(key)
        if parser is None:
            parser = self._parsers[key] = mp.frame_parser()
        messages = mp.parse_frames(payload, parser)
        t_s = None
        for msg in messages:
            usec = getattr(msg, "time_usec", None)
            if isinstance(usec, int) and usec > 0:
                t_s = usec * 1e-6
        sim_ns = self._sim_ns(vid, t_s)
        self._put(key, RAW_SCHEMA, log_ns, sim_ns, payload)
        if not messages:
            self.stats.undecodable += 1  # kept as the raw frame above; nothing to decode
            return
        for msg in messages:
            header = msg.get_header()
            self._sequence(self._link_seq, (key, header.srcSystem, header.srcComponent), header.seq, 256)
            name = msg.get_type()
            try:
                schema = mavlink_schema(name)
            except KeyError:
                continue
            self._put(f"{key}/{name}", schema, log_ns, sim_ns, mp.message_to_json_bytes(msg))

    def _sequence(self, streams: dict, stream, seq: int, modulo: int | None) -> None:
        """Count the messages a stream's sequence numbers say were lost before the recorder.

        A gap counts only on a stream that has run in order for IN_ORDER messages and only if it
        is at most MAX_GAP (VesselState) or MAX_LINK_GAP (MAVLink, seq modulo 256): anything else
        under the same key (a replay, a second sender, garbage that parses) is not a loss. A
        VesselState stream takes up again at seq 0 (a restarted agent); a MAVLink stream at any
        leap (a restarted process), while a VesselState leap leaves the stream where it was.
        """
        held = streams.get(stream)
        if held is None:
            streams[stream] = [seq, 0]
            return
        last, run = held
        step = seq - last if modulo is None else (seq - last) % modulo
        limit = MAX_GAP if modulo is None else MAX_LINK_GAP
        if 1 <= step <= limit:
            if run >= IN_ORDER:
                self.stats.missed += step - 1
            held[0], held[1] = seq, (run + 1 if step == 1 or run >= IN_ORDER else 0)
        elif modulo is not None or seq == 0:
            held[0], held[1] = seq, 0

    def _sample(self, log_ns, key, vid, payload, error) -> None:
        try:
            text = payload.decode("utf-8")
        except UnicodeDecodeError:
            text = None
        record = {"key": key, "text": text, "payload_b64": base64.b64encode(payload).decode(), "error": error}
        self._put(key, SAMPLE_SCHEMA, log_ns, self._sim_ns(vid, None), json.dumps(record).encode())


IN_ORDER = 3  # messages in order on a stream before a gap in it counts as lost messages
MAX_GAP = 1000  # VesselState: a larger leap is not a gap (a replay, a forgery)
MAX_LINK_GAP = 64  # MAVLink (seq modulo 256)


class _Undecodable(ValueError):
    pass


class RouterLink:
    """Whether a client session's router is there, looked at every ``every_s``; outages listed."""

    def __init__(self, session, every_s: float = 0.25) -> None:
        self.session = session
        self.every_s = every_s
        self.next_look = 0.0
        self.down_since: tuple[float, float] | None = None  # (monotonic, unix) when it was found gone
        self.outages: list[dict] = []
        self.seen = False  # a peer-mode session never has a router: only a router once seen can go away

    def check(self, now: float, stats: RecorderStats, final: bool = False) -> None:
        if now < self.next_look and not final:
            return
        self.next_look = now + self.every_s
        up = connected_to_router(self.session)
        self.seen = self.seen or up
        if not self.seen:
            return
        if not up and self.down_since is None and not final:
            self.down_since = (now, time.time())
            stats.outages += 1
        elif self.down_since is not None and (up or final):
            began, began_unix = self.down_since
            self.down_since = None
            stats.outage_s += now - began
            ended = "reconnected" if up else "recorder stopped"
            self.outages.append(
                {
                    "from_unix": round(began_unix, 3),
                    "to_unix": round(time.time(), 3),
                    "s": round(now - began, 3),
                    "ended": ended,
                }
            )


def record(
    zenoh_config,
    fleet: str,
    path: str | Path,
    *,
    stop: StopFlag,
    metadata: dict[str, dict[str, str]] | None = None,
    attachments: dict[str, bytes] | None = None,
    ready_file: Path | None = None,
    duration_s: float | None = None,
    orphaned=lambda: False,
    on_record=None,
    progress=None,
    flush_interval_s: float = 0.5,
    drain_s: float = 0.3,
    foxglove: bool = True,
    foxglove_live=None,
) -> RecorderStats:
    """Record until ``stop`` is set (or ``duration_s`` of wall time); the file is finalised on every way out.

    On the way out the recorder keeps writing until no sample has arrived for ``drain_s`` (at
    most 2 s), so the last messages of a run that just ended are not cut off.

    ``foxglove``: write Foxglove's channels beside the project's (recordings.foxglove);
    ``foxglove_live``: a ``recordings.foxglove.LiveServer`` that gets the same messages (they are
    written to the file as well).
    """
    import zenoh

    cpu_started = time.process_time()
    writer = RecordingWriter(path, flush_interval_s=flush_interval_s)
    for name, data in (metadata or {}).items():
        writer.metadata(name, data)
    for name, data in (attachments or {}).items():
        writer.attachment(name, data)
    writer.flush()  # the metadata is on disk before the first message
    channels = None
    if foxglove or foxglove_live is not None:  # what is served live is on record too
        from .foxglove import FoxgloveChannels, origin_from_metadata
        from .replay import from_metadata, period_from_metadata

        rec = from_metadata(metadata or {}, Path(path))
        origin, period = origin_from_metadata(rec.run), period_from_metadata(rec.run)
        channels = FoxgloveChannels(rec.geometry, rec.d_min_m, origin, period)
        for topic, schema in channels.topics() if foxglove_live is not None else ():
            foxglove_live.declare(topic, schema)
    sink = SampleWriter(writer, fleet, on_record, foxglove=channels, foxglove_live=foxglove_live)
    stats = sink.stats
    started = time.monotonic()
    last_report = started
    link = None
    try:
        with zenoh.open(zenoh_config) as session:
            # A Python callback would need the GIL for every sample, and while the writer holds it the
            # Zenoh thread waits (up to the interpreter's 5 ms switch interval per sample). Zenoh's own
            # FIFO is filled without Python; the loop below takes samples in batches.
            sub = recovering_subscriber(session, f"fleet/{fleet}/**", zenoh.handlers.FifoChannel(QUEUE_LIMIT))
            link = RouterLink(session)

            def take(limit: int = 4096) -> int:
                now_ns = time.time_ns()
                n = 0
                while n < limit and (sample := sub.try_recv()) is not None:
                    n += 1
                    sink.write(now_ns, str(sample.key_expr), sample.payload.to_bytes())
                stats.received += n
                stats.max_batch = max(stats.max_batch, n)
                return n

            # a recorder that starts while the fleet runs (started again after it died, or by
            # hand): first what the vessels' caches still hold (nothing at a fleet's start)
            for sample in fetch_caches(session, f"fleet/{fleet}/**"):
                sink.write(time.time_ns(), str(sample.key_expr), sample.payload.to_bytes())
                stats.received += 1
                stats.from_caches += 1
            if ready_file is not None:
                Path(ready_file).write_text("ready\n")
            try:
                quiet_since = stop_began = None
                while True:
                    now = time.monotonic()
                    if stop_began is None and (
                        stop.is_set() or orphaned() or (duration_s is not None and now - started > duration_s)
                    ):
                        stop_began = now
                    if take():
                        quiet_since = None
                    elif stop_began is not None:
                        quiet_since = quiet_since or now
                        if now - quiet_since >= drain_s or now - stop_began > 2.0:
                            break
                        time.sleep(0.005)
                    else:
                        time.sleep(IDLE_SLEEP_S)
                    if writer.maybe_flush():
                        stats.flushes += 1
                    now = time.monotonic()
                    link.check(now, stats)
                    if progress is not None and now - last_report >= 5.0:
                        last_report = now
                        progress(stats, now - started)
                while take():  # anything still queued
                    pass
                stats.unrecovered = sub.missed()
            finally:
                link.check(time.monotonic(), stats, final=True)
                sub.undeclare()
    finally:
        stats.cpu_s = round(time.process_time() - cpu_started, 3)
        if link is not None and link.outages:
            writer.metadata("outages", {str(i): json.dumps(o) for i, o in enumerate(link.outages)})
        writer.metadata(
            "recorder",
            {
                **{k: str(v) for k, v in asdict(stats).items()},
                "live_view_error": str(sink.live_error),
                "foxglove_error": str(sink.foxglove_error),
            },
        )
        writer.metadata("channel_counts", {k: str(v) for k, v in writer.counts.items()})
        writer.close()
    return stats
