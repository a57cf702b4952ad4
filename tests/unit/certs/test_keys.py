"""Key store: pinning (a changed, vanished or replaced key is an alarm, not a new trust root), recovery of an
interrupted first start, scheduled rotation (published before it signs), refusals with the fix named."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from app.certs.jws import TYP_LEDGER_HEAD, sign, verify_jws
from app.certs.keys import JWKS_MAX_AGE_S, KeyStore, KeyStoreError


class Clock:
    def __init__(self, t: float = 1_800_000_000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def store(tmp_path: Path) -> KeyStore:
    ks = KeyStore(tmp_path / "data")
    ks.ensure()
    return ks


def attacker_store(tmp_path: Path) -> KeyStore:
    other = KeyStore(tmp_path / "attacker")
    other.ensure()
    return other


def test_a_swapped_keys_directory_is_an_alarm_and_the_jwks_keeps_the_pinned_keys(store: KeyStore,
                                                                                  tmp_path: Path) -> None:
    kid, jwks = store.current()[0], store.jwks()
    evil = attacker_store(tmp_path)
    keys = store.keys_dir
    keys.rename(keys.with_name("keys.moved"))
    shutil.copytree(evil.keys_dir, keys)
    os.chmod(keys, 0o700)
    with pytest.raises(KeyStoreError, match="replaced") as info:
        sign({"seq": 1, "hash": "0" * 64}, typ=TYP_LEDGER_HEAD, keystore=store)
    assert str(tmp_path) not in info.value.message  # may reach anonymous callers: no absolute path
    assert info.value.code == "key_store_error"
    assert store.problem() is not None and "replaced" in store.problem()  # type: ignore[operator]
    assert store.jwks() == jwks and evil.current()[0] not in {k["kid"] for k in store.jwks()["keys"]}
    # Putting the real directory back heals it (the pinned keys are there again, unchanged).
    shutil.rmtree(keys)
    keys.with_name("keys.moved").rename(keys)
    assert store.problem() is None and store.current()[0] == kid


def test_a_key_planted_in_place_and_named_in_current_is_refused(store: KeyStore, tmp_path: Path) -> None:
    evil = attacker_store(tmp_path)
    evil_kid = evil.current()[0]
    pem = evil.keys_dir / f"{evil_kid}.pem"
    planted = store.keys_dir / pem.name
    shutil.copy(pem, planted)
    os.chmod(planted, 0o644)  # not the 0600 file a rotation writes
    (store.keys_dir / "CURRENT").write_text(evil_kid + "\n")
    with pytest.raises(KeyStoreError, match="0600"):
        store.current()
    assert evil_kid not in {k["kid"] for k in store.jwks()["keys"]}


def test_a_vanished_or_changed_key_is_an_alarm(store: KeyStore) -> None:
    kid = store.current()[0]
    pem = store.keys_dir / f"{kid}.pem"
    data = pem.read_bytes()
    pem.unlink()
    with pytest.raises(KeyStoreError, match="vanished"):
        store.current()
    other = KeyStore(store.data_dir / "elsewhere")
    other.ensure()
    pem.write_bytes((other.keys_dir / f"{other.current()[0]}.pem").read_bytes())
    with pytest.raises(KeyStoreError, match="changed"):
        store.current()
    pem.write_bytes(data)
    os.chmod(pem, 0o600)
    assert store.current()[0] == kid


def test_corrupt_current_or_deleted_directory_is_503_without_paths(store: KeyStore, tmp_path: Path) -> None:
    (store.keys_dir / "CURRENT").write_bytes(b"\xff\xfe garbage")
    with pytest.raises(KeyStoreError) as info:
        store.current()
    assert str(tmp_path) not in info.value.message and str(tmp_path) in info.value.detail
    shutil.rmtree(store.keys_dir)
    with pytest.raises(KeyStoreError, match="missing"):
        store.current()
    assert len(store.jwks()["keys"]) == 1  # still the pinned key, not an empty set


def test_no_keys_but_certificates_in_the_database_refuses_to_create_one(tmp_path: Path) -> None:
    ks = KeyStore(tmp_path / "data")
    with pytest.raises(KeyStoreError, match="already holds certificates") as info:
        ks.ensure(create=False)
    assert "restore" in info.value.detail
    assert not list((tmp_path / "data" / "keys").glob("*.pem"))


def test_one_key_without_current_is_an_interrupted_first_start_and_is_adopted(store: KeyStore) -> None:
    kid = store.current()[0]
    (store.keys_dir / "CURRENT").unlink()
    assert KeyStore(store.data_dir).ensure() == kid
    assert (store.keys_dir / "CURRENT").read_text().strip() == kid


def test_several_keys_without_current_refuse_and_name_the_fix(store: KeyStore) -> None:
    store.rotate()
    (store.keys_dir / "CURRENT").unlink()
    with pytest.raises(KeyStoreError, match="2 keys but no CURRENT") as info:
        KeyStore(store.data_dir).ensure()
    assert "write the kid" in info.value.detail


def test_group_writable_keys_directory_is_refused(store: KeyStore) -> None:
    os.chmod(store.keys_dir, 0o770)
    with pytest.raises(KeyStoreError, match="writable by group or others"):
        KeyStore(store.data_dir).ensure()
    with pytest.raises(KeyStoreError, match="writable by group or others"):
        store.current()


def test_a_scheduled_rotation_is_published_at_once_and_signs_after_the_cache_lifetime(tmp_path: Path) -> None:
    clock = Clock()
    ks = KeyStore(tmp_path / "data", clock=clock)
    old = ks.ensure()
    server = KeyStore(tmp_path / "data", clock=clock)  # the running CA's own view
    server.ensure()
    r = ks.schedule_rotation(JWKS_MAX_AGE_S)
    assert r.signs_from == clock.t + JWKS_MAX_AGE_S
    published = server.jwks()
    assert {k["kid"] for k in published["keys"]} == {old, r.kid}
    assert server.current()[0] == old  # a verifier with a JWKS fetched just before knows only `old`
    with pytest.raises(KeyStoreError, match="already scheduled"):
        ks.schedule_rotation()
    clock.t += JWKS_MAX_AGE_S - 1
    assert server.current()[0] == old
    clock.t += 1
    assert server.current()[0] == r.kid
    token = sign({"seq": 1, "hash": "0" * 64}, typ=TYP_LEDGER_HEAD, keystore=server)
    assert verify_jws(token, published, typ=TYP_LEDGER_HEAD)["seq"] == 1  # with the JWKS cached at rotation
    # A later start makes it CURRENT on disk.
    assert KeyStore(tmp_path / "data", clock=clock).ensure() == r.kid
    assert (tmp_path / "data" / "keys" / "CURRENT").read_text().strip() == r.kid
    assert not (tmp_path / "data" / "keys" / "NEXT").exists()


def test_rotate_now_signs_at_once_and_cancels_a_scheduled_one(tmp_path: Path) -> None:
    clock = Clock()
    ks = KeyStore(tmp_path / "data", clock=clock)
    ks.ensure()
    pending = ks.schedule_rotation()
    now_kid = ks.rotate()
    assert ks.current()[0] == now_kid != pending.kid
    clock.t += 10 * JWKS_MAX_AGE_S
    assert ks.current()[0] == now_kid
