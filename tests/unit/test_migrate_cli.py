"""`veriros migrate`, and the read-only commands that refuse (and do not migrate) a database behind head."""

from __future__ import annotations

from pathlib import Path

import pytest
from alembic import command

from app.cli import main
from app.db import alembic_config, current_revision, head_revision


def _behind(data: Path) -> str:
    assert main(["init", "--data-dir", str(data)]) == 0
    url = f"sqlite:///{data / 'veriros.db'}"
    command.downgrade(alembic_config(url), "0001")
    return url


@pytest.mark.parametrize("argv", [["ledger", "verify"], ["token", "list"], ["worker"]])
def test_read_only_commands_refuse_a_database_behind_head(tmp_path: Path, argv: list[str],
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    url = _behind(tmp_path)
    capsys.readouterr()
    assert main([*argv, "--data-dir", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "behind head" in err and "veriros migrate" in err and "Traceback" not in err
    assert current_revision(url) == "0001"


def test_migrate_brings_the_database_to_head_and_says_so(tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    url = _behind(tmp_path)
    capsys.readouterr()
    assert main(["migrate", "--data-dir", str(tmp_path)]) == 0
    assert capsys.readouterr().out.strip() == f"migrated the database from 0001 to {head_revision()}"
    assert current_revision(url) == head_revision()
    assert main(["migrate", "--data-dir", str(tmp_path)]) == 0
    assert "already at head" in capsys.readouterr().out
    assert main(["ledger", "verify", "--data-dir", str(tmp_path)]) == 0


def test_migrate_refuses_a_directory_without_a_database(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["migrate", "--data-dir", str(tmp_path / "typo")]) == 1
    assert "no database in" in capsys.readouterr().err and not (tmp_path / "typo").exists()
