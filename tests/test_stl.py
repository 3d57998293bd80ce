"""STL/PSTL engine: parser round trip, errors, robustness against rtamt, batching, sweeps."""

from __future__ import annotations

import math

import numpy as np
import pytest
import rtamt
from hypothesis import given, settings
from hypothesis import strategies as st

from cegil_gym.flying_robot.requirement import FLYING_ROBOT_FORMULA
from cegil_gym.stl import (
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
    STLSyntaxError,
    UnknownNameError,
    Until,
    Var,
    nonlinear_terms,
    parse,
    robustness,
    robustness_trace,
    sliding,
    violated,
)

PHI = parse(FLYING_ROBOT_FORMULA)
P_BAR = {"s_ov": 15.0, "tau_tr": 14.0, "s_st": 2.0}
SETTINGS = settings(derandomize=True, deadline=None, max_examples=50)


def reference_trace() -> np.ndarray:
    t = np.arange(151) * 0.1
    return 6 * np.exp(-0.4 * t) * np.abs(np.cos(1.3 * t)) + 0.3


# --------------------------------------------------------------------------------------------
# Strategies: random trees over signals x, y (and parameters for the round trip)

SIGNALS = ("x", "y")
PARAMS = ("p", "q")


def expressions(
    names: tuple[str, ...], coefficients: tuple[str, ...] = ()
) -> st.SearchStrategy[Expr]:
    """Arithmetic over ``names``; with ``coefficients``, also linear terms ``c * expr`` whose
    coefficient is one of those names (parameters) or a number."""
    constants = st.integers(-8, 8).map(lambda v: Const(v / 4))
    leaves = st.one_of(st.sampled_from(names).map(Var), constants)

    def extend(children: st.SearchStrategy[Expr]) -> st.SearchStrategy[Expr]:
        options = [
            st.builds(BinOp, st.sampled_from(["+", "-"]), children, children),
            st.builds(BinOp, st.just("*"), children, constants),
            st.builds(Neg, children),
            st.builds(Abs, children),
        ]
        if coefficients:
            coefficient = st.one_of(st.sampled_from(coefficients).map(Var), constants)
            options.append(st.builds(BinOp, st.just("*"), coefficient, children))
        return st.one_of(*options)

    return st.recursive(leaves, extend, max_leaves=4)


def intervals(dt: float, bound_names: tuple[str, ...] = ()) -> st.SearchStrategy[Interval]:
    """Bounded windows up to 8 samples wide, unbounded ones, both starting up to 5 samples in."""

    @st.composite
    def build(draw: st.DrawFn) -> Interval:
        lo = draw(st.integers(0, 5)) * dt
        hi = draw(st.one_of(st.none(), st.integers(0, 8).map(lambda w: lo + w * dt)))
        if bound_names and draw(st.booleans()):
            lo = draw(st.sampled_from(bound_names))
            hi = draw(st.one_of(st.none(), st.sampled_from(bound_names)))
        return Interval(lo, hi)

    return build()


def formulas(
    depth: int,
    dt: float = 1.0,
    names: tuple[str, ...] = SIGNALS,
    bound_names: tuple = (),
    coefficients: tuple[str, ...] = (),
) -> st.SearchStrategy[Formula]:
    terms = expressions(names, coefficients)
    atoms = st.builds(Predicate, terms, st.sampled_from(["<", "<=", ">", ">="]), terms)
    if depth == 0:
        return atoms
    sub = formulas(depth - 1, dt, names, bound_names, coefficients)
    interval = intervals(dt, bound_names)
    return st.one_of(
        atoms,
        st.builds(Not, sub),
        st.builds(And, sub, sub),
        st.builds(Or, sub, sub),
        st.builds(Implies, sub, sub),
        st.builds(Always, sub, interval),
        st.builds(Eventually, sub, interval),
        st.builds(Until, sub, sub, interval),
    )


def traces(
    n_signals: int = 2, min_len: int = 1, max_len: int = 12
) -> st.SearchStrategy[np.ndarray]:
    """(n_signals, T) arrays of quarter-integers, so that sums are exact and ties happen."""
    return st.integers(min_len, max_len).flatmap(
        lambda n: st.lists(
            st.lists(st.integers(-20, 20), min_size=n, max_size=n),
            min_size=n_signals,
            max_size=n_signals,
        ).map(lambda rows: np.array(rows, dtype=float) / 4)
    )


