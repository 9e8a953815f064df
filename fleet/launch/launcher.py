"""``fleet up``: a scenario as a fleet of real processes.

    fleet up  --spawns-->  fleet router (Zenoh)          tcp/127.0.0.1:<router port>
              --spawns-->  hull-sitl i    udpin:127.0.0.1:<port i>      (one per vessel)
              --spawns-->  vehicle-agent i  --MAVLink--> hull i, --Zenoh client--> router
              --observes-> fleet/<fleet>/vessel/*/diag   (what each agent saw and decided)

Children are started with ``subprocess`` (fork + exec), before this process opens its own
Zenoh session: zenoh-python is not fork-safe. Every child is stopped on the way out,
whatever the way out is (end of run, Ctrl-C, SIGTERM, a child that died): SIGTERM, then
SIGKILL after a grace period. The run's result is assembled from the agents' diagnostics
into the same structure the in-process simulator produces, judged by the same metrics and
written in the same formats.
"""

from __future__ import annotations

import random
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from bridge import diagnostics
from bridge.clock import Clock, step_of
from bridge.process import RateLimitedLog
from bridge.signing import write_key_file
from bridge.zenoh_auth import read_credentials, write_fleet_credentials
from bridge.zenoh_bus import all_states_key, client_config, clock_key, recovering_subscriber, vessel_id_from_key
from fleet.launch import argv
from fleet.launch.faults import FaultSchedule
from fleet.options import ResolvedRun, RunOptions, resolve
from fleet.scenario import Scenario
from fleet.sim import STATUS_CODES, Series, SimResult
from plant.config import plant_config_toml
from vehicle_agent.agent_config import agent_config_toml
from vehicle_agent.core.allocation import AllocationStatus

GRACE_S = 3.0
START_LEAD_S = 0.5  # how far ahead of the grant the fleet-wide start instant lies (realtime)
# lockstep: no clock to agree on (every step waits for its messages), so the fleet starts at the
# grant; an agent that hears it late starts at once, as with a lead it missed
LOCKSTEP_LEAD_S = 0.0
# a realtime run kept up with its clock: at most this fraction of late ticks, and the peers' states
# at most this many control periods old on arrival (the median); FleetRun.timing
KEPT_UP_LATE_FRACTION = 0.01
KEPT_UP_P50_PERIODS = 1.0


class ChildDied(RuntimeError):
    pass


