"""The transparency log's read API through the ASGI app: checkpoint, key, tiles, bundles, proofs, bad input."""

from __future__ import annotations

import base64
import json
import stat
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.config import Settings
from app.ledger import repository
from app.ledger.hashing import canonical_body
from app.transparency import merkle
from app.transparency.checkpoint import open_checkpoint
from app.transparency.note import Verifier
from app.transparency.store import leaf_data
from app.transparency.tiles import decode_bundle


def _append(client: TestClient, n: int) -> None:
    with client.app.state.engine.begin() as conn:  # type: ignore[attr-defined]
        repository.append(conn, [("evidence", "c-1", canonical_body({"i": i})) for i in range(n)],
                          "2026-12-16T12:00:00.000000Z")


def _publish(client: TestClient) -> None:
    client.app.state.tlog.checkpointer.publish_if_due(force=True)  # type: ignore[attr-defined]


def _leaves(client: TestClient) -> merkle.MemoryTree:
    t = merkle.MemoryTree()
    with client.app.state.read_engine.connect() as conn:  # type: ignore[attr-defined]
        for e in repository.iter_entries(conn):
            t.append(leaf_data(e.seq, e.kind, e.certificate_id, e.body_text, e.recorded_at))
    return t


@pytest.mark.both_databases
def test_key_and_checkpoint_of_a_new_log(client: TestClient, settings: Settings) -> None:
    key = client.get("/v1/log/key")
    assert key.status_code == 200 and key.headers["content-type"].startswith("text/plain")
    v = Verifier.parse(key.text.strip())
    assert v.name.startswith("veriros-ca/") and len(v.name) == len("veriros-ca/") + 16
    assert stat.S_IMODE((Path(settings.data_dir) / "log.key").stat().st_mode) == 0o600
    cp = client.get("/v1/log/checkpoint")
    assert cp.status_code == 200 and cp.headers["content-type"] == "text/plain; charset=utf-8"
    checkpoint, _ = open_checkpoint(cp.text, v)
    assert checkpoint.size == 0 and checkpoint.root_hash == merkle.EMPTY_ROOT


@pytest.mark.both_databases
def test_checkpoint_tiles_and_bundles_agree_with_the_ledger(client: TestClient) -> None:
    _append(client, 300)
    _publish(client)
    mem = _leaves(client)
    v = Verifier.parse(client.get("/v1/log/key").text.strip())
    checkpoint, _ = open_checkpoint(client.get("/v1/log/checkpoint").text, v)
    assert checkpoint.size == 300 and checkpoint.root_hash == merkle.root(mem, 300)
    full = client.get("/v1/log/tile/0/000")
    assert full.status_code == 200 and full.headers["cache-control"] == "public, max-age=31536000, immutable"
    assert full.headers["content-type"] == "application/octet-stream"
    assert full.content == b"".join(mem.leaves[:256])
    part = client.get("/v1/log/tile/0/001.p/44")
    assert part.status_code == 200 and part.content == b"".join(mem.leaves[256:300])
    assert "immutable" not in part.headers["cache-control"]
    assert client.get("/v1/log/tile/1/000.p/1").content == mem.node(8, 0)
    bundle = client.get("/v1/log/tile/entries/001.p/44")
    assert [merkle.leaf_hash(e) for e in decode_bundle(bundle.content)] == mem.leaves[256:300]


@pytest.mark.both_databases
def test_proofs_verify_against_the_checkpoint(client: TestClient) -> None:
    _append(client, 40)
    _publish(client)
    mem = _leaves(client)
    r = client.get("/v1/log/proof/inclusion", params={"index": 7, "size": 40})
    assert r.status_code == 200
    body = r.json()
    assert body["index"] == 7 and body["size"] == 40
    assert [base64.b64decode(h) for h in body["hashes"]] == merkle.inclusion_proof(mem, 7, 40)
    c = client.get("/v1/log/proof/consistency", params={"from": 13, "to": 40}).json()
    assert c["from"] == 13 and c["to"] == 40
    assert [base64.b64decode(h) for h in c["hashes"]] == merkle.consistency_proof(mem, 13, 40)


@pytest.mark.parametrize("path,status,field", [
    ("0/001", 404, "index"),            # beyond the published tree
    ("0/000.p/41", 404, "index"),       # wider than the published partial tile
    ("00/000", 422, "level"),
    ("0/1", 422, "index"),
    ("0/000.p/0", 422, "width"),
    ("entries/x000/001", 422, "index"),
])
def test_bad_tile_paths(client: TestClient, path: str, status: int, field: str) -> None:
    _append(client, 40)
    _publish(client)
    r = client.get(f"/v1/log/tile/{path}")
    assert r.status_code == status
    assert r.json()["error"]["field"] == field


