"""What every client command shares: exit codes, server and token options, output (--json, --out), HTTP.

Output rule (SPEC §14): with `--json` the machine answer goes to stdout and human text to stderr; without
it the human text goes to stdout. `--out FILE` writes the command's artefact (a certificate's JWS for
`admit`, the fixed mission for `repair --apply`, else the JSON answer) whether or not `--json` is given.
"""

from __future__ import annotations

import argparse
import os
import stat
import sys
from pathlib import Path
from typing import Any

from app import jsonio

DEFAULT_SERVER = "http://127.0.0.1:8080"

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_REJECTED = 3
EXIT_VERIFY_FAILED = 4
EXIT_REVOKED = 5

EXIT_CODES_HELP = """exit codes:
  0  ok
  1  error (bad input, unreachable server, I/O)
  2  usage (unknown option, missing argument)
  3  rejected admission / infeasible repair input
  4  verification failed (signature, hash, chain, witness, inclusion)
  5  verified, but revoked or expired"""


class CommandError(Exception):
    """A failure the command reports as one `veriros: ...` line on stderr, with an exit code."""

    def __init__(self, message: str, exit_code: int = EXIT_ERROR) -> None:
        super().__init__(message)
        self.message = message
        self.exit_code = exit_code


def client_args(p: argparse.ArgumentParser, *, token: bool = True, out_help: str | None = None,
                data_dir: bool = True) -> None:
    """--server, --token/--token-file, --cacert, --json and --out, shared by every command that talks HTTP."""
    p.add_argument("--server", default=None,
                   help=f"CA base URL (default: $VERIROS_SERVER, else {DEFAULT_SERVER})")
    if token:
        p.add_argument("--token", default=None,
                       help="bearer token (visible in process lists: prefer --token-file; or $VERIROS_TOKEN)")
        p.add_argument("--token-file", default=None,
                       help="file holding the bearer token (or $VERIROS_TOKEN_FILE)")
    p.add_argument("--cacert", default=None,
                   help="CA bundle (PEM) to trust for an https:// server (or $VERIROS_CACERT)")
    p.add_argument("--json", action="store_true", help="machine answer (JSON) on stdout; human text on stderr")
    if data_dir:
        # SPEC §9: every command takes --data-dir; a client command talks HTTP and does not read it.
        p.add_argument("--data-dir", default=None, help=argparse.SUPPRESS)
    p.add_argument("--out", default=None, help=out_help or "also write the JSON answer to this file")


def server_url(args: argparse.Namespace) -> str:
    url: str = getattr(args, "server", None) or os.environ.get("VERIROS_SERVER") or DEFAULT_SERVER
    return url.rstrip("/")


def read_token_file(path: str) -> str:
    """The token in `path` (first non-empty line). A file others can read is refused: it would leak it."""
    p = Path(path)
    try:
        mode = p.stat().st_mode
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise CommandError(f"cannot read token file {path}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise CommandError(f"token file {path} is not UTF-8 text") from None
    if os.name == "posix" and mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise CommandError(f"token file {path} is readable by others (mode {stat.S_IMODE(mode):o}); "
                           f"run `chmod 600 {path}`")
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if not lines:
        raise CommandError(f"token file {path} is empty")
    return lines[0]


def resolve_token(args: argparse.Namespace) -> str | None:
    """--token, else --token-file, else $VERIROS_TOKEN_FILE, else $VERIROS_TOKEN (flags beat the environment)."""
    flag, file_flag = getattr(args, "token", None), getattr(args, "token_file", None)
    if flag and file_flag:
        raise CommandError("give --token or --token-file, not both", EXIT_USAGE)
    if flag:
        return str(flag)
    if file_flag:
        return read_token_file(file_flag)
    env_file = os.environ.get("VERIROS_TOKEN_FILE")
    if env_file:
        return read_token_file(env_file)
    return os.environ.get("VERIROS_TOKEN") or None


def http_client(args: argparse.Namespace, *, with_token: bool = True) -> Any:
    """An httpx client for --server with the bearer token (if any) and --cacert for TLS."""
    import httpx

    token = resolve_token(args) if with_token else None
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    cacert = getattr(args, "cacert", None) or os.environ.get("VERIROS_CACERT")
    verify: Any = True
    if cacert:
        if not Path(cacert).is_file():
            raise CommandError(f"--cacert {cacert}: no such file")
        import ssl

        verify = ssl.create_default_context(cafile=cacert)
    return httpx.Client(base_url=server_url(args), headers=headers, timeout=120, trust_env=False, verify=verify)


def error_text(resp: Any) -> str:
    """One line for an HTTP error answer: status, code and message (never the request)."""
    try:
        e = resp.json()["error"]
        return f"HTTP {resp.status_code} {e['code']}: {e['message']}"
    except (ValueError, KeyError, TypeError):
        return f"HTTP {resp.status_code}: {resp.text[:300]}"


def request(args: argparse.Namespace, method: str, path: str, *, ok: tuple[int, ...] = (200,),
            with_token: bool = True, **kwargs: Any) -> Any:
    """Send one request; an unreachable server or an answer outside `ok` is a CommandError (exit 1)."""
    import httpx

    try:
        with http_client(args, with_token=with_token) as c:
            resp = c.request(method, path, **kwargs)
    except httpx.HTTPError as exc:
        raise CommandError(f"cannot reach {server_url(args)}: {exc}") from None
    if resp.status_code not in ok:
        raise CommandError(error_text(resp))
    return resp


def human(args: argparse.Namespace, text: str) -> None:
    """Human text: stdout normally, stderr under --json (stdout is then the machine answer alone)."""
    print(text, file=sys.stderr if getattr(args, "json", False) else sys.stdout)


def machine(args: argparse.Namespace, answer: Any) -> None:
    """The JSON answer: on stdout under --json, and into --out FILE whenever --out is given."""
    if getattr(args, "json", False):
        print(jsonio.dumps(answer))
    out = getattr(args, "out", None)
    if out:
        write_out(args, out, jsonio.dumps(answer) + "\n")


def write_out(args: argparse.Namespace, path: str, text: str) -> None:
    """Write an artefact for --out and say so on the human channel."""
    try:
        Path(path).write_text(text, encoding="utf-8")
    except OSError as exc:
        raise CommandError(f"cannot write {path}: {exc.strerror}") from None
    print(f"wrote {path}", file=sys.stderr)


def read_json_file(path: str, what: str = "file") -> Any:
    """Parse a JSON file with exact decimals; unreadable or malformed files are one clear error."""
    from app.errors import VerirosError

    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise CommandError(f"cannot read {path}: {exc.strerror}") from None
    try:
        return jsonio.loads(raw)
    except VerirosError as exc:
        hint = " (a waypoint list? `veriros extract` turns it into an admission request)" \
            if path.endswith((".yaml", ".yml")) else ""
        raise CommandError(f"{path}: {exc.message}{hint}") from None


def json_lines(text: str) -> list[Any]:
    """Parse a JSON-lines answer (ledger entries, evidence)."""
    return [jsonio.loads(line) for line in text.splitlines() if line.strip()]