# the ports free_port gave out lately: a child started on one may not have bound it yet, and the
# next call's test bind would find it free (it happened: two hulls of one fleet on one UDP port,
# both bound with SO_REUSEADDR, and one agent's commands reached the other's hull)
_HANDED_OUT: deque[int] = deque(maxlen=4096)


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port nobody holds now, and not one this process gave out lately. A port the kernel hands
    out itself (port 0) can be handed out again to any process's unbound socket before our child
    binds it (it happened: an agent's MAVLink socket took a hull's port), so pick from below the
    ephemeral range where the kernel never does."""
    low = _ephemeral_low()
    rng = random.SystemRandom()
    for _ in range(200):
        port = rng.randrange(max(1024, low - 12000), low)
        if port in _HANDED_OUT:
            continue
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            _HANDED_OUT.append(port)
            return port
    with socket.socket(socket.AF_INET, kind) as s:  # a crowded machine: let the kernel choose
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ephemeral_low() -> int:
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768  # Linux's default; elsewhere the ports below it are as good a guess


def wait_for_tcp(port: int, deadline: float) -> None:
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise TimeoutError(f"nothing listening on 127.0.0.1:{port}")


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log_path: Path
    expected_exit: bool = False  # agents end by themselves; hulls and the router are stopped
    argv: list[str] = field(default_factory=list)
    killed: bool = False  # by a fault: its death is not a failure


@dataclass
class FleetRun:
    """What ``run_fleet`` returns: the result, and what went wrong on the way."""

    result: SimResult
    died: list[str]  # agents that died during the run (the run went on without them)
    deadline_misses: int  # realtime: commands that left more than a control period after their state
    carried_ticks: int  # vessel-steps with no diagnostics, filled with the last known ones
    filled_from_hulls: int = 0  # of those, steps whose state came from the hull's own trajectory log
    lockstep_timeouts: int = 0  # lockstep: steps an agent went on without some peer's state (not deterministic)
    final: dict = field(default_factory=dict)  # each agent's last diagnostics record (counters, latencies)
    recording: Path | None = None  # the run's MCAP file (None: not recorded)
    recorder_exit: int | None = None  # the recorder's exit code (0: file finalised)
    rejected_diagnostics: int = 0  # samples on a diagnostics key that were not an expected vessel's record
    recordings: list[Path] = field(default_factory=list)  # every file: more than one if the recorder restarted
    faults: list[dict] = field(default_factory=list)  # what the fault schedule did (fleet.launch.faults)
    diagnostics_unrecovered: int = 0  # diagnostics records Zenoh's recovery knows were lost on the way to fleet up
    ticks_on_record: int = 0  # diagnostics records fleet up holds (one per agent and control period)

    def timing(self, clock: Clock) -> dict | None:
        """Realtime: whether the host kept up with the fleet (None in lockstep, which has no
        deadlines). Late ticks are commands that left more than a period after their state came;
        the peer latency is a peer's state's age in wall time when it reached an agent, the median
        of the agents' medians and the largest of their 99th percentiles. More than
        KEPT_UP_LATE_FRACTION late, or a median above KEPT_UP_P50_PERIODS control periods (of wall
        time: at realtime:8 a period is 12.5 ms), and the vessels acted on states the host had
        made old: the run is not what the fleet does in real time (docs/results.md: 32 vessels
        on two cores came within 0.91 d_min that way, their states seconds old). The tail is
        reported and not judged: a 99th percentile of a few periods comes with any busy host."""
        if clock.lockstep:
            return None
        period_ms = 1e3 * clock.period_wall(self.result.scenario.control_period_s)
        lat = [r["peer_latency_ms"] for r in self.final.values() if "peer_latency_ms" in r]
        p50 = statistics.median(v["p50"] for v in lat) if lat else None
        p99 = max(v["p99"] for v in lat) if lat else None
        late = self.deadline_misses / self.ticks_on_record if self.ticks_on_record else 0.0
        kept_up = late <= KEPT_UP_LATE_FRACTION and (p50 is None or p50 <= KEPT_UP_P50_PERIODS * period_ms)
        return {
            "late_tick_percent": round(100.0 * late, 3),
            "peer_latency_p50_ms": None if p50 is None else round(p50, 2),
            "peer_latency_p99_ms": None if p99 is None else round(p99, 2),
            "kept_up": kept_up,
        }


@dataclass
class Fleet:
    """The running processes; stopping it is idempotent."""

    children: list[Child] = field(default_factory=list)
    recorder_exit: int | None = None  # set by stop(): 0 means the recording was finalised

    def __enter__(self) -> Fleet:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def spawn(
        self, name: str, argv: list[str], log_dir: Path, expected_exit: bool = False, append: bool = False
    ) -> Child:
        log_path = log_dir / f"{name}.log"
        handle = log_path.open("a" if append else "w")  # a process started again goes on in the same log
        proc = subprocess.Popen(
            argv, stdout=handle, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True
        )
        handle.close()
        child = Child(name, proc, log_path, expected_exit, list(argv))
        self.children.append(child)
        return child

    def get(self, name: str) -> Child | None:
        """The newest child of that name."""
        return next((c for c in reversed(self.children) if c.name == name), None)

    def kill(self, child: Child) -> None:
        """SIGKILL, on purpose (a fault): the death is not reported as a failure."""
        child.killed = True
        child.proc.kill()
        child.proc.wait()

    def respawn(self, name: str, argv: list[str] | None = None) -> Child:
        """Start a child of that name again (its old command line unless ``argv``), in place of the old one."""
        old = self.get(name)
        if old is None:
            raise KeyError(name)
        old.killed = True  # dead (or killed) and replaced: not a failure any more
        if old.proc.poll() is None:
            self.kill(old)
        with old.log_path.open("a") as handle:
            handle.write(f"--- fleet up: {name} started again ---\n")
        self.children.remove(old)
        return self.spawn(name, argv or old.argv, old.log_path.parent, old.expected_exit, append=True)

    def dead(self) -> list[tuple[Child, str]]:
        """Children that exited when they should not have, with a one-line reason."""
        out = []
        for child in self.children:
            if child.killed:
                continue
            code = child.proc.poll()
            if code is not None and (code != 0 or not child.expected_exit):
                tail = child.log_path.read_text(errors="replace").strip().splitlines()[-2:]
                out.append(
                    (child, f"{child.name} exited with code {code}" + (f" ({' | '.join(tail)})" if tail else ""))
                )
        return out

    def stop(self, recorder_timeout_s: float = 60.0) -> int | None:
        """Stop everything; returns the recorder's exit code (None: there was none).

        Order matters for the recording: first the vessels (hulls and agents), so that nothing
        new is published; then the recorder, which drains what is in flight and finalises its
        file while the router is still up; then the router.
        """
        vessels = [c for c in self.children if c.name not in ("recorder", "router")]
        recorder = [c for c in self.children if c.name == "recorder"]
        router = [c for c in self.children if c.name == "router"]
        self._terminate(vessels, GRACE_S)
        code = None
        if recorder:
            self._terminate(recorder, recorder_timeout_s)
            code = recorder[0].proc.returncode
        self._terminate(router, GRACE_S)
        self.recorder_exit = code
        return code

    @staticmethod
    def _terminate(children: list[Child], grace_s: float) -> None:
        """SIGTERM, then SIGKILL whatever is still there after ``grace_s``."""
        for child in children:
            if child.proc.poll() is None:
                child.proc.send_signal(signal.SIGTERM)
                child.proc.send_signal(signal.SIGCONT)  # a process stopped by a freeze fault gets it too
        deadline = time.monotonic() + grace_s
        for child in children:
            try:
                child.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                child.proc.kill()
                child.proc.wait()


def _warm_kernels(run: ResolvedRun) -> None:
    """Load the controllers' compiled kernels once here, before any agent starts. On a machine's
    first run this compiles them (about 12 s) and fills numba's cache, which every agent then
    loads from in 0.4 s; without it, four agents compiling at once on two cores took twice as
    long, and nothing said why the start was slow. The braking envelope's thrust LPs are solved here
    too, once per machine (vehicle_agent.thrust_cache), and read back by every agent."""
    from fleet.scenario import goal_pose
    from vehicle_agent.core.controller import VesselController
    from vehicle_agent.thrust_cache import recall_worst_direction_thrust

    entry = next((e for e in run.scenario.vessels if e.controlled), None)
    if entry is None:
        return
    start = time.monotonic()
    config = run.controller_config(entry.id)
    recall_worst_direction_thrust(config.model)  # solved here once per machine, then read by every agent
    VesselController(config, goal_pose(entry), max_neighbours=2).warm_up()
    took = time.monotonic() - start
    if took > 2.0:
        print(
            f"fleet up: compiled the controllers' kernels in {took:.0f} s (once per machine: numba caches them)",
            file=sys.stderr,
            flush=True,
        )


def run_fleet(
    scenario: Scenario,
    options: RunOptions,
    clock: Clock,
    out_dir: Path,
    *,
    fleet: str = "up",
    progress=None,
    status_line=None,
    on_start=None,
    record: bool = True,
    recorder: argv.RecorderOptions | None = None,
    spread_phases: bool = True,
) -> FleetRun:
    """Start the processes, run the scenario to its end, stop everything, return the result.

    ``on_start(fleet)`` is called once every process is up (tests use it to inject faults).
    With ``record`` a recorder writes every message to ``out_dir/run.mcap`` (docs/recordings.md);
    ``recorder`` (fleet.launch.argv.RecorderOptions) says what it writes besides the project's
    channels and what it serves live. ``spread_phases`` (realtime only): each hull gets its own
    tick phase (:func:`tick_phases`); False: every hull ticks at the same instants.
    """
    import zenoh

    run = resolve(scenario, options)
    scenario = run.scenario
    kills = tuple(f for f in scenario.faults if f.kind in ("kill", "freeze"))
    check_faults(scenario, clock)
    out_dir.mkdir(parents=True, exist_ok=True)
    logs = out_dir / "logs"
    logs.mkdir(exist_ok=True)
    impairment = run.impairment
    py = sys.executable
    router_port = free_port()
    router = f"tcp/127.0.0.1:{router_port}"
    # Zenoh users and access control for this run: vessel i publishes only as itself (bridge.zenoh_auth)
    credentials = write_fleet_credentials(out_dir / "zenoh", fleet, scenario.ids)
    stopping = [False]
    rejected_diagnostics = [0]
    records: dict[int, dict[int, dict]] = {v.id: {} for v in scenario.vessels}
    shared: dict = {"start_at": None, "unrecovered": 0}  # set by _observe: the fleet-wide start instant
    phases = tick_phases(scenario.ids, scenario.control_period_s, spread_phases and not clock.lockstep)
    recordings: list[Path] = []

    def on_signal(signum, frame):
        stopping[0] = True

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        with Fleet() as procs:  # every child is stopped on every way out of this block
            # every child's command line names this run's directory (a copy of the scenario, a pid file),
            # so what belongs to a run can always be found, and tests can prove nothing is left behind
            scenario_copy = out_dir / "scenario.toml"
            scenario_copy.write_bytes(Path(scenario.source).read_bytes())
            if scenario.faults:  # the scenario's and --faults' together: what this run carried out
                (out_dir / "faults.toml").write_text(faults_toml(scenario.faults))
            procs.spawn("router", argv.router_argv(py, router, out_dir / "router.pid", credentials.router), logs)
            keys = out_dir / "keys"  # one MAVLink signing key per vessel, for this run only
            if keys.exists():
                shutil.rmtree(keys)
            keys.mkdir(mode=0o700)
            # the hulls first, while the router and then the recorder start: a hull speaks MAVLink
            # to its agent only, so it imports and binds its port on the core the launcher leaves
            # idle while it waits for those two (and then waits for its agent's first frame, as ever)
            ports, key_files = {}, {}
            for entry in scenario.vessels:
                port = ports[entry.id] = free_port(socket.SOCK_DGRAM)
                hull_path = out_dir / f"hull-{entry.id}.toml"
                hull_path.write_text(plant_config_toml(_plant_config(run, entry.id, phases)))
                key_file = key_files[entry.id] = write_key_file(keys / f"vessel-{entry.id}.key")
                procs.spawn(
                    f"hull-{entry.id}",
                    argv.hull_argv(
                        py,
                        config=hull_path,
                        port=port,
                        clock=clock,
                        key_file=key_file,
                        impairment=impairment,
                        trajectory=_trajectory_path(out_dir, entry.id),
                    ),
                    logs,
                )
            wait_for_tcp(router_port, time.monotonic() + 15.0)
            recording = out_dir / "run.mcap" if record else None
            recorder_args = (py, scenario, options, clock, fleet, router, out_dir, logs, recorder)
            if recording is not None:  # the kernels warm here while the recorder starts
                _spawn_recorder(procs, *recorder_args, credentials, recording, before_ready=lambda: _warm_kernels(run))
                recordings.append(recording)
            else:
                _warm_kernels(run)
            for entry in scenario.vessels:  # the agents once the recorder listens: it misses nothing they send
                port, key_file = ports[entry.id], key_files[entry.id]
                cfg = run.agent_config(entry.id, fleet)
                cfg_path = out_dir / f"agent-{entry.id}.toml"
                cfg_path.write_text(agent_config_toml(cfg))
                agent = argv.agent_argv(
                    py,
                    config=cfg_path,
                    port=port,
                    clock=clock,
                    router=router,
                    credentials_file=credentials.for_vessel(entry.id),
                    key_file=key_file,
                    impairment=impairment,
                )
                procs.spawn(f"agent-{entry.id}", agent, logs, expected_exit=True)
            if on_start is not None:
                on_start(procs)

            def restart(name: str) -> None:
                """Start a killed (or dead) child again (fleet.launch.faults says how each comes back)."""
                if name == "recorder":
                    path = out_dir / f"run-{len(recordings) + 1}.mcap"
                    _spawn_recorder(procs, *recorder_args, credentials, path, respawn=True)
                    recordings.append(path)
                elif name.startswith("hull-"):
                    vid = int(name.split("-")[1])
                    again = _resumed_hull_argv(procs.get(name).argv, run, vid, records, shared, out_dir, phases)
                    procs.respawn(name, again)
                else:
                    procs.respawn(name)

            schedule = FaultSchedule(kills, restart)
            died = _observe(
                zenoh,
                client_config([router], read_credentials(credentials.users["launcher"])),
                fleet,
                scenario,
                procs,
                stopping,
                progress,
                status_line,
                rejected_diagnostics,
                records,
                shared,
                schedule,
                lead_s=LOCKSTEP_LEAD_S if clock.lockstep else START_LEAD_S,
            )
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    recorder_exit = procs.recorder_exit
    result, carried, filled = _assemble(run, records, out_dir, phases)
    misses = sum(bool(r.get("late")) for per_vessel in records.values() for r in per_vessel.values())
    timeouts = sum(
        r.get("lockstep_timeouts", 0) for per_vessel in records.values() for r in per_vessel.values() if r.get("done")
    )
    final = {vid: r for vid, per_vessel in records.items() for r in per_vessel.values() if r.get("done")}
    return FleetRun(
        result=result,
        died=died,
        deadline_misses=misses,
        carried_ticks=carried,
        filled_from_hulls=filled,
        lockstep_timeouts=timeouts,
        final=final,
        recording=recording,
        recorder_exit=recorder_exit,
        rejected_diagnostics=rejected_diagnostics[0],
        recordings=recordings,
        faults=[e.summary() for e in schedule.events],
        diagnostics_unrecovered=shared["unrecovered"],
        ticks_on_record=sum(len(per_vessel) for per_vessel in records.values()),
    )


def faults_toml(faults) -> str:
    import tomli_w

    rows = [{k: v for k, v in asdict(f).items() if v is not None} for f in faults]
    return tomli_w.dumps({"description": "the faults of this run", "faults": rows})


def check_faults(scenario: Scenario, clock: Clock) -> None:
    """The faults fleet up can carry out, or a ConfigError that says why not."""
    from bridge.config import ConfigError

    kinds = {f.kind for f in scenario.faults}
    if any(f.kind == "silence" and f.behaviour == "constant_velocity" for f in scenario.faults):
        raise ConfigError(
            f"{scenario.name}: a constant_velocity silence makes the hull coast with no control, which only "
            "'fleet sim' can; fleet up runs silence faults that follow or brake (the agent goes quiet)"
        )
    for kind in ("kill", "freeze"):
        if kind in kinds and clock.lockstep:
            raise ConfigError(
                f"{scenario.name}: {kind} faults need a realtime clock (--clock realtime:4): a lockstep fleet waits "
                f"for the {'killed' if kind == 'kill' else 'stopped'} process at every step, and its result would "
                "no longer be the deterministic one"
            )


def _resumed_hull_argv(
    argv_old: list[str], run: ResolvedRun, vid: int, records, shared, out_dir: Path, phases: dict[int, float]
) -> list[str]:
    """A hull SITL's command line to start it again where its agent last saw it (plant.config.Resume)."""
    from dataclasses import replace as with_fields

    from plant.config import Resume

    known = records[vid]
    if not known or shared["start_at"] is None:
        raise ChildDied(f"hull-{vid} was killed before its vessel reported a state: nothing to resume from")
    last = known[max(known)]
    resume = Resume(
        float(last["t"]),
        tuple(float(v) for v in last["x"]),
        float(shared["start_at"]),
        tuple(float(v) for v in last["u"]),
    )
    path = out_dir / f"hull-{vid}-resume.toml"
    path.write_text(plant_config_toml(with_fields(_plant_config(run, vid, phases), resume=resume)))
    argv_new = list(argv_old)
    argv_new[argv_new.index("--config") + 1] = str(path)
    return argv_new


