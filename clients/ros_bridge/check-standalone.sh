#!/usr/bin/env bash
# The bridge installs and runs alone: a bare venv, `pip install ./clients/ros_bridge`, no server.
#   clients/ros_bridge/check-standalone.sh [PYTHON] [VENV_DIR]
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
py="${1:-python3}"
venv="${2:-$(mktemp -d)/bridge-venv}"
rm -rf "$venv"
"$py" -m venv "$venv"
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check "$here"
cd "$(mktemp -d)"   # not the repository root, whose app/ would be importable from the working directory
"$venv/bin/veriros-bridge" --help > /dev/null
"$venv/bin/veriros-bridge" config-hash "$here/pyproject.toml" > /dev/null
"$venv/bin/python" - <<'PY'
import importlib.util
import sys

present = [m for m in ("app", "clients", "fastapi", "uvicorn", "z3", "sqlalchemy", "sqlmodel", "alembic")
           if importlib.util.find_spec(m) is not None]
assert not present, f"the bridge's venv holds server packages: {present}"
import veriros_bridge.cli  # noqa: F401
import veriros_bridge.verify  # noqa: F401
from veriros_bridge.errors import StlError
from veriros_bridge.monitor import compile_monitor

# The streaming fragment runs everywhere (on Python 3.13 without RTAMT, through stl_syntax); what needs RTAMT's
# own interpreter says so where RTAMT is missing.
m = compile_monitor("always(eventually[0:2](x <= 1))", ["x"])
assert [m.update(k, [v]) for k, v in enumerate([0.0, 2.0, 3.0, 0.5])][2:] == [1.0, 0.5], "wrong values"
engine = m.engine
try:
    compile_monitor("rise(x > 1)", ["x"])
except StlError as exc:
    assert sys.version_info >= (3, 13) and "RTAMT is not installed" in exc.message, exc.message
    engine += " (no RTAMT on this Python: its interpreter's operators are refused)"
print(f"veriros-bridge on Python {sys.version.split()[0]}: installs alone, runs, stl monitor {engine}")
PY
