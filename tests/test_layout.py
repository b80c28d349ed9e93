"""Size rules (docs/architecture.md, "Layers"): no module over 600 lines and no function over 60 lines
of code in nvsgrasp/, storage/, tasks/, flows/ and bench/, except the rasterizer's kernels listed
here (each with why). Lines of code: a function's lines from its first decorator to its last line,
without its docstring, comments and blank lines (Python's tokenizer decides)."""

from __future__ import annotations

import ast
import io
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("nvsgrasp", "storage", "tasks", "flows", "bench")
MAX_MODULE_LINES = 600
MAX_FUNCTION_CODE_LINES = 60

#: The compiled CPU rasterizer: its numba kernels and their launch code in one module, so that
#: numba's on-disk cache (keyed by the module's file) stays one unit.
LONG_MODULES = frozenset({"nvsgrasp/splat/rasterize_numba.py"})
#: Kernels: one pass over every tile or Gaussian whose loop body shares a dozen or more intermediate
#: values (numba: a `prange` body compiles as one function, helpers would be inlined anyway; torch:
#: the chain rule reuses the forward's tensors in place). Split, each would pass those values around.
LONG_FUNCTIONS = frozenset({
    "nvsgrasp/splat/rasterize_numba.py:_project_backward",  # projection chain rule per Gaussian
    "nvsgrasp/splat/rasterize_numba.py:_composite_forward",  # front-to-back compositing per tile
    "nvsgrasp/splat/rasterize_numba.py:_composite_backward",  # back-to-front gradients per tile
    "nvsgrasp/splat/rasterize.py:backward",  # the torch rasterizer's hand-written backward
    "nvsgrasp/splat/rasterize.py:_plan_tiles",  # tile binning: lists, chunks and blocks in one pass
})


def _modules(root: Path) -> list[tuple[str, str]]:
    """(path relative to root, source) of every .py file in FOLDERS."""
    return [(p.relative_to(root).as_posix(), p.read_text()) for f in FOLDERS for p in sorted((root / f).rglob("*.py"))]


def code_lines(source: str) -> set[int]:
    """Line numbers that hold a token other than a comment or a line break."""
    skip = {tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT, tokenize.ENDMARKER}
    out: set[int] = set()
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type not in skip:
            out.update(range(tok.start[0], tok.end[0] + 1))
    return out


def function_sizes(source: str) -> dict[str, int]:
    """name -> lines of code of every function and method in ``source`` (the longest where a name repeats)."""
    lines = code_lines(source)
    sizes: dict[str, int] = {}
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        doc: range = range(0)
        first = node.body[0]
        if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
            doc = range(first.lineno, first.end_lineno + 1)
        start = min([d.lineno for d in node.decorator_list] + [node.lineno])
        n = sum(1 for k in range(start, node.end_lineno + 1) if k in lines and k not in doc)
        sizes[node.name] = max(n, sizes.get(node.name, 0))
    return sizes


def test_line_counting_skips_docstrings_comments_and_blank_lines():
    src = 'def f(x):\n    """Doc.\n\n    More doc.\n    """\n    # a comment\n\n    y = (x +\n         1)\n    return y\n'
    assert function_sizes(src) == {"f": 4}  # def, the two lines of one statement, return


def test_no_module_over_600_lines():
    long = {rel: src.count("\n") for rel, src in _modules(ROOT)
            if src.count("\n") > MAX_MODULE_LINES and rel not in LONG_MODULES}
    assert not long, f"modules over {MAX_MODULE_LINES} lines: {long}"


def test_no_function_over_60_lines_of_code_outside_the_kernels():
    long, seen = {}, set()
    for rel, src in _modules(ROOT):
        for name, n in function_sizes(src).items():
            seen.add(f"{rel}:{name}")
            if n > MAX_FUNCTION_CODE_LINES and f"{rel}:{name}" not in LONG_FUNCTIONS:
                long[f"{rel}:{name}"] = n
    assert not long, f"functions over {MAX_FUNCTION_CODE_LINES} lines of code: {long}"
    assert LONG_FUNCTIONS <= seen, f"listed kernels that no longer exist: {sorted(LONG_FUNCTIONS - seen)}"
