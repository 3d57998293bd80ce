"""STL robustness speed against rtamt and stlrom; writes the ``## STL`` section of BENCHMARKS.md.

Run by hand: ``python -m benchmarks.bench_stl`` (``--quick``: tiny sizes, prints only). Not a
test. stlrom builds from source with bison and flex: ``benchmarks/install_stlrom.sh``. A peer
that is not installed is skipped (its columns show "-") with its install hint, as
``bench_falsify`` skips psy-taliro.

(a) Phi(p_bar) on 1000 traces of 151 samples (dt = 0.1): ours in one batched call, the peers
    one trace at a time (neither takes a batch).
(b) ``eventually[0, 14] (y > 0.5)`` on one trace of 100,001 samples at dt = 1e-3, a window of
    14,001 samples: rho at t = 0, and the whole robustness trace.

stlrom is continuous-time; it runs with PREVIOUS (sample-and-hold) interpolation, its default
LINEAR beside it. On Phi both equal our discrete values, but not on every formula: stlrom holds
the last sample past the end of a trace (here a window wholly past the end is neutral), and
stlrom 0.3.0 with PREVIOUS leaves out the sample at a window's right end when the operand is an
``and``/``or`` (e.g. ``alw_[0, 3] ((y[t] > 1) and (y[t] > 0))`` on y = 5, 5, 5, 0, 5: 4, not -1).
In Phi every such window reaches past the last sample, so nothing is left out.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable, Collection, Sequence
from typing import TYPE_CHECKING

import numpy as np

from benchmarks.common import importable, load_note, median_time, write_section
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
    Until,
    Var,
    parse,
    robustness,
    robustness_trace,
)

if TYPE_CHECKING:
    import stlrom

P_BAR = {"s_ov": 15.0, "tau_tr": 14.0, "s_st": 2.0}
WINDOW_FORMULA = "eventually[0, 14] (y > 0.5)"
COMMAND = "python -m benchmarks.bench_stl"
PEERS = {
    "rtamt": 'pip install "rtamt>=0.4.10"',  # also in the test extra
    "stlrom": "benchmarks/install_stlrom.sh",  # builds it from source
}
"""Each peer and the command that installs it."""


def installed_peers() -> frozenset[str]:
    """The peers that import; each missing one is named on stderr with its install hint."""
    found = set()
    for name, hint in PEERS.items():
        if importable(name):
            found.add(name)
        else:
            print(f"{name} is not installed, its columns are skipped: install it with {hint}",
                  file=sys.stderr)  # fmt: skip
    return frozenset(found)


def _breach_number(value: float) -> str:
    # stlrom's lexer reads no exponent (1e-05), so numbers are printed positionally.
    return np.format_float_positional(value, trim="-")


def _breach_expr(expr: Expr) -> str:
    if isinstance(expr, Const):
        return _breach_number(expr.value)
    if isinstance(expr, Var):
        return f"{expr.name}[t]"
    if isinstance(expr, Neg):
        return f"-({_breach_expr(expr.arg)})"
    if isinstance(expr, Abs):
        return f"abs({_breach_expr(expr.arg)})"
    if isinstance(expr, BinOp):
        return f"({_breach_expr(expr.left)} {expr.op} {_breach_expr(expr.right)})"
    raise TypeError(f"not an STL expression: {expr!r}")


def _breach_interval(interval: Interval, horizon: float) -> str:
    if isinstance(interval.lo, str) or isinstance(interval.hi, str):
        raise ValueError(f"interval {interval} has parameters: substitute them first")
    hi = horizon if interval.hi is None else interval.hi
    return f"_[{_breach_number(interval.lo)}, {_breach_number(hi)}]"


def to_breach(formula: Formula, horizon: float) -> str:
    """The formula in stlrom's (Breach's) syntax: ``alw_[0, 14] (y[t] < 2)``, ``ev_``, ``=>``.

    stlrom has no infinite bound, so ``horizon`` (a time past the end of the trace) stands in
    for one. Until translates, but stlrom's continuous-time until is not rtamt's discrete one.

    :param formula: a formula without parameters (see :meth:`Formula.substitute`); every name
        is a signal.
    :param horizon: the upper bound that replaces ``inf``, in seconds.
    """

    def go(f: Formula) -> str:
        if isinstance(f, Predicate):
            return f"({_breach_expr(f.left)} {f.op} {_breach_expr(f.right)})"
        if isinstance(f, Not):
            return f"(not {go(f.arg)})"
        if isinstance(f, (Always, Eventually)):
            keyword = "alw" if isinstance(f, Always) else "ev"
            return f"({keyword}{_breach_interval(f.interval, horizon)} {go(f.arg)})"
        if isinstance(f, (And, Or, Implies)):
            keyword = {And: "and", Or: "or", Implies: "=>"}[type(f)]
            return f"({go(f.left)} {keyword} {go(f.right)})"
        if isinstance(f, Until):
            return f"({go(f.left)} until{_breach_interval(f.interval, horizon)} {go(f.right)})"
        raise TypeError(f"not an STL formula: {f!r}")

    return go(formula)


def rtamt_monitor(formula: Formula, dt: float) -> Callable[[np.ndarray], np.ndarray]:
    """rtamt's discrete offline monitor of a parameter-free formula over ``y``: rho at every
    sample of one trace (rtamt has no batch and no t = 0-only evaluation)."""
    import rtamt

    spec = rtamt.StlDiscreteTimeOfflineSpecification()
    spec.declare_var("y", "float")
    spec.spec = str(formula).replace("inf)", "inf]")
    spec.set_sampling_period(dt, "s", 0.1)
    spec.parse()

    def rho(y: np.ndarray) -> np.ndarray:
        data = {"time": list(np.arange(len(y)) * dt), "y": y.tolist()}
        return np.array([value for _, value in spec.evaluate(data)])

    return rho


def horizon(n_samples: int, dt: float) -> float:
    """A time one period past the end of a trace: stlrom's stand-in for an infinite bound."""
    return float(np.round(n_samples * dt, 12))


