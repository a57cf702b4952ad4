"""The Z3 side of the gate (SPEC §3): SMT-LIB2 encodings, evaluation, UNSAT cores, and the naive baseline.

Every instance is a standalone QF_LRA script with index-based symbols (`C_17`, `R_17`, `D_17`), each job's
facts fixed by ONE tracked assertion `job_17` (R and D only for the jobs that bound an encoded window), and a comment block mapping indices to job ids. The exact
script text is what Z3 evaluates, what the certificate's `smt_sha256` covers, and what another solver
(cvc5) re-checks. Answers are three-valued; anything but a clean `sat`/`unsat` is `unknown`.

Encodings:

* `witness` (confirms a feasible set): written and checked by app/gate/witness.py, in parts.
* `violated-window` (confirms a rejection): the core's jobs and the PDC constraint of their window,
  "if these jobs lie in [R_a, D_b] then sum C <= D_b - R_a". `unsat` proves they lie in it and do not fit.
"""

from __future__ import annotations

import hashlib
import json
import queue
import re
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Iterable, Literal, Sequence

import z3

from app.gate.model import JobSet

if TYPE_CHECKING:
    from app.gate.pdc import Window

Answer = Literal["sat", "unsat", "unknown"]

ENCODING_WITNESS = "witness"
ENCODING_VIOLATED_WINDOW = "violated-window"



@dataclass(frozen=True)
class SmtOutcome:
    """One Z3 evaluation: its three-valued answer, the exact script and its hash, and the core on unsat."""

    answer: Answer
    encoding: str               # "witness" | "violated-window"
    script: str                 # the exact standalone SMT-LIB2 script evaluated by Z3
    sha256: str                 # hex SHA-256 of `script` (UTF-8)
    core: tuple[int, ...] | None  # job indices named in Z3's unsat core, on unsat
    solver: str                 # "z3 <version>"
    elapsed_ms: float           # the whole call: building the script plus Z3
    build_ms: float = 0.0       # building the script alone
    parts: tuple[dict[str, object], ...] = ()  # witness parts: byte range, sha256, jobs, answer (witness.py)
    reason: str | None = None   # why the witness has this many parts, or why Z3 did not confirm it


def solver_name() -> str:
    """`z3 <version>`, as written in a certificate's provenance."""
    return f"z3 {z3.get_version_string()}"


# ---------------------------------------------------------------------------------------------------
# Script text


def _lit(v: int, places: int) -> str:
    """A scaled integer as an exact SMT-LIB2 decimal (`3.6`, `10.0`, `(- 0.5)`)."""
    neg = v < 0
    digits = str(-v if neg else v)
    if places == 0:
        text = digits + ".0"
    else:
        if len(digits) <= places:
            digits = "0" * (places + 1 - len(digits)) + digits
        text = digits[:-places] + "." + (digits[-places:].rstrip("0") or "0")
    return f"(- {text})" if neg else text


def decimal_literal(v: int, places: int) -> str:
    """A scaled integer as an exact SMT-LIB2 decimal (`3.6`, `10.0`, `(- 0.5)`)."""
    return _lit(v, places)


def id_comment(job_id: str) -> str:
    """A job id as it appears in an instance's index -> id comment block."""
    return _id_comment(job_id)


def _id_comment(job_id: str) -> str:
    """A job id as a JSON string of printable ASCII, so no id can end its comment line early."""
    if job_id.isascii() and job_id.isprintable() and '"' not in job_id and "\\" not in job_id:
        return f'"{job_id}"'  # what json.dumps gives, without its cost per job
    return json.dumps(job_id, ensure_ascii=True).replace("\x7f", "\\u007f")