# --------------------------------------------------------------------------------------------
# rtamt oracle


def _rtamt_expr(expr: Expr) -> str:
    if isinstance(expr, Const):
        return f"(0 - {-expr.value!r})" if expr.value < 0 else repr(expr.value)
    if isinstance(expr, Var):
        return expr.name
    if isinstance(expr, Neg):
        return f"(0 - {_rtamt_expr(expr.arg)})"
    if isinstance(expr, Abs):
        return f"abs({_rtamt_expr(expr.arg)})"
    return f"({_rtamt_expr(expr.left)} {expr.op} {_rtamt_expr(expr.right)})"


def _rtamt_interval(interval: Interval, horizon: float) -> str:
    # rtamt has no [a, inf) with a > 0; a bound past the trace's end is the same, clipped.
    if interval.is_default:
        return ""
    hi = horizon if interval.hi is None else interval.hi
    return f"[{interval.lo!r}:{hi!r}]"


def to_rtamt(formula: Formula, horizon: float) -> str:
    """The formula in rtamt's syntax; ``horizon`` stands in for an infinite upper bound."""

    def go(f: Formula) -> str:
        if isinstance(f, Predicate):
            return f"({_rtamt_expr(f.left)} {f.op} {_rtamt_expr(f.right)})"
        if isinstance(f, Not):
            return f"(not {go(f.arg)})"
        if isinstance(f, (Always, Eventually)):
            keyword = "always" if isinstance(f, Always) else "eventually"
            return f"({keyword}{_rtamt_interval(f.interval, horizon)} {go(f.arg)})"
        if isinstance(f, Until):
            return f"({go(f.left)} until{_rtamt_interval(f.interval, horizon)} {go(f.right)})"
        op = {And: "and", Or: "or", Implies: "->"}[type(f)]
        return f"({go(f.left)} {op} {go(f.right)})"

    return go(formula)


def rtamt_trace(formula: Formula, signals: dict[str, np.ndarray], dt: float) -> np.ndarray:
    n = len(next(iter(signals.values())))
    spec = rtamt.StlDiscreteTimeOfflineSpecification()
    for name in signals:
        spec.declare_var(name, "float")
    spec.spec = to_rtamt(formula, horizon=(n + 1) * dt)
    spec.set_sampling_period(dt, "s", 0.1)
    spec.parse()
    data = {"time": list(np.arange(n) * dt)} | {
        k: [float(v) for v in s] for k, s in signals.items()
    }
    return np.array([value for _, value in spec.evaluate(data)], dtype=float)


# rtamt 0.4.10 crashes on one-sample traces (UnboundLocalError), hence min_len=2.
@pytest.mark.parametrize("dt", [1.0, 0.25])
@settings(SETTINGS, max_examples=100)
@given(data=st.data())
def test_agrees_with_rtamt(dt: float, data: st.DataObject) -> None:
    formula = data.draw(formulas(4, dt))
    signals = dict(zip(SIGNALS, data.draw(traces(min_len=2)), strict=True))
    ours = robustness_trace(formula, signals, dt)
    np.testing.assert_allclose(ours, rtamt_trace(formula, signals, dt), rtol=0, atol=1e-9)


@settings(SETTINGS, max_examples=100)
@given(
    formula=formulas(3, coefficients=PARAMS),
    trace=traces(min_len=2),
    values=st.lists(st.integers(-8, 8).map(lambda v: v / 4), min_size=2, max_size=2),
)
def test_parameter_coefficients_agree_with_rtamt(
    formula: Formula, trace: np.ndarray, values: list[float]
) -> None:
    """Linear terms p * expr: ours with p bound equals rtamt on the formula with p's value."""
    signals = dict(zip(SIGNALS, trace, strict=True))
    valuation = dict(zip(PARAMS, values, strict=True))
    ours = robustness_trace(formula, signals, 1.0, valuation)
    reference = rtamt_trace(formula.substitute(valuation), signals, 1.0)
    np.testing.assert_allclose(ours, reference, rtol=0, atol=1e-9)


