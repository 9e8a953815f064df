"""``fleet replay``: a recording turned into a Rerun view on a ``sim_time`` timeline.

Entities (the blueprint lays them out; docs/recordings.md shows a screenshot):

| entity                              | what                                                       |
|-------------------------------------|------------------------------------------------------------|
| ``map/vessels/<id>``                 | the vessel's pose, as a transform (north up, east right)   |
| ``map/vessels/<id>/hull``            | hull outline in the vessel's frame (static)                |
| ``map/vessels/<id>/safety``          | circle of radius d_min / 2: two touch when a pair is at d_min |
| ``map/vessels/<id>/thrusters``       | one arrow per thruster, length proportional to its force   |
| ``map/trails/<id>``                  | the path so far                                            |
| ``map/references/<id>``, ``map/goals/<id>`` | the reference filter's pose, the goal               |
| ``plots/distance/{min,d_min}``       | smallest pairwise distance (from the recorded states) and d_min |
| ``plots/barrier/<i>/<j>``            | h^ij as vessel i computed it                                |
| ``plots/thrust/<id>/<k>``, ``plots/azimuth/<id>/<k>`` | commanded force [N], azimuth [deg]        |
| ``plots/qp/status/<id>``, ``plots/qp/solve_time_us/<id>`` | allocation status code, OSQP time     |
| ``plots/age/<i>/<j>``                | age of the newest state of j that vessel i used [s]        |

Map coordinates: Rerun's 2D views have y pointing down, so a point (north, east) is drawn
at (east, -north); the vessel frame is (starboard, -forward), rotated by the heading.

Everything is sent as columns (one call per entity), which is what makes a long recording
quick to replay; :class:`recordings.live.LiveView` sends the same entities in small batches.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bridge.clock import step_of

from .mcap_file import iter_payloads, message_count, read_metadata

STATUS_CODE = {"solved": 0, "relaxed": 1, "inaccurate": 2, "failed": 3, "invalid_input": 4, "waiting": 5}
PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]
PALETTE += [(227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]


def viewer_executable() -> str | None:
    """The ``rerun`` viewer installed beside this interpreter (a venv's bin/ is often not on PATH)."""
    import shutil
    import sys

    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.exists() else shutil.which("rerun")


def colour(vid: int) -> tuple[int, int, int]:
    return PALETTE[(vid - 1) % len(PALETTE)]


@dataclass
class VesselGeometry:
    length_m: float = 5.0
    beam_m: float = 2.8
    thrusters_xy_m: list = field(default_factory=list)
    f_max_n: float = 1.0
    d_min_m: float = 0.0
    goal: list | None = None
    controlled: bool = True


@dataclass
class Track:
    """One vessel's recorded messages as arrays, sorted by simulation time."""

    t_state: np.ndarray
    ne: np.ndarray  # (n, 2) north, east from the vessel's own VesselState messages
    t_diag: np.ndarray
    x: np.ndarray  # (m, 6)
    u: np.ndarray  # (m, 2k)
    eta_ref: np.ndarray  # (m, 3), NaN where the record had none
    status: np.ndarray  # (m,) codes, -1 where none
    solve_us: np.ndarray
    peer_h: dict[int, tuple[np.ndarray, np.ndarray]]
    peer_age: dict[int, tuple[np.ndarray, np.ndarray]]


@dataclass
class Recording:
    path: Path
    run: dict[str, str]
    geometry: dict[int, VesselGeometry]
    tracks: dict[int, Track]
    messages: int
    d_min_m: float

    @property
    def sim_time_s(self) -> float:
        return max((float(tr.t_state[-1]) for tr in self.tracks.values() if tr.t_state.size), default=0.0)


def period_from_metadata(run: dict[str, str]) -> float | None:
    """The control period the recording's ``run`` metadata gives, or None."""
    try:
        period = float(run["control_period_s"])
    except (KeyError, ValueError):
        return None
    return period if math.isfinite(period) and period > 0 else None


def state_instant(
    period_s: float | None, t: float, north: float, east: float, v_north=None, v_east=None
) -> tuple[int, float, tuple[float, float]]:
    """The instant a vessel state belongs to, as (key, time, (north, east) then). With the control
    period the key is the step k and a state stamped k T + phase (a realtime fleet's hulls tick at
    phases of their own) is carried back to k T by its velocity; without it, the stamp in us."""
    if period_s is None:
        return round(t * 1e6), t, (north, east)
    k = step_of(t, period_s)
    ahead = t - k * period_s
    if abs(ahead) > 1e-6 and all(isinstance(v, (int, float)) and math.isfinite(v) for v in (v_north, v_east)):
        north, east = north - ahead * v_north, east - ahead * v_east
    return k, k * period_s, (north, east)


def from_metadata(metadata: dict[str, dict[str, str]], path: Path, tracks=None, messages: int = 0) -> Recording:
    """A recording's run metadata, vessel geometry and d_min (what the replay and the live view draw from)."""
    run = metadata.get("run", {})
    geometry = {int(k): VesselGeometry(**_known(json.loads(v))) for k, v in metadata.get("vessels", {}).items()}
    d_min = float(run.get("d_min_m", 0.0) or max((g.d_min_m for g in geometry.values()), default=0.0))
    tracks = tracks or {}
    for vid in tracks:
        geometry.setdefault(vid, VesselGeometry(d_min_m=d_min))
    return Recording(path, run, geometry, tracks, messages, d_min)


def load(path: str | Path) -> Recording:
    """Read the states and diagnostics of every vessel (a torn file: up to its last whole chunk)."""
    path = Path(path)
    states: dict[int, dict[int, tuple[float, float, float]]] = {}
    diags: dict[int, dict[int, dict]] = {}
    for topic, _log, _pub, data in iter_payloads(path, _wanted):
        parts = topic.split("/")
        vid = int(parts[3])
        rec = json.loads(data)
        if parts[4] == "state":
            key = round(rec["stamp_s"] * 1e6)  # one sample per stamp (t_0 can be published twice)
            states.setdefault(vid, {})[key] = (rec["stamp_s"], rec["north_m"], rec["east_m"])
        else:
            diags.setdefault(vid, {})[round(rec["t"] * 1e6)] = rec
    tracks = {vid: _track(states.get(vid, {}), diags.get(vid, {})) for vid in sorted(set(states) | set(diags))}
    return from_metadata(read_metadata(path), path, tracks, message_count(path))


def _wanted(topic: str) -> bool:
    parts = topic.split("/")
    return len(parts) == 5 and parts[2] == "vessel" and parts[3].isdigit() and parts[4] in ("state", "diag")


def _known(record: dict) -> dict:
    names = VesselGeometry.__dataclass_fields__
    return {k: v for k, v in record.items() if k in names}


def _track(states: dict, diags: dict) -> Track:
    s = np.array([states[k] for k in sorted(states)], dtype=float).reshape(-1, 3)
    keys = sorted(diags)
    recs = [diags[k] for k in keys]
    m = len(recs)
    width = max((len(r["u"]) for r in recs), default=0)
    u = np.full((m, width), np.nan)
    x = np.full((m, 6), np.nan)
    ref = np.full((m, 3), np.nan)
    status = np.full(m, -1.0)
    solve = np.full(m, np.nan)
    peer_h: dict[int, list] = {}
    peer_age: dict[int, list] = {}
    for i, r in enumerate(recs):
        x[i] = r["x"]
        u[i, : len(r["u"])] = r["u"]
        if r.get("eta_ref") is not None:
            ref[i] = r["eta_ref"]
        if "status" in r:
            status[i] = STATUS_CODE.get(r["status"], -1)
            solve[i] = r.get("solver_time_us", np.nan)
        peers = r.get("peers") or []
        for j, pid in enumerate(peers):
            if r.get("h") is not None and j < len(r["h"]):
                peer_h.setdefault(pid, []).append((r["t"], r["h"][j]))
            if r.get("peer_age_s") is not None and j < len(r["peer_age_s"]):
                peer_age.setdefault(pid, []).append((r["t"], r["peer_age_s"][j]))
    t_diag = np.array([r["t"] for r in recs], dtype=float)

    def arrays(d):
        return {pid: (np.array([a for a, _ in v]), np.array([b for _, b in v])) for pid, v in d.items()}

    return Track(s[:, 0], s[:, 1:3], t_diag, x, u, ref, status, solve, arrays(peer_h), arrays(peer_age))


def min_distance_series(rec: Recording) -> tuple[np.ndarray, np.ndarray]:
    """Smallest pairwise distance at every stamp of the first vessel's states where every vessel
    has a state at that stamp or one on either side of it, less than 1.5 periods apart (linear
    between the two: a realtime fleet's hulls tick at phases of their own, so their stamps
    differ; docs/design.md "Tick phases")."""
    tracks = [tr for tr in rec.tracks.values() if tr.t_state.size]
    if len(tracks) < 2:
        return np.zeros(0), np.zeros(0)
    keys = [np.round(tr.t_state * 1e6).astype(np.int64) for tr in tracks]
    steps = np.diff(keys[0])
    gap = 1.5 * float(np.median(steps)) if steps.size else 0.0
    pos = np.stack([_positions_at(k, tr.ne, keys[0], gap) for tr, k in zip(tracks, keys, strict=True)], axis=1)
    whole = np.isfinite(pos).all(axis=(1, 2))
    return keys[0][whole] * 1e-6, smallest_pairwise(pos[whole])


def _positions_at(stamps_us: np.ndarray, ne: np.ndarray, at_us: np.ndarray, gap_us: float) -> np.ndarray:
    """(len(at_us), 2) positions at the instants ``at_us``: the sample at that stamp, or linear
    between the samples on either side if they are at most ``gap_us`` apart; NaN otherwise."""
    n = len(stamps_us)
    out = np.full((len(at_us), 2), np.nan)
    hi = np.searchsorted(stamps_us, at_us)  # the first sample at or after each instant
    exact = (hi < n) & (stamps_us[np.minimum(hi, n - 1)] == at_us)
    out[exact] = ne[hi[exact]]
    between = ~exact & (hi > 0) & (hi < n)
    lo_b, hi_b = hi[between] - 1, hi[between]
    span = (stamps_us[hi_b] - stamps_us[lo_b]).astype(float)
    w = (at_us[between] - stamps_us[lo_b]) / span
    carried = ne[lo_b] + w[:, None] * (ne[hi_b] - ne[lo_b])
    carried[span > gap_us] = np.nan
    out[between] = carried
    return out


def smallest_pairwise(pos: np.ndarray) -> np.ndarray:
    """(T,) smallest distance over every pair, for positions (T, N, 2)."""
    diff = pos[:, :, None, :] - pos[:, None, :, :]
    dist = np.sqrt((diff**2).sum(axis=-1))
    iu = np.triu_indices(pos.shape[1], 1)
    return dist[:, iu[0], iu[1]].min(axis=1)


# --- Rerun ------------------------------------------------------------------------------


def _to_map(north, east) -> np.ndarray:
    return np.stack([np.asarray(east, dtype=float), -np.asarray(north, dtype=float)], axis=-1)


def _body_to_local(bx, by) -> np.ndarray:
    """Body (forward, starboard) to the vessel entity's frame (starboard, -forward)."""
    return np.stack([np.asarray(by, dtype=float), -np.asarray(bx, dtype=float)], axis=-1)


def hull_outline(length_m: float, beam_m: float) -> np.ndarray:
    half_l, half_b = length_m / 2, beam_m / 2
    bx = np.array([half_l, half_l * 0.45, -half_l, -half_l, half_l * 0.45, half_l])
    by = np.array([0.0, half_b, half_b, -half_b, -half_b, 0.0])
    return _body_to_local(bx, by)


def circle(radius: float, n: int = 64) -> np.ndarray:
    a = np.linspace(0.0, 2 * math.pi, n + 1)
    return np.stack([radius * np.cos(a), radius * np.sin(a)], axis=-1)


def log_static(rec: Recording, stream) -> None:
    import rerun as rr

    for vid, geo in sorted(rec.geometry.items()):
        c = colour(vid)
        base = f"map/vessels/{vid}"
        rr.log(
            f"{base}/hull",
            rr.LineStrips2D([hull_outline(geo.length_m, geo.beam_m)], colors=[c], radii=0.15, labels=[str(vid)]),
            static=True,
            recording=stream,
        )
        if geo.d_min_m > 0:
            rr.log(
                f"{base}/safety",
                rr.LineStrips2D([circle(geo.d_min_m / 2)], colors=[(*c, 110)], radii=0.08),
                static=True,
                recording=stream,
            )
        if geo.goal is not None:
            rr.log(
                f"map/goals/{vid}",
                rr.Points2D(_to_map([geo.goal[0]], [geo.goal[1]]), colors=[c], radii=0.6, labels=[f"goal {vid}"]),
                static=True,
                recording=stream,
            )
    if rec.d_min_m > 0:
        rr.log(
            "plots/distance/d_min", rr.SeriesLines(colors=[(200, 0, 0)], names=["d_min"]), static=True, recording=stream
        )
    rr.log("plots/distance/min", rr.SeriesLines(colors=[(0, 0, 0)], names=["smallest"]), static=True, recording=stream)


def send_track(rec: Recording, vid: int, tr: Track, stream) -> None:
    """Send one vessel's columns (the live view sends each batch of records once)."""
    import rerun as rr

    geo = rec.geometry[vid]
    c = colour(vid)
    if tr.t_state.size:
        rr.send_columns(
            f"map/trails/{vid}/now",
            indexes=[rr.TimeColumn("sim_time", duration=tr.t_state)],
            columns=rr.Points2D.columns(positions=_to_map(tr.ne[:, 0], tr.ne[:, 1])),
            recording=stream,
        )
    if not tr.t_diag.size:
        return
    t, x = tr.t_diag, tr.x
    idx = [rr.TimeColumn("sim_time", duration=t)]
    rr.send_columns(
        f"map/vessels/{vid}",
        indexes=idx,
        columns=rr.Transform3D.columns(
            translation=np.column_stack([x[:, 1], -x[:, 0], np.zeros(len(t))]),
            rotation_axis_angle=[rr.RotationAxisAngle(axis=(0, 0, 1), radians=float(a)) for a in x[:, 2]],
        ),
        recording=stream,
    )
    k = len(geo.thrusters_xy_m)
    u = tr.u
    if k and u.shape[1] >= 2 * k:
        pos = np.array(geo.thrusters_xy_m, dtype=float)
        origins = _body_to_local(pos[:, 0], pos[:, 1])
        scale = 0.5 * geo.length_m / max(geo.f_max_n, 1e-9)
        f, a = u[:, :k], u[:, k : 2 * k]
        vec = _body_to_local(f * np.cos(a) * scale, f * np.sin(a) * scale)  # (m, k, 2)
        rr.send_columns(
            f"map/vessels/{vid}/thrusters",
            indexes=idx,
            columns=rr.Arrows2D.columns(vectors=vec.reshape(-1, 2), origins=np.tile(origins, (len(t), 1))).partition(
                [k] * len(t)
            ),
            recording=stream,
        )
        for j in range(k):
            _scalars(f"plots/thrust/{vid}/{j + 1}", t, f[:, j], stream)
            _scalars(f"plots/azimuth/{vid}/{j + 1}", t, np.degrees(np.angle(np.exp(1j * a[:, j]))), stream)
    ref = tr.eta_ref
    ok = np.isfinite(ref[:, 0])
    if ok.any():
        rr.send_columns(
            f"map/references/{vid}",
            indexes=[rr.TimeColumn("sim_time", duration=t[ok])],
            columns=rr.Points2D.columns(positions=_to_map(ref[ok, 0], ref[ok, 1]), colors=[c] * int(ok.sum())),
            recording=stream,
        )
    ok = tr.status >= 0
    if ok.any():
        _scalars(f"plots/qp/status/{vid}", t[ok], tr.status[ok], stream)
        _scalars(f"plots/qp/solve_time_us/{vid}", t[ok], tr.solve_us[ok], stream)
    for pid, (th, h) in tr.peer_h.items():
        _scalars(f"plots/barrier/{vid}/{pid}", th, h, stream)
    for pid, (ta, age) in tr.peer_age.items():
        _scalars(f"plots/age/{vid}/{pid}", ta, age, stream)


def send_trails(rec: Recording, stream, dt_s: float) -> None:
    """The path so far, as one strip per row every ``dt_s`` of simulation time."""
    import rerun as rr

    for vid, tr in rec.tracks.items():
        if tr.t_state.size < 2:
            continue
        marks = np.arange(tr.t_state[0], tr.t_state[-1] + dt_s, dt_s)
        pick = np.unique(np.searchsorted(tr.t_state, marks).clip(0, tr.t_state.size - 1))
        pts = _to_map(tr.ne[pick, 0], tr.ne[pick, 1])
        strips = [pts[: i + 1] for i in range(len(pick))]
        rr.send_columns(
            f"map/trails/{vid}",
            indexes=[rr.TimeColumn("sim_time", duration=tr.t_state[pick])],
            columns=rr.LineStrips2D.columns(
                strips=strips, colors=[colour(vid)] * len(strips), radii=[0.12] * len(strips)
            ),
            recording=stream,
        )


def _scalars(entity: str, t: np.ndarray, values: np.ndarray, stream) -> None:
    import rerun as rr

    rr.send_columns(
        entity,
        indexes=[rr.TimeColumn("sim_time", duration=t)],
        columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=float)),
        recording=stream,
    )