@pytest.mark.parametrize("url,field", [
    ("/v1/log/proof/inclusion?size=3", "index"),
    ("/v1/log/proof/inclusion?index=-1&size=3", "index"),
    ("/v1/log/proof/inclusion?index=1.5&size=3", "index"),
    ("/v1/log/proof/inclusion?index=3&size=3", "index"),
    ("/v1/log/proof/inclusion?index=0&size=0", "size"),
    ("/v1/log/proof/inclusion?index=0&size=41", "size"),
    ("/v1/log/proof/inclusion?index=0&size=99999999999999999999999", "size"),
    ("/v1/log/proof/consistency?from=5&to=3", "from"),
    ("/v1/log/proof/consistency?from=1&to=41", "to"),
    ("/v1/log/proof/consistency?from=x&to=3", "from"),
    ("/v1/log/proof/consistency?from=1", "to"),
])
def test_bad_proof_parameters_are_422_naming_the_field(client: TestClient, url: str, field: str) -> None:
    _append(client, 40)
    _publish(client)
    r = client.get(url)
    assert r.status_code == 422
    assert r.json()["error"]["field"] == field


def test_the_read_api_needs_no_token_and_ignores_a_bad_one(client: TestClient) -> None:
    r = client.get("/v1/log/checkpoint", headers={"Authorization": "Bearer nonsense"})
    assert r.status_code == 200


@pytest.mark.both_databases
def test_an_entry_too_long_for_an_entry_bundle_is_refused_at_ingestion(client: TestClient, auth: Any) -> None:
    r = client.post("/v1/admissions", content=json.dumps({"robot_id": "amr-1", "jobs": [
        {"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}]}),
        headers={**auth("fleet"), "Content-Type": "application/json"})
    cert = r.json()["certificate"]
    robot = {**auth("robot", "amr-1"), "Content-Type": "application/json"}

    def post(diag_text: str, seq: int) -> Any:
        t = {"seq": seq, "t": 1, "property_id": "leg_deadlines", "job_id": "leg-1", "robustness": 1,
             "pta_hash": cert["payload"]["pta"]["hash"], "diag": {"note": diag_text}}
        return client.post(f"/v1/certificates/{cert['id']}/evidence", content=json.dumps({"tuples": [t]}),
                           headers=robot)

    big = post("\u00e9" * 40_000, 1)  # 40 000 characters, 80 000 bytes in UTF-8
    assert big.status_code == 422 and big.json()["error"]["field"] == "tuples[0].diag"
    ok = post("\u00e9" * 30_000, 2)
    assert ok.status_code == 202
    seq = ok.json()["ledger_head"]["seq"]
    _publish(client)
    bundle = client.get(f"/v1/log/tile/entries/000.p/{seq}")
    assert bundle.status_code == 200
    assert len(decode_bundle(bundle.content)[-1]) > 60_000


@pytest.mark.both_databases
def test_readiness_and_metrics_report_the_checkpoint(client: TestClient) -> None:
    _append(client, 3)
    _publish(client)
    tlog = client.app.state.tlog  # type: ignore[attr-defined]
    check = tlog.checkpoint_check()
    assert check.ok and check.detail["checkpoint_size"] == 3 == check.detail["tree_size"]
    assert tlog.witness_check().ok
    text = client.get("/metrics").text
    assert "veriros_log_checkpoint_size 3.0" in text and "veriros_log_tree_size 3.0" in text


def test_an_unreachable_witness_is_counted_and_fails_readiness(settings: Settings) -> None:
    from app.main import create_app
    from app.transparency.note import ALG_COSIGNATURE_V1, Signer

    witness = Signer.generate("witness.example/w1", ALG_COSIGNATURE_V1)
    app = create_app(settings.model_copy(update={"witnesses": f"http://127.0.0.1:9 {witness.verifier.vkey}"}))
    with TestClient(app, base_url="http://127.0.0.1") as c:
        _append(c, 2)
        _publish(c)
        check = c.app.state.tlog.witness_check()  # type: ignore[attr-defined]
        assert not check.ok and check.detail["witness_refusals"] >= 1
        assert 'veriros_witness_refusals_total{kind="error",witness="witness.example/w1"}' in c.get("/metrics").text
        assert c.get("/v1/log/checkpoint").status_code == 200  # the CA keeps publishing without the witness
