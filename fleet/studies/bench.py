"""``fleet bench``: speed of the allocation QP and of the in-process simulator.

allocation  For each vessel with 3 and 15 neighbours, a stream of QP instances (a vessel
            moving among neighbours at barrier-relevant distances, random demands) goes
            through our allocator, timed per call (build + solve), and through the same
            problem (24) with constraints (22b)-(22d) written in CVXPY and solved by OSQP
            with the same tolerances. Prints p50/p99 of both, their ratio, and the largest
            relative objective difference over the instances both solved with every
            barrier row met (there the exact-penalty slack is zero and the problems agree).
            Then the braking rows on the same instances, timed beside the paper's rows
            in alternating passes of the same run (target: p50 within 1.5x, median ratio
            of 3 pairs of passes).
sim         Real-time factor of each crossing scenario (median of 3 runs), then wall time per
            simulated vessel-second on random encounters against a worktree of an earlier
            commit, with the largest trajectory difference between the two (simbench.py).

Timings on a shared machine are noisy: compare ratios within one run, not across runs.
"""

from __future__ import annotations

import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from vehicle_agent.core.allocation import Algorithm, AllocationStatus, Allocator, allocation_objective
from vehicle_agent.core.barrier import barrier_constraint_rows, own_acceleration
from vehicle_agent.core.braking import braking_envelope
from vehicle_agent.vessel_spec import VesselSpec, load_vessel
from vessel_models.model import thrust_map_and_jacobian

TARGET_RATIO = 10.0
TARGET_DS3_P50_US = 150.0
TARGET_BRAKING_RATIO = 1.5  # braking rows p50 against the paper rows p50, same instances
BRAKING_PASSES = 3  # alternating pairs of passes (paper, braking) the braking ratio is the median of
TARGET_RTF = 100.0
OBJECTIVE_TOLERANCE = 1e-4


def _instances(spec: VesselSpec, neighbours: int, count: int, seed: int):
    """A vessel under way among neighbours: a slow random walk of demand, state and peers."""
    rng = np.random.default_rng(seed)
    m = spec.model
    k = m.n_thrusters
    d_min = spec.barrier.d_min_m
    speed = 0.2 * m.length_m
    u0 = np.concatenate([np.full(k, 0.3 * m.limits.f_max_n), np.zeros(k)])
    angles = rng.uniform(-math.pi, math.pi, neighbours)
    radii = d_min * rng.uniform(1.5, 5.0, neighbours) + spec.barrier.k_v_s * speed
    for _ in range(count):
        yaw = rng.uniform(-math.pi, math.pi)
        x = np.array([0.0, 0.0, yaw, speed * rng.uniform(0.5, 1.5), 0.1 * speed * rng.normal(), 0.01 * rng.normal()])
        tau_d = np.array([0.5 * k * m.limits.f_max_n, 0.0, 0.0]) * rng.uniform(
            0.2, 1.5
        ) + 0.2 * m.limits.f_max_n * rng.normal(0, 1, 3)
        radii = np.clip(radii + 0.05 * d_min * rng.normal(0, 1, neighbours), 1.1 * d_min, 8.0 * d_min)
        angles = angles + 0.05 * rng.normal(0, 1, neighbours)
        peer_vel = speed * rng.normal(0, 0.5, (neighbours, 2))
        peers = np.column_stack([radii * np.cos(angles), radii * np.sin(angles), peer_vel])
        yield u0.copy(), tau_d, x, peers
        # the next instance starts from a plausible previous command: thrust moves, azimuths wander
        u0 = np.concatenate(
            [
                np.clip(
                    u0[:k] + 0.1 * m.limits.delta_f_max_n * rng.normal(0, 1, k),
                    0.5 * m.limits.f_min_n,
                    0.8 * m.limits.f_max_n,
                ),
                u0[k:] + 0.1 * rng.normal(0, 1, k),
            ]
        )


class _CvxpyAllocation:
    """Problem (24) with (22b)-(22d) as a parametrised (DPP) CVXPY problem solved by OSQP."""

    def __init__(self, spec: VesselSpec, neighbours: int, eps: float, max_iter: int) -> None:
        import cvxpy as cp

        m = spec.model
        k = m.n_thrusters
        K = 2 * k
        w = spec.weights
        self.cp, self.k = cp, k
        self.du = cp.Variable(K)
        self.B = cp.Parameter((3, K))
        self.residual0 = cp.Parameter(3)  # b(u0) - tau_d
        self.f0 = cp.Parameter(k)
        self.lo, self.hi = cp.Parameter(K), cp.Parameter(K)
        self.rows = cp.Parameter((neighbours, K))
        self.lower = cp.Parameter(neighbours)
        sqrt_q = np.sqrt(np.asarray(w.q_diag))
        objective = (
            cp.sum_squares(cp.multiply(sqrt_q, self.residual0 + self.B @ self.du))
            + w.r_abs * cp.sum_squares(self.f0 + self.du[:k])
            + w.r_rel * cp.sum_squares(self.du[k:])
        )
        constraints = [self.du >= self.lo, self.du <= self.hi, self.rows @ self.du >= self.lower]
        self.problem = cp.Problem(cp.Minimize(objective), constraints)
        self.options = {"eps_abs": eps, "eps_rel": eps, "max_iter": max_iter, "polishing": False, "warm_start": True}

    def solve(self, spec: VesselSpec, u0, tau_d, x, peers) -> np.ndarray | None:
        m = spec.model
        k = self.k
        lim = m.limits
        b0, B0 = thrust_map_and_jacobian(m, u0)
        yaw = x[2]
        vel = np.array([math.cos(yaw) * x[3] - math.sin(yaw) * x[4], math.sin(yaw) * x[3] + math.cos(yaw) * x[4]])
        rows = barrier_constraint_rows(spec.barrier, x[:2], vel, own_acceleration(m, x, b0, B0), peers)
        rate = np.r_[np.full(k, lim.delta_f_max_n), np.full(k, lim.delta_alpha_max_rad)]
        self.B.value = B0
        self.residual0.value = b0 - tau_d
        self.f0.value = u0[:k]
        self.lo.value = np.r_[np.maximum(-rate[:k], lim.f_min_n - u0[:k]), -rate[k:]]
        self.hi.value = np.r_[np.minimum(rate[:k], lim.f_max_n - u0[:k]), rate[k:]]
        self.rows.value = rows.coefficients
        self.lower.value = rows.lower
        self.problem.solve(solver=self.cp.OSQP, **self.options)
        if self.problem.status not in ("optimal",):
            return None
        return np.asarray(self.du.value)


