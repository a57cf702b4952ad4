"""The spool (durable, resumable, exactly-once seqs), the HTTP client (retries, 4xx stop) and a full run,
against httpx.MockTransport."""

from __future__ import annotations

import json
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace as NS
from typing import Any

import httpx
import pytest
from veriros_bridge import runner
from veriros_bridge.client import Backoff, CAClient, Transient, with_retries
from veriros_bridge.engine import CertificateView, Evidence, EvidenceEngine
from veriros_bridge.errors import GaveUp, ServerRefused, SpoolError
from veriros_bridge.spool import Spool

from tests.bridge.test_events_engine import payload

S = 1_000_000_000


def ev(i: int) -> Evidence:
    return Evidence(i, f'"t":{i},"property_id":"p","robustness":1,"pta_hash":"h"}}')


def test_spool_assigns_seqs_once_and_resumes_a_source_where_it_stopped(tmp_path: Path) -> None:
    with Spool(tmp_path, "cert_a") as sp:
        cur = sp.source("bag-1")
        assert (cur.produced, cur.seq_offset) == (0, 1)
        cur = sp.append(cur, 0, [ev(0), ev(1), ev(2)])
        assert [p.seq for p in sp.pending(10)] == [1, 2, 3]
        assert json.loads(sp.pending(1)[0].body)["seq"] == 1
        sp.acknowledge([1, 2])
        assert sp.count() == 1 and sp.seq_range() == (3, 3)
    # A new process: the same source resumes after its 3 tuples; a different source takes fresh seqs.
    with Spool(tmp_path, "cert_a") as sp:
        cur = sp.source("bag-1")
        assert (cur.produced, cur.seq_offset) == (3, 1)
        other = sp.source("live-1")
        other = sp.append(other, 0, [ev(0)])
        assert [p.seq for p in sp.pending(10)] == [3, 4]
        cur = sp.source("bag-1")  # bag-1 continues, after live-1's seq
        cur = sp.append(cur, 3, [ev(3)])
        assert [p.seq for p in sp.pending(10)] == [3, 4, 5]
        with pytest.raises(SpoolError, match="out of order"):
            sp.append(cur, 9, [ev(9)])


def test_one_spool_serves_one_bridge(tmp_path: Path) -> None:
    with Spool(tmp_path, "cert_a"), pytest.raises(SpoolError, match="in use by another veriros-bridge"):
        Spool(tmp_path, "cert_a")
    with pytest.raises(SpoolError, match="cannot name a spool file"):
        Spool(tmp_path, "../etc/passwd")


def test_backoff_grows_to_its_cap_and_resets() -> None:
    b = Backoff(initial=0.1, factor=2, cap=1.0, jitter=0)
    assert [b.delay() for _ in range(6)] == [0.1, 0.2, 0.4, 0.8, 1.0, 1.0]
    b.reset()
    assert b.delay() == 0.1


class FakeCA:
    """A scripted CA: answers evidence posts from a list of behaviours, records what arrived."""

    def __init__(self, script: list[Any] | None = None) -> None:
        self.script = list(script or [])
        self.seqs: list[int] = []
        self.requests = 0
        self.lock = threading.Lock()

    def handler(self, request: httpx.Request) -> httpx.Response:
        with self.lock:
            self.requests += 1
            action = self.script.pop(0) if self.script else 202
        if action == "down":
            raise httpx.ConnectError("connection refused", request=request)
        if action != 202:
            return httpx.Response(action, json={"error": {"code": "x", "message": f"scripted {action}"}})
        tuples = json.loads(request.content)["tuples"]
        with self.lock:
            new = [t["seq"] for t in tuples if t["seq"] not in self.seqs]
            self.seqs += new
        return httpx.Response(202, json={"accepted": len(new), "duplicates": len(tuples) - len(new),
                                         "ledger_head": {"seq": len(self.seqs), "hash": "00" * 32}})

    def client(self) -> CAClient:
        return CAClient("http://ca.test", "tok", transport=httpx.MockTransport(self.handler))


def no_sleep(_: float) -> None:
    pass


def test_transient_failures_are_retried_and_4xx_is_final() -> None:
    ca = FakeCA(["down", 503, 429, 202])
    c = ca.client()
    answer = with_retries(lambda: c.post_evidence("cert_a", ['{"seq":1}']), "post", backoff=Backoff(jitter=0),
                          give_up_after=None, sleep=no_sleep)
    assert answer["accepted"] == 1 and ca.requests == 4
    ca = FakeCA([409])
    with pytest.raises(ServerRefused, match="HTTP 409 x: scripted 409") as info:
        with_retries(lambda: ca.client().post_evidence("cert_a", ['{"seq":1}']), "post", backoff=Backoff(),
                     give_up_after=None, sleep=no_sleep)
    assert info.value.status_code == 409 and ca.requests == 1
    ca = FakeCA(["down"] * 1000)
    with pytest.raises(GaveUp, match="gave up after 0.05 s"):
        with_retries(lambda: ca.client().post_evidence("cert_a", ['{"seq":1}']), "post",
                     backoff=Backoff(initial=0.01, cap=0.01), give_up_after=0.05)
    with pytest.raises(Transient):
        FakeCA([500]).client().get_jwks()


