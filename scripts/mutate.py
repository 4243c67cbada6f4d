#!/usr/bin/env python3
"""A small mutation tester: does a test file notice when one operator of a module changes?

    python scripts/mutate.py clients/executor.py --tests tests/test_client_executor.py
    python scripts/mutate.py clients/protocol.py --tests tests/test_client_protocol.py \\
        --functions _check_msgpack_structure,decode_request --ignore docs/mutation.md
    python scripts/mutate.py service/runtime.py --tests tests/test_service_runtime.py --list

The module is parsed with ``ast``; every single-point mutant of the selected code is
written over the module file in turn and the tests are run against it
(``python -m pytest -x -q -p no:cacheprovider TESTS``, one process at a time, with a
timeout). A mutant the tests fail on is *killed*; one they pass is a *survivor*, a
behaviour the tests do not pin down (or an equivalent mutant: a change that no input
can tell apart, to be listed with ``--skip`` or in an ``--ignore`` file). The score is
killed / (killed + survived); timeouts are reported on their own.

Mutations (each mutant changes one thing):

- comparisons: ``<`` -> ``<=``, ``>=``; ``<=`` -> ``<``, ``>``; ``>`` -> ``>=``, ``<=``;
  ``>=`` -> ``>``, ``<``; ``==`` <-> ``!=``; ``is`` <-> ``is not``; ``in`` <-> ``not in``
- arithmetic: ``+`` <-> ``-``, ``*`` <-> ``/``, ``//`` -> ``/``, ``%`` -> ``//``,
  ``**`` -> ``*``, ``&`` <-> ``|``, ``<<`` <-> ``>>`` (also in augmented assignments)
- ``and`` <-> ``or``; ``not x`` -> ``x``
- numeric constants: ``c`` -> ``c + 1`` (so ``0`` -> ``1``); ``True`` <-> ``False``
- raise guards: ``if cond: raise ...`` -> ``if False: raise ...``

Not mutated: annotations, f-string contents, lines marked ``# pragma: no mutate``.

Each mutant is made by rewriting the source text of just the mutated expression
(fully parenthesised, so operator precedence cannot shift) and checked by parsing
the result: its AST must equal the original's with exactly that one change, or the
mutant is dropped. Line numbers stay those of the original file.

Safety. The original bytes (and mtime) are restored in a ``finally`` after every
mutant, on Ctrl-C and on SIGTERM, and compared byte for byte at the end. A copy also
waits in the temp directory while a run is under way; a run that finds one left by
a killed run refuses to start until the module is restored from it. Test processes
never write bytecode (a stale ``.pyc`` of a mutant cannot be picked up). The tool
lowers its own priority (``--nice``, default 15) and its test processes inherit it.

Ids. A mutant is named ``LINE:OP`` (``OP`` e.g. ``lt-le``, ``add-sub``, ``and-or``,
``not-drop``, ``const-4096-4097``, ``true-false``, ``guard-off``; a second mutant of
the same kind on a line gets ``#2``). ``--skip LINE:OP`` (or ``--skip LINE``) leaves
mutants out; ``--ignore FILE`` reads every ```PATH:LINE:OP``` written in backquotes
in FILE (a Markdown list of equivalent mutants with their reasons, say) that names
this module.

Exit status: 0 when no mutant survived (skipped ones aside), 1 when some did, 2 on
a usage error or a failing baseline.
"""

from __future__ import annotations

import argparse
import ast
import copy
import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

# --------------------------------------------------------------------------------------
# mutation operators
# --------------------------------------------------------------------------------------