def stlrom_feeder(
    formula: Formula, dt: float, n_samples: int, interpolation: str = "PREVIOUS"
) -> Callable[[np.ndarray], stlrom.STLDriver]:
    """One trace of ``y`` -> a copy of a parsed stlrom driver holding it, fed sample by sample
    (stlrom's only input path); :func:`stlrom_rho` then evaluates it."""
    import stlrom

    template = stlrom.STLDriver()
    text = f"signal y\nphi := {to_breach(formula, horizon(n_samples, dt))}\n"
    if not template.parse_string(text):
        raise ValueError(f"stlrom rejects {text!r}")
    template.set_interpol(interpolation)
    # Exact decimal times, so that 140 * 0.1 is 14, inside [0, 14], as in our rounding.
    times = np.round(np.arange(n_samples) * dt, 12).tolist()

    def feed(y: np.ndarray) -> stlrom.STLDriver:
        driver = template.copy()
        for t, value in zip(times, y.tolist(), strict=True):
            driver.add_sample([t, value])
        return driver

    return feed


def stlrom_rho(driver: stlrom.STLDriver) -> float:
    """stlrom's rho at t = 0 of the formula ``phi`` over the trace a driver holds."""
    return driver.get_monitor("phi").eval_rob()


def case_batch(
    n_traces: int, n_peer: int, repeats: int, peers: Collection[str]
) -> dict[str, float | str]:
    """(a): seconds per trace, and max |ours - peer| of rho at t = 0 on the peers' traces,
    for the installed ``peers`` only."""
    phi = parse(FLYING_ROBOT_FORMULA)
    concrete = phi.substitute(P_BAR)
    rng = np.random.default_rng(0)
    t = np.arange(151) * 0.1
    # Decaying oscillations of random amplitude, rate and frequency: some traces violate.
    scale = np.array([1, 0.05, 0.2])[:, None, None]
    amp, rate, freq = rng.uniform(2, 16, (3, n_traces, 1)) * scale
    y = amp * np.exp(-rate * t) * np.abs(np.cos(freq * t)) + 0.3
    ours = robustness(phi, {"y": y}, 0.1, P_BAR)
    subset = y[:n_peer]  # the peers are slow: time and check them on the first traces

    def max_diff(rho_of: Callable[[np.ndarray], float]) -> float:
        return max(
            abs(rho_of(trace) - rho) for trace, rho in zip(subset, ours[:n_peer], strict=True)
        )

    result: dict[str, float | str] = {
        "ours": median_time(lambda: robustness(phi, {"y": y}, 0.1, P_BAR), repeats) / n_traces,
        "violations": int(np.sum(ours < 0)),
        "breach": to_breach(concrete, horizon(len(t), 0.1)),
    }
    if "rtamt" in peers:
        by_rtamt = rtamt_monitor(concrete, 0.1)
        result["rtamt"] = median_time(lambda: [by_rtamt(trace) for trace in subset], 3) / n_peer
        result["rtamt_diff"] = max_diff(lambda trace: by_rtamt(trace)[0])
    if "stlrom" in peers:
        feed = stlrom_feeder(concrete, 0.1, len(t))
        feed_linear = stlrom_feeder(concrete, 0.1, len(t), "LINEAR")
        fed = [feed(trace) for trace in subset]
        result["stlrom"] = median_time(lambda: [stlrom_rho(feed(s)) for s in subset], 3) / n_peer
        result["stlrom_eval"] = median_time(lambda: [stlrom_rho(d) for d in fed], 3) / n_peer
        result["stlrom_diff"] = max_diff(lambda trace: stlrom_rho(feed(trace)))
        result["linear_diff"] = max_diff(lambda trace: stlrom_rho(feed_linear(trace)))
    return result


