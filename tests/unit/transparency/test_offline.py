"""The offline check of a status document's or certificate's `log` proof, on the real CA's entries."""

from __future__ import annotations

import base64
from typing import Any

import pytest

from app.errors import VerificationFailed
from app.transparency.checkpoint import Checkpoint, sign_checkpoint
from app.transparency.note import ALG_COSIGNATURE_V1, Signature, Signer, add_signature_lines
from app.transparency.offline import check_log
from tests.unit.transparency.naivetree import mth, path
from tests.unit.transparency.staticlog import CA

LOG_KEY = Signer.generate("veriros-ca/offline-test")
WITNESS = Signer.generate("w.example/offline", ALG_COSIGNATURE_V1)


def log_for(ca: CA, seq: int, *, cosign: bool = False, key: Signer = LOG_KEY) -> dict[str, Any]:
    note = sign_checkpoint(Checkpoint(key.name, len(ca.leaves), mth(ca.leaves)), key)
    if cosign:
        text = note.split("\n\n")[0] + "\n"
        note = add_signature_lines(note, Signature(WITNESS.name, WITNESS.key_id, WITNESS.sign(text.encode())).line)
    return {"checkpoint": note, "entry_seq": seq, "entry": ca.leaves[seq - 1].decode(),
            "inclusion": [base64.b64encode(h).decode() for h in path(seq - 1, ca.leaves)]}


def entry(ca: CA, kind: str, **body: Any) -> dict[str, Any]:
    return next(e for e in ca.entries if e["kind"] == kind and all(e["body"].get(k) == v for k, v in body.items()))


def status_of(e: dict[str, Any], **override: Any) -> dict[str, Any]:
    return {"certificate_id": e["certificate_id"], "status": e["body"]["status"], "reason": e["body"]["reason"],
            "property_id": e["body"]["property_id"], **override}


def test_a_status_documents_log_proof_verifies(ca: CA) -> None:
    e = entry(ca, "status", status="degraded")
    got = check_log(log_for(ca, e["seq"], cosign=True), LOG_KEY.verifier, witnesses=[WITNESS.verifier],
                    min_witnesses=1, certificate_id=e["certificate_id"], status=status_of(e))
    assert got["entry_seq"] == e["seq"] and got["size"] == len(ca.leaves) and got["witnesses"] == [WITNESS.name]


def test_an_altered_inclusion_proof_fails(ca: CA) -> None:
    e = entry(ca, "revocation", reason="manual")
    log = log_for(ca, e["seq"])
    raw = bytearray(base64.b64decode(log["inclusion"][0]))
    raw[0] ^= 1
    log["inclusion"][0] = base64.b64encode(bytes(raw)).decode()
    with pytest.raises(VerificationFailed, match="log inclusion proof"):
        check_log(log, LOG_KEY.verifier, certificate_id=e["certificate_id"], status=status_of(e))
    with pytest.raises(VerificationFailed, match="log inclusion proof"):
        check_log({**log_for(ca, e["seq"]), "inclusion": log["inclusion"][1:]}, LOG_KEY.verifier)


def test_the_entry_must_be_the_one_behind_the_document(ca: CA) -> None:
    e = entry(ca, "status", status="degraded")
    with pytest.raises(VerificationFailed, match="the status document's status is 'valid'"):
        check_log(log_for(ca, e["seq"]), LOG_KEY.verifier, certificate_id=e["certificate_id"],
                  status=status_of(e, status="valid"))
    with pytest.raises(VerificationFailed, match="is about"):
        check_log(log_for(ca, e["seq"]), LOG_KEY.verifier, certificate_id="cert_other", status=status_of(e))
    moved = {**log_for(ca, e["seq"]), "entry_seq": e["seq"] + 1}
    with pytest.raises(VerificationFailed, match="log.entry"):
        check_log(moved, LOG_KEY.verifier, status=status_of(e))


def test_an_unchanged_certificate_points_at_its_admission(ca: CA) -> None:
    a = ca.entries[0]
    check_log(log_for(ca, a["seq"]), LOG_KEY.verifier, certificate_id=a["certificate_id"],
              status={"status": "valid", "reason": None, "property_id": None})
    with pytest.raises(VerificationFailed, match="its log entry is the admission"):
        check_log(log_for(ca, a["seq"]), LOG_KEY.verifier, status={"status": "revoked"})


def test_an_expired_status_never_hides_a_revocation(ca: CA) -> None:
    e = entry(ca, "revocation", reason="manual")
    with pytest.raises(VerificationFailed, match="expired, but its log entry revoked"):
        check_log(log_for(ca, e["seq"]), LOG_KEY.verifier, status={"status": "expired"})


def test_a_certificate_answer_carries_its_admission(ca: CA) -> None:
    a = ca.entries[0]
    jws = ca.client.get(f"/v1/certificates/{a['certificate_id']}",
                        headers={"Authorization": f"Bearer {ca.auditor}"}).json()["jws"]
    check_log(log_for(ca, a["seq"]), LOG_KEY.verifier, certificate_id=a["certificate_id"], certificate_jws=jws)
    with pytest.raises(VerificationFailed, match="admits another certificate"):
        check_log(log_for(ca, a["seq"]), LOG_KEY.verifier, certificate_jws=jws + "x")
    with pytest.raises(VerificationFailed, match="not the certificate's admission"):
        check_log(log_for(ca, 4), LOG_KEY.verifier, certificate_jws=jws)


def test_signatures_and_witnesses(ca: CA) -> None:
    other = Signer.generate(LOG_KEY.name)
    with pytest.raises(VerificationFailed, match="log checkpoint"):
        check_log(log_for(ca, 1, key=other), LOG_KEY.verifier)
    with pytest.raises(VerificationFailed, match="fewer than --min-witnesses 1"):
        check_log(log_for(ca, 1), LOG_KEY.verifier, witnesses=[WITNESS.verifier], min_witnesses=1)


@pytest.mark.parametrize(("change", "message"), [
    ({"entry": None}, "log.entry .* is missing"), ({"entry_seq": "1"}, "log.entry_seq"),
    ({"inclusion": ["***"]}, "not base64"), ({"entry_seq": 10_000}, "not in the checkpoint's tree"),
    ({"checkpoint": "garbage"}, "log checkpoint"),
])
def test_malformed_log_objects_fail_naming_the_field(ca: CA, change: dict[str, Any], message: str) -> None:
    with pytest.raises(VerificationFailed, match=message):
        check_log({**log_for(ca, 1), **change}, LOG_KEY.verifier)
    with pytest.raises(VerificationFailed, match="not an object"):
        check_log([], LOG_KEY.verifier)
