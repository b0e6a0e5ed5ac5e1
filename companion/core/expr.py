"""Safe arithmetic expressions of time for mission files (``"2 + 0.2*t"``), compiled to numpy.

Only numbers, ``t``, previously defined names, + - * / ** and a few functions are allowed; anything
else (attribute access, calls of other names, ...) is rejected when the mission is loaded.
"""

from __future__ import annotations

import ast
from collections.abc import Callable, Mapping

import numpy as np

FUNCTIONS: dict[str, Callable[..., np.ndarray]] = {
    "sin": np.sin, "cos": np.cos, "tan": np.tan, "exp": np.exp, "sqrt": np.sqrt, "log": np.log,
    "atan2": np.arctan2, "tanh": np.tanh, "abs": np.abs, "minimum": np.minimum, "maximum": np.maximum,
}
ARITY = {"atan2": 2, "minimum": 2, "maximum": 2}  # the others take one argument
CONSTANTS = {"pi": np.pi, "e": np.e}
_BINOPS = {ast.Add: np.add, ast.Sub: np.subtract, ast.Mult: np.multiply, ast.Div: np.divide, ast.Pow: np.power}


class ExpressionError(ValueError):
    pass


def compile_expr(text: str, names: tuple[str, ...] = ("t",)) -> Callable[[Mapping[str, np.ndarray]], np.ndarray]:
    """Compile ``text`` into ``fn(env)`` where ``env`` maps each of ``names`` to an array."""
    try:
        tree = ast.parse(text, mode="eval")
    except SyntaxError as exc:
        raise ExpressionError(f"cannot parse {text!r}: {exc.msg}") from None
    except (MemoryError, RecursionError, ValueError):  # "-" * 100000 + "t", a NUL byte
        raise ExpressionError(f"cannot parse {text[:40]!r}...: too long, nested too deeply or not text") from None

    def build(node: ast.AST) -> Callable[[Mapping[str, np.ndarray]], np.ndarray]:
        if isinstance(node, ast.Expression):
            return build(node.body)
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) and not isinstance(node.value, bool):
            try:
                value = float(node.value)
            except OverflowError:
                value = float("inf")
            if not np.isfinite(value):  # 1e999
                raise ExpressionError(f"number {node.value!r} is not finite in {text!r}")
            return lambda env: value
        if isinstance(node, ast.Name):
            if node.id in names:
                key = node.id
                return lambda env: env[key]
            if node.id in CONSTANTS:
                value = CONSTANTS[node.id]
                return lambda env: value
            raise ExpressionError(f"unknown name {node.id!r} in {text!r}; allowed: {', '.join(names)}")
        if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
            op, left, right = _BINOPS[type(node.op)], build(node.left), build(node.right)
            return lambda env: op(left(env), right(env))
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            inner = build(node.operand)
            if isinstance(node.op, ast.USub):
                return lambda env: -inner(env)
            return inner
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in FUNCTIONS
                and not node.keywords):
            fn = FUNCTIONS[node.func.id]
            arity = ARITY.get(node.func.id, 1)
            if len(node.args) != arity:
                raise ExpressionError(f"{node.func.id}() takes {arity} argument{'s' if arity > 1 else ''}, "
                                      f"got {len(node.args)} in {text!r}")
            args = [build(a) for a in node.args]
            return lambda env: fn(*[a(env) for a in args])
        raise ExpressionError(f"unsupported construct {type(node).__name__} in {text!r}")

    try:
        return build(tree)
    except RecursionError:
        raise ExpressionError(f"{text[:40]!r}...: nested too deeply") from None
