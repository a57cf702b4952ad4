"""The `veriros verify` log-proof options and `read_key_arg`, without a server."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from app.transparency.cli import read_key_arg, verify_log_proof
from app.transparency.note import Signer


def args(tmp_path: Path, doc: Any, **kw: Any) -> argparse.Namespace:
    f = tmp_path / "doc.json"
    f.write_text(json.dumps(doc))
    return argparse.Namespace(file=str(f), log_key=kw.get("log_key"), witness=kw.get("witness", []),
                              min_witnesses=kw.get("min_witnesses", 0))


def test_options_that_cannot_apply_are_usage_errors(tmp_path: Path) -> None:
    key = Signer.generate("veriros-ca/x").verifier.vkey
    summary = {"kind": "status", "payload": {"log": None}}
    assert verify_log_proof(args(tmp_path, {}, witness=["w"]), summary).code == 2
    assert verify_log_proof(args(tmp_path, {}, log_key=key, min_witnesses=1), summary).code == 2
    assert verify_log_proof(args(tmp_path, {}, log_key=key), {"kind": "revocations", "payload": {}}).code == 2
    bad = verify_log_proof(args(tmp_path, {}, log_key="not-a-key"), summary)
    assert bad.code == 1 and "not a verifier key" in str(bad.message)


def test_without_a_log_key_a_present_proof_is_noted_not_checked(tmp_path: Path) -> None:
    got = verify_log_proof(args(tmp_path, {}), {"kind": "status", "payload": {"log": {"checkpoint": "x"}}})
    assert (got.code, got.result) == (0, None) and "not checked" in str(got.note)
    assert verify_log_proof(args(tmp_path, {}), {"kind": "status", "payload": {}}).note is None


def test_a_copy_beside_the_signature_must_equal_the_signed_one(tmp_path: Path) -> None:
    summary = {"kind": "status", "payload": {"log": {"entry_seq": 1}}}
    got = verify_log_proof(args(tmp_path, {"log": {"entry_seq": 2}}), summary)
    assert got.code == 4 and "differs from the one inside the signed document" in str(got.message)


def test_a_key_argument_may_be_a_file(tmp_path: Path) -> None:
    vkey = Signer.generate("veriros-ca/x").verifier.vkey
    (tmp_path / "k").write_text(vkey + "\n")
    assert read_key_arg(str(tmp_path / "k")) == vkey == read_key_arg(f" {vkey} ")


def test_a_parser_built_after_an_earlier_one_was_freed_gets_its_own_log_group() -> None:
    # The `log` group was once cached by id(subparsers): a new parser at a freed parser's address was handed
    # the old group and argparse (3.11+) refused `log verify` as a duplicate.
    import gc

    from app.cli import build_parser

    # Collections scan only what the loop makes: after the rest of the suite, 50 full collections of the
    # session's heap took minutes.
    gc.freeze()
    try:
        for _ in range(50):
            parser = build_parser()
            assert parser.parse_args(["log", "key", "--data-dir", "d"]).log_cmd == "key"
            del parser
            gc.collect()
    finally:
        gc.unfreeze()
