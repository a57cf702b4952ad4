"""deploy/Dockerfile and deploy/veriros.service, parsed: non-root, data directory a volume, health on /readyz.

No Docker engine runs on the CI machine (only the client), so the image is not built here; see
docs/operations.md for how both files were tried.
"""

from __future__ import annotations

import configparser
import json
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

DEPLOY = Path(__file__).resolve().parents[3] / "deploy"


def instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with continuation lines joined and comments dropped."""
    out: list[tuple[str, str]] = []
    pending = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        full = (pending + line).strip()
        pending = ""
        word, _, rest = full.partition(" ")
        out.append((word.upper(), rest.strip()))
    return out


def test_dockerfile_runs_non_root_with_a_data_volume_and_a_readyz_healthcheck() -> None:
    ins = instructions((DEPLOY / "Dockerfile").read_text())
    words = [w for w, _ in ins]
    assert words[0] == "FROM" and "python:3.11" in ins[0][1]
    users = [a for w, a in ins if w == "USER"]
    assert users and users[-1].split(":")[0] not in ("root", "0")
    assert words.index("USER") < words.index("CMD") and words.index("USER") > max(
        i for i, w in enumerate(words) if w == "RUN")  # nothing runs as root after the switch
    env = " ".join(a for w, a in ins if w == "ENV")
    volume = json.loads(next(a for w, a in ins if w == "VOLUME"))
    assert f"VERIROS_DATA_DIR={volume[0]}" in env
    health = next(a for w, a in ins if w == "HEALTHCHECK")
    assert "/readyz" in health and "CMD" in health
    assert json.loads(next(a for w, a in ins if w == "ENTRYPOINT")) == ["veriros"]
    cmd = json.loads(next(a for w, a in ins if w == "CMD"))
    assert cmd[0] == "serve" and "0.0.0.0" in cmd
    copied = {shlex.split(a)[0] for w, a in ins if w == "COPY"}
    for needed in ("app", "migrations", "clients", "pyproject.toml"):
        assert needed in copied
    for path in copied:
        assert (DEPLOY.parent / path).exists(), path


def unit() -> configparser.ConfigParser:
    cp = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",))
    cp.optionxform = str  # type: ignore[assignment,method-assign]
    cp.read(DEPLOY / "veriros.service")
    return cp


def test_systemd_unit_runs_serve_as_its_own_user_on_a_private_state_directory() -> None:
    cp = unit()
    svc = cp["Service"]
    assert svc["User"] == "veriros" and svc["StateDirectory"] == "veriros" and svc["StateDirectoryMode"] == "0700"
    assert svc["Environment"] == "VERIROS_DATA_DIR=/var/lib/veriros"
    argv = shlex.split(svc["ExecStart"])
    assert argv[0].endswith("/veriros") and argv[1] == "serve"
    assert svc["Restart"] == "on-failure" and svc["NoNewPrivileges"] == "yes" and svc["ProtectSystem"] == "strict"
    assert cp["Install"]["WantedBy"] == "multi-user.target"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_accepts_the_unit(tmp_path: Path) -> None:
    import sys

    veriros = Path(sys.executable).with_name("veriros")
    text = (DEPLOY / "veriros.service").read_text().replace("/opt/veriros/venv/bin/veriros", str(veriros))
    (tmp_path / "veriros.service").write_text(text)
    out = subprocess.run(["systemd-analyze", "verify", str(tmp_path / "veriros.service")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "veriros.service" not in out.stderr, out.stderr