CMP_SWAPS: dict[type, tuple[type, ...]] = {
    ast.Lt: (ast.LtE, ast.GtE),
    ast.LtE: (ast.Lt, ast.Gt),
    ast.Gt: (ast.GtE, ast.LtE),
    ast.GtE: (ast.Gt, ast.Lt),
    ast.Eq: (ast.NotEq,),
    ast.NotEq: (ast.Eq,),
    ast.Is: (ast.IsNot,),
    ast.IsNot: (ast.Is,),
    ast.In: (ast.NotIn,),
    ast.NotIn: (ast.In,),
}
BIN_SWAPS: dict[type, tuple[type, ...]] = {
    ast.Add: (ast.Sub,),
    ast.Sub: (ast.Add,),
    ast.Mult: (ast.Div,),
    ast.Div: (ast.Mult,),
    ast.FloorDiv: (ast.Div,),
    ast.Mod: (ast.FloorDiv,),
    ast.Pow: (ast.Mult,),
    ast.BitAnd: (ast.BitOr,),
    ast.BitOr: (ast.BitAnd,),
    ast.LShift: (ast.RShift,),
    ast.RShift: (ast.LShift,),
}
BOOL_SWAPS: dict[type, type] = {ast.And: ast.Or, ast.Or: ast.And}

SYMBOL = {
    ast.Lt: "<", ast.LtE: "<=", ast.Gt: ">", ast.GtE: ">=", ast.Eq: "==", ast.NotEq: "!=",
    ast.Is: "is", ast.IsNot: "is not", ast.In: "in", ast.NotIn: "not in",
    ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.FloorDiv: "//", ast.Mod: "%",
    ast.Pow: "**", ast.BitAnd: "&", ast.BitOr: "|", ast.LShift: "<<", ast.RShift: ">>",
    ast.And: "and", ast.Or: "or",
}
SHORT = {
    ast.Lt: "lt", ast.LtE: "le", ast.Gt: "gt", ast.GtE: "ge", ast.Eq: "eq", ast.NotEq: "ne",
    ast.Is: "is", ast.IsNot: "isnot", ast.In: "in", ast.NotIn: "notin",
    ast.Add: "add", ast.Sub: "sub", ast.Mult: "mul", ast.Div: "div", ast.FloorDiv: "floordiv", ast.Mod: "mod",
    ast.Pow: "pow", ast.BitAnd: "bitand", ast.BitOr: "bitor", ast.LShift: "lshift", ast.RShift: "rshift",
    ast.And: "and", ast.Or: "or",
}


@dataclass
class Mutant:
    line: int
    op: str  # short id of the mutation, unique on its line once numbered
    label: str  # what changed, for people
    function: str  # qualified name of the enclosing function ("<module>" outside any)
    start: int  # byte offsets of the replaced span in the original source
    end: int
    replacement: bytes
    node_index: int  # position of the mutated node in ast.walk order
    change: str  # how to change that node in the expected AST (see _expected_tree)
    arg: object = None
    status: str = "pending"
    seconds: float = 0.0
    detail: str = ""

    @property
    def key(self) -> str:
        return f"{self.line}:{self.op}"


@dataclass
class Source:
    path: Path
    data: bytes
    tree: ast.Module
    line_starts: list[int] = field(default_factory=list)

    @classmethod
    def read(cls, path: Path) -> "Source":
        data = path.read_bytes()
        tree = ast.parse(data, filename=str(path))
        starts, pos = [], 0
        for line in data.splitlines(keepends=True):
            starts.append(pos)
            pos += len(line)
        starts.append(pos)
        return cls(path, data, tree, starts)

    def offset(self, lineno: int, col: int) -> int:
        return self.line_starts[lineno - 1] + col  # ast columns are UTF-8 byte offsets

    def span(self, node: ast.AST) -> tuple[int, int]:
        return self.offset(node.lineno, node.col_offset), self.offset(node.end_lineno, node.end_col_offset)

    def seg(self, node: ast.AST) -> bytes:
        a, b = self.span(node)
        return self.data[a:b]

    def line_text(self, lineno: int) -> str:
        return self.data[self.line_starts[lineno - 1]:self.line_starts[lineno]].decode("utf-8", "replace")


def _par(b: bytes) -> bytes:
    return b"(" + b + b")"


