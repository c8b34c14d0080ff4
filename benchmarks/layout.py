"""Layout figures of a checkout: package-root modules, long files and functions, in-function imports, test tiers.

    python benchmarks/layout.py [--before DIR] [--tests] [--json PATH]

``--before DIR`` measures a second checkout (e.g. a ``git worktree`` at an older commit) in the
same table; ``--tests`` also times ``pytest -m "not slow"`` and the whole suite of this checkout
(the README's command, with the project's ``addopts``), one after the other.
"""

from __future__ import annotations

import argparse
import ast
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import torch  # noqa: E402
from _common import machine_info, markdown_table  # noqa: E402

LONG_FILE, LONG_FUNCTION = 400, 80


def _imports_inside(fn: ast.AST) -> list[ast.Import | ast.ImportFrom]:
    """Import statements nested in a function body (not the function's own node)."""
    return [n for n in ast.walk(fn) if isinstance(n, (ast.Import, ast.ImportFrom))]


def _is_own(node: ast.Import | ast.ImportFrom) -> bool:
    """True for an import of the package itself (absolute ``uq4r...`` or relative)."""
    if isinstance(node, ast.ImportFrom):
        return node.level > 0 or (node.module or "").split(".")[0] == "uq4r"
    return any(a.name.split(".")[0] == "uq4r" for a in node.names)


def code_stats(root: Path) -> dict[str, Any]:
    """Checkout root -> counts of the ``uq4r`` package's layout (and the lists behind them)."""
    pkg = root / "uq4r"
    if not pkg.is_dir():
        raise FileNotFoundError(f"no uq4r package under {root}")
    long_files: list[tuple[str, int]] = []
    long_functions: list[tuple[str, int]] = []
    inner = inner_own = 0
    for path in sorted(pkg.rglob("*.py")):
        src = path.read_text()
        rel = str(path.relative_to(root))
        if src.count("\n") > LONG_FILE:
            long_files.append((rel, src.count("\n")))
        for node in ast.walk(ast.parse(src)):
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            length = (node.end_lineno or node.lineno) - node.lineno + 1
            if length > LONG_FUNCTION:
                long_functions.append((f"{rel}:{node.name}", length))
            # nested functions are walked on their own too: count each import at its innermost function only
            direct = [n for n in _imports_inside(node) if _innermost(node, n)]
            inner += len(direct)
            inner_own += sum(_is_own(n) for n in direct)
    readme = root / "README.md"
    return {
        "root_modules": len(list(pkg.glob("*.py"))),
        "files_over_400_lines": len(long_files),
        "functions_over_80_lines": len(long_functions),
        "in_function_imports": inner,
        "in_function_imports_of_uq4r": inner_own,
        "readme_lines": readme.read_text().count("\n") if readme.exists() else 0,
        "long_files": long_files,
        "long_functions": long_functions,
    }


def _innermost(fn: ast.AST, imp: ast.AST) -> bool:
    """True when no function nested in ``fn`` also contains ``imp``."""
    for child in ast.walk(fn):
        if child is not fn and isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
            if any(n is imp for n in ast.walk(child)):
                return False
    return True


def time_tests(root: Path, *extra: str) -> dict[str, Any]:
    """Checkout root -> wall seconds and the last summary line of ``python -m pytest -q EXTRA``."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", *extra], cwd=root, capture_output=True, text=True)
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    return {"wall_s": round(time.perf_counter() - t0, 1), "rc": proc.returncode, "summary": lines[-1] if lines else ""}


def main(argv: list[str] | None = None) -> int:
    """Print the table; write JSON with ``--json``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, help="a second checkout to measure beside this one")
    ap.add_argument("--tests", action="store_true", help="also time this checkout's fast tier and whole suite")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    roots = {"after": Path(__file__).resolve().parents[1]}
    if args.before:
        roots = {"before": args.before.resolve(), **roots}
    result: dict[str, Any] = {"machine": machine_info(torch.device("cpu")), "checkouts": {}}
    for name, root in roots.items():
        entry = code_stats(root)
        if args.tests and name == "after":
            entry["fast_tier"] = time_tests(root, "-m", "not slow")
            entry["whole_suite"] = time_tests(root)
        result["checkouts"][name] = entry
    keys = [k for k, v in next(iter(result["checkouts"].values())).items() if isinstance(v, int)]
    rows = [[k] + [result["checkouts"][n][k] for n in roots] for k in keys]
    if args.tests:
        for tier in ("fast_tier", "whole_suite"):
            rows.append([f"{tier} wall s"] + [result["checkouts"][n].get(tier, {}).get("wall_s", "-") for n in roots])
    print(markdown_table(["figure", *roots], rows))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