def _percentiles(samples_us: list[float]) -> tuple[float, float]:
    a = np.asarray(samples_us)
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def bench_allocation(samples: int, out=print) -> bool:
    try:
        import cvxpy  # noqa: F401
    except ImportError:
        out("fleet bench allocation needs CVXPY: pip install -e '.[bench]' (or: make bench)")
        return False
    out(f"allocation step (build + solve), modified problem (24), {samples} instances per case")
    header = (
        f"{'vessel':12s} {'nbrs':>4s} {'ours p50':>9s} {'ours p99':>9s} {'cvxpy p50':>10s} {'cvxpy p99':>10s} "
        f"{'ratio p50':>9s} {'max rel dJ':>11s} {'compared':>8s} {'relaxed':>7s}"
    )
    _table_header(out, header)
    ok = True
    results = {}
    braking_rows = {}
    import warnings

    warnings.filterwarnings("ignore", message="Solution may be inaccurate")  # CVXPY's; counted below
    for vessel in ("milliampere", "csad"):
        spec = load_vessel(vessel)
        for neighbours in (3, 15):
            ours = Allocator(spec.model, Algorithm.MODIFIED, spec.weights, neighbours)
            settings = ours.settings
            reference = _CvxpyAllocation(spec, neighbours, settings.eps_abs, settings.max_iter)
            instances = list(_instances(spec, neighbours, samples, seed=neighbours))
            # each implementation runs its own pass over identical inputs, as in a control loop
            # (interleaving them would flush our caches with CVXPY's working set every call)
            t_ours, ours_results = [], []
            for u0, tau_d, x, peers in instances:
                start = time.perf_counter()
                res = ours.solve(u0, tau_d, x, peers, spec.barrier)
                t_ours.append((time.perf_counter() - start) * 1e6)
                ours_results.append(res)
            t_ref, ref_results = [], []
            for u0, tau_d, x, peers in instances:
                start = time.perf_counter()
                du_ref = reference.solve(spec, u0, tau_d, x, peers)
                t_ref.append((time.perf_counter() - start) * 1e6)
                ref_results.append(du_ref)
            diffs = []
            relaxed = 0
            for (u0, tau_d, _, _), res, du_ref in zip(instances, ours_results, ref_results, strict=True):
                if res.status is not AllocationStatus.SOLVED:
                    relaxed += 1
                    continue
                if du_ref is None:
                    continue
                J = allocation_objective(spec.model, Algorithm.MODIFIED, spec.weights, u0, tau_d, res.delta_u)
                J_ref = allocation_objective(spec.model, Algorithm.MODIFIED, spec.weights, u0, tau_d, du_ref)
                diffs.append(abs(J - J_ref) / max(abs(J_ref), 1e-12))
            p50, p99 = _percentiles(t_ours)
            r50, r99 = _percentiles(t_ref)
            worst = max(diffs) if diffs else float("nan")
            results[(vessel, neighbours)] = (p50, r50 / p50, worst)
            # the braking rows on the same instances, every neighbour controlled (share 1/2), in
            # passes that alternate with passes of the paper's rows: a burst of load from another
            # process on the machine then hits one pair of passes, not one side of the ratio
            braking_env = braking_envelope(spec.model, 0.1, 0.1)
            share = np.full(neighbours, 0.5)
            paper_p50s, braking_p50s, ratios, t_braking, braking_fallbacks = [], [], [], [], 0
            for rep in range(BRAKING_PASSES):
                paper = Allocator(spec.model, Algorithm.MODIFIED, spec.weights, neighbours)
                mine = Allocator(spec.model, Algorithm.MODIFIED, spec.weights, neighbours)
                t_paper, t_pass = [], []
                for u0, tau_d, x, peers in instances:
                    start = time.perf_counter()
                    paper.solve(u0, tau_d, x, peers, spec.barrier)
                    t_paper.append((time.perf_counter() - start) * 1e6)
                for u0, tau_d, x, peers in instances:
                    start = time.perf_counter()
                    res = mine.solve(u0, tau_d, x, peers, spec.barrier, share=share, braking=braking_env)
                    t_pass.append((time.perf_counter() - start) * 1e6)
                    braking_fallbacks += rep == 0 and res.status is not AllocationStatus.SOLVED
                paper_p50s.append(_percentiles(t_paper)[0])
                braking_p50s.append(_percentiles(t_pass)[0])
                ratios.append(braking_p50s[-1] / paper_p50s[-1])
                t_braking += t_pass
            braking_rows[(vessel, neighbours)] = (
                statistics.median(paper_p50s),
                statistics.median(braking_p50s),
                _percentiles(t_braking)[1],
                statistics.median(ratios),
                braking_fallbacks,
            )
            out(
                f"{vessel:12s} {neighbours:4d} {p50:7.1f}us {p99:7.1f}us {r50:8.1f}us {r99:8.1f}us "
                f"{r50 / p50:8.1f}x {worst:11.2e} {len(diffs):8d} {relaxed:7d}"
            )
            ok &= (r50 / p50 >= TARGET_RATIO) and (worst <= OBJECTIVE_TOLERANCE)
    ds3 = results[("csad", 3)][0]
    out("")
    out(
        f"targets: CVXPY/ours >= {TARGET_RATIO:g}x (worst {min(v[1] for v in results.values()):.1f}x); "
        f"drillship with 3 neighbours p50 <= {TARGET_DS3_P50_US:g} us (measured {ds3:.1f} us); "
        f"objectives agree to {OBJECTIVE_TOLERANCE:g} relative (worst {max(v[2] for v in results.values()):.1e})"
    )
    out("")
    out("braking rows (vehicle_agent/core/braking.py) against the paper's rows, same instances, same run")
    header = (
        f"{'vessel':12s} {'nbrs':>4s} {'paper p50':>10s} {'braking p50':>12s} {'braking p99':>12s} "
        f"{'ratio':>6s} {'fallbacks':>9s}"
    )
    _table_header(out, header)
    for (vessel, neighbours), (paper50, b50, b99, ratio, fallbacks) in braking_rows.items():
        out(f"{vessel:12s} {neighbours:4d} {paper50:8.1f}us {b50:10.1f}us {b99:10.1f}us {ratio:5.2f}x {fallbacks:9d}")
    worst_ratio = max(v[3] for v in braking_rows.values())
    out(
        f"p50s and ratio: medians over {BRAKING_PASSES} alternating pairs of passes; "
        f"target: braking p50 within {TARGET_BRAKING_RATIO:g}x of the paper rows' (worst {worst_ratio:.2f}x)"
    )
    return ok and ds3 <= TARGET_DS3_P50_US and worst_ratio <= TARGET_BRAKING_RATIO


def bench_sim(out=print, repeats: int = 3) -> bool:
    from fleet.scenario import load_scenario
    from fleet.sim import simulate

    out(f"in-process simulator, modified algorithm, median of {repeats} runs")
    header = f"{'scenario':24s} {'simulated':>9s} {'wall p50':>9s} {'real-time factor':>16s}"
    _table_header(out, header)
    ok = True
    for name in ("crossing-milliampere", "crossing-drillship"):
        sc = load_scenario(name)
        walls = []
        for _ in range(repeats):
            start = time.perf_counter()
            simulate(sc)
            walls.append(time.perf_counter() - start)
        wall = statistics.median(walls)
        out(f"{name:24s} {sc.duration_s:7.0f} s {wall:7.2f} s {sc.duration_s / wall:14.0f}x")
        ok &= sc.duration_s / wall >= TARGET_RTF
    out(f"target: >= {TARGET_RTF:g}x real time")
    return ok