def _spawn_recorder(
    procs,
    py,
    scenario,
    options,
    clock,
    fleet,
    router,
    out_dir,
    logs,
    recorder_options,
    credentials,
    path: Path,
    respawn: bool = False,
    before_ready=None,
) -> None:
    """The recorder subscribes before any vessel exists, so it sees every message of the run
    (this waits until it says it is ready, after calling ``before_ready``); a recorder started
    again writes ``path`` anew."""
    from fleet.launch.recording import recording_metadata, write_metadata_file

    meta_path = out_dir / "recording-metadata.json"
    write_metadata_file(meta_path, recording_metadata(scenario, options, clock, fleet))
    ready = out_dir / "recorder.ready"
    ready.unlink(missing_ok=True)
    command = argv.recorder_argv(
        py,
        fleet=fleet,
        router=router,
        out=path,
        metadata_file=meta_path,
        attach=out_dir / "scenario.toml",
        ready_file=ready,
        credentials_file=credentials.users["recorder"],
        options=recorder_options,
    )
    if respawn:
        procs.respawn("recorder", command)
        return
    child = procs.spawn("recorder", command, logs)
    if before_ready is not None:
        before_ready()  # the launcher's own start-up work, while the recorder imports and subscribes
    deadline = time.monotonic() + 30.0
    while not ready.exists():
        if child.proc.poll() is not None or time.monotonic() > deadline:
            tail = child.log_path.read_text(errors="replace").strip().splitlines()[-3:]
            raise ChildDied(f"the recorder did not start ({' | '.join(tail)})")
        time.sleep(0.02)