class _Collector(ast.NodeVisitor):
    """Walks the module and proposes mutants for the nodes in the selected functions."""

    def __init__(self, src: Source, functions: set[str] | None):
        self.src = src
        self.functions = functions
        self.index = {id(n): i for i, n in enumerate(ast.walk(src.tree))}
        self.stack: list[str] = []
        self.selected_depth = 0  # > 0 inside a selected function/class
        self.mutants: list[Mutant] = []

    # -- scoping ------------------------------------------------------------------------
    def _scope(self, node, name: str) -> None:
        self.stack.append(name)
        qual = ".".join(self.stack)
        hit = self.functions is not None and (name in self.functions or qual in self.functions)
        self.selected_depth += hit
        for dec in getattr(node, "decorator_list", []):
            self.visit(dec)
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            self._visit_args(node.args)
        for stmt in node.body:
            self.visit(stmt)
        self.selected_depth -= hit
        self.stack.pop()

    def _visit_args(self, args: ast.arguments) -> None:  # defaults only: annotations are not code
        for d in [*args.defaults, *[d for d in args.kw_defaults if d is not None]]:
            self.visit(d)

    def visit_FunctionDef(self, node):
        self._scope(node, node.name)

    visit_AsyncFunctionDef = visit_FunctionDef

    def visit_ClassDef(self, node):
        for b in [*node.bases, *[k.value for k in node.keywords]]:
            self.visit(b)
        self._scope(node, node.name)

    def visit_Lambda(self, node):
        self._visit_args(node.args)
        self.visit(node.body)

    def visit_AnnAssign(self, node):  # the annotation is not code
        self.visit(node.target)
        if node.value is not None:
            self.visit(node.value)

    def visit_JoinedStr(self, node):  # f-strings: positions inside them are not reliable
        return

    @property
    def active(self) -> bool:
        return self.functions is None or self.selected_depth > 0

    def _skip_line(self, node) -> bool:
        return "pragma: no mutate" in self.src.line_text(node.lineno)

    def _add(self, node, op, label, span, replacement, change, arg=None, line=None):
        if not self.active or self._skip_line(node):
            return
        self.mutants.append(Mutant(line or node.lineno, op, label, ".".join(self.stack) or "<module>", span[0],
                                   span[1], replacement, self.index[id(node)], change, arg))

    # -- operators ------------------------------------------------------------------------
    def visit_BinOp(self, node):
        s = self.src
        for new in BIN_SWAPS.get(type(node.op), ()):
            rep = _par(_par(s.seg(node.left)) + f" {SYMBOL[new]} ".encode() + _par(s.seg(node.right)))
            self._add(node, f"{SHORT[type(node.op)]}-{SHORT[new]}", f"`{SYMBOL[type(node.op)]}` -> `{SYMBOL[new]}`",
                      s.span(node), rep, "binop", new)
        self.generic_visit(node)

    def visit_AugAssign(self, node):
        s = self.src
        for new in BIN_SWAPS.get(type(node.op), ()):
            a, _ = s.span(node.target)
            _, b = s.span(node.value)
            rep = s.seg(node.target) + f" {SYMBOL[new]}= ".encode() + _par(s.seg(node.value))
            self._add(node, f"{SHORT[type(node.op)]}-{SHORT[new]}",
                      f"`{SYMBOL[type(node.op)]}=` -> `{SYMBOL[new]}=`", (a, b), rep, "binop", new)
        self.generic_visit(node)

    def visit_Compare(self, node):
        s = self.src
        for i, op in enumerate(node.ops):
            for new in CMP_SWAPS.get(type(op), ()):
                parts = [_par(s.seg(node.left))]
                for j, (o, c) in enumerate(zip(node.ops, node.comparators)):
                    sym = SYMBOL[new] if j == i else SYMBOL[type(o)]
                    parts.append(f" {sym} ".encode() + _par(s.seg(c)))
                self._add(node, f"{SHORT[type(op)]}-{SHORT[new]}", f"`{SYMBOL[type(op)]}` -> `{SYMBOL[new]}`",
                          s.span(node), _par(b"".join(parts)), "cmp", (i, new))
        self.generic_visit(node)

    def visit_BoolOp(self, node):
        s = self.src
        new = BOOL_SWAPS[type(node.op)]
        rep = _par(f" {SYMBOL[new]} ".encode().join(_par(s.seg(v)) for v in node.values))
        self._add(node, f"{SHORT[type(node.op)]}-{SHORT[new]}", f"`{SYMBOL[type(node.op)]}` -> `{SYMBOL[new]}`",
                  s.span(node), rep, "boolop", new)
        self.generic_visit(node)

    def visit_UnaryOp(self, node):
        if isinstance(node.op, ast.Not):
            s = self.src
            self._add(node, "not-drop", "`not x` -> `x`", s.span(node), _par(s.seg(node.operand)), "notdrop")
        self.generic_visit(node)

    def visit_Constant(self, node):
        v = node.value
        if isinstance(v, bool):
            new: object = not v
            self._add(node, f"{str(v).lower()}-{str(new).lower()}", f"`{v}` -> `{new}`", self.src.span(node),
                      repr(new).encode(), "const", new)
        elif isinstance(v, (int, float)):
            new = v + 1
            self._add(node, f"const-{v!r}-{new!r}", f"`{v!r}` -> `{new!r}`", self.src.span(node),
                      repr(new).encode(), "const", new)

    def visit_If(self, node):
        if len(node.body) == 1 and isinstance(node.body[0], ast.Raise):
            s = self.src
            self._add(node, "guard-off", "raise guard -> `if False:`", s.span(node.test), b"False", "guard",
                      line=node.test.lineno)
        self.generic_visit(node)


