"""The CA's witness client against real `Witness` objects behind an in-memory HTTP transport."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest
from prometheus_client import CollectorRegistry

from app.transparency.checkpoint import Checkpoint, sign_checkpoint
from app.transparency.note import ALG_COSIGNATURE_V1, Signer, open_note, sign_note
from app.transparency.submit import WitnessConfig, WitnessConfigError, WitnessSubmitter, parse_witnesses
from app.transparency.witness import Witness, WitnessStore, load_or_create_key
from tests.unit.transparency.naivetree import consistency, mth

ORIGIN = "veriros-ca/submit-test"


class Log:
    """A log kept as a plain list of leaves; its proofs come from the naive tree."""

    def __init__(self) -> None:
        self.key = Signer.generate(ORIGIN)
        self.leaves: list[bytes] = []
        self.proof_calls: list[tuple[int, int]] = []

    def grow(self, n: int, tag: str = "") -> str:
        self.leaves += [f"entry {len(self.leaves) + i}{tag}".encode() for i in range(n)]
        return self.note()

    def note(self) -> str:
        return sign_checkpoint(Checkpoint(ORIGIN, len(self.leaves), mth(self.leaves)), self.key)

    def proof(self, old: int, new: int) -> list[bytes]:
        self.proof_calls.append((old, new))
        return consistency(old, self.leaves[:new])


class Network:
    """Witnesses by host name; a host in `down` refuses connections."""

    def __init__(self) -> None:
        self.witnesses: dict[str, Witness] = {}
        self.down: set[str] = set()
        self.override: dict[str, httpx.Response] = {}

    def handler(self, request: httpx.Request) -> httpx.Response:
        host = request.url.host
        if host in self.down:
            raise httpx.ConnectError("connection refused", request=request)
        if host in self.override:
            return self.override[host]
        assert request.url.path == "/add-checkpoint"
        a = self.witnesses[host].add_checkpoint(request.content)
        return httpx.Response(a.status, content=a.body, headers={"content-type": a.content_type})


@pytest.fixture()
def log() -> Log:
    return Log()


@pytest.fixture()
def net() -> Network:
    return Network()


def add_witness(net: Network, tmp_path: Path, host: str, log: Log) -> WitnessConfig:
    w = Witness(WitnessStore(tmp_path / f"{host}.db"), load_or_create_key(tmp_path / host), [log.key.verifier])
    net.witnesses[host] = w
    return parse_witnesses(f"http://{host}:9000 {w.vkey}")[0]


def submitter(net: Network, configs: list[WitnessConfig], **kw: object) -> WitnessSubmitter:
    return WitnessSubmitter(configs, client=httpx.Client(transport=httpx.MockTransport(net.handler)), **kw)  # type: ignore[arg-type]


def test_two_witnesses_cosign_and_the_cosignatures_verify(tmp_path: Path, log: Log, net: Network) -> None:
    configs = [add_witness(net, tmp_path, "w1", log), add_witness(net, tmp_path, "w2", log)]
    sub = submitter(net, configs)
    res = sub.submit(log.grow(5), log.proof)
    assert res.cosigned_by == [configs[0].name, configs[1].name] and not res.refused
    opened = open_note(res.note, [log.key.verifier, *(c.verifier for c in configs)])
    assert len(opened.verified) == 3
    res = sub.submit(log.grow(7), log.proof)
    assert len(open_note(res.note, [log.key.verifier, *(c.verifier for c in configs)]).verified) == 3
    assert (5, 12) in log.proof_calls
    assert [s["size"] for s in sub.status()] == [12, 12]
    assert sub.refusals_total == 0


def test_after_a_restart_the_client_follows_the_witnesses_size(tmp_path: Path, log: Log, net: Network) -> None:
    configs = [add_witness(net, tmp_path, "w1", log)]
    submitter(net, configs).submit(log.grow(9), log.proof)
    fresh = submitter(net, configs)  # a restarted CA knows nothing of the witness
    res = fresh.submit(log.grow(4), log.proof)
    assert res.cosigned_by == [configs[0].name]
    assert log.proof_calls[-1] == (9, 13)


def test_a_rolled_back_log_gets_no_cosignature_and_the_refusal_is_counted(tmp_path: Path, log: Log,
                                                                           net: Network) -> None:
    configs = [add_witness(net, tmp_path, "w1", log)]
    registry = CollectorRegistry()
    sub = submitter(net, configs, registry=registry)
    sub.submit(log.grow(10), log.proof)
    del log.leaves[6:]  # the database was replaced by an older copy
    restarted = WitnessSubmitter(configs, client=httpx.Client(transport=httpx.MockTransport(net.handler)),
                                 registry=CollectorRegistry())
    res = restarted.submit(log.note(), log.proof)
    assert res.cosigned_by == [] and "rolled back" in res.refused[0][1]
    assert len(open_note(res.note, [log.key.verifier, configs[0].verifier]).verified) == 1
    assert restarted.refusals_total == 1
    [state] = restarted.status()
    assert state["refusals"] == 1 and "rolled back" in state["last_problem"]
    # Growing the old copy past the witness's size is a fork: refused as well.
    res = restarted.submit(log.grow(8, tag=" forked"), log.proof)
    assert res.cosigned_by == [] and "HTTP 422" in res.refused[0][1]
    assert restarted.refusals_total == 2
    sub.close()


def test_metrics_count_refusals_by_witness(tmp_path: Path, log: Log, net: Network) -> None:
    configs = [add_witness(net, tmp_path, "w1", log)]
    registry = CollectorRegistry()
    sub = submitter(net, configs, registry=registry)
    net.down.add("w1")
    sub.submit(log.grow(3), log.proof)
    assert registry.get_sample_value("veriros_witness_refusals_total",
                                     {"witness": configs[0].name, "kind": "error"}) == 1
    net.down.clear()
    sub.submit(log.grow(1), log.proof)
    assert registry.get_sample_value("veriros_witness_cosigned_size", {"witness": configs[0].name}) == 4


def test_one_witness_down_does_not_stop_the_others(tmp_path: Path, log: Log, net: Network) -> None:
    configs = [add_witness(net, tmp_path, "w1", log), add_witness(net, tmp_path, "w2", log)]
    net.down.add("w1")
    sub = submitter(net, configs)
    res = sub.submit(log.grow(2), log.proof)
    assert res.cosigned_by == [configs[1].name]
    assert "unreachable" in res.refused[0][1]
    assert sub.status()[0]["errors"] == 1 and sub.status()[0]["refusals"] == 0


def test_an_answer_that_is_not_the_witnesses_cosignature_is_dropped(tmp_path: Path, log: Log, net: Network) -> None:
    configs = [add_witness(net, tmp_path, "w1", log)]
    impostor = Signer.generate(configs[0].name, ALG_COSIGNATURE_V1)  # the witness's name, another key
    note = log.grow(3)
    forged = sign_note(Checkpoint(ORIGIN, 3, mth(log.leaves)).body, impostor).split("\n\n", 1)[1]
    net.override["w1"] = httpx.Response(200, text=forged)
    res = submitter(net, configs).submit(note, log.proof)
    assert res.cosigned_by == [] and "not a valid cosignature" in res.refused[0][1]
    assert res.note == note
    net.override["w1"] = httpx.Response(200, text="garbage\n")
    assert submitter(net, configs).submit(note, log.proof).cosigned_by == []


def test_no_witnesses_means_the_note_is_served_as_it_is(log: Log) -> None:
    note = log.grow(1)
    assert WitnessSubmitter([]).submit(note, log.proof).note == note


@pytest.mark.parametrize(("text", "message"), [
    ("http://a:1", "expected 'URL VKEY'"),
    ("ftp://a:1 x+00000000+AAAA", "not an http"),
    ("http://a:1 not-a-key", "witness key"),
])
def test_malformed_witness_settings_name_the_entry(text: str, message: str) -> None:
    with pytest.raises(WitnessConfigError, match=message):
        parse_witnesses(text)


def test_witness_settings_parse(tmp_path: Path, log: Log) -> None:
    k1, k2 = load_or_create_key(tmp_path / "a"), load_or_create_key(tmp_path / "b")
    configs = parse_witnesses(f" http://a:1/ {k1.verifier.vkey} ; https://b {k2.verifier.vkey};")
    assert [(c.url, c.verifier) for c in configs] == [("http://a:1", k1.verifier), ("https://b", k2.verifier)]
    assert parse_witnesses("") == [] and parse_witnesses(None) == []
    with pytest.raises(WitnessConfigError, match="type 0x04"):
        parse_witnesses(f"http://a {log.key.verifier.vkey}")
    with pytest.raises(WitnessConfigError, match="listed twice"):
        parse_witnesses(f"http://a {k1.verifier.vkey};http://b {k1.verifier.vkey}")