DIAG_END_SLACK_S = 60.0
FINAL_RECORD_WAIT_S = 5.0
RECORDS_PER_PASS = 256  # diagnostics records read per pass of fleet up's loop, at most
# how often fleet up asks its children whether they are alive: on every pass of its loop (2-3 ms
# apart) it polled each child twice, some 0.8 s of CPU over a 400 s lockstep crossing; every
# 20 ms, 65 children took 3 250 polls a second
LIVENESS_EVERY_S = 0.1
# How long the loop sleeps when no diagnostics record is queued (Zenoh's FIFO holds them
# meanwhile; a 32-vessel fleet sends 320 a second). At 2 ms, 500 passes a second, fleet up took
# 0.07 cores of a 32-vessel run's saturated host (docs/results.md); nothing it does is in a
# vessel's loop, and 20 ms is also what its status line and fault schedule can wait.
IDLE_WAIT_S = 0.02


def _finished_silently(
    procs: Fleet, done: set[int], exited_at: dict[int, float], now: float, backlog: bool = False
) -> list[int]:
    """Agents that exited normally and whose final record has not come (lost on the way, or
    refused) FINAL_RECORD_WAIT_S after they exited: without this, fleet up would wait for it for
    ever. ``backlog``: diagnostics are still queued for fleet up to read; the wait runs only while
    there are none (on a slow host the final records can be that far behind the exits)."""
    out = []
    for child in procs.children:
        if not child.name.startswith("agent-") or child.proc.poll() != 0:
            continue
        vid = int(child.name.split("-")[1])
        if vid in done:
            continue
        if backlog:
            exited_at[vid] = now
        elif now - exited_at.setdefault(vid, now) > FINAL_RECORD_WAIT_S:
            out.append(vid)
    return out