def _header(js: JobSet, indices: Iterable[int], encoding: str, expect: str, seed: int,
            notes: Sequence[str], *, cores: bool) -> list[str]:
    """The comment block (encoding, expected answer, index -> id map) and the set-up commands.

    `cores` turns on unsat-core tracking, only where a core is asked for: with it on, Z3 takes more than
    twice as long to read 100 000 named assertions (and stalls for seconds while its tables grow).
    """
    if seed < 0:
        raise ValueError("the solver seed must be a non-negative integer")
    lines = [
        "; VeriROS CA gate instance (SMT-LIB 2.6, QF_LRA)",
        f"; encoding: {encoding}",
        f"; expected answer: {expect}",
        "; times in seconds; symbols are indexed by the job's position in the request",
    ]
    lines.extend(f"; {note}" for note in notes)
    lines.append("; job index -> job id (JSON string):")
    ids = js.ids
    lines.extend(f"; job_{i} {_id_comment(ids[i])}" for i in indices)
    lines.append("(set-info :smt-lib-version 2.6)")
    if cores:
        lines.append("(set-option :produce-unsat-cores true)")
    lines.append(f"(set-option :random-seed {int(seed)})")
    lines.append("(set-logic QF_LRA)")
    return lines


def _facts(js: JobSet, indices: Iterable[int]) -> list[str]:
    """Declarations, the one tracked fact assertion per job, and the untracked `C_i >= 0`."""
    p = js.places
    out: list[str] = []
    for i in indices:
        out.append(f"(declare-const C_{i} Real)(declare-const R_{i} Real)(declare-const D_{i} Real)")
        out.append(f"(assert (! (and (= C_{i} {_lit(js.c[i], p)}) (= R_{i} {_lit(js.r[i], p)})"
                   f" (= D_{i} {_lit(js.d[i], p)})) :named job_{i}))")
        out.append(f"(assert (>= C_{i} 0))")
    return out


def _window_ends(js: JobSet, jobs: Sequence[int]) -> tuple[int, int]:
    """The window's bounding jobs: a with the least release, b with the latest deadline (first in order).

    [r_a, d_b] is a PDC window (t1 a release, t2 a deadline) holding every job of `jobs`; for a tightest
    or violated window it is the window itself, and it never has more slack than the window.
    """
    if not jobs:
        raise ValueError("a window for the SMT encoding must hold at least one job")
    a = min(jobs, key=lambda k: (js.r[k], k))
    b = min(jobs, key=lambda k: (-js.d[k], k))
    return a, b


def _inside(a: int, b: int, jobs: Sequence[int]) -> list[str]:
    """Atoms saying every job of `jobs` lies in [R_a, D_b] (trivial ones left out)."""
    atoms: list[str] = []
    for k in jobs:
        if k != a:
            atoms.append(f"(<= R_{a} R_{k})")
        if k != b:
            atoms.append(f"(<= D_{k} D_{b})")
    return atoms


def _sum(terms: Sequence[str]) -> str:
    """An SMT-LIB2 sum (0.0 when empty)."""
    if not terms:
        return "0.0"
    if len(terms) == 1:
        return terms[0]
    return "(+ " + " ".join(terms) + ")"


def violated_window_script(js: JobSet, core: Window, *, seed: int = 0) -> str:
    """The `violated-window` instance for a rejection's core (expected: unsat, core = all its jobs)."""
    p = js.places
    jobs = tuple(sorted(set(core.jobs)))
    a, b = _window_ends(js, jobs)
    lines = _header(js, jobs, ENCODING_VIOLATED_WINDOW, "unsat (the core's jobs do not fit their window)",
                    seed, [f"core: {len(jobs)} job(s); window [R_{a}, D_{b}]"
                           f" = [{_lit(js.r[a], p)}, {_lit(js.d[b], p)}]"], cores=True)
    lines.extend(_facts(js, jobs))
    # The PDC constraint of the window: if the jobs lie inside it, their demand fits its length.
    fits = f"(<= {_sum([f'C_{k}' for k in jobs])} (- D_{b} R_{a}))"
    inside = _inside(a, b, jobs)
    if inside:
        fits = "(=> (and " + " ".join(inside) + f") {fits})"
    lines.append(f"(assert {fits})")
    lines.append("(check-sat)")
    lines.append("(get-unsat-core)")
    lines.append("(exit)")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------------
# Evaluation

_CORE_NAME = re.compile(r"job_(\d+)")
_SYMBOL = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")

