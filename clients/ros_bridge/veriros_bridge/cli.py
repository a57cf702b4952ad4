"""The `veriros-bridge` command (SPEC §9, §12).

    veriros-bridge replay BAG --server URL --token-file FILE --certificate ID [--spool DIR] [--give-up-after S]
    veriros-bridge live --server URL --token-file FILE --certificate ID [--spool DIR]    (needs ROS 2)
    veriros-bridge fetch --server URL --token-file FILE --certificate ID [--spool DIR]   (cache it for later)
    veriros-bridge pending --certificate ID [--spool DIR]                                (what is unsent)
    veriros-bridge config-hash FILE...

The token comes from --token-file FILE (or $VERIROS_TOKEN_FILE), which keeps it out of process lists, else
from --token / $VERIROS_TOKEN.

Exit codes: 0 every tuple acknowledged (live: stopped and drained) and the certificate not revoked or
expired at the end, 1 error (bad recording, a replay that could not read every message, a certificate that
does not verify, a wrongly named message type, ...), 2 usage, 3 the CA refused a batch (4xx; the tuples stay
spooled), 4 gave up after --give-up-after seconds without an acknowledgement, or stopped by SIGTERM/SIGINT
before the spool drained within --drain-timeout (the tuples stay spooled), 5 every tuple was acknowledged
but the certificate's verified status at the end is revoked or expired. `replay` and `live` print one JSON
line on stdout (ok, produced, acknowledged, duplicates, left_in_spool, ledger_head, status, reason, ...).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
from fractions import Fraction
from pathlib import Path
from typing import Any

from veriros_bridge.errors import BridgeError

log = logging.getLogger("veriros.bridge")
DEFAULT_SERVER = "http://127.0.0.1:8080"


def _common(p: argparse.ArgumentParser, *, server: bool = True) -> None:
    if server:
        p.add_argument("--server", default=os.environ.get("VERIROS_SERVER", DEFAULT_SERVER), help="CA base URL")
        p.add_argument("--token", default=os.environ.get("VERIROS_TOKEN"),
                       help="robot token (or $VERIROS_TOKEN); prefer --token-file, which ps cannot show")
        p.add_argument("--token-file", default=os.environ.get("VERIROS_TOKEN_FILE"), metavar="FILE",
                       help="file holding the robot token (or $VERIROS_TOKEN_FILE); wins over --token")
    p.add_argument("--certificate", required=True, metavar="ID", help="certificate id (cert_...)")
    p.add_argument("--spool", default=os.environ.get("VERIROS_SPOOL_DIR", "veriros-spool"), metavar="DIR",
                   help="spool directory (default: $VERIROS_SPOOL_DIR, else ./veriros-spool)")
    p.add_argument("-v", "--verbose", action="store_true", help="log debug detail")
    p.add_argument("-q", "--quiet", action="store_true", help="log warnings and errors only")


def _run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--give-up-after", type=float, metavar="SECONDS",
                   help="stop retrying when nothing was acknowledged for this long (default: retry forever)")
    p.add_argument("--config", action="append", metavar="FILE", help="a launch/parameter file or directory of "
                   "the robot (repeat for each): their config-hash goes into every tuple's config_sha256")
    p.add_argument("--config-sha256", metavar="HEX", help="the robot's config hash, computed elsewhere")
    p.add_argument("--stl-period", action="append", default=[], metavar="[ID=]SECONDS",
                   help="sampling period of stl properties (all, or one by id; default 1 s, RTAMT's default)")
    p.add_argument("--stl-engine", choices=["auto", "streaming", "rtamt"], default="auto",
                   help="STL evaluator (default auto: streaming where it applies, else RTAMT)")
    p.add_argument("--batch-size", type=int, default=500, help="tuples per request (1..1000, default 500)")
    p.add_argument("--spool-sync", choices=["full", "normal"], default="full",
                   help="SQLite synchronous mode of the spool (full survives power loss; default)")
    p.add_argument("--record-delays", action="store_true",
                   help="report message -> 202 delays (p50/p99/max) in the summary (for benchmarks)")
    p.add_argument("--certificate-file", metavar="JWS", help="start offline from this compact JWS ...")
    p.add_argument("--jwks", metavar="FILE", help="... and this JWKS (the CA's /.well-known/jwks.json)")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="veriros-bridge", description="VeriROS robot bridge: ROS 2 -> evidence")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("replay", help="replay a rosbag2 recording (.db3 or .mcap) as evidence")
    p.add_argument("bag", help="bag directory, or a single .db3 / .mcap file")
    _common(p)
    _run_args(p)
    p.add_argument("--rate", type=float, default=0.0,
                   help="replay speed (1 = as recorded; default 0 = as fast as possible)")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("live", help="subscribe to live ROS 2 topics through rclpy")
    _common(p)
    _run_args(p)
    p.add_argument("--no-mission-start", action="store_true",
                   help="mission time 0 is the first message, not a mission_start event")
    p.add_argument("--drain-timeout", type=float, default=10.0,
                   help="seconds to keep sending after a stop signal (default 10)")
    p.add_argument("--status-period", type=float, default=5.0, metavar="SECONDS",
                   help="publish /veriros/status at least this often (default 5; also on every change)")
    p.add_argument("--status-poll", type=float, default=1.0, metavar="SECONDS",
                   help="how often to fetch the signed status from the CA (default 1)")
    p.add_argument("--no-status", action="store_true", help="do not publish /veriros/status")
    p.add_argument("--message-type", action="append", default=[], metavar="TOPIC=TYPE",
                   help="the message type of a topic (pkg/msg/Name), checked against the graph")
    p.add_argument("--discovery-period", type=float, default=0.5, metavar="SECONDS",
                   help="how often to look for topics that appeared (default 0.5)")
    p.set_defaults(func=cmd_live)

    p = sub.add_parser("fetch", help="fetch and verify the certificate into the spool (for offline starts)")
    _common(p)
    p.set_defaults(func=cmd_fetch)

    p = sub.add_parser("pending", help="how many tuples are waiting in the spool")
    _common(p, server=False)
    p.set_defaults(func=cmd_pending)

    p = sub.add_parser("config-hash", help="print the config_sha256 of launch and parameter files")
    p.add_argument("files", nargs="+", metavar="FILE", help="files or directories (order does not matter)")
    p.add_argument("--manifest", action="store_true", help="print the hashed manifest instead of the hash")
    p.set_defaults(func=cmd_config_hash)
    return ap


def _setup_logging(args: argparse.Namespace) -> None:
    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    logging.basicConfig(level=level, stream=sys.stderr, format="%(asctime)s veriros-bridge %(levelname)s: %(message)s")
    logging.getLogger("httpx").setLevel(logging.DEBUG if args.verbose else logging.WARNING)


def _periods(values: list[str]) -> tuple[Fraction, dict[str, Fraction]]:
    """`--stl-period 0.05` (all stl properties) and `--stl-period speed_limit=0.1` (one of them)."""
    default = Fraction(1)
    per: dict[str, Fraction] = {}
    for v in values:
        pid, sep, num = v.rpartition("=")
        try:
            f = Fraction(num)
        except (ValueError, ZeroDivisionError):
            raise BridgeError(f"--stl-period {v!r}: {num!r} is not a number of seconds") from None
        if sep:
            per[pid] = f
        else:
            default = f
    return default, per


def _config_hash(args: argparse.Namespace, bound: str | None) -> str | None:
    from veriros_bridge.confighash import config_sha256

    if args.config and args.config_sha256:
        raise BridgeError("give --config or --config-sha256, not both")
    if args.config:
        own: str | None = config_sha256(args.config)
    elif args.config_sha256:
        own = args.config_sha256.lower()
        if len(own) != 64 or any(ch not in "0123456789abcdef" for ch in own):
            raise BridgeError("--config-sha256 must be 64 hex digits")
    else:
        if bound is not None:
            log.warning("no --config or --config-sha256: sending the certificate's own config_sha256 binding, "
                        "so the CA cannot notice configuration drift on this robot")
        return bound
    if bound is not None and own != bound:
        log.warning("this robot's config_sha256 %s differs from the certificate's binding %s: the CA will "
                    "revoke the certificate (binding_mismatch)", own, bound)
    return own


def _token(args: argparse.Namespace) -> str | None:
    """--token-file (or $VERIROS_TOKEN_FILE) first, then --token / $VERIROS_TOKEN."""
    path = getattr(args, "token_file", None)
    if path:
        try:
            text = Path(path).read_text(encoding="utf-8").strip()
        except (OSError, UnicodeDecodeError) as exc:
            raise BridgeError(f"--token-file {path}: cannot read it: {getattr(exc, 'strerror', None) or exc}") \
                from None
        if not text or any(ch.isspace() for ch in text):
            raise BridgeError(f"--token-file {path}: expected one token on one line")
        return text
    token: str | None = getattr(args, "token", None)
    return token


def _client(args: argparse.Namespace) -> Any:
    from veriros_bridge.client import CAClient

    return CAClient(args.server, _token(args))


def _certificate(args: argparse.Namespace, spool: Any, client: Any) -> Any:
    """The verified certificate view and the JWKS it verified with."""
    from veriros_bridge.client import Backoff
    from veriros_bridge.runner import load_verified_certificate

    jws = jwks = None
    if getattr(args, "certificate_file", None) or getattr(args, "jwks", None):
        if not (args.certificate_file and args.jwks):
            raise BridgeError("--certificate-file and --jwks go together")
        try:
            jws = Path(args.certificate_file).read_text().strip()
            jwks = json.loads(Path(args.jwks).read_text())
        except (OSError, ValueError) as exc:
            raise BridgeError(f"cannot read the certificate or JWKS file: {exc}") from None
    return load_verified_certificate(client, spool, args.certificate, backoff=Backoff(),
                                     give_up_after=getattr(args, "give_up_after", None), jws=jws, jwks=jwks)


def _stop_event() -> threading.Event:
    """SIGINT and SIGTERM set the returned event (the run then stops producing and drains the spool)."""
    stop = threading.Event()

    def handler(sig: int, _frame: Any) -> None:
        if not stop.is_set():
            log.info("%s: stopping; sending what is spooled", signal.Signals(sig).name)
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def _start_status(client: Any, cert: Any, jwks: Any) -> Any:
    """The status tracker, after warning on stderr when the certificate is revoked or superseded already."""
    from veriros_bridge.status import StatusTracker

    tracker = StatusTracker(client, cert.cert_id, jwks)
    st = tracker.poll()
    if st.verified and st.status in ("revoked", "expired"):
        what = "superseded by a newer certificate" if st.reason == "superseded" else f"{st.status} ({st.reason})"
        log.warning("certificate %s is %s: its evidence is still recorded, but it no longer vouches for "
                    "this mission", cert.cert_id, what)
    elif not st.verified:
        log.warning("no verified status for %s at start: %s", cert.cert_id, st.detail)
    return tracker


def _final_status(result: Any, tracker: Any, timeout: float = 10.0) -> None:
    """Wait (bounded) for the CA to evaluate the last tuple, then put its verified status into the result."""
    head = result.ledger_head or {}
    seq = head.get("seq") if isinstance(head, dict) else None
    st = tracker.wait_evaluated(seq if isinstance(seq, int) else None, timeout)
    result.final_status = st.summary()
    if result.exit_code == 0 and st.verified and st.status in ("revoked", "expired"):
        result.exit_code = 5
        result.error = f"certificate {tracker.cert_id} is {st.status} ({st.reason})"
    elif st.verified and st.status == "degraded":
        log.warning("certificate %s is degraded (%s%s)", tracker.cert_id, st.reason,
                    f", property {st.property_id}" if st.property_id else "")
    elif not st.verified:
        log.warning("could not get a verified final status: %s", st.detail)


def _report(result: Any, spool: Any) -> int:
    print(json.dumps(result.summary(), default=str), flush=True)
    if result.exit_code == 0 and not result.left:
        log.info("done: %d tuples spooled this run, %d accepted, %d duplicates; spool empty",
                 result.produced, result.acknowledged, result.duplicates)
    else:
        rng = spool.seq_range()
        log.error("%s; %d tuples left in %s%s", result.error or "stopped", result.left, spool.path,
                  f" (seq {rng[0]}..{rng[1]})" if rng else "")
    code: int = result.exit_code
    return code


def _engine(args: argparse.Namespace, cert: Any, *, await_mission_start: bool, origin_ns: int | None) -> Any:
    from veriros_bridge.engine import EvidenceEngine

    default, per = _periods(args.stl_period)
    unknown = sorted(set(per) - {p.id for p in cert.stl})
    if unknown:
        raise BridgeError(f"--stl-period names {', '.join(unknown)}, which the certificate has no stl property for")
    return EvidenceEngine(cert, config_sha256=_config_hash(args, cert.config_sha256),
                          stl_period=per, default_period=default, stl_engine=args.stl_engine,
                          await_mission_start=await_mission_start, origin_ns=origin_ns)


def cmd_replay(args: argparse.Namespace) -> int:
    from veriros_bridge import runner
    from veriros_bridge.adapters import BagSource, source_id
    from veriros_bridge.events import MISSION_START, resolve_event_map
    from veriros_bridge.spool import Spool

    stop = _stop_event()
    with Spool(args.spool, args.certificate, sync=args.spool_sync) as spool:
        client = _client(args)
        try:
            cert, jwks = _certificate(args, spool, client)
            tracker = _start_status(client, cert, jwks)
            with BagSource(args.bag) as bag:
                starts = {b.ref.topic for b in resolve_event_map(cert.event_map, cert.probabilistic)
                          if b.label == MISSION_START}
                wait = bag.has_messages(starts)
                engine = _engine(args, cert, await_mission_start=wait, origin_ns=bag.start_time)
                settings = {"certificate": cert.cert_id, "config_sha256": engine.config_sha256,
                            "stl_period": args.stl_period, "stl_engine": args.stl_engine}
                cursor = spool.source(source_id(bag.identity, settings), bag.description)
                if cursor.produced:
                    log.info("resuming %s: its first %d tuples are spooled or sent already", bag.path, cursor.produced)
                for pid, info in engine.stats.stl.items():
                    log.info("stl property %s: %s monitor, delay %s samples", pid, info["engine"],
                             info["delay_samples"])
                result = runner.run(spool, client, engine, cursor,
                                    lambda should_stop: bag.messages(engine.topics, rate=args.rate,
                                                                     should_stop=should_stop),
                                    batch_size=args.batch_size, give_up_after=args.give_up_after,
                                    drain_timeout=5.0, stop=stop, record_delays=args.record_delays)
            _final_status(result, tracker)
        finally:
            client.close()
        return _report(result, spool)


def _message_types(values: list[str]) -> dict[str, str]:
    from veriros_bridge.events import check_topic

    out: dict[str, str] = {}
    for v in values:
        topic, sep, type_name = v.partition("=")
        if not sep or not type_name:
            raise BridgeError(f"--message-type {v!r}: expected TOPIC=pkg/msg/Type")
        out[check_topic(topic, "--message-type")] = type_name
    return out


def cmd_live(args: argparse.Namespace) -> int:
    from veriros_bridge import runner
    from veriros_bridge.live import LiveSource, import_message_type, require_rclpy
    from veriros_bridge.spool import Spool
    from veriros_bridge.status import StatusPublisher

    require_rclpy()
    types = _message_types(args.message_type)
    for topic, type_name in types.items():  # a wrongly named type fails before anything is fetched
        import_message_type(type_name, f"--message-type {topic}")
    stop = _stop_event()
    with Spool(args.spool, args.certificate, sync=args.spool_sync) as spool:
        client = _client(args)
        status_client = _client(args)
        publisher = None
        try:
            cert, jwks = _certificate(args, spool, client)
            engine = _engine(args, cert, await_mission_start=not args.no_mission_start, origin_ns=None)
            tracker = _start_status(status_client, cert, jwks)
            with LiveSource(discovery_s=args.discovery_period, message_types=types) as source:
                if not args.no_status:
                    publisher = StatusPublisher(source.node, tracker, robot_id=cert.robot_id,
                                                period=args.status_period, poll_every=args.status_poll)
                    publisher.start()
                cursor = spool.source(source.identity, source.description)
                log.info("live: waiting for %s", ", ".join(sorted(engine.topics)))
                result = runner.run(spool, client, engine, cursor,
                                    lambda should_stop: source.messages(
                                        engine.topics, should_stop=should_stop,
                                        first=engine.mission_start_topics if engine.await_mission_start else None,
                                        on_tick=publisher.flush if publisher is not None else None),
                                    batch_size=args.batch_size, give_up_after=args.give_up_after,
                                    drain_timeout=args.drain_timeout, stop=stop,
                                    record_delays=args.record_delays)
                result.stats["received"] = source.received
                _final_status(result, tracker, timeout=min(10.0, max(1.0, args.drain_timeout)))
                if publisher is not None:
                    publisher.stop()
                    publisher.flush()
                    publisher.publish(tracker.current())  # the final word, latched for late subscribers
        finally:
            if publisher is not None:
                publisher.stop()
            client.close()
            status_client.close()
        return _report(result, spool)


def cmd_fetch(args: argparse.Namespace) -> int:
    from veriros_bridge.client import Backoff, Transient
    from veriros_bridge.runner import load_certificate
    from veriros_bridge.spool import Spool

    with Spool(args.spool, args.certificate) as spool:
        client = _client(args)
        try:
            body = client.get_certificate(args.certificate)
            jwks = client.get_jwks()
        except Transient as exc:
            raise BridgeError(f"cannot fetch the certificate: {exc}") from None
        finally:
            client.close()
        if not isinstance(body.get("jws"), str):
            raise BridgeError(f"GET /v1/certificates/{args.certificate} returned no jws")
        # Verified against the JWKS just fetched, then cached (replacing any older copy).
        cert = load_certificate(None, spool, args.certificate, backoff=Backoff(), give_up_after=None,
                                jws=body.get("jws"), jwks=jwks)
    print(json.dumps({"certificate": cert.cert_id, "robot_id": cert.robot_id, "pta_hash": cert.pta_hash,
                      "properties": [p.id for p in cert.deadlines] + [p.id for p in cert.stl] + list(cert.probabilistic),
                      "spool": str(Path(args.spool).resolve())}))
    return 0


def cmd_pending(args: argparse.Namespace) -> int:
    from veriros_bridge.spool import Spool

    if not (Path(args.spool) / f"{args.certificate}.sqlite").exists():
        print(json.dumps({"certificate": args.certificate, "pending": 0, "seq_range": None,
                          "spool": str(Path(args.spool).resolve() / f"{args.certificate}.sqlite")}))
        return 0
    with Spool(args.spool, args.certificate, read_only=True) as spool:
        rng = spool.seq_range()
        print(json.dumps({"certificate": args.certificate, "pending": spool.count(),
                          "seq_range": list(rng) if rng else None, "spool": str(spool.path)}))
    return 0


def cmd_config_hash(args: argparse.Namespace) -> int:
    from veriros_bridge.confighash import config_sha256, manifest

    print(manifest(args.files), end="") if args.manifest else print(config_sha256(args.files))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if hasattr(args, "verbose"):
        _setup_logging(args)
    else:
        logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    try:
        code: int = args.func(args)
        return code
    except BridgeError as exc:
        print(f"veriros-bridge: {exc.message}", file=sys.stderr)
        return 3 if exc.code == "server_refused" else 4 if exc.code == "gave_up" else 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