def _observe(
    zenoh,
    config,
    fleet: str,
    scenario: Scenario,
    procs: Fleet,
    stopping,
    progress,
    status_line,
    rejected,
    records: dict[int, dict[int, dict]],
    shared: dict,
    schedule: FaultSchedule,
    lead_s: float = START_LEAD_S,
):
    """Collect every agent's diagnostics into ``records`` until all are done (or something goes
    wrong), carrying out the fault schedule on the way; ``rejected[0]`` counts samples that were
    not an expected vessel's diagnostics; returns the agents that died."""
    inputs = scenario.spec().model.n_inputs
    steps = round(scenario.duration_s / scenario.control_period_s)
    # a realtime agent may act on a state past the end (skipped states); more than a minute past
    # it is a stamp from the future
    end_s = scenario.duration_s + DIAG_END_SLACK_S
    done: set[int] = set()
    newest = {vid: max(r, default=-1) for vid, r in records.items()}  # each vessel's newest step on record
    died: list[str] = []
    exited_at: dict[int, float] = {}
    backlog = False  # the last read found a diagnostics record: more may be queued
    last_progress = -1
    next_liveness = 0.0
    refused = RateLimitedLog("fleet.launch", "fleet up")
    with zenoh.open(config) as session:
        # recovering: diagnostics published while the router was away come back from the agents' caches
        sub = recovering_subscriber(session, f"fleet/{fleet}/vessel/*/diag", zenoh.handlers.FifoChannel(1 << 16))
        states = session.declare_subscriber(all_states_key(fleet), zenoh.handlers.RingChannel(1024))
        clock_pub = session.declare_publisher(clock_key(fleet))
        ready: set[int] = set()
        start_at = 0.0
        try:
            while len(done) < len(records):
                if stopping[0]:
                    raise KeyboardInterrupt
                slowest = min(newest.values())
                for line in schedule.poll(procs, slowest * scenario.control_period_s if slowest >= 0 else None):
                    print(f"fleet up: {line}", file=sys.stderr, flush=True)
                while schedule.abandoned:
                    target = schedule.abandoned.pop(0)
                    reason = f"{target} was killed by a fault and not restarted"
                    died.append(reason)
                    if target == "router" or target.startswith("hull-"):
                        raise ChildDied(f"{reason}: the run cannot go on")
                    if target.startswith("agent-"):
                        done.add(int(target.split("-")[1]))  # the others go on without it
                now = time.monotonic()
                alive_checked = now >= next_liveness
                if alive_checked:
                    next_liveness = now + LIVENESS_EVERY_S
                for child, reason in procs.dead() if alive_checked else ():
                    if schedule.died(child):
                        print(f"fleet up: {reason}; started it again", file=sys.stderr, flush=True)
                        continue
                    if child.name == "recorder":  # the vessels are fine; the record of them is not
                        if reason not in died:
                            died.append(reason)
                        continue
                    if not child.name.startswith("agent-"):
                        raise ChildDied(reason)  # a hull or the router: the run cannot go on
                    if reason not in died:
                        died.append(reason)
                        done.add(int(child.name.split("-")[1]))  # the others go on without it
                for vid in _finished_silently(procs, done, exited_at, now, backlog) if alive_checked else ():
                    died.append(f"agent-{vid} exited, but its final record never reached fleet up")
                    done.add(vid)
                while states is not None and (st := states.try_recv()) is not None:
                    ready.add(vessel_id_from_key(st.key_expr))
                if states is not None and any(records.values()):
                    # the fleet has started: the states were only for that, and every state of
                    # every vessel routed here would cost the router and this process for nothing
                    states.undeclare()
                    states = None
                if ready >= set(records) and not any(records.values()):
                    # every vessel has published t_0: all start at one instant shortly ahead (system
                    # time, shared across hosts by NTP), so the hulls' clocks agree to about a millisecond
                    start_at = start_at or time.time() + lead_s
                    shared["start_at"] = start_at
                    clock_pub.put(f"start {start_at!r}".encode())
                # what is queued, up to a batch, before the checks above come round again: one
                # record per pass fell behind a 32-vessel fleet (320 records a second)
                taken = 0
                while taken < RECORDS_PER_PASS and (sample := sub.try_recv()) is not None:
                    taken += 1
                    vid = vessel_id_from_key(sample.key_expr)
                    record = diagnostics.decode(sample.payload.to_bytes(), inputs, end_s)
                    if vid not in records or record is None:
                        rejected[0] += 1  # not one of ours, or not diagnostics: counted, never fatal
                        why = "not an expected vessel" if vid not in records else "not a diagnostics record"
                        refused("diagnostics", f"a sample on {sample.key_expr}: {why}")
                        continue
                    step = step_of(record["t"], scenario.control_period_s)
                    records[vid][step] = record
                    newest[vid] = max(newest[vid], step)
                    if record.get("done"):
                        done.add(vid)
                backlog = taken > 0
                if not taken:
                    time.sleep(IDLE_WAIT_S)
                    continue
                slowest = min(newest.values())
                if progress is not None and slowest * 100 // max(steps, 1) != last_progress:
                    last_progress = slowest * 100 // max(steps, 1)
                    progress(min(1.0, slowest / max(steps, 1)))
                if status_line is not None:
                    status_line(records)
        finally:
            shared["unrecovered"] = sub.missed()
            sub.undeclare()
            if states is not None:
                states.undeclare()
            clock_pub.undeclare()
    return died