# Z3 gets the script in slices of whole lines (its command context keeps its state between calls), so
# the deadline also bounds parsing: Z3's own timeout does not, and parsing dominates large instances.
_SLICE_CHARS = 1 << 16
_REINTERRUPT_S = 0.005
_BACKGROUND_FREE_CHARS = 1 << 20


def parse_output(text: str, want_core: bool) -> tuple[Answer, tuple[int, ...] | None]:
    """Z3's printed output → (answer, core).

    The first thing printed must be the check-sat answer: an `(error ...)` before it means Z3 skipped a
    command and went on, so the answer is `unknown`. After `sat` the failing `(get-unsat-core)` is
    expected; after `unsat` the core is read if it is a clean list of names (else None).
    """
    first, _, rest = text.strip().partition("\n")
    first = first.strip()
    if first == "sat":
        return "sat", None
    if first != "unsat":
        return "unknown", None
    if not want_core:
        return "unsat", None
    rest = rest.strip()
    end = rest.find(")")
    if not rest.startswith("(") or end < 0:
        return "unsat", None
    names = rest[1:end].split()
    if not all(map(_SYMBOL.fullmatch, names)) or names[:1] == ["error"]:
        return "unsat", None
    core = sorted({int(m.group(1)) for m in map(_CORE_NAME.fullmatch, names) if m is not None})
    return "unsat", tuple(core)


def script_slices(script: str) -> list[str]:
    """The script cut at line ends into pieces of about _SLICE_CHARS (every line holds whole commands)."""
    out: list[str] = []
    start, n = 0, len(script)
    while start < n:
        cut = script.find("\n", min(start + _SLICE_CHARS, n - 1))
        end = n if cut < 0 else cut + 1
        out.append(script[start:end])
        start = end
    return out


def _release(ctx: z3.Context, size: int) -> None:
    """Free a context; a large one on a helper thread (Z3 needs ~1 s to free 100 000 jobs' terms)."""
    if size < _BACKGROUND_FREE_CHARS:
        del ctx
        return
    raw = ctx.ctx
    ctx.owner = False  # the helper thread frees it, not Context.__del__
    threading.Thread(target=z3.Z3_del_context, args=(raw,), name="z3-free").start()


class _FreshContexts:
    """Never-used Z3 contexts made ahead of time on a background thread.

    Each check still gets a context of its own that nothing else ever touched (threads, SPEC §3); only the
    2-8 ms it costs Z3 to create one moves off the request path.
    """

    def __init__(self, spare: int = 2) -> None:
        self._spare = spare
        self._queue: queue.SimpleQueue[z3.Context] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._filling = False

    def take(self) -> z3.Context:
        try:
            ctx = self._queue.get_nowait()
        except queue.Empty:
            ctx = z3.Context()
        self.refill()
        return ctx

    def refill(self) -> None:
        with self._lock:
            if self._filling:
                return
            self._filling = True
        threading.Thread(target=self._fill, name="z3-contexts", daemon=True).start()

    def _fill(self) -> None:
        try:
            while self._queue.qsize() < self._spare:
                self._queue.put(z3.Context())
        finally:
            with self._lock:
                self._filling = False


_contexts = _FreshContexts()


def warm_up() -> None:
    """Load Z3's solvers once (the first check in a process is ~10 ms slower) and make spare contexts."""
    evaluate("(set-logic QF_LRA)(declare-const x Real)(assert (>= x 0.0))(check-sat)\n", timeout_ms=5000)
    _contexts.refill()


