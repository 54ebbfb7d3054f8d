"""Safe formulas for regressors and inputs: ``sin(t)**2``, ``x2``, ``u``, ``2*sin(t) + 2*sin(3*t)``.

The text is parsed with :func:`ast.parse`, every node is checked against a whitelist of arithmetic
and math functions, and a new tree is built from the allowed nodes only. That tree, never the
config text, is compiled once into a plain Python callable, so evaluating it in the loop costs one
function call.

Variables are ``t`` (s), ``u`` (the drive's input unit) and the state entries ``x1`` .. ``xn``.
"""

from __future__ import annotations

import ast
import math
from collections.abc import Callable, Sequence
from functools import reduce
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from pieso_hil.errors import PiesoError

__all__ = [
    "ARRAY_FUNCTIONS",
    "CONSTANTS",
    "FUNCTIONS",
    "FormulaError",
    "compile_array_vector",
    "compile_of_names",
    "compile_scalar",
    "compile_vector",
    "used_names",
]

MAX_FORMULA_LENGTH = 400
MAX_NODES = 200


def _sign(value: float) -> float:
    if value != value:  # NaN: unknown, as np.sign says (copysign would make it +-1)
        return value
    return math.copysign(1.0, value) if value != 0.0 else 0.0


def _clip(value: float, low: float, high: float) -> float:
    return low if value < low else high if value > high else value


# name -> (callable, number of arguments; None for "one or more")
FUNCTIONS: dict[str, tuple[Callable[..., float], int | None]] = {
    "sin": (math.sin, 1),
    "cos": (math.cos, 1),
    "tan": (math.tan, 1),
    "asin": (math.asin, 1),
    "acos": (math.acos, 1),
    "atan": (math.atan, 1),
    "atan2": (math.atan2, 2),
    "sinh": (math.sinh, 1),
    "cosh": (math.cosh, 1),
    "tanh": (math.tanh, 1),
    "exp": (math.exp, 1),
    "log": (math.log, 1),
    "log10": (math.log10, 1),
    "sqrt": (math.sqrt, 1),
    "abs": (abs, 1),
    "sign": (_sign, 1),
    "floor": (math.floor, 1),
    "ceil": (math.ceil, 1),
    "hypot": (math.hypot, 2),
    "min": (min, None),
    "max": (max, None),
    "clip": (_clip, 3),
}
CONSTANTS: dict[str, float] = {"pi": math.pi, "e": math.e}


