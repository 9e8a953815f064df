"""fleet record, replay and recordings: writing, viewing and mending MCAP recordings."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from bridge import arguments, options
from bridge.config import ConfigError
from fleet.cli.common import EXIT_OK


def register(sub) -> None:
    rec = sub.add_parser(
        "record",
        parents=[options.zenoh_options("router endpoint (client mode)"), options.lifetime_options()],
        help="record every message of a running fleet into an MCAP file",
        description="Subscribes to fleet/<FLEET>/** and writes every sample (states, diagnostics, the MAVLink "
        "frames agents tap from their hull links) to MCAP, one channel per topic with a schema. The open chunk "
        "is closed every 0.5 s, so a killed recorder loses at most that; SIGINT/SIGTERM finalise the file. "
        "'fleet up' starts one by default.",
    )
    rec.add_argument("--fleet", default="up", help="the fleet's key prefix (default 'up')")
    rec.add_argument("--out", type=Path, required=True, help="the .mcap file to write")
    rec.add_argument("--scenario", help="scenario of the run, for the replay's geometry (fleet up passes its own)")
    rec.add_argument("--metadata-file", type=Path, help="JSON {name: {key: value}} written as MCAP metadata")
    rec.add_argument("--attach", type=Path, action="append", default=[], help="file to attach (repeatable)")
    rec.add_argument(
        "--duration", type=arguments.positive_float, help="stop after this many wall seconds (default: until signalled)"
    )
    rec.add_argument("--ready-file", type=Path, help="write this file once subscribed (fleet up waits for it)")
    rec.add_argument("--rerun", action="store_true", help="also stream a live view to a spawned Rerun viewer")
    rec.add_argument("--rerun-url", metavar="URL", help="live view to this Rerun gRPC endpoint (implies --rerun)")
    rec.add_argument(
        "--foxglove",
        metavar="HOST:PORT",
        help="also serve the Foxglove channels live over the Foxglove WebSocket protocol (e.g. 127.0.0.1:8765)",
    )
    rec.add_argument(
        "--no-foxglove-channels",
        action="store_true",
        help="write only the project's own channels, not Foxglove's LocationFix, FrameTransform and SceneUpdate",
    )
    rec.add_argument("--quiet", action="store_true", help="no progress lines")

    replay = sub.add_parser(
        "replay",
        help="turn a recording into a Rerun view (save .rrd, spawn a viewer, or serve the web viewer)",
        description="Builds a Rerun recording on a 'sim_time' timeline: a top-down map (hulls at their pose, "
        "trails, references, d_min circles, thruster force arrows) and time series (smallest distance against "
        "d_min, barrier values, thrust, azimuths, QP status and solve time, message age), with a blueprint.",
    )
    replay.add_argument("file", type=Path, help="a .mcap written by 'fleet record' / 'fleet up'")
    replay.add_argument("--save", type=Path, metavar="OUT.rrd", help="write the Rerun recording here (headless)")
    replay.add_argument("--spawn", action="store_true", help="open it in a native Rerun viewer")
    replay.add_argument("--web", action="store_true", help="serve it in Rerun's web viewer")
    replay.add_argument("--bind", default="127.0.0.1", help="--web: address to bind (default 127.0.0.1)")
    replay.add_argument("--web-port", type=arguments.port, default=9090, help="--web: HTTP port (default 9090)")
    replay.add_argument("--grpc-port", type=arguments.port, default=9876, help="--web: gRPC port (default 9876)")

    recs = sub.add_parser("recordings", help="inspect, recover and export recordings")
    recs_sub = recs.add_subparsers(dest="recordings_command", required=True, metavar="ACTION")
    info = recs_sub.add_parser("info", help="channels, message counts, metadata of a recording")
    info.add_argument("file", type=Path)
    recover = recs_sub.add_parser(
        "recover",
        help="rebuild a killed recorder's file (no summary) into a complete one",
        description="Reads every whole chunk of FILE and writes OUT (default FILE.recovered.mcap) with a fresh "
        "summary and index. The input is not modified.",
    )
    recover.add_argument("file", type=Path)
    recover.add_argument("--out", type=Path)
    tlog = recs_sub.add_parser(
        "export-tlog",
        help="one vessel's MAVLink hull link as a .tlog (mavlogdump.py, MAVProxy, QGroundControl read it)",
    )
    tlog.add_argument("file", type=Path)
    tlog.add_argument("--vessel", type=arguments.vessel_id, required=True, metavar="ID")
    tlog.add_argument("--out", type=Path, help="default: <file>-vessel<ID>.tlog")
    tlog.add_argument(
        "--direction", choices=["both", "to_hull", "from_hull"], default="both", help="which side (default both)"
    )
    layout = recs_sub.add_parser(
        "foxglove-layout",
        help="write a Foxglove layout for N vessels (map, 3D scene, distance and barrier plots)",
        description="Writes the Foxglove layout (import it in Foxglove: Layouts, Import from file) for vessels "
        "1..N. The one for four vessels is shipped as recordings/layouts/foxglove-crossing.json.",
    )
    layout.add_argument("--vessels", type=arguments.vessel_id, default=4, metavar="N", help="vessel count (default 4)")
    layout.add_argument("--out", type=Path, required=True, help="the .json file to write")
    rec.set_defaults(run=run_record)
    replay.set_defaults(run=run_replay)
    recs.set_defaults(run=run_recordings)


def run_record(args: argparse.Namespace) -> int:
    from bridge.process import exit_watchdog, orphan_check, profiled, stop_flag
    from fleet.launch.recording import load_metadata_file, vessels_metadata
    from recordings.recorder import record, run_metadata_base

    if not args.zenoh_connect and not args.zenoh_listen:
        raise ConfigError("fleet record: give --zenoh-connect ROUTER (or --zenoh-listen for peer mode)")
    try:
        metadata = load_metadata_file(args.metadata_file) if args.metadata_file else {"run": run_metadata_base()}
    except (OSError, ValueError) as exc:
        raise ConfigError(f"--metadata-file: {exc}") from None
    if args.scenario and "vessels" not in metadata:
        from fleet.scenario import load_scenario

        metadata["vessels"] = vessels_metadata(load_scenario(args.scenario))
    attachments = {}
    for path in args.attach:
        try:
            attachments[path.name] = path.read_bytes()
        except OSError as exc:
            raise ConfigError(f"--attach: {exc}") from None
    try:
        config = options.zenoh_config(args)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    live = None
    if args.rerun or args.rerun_url:
        from recordings.live import LiveView

        try:
            live = LiveView(metadata, url=args.rerun_url)
        except Exception as exc:  # no viewer to be had: record anyway
            print(f"fleet record: no live view ({type(exc).__name__}: {exc}); recording goes on", file=sys.stderr)

    foxglove_live = None
    if args.foxglove:
        from recordings.foxglove import LiveServer, parse_address

        if args.no_foxglove_channels:
            raise ConfigError("fleet record: --foxglove serves the Foxglove channels; drop --no-foxglove-channels")
        try:
            host, port = parse_address(args.foxglove)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        try:
            foxglove_live = LiveServer(host, port)
        except Exception as exc:  # the port is taken, or the like: a live view the user asked for
            raise ConfigError(f"--foxglove {args.foxglove}: {type(exc).__name__}: {exc}") from None
        print(f"fleet record: Foxglove live view on ws://{host}:{foxglove_live.port}", file=sys.stderr, flush=True)

    def progress(stats, elapsed):
        if not args.quiet:
            print(
                f"fleet record: {elapsed:.0f} s, {stats.received} samples ({stats.received / elapsed:.0f}/s), "
                f"written {stats.written}, dropped {stats.dropped}, largest batch {stats.max_batch}",
                file=sys.stderr,
                flush=True,
            )

    stop = stop_flag()
    orphaned = orphan_check(args.exit_with_parent)
    # a recorder may drain a backlog for a while (fleet up gives it 60 s), but not for ever
    exit_watchdog(orphaned, 90.0, "fleet record")
    with profiled("recorder"):  # cProfile with CBF_FLEET_PROFILE_DIR set, as agents and hulls
        stats = record(
            config,
            args.fleet,
            args.out,
            stop=stop,
            metadata=metadata,
            attachments=attachments,
            ready_file=args.ready_file,
            duration_s=args.duration,
            orphaned=orphaned,
            on_record=live.on_record if live else None,
            progress=progress,
            foxglove=not args.no_foxglove_channels,
            foxglove_live=foxglove_live,
        )
    if foxglove_live is not None:
        foxglove_live.close()
    if live is not None:
        try:
            live.close()
        except Exception as exc:
            print(f"fleet record: live view: {exc}", file=sys.stderr)
    print(
        f"fleet record: {args.out}: {stats.received} samples received, {stats.written} messages written, "
        f"{stats.dropped} dropped, {stats.undecodable} undecodable",
        file=sys.stderr,
    )
    return EXIT_OK


def run_replay(args: argparse.Namespace) -> int:
    from recordings.replay import replay

    if not (args.save or args.spawn or args.web):
        raise ConfigError("fleet replay: say where the view goes: --save OUT.rrd, --spawn or --web")
    if not args.file.is_file():
        raise ConfigError(f"fleet replay: no such file {args.file}")
    start = time.perf_counter()
    info = replay(
        args.file,
        save=args.save,
        spawn=args.spawn,
        web=args.web,
        bind=args.bind,
        web_port=args.web_port,
        grpc_port=args.grpc_port,
        log=lambda line: print(line, file=sys.stderr, flush=True),
    )
    wall = time.perf_counter() - start
    print(
        f"fleet replay: {info['messages']} messages, {info['vessels']} vessels, {info['sim_time_s']:.1f} s of "
        f"simulation time in {wall:.1f} s ({info['sim_time_s'] / max(wall, 1e-9):.0f}x)"
        + (f"; saved {args.save}" if args.save else ""),
        file=sys.stderr,
    )
    return EXIT_OK


def run_recordings(args: argparse.Namespace) -> int:
    from recordings import mcap_file

    if args.recordings_command == "foxglove-layout":
        from recordings.foxglove_layout import layout

        args.out.write_text(layout(range(1, args.vessels + 1)) + "\n")
        print(f"fleet recordings: {args.out}: a Foxglove layout for vessels 1-{args.vessels}")
        return EXIT_OK
    if not args.file.is_file():
        raise ConfigError(f"fleet recordings: no such file {args.file}")
    if args.recordings_command == "recover":
        if mcap_file.has_summary(args.file):
            print(f"fleet recordings: {args.file} is complete (it has a summary); nothing to recover", file=sys.stderr)
            return EXIT_OK
        out = mcap_file.recover(args.file, args.out)
        print(f"fleet recordings: recovered {out['messages']} messages on {out['channels']} channels into {out['out']}")
        return EXIT_OK
    if args.recordings_command == "export-tlog":
        from recordings.tlog import export_tlog

        out = args.out or args.file.with_name(f"{args.file.stem}-vessel{args.vessel}.tlog")
        try:
            counts = export_tlog(args.file, args.vessel, out, args.direction)
        except LookupError as exc:
            raise ConfigError(str(exc)) from None
        print(f"fleet recordings: {out}: {counts['to_hull']} frames to the hull, {counts['from_hull']} from it")
        return EXIT_OK
    from collections import Counter

    counts: Counter[str] = Counter()
    for channel, _schema, _message in mcap_file.iter_messages(args.file):
        counts[channel.topic] += 1
    complete = mcap_file.has_summary(args.file)
    print(
        f"{args.file}: {sum(counts.values())} messages on {len(counts)} channels"
        + ("" if complete else " (NO SUMMARY: the recorder was killed; 'fleet recordings recover' rebuilds it)")
    )
    for topic, n in sorted(counts.items()):
        print(f"  {n:8d}  {topic}")
    for name, data in mcap_file.read_metadata(args.file).items():
        if name == "channel_counts":
            continue
        print(f"metadata {name}:")
        for key, value in sorted(data.items()):
            print(f"  {key}: {value if len(value) < 100 else value[:97] + '...'}")
    return EXIT_OK