def case_long_window(
    n_samples: int, dt: float, repeats: int, peers: Collection[str]
) -> dict[str, float]:
    """(b): seconds per call, and max |ours - peer|, for the installed ``peers`` only; rtamt
    runs once (it slices the window at every sample, O(T w))."""
    formula = parse(WINDOW_FORMULA)
    t = np.arange(n_samples) * dt
    y = np.abs(np.sin(0.7 * t)) * np.exp(-0.05 * t)
    ours_trace = robustness_trace(formula, {"y": y}, dt)
    result = {
        "ours_zero": median_time(lambda: robustness(formula, {"y": y}, dt), repeats),
        "ours_trace": median_time(lambda: robustness_trace(formula, {"y": y}, dt), repeats),
    }
    if "rtamt" in peers:
        start = time.perf_counter()
        rtamt_trace = rtamt_monitor(formula, dt)(y)
        result["rtamt"] = time.perf_counter() - start
        result["rtamt_diff"] = float(np.max(np.abs(rtamt_trace - ours_trace)))
    if "stlrom" in peers:
        feed = stlrom_feeder(formula, dt, n_samples)
        fed = feed(y)
        linear = stlrom_feeder(formula, dt, n_samples, "LINEAR")(y)
        result["stlrom"] = median_time(lambda: stlrom_rho(feed(y)), 3)
        result["stlrom_eval"] = median_time(lambda: stlrom_rho(fed), 3)
        result["stlrom_diff"] = abs(stlrom_rho(fed) - ours_trace[0])
        result["linear_diff"] = abs(stlrom_rho(linear) - ours_trace[0])
    return result


def _us(seconds: float) -> str:
    return f"{seconds * 1e6:,.1f} us"


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:,.2f} ms"