@SETTINGS
@given(formulas(3, coefficients=PARAMS), traces(min_len=6, max_len=6), st.integers(0, 2**32 - 1))
def test_coefficient_sweep_equals_one_at_a_time(
    formula: Formula, trace: np.ndarray, seed: int
) -> None:
    """K valuations of coefficient parameters broadcast like thresholds do."""
    signals = {name: np.stack([row, row[::-1]]) for name, row in zip(SIGNALS, trace, strict=True)}
    sweep = {p: np.random.default_rng(seed).integers(-8, 9, 5) / 4 for p in PARAMS}
    rho = robustness(formula, signals, 1.0, sweep)
    assert rho.shape == (5, 2)
    for k in range(5):
        one = {p: float(v[k]) for p, v in sweep.items()}
        np.testing.assert_array_equal(rho[k], robustness(formula, signals, 1.0, one))


def test_reference_value_and_rtamt() -> None:
    y = reference_trace()
    assert robustness(PHI, {"y": y}, 0.1, P_BAR) == pytest.approx(1.6809808768437406, abs=1e-12)
    np.testing.assert_allclose(
        robustness_trace(PHI, {"y": y}, 0.1, P_BAR),
        rtamt_trace(PHI.substitute(P_BAR), {"y": y}, 0.1),
        rtol=0,
        atol=1e-12,
    )


# --------------------------------------------------------------------------------------------
# Semantics


def test_hand_worked_until() -> None:
    # a must hold on [t, t') excluding t'; windows clipped; -inf past the end.
    a, b = [1.0, 2.0, 3.0, -1.0, 5.0], [-1.0, -2.0, 4.0, 6.0, 7.0]
    rho = robustness_trace(parse("a > 0 until[1, 3] b > 0"), {"a": a, "b": b}, 1.0)
    np.testing.assert_array_equal(rho, [1.0, 2.0, 3.0, -1.0, -np.inf])


def test_window_past_end_is_neutral() -> None:
    x = {"x": [1.0, 2.0, 3.0]}
    np.testing.assert_array_equal(robustness_trace(parse("G[1, 5] x > 0"), x, 1.0), [2, 3, np.inf])
    np.testing.assert_array_equal(
        robustness_trace(parse("F[2, inf) x > 0"), x, 1.0), [3, -np.inf, -np.inf]
    )


def test_bounds_are_rounded_inward_with_tolerance() -> None:
    x = {"x": np.arange(30.0)}
    # 1.4 / 0.1 = 13.999999999999998 must still reach offset 14.
    assert robustness(parse("F[0, 1.4] x > 0"), x, 0.1) == 14.0
    # [0.05, 0.25] at dt = 0.1 holds the samples at 0.1 and 0.2 only.
    assert robustness(parse("F[0.05, 0.25] x > 0"), x, 0.1) == 2.0
    assert robustness(parse("G[0.05, 0.25] x > 0"), x, 0.1) == 1.0
    assert robustness(parse("G[0.01, 0.02] x > 0"), x, 0.1) == math.inf


@SETTINGS
@given(formulas(3), traces(), st.sampled_from([None, 0.0, 2.0]), st.sampled_from([None, 1.0, 4.0]))
def test_always_is_not_eventually_not(
    formula: Formula, trace: np.ndarray, lo: float | None, hi: float | None
) -> None:
    interval = Interval() if lo is None else Interval(lo, None if hi is None else lo + hi)
    signals = dict(zip(SIGNALS, trace, strict=True))
    g = robustness_trace(Always(formula, interval), signals, 1.0)
    not_f_not = robustness_trace(Not(Eventually(Not(formula), interval)), signals, 1.0)
    np.testing.assert_array_equal(g, not_f_not)


valuations = st.fixed_dictionaries(
    {
        "s_ov": st.floats(0, 20),
        "tau_tr": st.floats(0, 15.2),
        "s_st": st.floats(0, 5),
    }
)


@SETTINGS
@given(
    valuations,
    st.sampled_from(sorted(P_BAR)),
    st.floats(0, 5),
    st.lists(st.floats(0, 10), min_size=1, max_size=40),
)
def test_phi_is_monotone(p: dict, name: str, increase: float, y: list[float]) -> None:
    larger = {**p, name: p[name] + increase}
    signals = {"y": np.array(y)}
    assert robustness(PHI, signals, 0.4, larger) >= robustness(PHI, signals, 0.4, p)


