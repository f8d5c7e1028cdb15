"""``asap link``: the surgeme/feedback link's tools.

  keygen    write a new pre-shared key (hex, mode 600)
  relay     a user-space impairing relay between the two ends (delay, jitter, loss, outages)
  selftest  two endpoints on loopback through the relay, impairments on; exit 0 when every
            surgeme arrived exactly once and in order
  bench     codec sizes and speed, loopback latency, feedback CPU, injected-delay accuracy,
            the 10,000-surgeme exactly-once run on the simulated link, optional fuzz run

Delays are one-way and apply in each direction; ``--loss`` hits datagrams (feedback),
``--stream-loss`` the TCP command stream (as retransmission delay); ``--outage T:D`` resets the
connections at T seconds for D seconds (repeatable).
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from dataclasses import asdict
from pathlib import Path

from common.files import atomic_write_json, output_file_problem

def _hostport(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host or "127.0.0.1", int(port)


def _add_impairments(p: argparse.ArgumentParser, *, delay: float, jitter: float, loss: float,
                     outages: list[str] | None) -> None:
    g = p.add_argument_group("impairments (each direction)")
    g.add_argument("--delay", type=float, default=delay, help=f"one-way delay, s (default {delay})")
    g.add_argument("--jitter", type=float, default=jitter, help=f"s.d. of a normal jitter, s (default {jitter})")
    g.add_argument("--delay-trace", type=Path, help="file of recorded one-way delays (s, one per line), replayed in order")
    g.add_argument("--loss", type=float, default=loss, help=f"datagram (feedback) loss probability (default {loss})")
    g.add_argument("--duplicate", type=float, default=0.0, help="datagram duplication probability (default 0)")
    g.add_argument("--stream-loss", type=float, default=0.0,
                   help="TCP chunk loss probability, felt as a retransmission delay (default 0)")
    g.add_argument("--outage", action="append", default=None, metavar="T:D",
                   help="connection reset at T s lasting D s (repeatable; default %s)" % (" ".join(outages or []) or "none"))
    p.set_defaults(default_outages=list(outages or []))
    g.add_argument("--seed", type=int, default=0, help="seed of the impairment draws (default 0)")


def _model(args: argparse.Namespace):
    from pipeline.link.emulator import LinkModel, parse_outage, read_delay_trace

    from pipeline.cli.loop import flag_names

    trace = read_delay_trace(args.delay_trace) if args.delay_trace else ()
    try:
        return LinkModel.symmetric(delay_s=args.delay, jitter_s=args.jitter, loss=args.loss, duplicate=args.duplicate,
                                   stream_loss=args.stream_loss, trace_s=trace,
                                   outages=tuple(parse_outage(o) for o in (args.outage if args.outage is not None
                                                                           else args.default_outages)))
    except ValueError as exc:
        raise ValueError(flag_names(str(exc))) from None


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``link`` and its subcommands to the ``asap`` subparsers."""
    p = sub.add_parser("link", help="the surgeme/feedback link: keygen, relay, selftest, bench",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    lsub = p.add_subparsers(dest="link_command", metavar="SUBCOMMAND")
    lsub.required = True

    k = lsub.add_parser("keygen", help="write a new pre-shared key file (mode 600)")
    k.add_argument("--out", type=Path, required=True, help="key file to create (refuses to overwrite)")
    k.set_defaults(func=_keygen)

    r = lsub.add_parser("relay", help="impairing relay: TCP commands and UDP feedback between the two ends",
                        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    r.add_argument("--listen", type=_hostport, required=True, help="HOST:PORT the operator connects to (TCP)")
    r.add_argument("--to", type=_hostport, required=True, help="HOST:PORT of the robot's command port (TCP)")
    r.add_argument("--udp-listen", type=_hostport, help="HOST:PORT the robot sends feedback to (UDP)")
    r.add_argument("--udp-to", type=_hostport, help="HOST:PORT of the operator's feedback port (UDP)")
    r.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: until Ctrl-C)")
    _add_impairments(r, delay=0.0, jitter=0.0, loss=0.0, outages=None)
    r.set_defaults(func=_relay)

    s = lsub.add_parser("selftest", help="two processes on loopback through the relay; exit 0 if exactly once, in order")
    s.add_argument("--surgemes", type=int, default=200, help="surgemes to send (default 200)")
    s.add_argument("--rate", type=float, default=50.0, help="surgemes per second (default 50)")
    s.add_argument("--feedback-hz", type=float, default=20.0, help="feedback rate (default 20 Hz)")
    s.add_argument("--json", type=Path, help="also write the result as JSON")
    _add_impairments(s, delay=0.5, jitter=0.05, loss=0.3, outages=["2:1"])
    s.set_defaults(func=_selftest)

    b = lsub.add_parser("bench", help="measure the link's goals (see docs/link.md)")
    b.add_argument("--json", type=Path, help="write the results as JSON")
    b.add_argument("--surgemes", type=int, default=10_000, help="surgemes in the simulated exactly-once run")
    b.add_argument("--fuzz", type=int, default=0, metavar="N", help="also run N fuzz inputs per target (e.g. 100000)")
    b.add_argument("--quick", action="store_true", help="shorter live measurements (for a smoke run)")
    b.add_argument("--seed", type=int, default=0, help="seed of the impairment draws (default 0)")
    b.add_argument("--strict", action="store_true", help="exit 1 when a goal is missed (default: report only)")
    b.set_defaults(func=_bench)


def _keygen(args: argparse.Namespace) -> int:
    from pipeline.link.keys import LinkKey, write_key

    try:
        write_key(args.out, LinkKey.generate())
    except FileExistsError:
        print(f"asap link keygen: error: {args.out} exists; pick a new name (keys are never overwritten)", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"asap link keygen: error: cannot write {args.out}: {exc.strerror}", file=sys.stderr)
        return 2
    print(f"asap link keygen: wrote a new 256-bit key to {args.out} (mode 600); give both ends a copy")
    return 0


def _relay(args: argparse.Namespace) -> int:
    import numpy as np

    from pipeline.link.emulator import Relay

    try:
        model = _model(args)
        if (args.udp_listen is None) != (args.udp_to is None):
            raise ValueError("--udp-listen and --udp-to go together")
        if args.duration is not None and not args.duration > 0:
            raise ValueError(f"--duration must be > 0, got {args.duration}")
    except ValueError as exc:
        print(f"asap link relay: error: {exc}", file=sys.stderr)
        return 2

    async def run() -> Relay:
        relay = Relay(model, np.random.default_rng(args.seed), listen=args.listen, target=args.to,
                      udp_listen=args.udp_listen, udp_target=args.udp_to)
        await relay.start()
        print(f"asap link relay: tcp {args.listen[0]}:{relay.tcp_port} -> {args.to[0]}:{args.to[1]}"
              + (f", udp {args.udp_listen[0]}:{relay.udp_port} -> {args.udp_to[0]}:{args.udp_to[1]}" if args.udp_to else "")
              + f"; {model.describe()}; seed {args.seed}", flush=True)
        try:
            if args.duration is None:
                await asyncio.Event().wait()
            else:
                await asyncio.sleep(args.duration)
        finally:
            await relay.close()
        return relay

    try:
        relay = asyncio.run(run())
    except OSError as exc:
        print(f"asap link relay: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("asap link relay: stopped", file=sys.stderr)
        return 0
    print(f"asap link relay: {asdict(relay.stats)}")
    return 0


def _selftest(args: argparse.Namespace) -> int:
    from pipeline.link.selftest import run_selftest

    try:
        model = _model(args)
        if args.surgemes < 1 or not args.rate > 0 or not args.feedback_hz > 0:
            raise ValueError("--surgemes, --rate and --feedback-hz must be positive")
        bad = output_file_problem(args.json, "--json")
        if bad:
            raise ValueError(bad)
    except ValueError as exc:
        print(f"asap link selftest: error: {exc}", file=sys.stderr)
        return 2
    print(f"asap link selftest: injecting {model.describe()}; {args.surgemes} surgemes at {args.rate:g}/s, "
          f"feedback at {args.feedback_hz:g} Hz, seed {args.seed}")
    res = run_selftest(model, seed=args.seed, surgemes=args.surgemes, rate_hz=args.rate, feedback_hz=args.feedback_hz)
    lat, tx, age = res.latency_s, res.transmission_s, res.feedback_age_s
    print(f"  surgemes: {res.sent} sent, {res.delivered} delivered, {res.lost} lost, {res.duplicated} duplicated, "
          f"{res.out_of_order} out of order; {res.operator_stats['resent']} resent after outages, "
          f"{res.robot_stats['duplicates']} duplicates suppressed")
    if lat:
        print(f"  one-way, first send -> delivery: p50 {lat['p50']:.3f} s, p99 {lat['p99']:.3f} s (outage waits included); "
              f"per transmission: p50 {tx['p50']:.3f} s, p99 {tx['p99']:.3f} s")
    if age:
        print(f"  feedback: {res.feedback_received} accepted of {res.relay['datagrams_in']} sent "
              f"({res.relay['datagrams_lost']} lost by the relay), age on arrival p50 {age['p50']:.3f} s, max {age['max']:.3f} s")
    print(f"  relay: {res.relay['connections']} connections, {res.relay['resets']} reset, {res.relay['refused']} refused; "
          f"rejected at the operator: {res.operator_stats['rejected'] or 'none'}; wall {res.wall_s:.1f} s")
    if args.json:
        atomic_write_json(args.json, {**asdict(res), "injected": model.describe(), "seed": args.seed})
    print("asap link selftest: " + ("PASS: every surgeme arrived once and in order" if res.passed else "FAIL"))
    return 0 if res.passed else 1


def _bench(args: argparse.Namespace) -> int:
    from pipeline.link.bench import run_bench

    bad = output_file_problem(args.json, "--json") if args.json is not None and args.json.parent.exists() else None
    if args.surgemes < 1 or args.fuzz < 0 or bad:
        print(f"asap link bench: error: {bad or '--surgemes must be >= 1 and --fuzz >= 0'}", file=sys.stderr)
        return 2
    results = run_bench(surgemes=args.surgemes, fuzz=args.fuzz, quick=args.quick, seed=args.seed)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(args.json, results)
        print(f"asap link bench: wrote {args.json}")
    missed = [g["name"] for g in results["goals"] if not g["met"]]
    if missed:
        print(f"asap link bench: {len(missed)} goal(s) missed: {'; '.join(missed)}")
    return 1 if (missed and args.strict) else 0

