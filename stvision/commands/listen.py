"""`stvision listen`: receive the UDP feedback stream into CSV, with loss and latency stats."""

from __future__ import annotations

import argparse
from pathlib import Path

from stvision.records import RECEIVED_COLUMNS

HELP = "receive the UDP feedback stream into CSV"
DESCRIPTION = (
    "Bind udp://HOST:PORT (loopback by default), decode stvision feedback datagrams and "
    "write one CSV row per frame and target: the result columns plus seq and latency_ms "
    "(receive time minus the frame's capture time; meaningful when publisher and listener "
    "share a host). Foreign or malformed datagrams are ignored and counted. Stops at the "
    "end of the stream, after --duration seconds, or on Ctrl-C, and prints loss and "
    "latency statistics."
)

__all__ = ["HELP", "DESCRIPTION", "add_arguments", "run"]

COLUMNS = RECEIVED_COLUMNS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("url", help="address to bind, udp://HOST:PORT (e.g. udp://127.0.0.1:9870)")
    parser.add_argument("-o", "--output", type=Path, required=True, help="received CSV")
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S s")
    parser.add_argument(
        "--targets", type=Path, default=None, help="targets file, to name targets (else target<i>)"
    )
    parser.add_argument(
        "--keep-listening",
        action="store_true",
        help="do not stop at the end-of-stream datagram (wait for a new stream)",
    )
    parser.add_argument(
        "--idle-timeout",
        type=float,
        default=None,
        metavar="S",
        help="stop when nothing arrived for S s (after the first datagram)",
    )


def _fmt(x: float) -> str:
    return "" if x != x else repr(float(x))


def run(args: argparse.Namespace) -> int:
    import sys
    import time

    from stvision.errors import InputError
    from stvision.feedback_client import FeedbackReceiver
    from stvision.protocol import name_hash

    if args.duration is not None and args.duration <= 0:
        raise InputError("--duration must be positive")
    names: list[str] = []
    if args.targets is not None:
        from stvision.targets import load_targets

        names = [t.name for t in load_targets(args.targets).targets]
    hashes = {name_hash(n): n for n in names}
    try:
        out = open(args.output, "w", newline="")
    except OSError as exc:
        raise InputError(f"cannot write {args.output}: {exc.strerror}") from None
    rows = 0
    t_start = time.monotonic()
    last_rx = None
    with out, FeedbackReceiver(args.url) as rx:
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
                if dg.end_of_stream:
                    if not args.keep_listening:
                        break
                    continue
                lat = (t_rx - dg.t_capture_ns) * 1e-6 if dg.t_capture_ns else float("nan")
                for r in dg.targets:
                    name = hashes.get(r.name_hash) or f"target{r.index}"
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
        st = rx.stats
    lat = st.latency_summary()
    print(
        f"{st.received - st.end_of_stream} datagrams ({rows} rows) -> {args.output}"
        f"{' + end of stream' if st.end_of_stream else ''}; lost {st.lost} "
        f"({st.loss_pct:.2f} %), late/duplicate {st.duplicate_or_late}, ignored "
        f"{st.foreign} foreign and {st.malformed} malformed; latency (receive - capture) "
        f"median {lat['median']:.3f} ms, p99 {lat['p99']:.3f} ms, max {lat['max']:.3f} ms"
    )
    return 0
