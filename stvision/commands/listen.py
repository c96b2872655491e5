"""`stvision listen`: receive the UDP feedback stream into CSV, with loss and latency stats."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from stvision.cli_options import deprecated_alias
from stvision.outputs import add_force_argument
from stvision.records import RECEIVED_COLUMNS
from stvision.stream_guard import DEFAULT_LIMITS
from stvision.validate import arg_float

HELP = "receive the UDP feedback stream into CSV"
DESCRIPTION = (
    "Bind udp://HOST:PORT (loopback by default), decode stvision feedback datagrams and "
    "write one CSV row per frame and target: the result columns plus seq and latency_ms "
    "(receive time minus the frame's capture time; meaningful when publisher and listener "
    "share a host). Foreign or malformed datagrams are ignored and counted; so are datagrams "
    "from another sender than --from (default: the first one, pinned), of another session "
    "while the current one is live, with an old sequence number (replays), without a CRC, or "
    "(with --key-file) without a valid HMAC tag; implausible values are written invalid. Stops "
    "at the current session's end of stream, after --duration-s seconds, or on Ctrl-C/SIGTERM, "
    "and prints loss and latency statistics. The CSV is written as OUTPUT.part and renamed at "
    "the end; an existing OUTPUT needs --force."
)

__all__ = [
    "HELP",
    "DESCRIPTION",
    "add_arguments",
    "add_receiver_arguments",
    "receiver_options",
    "run",
]

COLUMNS = RECEIVED_COLUMNS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("url", help="address to bind, udp://HOST:PORT (e.g. udp://127.0.0.1:9870)")
    parser.add_argument(
        "-o", "--output", type=Path, required=True, help="received CSV", metavar="CSV"
    )
    parser.add_argument(
        "--duration-s",
        dest="duration",
        type=arg_float(0, 1e7, lo_open=True, unit="s"),
        default=None,
        metavar="S",
        help="stop after S s",
    )
    deprecated_alias(parser, "--duration", "--duration-s")
    parser.add_argument(
        "--targets",
        type=Path,
        default=None,
        help="targets file, to name targets (else target<i>)",
        metavar="TARGETS.yaml",
    )
    parser.add_argument(
        "--keep-listening",
        action="store_true",
        help="do not stop at the end-of-stream datagram (wait for a new stream)",
    )
    parser.add_argument(
        "--idle-timeout-s",
        dest="idle_timeout",
        type=arg_float(0, 1e7, lo_open=True, unit="s"),
        default=None,
        metavar="S",
        help="stop when nothing arrived for S s (after the first datagram)",
    )
    deprecated_alias(parser, "--idle-timeout", "--idle-timeout-s")
    add_receiver_arguments(parser)
    add_force_argument(parser)


def add_receiver_arguments(parser: argparse.ArgumentParser) -> None:
    """The receiver's filter options (also used by ``stvision control``)."""
    g = parser.add_argument_group("what is accepted (see docs/live.md, security)")
    g.add_argument(
        "--from",
        dest="sender",
        default=None,
        metavar="HOST[:PORT]",
        help="accept datagrams only from this sender (no PORT: any port of HOST); default: "
        "the first sender is pinned",
    )
    g.add_argument(
        "--key-file",
        type=Path,
        default=None,
        metavar="KEY",
        help="shared key file: accept only datagrams with a valid HMAC-SHA256 tag",
    )
    g.add_argument(
        "--allow-no-crc",
        action="store_true",
        help="accept datagrams without a CRC (publishers that do not compute one)",
    )
    g.add_argument(
        "--max-x-mm",
        type=arg_float(0, 1e9, lo_open=True, unit="mm"),
        default=DEFAULT_LIMITS.x_mm,
        help="plausibility limit of |x|, |y| of every target: beyond it a value is invalid",
        metavar="MM",
    )
    g.add_argument(
        "--max-v-mm-s",
        type=arg_float(0, 1e9, lo_open=True, unit="mm/s"),
        default=DEFAULT_LIMITS.v_mm_s,
        help="limit of |vx|, |vy|",
        metavar="MM_S",
    )
    g.add_argument(
        "--max-a-mm-s2",
        type=arg_float(0, 1e12, lo_open=True, unit="mm/s2"),
        default=DEFAULT_LIMITS.a_mm_s2,
        help="limit of |ax|, |ay|",
        metavar="MM_S2",
    )
    g.add_argument(
        "--limit",
        action="append",
        default=[],
        metavar="NAME:X_MM:V_MM_S:A_MM_S2",
        help="limits of one target (repeatable; NAME as in the targets file, or target<i>)",
    )