def send_distance(rec: Recording, stream) -> tuple[np.ndarray, np.ndarray]:
    t, dmin = min_distance_series(rec)
    if t.size:
        _scalars("plots/distance/min", t, dmin, stream)
        if rec.d_min_m > 0:
            _scalars("plots/distance/d_min", t[[0, -1]], np.full(2, rec.d_min_m), stream)
    return t, dmin


def map_extent(rec: Recording, margin_m: float | None = None) -> tuple[list[float], list[float]] | None:
    """The map's (x, y) ranges that hold every vessel's track, start and goal, with a margin (by
    default half of d_min and a hull's length), as the map draws them: x east, y = -north."""
    points = [tr.ne for tr in rec.tracks.values() if tr.ne.size]
    points += [np.array([g.goal[:2]], dtype=float) for g in rec.geometry.values() if g.goal]
    if not points:
        return None
    xy = _to_map(*np.concatenate(points).T)
    if margin_m is None:
        margin_m = rec.d_min_m / 2 + max((g.length_m for g in rec.geometry.values()), default=5.0)
    lo, hi = xy.min(axis=0) - margin_m, xy.max(axis=0) + margin_m
    return [float(lo[0]), float(hi[0])], [float(lo[1]), float(hi[1])]


def blueprint(extent: tuple[list[float], list[float]] | None = None):
    """The replay's layout: the map (fitted to ``extent``, see :func:`map_extent`) and the time
    series, each over the whole run (its x axis too, not a window that follows the cursor), with
    playback paused on the sim_time timeline."""
    import rerun as rr
    import rerun.blueprint as rrb

    inf = rr.TimeRangeBoundary.infinite()
    whole_run = rr.VisibleTimeRange("sim_time", start=inf, end=inf)
    whole_axis = rrb.components.TimeRange(start=inf, end=inf)
    axis = rrb.TimeAxis(link=rrb.components.LinkAxis.Independent, view_range=whole_axis)

    def series(origin: str, name: str):
        return rrb.TimeSeriesView(origin=origin, name=name, time_ranges=[whole_run], axis_x=axis)

    bounds = None if extent is None else rrb.VisualBounds2D(x_range=extent[0], y_range=extent[1])
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="map", name="Map (north up, east right)", visual_bounds=bounds),
            rrb.Vertical(
                series("plots/distance", "Smallest distance vs d_min [m]"),
                series("plots/barrier", "Barrier h^ij (as vessel i saw it)"),
                rrb.Tabs(
                    series("plots/thrust", "Thrust [N]"),
                    series("plots/azimuth", "Azimuth [deg]"),
                    series("plots/qp/solve_time_us", "QP solve time [us]"),
                    series("plots/qp/status", "QP status (0 solved, 1 relaxed, 2 inaccurate, 3 failed)"),
                    series("plots/age", "Peer state age [s]"),
                ),
                row_shares=[1, 1, 1],
            ),
            column_shares=[3, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="sim_time", play_state="paused"),
        rrb.SelectionPanel(state="collapsed"),
    )