def test_predicate_over_parameters_only() -> None:
    rho = robustness(parse("s >= 1 and x > 0"), {"x": [[5.0, 5.0]]}, 1.0, {"s": [0.0, 3.0]})
    np.testing.assert_array_equal(rho, [[-1.0], [2.0]])


# --------------------------------------------------------------------------------------------
# Batches, valuation sweeps, ragged traces


@SETTINGS
@given(formulas(3), st.lists(traces(min_len=10, max_len=10), min_size=1, max_size=4))
def test_batched_equals_one_by_one(formula: Formula, batch: list[np.ndarray]) -> None:
    stacked = {name: np.stack([t[i] for t in batch]) for i, name in enumerate(SIGNALS)}
    together = robustness_trace(formula, stacked, 0.5)
    for b, trace in enumerate(batch):
        alone = robustness_trace(formula, dict(zip(SIGNALS, trace, strict=True)), 0.5)
        np.testing.assert_array_equal(together[b], alone)


@settings(SETTINGS, max_examples=25)
@given(formulas(3), st.integers(0, 2**32 - 1))
def test_wide_batch_scans_equal_narrow_ones(formula: Formula, seed: int) -> None:
    # Over SCAN_LOOP_WIDTH traces the scans loop over time; below, they use accumulate.
    rng = np.random.default_rng(seed)
    n_traces = sliding.SCAN_LOOP_WIDTH + 1
    signals = {name: rng.integers(-20, 21, (n_traces, 12)) / 4 for name in SIGNALS}
    lengths = rng.integers(1, 13, n_traces)
    wide = robustness_trace(formula, signals, 1.0, lengths=lengths)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(sliding, "SCAN_LOOP_WIDTH", 10 * n_traces)
        narrow = robustness_trace(formula, signals, 1.0, lengths=lengths)
    np.testing.assert_array_equal(wide, narrow)


@SETTINGS
@given(st.lists(valuations, min_size=1, max_size=6), st.integers(0, 2**32 - 1))
def test_sweep_equals_one_at_a_time(points: list[dict], seed: int) -> None:
    y = np.random.default_rng(seed).uniform(0, 8, size=(3, 39))
    sweep = {name: np.array([p[name] for p in points]) for name in P_BAR}
    rho = robustness(PHI, {"y": y}, 0.4, sweep)
    trace = robustness_trace(PHI, {"y": y}, 0.4, sweep)
    assert rho.shape == (len(points), 3)
    assert trace.shape == (len(points), 3, 39)
    for k, p in enumerate(points):
        np.testing.assert_array_equal(rho[k], robustness(PHI, {"y": y}, 0.4, p))
        np.testing.assert_array_equal(trace[k], robustness_trace(PHI, {"y": y}, 0.4, p))
    single = robustness(PHI, {"y": y[0]}, 0.4, sweep)
    np.testing.assert_array_equal(single, rho[:, 0])


@SETTINGS
@given(formulas(3), st.lists(traces(), min_size=1, max_size=4))
def test_ragged_equals_one_by_one(formula: Formula, batch: list[np.ndarray]) -> None:
    ragged = {name: [t[i] for t in batch] for i, name in enumerate(SIGNALS)}
    rho = robustness(formula, ragged, 1.0)
    trace = robustness_trace(formula, ragged, 1.0)
    for b, t in enumerate(batch):
        alone = robustness_trace(formula, dict(zip(SIGNALS, t, strict=True)), 1.0)
        assert rho[b] == alone[0] or (np.isnan(rho[b]) and np.isnan(alone[0]))
        np.testing.assert_array_equal(trace[b, : t.shape[1]], alone)
        assert np.all(np.isnan(trace[b, t.shape[1] :]))


def test_lengths_argument_equals_ragged() -> None:
    rng = np.random.default_rng(1)
    padded = rng.normal(size=(3, 20))
    lengths = [20, 7, 1]
    by_lengths = robustness(PHI, {"y": padded}, 0.4, P_BAR, lengths=lengths)
    ragged = robustness(PHI, {"y": [padded[b, :n] for b, n in enumerate(lengths)]}, 0.4, P_BAR)
    np.testing.assert_array_equal(by_lengths, ragged)