def _expected_tree(src: Source, m: Mutant) -> ast.Module:
    """The original AST with the mutant's one change applied."""
    tree = copy.deepcopy(src.tree)
    node = list(ast.walk(tree))[m.node_index]
    if m.change == "binop":
        node.op = m.arg()
    elif m.change == "cmp":
        i, new = m.arg
        node.ops[i] = new()
    elif m.change == "boolop":
        node.op = m.arg()
    elif m.change == "notdrop":
        _replace_child(tree, node, node.operand)
    elif m.change == "const":
        node.value = m.arg
    elif m.change == "guard":
        node.test = ast.Constant(False)
    else:
        raise ValueError(m.change)
    return tree


def _replace_child(tree: ast.AST, old: ast.AST, new: ast.AST) -> None:
    for parent in ast.walk(tree):
        for name, value in ast.iter_fields(parent):
            if value is old:
                setattr(parent, name, new)
                return
            if isinstance(value, list):
                for k, item in enumerate(value):
                    if item is old:
                        value[k] = new
                        return
    raise LookupError("node not found")


def mutant_source(src: Source, m: Mutant) -> bytes:
    return src.data[:m.start] + m.replacement + src.data[m.end:]


def collect(src: Source, functions: set[str] | None) -> tuple[list[Mutant], list[str]]:
    """All verified mutants of ``src`` (in the selected functions) and warnings for the
    ones dropped because their text did not parse back to the intended AST."""
    col = _Collector(src, functions)
    col.visit(src.tree)
    mutants, warnings = [], []
    seen: dict[str, int] = {}
    for m in sorted(col.mutants, key=lambda m: (m.line, m.start, m.op)):
        n = seen[m.key] = seen.get(m.key, 0) + 1
        if n > 1:
            m.op = f"{m.op}#{n}"
        try:
            got = ast.dump(ast.parse(mutant_source(src, m)))
            ok = got == ast.dump(_expected_tree(src, m))
        except SyntaxError:
            ok = False
        if ok:
            mutants.append(m)
        else:
            warnings.append(f"dropped {src.path}:{m.key} ({m.label}): its text does not parse to the intended AST")
    return mutants, warnings


def defined_functions(tree: ast.Module) -> set[str]:
    names: set[str] = set()

    def walk(body, prefix):
        for n in body:
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                names.add(n.name)
                names.add(prefix + n.name)
                walk(n.body, prefix + n.name + ".")

    walk(tree.body, "")
    return names


# --------------------------------------------------------------------------------------
# running
# --------------------------------------------------------------------------------------


class _Terminated(BaseException):
    pass


def _on_sigterm(signum, frame):
    raise _Terminated()