def build(rec: Recording, stream) -> dict:
    log_static(rec, stream)
    for vid, tr in rec.tracks.items():
        send_track(rec, vid, tr, stream)
    send_trails(rec, stream, dt_s=max(0.5, rec.sim_time_s / 400.0))
    t, dmin = send_distance(rec, stream)
    return {"min_distance_m": float(dmin.min()) if dmin.size else None, "samples": int(t.size)}


def replay(
    path: str | Path,
    *,
    save: Path | None = None,
    spawn: bool = False,
    web: bool = False,
    bind: str = "127.0.0.1",
    web_port: int = 9090,
    grpc_port: int = 9876,
    log=print,
    serve_forever: bool = True,
) -> dict:
    """Build the view and send it where asked; returns counts (and the smallest distance)."""
    import rerun as rr

    rec = load(path)
    if not rec.tracks:
        raise ValueError(f"{path}: no vessel states or diagnostics in this recording")
    name = f"{rec.run.get('scenario', Path(path).stem)}"
    stream = rr.RecordingStream("cbf-fleet", recording_id=f"{name}-{rec.run.get('started_utc', '')}")
    sinks = []
    if save is not None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(save)))
    if spawn:
        rr.spawn(port=grpc_port, connect=False, memory_limit="25%", executable_path=viewer_executable())
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{grpc_port}/proxy"))
    url = None
    if web:
        if bind not in ("127.0.0.1", "localhost", "::1"):
            log(f"fleet replay: serving on {bind}: anyone who can reach this host can see the run")
        server = rr.GrpcServerSink(bind_ip=bind, port=grpc_port)
        url = server.uri
        sinks.append(server)
    layout = blueprint(map_extent(rec))
    stream.set_sinks(*sinks, default_blueprint=layout)
    if web:
        rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=url)
    info = build(rec, stream)
    stream.send_blueprint(layout)
    stream.flush()
    if spawn:
        _cursor_to_start(f"rerun+http://127.0.0.1:{grpc_port}/proxy", log)
    out = {
        "messages": rec.messages,
        "vessels": len(rec.tracks),
        "sim_time_s": rec.sim_time_s,
        **info,
    }
    if web:
        log(f"fleet replay: open {web_viewer_url(bind, web_port, url)} (Ctrl-C stops serving)")
        if serve_forever:
            import time

            try:
                while True:
                    time.sleep(1.0)
            except KeyboardInterrupt:
                pass
    stream.disconnect()
    return out


def web_viewer_url(host: str, web_port: int, grpc_url: str) -> str:
    """The web viewer's address for a served replay, with the time cursor at the run's start
    (a blueprint cannot place the cursor; a viewer URL's ``#when=`` can)."""
    from urllib.parse import quote

    return f"http://{host}:{web_port}/?url={quote(grpc_url, safe=':/')}#when=sim_time@0s"


def _cursor_to_start(viewer_url: str, log) -> None:
    """A spawned viewer: move its time cursor to t = 0 (Rerun's experimental ViewerClient; a
    viewer that does not take it keeps its own cursor, which is no reason to fail the replay)."""
    try:
        from rerun.experimental import ViewerClient

        ViewerClient.connect(viewer_url).set_time("sim_time", duration=0.0, play_state="paused")
    except Exception as exc:
        log(f"fleet replay: the viewer's time cursor stays where it is ({type(exc).__name__}: {exc})")
