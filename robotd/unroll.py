"""Straight-line code for the filters' small fixed-size linear algebra.

A routine written once with plain loops over (nested) lists of entries,
``fn(*inputs, sqrt)``, where each entry is a float or a numpy array (one value per run),
reads like the literature but pays CPython's loop, index and call overhead on every
entry: for the 3-state filters' update that overhead is three times the arithmetic.
`unrolled` traces such a routine once per input shape: it runs the routine on symbolic
entries that record each arithmetic operation, drops what the outputs do not need, and
compiles the record into a function of the same arguments without loops, indexing or
calls (besides ``sqrt``): one assignment per value used more than once, the rest written
inline into the expression that uses it. The generated source is kept as the function's
``__source__``. The traced function does the same operations on the same operands, so it
returns the same floats bit for bit, on floats (one run) and on arrays (many runs) alike.

The routine must not branch on values (a truth test or comparison of a symbolic entry
raises TypeError); only ``+ - * /``, unary ``-`` and ``sqrt`` are recorded.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from typing import Any

__all__ = ["unrolled"]

Routine = Callable[..., Any]
Shape = tuple[int, ...]
Operand = Any  # a _Term or a float


class _Tape:
    """The operations recorded while tracing: (result name, operator, operands). An
    operation already recorded on the same operands returns its earlier result (the same
    value: the operations are pure)."""

    def __init__(self) -> None:
        self.ops: list[tuple[str, str, tuple[Operand, ...]]] = []
        self._seen: dict[tuple[Any, ...], _Term] = {}

    def emit(self, op: str, *operands: Operand) -> _Term:
        key: list[Any] = [op]
        for o in operands:
            if isinstance(o, _Term):
                key.append(o.name)
            elif isinstance(o, (int, float)):
                key.append(("constant", repr(float(o))))  # repr: -0.0 is not 0.0
            else:
                raise TypeError(f"cannot trace an operation on {type(o).__name__}")
        term = self._seen.get(tuple(key))
        if term is None:
            term = self._seen[tuple(key)] = _Term(self, f"t{len(self.ops)}")
            self.ops.append((term.name, op, operands))
        return term


class _Term:
    """A symbolic entry: arithmetic on it appends to the tape and returns a new term."""

    __slots__ = ("name", "tape")

    def __init__(self, tape: _Tape, name: str) -> None:
        self.tape = tape
        self.name = name

    def __add__(self, o: Operand) -> _Term:
        return self.tape.emit("+", self, o)

    def __radd__(self, o: Operand) -> _Term:
        return self.tape.emit("+", o, self)

    def __sub__(self, o: Operand) -> _Term:
        return self.tape.emit("-", self, o)

    def __rsub__(self, o: Operand) -> _Term:
        return self.tape.emit("-", o, self)

    def __mul__(self, o: Operand) -> _Term:
        return self.tape.emit("*", self, o)

    def __rmul__(self, o: Operand) -> _Term:
        return self.tape.emit("*", o, self)

    def __truediv__(self, o: Operand) -> _Term:
        return self.tape.emit("/", self, o)

    def __rtruediv__(self, o: Operand) -> _Term:
        return self.tape.emit("/", o, self)

    def __neg__(self) -> _Term:
        return self.tape.emit("neg", self)

    def __bool__(self) -> bool:
        raise TypeError("a traced routine must not branch on values")

    def _compare(self, other: object) -> bool:
        raise TypeError("a traced routine must not compare values")

    __eq__ = __ne__ = __lt__ = __le__ = __gt__ = __ge__ = _compare
    __hash__ = None  # type: ignore[assignment]


def _symbols(tape: _Tape, prefix: str, shape: Shape) -> Any:
    """Nested lists of input terms of this shape, named after their indices."""
    if not shape:
        return _Term(tape, prefix)
    return [_symbols(tape, f"{prefix}_{i}", shape[1:]) for i in range(shape[0])]


def _pattern(v: Any) -> str:
    """An assignment target that unpacks nested lists of this structure."""
    if isinstance(v, list):
        return "(" + "".join(_pattern(e) + ", " for e in v) + ")"
    return str(v.name)


def _terms(out: Any) -> list[str]:
    """Names of the terms in nested lists and tuples."""
    if isinstance(out, (list, tuple)):
        return [name for v in out for name in _terms(v)]
    return [out.name] if isinstance(out, _Term) else []


def _trace(fn: Routine, shapes: tuple[Shape, ...]) -> str:
    tape = _Tape()
    inputs = [_symbols(tape, f"a{q}", shape) for q, shape in enumerate(shapes)]
    out = fn(*inputs, lambda v: tape.emit("sqrt", v))
    outputs = _terms(out)
    # keep what an output depends on; count the uses of each kept value
    needed = set(outputs)
    kept = []
    for name, op, operands in reversed(tape.ops):
        if name in needed:
            kept.append((name, op, operands))
            needed.update(o.name for o in operands if isinstance(o, _Term))
    kept.reverse()
    uses = Counter(outputs)
    for _, _, operands in kept:
        uses.update(o.name for o in operands if isinstance(o, _Term))
    returned = set(outputs)
    # values used once: their expression, parenthesised, and its nesting depth (Python's
    # parser refuses about 200 nested parentheses: deeper ones are assigned instead)
    inline: dict[str, tuple[str, int]] = {}

    def code(o: Operand) -> tuple[str, int]:
        if isinstance(o, _Term):
            return inline.pop(o.name, (o.name, 0))
        v = float(o)
        return (repr(v) if math.isfinite(v) else f"float('{v!r}')"), 0

    body = []
    for name, op, operands in kept:
        parts = [code(o) for o in operands]
        depth = 1 + max(d for _, d in parts)
        if op == "sqrt":
            expr = f"sqrt({parts[0][0]})"
        elif op == "neg":
            expr = f"(-{parts[0][0]})"
        else:
            expr = f"({parts[0][0]} {op} {parts[1][0]})"
        if uses[name] == 1 and name not in returned and depth < _MAX_DEPTH:
            inline[name] = (expr, depth)
        else:
            body.append(f"    {name} = {expr}")

    def structure(v: Any) -> str:
        if isinstance(v, list):
            return "[" + ", ".join(structure(e) for e in v) + "]"
        if isinstance(v, tuple):
            return "(" + "".join(structure(e) + ", " for e in v) + ")"
        return code(v)[0]

    args = [f"a{q}" for q in range(len(shapes))]
    lines = [f"def {fn.__name__}_unrolled({', '.join(args)}, sqrt):"]
    for q, v in enumerate(inputs):
        lines.append(f"    {_pattern(v)} = a{q}" if _terms(v) else f"    del a{q}")
    lines += body
    lines.append(f"    return {structure(out)}")
    return "\n".join(lines) + "\n"


#: Deepest expression written inline (Python's parser stops at about 200 parentheses).
_MAX_DEPTH = 50

_CACHE: dict[tuple[Routine, tuple[Shape, ...]], Routine] = {}


def unrolled(fn: Routine, shapes: tuple[Shape, ...]) -> Routine:
    """``fn`` traced into straight-line code for inputs of these shapes (made once per
    routine and shapes; an input of shape (r, c) is a list of r lists of c entries): call
    it as ``fn`` itself, ``f(*inputs, sqrt)``. Inputs of other shapes raise ValueError."""
    key = (fn, shapes)
    f = _CACHE.get(key)
    if f is None:
        source = _trace(fn, shapes)
        namespace: dict[str, Any] = {}
        exec(compile(source, f"<unrolled {fn.__qualname__} {shapes}>", "exec"), namespace)
        f = namespace[f"{fn.__name__}_unrolled"]
        f.__source__ = source
        _CACHE[key] = f
    return f