def circle_scenario_toml(n: int, seconds: float) -> str:
    """n milliAmpere vessels on a circle, each heading for its antipode (adjacent ones 50 m apart or more)."""
    radius = max(60.0, 8.0 * n)
    lines = [
        f'name = "circle-{n}"',
        f'description = "{n} milliAmpere ferries on a {radius:g} m circle, swapping to the antipodes"',
        'vessel = "milliampere"',
        f"duration_s = {seconds:g}",
        "control_period_s = 0.1",
        "physics_step_s = 0.05",
        "[deadlock_resolution]",
        "enabled = true",
        "accel_m_s2 = 0.05",
        "range_m = 100.0",
        "[evaluation]",
        "arrival_tolerance_m = 1.0",
        "rest_speed_m_s = 0.02",
    ]
    for i in range(n):
        a = 2 * math.pi * i / n
        north, east = radius * math.cos(a), radius * math.sin(a)
        heading = math.degrees(math.atan2(-east, -north))
        lines += [
            "[[vessels]]",
            f"id = {i + 1}",
            f"start = {{ north_m = {north!r}, east_m = {east!r}, yaw_deg = {heading!r} }}",
            f"goal = {{ north_m = {-north!r}, east_m = {-east!r} }}",
        ]
    return "\n".join(lines) + "\n"


THREAD_CLASSES = ("main", "other threads", "Zenoh rx", "Zenoh tx", "Zenoh app", "Zenoh other")
_ZENOH_THREADS = {"rx": "Zenoh rx", "tx": "Zenoh tx", "app": "Zenoh app", "net": "Zenoh other", "acc": "Zenoh other"}


def thread_class(pid: int, tid: int, comm: str) -> str:
    """What a thread of a fleet's process is, from its name: the main thread; one of Zenoh's
    runtime threads (named rx-0, tx-0, app-1, ...); else another thread, which keeps the
    interpreter's name: in a fleet mostly zenoh-python's callback thread, then the exit watchdog
    and a recorder's writer."""
    if tid == pid:
        return "main"
    prefix = comm.rstrip("0123456789").rstrip("-")
    return _ZENOH_THREADS.get(prefix, "other threads")


class _ProcSampler:
    """CPU time and resident memory of a fleet's processes, from /proc, every ``every_s``."""

    def __init__(self, every_s: float = 2.0, threads: bool = False) -> None:
        import threading

        self.every_s = every_s
        self.threads = threads  # also sample every thread (a /proc read of each, 26 us apiece)
        self.samples: list[tuple[float, dict[int, tuple[float, float]]]] = []
        # the same instants, each thread's (class, seconds on a CPU, seconds waiting for one) by
        # (pid, tid): where in a process the time goes, and how long it queued
        self.thread_samples: list[tuple[float, dict[tuple[int, int], tuple[str, float, float]]]] = []
        self._stop = threading.Event()
        self._thread = None
        self.pids: list[int] = []

    def start(self, pids: list[int]) -> None:
        import threading

        self.pids = pids
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _read(self) -> dict[int, tuple[float, float]]:
        import os

        tick = os.sysconf("SC_CLK_TCK")
        out = {}
        for pid in self.pids:
            try:
                with open(f"/proc/{pid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                cpu = (int(fields[11]) + int(fields[12])) / tick
                with open(f"/proc/{pid}/status") as f:
                    rss = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:")) / 1024.0
                out[pid] = (cpu, rss)
            except (OSError, StopIteration, IndexError, ValueError):
                pass
        return out

    def _read_threads(self) -> dict[tuple[int, int], tuple[str, float, float]]:
        """Every thread's class, CPU seconds and run-queue seconds, from its schedstat (nanoseconds;
        the stat file's clock ticks of 10 ms would lose up to one a thread, a second's worth in a
        big fleet)."""
        import os

        out: dict[tuple[int, int], tuple[str, float, float]] = {}
        for pid in self.pids:
            try:
                tids = os.listdir(f"/proc/{pid}/task")
            except OSError:
                continue
            for tid in tids:
                try:
                    with open(f"/proc/{pid}/task/{tid}/comm") as f:
                        comm = f.read().strip()
                    with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                        on_cpu, waiting = (int(v) * 1e-9 for v in f.read().split()[:2])
                except (OSError, ValueError):
                    continue  # a thread that ended between the listing and its read
                out[(pid, int(tid))] = (thread_class(pid, int(tid), comm), on_cpu, waiting)
        return out

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            now = time.monotonic()
            self.samples.append((now, self._read()))
            if self.threads:
                self.thread_samples.append((now, self._read_threads()))

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def _used(self, t0: float, t1: float) -> tuple[dict[int, float], float] | None:
        """CPU seconds of each pid between the first and last samples in [t0, t1], and that span."""
        inside = [(t, s) for t, s in self.samples if t0 <= t <= t1]
        if len(inside) < 2:
            return None
        (ta, a), (tb, b) = inside[0], inside[-1]
        return {p: b[p][0] - a[p][0] for p in b if p in a}, tb - ta

    def cpu_cores_between(self, t0: float, t1: float) -> float:
        used = self._used(t0, t1)
        return float("nan") if used is None else sum(used[0].values()) / used[1]

    def cpu_cores_by(self, t0: float, t1: float, roles: dict[int, str]) -> dict[str, float]:
        """:meth:`cpu_cores_between`, summed by the role of each pid."""
        used = self._used(t0, t1)
        if used is None:
            return {}
        out: dict[str, float] = {}
        for pid, seconds in used[0].items():
            out[roles[pid]] = out.get(roles[pid], 0.0) + seconds / used[1]
        return out

    def cpu_cores_by_thread(self, t0: float, t1: float, roles: dict[int, str]) -> dict[tuple[str, str], float]:
        """Cores by (role of the pid, thread class) between the first and last samples in [t0, t1]."""
        return self._by_thread(t0, t1, roles, 1)

    def waiting_by_thread(self, t0: float, t1: float, roles: dict[int, str]) -> dict[tuple[str, str], float]:
        """Seconds a second that the threads were ready to run but queued for a CPU, by (role, class)."""
        return self._by_thread(t0, t1, roles, 2)

    def _by_thread(self, t0: float, t1: float, roles: dict[int, str], field: int) -> dict[tuple[str, str], float]:
        """A thread that started in between counts from its start, one that ended in between up to
        its last sample (the window can reach into a fleet's end, where the agents' callback
        threads and sessions close before the processes do)."""
        inside = [(t, s) for t, s in self.thread_samples if t0 <= t <= t1]
        if len(inside) < 2:
            return {}
        (ta, a), tb = inside[0], inside[-1][0]
        last: dict[tuple[int, int], tuple[str, float, float]] = {}
        for _, sample in inside:
            last.update(sample)
        out: dict[tuple[str, str], float] = {}
        for (pid, tid), row in last.items():
            if pid in roles:
                key = (roles[pid], row[0])
                before = a[(pid, tid)][field] if (pid, tid) in a else 0.0
                out[key] = out.get(key, 0.0) + (row[field] - before) / (tb - ta)
        return out

    def rss_mb(self) -> list[float]:
        peak: dict[int, float] = {}
        for _, sample in self.samples:
            for pid, (_, rss) in sample.items():
                peak[pid] = max(peak.get(pid, 0.0), rss)
        return list(peak.values())


def _payload_sizes(mcap: Path, fleet: str) -> tuple[int, list[int]]:
    """Mean sizes of a vessel's diagnostics and of its two MAVLink tap payloads in a recording."""
    from recordings.mcap_file import iter_messages

    sums: dict[str, list[int]] = {"diag": [0, 0], "mavlink/to_hull": [0, 0], "mavlink/from_hull": [0, 0]}
    prefix = f"fleet/{fleet}/vessel/"
    for channel, _schema, message in iter_messages(mcap):
        if not channel.topic.startswith(prefix):
            continue
        kind = channel.topic[len(prefix) :].split("/", 1)[-1]
        if kind in sums:
            sums[kind][0] += len(message.data)
            sums[kind][1] += 1

    def mean(kind: str, default: int) -> int:
        total, n = sums[kind]
        return round(total / n) if n else default

    return mean("diag", 900), [mean("mavlink/to_hull", 70), mean("mavlink/from_hull", 80)]


def bench_floor(
    n: int, seconds: float, diag_bytes: int, tap_bytes: list[int], tmp: Path, spread_phases: bool = True
) -> dict:
    """``n`` bare processes (fleet.studies.floor) through a router of their own, ticking at the
    phases the fleet's hulls had: CPU of them all and the router (cores, over the steady part),
    late ticks, peer latency p50 and worst p99."""
    import subprocess

    from fleet.launch.launcher import free_port, tick_phases, wait_for_tcp
    from fleet.studies.floor import PERIOD_S as FLOOR_PERIOD_S

    port = free_port()
    router = f"tcp/127.0.0.1:{port}"
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "fleet.cli", "router", "--listen", router, "--exit-with-parent"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    ]
    results = []
    try:
        wait_for_tcp(port, time.monotonic() + 30)
        t0 = time.time() + 3.0 + 0.1 * n  # every process up and subscribed before the first tick
        mono0 = time.monotonic() + (t0 - time.time())
        taps = ",".join(str(b) for b in tap_bytes)
        phases = tick_phases(tuple(range(1, n + 1)), FLOOR_PERIOD_S, spread_phases)
        for vid in range(1, n + 1):
            command = [sys.executable, "-m", "fleet.studies.floor", "--router", router, "--fleet", f"floor{n}",
                       "--id", str(vid), "--t0", repr(t0), "--phase", repr(phases[vid]), "--seconds", repr(seconds),
                       "--diag-bytes", str(diag_bytes), "--tap-bytes", taps,
                       "--out", str(tmp / f"floor-{n}-{vid}.json")]  # fmt: skip
            procs.append(subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        sampler = _watch(procs, procs[1:], seconds, seconds + 60 + 0.1 * n, threads=True)
        for vid in range(1, n + 1):
            results.append(json.loads((tmp / f"floor-{n}-{vid}.json").read_text()))
    finally:
        _end(procs, grace_s=10)
    roles = {p.pid: "floor" for p in procs[1:]} | {procs[0].pid: "router"}
    steady = _steady(mono0, seconds)
    return {
        "cpu": sampler.cpu_cores_between(*steady),
        "threads": sampler.cpu_cores_by_thread(*steady, roles),
        "queued": sampler.waiting_by_thread(*steady, roles),
        **_bare_timing(results),
    }


def _watch(sampled, awaited, seconds: float, timeout_s: float, threads: bool = False) -> _ProcSampler:
    """CPU of the ``sampled`` processes, sampled often enough for a run of ``seconds``, until every
    ``awaited`` one has ended (each within ``timeout_s``); with ``threads``, each thread's too."""
    sampler = _ProcSampler(every_s=min(2.0, seconds / 8), threads=threads)
    sampler.start([p.pid for p in sampled])
    try:
        for proc in awaited:
            proc.wait(timeout=timeout_s)
    finally:
        sampler.stop()
    return sampler


def _end(procs, grace_s: float) -> None:
    for proc in procs:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=grace_s)