def evaluate(script: str, *, timeout_ms: int, want_core: bool = False) -> tuple[Answer, tuple[int, ...] | None]:
    """Run a whole SMT-LIB2 script in a fresh Z3 context; past `timeout_ms` the answer is `unknown`.

    The timeout is enforced here, not by `(set-option :timeout N)`: Z3 stores that option in its
    process-global parameters (it would leak into every other solver and thread), and it does not cover
    parsing. From the deadline on, a watcher interrupts this context (and only it) until Z3 returns.
    """
    if timeout_ms < 1:
        raise ValueError("timeout_ms must be at least 1")
    deadline = time.perf_counter() + timeout_ms / 1000.0
    ctx = _contexts.take()
    lock = threading.Lock()
    finished = threading.Event()

    def watch() -> None:
        if finished.wait(timeout_ms / 1000.0):
            return
        while True:
            with lock:
                if finished.is_set():
                    return
                z3.Z3_interrupt(ctx.ref())
            if finished.wait(_REINTERRUPT_S):
                return

    watcher = threading.Thread(target=watch, name="z3-deadline", daemon=True)
    watcher.start()
    output: list[str] = []
    cut_short = False
    try:
        for part in script_slices(script):
            if time.perf_counter() >= deadline:
                cut_short = True
                break
            output.append(str(z3.Z3_eval_smtlib2_string(ctx.ref(), part)))
    except z3.Z3Exception as exc:
        # Z3 raises on an `(error ...)` line; the text holds what it printed up to and with the error, and
        # parse_output decides whether an answer came first.
        value = exc.value
        output.append(value.decode("utf-8", "replace") if isinstance(value, bytes) else str(value))
        output.append("\n(error)\n")
    finally:
        with lock:
            finished.set()
    watcher.join()
    _release(ctx, len(script))
    if cut_short:
        return "unknown", None
    # A clean answer that lands just after the deadline is still Z3's answer; an interrupted check
    # prints `unknown`.
    return parse_output("".join(output), want_core)


def _outcome(encoding: str, script: str, answer: Answer, core: tuple[int, ...] | None,
             started: float, built: float) -> SmtOutcome:
    now = time.perf_counter()
    return SmtOutcome(answer=answer, encoding=encoding, script=script,
                      sha256=hashlib.sha256(script.encode("utf-8")).hexdigest(), core=core,
                      solver=solver_name(), elapsed_ms=(now - started) * 1000.0,
                      build_ms=(built - started) * 1000.0)


def confirm_infeasible(js: JobSet, core: Window, *, timeout_ms: int, seed: int = 0) -> SmtOutcome:
    """Z3's check that the core's window is violated (`violated-window`; expect unsat and its core)."""
    started = time.perf_counter()
    script = violated_window_script(js, core, seed=seed)
    built = time.perf_counter()
    answer, z3_core = evaluate(script, timeout_ms=timeout_ms, want_core=True)
    return _outcome(ENCODING_VIOLATED_WINDOW, script, answer, z3_core, started, built)


# ---------------------------------------------------------------------------------------------------
# The naive baseline (SPEC §10)


def naive_solver(js: JobSet, *, timeout_ms: int) -> tuple[z3.Context, z3.Solver]:
    """The naive instance (SPEC §10): every release/deadline window as one constraint, via Z3's Python API."""
    ctx = z3.Context()
    solver = z3.Solver(ctx=ctx)
    solver.set("timeout", int(timeout_ms))
    solver.set("random_seed", 0)
    n, scale = len(js), js.scale
    cs = [z3.Real(f"C_{i}", ctx) for i in range(n)]
    for i in range(n):
        solver.add(cs[i] == z3.RealVal(f"{js.c[i]}/{scale}", ctx), cs[i] >= 0)
    deadlines = sorted(set(js.d))
    by_deadline = sorted(range(n), key=lambda i: js.d[i])
    for t1 in sorted(set(js.r)):
        eligible = [i for i in by_deadline if js.r[i] >= t1]
        inside: list[z3.ArithRef] = []
        pos = 0
        for t2 in deadlines:
            if t2 < t1:
                continue
            while pos < len(eligible) and js.d[eligible[pos]] <= t2:
                inside.append(cs[eligible[pos]])
                pos += 1
            if inside:
                solver.add(z3.Sum(inside) <= z3.RealVal(f"{t2 - t1}/{scale}", ctx))
    return ctx, solver


def naive_check(js: JobSet, *, timeout_ms: int) -> str:
    """The baseline the gate is benchmarked against: the naive instance, one solver call.

    Answers `sat`, `unsat` or `unknown` (its timeout covers the solver call, not building the instance).
    """
    ctx, solver = naive_solver(js, timeout_ms=timeout_ms)
    result = solver.check()
    answer = "sat" if result == z3.sat else "unsat" if result == z3.unsat else "unknown"
    del solver, ctx
    return answer