# --------------------------------------------------------------------------------------------
# Text: round trip and errors


@SETTINGS
@given(formulas(4, dt=0.5, names=(*SIGNALS, *PARAMS), bound_names=PARAMS, coefficients=PARAMS))
def test_round_trip(formula: Formula) -> None:
    assert parse(str(formula)) == formula


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (
            "always[0, 5](d_rel - t_gap * v_ego >= d_default)",
            Always(
                Predicate(
                    BinOp("-", Var("d_rel"), BinOp("*", Var("t_gap"), Var("v_ego"))),
                    ">=",
                    Var("d_default"),
                ),
                Interval(0.0, 5.0),
            ),
        ),
        (
            "2 * x - p * y <= 0",
            Predicate(
                BinOp("-", BinOp("*", Const(2), Var("x")), BinOp("*", Var("p"), Var("y"))),
                "<=",
                Const(0),
            ),
        ),
        ("-1.5 * x >= p", Predicate(BinOp("*", Const(-1.5), Var("x")), ">=", Var("p"))),
    ],
)
def test_linear_terms_parse_and_print_back(text: str, expected: Formula) -> None:
    assert parse(text) == expected
    assert str(expected) == text


def test_coefficient_parameter_hand_worked() -> None:
    phi = parse("always[0, 5](d_rel - t_gap * v_ego >= d_default)")
    signals = {"d_rel": [60.0, 55.0, 58.0], "v_ego": [30.0, 25.0, 20.0]}
    # margins at t_gap = 1.4, d_default = 10: 8, 10, 20; at t_gap = 1: 20, 20, 28
    rho = robustness(phi, signals, 1.0, {"t_gap": [1.4, 1.0], "d_default": 10.0})
    np.testing.assert_allclose(rho, [8.0, 20.0])


@pytest.mark.parametrize(
    ("text", "term"),
    [
        ("y <= p * p", "p * p"),
        ("y - q * (x + p) >= 0", "q * (x + p)"),
        ("abs(y - p) <= 1", "abs(y - p)"),
        ("G (p * q * x >= 0) and F (2 * abs(p) > y)", "p * q"),
    ],
)
def test_nonlinear_terms_are_found(text: str, term: str) -> None:
    assert str(nonlinear_terms(parse(text), PARAMS)[0]) == term
    assert nonlinear_terms(parse(text), ()) == ()


def test_linear_terms_are_linear() -> None:
    for text in ("y <= p", "x - p * y >= q", "2 * (p * x - y) + q < abs(x)", "G[0, p] x >= 0"):
        assert nonlinear_terms(parse(text), PARAMS) == (), text


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("G a > 0 and b > 0", And(Always(parse("a > 0")), parse("b > 0"))),
        ("not a > 0 U b > 0", Until(Not(parse("a > 0")), parse("b > 0"))),
        ("a > 0 and b > 0 U[0, 5] c > 0", And(parse("a > 0"), parse("b > 0 until[0, 5] c > 0"))),
        ("a > 0 -> b > 0 -> c > 0", Implies(parse("a > 0"), parse("b > 0 -> c > 0"))),
        ("a > 0 | b > 0 & c > 0", Or(parse("a > 0"), parse("b > 0 and c > 0"))),
        ("F[1, inf) x > 1", Eventually(parse("x > 1"), Interval(1.0, None))),
        ("always[0, inf] x > 1", Always(parse("x > 1"))),
        (
            "(x + 1) * 2 <= -3",
            Predicate(BinOp("*", BinOp("+", Var("x"), Const(1)), Const(2)), "<=", Const(-3)),
        ),
        ("!(x > 1) implies x < 1", Implies(Not(parse("x > 1")), parse("x < 1"))),
    ],
)
def test_precedence(text: str, expected: Formula) -> None:
    assert parse(text) == expected


def test_phi_prints_readably() -> None:
    assert str(PHI) == (
        "always(y <= s_ov) and always(y >= s_st -> eventually[0, tau_tr] always(y < s_st))"
    )