def _array_clip(value: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    return np.where(value < low, low, np.where(value > high, high, value))


def _array_min(*values: np.ndarray) -> np.ndarray:
    return reduce(np.minimum, values)


def _array_max(*values: np.ndarray) -> np.ndarray:
    return reduce(np.maximum, values)


#: the same functions, elementwise on arrays (for many observers at once): where the scalar one
#: raises (``sqrt(-1)``, ``log(0)``), these give NaN or inf
ARRAY_FUNCTIONS: dict[str, Callable[..., np.ndarray]] = {
    "sin": np.sin,
    "cos": np.cos,
    "tan": np.tan,
    "asin": np.arcsin,
    "acos": np.arccos,
    "atan": np.arctan,
    "atan2": np.arctan2,
    "sinh": np.sinh,
    "cosh": np.cosh,
    "tanh": np.tanh,
    "exp": np.exp,
    "log": np.log,
    "log10": np.log10,
    "sqrt": np.sqrt,
    "abs": np.abs,
    "sign": np.sign,
    "floor": np.floor,
    "ceil": np.ceil,
    "hypot": np.hypot,
    "min": _array_min,
    "max": _array_max,
    "clip": _array_clip,
}
assert ARRAY_FUNCTIONS.keys() == FUNCTIONS.keys()

_BINARY = (ast.Add, ast.Sub, ast.Mult, ast.Div, ast.Pow, ast.Mod)
_UNARY = (ast.UAdd, ast.USub)


class FormulaError(PiesoError, ValueError):
    """A formula that cannot be compiled; the message names the config field."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


def state_names(order: int) -> list[str]:
    """``x1`` .. ``xn`` for a plant of order n."""
    return [f"x{i}" for i in range(1, order + 1)]


class _Rebuilder:
    """Checks one parsed formula and rebuilds it from whitelisted nodes."""

    def __init__(self, field: str, variables: dict[str, ast.expr]) -> None:
        self.field = field
        self.variables = variables
        self.nodes = 0
        self.names: set[str] = set()

    def fail(self, reason: str) -> FormulaError:
        return FormulaError(self.field, reason)

    def build(self, node: ast.AST) -> ast.expr:
        self.nodes += 1
        if self.nodes > MAX_NODES:
            raise self.fail(f"formula too long (more than {MAX_NODES} terms)")
        if isinstance(node, ast.Constant):
            if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
                raise self.fail(f"only numbers are allowed as constants, not {node.value!r}")
            # floats only: an integer power such as 9**9**9 would be folded at compile time
            return ast.Constant(float(node.value))
        if isinstance(node, ast.Name):
            if node.id in self.variables:
                self.names.add(node.id)
                return self.variables[node.id]
            if node.id in CONSTANTS:
                return ast.Constant(CONSTANTS[node.id])
            if node.id in FUNCTIONS:
                raise self.fail(f"'{node.id}' is a function: call it as {node.id}(...)")
            raise self.fail(f"unknown name '{node.id}' (allowed: {self._allowed()})")
        if isinstance(node, ast.BinOp) and isinstance(node.op, _BINARY):
            return ast.BinOp(self.build(node.left), type(node.op)(), self.build(node.right))
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, _UNARY):
            return ast.UnaryOp(type(node.op)(), self.build(node.operand))
        if isinstance(node, ast.Call):
            return self._call(node)
        raise self.fail(
            f"'{type(node).__name__}' is not allowed (only numbers, {self._allowed()}, + - * / ** %)"
        )

    def _call(self, node: ast.Call) -> ast.expr:
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            name = node.func.id if isinstance(node.func, ast.Name) else ast.unparse(node.func)
            raise self.fail(f"unknown function '{name}' (allowed: {', '.join(sorted(FUNCTIONS))})")
        if node.keywords:
            raise self.fail(f"{node.func.id}() takes no keyword arguments")
        arity = FUNCTIONS[node.func.id][1]
        count = len(node.args)
        if (arity is None and count < 1) or (arity is not None and count != arity):
            expected = "at least 1" if arity is None else str(arity)
            raise self.fail(f"{node.func.id}() takes {expected} argument(s), got {count}")
        if any(isinstance(arg, ast.Starred) for arg in node.args):
            raise self.fail(f"{node.func.id}() takes no *arguments")
        args = [self.build(arg) for arg in node.args]
        return ast.Call(ast.Name(f"_f_{node.func.id}", ast.Load()), args, [])

    def _allowed(self) -> str:
        return ", ".join([*self.variables, *CONSTANTS, "functions " + ", ".join(sorted(FUNCTIONS))])


def _variable_nodes(order: int, with_input: bool) -> dict[str, ast.expr]:
    variables: dict[str, ast.expr] = {"t": ast.Name("t", ast.Load())}
    if with_input:
        variables["u"] = ast.Name("u", ast.Load())
    for index, name in enumerate(state_names(order)):
        variables[name] = ast.Subscript(ast.Name("x", ast.Load()), ast.Constant(index), ast.Load())
    return variables


def _parse(text: object, field: str) -> ast.expr:
    if isinstance(text, bool) or not isinstance(text, (str, int, float)):
        raise FormulaError(field, f"expected a formula (text or number), got {type(text).__name__}")
    source = str(text).strip()
    if not source:
        raise FormulaError(field, "empty formula")
    if len(source) > MAX_FORMULA_LENGTH:
        raise FormulaError(field, f"formula longer than {MAX_FORMULA_LENGTH} characters")
    try:
        tree = ast.parse(source, mode="eval")
    except SyntaxError as error:
        raise FormulaError(
            field, f"bad syntax in '{source}' (column {error.offset or 0})"
        ) from None
    return tree.body


def _pow(base: float, exponent: float) -> float:
    """``base ** exponent``, NaN where Python's is complex (a fractional power of a negative)."""
    value = base**exponent
    return math.nan if type(value) is complex else value


class _ScalarPow(ast.NodeTransformer):
    """``a ** b`` as ``_f_pow(a, b)``: the one operation whose float result can be complex."""

    def visit_BinOp(self, node: ast.BinOp) -> ast.expr:
        self.generic_visit(node)
        if isinstance(node.op, ast.Pow):
            return ast.Call(ast.Name("_f_pow", ast.Load()), [node.left, node.right], [])
        return node


def _compile(
    body: ast.expr,
    field: str,
    functions: dict[str, Callable[..., object]] | None = None,
    undefined: object = None,
) -> Callable[..., object]:
    """``body`` as ``f(t, x, u=0)``; with ``undefined`` (the scalar versions) that value where
    Python raises or goes complex (``sqrt(-1)``, ``log(0)``, ``1/0``, ``(-1)**0.5``), as numpy's NaN
    is in the array versions: the observer then reports itself diverged, never a traceback. The
    guard is compiled into the function, so an evaluation costs no call more."""
    args = ast.arguments(
        posonlyargs=[],
        args=[ast.arg("t"), ast.arg("x"), ast.arg("u")],
        kwonlyargs=[],
        kw_defaults=[],
        defaults=[ast.Constant(0.0)],
    )
    namespace: dict[str, object] = {"__builtins__": {}}
    if functions is None:
        functions = {name: function for name, (function, _) in FUNCTIONS.items()}
    namespace.update({f"_f_{name}": function for name, function in functions.items()})
    if undefined is None:
        tree: ast.Module | ast.Expression = ast.Expression(ast.Lambda(args, body))
        ast.fix_missing_locations(tree)
        return eval(compile(tree, f"<{field}>", "eval"), namespace)
    namespace |= {"_f_pow": _pow, "_undefined": undefined, "_errors": (ArithmeticError, ValueError)}
    guarded = ast.Try(
        body=[ast.Return(_ScalarPow().visit(body))],
        handlers=[
            ast.ExceptHandler(
                ast.Name("_errors", ast.Load()),
                None,
                [ast.Return(ast.Name("_undefined", ast.Load()))],
            )
        ],
        orelse=[],
        finalbody=[],
    )
    function = ast.FunctionDef("formula", args, [guarded], [], None, None)
    tree = ast.Module([function], type_ignores=[])
    ast.fix_missing_locations(tree)
    exec(compile(tree, f"<{field}>", "exec"), namespace)
    return namespace["formula"]  # type: ignore[return-value]


def compile_vector(
    texts: Sequence[object], order: int, field: str, *, with_input: bool = True
) -> Callable[[float, ArrayLike, float], tuple[float, ...]]:
    """Compile formulas into ``f(t, x, u) -> tuple`` (one float per formula).

    ``x`` is indexable with ``order`` entries (``x1`` is ``x[0]``). Errors name ``field[i]``.
    """
    if not texts:
        raise FormulaError(field, "needs at least one formula")
    variables = _variable_nodes(order, with_input)
    elements = [
        _Rebuilder(f"{field}[{i}]", variables).build(_parse(text, f"{field}[{i}]"))
        for i, text in enumerate(texts)
    ]
    body = ast.Tuple(elements, ast.Load())
    return _compile(body, field, undefined=(math.nan,) * len(elements))  # type: ignore[return-value]


ArrayVector = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""``f(t, x, u) -> (N, k)``: ``t`` (N,) s, ``x`` (N, n), ``u`` (N,); row i is axis i's terms."""


def compile_array_vector(
    texts: Sequence[object], order: int, field: str, *, with_input: bool = True
) -> ArrayVector:
    """Compile formulas as :func:`compile_vector` does, for N evaluation points at once.

    The same checked tree is compiled with numpy's elementwise functions, so one call per operation
    serves every point; a constant term is broadcast to its column. Errors name ``field[i]``.
    """
    if not texts:
        raise FormulaError(field, "needs at least one formula")
    variables = _variable_nodes(order, with_input)
    elements = [
        _Rebuilder(f"{field}[{i}]", variables).build(_parse(text, f"{field}[{i}]"))
        for i, text in enumerate(texts)
    ]
    terms: Callable[..., tuple[Any, ...]] = _compile(  # type: ignore[assignment]
        ast.Tuple(elements, ast.Load()), field, dict(ARRAY_FUNCTIONS)
    )
    count = len(elements)

    def evaluate(t: np.ndarray, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        out = np.empty((np.shape(t)[0], count))
        # x.T: the formula's x[0] (x1) is then the column of every point's x1
        for column, value in enumerate(terms(t, x.T, u)):
            out[:, column] = value
        return out

    return evaluate


def compile_scalar(
    text: object, order: int, field: str, *, with_input: bool = False
) -> Callable[[float, ArrayLike, float], float]:
    """Compile one formula into ``f(t, x, u=0) -> float``; errors name ``field``."""
    variables = _variable_nodes(order, with_input)
    body = _Rebuilder(field, variables).build(_parse(text, field))
    return _compile(body, field, undefined=math.nan)  # type: ignore[return-value]


def compile_of_names(
    text: object, names: Sequence[str], field: str
) -> Callable[[Sequence[float]], float]:
    """Compile one formula of the named values (``1/b``) into ``f(values) -> float``, ``values`` in
    the order of ``names``; errors name ``field``."""
    x = ast.Name("x", ast.Load())
    variables: dict[str, ast.expr] = {
        name: ast.Subscript(x, ast.Constant(index), ast.Load()) for index, name in enumerate(names)
    }
    function = _compile(_Rebuilder(field, variables).build(_parse(text, field)), field)

    def evaluate(values: Sequence[float]) -> float:
        return float(function(0.0, values))  # type: ignore[arg-type]

    return evaluate


def names_in(text: object, field: str) -> set[str]:
    """Every name a formula reads (a formula of the parameters: their names)."""
    return {node.id for node in ast.walk(_parse(text, field)) if isinstance(node, ast.Name)}


def used_names(texts: Sequence[object], order: int, field: str) -> set[str]:
    """The variables (``t``, ``u``, ``x1`` ...) that the formulas read."""
    names: set[str] = set()
    variables = _variable_nodes(order, True)
    for i, text in enumerate(texts):
        rebuilder = _Rebuilder(f"{field}[{i}]", variables)
        rebuilder.build(_parse(text, f"{field}[{i}]"))
        names |= rebuilder.names
    return names