def _steady(start: float, seconds: float) -> tuple[float, float]:
    """The part of a run of ``seconds`` from ``start`` (monotonic) whose CPU is quoted: not its first
    and last moments."""
    return start + min(2.0, seconds / 4), start + seconds - min(1.0, seconds / 4)


def _bare_timing(results: list[dict]) -> dict[str, float]:
    """Late ticks (percent), median p50 and worst p99 of the bare processes' own reports (fleet.studies.floor)."""
    lat = [r for r in results if r["p50_ms"] is not None]
    return {
        "late": 100.0 * sum(r["late"] for r in results) / max(1, sum(r["ticks"] for r in results)),
        "p50": statistics.median(r["p50_ms"] for r in lat) if lat else float("nan"),
        "p99": max(r["p99_ms"] for r in lat) if lat else float("nan"),
    }


def _recorded_payloads(mcap: Path, fleet: str, vid: int = 1) -> dict[str, object]:
    """One tick's bytes of vessel ``vid`` in a recording, as hex for the skeleton (fleet.studies.floor):
    its newest diagnostics record, its newest command frame (HIL_ACTUATOR_CONTROLS) and report frames
    (ODOMETRY, ACTUATOR_OUTPUT_STATUS) as the taps carried them (the report is one sample, as it is
    one datagram), and those as the two datagrams."""
    from recordings.mcap_file import iter_messages
    from recordings.tlog import split_frames

    base = f"fleet/{fleet}/vessel/{vid}/"
    newest: dict[str, bytes] = {}
    for channel, _schema, message in iter_messages(mcap):
        kind = channel.topic[len(base) :] if channel.topic.startswith(base) else None
        data = bytes(message.data)
        if kind == "diag":
            newest["diag"] = data
        elif kind in ("mavlink/to_hull", "mavlink/from_hull"):
            for frame in split_frames(data):
                if len(frame) <= 10 or frame[0] != 0xFD:
                    continue
                msg_id = int.from_bytes(frame[7:10], "little")  # MAVLink 2: the id after the header's six bytes
                if msg_id in (93, 331, 375):  # HIL_ACTUATOR_CONTROLS, ODOMETRY, ACTUATOR_OUTPUT_STATUS
                    newest[str(msg_id)] = frame
    missing = [k for k in ("diag", "93", "331", "375") if k not in newest]
    if missing:
        raise ValueError(f"{mcap}: no {', '.join(missing)} of vessel {vid} to build the skeleton's payloads from")
    report = newest["331"] + newest["375"]
    return {
        "diag": newest["diag"].hex(),
        "taps": [
            ["to_hull", newest["93"].hex()],
            ["from_hull", report.hex()],
        ],
        "command": newest["93"].hex(),
        "report": report.hex(),
    }


