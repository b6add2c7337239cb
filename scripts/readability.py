"""How densely a Python file is written: the counts issue 38 set for qdc.py, for any file.

    python scripts/readability.py                  # qdc.py, with its per-section lines
    python scripts/readability.py FILE [FILE ...]  # any files, one table
    python scripts/readability.py --check          # exit 1 when qdc.py breaks its budget

Counted per file: lines; lines over 100 bytes of UTF-8; syntax-tree nodes per code line (non-blank,
not only a comment); characters per non-blank line; assignments to three or more names at once;
walrus operators; assigned lambdas; comments at the end of a line and on a line of their own.
For qdc.py also the lines of each section, a section running from one `# ── ` header comment to
the next; the method is §2.1 to the end of inference (§3.3).
"""

from __future__ import annotations

import argparse
import ast
import io
import os
import sys
import tokenize

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
QDC = os.path.join(REPO, "qdc.py")
# qdc.py's budget (issue 38): lines, lines over 100, the method's share of all lines
BUDGET = {"lines": 900, "over_100": 0, "method_share": 0.60}


def names_assigned(target: ast.expr) -> int:
    """How many names one assignment target binds: a, b = ... counts 2."""
    if isinstance(target, (ast.Tuple, ast.List)):
        return sum(names_assigned(t) for t in target.elts)
    return 1


def comments(text: str) -> tuple[int, int]:
    """(comments at the end of a code line, comments on a line of their own)."""
    trailing = 0
    alone = 0
    code_rows = set()
    comment_rows = []
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type == tokenize.COMMENT:
            comment_rows.append(tok.start[0])
        elif tok.type not in (tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT):
            code_rows.update(range(tok.start[0], tok.end[0] + 1))
    for row in comment_rows:
        if row in code_rows:
            trailing += 1
        else:
            alone += 1
    return trailing, alone


def measure(path: str) -> dict:
    text = open(path, encoding="utf-8").read()
    lines = text.splitlines()
    tree = ast.parse(text)
    nodes = sum(1 for _ in ast.walk(tree))
    code = [s for s in lines if s.strip() and not s.strip().startswith("#")]
    non_blank = [s for s in lines if s.strip()]
    multi = 0
    lambdas = 0
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign):
            if sum(names_assigned(t) for t in node.targets) >= 3:
                multi += 1
            if isinstance(node.value, ast.Lambda):
                lambdas += 1
    walrus = sum(isinstance(n, ast.NamedExpr) for n in ast.walk(tree))
    trailing, alone = comments(text)
    return {
        "file": os.path.relpath(path, REPO),
        "lines": len(lines),
        # in UTF-8 bytes: a multi-byte symbol (R̂, ─) counts as a byte-counting tool sees it
        "over_100": sum(len(s.encode()) > 100 for s in lines),
        "nodes_per_line": round(nodes / max(len(code), 1), 1),
        "chars_per_line": round(sum(len(s) for s in non_blank) / max(len(non_blank), 1)),
        "assign_3plus": multi,
        "walrus": walrus,
        "lambdas": lambdas,
        "end_comments": trailing,
        "own_comments": alone,
    }


def sections(path: str) -> list[tuple[str, int]]:
    """(header, lines) of each `# ── ` section; the lines before the first are 'header'."""
    out = [["header", 0]]
    for line in open(path, encoding="utf-8").read().splitlines():
        if line.startswith("# ── "):
            out.append([line[5:].rstrip("─ ").strip(), 0])
        out[-1][1] += 1
    return [(name, n) for name, n in out]


def method_lines(parts: list[tuple[str, int]]) -> int:
    """Lines of the method: the sections from §2.1 through inference (§3.3 (end))."""
    inside = False
    total = 0
    for name, n in parts:
        if name.startswith("§2.1"):
            inside = True
        if name.startswith("§4"):
            inside = False
        if inside:
            total += n
    return total


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("files", nargs="*", help="files to measure (default: qdc.py)")
    p.add_argument("--check", action="store_true", help="exit 1 when qdc.py breaks its budget")
    args = p.parse_args(argv)
    rows = [measure(f) for f in (args.files or [QDC])]
    keys = list(rows[0])
    print("| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for r in rows:
        print("| " + " | ".join(str(r[k]) for k in keys) + " |")
    if args.files:
        return 0
    parts = sections(QDC)
    print()
    for name, n in parts:
        print(f"{n:5d}  {name}")
    method = method_lines(parts)
    share = method / rows[0]["lines"]
    print(f"method (§2.1 to inference): {method} of {rows[0]['lines']} lines, {share:.0%}")
    broken = []
    if rows[0]["lines"] > BUDGET["lines"]:
        broken.append(f"{rows[0]['lines']} lines (at most {BUDGET['lines']})")
    if rows[0]["over_100"] > BUDGET["over_100"]:
        broken.append(f"{rows[0]['over_100']} lines over 100 characters")
    if share < BUDGET["method_share"]:
        broken.append(f"the method is {share:.0%} of the file (at least 60 %)")
    for problem in broken:
        print(f"qdc.py over budget: {problem}")
    return 1 if args.check and broken else 0


if __name__ == "__main__":
    sys.exit(main())
