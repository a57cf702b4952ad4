"""The docs run as written: every `sh` block of docs/operations.md, and the README's tour, as one script each.

Each document runs in a fresh directory holding a `.venv` link to this interpreter's virtualenv, with
port 8080 replaced by a free one (the machine is shared) and every background job stopped at the end.
`console` blocks are illustrations for a real host (systemd, Docker, TLS with openssl) and are not run.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from app.localserver import free_port

ROOT = Path(__file__).resolve().parents[2]
VENV = Path(sys.executable).parent.parent


def sh_blocks(text: str) -> list[str]:
    return re.findall(r"^```sh\n(.*?)^```", text, flags=re.S | re.M)


def run_doc(doc: Path, tmp_path: Path, *, section: str | None = None) -> subprocess.CompletedProcess[str]:
    text = doc.read_text()
    if section is not None:
        text = text[text.index(section):]
        text = text[:text.index("\n## ", 1)] if "\n## " in text[1:] else text
    blocks = sh_blocks(text)
    assert blocks, f"no sh blocks in {doc}"
    port = str(free_port())
    script = "set -euo pipefail\ntrap 'kill $(jobs -p) 2>/dev/null || true' EXIT\n" + \
        "\n".join(b.replace("8080", port) for b in blocks)
    (tmp_path / ".venv").symlink_to(VENV)
    env = {k: v for k, v in os.environ.items() if not k.startswith("VERIROS_")}
    env["VERIROS_SERVER"] = f"http://127.0.0.1:{port}"  # what the docs reach by default (8080) is this port
    env["PYTHONPATH"] = str(ROOT)  # the README's `python -` snippet imports clients.ros_bridge from the repo
    return subprocess.run(["bash", "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=600,
                          env=env)


def test_operations_md_runs_as_written(tmp_path: Path) -> None:
    out = run_doc(ROOT / "docs" / "operations.md", tmp_path)
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-4000:]
    assert "refused, as it should be: exit 1" in out.stdout
    assert "exit 5 (5: verified, but revoked)" in out.stdout
    assert "rejected: exit 3" in out.stdout
    assert (tmp_path / "ops-ca-restored" / "veriros.db").exists()
    assert '"event":"token.created"' in out.stdout


@pytest.mark.skipif(not (ROOT / "clients" / "ros_bridge" / "synth.py").exists(), reason="bridge synth missing")
def test_readme_tour_runs_as_written(tmp_path: Path) -> None:
    out = run_doc(ROOT / "README.md", tmp_path, section="## A short tour")
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-4000:]
    assert "VALID certificate" in out.stdout