def bench_skeleton(n: int, seconds: float, recording_dir: Path, fleet: str, tmp: Path, spread_phases: bool = True):
    """The fleet's processes with nothing in them (fleet.studies.floor's skeleton): per vessel a
    stand-in agent and hull exchanging the recorded datagrams, and the fleet's recorder writing the
    recorded payloads they publish, through a router of their own. CPU of each kind of process."""
    import os
    import socket
    import subprocess

    from fleet.launch.launcher import free_port, tick_phases, wait_for_tcp
    from fleet.studies.floor import PERIOD_S as FLOOR_PERIOD_S

    payload_file = tmp / f"skeleton-{n}-payloads.json"
    payload_file.write_text(json.dumps(_recorded_payloads(recording_dir / "run.mcap", fleet)))
    port = free_port()
    router = f"tcp/127.0.0.1:{port}"
    name = f"skeleton{n}"
    roles: dict[int, str] = {}
    procs: list = []

    def spawn(role: str, command: list[str]) -> subprocess.Popen:
        proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        procs.append(proc)
        roles[proc.pid] = role
        return proc

    py = sys.executable
    results = []
    try:
        spawn("router", [py, "-m", "fleet.cli", "router", "--listen", router, "--exit-with-parent"])
        wait_for_tcp(port, time.monotonic() + 30)
        ready = tmp / f"{name}.ready"
        recorder = spawn("recorder", [py, "-m", "fleet.cli", "record", "--fleet", name, "--zenoh-connect", router,
                                      "--out", str(tmp / f"{name}.mcap"),
                                      "--metadata-file", str(recording_dir / "recording-metadata.json"),
                                      "--attach", str(recording_dir / "scenario.toml"), "--ready-file", str(ready),
                                      "--exit-with-parent", str(os.getpid()), "--quiet"])  # fmt: skip
        deadline = time.monotonic() + 60
        while not ready.exists():
            if recorder.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("the skeleton's recorder did not start")
            time.sleep(0.05)
        t0 = time.time() + 3.0 + 0.2 * n  # every process up and subscribed before the first tick
        mono0 = time.monotonic() + (t0 - time.time())
        phases = tick_phases(tuple(range(1, n + 1)), FLOOR_PERIOD_S, spread_phases)
        common = ["--t0", repr(t0), "--seconds", repr(seconds), "--payloads", str(payload_file)]
        vessels = []
        for vid in range(1, n + 1):
            agent_port, hull_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
            phase = ["--phase", repr(phases[vid])]
            floor = [py, "-m", "fleet.studies.floor", *phase, *common]
            vessels.append(spawn("agent", [*floor, "--router", router, "--fleet", name, "--id", str(vid),
                                           "--port", str(agent_port), "--hull-port", str(hull_port),
                                           "--out", str(tmp / f"{name}-agent-{vid}.json")]))  # fmt: skip
            vessels.append(spawn("hull", [*floor, "--bare-hull", "--port", str(hull_port),
                                          "--agent-port", str(agent_port),
                                          "--out", str(tmp / f"{name}-hull-{vid}.json")]))  # fmt: skip
        sampler = _watch(procs, vessels, seconds, seconds + 60 + 0.2 * n)
        for vid in range(1, n + 1):
            results.append(json.loads((tmp / f"{name}-agent-{vid}.json").read_text()))
    finally:
        _end(procs, grace_s=30)  # the recorder finishes its file
    by_role = sampler.cpu_cores_by(*_steady(mono0, seconds), roles)
    cpu = {"cpu": sum(by_role.values()), **{f"cpu_{role}": cpu for role, cpu in by_role.items()}}
    return {**cpu, **_bare_timing(results)}


def bench_scale(
    sizes: tuple[int, ...],
    seconds: float,
    out=print,
    tick_profile: bool = False,
    aligned: bool = False,
    repeats: int = 1,
    skeleton: bool = False,
) -> bool:
    """N vessels as processes at 1x, their floor, then lockstep; ``repeats`` runs of each, the
    targets judged on the medians (the host's noise moves one run's latency 3x, docs/results.md).
    ``skeleton``: after each floor, the fleet's processes with no work in them (bench_skeleton)."""
    import os
    import tempfile

    from bridge import tick_profile as tick_profile_mod
    from bridge.clock import parse_clock
    from fleet.launch.launcher import run_fleet
    from fleet.options import RunOptions
    from fleet.results.metrics import summarize
    from fleet.scenario import load_scenario

    runs = f"{repeats} runs of each, medians judged" if repeats > 1 else "one run of each"
    out(f"fleet of processes, realtime at 1x, 10 Hz control, {seconds:g} s per size; then lockstep, 4 vessels; {runs}")
    header = (
        f"{'vessels':>7} {'procs':>5} {'CPU [cores]':>11} {'late ticks':>10} {'latency p50':>11} "
        f"{'latency p99':>11} {'RSS/proc':>9} {'min dist/d_min':>14}"
    )
    _table_header(out, header)
    measured: dict[int, dict[str, float]] = {}
    floors = []
    skeletons = []
    profiles: dict[int, list[dict]] = {}
    threads: dict[int, tuple[dict, dict]] = {}  # each size's last run: cores and queueing by process kind and thread
    with tempfile.TemporaryDirectory(prefix="fleet-bench-") as tmp:

        def fleet_run(n: int, rep: int, sc) -> dict[str, float]:
            sampler = _ProcSampler(threads=True)
            marks: dict[str, float] = {}

            children = []

            def on_start(procs):
                children.extend(procs.children)
                sampler.start([c.proc.pid for c in procs.children])

            def status(records):
                if any(records.values()):
                    marks.setdefault("first", time.monotonic())
                marks["last"] = time.monotonic()

            profile_dir = Path(tmp) / f"ticks-{n}-{rep}"
            if tick_profile:
                os.environ[tick_profile_mod.ENV] = str(profile_dir)
            try:
                run = run_fleet(
                    sc,
                    RunOptions(),
                    parse_clock("realtime"),
                    Path(tmp) / f"up-{n}-{rep}",
                    fleet=f"bench{n}r{rep}",
                    on_start=on_start,
                    status_line=status,
                    spread_phases=not aligned,
                )
            finally:
                os.environ.pop(tick_profile_mod.ENV, None)
            sampler.stop()
            if tick_profile:
                profiles.setdefault(n, []).extend(json.loads(f.read_text()) for f in sorted(profile_dir.glob("*.json")))
            s = summarize(run.result)
            span = (marks.get("first", 0.0), marks.get("last", 0.0))
            cpu = sampler.cpu_cores_between(*span)
            timing = run.timing(parse_clock("realtime"))  # late ticks and peer latency as fleet up reports them
            p50 = timing["peer_latency_p50_ms"] if timing["peer_latency_p50_ms"] is not None else float("nan")
            p99 = timing["peer_latency_p99_ms"] if timing["peer_latency_p99_ms"] is not None else float("nan")
            rss = statistics.median(sampler.rss_mb()) if sampler.samples else float("nan")
            roles = {c.proc.pid: c.name.split("-")[0] for c in children}
            by_role = sampler.cpu_cores_by(*span, roles)
            threads[n] = (sampler.cpu_cores_by_thread(*span, roles), sampler.waiting_by_thread(*span, roles))
            row = {
                "late": timing["late_tick_percent"],
                "p50": p50,
                "p99": p99,
                "min_ratio": s["min_distance_ratio"],
                "cpu": cpu,
                "rss": rss,
                **{f"cpu_{kind}": by_role.get(kind, math.nan) for kind in PROCESS_KINDS},
            }
            diag_bytes, tap_bytes = _payload_sizes(Path(tmp) / f"up-{n}-{rep}" / "run.mcap", f"bench{n}r{rep}")
            floor = bench_floor(n, seconds, diag_bytes, tap_bytes, Path(tmp), spread_phases=not aligned)
            floors.append((n, cpu, p50, floor, diag_bytes))
            if skeleton:
                bones = bench_skeleton(n, seconds, Path(tmp) / f"up-{n}-{rep}", f"bench{n}r{rep}", Path(tmp),
                                       spread_phases=not aligned)  # fmt: skip
                skeletons.append((n, floor["cpu"], row, bones))  # the same keys: cpu, cpu_<kind>, late, p50, p99
            row["floor_ratio"] = cpu / floor["cpu"] if floor["cpu"] > 0 else float("nan")
            return row

        def line(label: str, n: int, m: dict[str, float]) -> str:
            return (
                f"{label:>7} {2 * n + 1:5d} {m['cpu']:11.2f} {m['late']:9.2f}% {m['p50']:9.1f}ms {m['p99']:9.1f}ms "
                f"{m['rss']:7.0f}MB {m['min_ratio']:14.3f}"
            )

        for n in sizes:
            path = Path(tmp) / f"circle-{n}.toml"
            path.write_text(circle_scenario_toml(n, seconds))
            sc = load_scenario(path)
            rows = []
            for rep in range(repeats):  # the fleet and its floor run by turns, not all fleets first
                rows.append(fleet_run(n, rep, sc))
                out(line(str(n), n, rows[-1]))
                out(f"{'':>13} CPU by kind: " + ", ".join(f"{k}s {rows[-1][f'cpu_{k}']:.3f}" for k in PROCESS_KINDS))
            measured[n] = {key: _median([r[key] for r in rows]) for key in rows[0]}
            if repeats > 1:
                out(line("median", n, measured[n]))
        out("")
        out(
            "the floor: as many bare processes through a router of their own, each waking at the agents' instants "
            "and publishing a tick's messages at the sizes the fleet's recording measured (state, diagnostics, "
            "two MAVLink taps), taking the peers' states (fleet.studies.floor); CPU of them and the router"
        )
        header = (
            f"{'vessels':>7} {'floor CPU':>9} {'fleet/floor':>11} {'floor late':>10} {'floor p50':>9} "
            f"{'floor p99':>9} {'p50 ratio':>9} {'diag B':>6}"
        )
        _table_header(out, header)
        for n, cpu, p50, floor, diag_bytes in floors:
            ratio = cpu / floor["cpu"] if floor["cpu"] > 0 else float("nan")
            out(
                f"{n:7d} {floor['cpu']:9.2f} {ratio:11.2f} {floor['late']:9.2f}% {floor['p50']:7.1f}ms "
                f"{floor['p99']:7.1f}ms {p50 / floor['p50']:9.1f} {diag_bytes:6d}"
            )
        _thread_table(threads, {n: (floor["threads"], floor["queued"]) for n, _, _, floor, _ in floors}, out)
        if skeletons:
            _skeleton_table(skeletons, out)
        for n, reports in profiles.items():
            _tick_tables(n, reports, out)
        sc = load_scenario("crossing-milliampere")
        out("")
        speeds = []
        for rep in range(repeats):
            marks = {}

            def first(records, marks=marks):
                if any(records.values()):
                    marks.setdefault("first", time.monotonic())

            start = time.monotonic()
            run_fleet(
                sc,
                RunOptions(),
                parse_clock("lockstep"),
                Path(tmp) / f"lockstep-{rep}",
                fleet=f"benchls{rep}",
                status_line=first,
            )
            wall = time.monotonic() - start
            steady = time.monotonic() - marks.get("first", start)
            speeds.append(sc.duration_s / wall)
            out(
                f"lockstep, 4 vessels, {sc.duration_s:g} s: {sc.duration_s / wall:.1f}x real time including start-up "
                f"({wall:.1f} s), {sc.duration_s / steady:.1f}x once running"
            )
    lockstep_x = _median(speeds)
    if repeats > 1:
        out(f"lockstep, median of {repeats}: {lockstep_x:.1f}x including start-up")
    verdicts = scale_verdicts(measured, lockstep_x)
    out("")
    _table_header(out, f"{'target' + (' (medians)' if repeats > 1 else ''):<44} {'measured':>10} {'':>6}")
    for target, value, met in verdicts:
        out(f"{target:<44} {value:>10} {'met' if met else 'MISSED':>6}")
    return all(met for _, _, met in verdicts)