def _table(a: dict, b: dict, sizes: dict) -> str:
    """Times and ratios; "-" where a peer has no figure (not installed, or not that row)."""

    def time_of(case: dict, key: str, unit: Callable[[float], str]) -> str:
        return unit(case[key]) if key in case else "-"

    def ratio(case: dict, key: str, ours: str) -> str:
        return f"{case[key] / case[ours]:,.0f}x" if key in case else "-"

    return "\n".join([
        "| case | ours | rtamt | stlrom | rtamt / ours | stlrom / ours |",
        "|---|---:|---:|---:|---:|---:|",
        f"| (a) Phi(p_bar), {sizes['a']:,} x 151 samples, per trace | {_us(a['ours'])} | "
        f"{time_of(a, 'rtamt', _us)} | {time_of(a, 'stlrom', _us)} | "
        f"{ratio(a, 'rtamt', 'ours')} | {ratio(a, 'stlrom', 'ours')} |",
        f"| (b) `{WINDOW_FORMULA}`, {sizes['b']:,} samples, dt = {sizes['dt']:g}, "
        f"rho at t = 0 | {_ms(b['ours_zero'])} | - | {time_of(b, 'stlrom', _ms)} | - | "
        f"{ratio(b, 'stlrom', 'ours_zero')} |",
        f"| (b) the same, whole robustness trace | {_ms(b['ours_trace'])} | "
        f"{time_of(b, 'rtamt', _ms)} | - | {ratio(b, 'rtamt', 'ours_trace')} | - |",
    ])  # fmt: skip


def report(a: dict, b: dict, sizes: dict, load: str) -> str:
    """The section body: one table of times and ratios, then agreement and conditions; a
    peer missing from ``a`` and ``b`` (not installed) is named with its install hint."""
    notes = [
        "Medians over repeats, peers in the same run; the peers take one trace at a time and "
        f"are timed on the first {sizes['peer']} traces of (a) and once (rtamt) or 3 times "
        "(stlrom) in (b)."
    ]
    agreement = []
    if "stlrom" in a:
        notes.append(
            "A stlrom time includes copying a parsed driver and feeding the samples, one "
            "`add_sample` call each (its only input path); `get_monitor` + `eval_rob` on a fed "
            f"driver alone take {_us(a['stlrom_eval'])} per trace in (a) and "
            f"{_ms(b['stlrom_eval'])} in (b)."
        )
    if "rtamt" in a:
        notes.append(
            "rtamt's time includes building its dict of lists; it evaluates every sample, so it "
            "sits in the whole-trace row."
        )
        agreement.append(
            f"(a) rtamt {a['rtamt_diff']:.1e} (rho at t = 0), (b) rtamt {b['rtamt_diff']:.1e} "
            "(whole trace)"
        )
    if "stlrom" in a:
        agreement.append(
            f"(a) stlrom {a['stlrom_diff']:.1e}, (b) stlrom {b['stlrom_diff']:.1e} (t = 0). "
            "stlrom runs with PREVIOUS (sample-and-hold) interpolation; with its default LINEAR "
            f"the difference is {a['linear_diff']:.1e} in (a) and {b['linear_diff']:.1e} in (b)"
        )
    missing = [f"{peer} (install it with `{cmd}`)" for peer, cmd in PEERS.items() if peer not in a]
    paragraphs = [_table(a, b, sizes), " ".join(notes)]
    if agreement:
        paragraphs.append(
            f"Agreement, max |ours - peer|: {'; '.join(agreement)}. Agreement on Phi does not "
            "carry over to every formula (the docstring of `benchmarks/bench_stl.py` says where "
            "stlrom differs)."
        )
    if missing:
        paragraphs.append(f"Not installed, so skipped: {'; '.join(missing)}.")
    paragraphs.append(
        f"(a) has {a['violations']} violating traces out of {sizes['a']:,}. stlrom's formula "
        f"for (a), by `to_breach`: `{a['breach']}`.\n\n"
        f"Targets: (a) <= 10 us per trace, (b) <= 5 ms. {load}."
    )
    return "\n\n".join(paragraphs)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="tiny sizes, no BENCHMARKS.md")
    args = parser.parse_args(argv)
    load_before = os.getloadavg()[0]
    if args.quick:
        sizes = {"a": 20, "peer": 5, "b": 2_001, "dt": 1e-2}
        repeats = 3
    else:
        sizes = {"a": 1000, "peer": 100, "b": 100_001, "dt": 1e-3}
        repeats = 30
    peers = installed_peers()
    a = case_batch(sizes["a"], sizes["peer"], repeats, peers)
    b = case_long_window(sizes["b"], sizes["dt"], repeats, peers)
    body = report(a, b, sizes, load_note(load_before))
    print(body)
    if not args.quick:
        write_section("STL", body, COMMAND)


if __name__ == "__main__":
    main()
