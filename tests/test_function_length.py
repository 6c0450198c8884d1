"""No function in the application's packages needs a scroll to read (issue 17: none over 100 lines)."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIMIT = 100


def _long_functions(limit: int) -> list[str]:
    out = []
    for pkg in ("scanmap", "devices", "pipelines"):
        for f in sorted((ROOT / pkg).rglob("*.py")):
            for node in ast.walk(ast.parse(f.read_text(), str(f))):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    n = node.end_lineno - node.lineno + 1
                    if n > limit:
                        out.append(f"{f.relative_to(ROOT)}:{node.lineno} {node.name} ({n} lines)")
    return out


def test_no_function_over_100_lines():
    assert _long_functions(LIMIT) == []