@pytest.mark.parametrize(
    ("text", "line", "column", "reason"),
    [
        ("always(y <= )", 1, 13, "expected a number, a name or '(' but found ')'"),
        ("G[0, 5) y > 0", 1, 7, "expected ']' (intervals are closed)"),
        ("(y + 1 <= 3", 1, 12, "expected ')' but found the end of the formula"),
        ("always(y <= 1) and\n  eventually[3, 2] y > 0", 2, 13, "empty interval [3, 2]"),
        ("y $ 3", 1, 3, "unexpected character '$'"),
        ("G x", 1, 4, "expected a comparison"),
        ("x > 1 x", 1, 7, "unexpected 'x' after a complete formula"),
        ("", 1, 1, "the text is empty"),
    ],
)
def test_syntax_errors(text: str, line: int, column: int, reason: str) -> None:
    with pytest.raises(STLSyntaxError) as info:
        parse(text)
    err = info.value
    assert isinstance(err, ValueError)
    assert (err.line, err.column) == (line, column)
    message = str(err)
    assert reason in message
    assert f"line {line}, column {column}" in message
    source_line = text.split("\n")[line - 1]
    assert message.endswith(f"\n{source_line}\n{' ' * (column - 1)}^")


def test_unknown_signal_lists_known_names() -> None:
    with pytest.raises(UnknownNameError) as info:
        robustness(PHI, {"z": np.zeros(3)}, 0.1, P_BAR)
    assert isinstance(info.value, KeyError) and isinstance(info.value, ValueError)
    assert str(info.value) == (
        "unknown name(s) 'y': neither a signal nor a bound parameter; "
        "signals: 'z'; bound parameters: 's_ov', 's_st', 'tau_tr'"
    )


def test_unbound_parameter_lists_bound_names() -> None:
    with pytest.raises(UnknownNameError) as info:
        robustness(PHI, {"y": np.zeros(3)}, 0.1, {"s_ov": 1.0, "s_st": 2.0})
    assert str(info.value) == (
        "unbound interval parameter(s) 'tau_tr'; bound parameters: 's_ov', 's_st'"
    )
    with pytest.raises(UnknownNameError, match="unknown name\\(s\\) 's_st'"):
        robustness(PHI, {"y": np.zeros(3)}, 0.1, {"s_ov": 1.0, "tau_tr": 2.0})


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: robustness(PHI, {"y": np.zeros(3)}, 0.1, {**P_BAR, "y": 1.0}), "both as signal"),
        (
            lambda: robustness(PHI, {"y": np.zeros(3)}, 0.1, {**P_BAR, "tau_tr": -1.0}),
            "0 <= lo <= hi",
        ),
        (lambda: robustness(PHI, {"y": np.zeros(3)}, 0.0, P_BAR), "dt must be positive"),
        (lambda: robustness(PHI, {"y": np.zeros((2, 2, 3))}, 0.1, P_BAR), "shape"),
        (
            lambda: robustness(
                PHI, {"y": np.zeros(3)}, 0.1, {**P_BAR, "s_ov": [1, 2], "s_st": [1, 2, 3]}
            ),
            "same length K",
        ),
        (lambda: robustness(PHI, {"y": np.zeros((2, 3))}, 0.1, P_BAR, lengths=[3, 4]), "lengths"),
    ],
)
def test_bad_inputs(call, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        call()


def test_invalid_trees_are_rejected() -> None:
    with pytest.raises(ValueError, match="reserved"):
        Var("until")
    with pytest.raises(ValueError, match="finite"):
        Const(math.inf)
    with pytest.raises(ValueError, match="non-negative"):
        Interval(-1.0, 2.0)


def test_substitute_and_names() -> None:
    assert PHI.names == {"y", "s_ov", "s_st", "tau_tr"}
    assert PHI.interval_names == {"tau_tr"}
    concrete = PHI.substitute(P_BAR)
    assert concrete.names == {"y"}
    y = {"y": reference_trace()}
    assert robustness(concrete, y, 0.1) == robustness(PHI, y, 0.1, P_BAR)


def test_a_nan_signal_violates():
    """One NaN makes ``always`` NaN; the trace does not satisfy, and ``violated`` says so."""
    rho = robustness(parse("always(y <= 1)"), {"y": [0.5, 0.6, np.nan, 5, 0.2]}, 0.1, {})
    assert np.isnan(rho) and violated(rho) and not violated(0.0) and violated(-1e-9)
    np.testing.assert_array_equal(violated(np.array([1.0, np.nan, -1.0])), [False, True, True])
