"""Summaries over seeds, shared by the tables and plots of the paper's experiments (Tables 1 and 2,
Figs. 7 and 8): :class:`Stat` (mean and sample standard deviation), :func:`summarise` (group the
records, summarise one metric over the seeds) and the order of specimens and operators in the
records.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Stat:
    """Mean and spread over seeds: ``mean``, ``sd`` (sample standard deviation, ddof=1; 0 for
    one seed), ``n`` and the ``values`` themselves (seed order)."""

    mean: float
    sd: float
    n: int
    values: tuple

    @classmethod
    def of(cls, values) -> "Stat":
        v = np.asarray(list(values), np.float64)
        return cls(float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0, int(v.size), tuple(v.tolist()))

    def fmt(self, digits: int = 1) -> str:
        return f"{self.mean:.{digits}f} ± {self.sd:.{digits}f}" if self.n > 1 else f"{self.mean:.{digits}f}"


def summarise(records, by: tuple[str, ...], value: str = "rmse_um") -> dict[tuple, Stat]:
    """Group ``records`` by the fields ``by`` and summarise ``value`` over the rest (the seeds)."""
    groups: dict[tuple, list] = {}
    for r in records:
        groups.setdefault(tuple(r[k] for k in by), []).append(r[value])
    return {k: Stat.of(v) for k, v in groups.items()}


def _specimens_of(records) -> list[str]:
    return list(dict.fromkeys(r["specimen"] for r in records))


def _operators_of(records) -> list[str]:
    return list(dict.fromkeys(r["operator"] for r in records))


def _per_seed_mean_over_specimens(records, key: str, value: str = "rmse_steps") -> dict[str, Stat]:
    """For each ``key`` value: per seed the mean over specimens of ``value``, then a Stat over seeds."""
    acc: dict[tuple, list] = {}
    for r in records:
        acc.setdefault((r[key], r["seed"]), []).append(r[value])
    per: dict[str, list] = {}
    for (k, _seed), v in acc.items():
        per.setdefault(k, []).append(float(np.mean(v)))
    return {k: Stat.of(v) for k, v in per.items()}
