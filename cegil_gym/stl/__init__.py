"""STL/PSTL: parse text formulas and compute their discrete-time robustness, batched.

>>> phi = parse("always(y <= s_ov) and eventually[0, tau] (y < 1)")
>>> robustness(phi, {"y": [3.0, 2.0, 0.5]}, dt=1.0, params={"s_ov": 5, "tau": 2})
0.5

Grammar and precedence: :mod:`cegil_gym.stl.parser`; semantics: :mod:`cegil_gym.stl.semantics`.
"""

from cegil_gym.stl.parser import STLSyntaxError, parse
from cegil_gym.stl.semantics import (
    UnknownNameError,
    robustness,
    robustness_trace,
    violated,
    worst_first,
)
from cegil_gym.stl.syntax import (
    Abs,
    Always,
    And,
    BinOp,
    Const,
    Eventually,
    Expr,
    Formula,
    Implies,
    Interval,
    Neg,
    Not,
    Or,
    Predicate,
    Until,
    Var,
    nonlinear_terms,
)

__all__ = [
    "Abs",
    "Always",
    "And",
    "BinOp",
    "Const",
    "Eventually",
    "Expr",
    "Formula",
    "Implies",
    "Interval",
    "Neg",
    "Not",
    "Or",
    "Predicate",
    "STLSyntaxError",
    "UnknownNameError",
    "Until",
    "Var",
    "nonlinear_terms",
    "parse",
    "robustness",
    "robustness_trace",
    "violated",
    "worst_first",
]
