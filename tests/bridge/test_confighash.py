"""`veriros-bridge config-hash`: order-independent, name- and content-sensitive, documented manifest."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
from veriros_bridge.cli import main
from veriros_bridge.confighash import config_sha256, manifest
from veriros_bridge.errors import BridgeError


@pytest.fixture
def robot(tmp_path: Path) -> Path:
    (tmp_path / "launch").mkdir()
    (tmp_path / "config").mkdir()
    (tmp_path / "launch" / "robot.launch.py").write_text("launch = 1\n")
    (tmp_path / "config" / "nav2_params.yaml").write_text("controller_server:\n  max_vel_x: 0.5\n")
    (tmp_path / "config" / "amcl.yaml").write_text("amcl: {}\n")
    (tmp_path / "config" / ".swp").write_text("editor junk")
    return tmp_path


def test_the_hash_is_the_sha256_of_the_sorted_manifest(robot: Path) -> None:
    launch, params = robot / "launch" / "robot.launch.py", robot / "config" / "nav2_params.yaml"
    text = manifest([launch, params])
    lines = sorted([f"{hashlib.sha256(launch.read_bytes()).hexdigest()}  robot.launch.py\n",
                    f"{hashlib.sha256(params.read_bytes()).hexdigest()}  nav2_params.yaml\n"])
    assert text == "veriros-config/v1\n" + "".join(lines)
    assert config_sha256([launch, params]) == hashlib.sha256(text.encode()).hexdigest()


def test_order_does_not_matter_but_content_and_names_do(robot: Path) -> None:
    launch, params = robot / "launch" / "robot.launch.py", robot / "config" / "nav2_params.yaml"
    h = config_sha256([launch, params])
    assert config_sha256([params, launch]) == h == config_sha256([params, launch, params])
    params.write_text("controller_server:\n  max_vel_x: 0.6\n")
    assert config_sha256([launch, params]) != h
    renamed = robot / "config" / "nav2.yaml"
    params.rename(renamed)
    assert config_sha256([launch, renamed]) != config_sha256([launch, renamed.parent / "amcl.yaml"])


def test_directories_contribute_their_files_by_relative_name(robot: Path) -> None:
    text = manifest([robot / "config"])
    assert "config/nav2_params.yaml" in text and "config/amcl.yaml" in text and ".swp" not in text
    with pytest.raises(BridgeError, match="not a file or directory"):
        config_sha256([robot / "missing.yaml"])
    other = robot / "other"
    other.mkdir()
    (other / "amcl.yaml").write_text("different\n")
    with pytest.raises(BridgeError, match="both named 'amcl.yaml'"):
        config_sha256([robot / "config" / "amcl.yaml", other / "amcl.yaml"])


def test_the_cli_prints_the_hash(robot: Path, capsys: pytest.CaptureFixture[str]) -> None:
    files = [str(robot / "launch"), str(robot / "config")]
    assert main(["config-hash", *files]) == 0
    assert capsys.readouterr().out.strip() == config_sha256(files)
    assert main(["config-hash", *files, "--manifest"]) == 0
    assert capsys.readouterr().out == manifest(files)
    assert main(["config-hash", str(robot / "nope")]) == 1
    assert "not a file or directory" in capsys.readouterr().err