def run_tests(python: str, tests: list[str], timeout: float, cwd: Path) -> tuple[str, float, str]:
    """('passed' | 'failed' | 'timeout', seconds, last output line)."""
    cmd = [python, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests]
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        _kill_group(proc)
        return "timeout", time.perf_counter() - t0, ""
    except BaseException:
        _kill_group(proc)
        raise
    lines = [ln for ln in out.decode("utf-8", "replace").splitlines() if ln.strip()]
    last = lines[-1] if lines else ""
    return ("passed" if proc.returncode == 0 else "failed"), time.perf_counter() - t0, last


def _kill_group(proc: subprocess.Popen) -> None:
    """End the test process this tool started (and its children, its own session)."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


def _backup_path(module: Path) -> Path:
    h = hashlib.sha256(str(module.resolve()).encode()).hexdigest()[:16]
    return Path(tempfile.gettempdir()) / f"mutate-{h}-{module.name}.orig"


def read_ignore(files: list[str], module_rel: str) -> dict[str, str]:
    """``{LINE:OP: where}`` from the backquoted ``PATH:LINE:OP`` entries of the files."""
    pat = re.compile(r"`([^`\s:]+):(\d+):([^`\s]+)`")
    out: dict[str, str] = {}
    for f in files:
        for n, line in enumerate(Path(f).read_text(encoding="utf-8").splitlines(), 1):
            for path, lineno, op in pat.findall(line):
                if Path(path).as_posix() == module_rel:
                    out[f"{lineno}:{op}"] = f"{f}:{n}"
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("module", help="the Python file to mutate (relative to the working directory)")
    ap.add_argument("--tests", action="append", required=True, help="a test file or node id (repeatable)")
    ap.add_argument("--functions", default="", help="comma-separated functions/classes (bare or Class.method) "
                                                   "to mutate; default the whole module")
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds per test run (default 60)")
    ap.add_argument("--list", action="store_true", help="list the mutants and exit")
    ap.add_argument("--show", action="store_true", help="with --list: print each mutant's replacement text")
    ap.add_argument("--skip", action="append", default=[], help="LINE:OP or LINE to leave out (repeatable)")
    ap.add_argument("--ignore", action="append", default=[],
                    help="a file whose backquoted `PATH:LINE:OP` entries are equivalent mutants (repeatable)")
    ap.add_argument("--only", action="append", default=[], help="run only these LINE:OP or LINE (repeatable)")
    ap.add_argument("--nice", type=int, default=15, help="raise this process's niceness to at least this")
    ap.add_argument("--python", default=sys.executable, help="interpreter for the tests (default this one)")
    ap.add_argument("--json", help="write the results to this file")
    args = ap.parse_args(argv)

    module = Path(args.module)
    if not module.is_file() or module.suffix != ".py":
        ap.error(f"{module} is not a Python file")
    cwd = Path.cwd()
    try:
        module_rel = module.resolve().relative_to(cwd.resolve()).as_posix()
    except ValueError:
        module_rel = module.as_posix()
    backup = _backup_path(module)
    if backup.exists():
        if backup.read_bytes() != module.read_bytes():
            print(f"error: {backup} exists and differs from {module}: an earlier run was killed with a mutant in "
                  f"place. Restore it (cp {backup} {module}) and delete the copy, then run again.", file=sys.stderr)
            return 2
        backup.unlink()

    src = Source.read(module)
    functions = {f.strip() for f in args.functions.split(",") if f.strip()} or None
    if functions:
        unknown = functions - defined_functions(src.tree)
        if unknown:
            ap.error(f"no function or class named {sorted(unknown)} in {module}")
    mutants, warnings = collect(src, functions)
    for w in warnings:
        print("warning:", w, file=sys.stderr)

    ignored = read_ignore(args.ignore, module_rel)
    skip = set(args.skip)
    for m in mutants:
        if m.key in skip or str(m.line) in skip:
            m.status, m.detail = "skipped", "--skip"
        elif m.key in ignored:
            m.status, m.detail = "equivalent", ignored[m.key]
        elif args.only and m.key not in args.only and str(m.line) not in args.only:
            m.status = "not-run"
    for key in sorted(set(ignored) - {m.key for m in mutants}):
        print(f"warning: ignore entry {module_rel}:{key} ({ignored[key]}) matches no mutant", file=sys.stderr)

    if args.list:
        for m in mutants:
            tag = "" if m.status == "pending" else f"  [{m.status}]"
            col = m.start - src.line_starts[m.line - 1]
            print(f"{module_rel}:{m.key:<28} col {col:<4} {m.function:<32} {m.label}{tag}")
            if args.show:
                print(f"      {src.data[m.start:m.end].decode('utf-8', 'replace')!r}\n"
                      f"   -> {m.replacement.decode('utf-8', 'replace')!r}")
        print(f"{len(mutants)} mutants")
        return 0

    try:
        if os.nice(0) < args.nice:
            os.nice(args.nice - os.nice(0))
    except OSError:
        pass

    todo = [m for m in mutants if m.status == "pending"]
    print(f"{module_rel}: {len(mutants)} mutants, {len(todo)} to run; tests: {' '.join(args.tests)}", flush=True)
    status, secs, last = run_tests(args.python, args.tests, args.timeout, cwd)
    if status != "passed":
        print(f"error: the tests do not pass on the unmutated module ({status}: {last})", file=sys.stderr)
        return 2
    print(f"baseline: passed in {secs:.1f}s", flush=True)

    original, st = src.data, module.stat()
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    backup.write_bytes(original)
    interrupted = False
    try:
        for k, m in enumerate(todo, 1):
            try:
                module.write_bytes(mutant_source(src, m))
                result, m.seconds, m.detail = run_tests(args.python, args.tests, args.timeout, cwd)
            finally:
                module.write_bytes(original)
                os.utime(module, ns=(st.st_atime_ns, st.st_mtime_ns))
            m.status = {"failed": "killed", "passed": "survived", "timeout": "timeout"}[result]
            print(f"[{k:>3}/{len(todo)}] {module_rel}:{m.line} {m.label:<24} {m.status:<8} {m.seconds:5.1f}s"
                  f"  {m.function}", flush=True)
    except (KeyboardInterrupt, _Terminated):
        interrupted = True
        print("interrupted", file=sys.stderr)
    finally:
        if module.read_bytes() != original:
            module.write_bytes(original)
            os.utime(module, ns=(st.st_atime_ns, st.st_mtime_ns))
        restored = module.read_bytes() == original
        if restored:
            backup.unlink(missing_ok=True)
        signal.signal(signal.SIGTERM, previous)
    print(f"{module_rel} restored byte for byte: {restored}" + ("" if restored else f" (copy at {backup})"))
    if not restored:
        return 2

    counts = {s: sum(m.status == s for m in mutants) for s in ("killed", "survived", "timeout", "equivalent",
                                                               "skipped", "not-run", "pending")}
    decided = counts["killed"] + counts["survived"]
    score = counts["killed"] / decided if decided else None
    survivors = [m for m in mutants if m.status == "survived"]
    if survivors:
        print("\nsurvivors:")
        for m in survivors:
            print(f"  {module_rel}:{m.key}  {m.function}  {m.label}\n      {src.line_text(m.line).strip()}")
    print(f"\n{module_rel}: killed {counts['killed']}, survived {counts['survived']}, timeout {counts['timeout']}, "
          f"equivalent {counts['equivalent']}, skipped {counts['skipped']}"
          + (f", not run {counts['not-run'] + counts['pending']}" if counts["not-run"] + counts["pending"] else "")
          + f"; score {'n/a' if score is None else f'{score:.1%}'} (killed / (killed + survived))")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "module": module_rel, "tests": args.tests, "functions": sorted(functions or []), "counts": counts,
            "score": score, "mutants": [{"id": f"{module_rel}:{m.key}", "function": m.function, "label": m.label,
                                         "status": m.status, "seconds": round(m.seconds, 2)} for m in mutants],
        }, indent=1))
    if interrupted:
        return 130
    return 1 if survivors else 0


if __name__ == "__main__":
    sys.exit(main())