def engine(probabilistic: bool = True) -> EvidenceEngine:
    p = payload(probabilistic=[{"id": "perception_fail"}] if probabilistic else None)
    return EvidenceEngine(CertificateView.from_payload(p), config_sha256="a1" * 32)


def trials(n: int, fail_every: int = 10) -> Callable[[Callable[[], bool]], Iterator[tuple[str, int, Any]]]:
    def gen(should_stop: Callable[[], bool]) -> Iterator[tuple[str, int, Any]]:
        yield "/veriros/mission_start", 0, NS()
        for i in range(n):
            if should_stop():
                return
            yield "/perception/ok", (i + 1) * S // 100, NS(data=i % fail_every != 0)
    return gen


def test_a_run_delivers_every_tuple_once_through_outages_and_restarts(tmp_path: Path) -> None:
    ca = FakeCA(["down"] * 5 + [500] + [202] * 3 + ["down"] * 3)
    with Spool(tmp_path, "cert_x") as sp:
        cur = sp.source("bag")
        res = runner.run(sp, ca.client(), engine(), cur, trials(2500), batch_size=400,
                         backoff=Backoff(initial=0.01, cap=0.05))
    assert res.exit_code == 0 and res.left == 0 and res.produced == 2500
    assert sorted(ca.seqs) == list(range(1, 2501)) and res.acknowledged == 2500 and res.duplicates == 0
    # Replaying the same source again produces nothing new and sends nothing.
    with Spool(tmp_path, "cert_x") as sp:
        res = runner.run(sp, ca.client(), engine(), sp.source("bag"), trials(2500))
    assert res.exit_code == 0 and res.produced == 0 and res.stats["skipped_already_spooled"] == 2500


def test_a_4xx_stops_the_run_and_keeps_the_tuples(tmp_path: Path) -> None:
    ca = FakeCA([202, 422])
    with Spool(tmp_path, "cert_x") as sp:
        res = runner.run(sp, ca.client(), engine(), sp.source("bag"), trials(900), batch_size=100)
        assert res.exit_code == 3 and "scripted 422" in (res.error or "")
        assert res.left == sp.count() > 0 and len(ca.seqs) == 100
        assert res.left + len(ca.seqs) == res.produced


def test_give_up_after_leaves_everything_in_the_spool_for_the_next_run(tmp_path: Path) -> None:
    down = FakeCA(["down"] * 100000)
    with Spool(tmp_path, "cert_x") as sp:
        res = runner.run(sp, down.client(), engine(), sp.source("bag"), trials(300), give_up_after=0.3)
        assert res.exit_code == 4 and res.left == 300 and "gave up" in (res.error or "")
    up = FakeCA()
    with Spool(tmp_path, "cert_x") as sp:
        res = runner.run(sp, up.client(), engine(), sp.source("bag"), trials(300))
    assert res.exit_code == 0 and sorted(up.seqs) == list(range(1, 301)) and res.produced == 0


def test_a_run_killed_between_spooling_and_the_ack_resends_and_the_ca_dedups(tmp_path: Path) -> None:
    # Simulate a crash after the CA stored a batch but before the bridge deleted it: the next run resends it.
    ca = FakeCA()
    with Spool(tmp_path, "cert_x") as sp:
        cur = sp.source("bag")
        produced = runner.Producer(sp, engine(), cur)
        produced.feed(trials(50)(lambda: False))
        produced.flush()
        first = sp.pending(20)
        ca.client().post_evidence("cert_x", [p.body for p in first])  # stored by the CA, never acknowledged
    with Spool(tmp_path, "cert_x") as sp:
        res = runner.run(sp, ca.client(), engine(), sp.source("bag"), trials(50))
    assert res.exit_code == 0 and res.duplicates == 20 and sorted(ca.seqs) == list(range(1, 51))


def test_the_certificate_is_verified_before_use_and_cached(tmp_path: Path) -> None:
    bogus = {"id": "cert_x", "jws": "a.b.c", "payload": {}, "status": "valid"}

    def handler(request: httpx.Request) -> httpx.Response:
        if request.url.path.endswith("jwks.json"):
            return httpx.Response(200, json={"keys": []})
        return httpx.Response(200, json=bogus)

    client = CAClient("http://ca.test", "tok", transport=httpx.MockTransport(handler))
    with Spool(tmp_path, "cert_x") as sp:
        with pytest.raises(Exception, match="does not verify"):
            runner.load_certificate(client, sp, "cert_x", backoff=Backoff(), give_up_after=1)
        assert sp.cached_certificate() is None


def test_cli_live_without_ros2_and_pending(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    from veriros_bridge.cli import main

    monkeypatch.setitem(sys.modules, "rclpy", None)  # as on a machine without ROS 2: `import rclpy` fails
    assert main(["live", "--certificate", "cert_x", "--server", "http://127.0.0.1:9", "--spool",
                 str(tmp_path)]) == 1
    assert "live mode needs ROS 2 (rclpy)" in capsys.readouterr().err
    with Spool(tmp_path, "cert_x") as sp:
        sp.append(sp.source("bag"), 0, [ev(0), ev(1)])
    assert main(["pending", "--certificate", "cert_x", "--spool", str(tmp_path)]) == 0
    assert json.loads(capsys.readouterr().out)["pending"] == 2
