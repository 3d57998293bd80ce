"""Parametric STL: a monotone formula, its parameters and how its signals come from states.

A :class:`PSTLSpec` is what mining (:mod:`cegil_gym.stl.mining`) and the CEGIL loop need of a
requirement; each plant's requirement is in its problem's package (e.g.
:mod:`cegil_gym.flying_robot.requirement`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from cegil_gym.errors import SpecificationError
from cegil_gym.stl.semantics import robustness
from cegil_gym.stl.syntax import Formula, nonlinear_terms


@dataclass(frozen=True)
class PSTLParameter:
    """One parameter of a PSTL formula.

    :param name: the name used in the formula.
    :param default: the training valuation.
    :param low: lower end of the box that mining searches.
    :param high: upper end of that box.
    :param direction: +1 if a larger value makes the formula easier to satisfy, -1 if harder.
    """

    name: str
    default: float
    low: float
    high: float
    direction: int

    def __post_init__(self) -> None:
        if not self.low <= self.default <= self.high or self.direction not in (-1, 1):
            raise SpecificationError(f"bad parameter spec {self}")


@dataclass(frozen=True)
class PSTLSpec:
    """A monotone PSTL formula, its parameters and how to get its signals from states.

    :param formula: the parsed formula.
    :param parameters: its parameters, in the paper's order.
    :param signals: states (..., T, n) -> the formula's signals, each (..., T).
    """

    formula: Formula
    parameters: tuple[PSTLParameter, ...]
    signals: Callable[[np.ndarray], dict[str, np.ndarray]]

    def __post_init__(self) -> None:
        missing = self.formula.interval_names - set(self.names)
        if missing:
            raise SpecificationError(f"interval parameters {sorted(missing)} have no PSTLParameter")
        unused = set(self.names) - self.formula.names
        if unused:
            raise SpecificationError(f"parameters {sorted(unused)} do not occur in {self.formula}")
        nonlinear = nonlinear_terms(self.formula, self.names)
        if nonlinear:
            raise SpecificationError(
                f"{nonlinear[0]} is not linear in the parameters {list(self.names)}; a "
                "parameter may be a threshold or the coefficient of a signal (PSTL's linear "
                "terms), on which mining's monotonicity rests"
            )

    @property
    def names(self) -> tuple[str, ...]:
        """Parameter names in order."""
        return tuple(p.name for p in self.parameters)

    @property
    def default(self) -> dict[str, float]:
        """The training valuation, name -> value."""
        return {p.name: p.default for p in self.parameters}

    @property
    def ranges(self) -> dict[str, tuple[float, float]]:
        """name -> (low, high), the mining box."""
        return {p.name: (p.low, p.high) for p in self.parameters}

    @property
    def directions(self) -> dict[str, int]:
        """name -> +1 (larger is easier) or -1 (larger is harder)."""
        return {p.name: p.direction for p in self.parameters}

    def instantiate(self, valuation: Mapping[str, float] | None = None) -> Formula:
        """The STL formula Phi(p) with constants in place of parameters (default: p_bar)."""
        return self.formula.substitute({**self.default, **(valuation or {})})

    def robustness(
        self,
        states: ArrayLike,
        dt: float,
        params: Mapping[str, ArrayLike] | None = None,
    ) -> float | np.ndarray:
        """Robustness at t = 0 of state traces (T, n) or (B, T, n).

        :param states: sampled states, time on the second to last axis.
        :param dt: sample period in seconds.
        :param params: valuations (scalars or (K,) arrays); missing ones take the default.
        """
        valuation = {**self.default, **(params or {})}
        return robustness(self.formula, self.signals(np.asarray(states)), dt, valuation)
