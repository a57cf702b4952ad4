"""`veriros log key` prints the same key the server serves, and refuses a directory without a CA."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.cli import main
from app.config import Settings
from app.transparency.note import Verifier


def test_log_key_equals_the_served_key(client: TestClient, settings: Settings,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    served = client.get("/v1/log/key").text.strip()
    assert main(["log", "key", "--data-dir", str(settings.data_dir)]) == 0
    assert capsys.readouterr().out.strip() == served
    assert Verifier.parse(served).name.startswith("veriros-ca/")


def test_log_key_refuses_a_directory_without_a_ca(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["log", "key", "--data-dir", str(tmp_path / "typo")]) == 1
    assert "no CA data" in capsys.readouterr().err
    assert not (tmp_path / "typo").exists()


def test_a_configured_origin_names_the_key_and_cannot_change_later(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    data = tmp_path / "d"
    data.mkdir()
    (data / "veriros.db").touch()
    monkeypatch.setenv("VERIROS_LOG_ORIGIN", "ca.example/fleet-7")
    assert main(["log", "key", "--data-dir", str(data)]) == 0
    assert capsys.readouterr().out.startswith("ca.example/fleet-7+")
    monkeypatch.setenv("VERIROS_LOG_ORIGIN", "ca.example/other")
    assert main(["log", "key", "--data-dir", str(data)]) == 1
    assert "keeps its origin" in capsys.readouterr().err
