"""``python -m noisetail_addon stream replay|record|solve``: live sources from the command line."""

from __future__ import annotations

import json
import signal
import sys
import threading
import time

from .replay import FORMATS


def _replay(args) -> int:
    from ..io import read_take
    from .replay import Replay

    take = read_take(args.take)
    replay = Replay(take, rate=args.rate, loop=args.loop, fmt=args.format, host=args.host, port=args.port,
                    frames=args.frames, duration=args.duration, shuffle=args.shuffle)
    replay.open()
    where = f"to {replay.host}:{replay.port}" if args.format == "noisetail" else f"on {replay.host}:{replay.port}"
    print(f"replaying {args.take}: {take.num_frames} frames x {take.num_points} points at {replay.rate:g} Hz "
          f"({args.format}, {where}){' in a loop' if args.loop else ''}; Ctrl-C stops", file=sys.stderr, flush=True)
    stop = threading.Event()

    def interrupted(*_):
        stop.set()
        replay._stop.set()

    signal.signal(signal.SIGINT, interrupted)
    signal.signal(signal.SIGTERM, interrupted)

    def progress(report):
        if not args.quiet:
            print(f"\r{report['sent']} frames, {report['achieved_hz'] or 0:.1f} Hz achieved, "
                  f"{report['clients']} client(s)", end="", file=sys.stderr, flush=True)

    report = replay.run(progress=progress)
    if not args.quiet:
        print(file=sys.stderr)
    print(json.dumps(report), flush=True)
    return 0


def _run_until(stop_after, check=None):
    """Sleep until Ctrl-C or ``stop_after`` seconds (None: forever) or ``check()`` is true."""
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    start = time.monotonic()
    while not stop.is_set():
        if stop_after is not None and time.monotonic() - start >= stop_after:
            break
        if check is not None and check():
            break
        stop.wait(0.1)


def _record(args) -> int:
    from .receiver import FrameQueue, Receiver
    from .record import StreamRecorder

    recorder = StreamRecorder()
    receiver = Receiver(args.source, FrameQueue(2), recorder=recorder).start()
    print(f"recording {receiver.source.describe()} to {args.output}; Ctrl-C stops", file=sys.stderr, flush=True)

    def enough():
        idle = receiver.silent_for()
        if args.frames is not None and recorder.num_frames >= args.frames:
            return True
        return args.idle_stop is not None and idle is not None and idle > args.idle_stop

    _run_until(args.duration, enough)
    receiver.stop()
    if recorder.num_frames == 0:
        print(f"error: nothing arrived from {receiver.source.describe()} ({receiver.stats.error or 'silent'})",
              file=sys.stderr)
        return 1
    take = recorder.write(args.output, fps=args.fps, source=receiver.source.describe())
    report = {"output": args.output, "frames": take.num_frames, "points": take.num_points, "fps": take.fps,
              "received": receiver.stats.frames, "lost": receiver.stats.lost,
              "malformed": dict(receiver.malformed), "truncated": recorder.truncated}
    print(json.dumps(report))
    return 0


def _solve(args) -> int:
    from .live import LiveOptions, LiveSolver, default_tracker_factory, status_line

    options = LiveOptions(smoothing=args.smooth)
    solver = LiveSolver(args.source, tracker_factory=default_tracker_factory(args.model), options=options).start()
    print(f"solving {solver.receiver.source.describe()} live; Ctrl-C stops", file=sys.stderr, flush=True)
    last = [0.0]

    def tick():
        now = time.monotonic()
        if now - last[0] >= 1.0:
            last[0] = now
            print(status_line(solver.stats()), file=sys.stderr, flush=True)
        return bool(solver.error)

    _run_until(args.duration, tick)
    solver.stop()
    print(json.dumps({**solver.stats(), **solver.summary()}, default=str))
    return 1 if solver.error else 0


def add_stream_parser(commands) -> None:
    group = commands.add_parser("stream", help="live marker streams: replay a take as a source, record, solve")
    group.set_defaults(group=group)
    sub = group.add_subparsers(dest="stream_command", metavar="ACTION")

    replay = sub.add_parser("replay", help="serve a recording as a live source, paced by the clock")
    replay.add_argument("take", help="recording (.c3d/.trc/.csv/.npz)")
    replay.add_argument("--rate", type=float, default=None, help="frames per second (default: the take's)")
    replay.add_argument("--loop", action="store_true", help="start over at the end")
    replay.add_argument("--format", choices=FORMATS, default="noisetail",
                        help="protocol: noisetail (UDP datagrams sent to HOST:PORT), noisetail-tcp, qtm, natnet "
                             "(servers listening on HOST:PORT)")
    replay.add_argument("--host", default="127.0.0.1", help="address (default loopback)")
    replay.add_argument("--port", type=int, default=None,
                        help="port (default: noisetail 9763, qtm 22223, natnet 1510)")
    replay.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    replay.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    replay.add_argument("--shuffle", action="store_true", help="shuffle each frame's points (no slot order)")
    replay.add_argument("--quiet", action="store_true", help="no progress line")
    replay.set_defaults(run=_replay)

    record = sub.add_parser("record", help="write what a live source sends to a take (C3D, TRC, CSV, NPZ)")
    record.add_argument("--source", required=True,
                        help="KIND[:HOST[:PORT]]: noisetail (UDP; HOST = the interface to listen on, default "
                             "loopback), noisetail-tcp, qtm, natnet (HOST = the server)")
    record.add_argument("-o", "--output", required=True, help="take to write (.c3d: millimetres, Z up)")
    record.add_argument("--duration", type=float, default=None, help="seconds to record (default: until Ctrl-C)")
    record.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    record.add_argument("--idle-stop", type=float, default=None,
                        help="stop when the source has been silent this many seconds (after its first frame)")
    record.add_argument("--fps", type=float, default=None, help="frame rate to write (default: measured)")
    record.set_defaults(run=_record)

    solve = sub.add_parser("solve", help="solve a live source headless, printing the status every second")
    solve.add_argument("--source", required=True, help="KIND[:HOST[:PORT]] as for record")
    solve.add_argument("--model", default=None, help="landmark model (.onnx; default the shipped one)")
    solve.add_argument("--duration", type=float, default=None, help="seconds (default: until Ctrl-C)")
    solve.add_argument("--smooth", action="store_true", help="One-Euro smoothing of the pose")
    solve.set_defaults(run=_solve)
