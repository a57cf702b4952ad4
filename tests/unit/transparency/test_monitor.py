"""The monitor (`veriros log verify`) against a real CA's ledger served as a tlog-tiles log from memory.

The CA runs in-process (admissions, evidence, the worker's status changes, a manual revocation and a
recertification); its entries are then published by `StaticLog`, and each test damages the publication
the way a rewrite, a rollback, a fork or a lying worker would.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path
from typing import Any

import httpx
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.ledger.hashing import canonical_body, entry_bytes
from app.transparency.monitor import (
    LogClient,
    Monitor,
    MonitorError,
    MonitorOptions,
    MonitorState,
    parse_bundle,
    parse_leaf,
    tile_path,
)
from app.transparency.note import ALG_COSIGNATURE_V1, Signer, add_signature_lines
from app.transparency.replay import BadEntry
from tests.unit.transparency.staticlog import CA, StaticLog, forward_to


@pytest.fixture(scope="module")
def log_key() -> Signer:
    return Signer.generate("veriros-ca/monitor-test")


def monitor(ca: CA, log: StaticLog, *, token: bool = True, **options: Any) -> Monitor:
    transport = httpx.MockTransport(log.handler(forward_to(ca.client)))
    client = LogClient("http://ca.test", token=ca.auditor if token else None, transport=transport)
    return Monitor(client, MonitorOptions(log_key=options.pop("key", log.key.verifier), **options))


def seq_of(ca: CA, kind: str, nth: int = 0, **body: Any) -> int:
    found = [e["seq"] for e in ca.entries if e["kind"] == kind and all(e["body"].get(k) == v for k, v in body.items())]
    return int(found[nth])


def rewritten(ca: CA, seq: int, change: dict[str, Any]) -> bytes:
    e = ca.entries[seq - 1]
    body = {**e["body"], **change}
    return entry_bytes(seq, e["kind"], e["certificate_id"], canonical_body(body), e["recorded_at"])


# ------------------------------------------------------------------------------------------------ honest logs

def test_an_honest_log_verifies_and_every_decision_is_re_derived(ca: CA, log_key: Signer) -> None:
    result, state = monitor(ca, StaticLog(log_key, ca.leaves)).run(None)
    assert result.ok, result.problem
    assert result.size == len(ca.leaves)
    assert result.chain_head == ca.entries[-1]["hash"]
    changes = [e for e in ca.entries if e["kind"] in ("status", "revocation")]
    assert result.replay is not None
    assert result.replay["status_entries_confirmed"] == len(changes) >= 6
    assert result.replay["certificates"] == 4 and result.replay["pending_changes"] == 0
    assert state is not None and state.size == len(ca.leaves)


def test_a_grown_log_is_checked_against_the_state_saved_last_time(ca: CA, log_key: Signer, tmp_path: Path) -> None:
    log = StaticLog(log_key, ca.leaves)
    log.build(size=5)
    result, state = monitor(ca, log).run(None)
    assert result.ok and state is not None
    state.save(tmp_path / "state.json")
    log.build()
    result, state = monitor(ca, log).run(MonitorState.load(tmp_path / "state.json"))
    assert result.ok, result.problem
    assert (result.previous_size, result.size) == (5, len(ca.leaves))


def test_the_log_key_is_trusted_on_first_use_and_then_pinned(ca: CA, log_key: Signer, tmp_path: Path) -> None:
    log = StaticLog(log_key, ca.leaves)
    result, state = monitor(ca, log, key=None).run(None)
    assert result.ok and any("first use" in n for n in result.notes)
    assert state is not None
    state.save(tmp_path / "s.json")
    other = StaticLog(Signer.generate(log_key.name), ca.leaves)  # a new log key, same name
    result, _ = monitor(ca, other, key=None).run(MonitorState.load(tmp_path / "s.json"))
    assert not result.ok and "does not verify with the log key" in str(result.problem)


def test_a_log_cut_just_after_evidence_reports_the_change_as_pending(ca: CA, log_key: Signer) -> None:
    evidence = seq_of(ca, "evidence")
    log = StaticLog(log_key, ca.leaves)
    log.build(size=evidence)
    result, _ = monitor(ca, log).run(None)
    assert result.ok and result.replay is not None and result.replay["pending_changes"] == 1


# ------------------------------------------------------------------------------------------------ rewrites

def test_an_entry_rewritten_after_it_was_logged_is_found_at_its_seq(ca: CA, log_key: Signer) -> None:
    log = StaticLog(log_key, ca.leaves)
    seq = seq_of(ca, "evidence", 2)
    log.rewrite_bundle(seq - 1, rewritten(ca, seq, {"robustness": "9"}))
    result, state = monitor(ca, log).run(None)
    assert (result.ok, result.first_bad_seq) == (False, seq) and state is None
    assert "rewritten" in str(result.problem)


def test_a_rewrite_re_signed_with_the_log_key_is_found_by_the_state_file(ca: CA, log_key: Signer,
                                                                          tmp_path: Path) -> None:
    log = StaticLog(log_key, ca.leaves)
    _, state = monitor(ca, log).run(None)
    assert state is not None
    state.save(tmp_path / "state.json")
    seq = seq_of(ca, "evidence", 1)
    log.leaves[seq - 1] = rewritten(ca, seq, {"robustness": "7"})
    log.build()  # tiles, bundles and checkpoint all recomputed and signed: only history disagrees
    result, _ = monitor(ca, log, replay=False, token=False).run(MonitorState.load(tmp_path / "state.json"))
    assert (result.ok, result.first_bad_seq) == (False, seq)
    assert "history was rewritten" in str(result.problem)


def test_a_rewrite_without_a_state_file_is_found_by_the_cas_stored_chain(ca: CA, log_key: Signer) -> None:
    log = StaticLog(log_key, ca.leaves)
    seq = seq_of(ca, "admission", 1)
    log.leaves[seq - 1] = rewritten(ca, seq, {"mission_id": "another mission"})
    log.build()
    result, _ = monitor(ca, log, replay=False).run(None)
    assert (result.ok, result.first_bad_seq) == (False, seq)
    assert "stored ledger chain" in str(result.problem)


def test_a_non_canonical_leaf_is_not_what_the_chain_hashes(ca: CA, log_key: Signer) -> None:
    log = StaticLog(log_key, ca.leaves)
    log.leaves[0] = log.leaves[0].replace(b'{"body":{', b'{"body": {', 1)
    log.build()
    result, _ = monitor(ca, log, replay=False, token=False).run(None)
    assert (result.ok, result.first_bad_seq) == (False, 1) and "RFC 8785" in str(result.problem)


# ------------------------------------------------------------------------------------------------ rollback, fork

def test_a_rolled_back_log_is_refused(ca: CA, log_key: Signer, tmp_path: Path) -> None:
    log = StaticLog(log_key, ca.leaves)
    _, state = monitor(ca, log).run(None)
    assert state is not None
    state.save(tmp_path / "state.json")
    log.build(size=len(ca.leaves) - 3)  # the CA's database replaced by an older copy
    result, _ = monitor(ca, log).run(MonitorState.load(tmp_path / "state.json"))
    assert (result.ok, result.first_bad_seq) == (False, len(ca.leaves) - 2)
    assert "shrank" in str(result.problem)


def test_a_fork_against_a_checkpoint_held_elsewhere_is_refused(ca: CA, log_key: Signer) -> None:
    log = StaticLog(log_key, ca.leaves)
    log.build(size=6)
    held = log.served["checkpoint"].decode()  # e.g. what a robot was shown
    log.leaves[2] = rewritten(ca, 3, {"detail": {"forged": True}})
    log.build()
    result, _ = monitor(ca, log, replay=False, token=False, from_checkpoint=held).run(None)
    assert not result.ok and "not consistent with the --from-checkpoint checkpoint (size 6)" in str(result.problem)


# ------------------------------------------------------------------------------------------------ lying worker

def test_a_status_entry_the_rules_do_not_produce_is_named(ca: CA, log_key: Signer) -> None:
    log = StaticLog(log_key, ca.leaves)
    seq = seq_of(ca, "status", status="degraded")
    log.leaves[seq - 1] = rewritten(ca, seq, {"status": "valid", "reason": None, "property_id": None})
    log.build()
    result, _ = monitor(ca, log).run(None)
    assert (result.ok, result.first_bad_seq) == (False, seq)
    assert "policy rules" in str(result.problem)


def test_evidence_rewritten_to_hide_a_failure_makes_its_status_change_unexplained(ca: CA, log_key: Signer) -> None:
    log = StaticLog(log_key, ca.leaves)
    evidence = seq_of(ca, "evidence")
    log.leaves[evidence - 1] = rewritten(ca, evidence, {"robustness": "5"})
    log.build()
    result, _ = monitor(ca, log, token=True).run(None)
    assert not result.ok and result.first_bad_seq == evidence + 1
    assert "changes nothing" in str(result.problem)


def test_replay_needs_the_certificates(ca: CA, log_key: Signer) -> None:
    with pytest.raises(MonitorError, match="auditor token"):
        monitor(ca, StaticLog(log_key, ca.leaves), token=False).run(None)
    result, _ = monitor(ca, StaticLog(log_key, ca.leaves), token=False, replay=False).run(None)
    assert result.ok and "policy replay skipped (--no-replay)" in result.notes


# ------------------------------------------------------------------------------------------------ signatures

def test_a_checkpoint_signed_by_another_key_fails(ca: CA, log_key: Signer) -> None:
    result, _ = monitor(ca, StaticLog(Signer.generate(log_key.name), ca.leaves), key=log_key.verifier).run(None)
    assert not result.ok and "does not verify with the log key" in str(result.problem)


def test_min_witnesses_counts_only_valid_cosignatures_of_the_given_witnesses(ca: CA, log_key: Signer) -> None:
    log = StaticLog(log_key, ca.leaves)
    w1, w2 = Signer.generate("w.example/1", ALG_COSIGNATURE_V1), Signer.generate("w.example/2", ALG_COSIGNATURE_V1)
    note = log.served["checkpoint"].decode()
    text = note.split("\n\n")[0] + "\n"
    from app.transparency.note import Signature

    line = Signature(w1.name, w1.key_id, w1.sign(text.encode())).line
    log.served["checkpoint"] = add_signature_lines(note, line).encode()
    ok, _ = monitor(ca, log, replay=False, witnesses=[w1.verifier, w2.verifier], min_witnesses=1).run(None)
    assert ok.ok and ok.witnesses == [w1.name]
    short, _ = monitor(ca, log, replay=False, witnesses=[w1.verifier, w2.verifier], min_witnesses=2).run(None)
    assert not short.ok and "fewer than --min-witnesses 2" in str(short.problem)


# ------------------------------------------------------------------------------------------------ serving

def test_a_missing_bundle_is_named(ca: CA, log_key: Signer) -> None:
    log = StaticLog(log_key, ca.leaves)
    del log.served[tile_path("entries", 0, len(ca.leaves))]
    result, _ = monitor(ca, log, replay=False).run(None)
    assert (result.ok, result.first_bad_seq) == (False, 1) and "entry bundle 0" in str(result.problem)


def test_a_vanished_partial_tile_falls_back_to_the_full_one(ca: CA, log_key: Signer) -> None:
    fixed = renumbered(ca, 300)
    log = StaticLog(log_key, fixed)
    log.build(size=100)
    partial = {k: v for k, v in log.served.items() if ".p/" in k}
    log.build()
    log.served.update({"checkpoint": StaticLog(log_key, fixed[:100]).served["checkpoint"]})
    for k in partial:
        log.served.pop(k, None)  # only full tiles (and newer partials) remain
    result, _ = monitor(ca, log, replay=False, token=False).run(None)
    assert result.ok, result.problem
    assert result.size == 100


def renumbered(ca: CA, n: int) -> list[bytes]:
    """`n` leaves made of the CA's entries repeated, with seqs 1..n (a bigger log for the tile tests)."""
    leaves = (ca.leaves * (n // len(ca.leaves) + 1))[:n]
    parsed = [parse_leaf(x, i % len(ca.leaves) + 1) for i, x in enumerate(leaves)]
    return [entry_bytes(i + 1, e.kind, e.certificate_id, e.body_text, e.recorded_at) for i, e in enumerate(parsed)]


@pytest.mark.parametrize("index", [0, 100, 255, 256, 700, 1030])
def test_a_rewrite_in_a_larger_log_is_located_through_the_tile_levels(ca: CA, log_key: Signer, index: int) -> None:
    leaves = renumbered(ca, 1040)
    log = StaticLog(log_key, leaves)
    e = parse_leaf(leaves[index], index + 1)
    log.rewrite_bundle(index, entry_bytes(index + 1, e.kind, e.certificate_id, e.body_text,
                                          "2000-01-01T00:00:00.000000Z"))  # the same entry, another time
    result, _ = monitor(ca, log, replay=False, token=False).run(None)
    assert (result.ok, result.first_bad_seq) == (False, index + 1), result.problem
    assert "rewritten" in str(result.problem)


def test_a_forged_upper_tile_is_named(ca: CA, log_key: Signer) -> None:
    log = StaticLog(log_key, renumbered(ca, 600))
    log.served[tile_path(1, 0, 2)] = log.served[tile_path(1, 0, 2)][:32] + bytes(32)
    result, _ = monitor(ca, log, replay=False, token=False).run(None)
    assert (result.ok, result.first_bad_seq) == (False, 257) and "contradict" in str(result.problem)


def test_tile_paths_follow_tlog_tiles() -> None:
    assert tile_path(0, 1234067) == "tile/0/x001/x234/067"
    assert tile_path(1, 0) == "tile/1/000"
    assert tile_path("entries", 5, 17) == "tile/entries/005.p/17"
    assert tile_path(2, 1000, 1) == "tile/2/x001/000.p/1"


def test_bundles_parse_exactly() -> None:
    assert parse_bundle(b"\x00\x01a\x00\x00", 2) == [b"a", b""]
    for bad in (b"\x00", b"\x00\x05ab"):
        with pytest.raises(ValueError):
            parse_bundle(bad, 1)
    with pytest.raises(ValueError, match="2 entries where 1"):
        parse_bundle(b"\x00\x01a\x00\x00", 1)


def test_a_leaf_at_the_wrong_index_is_bad() -> None:
    data = entry_bytes(2, "evidence", "c", "{}", "2026-01-01T00:00:00.000000Z")
    assert parse_leaf(data, 2).seq == 2
    with pytest.raises(BadEntry, match="holds the entry with seq 2"):
        parse_leaf(data, 3)
    with pytest.raises(BadEntry, match="not a ledger entry"):
        parse_leaf(b'{"x":1}', 1)


@pytest.mark.parametrize(("body", "canonical"), [
    ('{"diag":{"x":1e-7}}', True), ('{"diag":{"x":1e-07}}', False), ('{"diag":{"x":0.5},"t":"1"}', True),
    ('{"t":"1","diag":{}}', False), ('{ "t":"1"}', False), ('{"z":2,"\\u00e9":1}', False),
    ('{"z":2,"é":1}', True), ('{"é":1,"z":2}', False), ('{"a":1,"a":1}', False), ('{"x":NaN}', False),
])
def test_leaves_must_be_exactly_rfc8785(body: str, canonical: bool) -> None:
    data = entry_bytes(1, "evidence", "c", body, "2026-01-01T00:00:00.000000Z")
    if canonical:
        assert parse_leaf(data, 1).body_text == body
    else:
        with pytest.raises(BadEntry, match="RFC 8785"):
            parse_leaf(data, 1)


def test_state_files_round_trip(tmp_path: Path, log_key: Signer) -> None:
    s = MonitorState(log_key.verifier.vkey, "note\n", 2, b"\x01" * 32, "ab" * 32, b"\x02" * 64)
    s.save(tmp_path / "st")
    back = MonitorState.load(tmp_path / "st")
    assert back == s
    (tmp_path / "st.leaves").write_bytes(b"short")
    assert MonitorState.load(tmp_path / "st").leaves is None  # type: ignore[union-attr]
    (tmp_path / "bad").write_text("{}")
    with pytest.raises(MonitorError, match="not a monitor state file"):
        MonitorState.load(tmp_path / "bad")
    assert MonitorState.load(tmp_path / "none") is None
    assert base64.b64encode(back.root)  # type: ignore[union-attr]


_json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**53) + 1, 2**53 - 1) | st.text(max_size=8)
    # (integral doubles from 2^53 up are written as integers RFC 8785 cannot hold; bodies never carry them)
    | st.floats(allow_nan=False, allow_infinity=False).filter(lambda f: not (f.is_integer() and abs(f) >= 2**53)),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3),
    max_leaves=8)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.text(max_size=4), _json_values, max_size=4))
def test_the_fast_canonical_check_agrees_with_rfc8785(body: dict[str, Any]) -> None:
    canonical = canonical_body(body)
    leaf = entry_bytes(1, "evidence", "c", canonical, "2026-01-01T00:00:00.000000Z")
    assert parse_leaf(leaf, 1).body_text == canonical
    other = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
    leaf = entry_bytes(1, "evidence", "c", other, "2026-01-01T00:00:00.000000Z")
    if other == canonical:
        assert parse_leaf(leaf, 1).body_text == other
    else:
        with pytest.raises(BadEntry, match="RFC 8785"):
            parse_leaf(leaf, 1)