PROCESS_KINDS = ("agent", "hull", "recorder", "router")  # a fleet's children by name (agent-3, hull-3, ...)


def _thread_table(fleets: dict, floors: dict, out) -> None:
    """Each size's last fleet run and its floor, cores by process kind and thread class, and how
    long their threads queued for a CPU (seconds a second, all threads): the floor's threads are
    what messaging alone costs, the fleet's beyond them its work; the queueing, how full the host was."""
    out("")
    out(
        "CPU by thread [cores]: main thread, other threads (zenoh-python's callback thread above all), Zenoh's "
        "runtime; queued: seconds a second the kind's threads were ready but waited for a CPU"
    )
    classes = " ".join(f"{c:>13}" for c in THREAD_CLASSES)
    _table_header(out, f"{'vessels':>7} {'processes':>13} {classes} {'all':>6} {'queued':>7}")
    rows = [(f"{kind}s", kind, False) for kind in PROCESS_KINDS]
    rows += [("floor: bare", "floor", True), ("floor: router", "router", True)]
    for n, fleet in fleets.items():
        for label, kind, of_floor in rows:
            cpu, queued = floors.get(n, ({}, {})) if of_floor else fleet
            cells = [cpu.get((kind, c), 0.0) for c in THREAD_CLASSES]
            if any(cells):
                waited = sum(v for (k, _), v in queued.items() if k == kind)
                out(
                    f"{n:7d} {label:>13} " + " ".join(f"{c:13.3f}" for c in cells) + f" {sum(cells):6.3f} {waited:7.3f}"
                )


def _skeleton_table(skeletons, out) -> None:
    out("")
    out(
        "the skeleton: the fleet's processes with no work in them, through a router of their own: per vessel a "
        "stand-in agent (the floor's process, woken by its hull's datagram) and a stand-in hull exchanging the "
        "recorded datagrams, the recorder writing the recorded payloads (fleet.studies.floor); CPU in cores, "
        "/floor and fleet/it: CPU ratios"
    )
    kinds = PROCESS_KINDS
    _table_header(
        out,
        f"{'vessels':>7} {'':>8} "
        + " ".join(f"{k:>8}" for k in kinds)
        + f" {'all':>6} {'/floor':>6} {'fleet/it':>8} {'late':>6} {'p50':>7} {'p99':>8}",
    )
    for n, floor_cpu, fleet, bones in skeletons:
        for label, m in (("fleet", fleet), ("skeleton", bones)):
            parts = " ".join(f"{m.get(f'cpu_{k}', math.nan):8.3f}" for k in kinds)
            ratio = f"{fleet['cpu'] / bones['cpu']:8.2f}" if label == "skeleton" else f"{'':>8}"
            out(
                f"{n:7d} {label:>8} {parts} {m['cpu']:6.2f} {m['cpu'] / floor_cpu:6.2f} {ratio} {m['late']:5.2f}% "
                f"{m['p50']:5.1f}ms {m['p99']:6.1f}ms"
            )


def _median(values: list[float]) -> float:
    """The median of what was measured; NaN (not measured) if any run has no value."""
    return math.nan if any(math.isnan(v) for v in values) else statistics.median(values)


