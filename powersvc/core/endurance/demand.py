"""Piecewise-constant demands for the block solver: legs of a mean power and its sustained peak,
and the demand each step of the time grid sees."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PiecewiseDemand", "step_power", "leg_power"]


@dataclass(frozen=True)
class PiecewiseDemand:
    """Member ``b`` draws ``power_w[b, j]`` while ``t < breaks_s[b, j]`` (the first such ``j``; ``breaks_s``
    padded with ``inf``) and ``power_w[b, -1]`` after the last break; ``peak_w`` (same shape, never below
    ``power_w``) is the sustained peak checked for the cutoff. ``breaks_s``: (B, L); the powers (B, L + 1).
    """

    breaks_s: np.ndarray
    power_w: np.ndarray
    peak_w: np.ndarray
    #: A peak was given (else the cutoff is checked at the mean, ``peak_w`` is ``power_w``).
    has_peak: bool

    @classmethod
    def of(cls, breaks_s, power_w, peak_power_w=None) -> "PiecewiseDemand":
        """Validated arrays; ``peak_power_w`` None: the cutoff is checked at the mean."""
        breaks = np.asarray(breaks_s, dtype=float)
        pw = np.asarray(power_w, dtype=float)
        if breaks.ndim != 2 or pw.shape != (breaks.shape[0], breaks.shape[1] + 1):
            raise ValueError(f"breaks_s must be (B, L) and power_w (B, L + 1), got {breaks.shape} and {pw.shape}")
        pk = pw if peak_power_w is None else np.maximum(np.asarray(peak_power_w, dtype=float), pw)  # a peak >= the mean
        if pk.shape != pw.shape:
            raise ValueError(f"peak_power_w must have the shape of power_w {pw.shape}, got {pk.shape}")
        return cls(breaks, pw, pk, peak_power_w is not None)

    @property
    def n_members(self) -> int:
        return self.power_w.shape[0]

    def rows(self, members: np.ndarray) -> "PiecewiseDemand":
        """The demand of the given members only."""
        return PiecewiseDemand(self.breaks_s[members], self.power_w[members], self.peak_w[members], self.has_peak)


def leg_power(demand: PiecewiseDemand, t_k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mean and the peak of the leg in force at each step's start (B, K) (the zero-order hold:
    a step draws the demand of its start)."""
    # Leg of every step: the number of breaks at or before its start (as the step function sees it).
    leg = (demand.breaks_s[:, None, :] <= t_k[None, :, None]).sum(axis=2)
    return np.take_along_axis(demand.power_w, leg, axis=1), np.take_along_axis(demand.peak_w, leg, axis=1)


def step_power(breaks: np.ndarray, power_w: np.ndarray, peak_w: np.ndarray, t_k: np.ndarray, dt_s: float):
    """Per step [t_k, t_k + dt): the mean demand, and the peak of the leg in force at the step's start
    and just before its end (the instants at which the cutoff is checked); (B, K) each.

    ``breaks`` (B, L) ascending per row (inf-padded). The mean is the energy of the piecewise-constant
    demand between the step's edges / dt: the energy to an edge is that of the legs completed before
    it plus the part of the leg in force (a NaN leg makes the energy unknown from its start on).
    """
    b, n_brk = breaks.shape
    kb = t_k.size
    if n_brk == 0:  # one leg: the same demand in every step
        shape = (b, kb)
        return (np.broadcast_to(power_w[:, :1], shape), np.broadcast_to(peak_w[:, :1], shape),
                np.broadcast_to(peak_w[:, :1], shape))
    edges = np.append(t_k, t_k[-1] + dt_s)  # (K + 1,)
    starts = np.concatenate([np.zeros((b, 1)), breaks], axis=1)  # (B, L + 1) leg start times
    with np.errstate(invalid="ignore"):  # inf - inf of padded breaks: zero-length legs, no energy
        dur = np.concatenate([breaks, np.full((b, 1), np.inf)], axis=1) - starts
    # Leg in force at each edge = breaks at or before it; just before the next edge = breaks before
    # it. Counted for all rows by one sorted search: each break's edge index, offset per row so that
    # the rows follow each other in one ascending array.
    span = kb + 2
    rows = np.arange(b)[:, None]
    off = rows * span
    q = np.arange(kb + 1)[None, :] + off
    first_at_or_after = (np.searchsorted(edges, breaks, side="left") + off).ravel()
    first_after = (np.searchsorted(edges, breaks, side="right") + off).ravel()
    at = np.searchsorted(first_at_or_after, q, side="right") - rows * n_brk  # (B, K + 1)
    before_end = np.searchsorted(first_after, q[:, 1:], side="right") - rows * n_brk  # (B, K)
    with np.errstate(invalid="ignore"):  # 0 x inf of a zero demand on the open last leg
        leg_e = np.where(dur > 0, power_w * dur, 0.0)
    done = np.zeros((b, n_brk + 1))
    np.cumsum(leg_e[:, :-1], axis=1, out=done[:, 1:])  # energy of the legs before each leg
    into = edges[None, :] - starts[rows, at]
    energy = done[rows, at] + np.where(into > 0, power_w[rows, at] * into, 0.0)
    mean = (energy[:, 1:] - energy[:, :-1]) / dt_s
    return mean, peak_w[rows, at[:, :-1]], peak_w[rows, before_end]
