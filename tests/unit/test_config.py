"""Settings are refused at start with one line naming the variable: unknown names and invalid values."""

from __future__ import annotations

import pytest

from app.config import SettingsError, load_settings, unknown_env_names


def test_an_invalid_value_names_the_variable_and_value(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("VERIROS_STATUS_TTL_S", "abc")
    with pytest.raises(SettingsError, match=r"^invalid setting VERIROS_STATUS_TTL_S='abc': ") as info:
        load_settings()
    assert "\n" not in str(info.value)


def test_an_out_of_range_value_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("VERIROS_MAX_JOBS", "0")
    with pytest.raises(SettingsError, match="VERIROS_MAX_JOBS"):
        load_settings()


def test_a_typo_is_refused_with_a_suggestion(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("VERIROS_STATUS_TTL", "5")
    with pytest.raises(SettingsError, match=r"unknown setting VERIROS_STATUS_TTL \(did you mean VERIROS_STATUS_TTL_S\?\)"):
        load_settings()


def test_client_and_harness_variables_are_not_typos() -> None:
    env = {"VERIROS_TOKEN_FILE": "/t", "VERIROS_SERVER": "http://x", "VERIROS_SOAK_SECONDS": "5",
           "VERIROS_DATA_DIR": "/d", "VERIROS_NOPE": "1", "HOME": "/root"}
    assert unknown_env_names(env) == ["VERIROS_NOPE"]


def test_valid_settings_load(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("VERIROS_STATUS_TTL_S", "5")
    assert load_settings().status_ttl_s == 5