def tick_phases(ids: tuple[int, ...], period_s: float, spread: bool = True) -> dict[int, float]:
    """Each vessel's tick phase (plant.config.PlantConfig.phase_s), spread evenly over the
    control period in the scenario's order (whole microseconds, as the wire stamps time); all 0
    without ``spread``. With every hull ticking at one instant, all of a fleet's processes want
    the CPU at once and the last in the queue publishes late; spread, each vessel's hull and
    agent run in their own slot, and the fleet's work is spread over the whole period
    (docs/design.md "Tick phases")."""
    n = len(ids)
    return {vid: round(i * period_s / n, 6) if spread else 0.0 for i, vid in enumerate(ids)}


def _plant_config(run: ResolvedRun, vid: int, phases: dict[int, float]):
    from dataclasses import replace as with_fields

    return with_fields(run.plant_config(vid), phase_s=phases[vid])


def on_grid(x: np.ndarray, phase_s: float, period_s: float) -> np.ndarray:
    """One vessel's states sampled at t_k + phase_s, (T, 6), carried to the common instants t_k:
    linear between the samples on either side (yaw by its wrapped difference). The first stays:
    every hull holds its start state at rest until its first command."""
    if phase_s == 0.0:
        return x
    frac = phase_s / period_s
    out = x.copy()
    step = x[1:] - x[:-1]
    step[:, 2] = (step[:, 2] + np.pi) % (2.0 * np.pi) - np.pi
    out[1:] = x[1:] - frac * step
    out[1:, 2] = (out[1:, 2] + np.pi) % (2.0 * np.pi) - np.pi
    return out


