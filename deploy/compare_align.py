"""Aligning two runs in time: on a logged event both have, or by cross-correlating joint positions.

Convention: `shift_s` is how much later B's clock reads at the same moment of the run, so a
sample of A at `t` pairs with B at `t + shift_s`.

The cross-correlation is normalised over the overlap at each lag (a Pearson r per lag, pooled
over the joints): the raw full cross-correlation sums fewer products at larger lags and so
biases the estimate toward zero lag (FIELD-NOTES "Comparing trajectories").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bus.errors import ConfigError
from deploy.log_reader import RunLog

METHODS = ("auto", "events", "xcorr", "none")
SNAP = 1e-3  # of a period: B samples closer than this to the asked time are taken as they are, not interpolated


@dataclass(frozen=True, slots=True)
class Alignment:
    method: str              # "events", "xcorr" or "none"
    anchor: str              # the event used ("walk", "attack"), or "" for xcorr and none
    shift_s: float           # B's time = A's time + shift_s
    shift_ticks: float       # shift_s in A's control periods
    period_s: float          # A's sensor period (median)
    anchor_a_s: float        # the alignment point on A's clock (the event, or the start of the overlap)
    score: float | None      # xcorr: the pooled r at the chosen lag
    detail: str


def period_s(run: RunLog) -> float:
    t = run.topic("sensors").t_s
    if len(t) < 2:
        raise ConfigError(f"{run.path}: expected at least two sensor frames to find the period, got {len(t)}")
    return float(np.median(np.diff(t)))


def event_time(run: RunLog, anchor: str) -> float | None:
    """The first walk start (a `mode` event to walk) or the first attack start (`attack`, not disarmed)."""
    for e in run.events:
        ev = e.event
        if anchor == "walk" and ev.kind == "mode" and ev.rule == "walk":
            return e.t_s
        if anchor == "attack" and ev.kind == "attack" and ev.rule != "disarmed":
            return e.t_s
    return None


def sample_at(t_src: np.ndarray, values: np.ndarray, t_query: np.ndarray, period: float) -> np.ndarray:
    """`values` (n, ...) at the times `t_query`, linearly interpolated between samples.

    A query within SNAP periods of a sample takes that sample exactly, so runs on the same tick
    grid (lockstep) compare without interpolation error. Queries outside [t_src[0], t_src[-1]]
    are the caller's to avoid.
    """
    flat = values.reshape(len(values), -1)
    right = np.clip(np.searchsorted(t_src, t_query), 1, len(t_src) - 1)
    left = right - 1
    frac = (t_query - t_src[left]) / (t_src[right] - t_src[left])
    tol = SNAP * period / np.maximum(t_src[right] - t_src[left], 1e-12)
    frac = np.where(np.abs(frac) < tol, 0.0, np.where(np.abs(frac - 1.0) < tol, 1.0, frac))[:, None]
    out = flat[left] * (1.0 - frac) + flat[right] * frac
    exact_left, exact_right = (frac[:, 0] == 0.0), (frac[:, 0] == 1.0)
    out[exact_left] = flat[left[exact_left]]       # no 0 * nan from the unused neighbour
    out[exact_right] = flat[right[exact_right]]
    return out.reshape((len(t_query), *values.shape[1:]))


def _grid(run: RunLog, names: list[str], period: float) -> np.ndarray:
    s = run.topic("sensors")
    cols = [run.joint_names.index(j) for j in names]
    t = s.t_s[0] + np.arange(round((s.t_s[-1] - s.t_s[0]) / period) + 1) * period
    return sample_at(s.t_s, s["q"][:, cols], t, period)


def centred(x: np.ndarray) -> np.ndarray:
    """Columns of x (n, c) minus their mean over the finite samples, non-finite ones 0 (no say in a correlation).

    By hand rather than nanmean, which warns on a column with no finite sample (a joint logged as null).
    """
    ok = np.isfinite(x)
    filled = np.where(ok, x, 0.0)
    mean = filled.sum(axis=0) / np.maximum(ok.sum(axis=0), 1)
    return np.where(ok, filled - mean, 0.0)


def overlap_r(a: np.ndarray, b: np.ndarray, max_lag: int) -> tuple[np.ndarray, np.ndarray]:
    """Pooled Pearson r of a[i] with b[i + k] over each lag's overlap, for k in -max_lag..max_lag.

    a (n_a, c), b (n_b, c) on one sample grid. Returns (lags, r); r is nan where the overlap has
    no variance.
    """
    a, b = centred(a), centred(b)
    n_a, n_b = len(a), len(b)
    nfft = 1 << int(np.ceil(np.log2(n_a + n_b)))
    cross = np.fft.irfft(np.conj(np.fft.rfft(a, nfft, axis=0)) * np.fft.rfft(b, nfft, axis=0), nfft, axis=0)
    lags = np.arange(-max_lag, max_lag + 1)
    sab = cross[lags % nfft].sum(axis=1)          # sum_i a[i] b[i + k], over all channels
    lo = np.maximum(0, -lags)                     # overlap: i in [lo, hi)
    hi = np.minimum(n_a, n_b - lags)
    length = (hi - lo).astype(np.float64)

    def window_sums(x: np.ndarray, start: np.ndarray, stop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c1 = np.vstack([np.zeros(x.shape[1]), np.cumsum(x, axis=0)])
        c2 = np.vstack([np.zeros(x.shape[1]), np.cumsum(x * x, axis=0)])
        return c1[stop] - c1[start], (c2[stop] - c2[start]).sum(axis=1)

    sa, saa = window_sums(a, lo, hi)
    sb, sbb = window_sums(b, lo + lags, hi + lags)
    cov = sab - (sa * sb).sum(axis=1) / length
    var_a = saa - (sa * sa).sum(axis=1) / length
    var_b = sbb - (sb * sb).sum(axis=1) / length
    with np.errstate(invalid="ignore", divide="ignore"):
        r = cov / np.sqrt(var_a * var_b)
    r[~((var_a > 1e-12) & (var_b > 1e-12))] = np.nan
    return lags, r


def _xcorr(a: RunLog, b: RunLog, period: float, max_shift_s: float) -> Alignment:
    names = [j for j in a.joint_names if j in b.joint_names]
    if not names:
        raise ConfigError(f"{a.path} and {b.path}: expected joints in common to cross-correlate, got "
                          f"{list(a.joint_names)} and {list(b.joint_names)}")
    xa, xb = _grid(a, names, period), _grid(b, names, period)
    # At least half of the shorter run overlaps at any lag tried: a short overlap's r is noise.
    max_lag = min(round(max_shift_s / period), min(len(xa), len(xb)) // 2)
    lags, r = overlap_r(xa, xb, max_lag)
    if np.all(np.isnan(r)):
        raise ConfigError(f"{a.path} and {b.path}: the joint positions do not move in the overlap, so "
                          "cross-correlation cannot align them; use --align events or none")
    best = int(np.nanargmax(r))
    ta0, tb0 = a.topic("sensors").t_s[0], b.topic("sensors").t_s[0]
    shift = float(tb0 - ta0 + lags[best] * period)
    return Alignment("xcorr", "", shift, shift / period, period, float(max(ta0, tb0 - shift)), float(r[best]),
                     f"peak pooled r {r[best]:.4f} at lag {lags[best]} ticks over ±{max_lag} ticks, "
                     f"{len(names)} joints")


def align_runs(a: RunLog, b: RunLog, method: str = "auto", *, max_shift_s: float = 5.0) -> Alignment:
    """Find B's time shift against A. auto: events when both have one (walk first, then attack), else xcorr."""
    if method not in METHODS:
        raise ConfigError(f"align: expected one of {list(METHODS)}, got {method!r}")
    period = period_s(a)
    if method in ("auto", "events"):
        for anchor in ("walk", "attack"):
            ta, tb = event_time(a, anchor), event_time(b, anchor)
            if ta is not None and tb is not None:
                shift = tb - ta
                return Alignment("events", anchor, shift, shift / period, period, ta, None,
                                 f"first {anchor} start: {ta:.3f} s in A, {tb:.3f} s in B")
        if method == "events":
            have = {run.path.name: sorted({f"{e.event.kind}:{e.event.rule}" for e in run.events}) for run in (a, b)}
            raise ConfigError(f"--align events: expected a walk start or an attack start in both logs, got {have}")
    if method == "none":
        t0 = max(a.topic("sensors").t_s[0], b.topic("sensors").t_s[0])
        return Alignment("none", "", 0.0, 0.0, period, float(t0), None, "the logs' own clocks")
    return _xcorr(a, b, period, max_shift_s)
