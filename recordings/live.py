"""The live view: the replay's entities, streamed to a Rerun viewer while the fleet runs.

The recorder hands every decoded state and diagnostics record to :meth:`LiveView.on_record`
(from its writer loop, never from a Zenoh callback). Records are batched and sent as columns
every ``interval_s`` of wall time, with exactly the entity layout of :mod:`recordings.replay`,
so a live view and a replay of the same run look the same. A viewer that is slow or gone
costs the recorder nothing but memory in Rerun's own bounded send queue; the MCAP file is
written first, whatever the viewer does.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from . import replay as rp
from .replay import viewer_executable


class LiveView:
    def __init__(self, metadata: dict[str, dict[str, str]], url: str | None = None, interval_s: float = 0.25):
        import rerun as rr

        self.rec = rp.from_metadata(metadata, Path("live"))
        run = self.rec.run
        self.stream = rr.RecordingStream("cbf-fleet", recording_id=f"live-{run.get('scenario', '')}-{time.time():.0f}")
        if url is None:
            rr.spawn(connect=False, memory_limit="25%", recording=self.stream, executable_path=viewer_executable())
            url = "rerun+http://127.0.0.1:9876/proxy"
        self.stream.connect_grpc(url, default_blueprint=rp.blueprint())
        rp.log_static(self.rec, self.stream)
        self.interval_s = interval_s
        self._states: dict[int, list] = {}
        self._diags: dict[int, list] = {}
        # instant -> {vid: (n, e)}: a step k with the control period (each state carried back to
        # k T by its velocity: a realtime fleet's hulls tick at phases of their own), else a stamp in us
        self._positions: dict[int, dict[int, tuple[float, float]]] = {}
        self.period_s = rp.period_from_metadata(run)
        self._paths: dict[int, list] = {}
        self._last_send = time.monotonic()
        self.sent_batches = 0

    def on_record(self, kind: str, vid: int | None, record: dict) -> None:
        if vid is None:
            return
        if kind == "state":
            self._states.setdefault(vid, []).append(record)
        elif kind == "diag":
            self._diags.setdefault(vid, []).append(record)
        if time.monotonic() - self._last_send >= self.interval_s:
            self.send()

    def send(self) -> None:
        self._last_send = time.monotonic()
        for vid in sorted(set(self._states) | set(self._diags)):
            records = self._states.pop(vid, [])
            states = {round(r["stamp_s"] * 1e6): (r["stamp_s"], r["north_m"], r["east_m"]) for r in records}
            for r in records:
                key, at = self._instant(r)
                self._positions.setdefault(key, {})[vid] = at
            diags = {round(r["t"] * 1e6): r for r in self._diags.pop(vid, [])}
            if vid not in self.rec.geometry:
                self.rec.geometry[vid] = rp.VesselGeometry(d_min_m=self.rec.d_min_m)
            track = rp._track(states, diags)
            rp.send_track(self.rec, vid, track, self.stream)  # batches are disjoint: each record is sent once
            if track.t_state.size:
                path = self._paths.setdefault(vid, [])
                for t, n, e in zip(track.t_state, track.ne[:, 0], track.ne[:, 1], strict=True):
                    if not path or t - path[-1][0] >= 1.0:
                        path.append((t, n, e))
                self._send_path(vid, float(track.t_state[-1]), track.ne[-1])
        self._send_distances()
        self.sent_batches += 1

    def _send_path(self, vid: int, t: float, last) -> None:
        import rerun as rr

        pts = [(e, -n) for _, n, e in self._paths[vid]] + [(float(last[1]), -float(last[0]))]
        self.stream.set_time("sim_time", duration=t)
        self.stream.log(f"map/trails/{vid}", rr.LineStrips2D([pts], colors=[rp.colour(vid)], radii=0.12))

    def _instant(self, r: dict) -> tuple[int, tuple[float, float]]:
        """The instant a state belongs to and the vessel's position then."""
        key, _, at = rp.state_instant(
            self.period_s, r["stamp_s"], r["north_m"], r["east_m"], r.get("v_north_m_s"), r.get("v_east_m_s")
        )
        return key, at

    def _send_distances(self) -> None:
        expected = set(self.rec.geometry)
        done = sorted(k for k, v in self._positions.items() if set(v) >= expected)
        if not done or len(expected) < 2:
            return
        pos = np.array([[self._positions[key][v] for v in sorted(expected)] for key in done])
        t = np.array(done) * (1e-6 if self.period_s is None else self.period_s)
        dmin = rp.smallest_pairwise(pos)
        for key in [k for k in self._positions if k <= done[-1]]:
            del self._positions[key]
        rp._scalars("plots/distance/min", t, dmin, self.stream)
        if self.rec.d_min_m > 0:
            rp._scalars("plots/distance/d_min", t[-1:], np.array([self.rec.d_min_m]), self.stream)

    def close(self, timeout_s: float = 3.0) -> None:
        """Send what is left; a viewer that is not there costs at most ``timeout_s``."""
        self.send()
        self.stream.flush(timeout_sec=timeout_s)
        self.stream.disconnect()