def _trajectory_path(out_dir: Path, vid: int) -> Path:
    return out_dir / f"hull-{vid}.trajectory.csv"


def _assemble(run: ResolvedRun, records, out_dir: Path, phases: dict[int, float]) -> tuple[SimResult, int, int]:
    """The SimResult of the run, how many vessel-steps were carried forward, and how many of
    those took the hull's own state from its trajectory file. A vessel whose hull ticked with a
    phase has its states carried to the common instants (:func:`on_grid`), so that distances
    between vessels are taken at one instant.

    A vessel-step without diagnostics (a realtime agent that acted only on a newer state,
    or an agent that was away) repeats the vessel's last known record, except for its state and
    applied input, which the hull's own log (plant.sitl.TrajectoryLog) gives where it has them:
    the smallest distance then counts where the hull really was while nobody reported it.
    """
    from plant.sitl import read_trajectory

    scenario = run.scenario
    steps = round(scenario.duration_s / scenario.control_period_s)
    T, N, K = steps + 1, len(scenario.vessels), run.spec.model.n_inputs
    out = Series.empty(T, N, K)
    index = {vid: i for i, vid in enumerate(scenario.ids)}
    carried = filled = 0
    for i, entry in enumerate(scenario.vessels):
        known = records[entry.id]
        if not known:
            raise RuntimeError(f"no diagnostics at all from vessel {entry.id}")
        hull_log = None
        previous = known[min(known)]
        for k in range(T):
            rec = known.get(k)
            own = None
            if rec is None:
                rec = previous
                carried += 1
                if hull_log is None:
                    hull_log = read_trajectory(_trajectory_path(out_dir, entry.id), K, scenario.control_period_s)
                # a line stamped t_k holds x(t_k) and the input applied over the period before it
                own = hull_log.get(k)
                filled += own is not None
            previous = rec
            out.x[k, i] = rec["x"] if own is None else own[0]
            after = None if own is None else hull_log.get(k + 1)
            out.u[k, i] = rec["u"] if after is None else after[1]
            if "status" in rec:
                out.status[k, i] = STATUS_CODES[AllocationStatus(rec["status"])]
            if "tau_d" in rec:
                out.tau_d[k, i] = rec["tau_d"]
                out.barrier_active[k, i] = rec["active"]
                out.min_row_h[k, i] = np.inf if rec["min_h"] is None else rec["min_h"]
                out.max_slack[k, i] = rec["max_slack"]
                out.solver_time_s[k, i] = rec["solver_time_us"] * 1e-6
                out.iterations[k, i] = rec["iterations"]
                out.holding[k, i] = rec.get("holding", False)
                if rec.get("slack"):
                    js = [index[pid] for pid in rec["peers"]]
                    out.row_slack[k, i, js] = rec["slack"]
                    out.row_active[k, i, js] = rec["row_active"]
        out.x[:, i] = on_grid(out.x[:, i], phases.get(entry.id, 0.0), scenario.control_period_s)
    return (
        SimResult(
            scenario=scenario,
            spec=run.spec,
            algorithm=run.algorithm,
            cbf=run.cbf,
            deadlock_resolution=run.deadlock.enabled,
            barrier_rows=run.barrier_rows,
            delay_aware=run.delay_aware,
            impairment=run.impairment,
            ids=scenario.ids,
            controlled=np.array([e.controlled for e in scenario.vessels]),
            goals=run.goals(),
            t=np.arange(T) * scenario.control_period_s,
            **out.arrays(),
        ),
        carried,
        filled,
    )