# The targets of the scale work (issue: studies and fleets at scale), by fleet size: (what, key,
# bound, unit); every one is "below the bound" except the smallest distance and lockstep's speed.
SCALE_TARGETS = {
    16: (
        ("late ticks", "late", 1.0, "%"),
        ("peer latency p50", "p50", 5.0, "ms"),
        ("peer latency p99", "p99", 50.0, "ms"),
    ),
    32: (("late ticks", "late", 1.0, "%"), ("peer latency p99", "p99", 100.0, "ms")),
}
FLOOR_RATIO_TARGET = 2.0  # CPU of the fleet per vessel within 2x of the floor's, at every size
SAFE_RATIO = 0.98  # no pair below 0.98 d_min, at every size
LOCKSTEP_TARGET_X = 10.0  # 4 vessels in lockstep, including start-up


def scale_verdicts(measured: dict[int, dict[str, float]], lockstep_x: float) -> list[tuple[str, str, bool]]:
    """(target, measured value, met) for every target that applies to the sizes measured.

    ``measured``: per fleet size, ``late`` (%), ``p50`` and ``p99`` (ms), ``min_ratio`` (smallest
    distance / d_min) and ``floor_ratio`` (fleet CPU / floor CPU). A value that is NaN (not
    measured: no latency sample) misses its target."""
    out = []
    for n in sorted(measured):
        m = measured[n]
        for what, key, bound, unit in SCALE_TARGETS.get(n, ()):
            out.append((f"{n} vessels: {what} < {bound:g} {unit}", f"{m[key]:.2f} {unit}", m[key] < bound))
        ratio = m.get("floor_ratio", math.nan)
        out.append(
            (
                f"{n} vessels: CPU within {FLOOR_RATIO_TARGET:g}x of the floor",
                f"{ratio:.2f}x",
                ratio <= FLOOR_RATIO_TARGET,
            )
        )
        out.append(
            (
                f"{n} vessels: smallest distance >= {SAFE_RATIO} d_min",
                f"{m['min_ratio']:.3f}",
                m["min_ratio"] >= SAFE_RATIO,
            )
        )
    out.append(
        (
            f"lockstep, 4 vessels: >= {LOCKSTEP_TARGET_X:g}x with start-up",
            f"{lockstep_x:.1f}x",
            lockstep_x >= LOCKSTEP_TARGET_X,
        )
    )
    return out


def _tick_tables(n: int, reports: list[dict], out) -> None:
    """The per-tick CPU of agents and hulls, part by part (bridge.tick_profile)."""
    from bridge.tick_profile import per_tick_table

    for kind in ("agent", "hull"):
        mine = [r for r in reports if r["name"].startswith(f"{kind}-")]
        if not mine:
            continue
        out("")
        out(f"{n} vessels, {kind} tick: CPU per control period, median over {len(mine)} processes")
        _table_header(out, f"{'part':28s} {'CPU ms/tick':>11s} {'share':>6s}")
        for name, ms, share in per_tick_table(mine):
            out(f"{name:28s} {ms:11.3f} {100 * share:5.1f}%")


def foxglove_client(port: int, deadline: float, topics=None, on_message=None, errors=None) -> dict[str, int]:
    """A Foxglove WebSocket client (the ``websockets`` library, the protocol's few messages written
    here): waits for the server at 127.0.0.1:``port``, subscribes to every advertised channel (or
    those in ``topics``), calls ``on_message(topic, log_ns, payload, (schema name, schema bytes))``
    and returns the messages per topic once the server goes away (or at ``deadline``)."""
    import base64
    import struct

    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    counts: dict[str, int] = {}
    while True:
        try:
            ws = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=2)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)
    channels: dict[int, tuple[str, tuple[str, bytes]]] = {}  # subscription id -> topic, schema
    try:
        with ws:
            while time.monotonic() < deadline:
                frame = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    wanted = [
                        ch
                        for ch in (msg.get("channels", []) if msg.get("op") == "advertise" else [])
                        if topics is None or ch["topic"] in topics
                    ]
                    for ch in wanted:
                        text = ch.get("schema", "")  # base64 for binary schemas (protobuf), else as it is
                        binary = ch.get("schemaEncoding") in ("protobuf", "flatbuffer")
                        schema = (ch["schemaName"], base64.b64decode(text) if binary else text.encode())
                        channels[ch["id"]] = (ch["topic"], schema)
                    if wanted:
                        subs = [{"id": ch["id"], "channelId": ch["id"]} for ch in wanted]
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                elif frame[0] == 1:  # message data: opcode, subscription id, log time, payload
                    sub, log_ns = struct.unpack_from("<IQ", frame, 1)
                    topic, schema = channels[sub]
                    counts[topic] = counts.get(topic, 0) + 1
                    if on_message is not None:
                        on_message(topic, log_ns, frame[13:], schema)
    except ConnectionClosed:
        pass  # the server stopped: the run is over
    except Exception as exc:
        if errors is None:
            raise
        errors.append(f"{type(exc).__name__}: {exc}")
    return counts


