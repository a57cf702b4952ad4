"""Fixtures shared by the certs tests."""

from pathlib import Path

import pytest

from app.certs import KeyStore


@pytest.fixture
def store(tmp_path: Path) -> KeyStore:
    """A fresh key store with its first key."""
    ks = KeyStore(tmp_path / "data")
    ks.ensure()
    return ks