def receiver_options(args: argparse.Namespace) -> dict:
    """Keyword arguments of :class:`~stvision.feedback_client.FeedbackReceiver` from the
    options of :func:`add_receiver_arguments`."""
    from stvision.errors import InputError
    from stvision.protocol import load_key
    from stvision.stream_guard import Limits, parse_limit

    for name in ("max_x_mm", "max_v_mm_s", "max_a_mm_s2"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise InputError(f"--{name.replace('_', '-')} must be finite and > 0, got {v}")
    return {
        "sender": args.sender,
        "key": load_key(args.key_file) if args.key_file is not None else None,
        "require_crc": not args.allow_no_crc,
        "limits": Limits(args.max_x_mm, args.max_v_mm_s, args.max_a_mm_s2),
        "per_target": dict(parse_limit(t) for t in args.limit),
    }


def _fmt(x: float) -> str:
    return "" if x != x else repr(float(x))


def run(args: argparse.Namespace) -> int:
    import sys
    import time

    from stvision.errors import InputError
    from stvision.feedback_client import FeedbackReceiver
    from stvision.outputs import AtomicFile, check_outputs
    from stvision.protocol import name_hash
    from stvision.sinks.csv import csv_field

    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise InputError("--duration-s must be finite and positive")
    check_outputs({"-o": args.output}, inputs=[args.targets, args.key_file], force=args.force)
    rx_kw = receiver_options(args)
    names: list[str] = []
    if args.targets is not None:
        from stvision.targets import load_targets

        names = [t.name for t in load_targets(args.targets).targets]
    hashes = {name_hash(n): n for n in names}
    rows = 0
    t_start = time.monotonic()
    last_rx = None
    with FeedbackReceiver(args.url, **rx_kw) as rx:
        # the CSV is written as OUTPUT.part and renamed when the run ends (also on Ctrl-C)
        out = AtomicFile(args.output, "w", part=True)
        try:
            host, port = rx.address
            print(f"listening on udp://{host}:{port} ...", file=sys.stderr, flush=True)
            out.write(",".join(COLUMNS) + "\n")
            t_flush = time.monotonic()
            try:
                while True:
                    now = time.monotonic()
                    if args.duration is not None and now - t_start >= args.duration:
                        break
                    if args.idle_timeout is not None and last_rx is not None:
                        if now - last_rx >= args.idle_timeout:
                            break
                    got = rx.recv(timeout_s=0.1)
                    if got is None:
                        continue
                    dg, t_rx = got
                    last_rx = time.monotonic()
                    if dg.end_of_stream:  # only the current session's, in sequence
                        if not args.keep_listening:
                            break
                        continue
                    lat = (t_rx - dg.t_capture_ns) * 1e-6 if dg.t_capture_ns else float("nan")
                    for r in dg.targets:
                        name = csv_field(hashes.get(r.name_hash) or f"target{r.index}")
                        out.write(
                            f"{dg.frame},{_fmt(dg.t_s)},{name},{_fmt(r.x_mm)},{_fmt(r.y_mm)},"
                            f"{_fmt(r.vx_mm_s)},{_fmt(r.vy_mm_s)},{_fmt(r.ax_mm_s2)},"
                            f"{_fmt(r.ay_mm_s2)},{1 if r.valid else 0},{dg.seq},{_fmt(lat)}\n"
                        )
                        rows += 1
                    if last_rx - t_flush > 0.25:
                        out.flush()
                        t_flush = last_rx
            except KeyboardInterrupt:
                print("interrupted", file=sys.stderr)
            out.commit()
        finally:
            out.abort()  # no-op after a commit; removes OUTPUT.part after a failure
        st = rx.stats
    lat = st.latency_summary()
    print(
        f"{st.received - st.end_of_stream} datagrams ({rows} rows) -> {args.output}"
        f"{' + end of stream' if st.end_of_stream else ''}; {st.sessions} session(s); lost "
        f"{st.lost} ({st.loss_pct:.2f} %); ignored {st.foreign} foreign and {st.malformed} "
        f"malformed; {st.rejected_text()}; latency (receive - capture) "
        f"median {lat['median']:.3f} ms, p99 {lat['p99']:.3f} ms, max {lat['max']:.3f} ms"
    )
    return 0