def bench_recording(
    out=print, vessels: int = 32, seconds: float = 60.0, replay_vessels: int = 16, replay_seconds: float = 600.0
) -> bool:
    """Recorder throughput with a realtime fleet, and replay speed of a long recording.

    Baselines from the same runs: what the agents say they published (their final diagnostics
    count every put) against what the recorder wrote; the same fleet recorded without Foxglove's
    channels, with them, and with them served live to a client subscribed to all of them (the
    recorder's CPU time per received sample, against the first); and a bare read of the MCAP file
    (decode only) against the full replay into a .rrd.
    """
    import tempfile
    import threading

    from bridge.clock import parse_clock
    from fleet.launch.argv import RecorderOptions
    from fleet.launch.launcher import free_port, run_fleet
    from fleet.options import RunOptions
    from fleet.scenario import load_scenario
    from recordings import replay as rp
    from recordings.mcap_file import has_summary, read_metadata

    ok = True
    with tempfile.TemporaryDirectory(prefix="fleet-bench-rec-") as tmp:
        path = Path(tmp) / f"circle-{vessels}.toml"
        path.write_text(circle_scenario_toml(vessels, seconds))
        sc = load_scenario(path)
        out(
            f"recorder: {vessels} vessels as processes, realtime 1x, {seconds:g} s, every message recorded; "
            "three runs: without Foxglove's channels, with them, with them served live to one client"
        )
        header = (
            f"{'foxglove':>14} {'published':>10} {'received':>10} {'missed':>7} {'dropped':>8} {'MCAP msgs':>10} "
            f"{'msgs/s':>9} {'batch max':>9} {'CPU s':>6} {'us/sample':>9} {'ratio':>6} {'live msgs':>9}"
        )
        base_us = None
        rows = []
        for name, port in (("off", None), ("channels", None), ("channels+live", free_port())):
            options = RecorderOptions(foxglove_channels=name != "off", foxglove=f"127.0.0.1:{port}" if port else None)
            client, live, errors = None, {}, []
            if port is not None:
                deadline = time.monotonic() + seconds + 300
                client = threading.Thread(
                    target=lambda p=port, d=deadline, c=live, e=errors: c.update(foxglove_client(p, d, errors=e)),
                    daemon=True,
                )
                client.start()
            start = time.monotonic()
            run = run_fleet(
                sc, RunOptions(), parse_clock("realtime"), Path(tmp) / name, fleet=f"rec{vessels}", recorder=options
            )
            wall = time.monotonic() - start
            if client is not None:
                client.join(timeout=60)
            stats = read_metadata(Path(tmp) / name / "run.mcap")["recorder"]
            published = sum(sum(r.get("published", {}).values()) for r in run.final.values())
            received, dropped, written = (int(stats[k]) for k in ("received", "dropped", "written"))
            missed = int(stats.get("missed", 0))
            cpu_s = float(stats.get("cpu_s", "nan"))
            us = cpu_s / max(received, 1) * 1e6
            base_us = base_us or us
            live_msgs = sum(live.values()) if port is not None else None
            rows.append(
                f"{name:>14} {published:10d} {received:10d} {missed:7d} {dropped:8d} {written:10d} "
                f"{written / wall:9.0f} {int(stats['max_batch']):9d} {cpu_s:6.1f} {us:9.1f} {us / base_us:6.2f} "
                + (f"{live_msgs:9d}" if live_msgs is not None else f"{'-':>9}")
                + (f"  client: {errors[0]}" if errors else "")
                + (f"  fleet up: {'; '.join(run.died)}" if run.died else "")
            )
            ok &= dropped == 0 and missed == 0 and not errors
        _table_header(out, header)
        for row in rows:
            out(row)
        out(
            "received / published: the start grants are received but not 'published'; 'missed' counts gaps in the "
            "VesselState and MAVLink sequence numbers (lost before the recorder); CPU s: the recorder process's, "
            "all its threads (Zenoh's and the Foxglove server's too); ratio: us/sample against 'off'"
        )
        if replay_seconds <= 0:
            return ok

        path = Path(tmp) / f"circle-{replay_vessels}-long.toml"
        path.write_text(circle_scenario_toml(replay_vessels, replay_seconds))
        sc = load_scenario(path)
        out("")
        out(f"replay: {replay_vessels} vessels, {replay_seconds:g} s recorded in lockstep (making it takes a while)")
        start = time.monotonic()
        run_fleet(sc, RunOptions(), parse_clock("lockstep"), Path(tmp) / "long", fleet=f"long{replay_vessels}")
        mcap = Path(tmp) / "long" / "run.mcap"
        complete = has_summary(mcap)
        out(f"  recorded in {time.monotonic() - start:.0f} s; file finalised (summary and index): {complete}")
        ok &= complete
        reads, replays = [], []
        for _ in range(3):
            t0 = time.perf_counter()
            rec = rp.load(mcap)
            reads.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            rp.replay(mcap, save=Path(tmp) / "long.rrd", log=lambda line: None)
            replays.append(time.perf_counter() - t0)
        read_s, replay_s = statistics.median(reads), statistics.median(replays)
        size_mb = mcap.stat().st_size / 1e6
        header = (
            f"{'messages':>9} {'MCAP MB':>8} {'read only':>10} {'replay':>8} {'replay/read':>11} {'x real time':>11}"
        )
        _table_header(out, header)
        out(
            f"{rec.messages:9d} {size_mb:8.1f} {read_s:9.2f}s {replay_s:7.2f}s {replay_s / read_s:11.2f} "
            f"{replay_seconds / replay_s:11.1f}"
        )
        out("targets: zero drops; replay faster than 20x real time (medians of 3)")
        ok &= replay_seconds / replay_s > 20.0
    return ok


def bench_put(out=print, puts: int = 3000, payload_bytes: int = 1400, rounds: int = 2) -> bool:
    """CPU per Zenoh put through a local router, on a plain publisher and on the advanced (cached)
    one the vessels use, with a subscriber in the same process (its callbacks are counted too);
    puts in bursts of 30 a millisecond apart. Medians of ``rounds``, the two kinds alternating."""
    import subprocess

    import zenoh

    from bridge.zenoh_bus import client_config, recoverable_publisher
    from fleet.launch.launcher import free_port, wait_for_tcp

    port = free_port()
    command = [sys.executable, "-m", "fleet.cli", "router", "--listen", f"tcp/127.0.0.1:{port}", "--exit-with-parent"]
    router = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    cpu: dict[str, list[float]] = {"plain": [], "advanced": []}
    received = [0]
    try:
        wait_for_tcp(port, time.monotonic() + 30)
        endpoint = [f"tcp/127.0.0.1:{port}"]
        with zenoh.open(client_config(endpoint)) as pub_session, zenoh.open(client_config(endpoint)) as sub_session:
            sub = sub_session.declare_subscriber("bench/**", lambda _s: received.__setitem__(0, received[0] + 1))
            payload = b"x" * payload_bytes
            for kind in ["plain", "advanced"] * rounds:
                key = f"bench/{kind}"
                pub = pub_session.declare_publisher(key) if kind == "plain" else recoverable_publisher(pub_session, key)
                time.sleep(0.3)  # the subscriber has seen the publisher
                c0 = time.process_time()
                for i in range(puts):
                    pub.put(payload)
                    if i % 30 == 29:
                        time.sleep(0.001)
                cpu[kind].append((time.process_time() - c0) / puts * 1e6)
                pub.undeclare()
                time.sleep(0.3)
            sub.undeclare()
    finally:
        router.terminate()
        router.wait(timeout=10)
    out(f"Zenoh put, {payload_bytes} B, {puts} puts x {rounds} rounds, through a local router, subscriber in-process")
    _table_header(out, f"{'publisher':>10} {'CPU per put':>12}")
    for kind, values in cpu.items():
        out(f"{kind:>10} {statistics.median(values):10.1f}us")
    out(f"received {received[0]} of {puts * rounds * 2}")
    return received[0] > 0


def _table_header(out, header: str) -> None:
    """A table's column names and a rule under them."""
    out(header)
    out("-" * len(header))


def main(
    what: str,
    samples: int = 2000,
    sizes: tuple[int, ...] = (4, 8, 16, 32),
    seconds: float = 60.0,
    replay_seconds: float = 600.0,
    baseline: str | None = None,
    repeats: int | None = None,  # sim: 3 passes per tree; scale: 1 run of each
    tick_profile: bool = False,
    aligned: bool = False,
    outcomes: int | None = None,  # sensitivity and sim: whole runs per hull, judged on their outcomes
    jobs: int | None = None,
    skeleton: bool = False,
) -> int:
    out = lambda line: print(line, flush=True)  # noqa: E731
    if what == "allocation":
        met = bench_allocation(samples, out)
    elif what == "scale":
        met = bench_scale(
            sizes, seconds, out, tick_profile=tick_profile, aligned=aligned, repeats=repeats or 1, skeleton=skeleton
        )
    elif what == "recording":
        met = bench_recording(out, seconds=seconds, replay_seconds=replay_seconds)
    elif what == "put":
        met = bench_put(out)
    elif what == "sensitivity":
        from fleet.studies.parallel import Engine
        from fleet.studies.simbench import outcome_sensitivity, sensitivity

        if outcomes:
            outcome_sensitivity(out, runs=outcomes, engine=Engine(jobs=jobs))
        else:
            sensitivity(out)
        return 0  # a measurement, no target
    else:
        from fleet.studies.simbench import BASELINE, bench_sim_against

        met = bench_sim(out)
        out("")
        tree = None if baseline == "none" else baseline or BASELINE
        met = bench_sim_against(tree, repeats or 3, out, outcomes=outcomes) and met
    out("all targets met" if met else "some target missed (see above)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "allocation"))
