"""Windowed re-alignment: a shift between two runs that varies slowly along them, tracked window by window.

Two walking runs drift apart in gait phase: a slightly different gait frequency (a different
physics step, quantised gains, latency) or chaos alone slides one against the other by a
growing amount, so over a minute no single shift lines them up. Here A's joint positions are
cut into windows (`window_s`, every `hop_s`); each window's lag is the one of highest
overlap-normalised pooled Pearson r within ± `search_s` of the previous window's (± half the
gait period by default, so a cycle can never be skipped), refined between ticks by a parabola
through the peak; a window whose search B does not wholly cover is left out. The lag at any
moment is interpolated linearly between window centres (and extrapolated from the end
segments). What it removes, phase drift, is reported as the track itself: its range, its
drift, and its slope (`stretch`: B's time per A's time, minus one).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from bus.errors import ConfigError
from deploy.compare_align import Alignment, centred, sample_at
from deploy.log_reader import RunLog

GAIT_BAND_HZ = (0.3, 10.0)  # where the dominant joint frequency is looked for


@dataclass(frozen=True, slots=True)
class LagTrack:
    window_s: float
    hop_s: float
    search_s: float              # each window's lag within ± this of the previous window's
    gait_period_s: float | None  # A's dominant joint period, when search_s came from it
    t_s: np.ndarray              # window centres, A's clock
    shift_s: np.ndarray          # B's time minus A's at each centre (the base shift plus the window's lag)
    r: np.ndarray                # pooled r at each window's lag

    def at(self, t_a: np.ndarray) -> np.ndarray:
        """The shift at A's times: linear between centres, extrapolated along the end segments."""
        t_a = np.asarray(t_a, dtype=np.float64)
        if len(self.t_s) == 1:
            return np.full(t_a.shape, self.shift_s[0])
        out = np.interp(t_a, self.t_s, self.shift_s)
        lo, hi = t_a < self.t_s[0], t_a > self.t_s[-1]
        slope0 = (self.shift_s[1] - self.shift_s[0]) / (self.t_s[1] - self.t_s[0])
        slope1 = (self.shift_s[-1] - self.shift_s[-2]) / (self.t_s[-1] - self.t_s[-2])
        out[lo] = self.shift_s[0] + slope0 * (t_a[lo] - self.t_s[0])
        out[hi] = self.shift_s[-1] + slope1 * (t_a[hi] - self.t_s[-1])
        return out

    def summary(self) -> dict[str, Any]:
        stretch = float(np.polyfit(self.t_s, self.shift_s, 1)[0]) if len(self.t_s) > 1 else 0.0
        return {"window_s": self.window_s, "hop_s": self.hop_s, "search_s": self.search_s,
                "gait_period_s": self.gait_period_s, "windows": len(self.t_s),
                "shift_min_s": float(self.shift_s.min()), "shift_max_s": float(self.shift_s.max()),
                "shift_first_s": float(self.shift_s[0]), "shift_last_s": float(self.shift_s[-1]),
                "drift_s": float(self.shift_s[-1] - self.shift_s[0]), "stretch": stretch,
                "r_min": float(np.min(self.r)), "r_median": float(np.median(self.r)),
                "t_s": self.t_s.tolist(), "shift_s": self.shift_s.tolist(), "r": self.r.tolist()}


def _joints(run: RunLog, names: list[str]) -> tuple[np.ndarray, np.ndarray]:
    s = run.topic("sensors")
    return s.t_s, s["q"][:, [run.joint_names.index(j) for j in names]]


def dominant_period_s(x: np.ndarray, period_s: float) -> float | None:
    """The period of the strongest frequency in GAIT_BAND_HZ of the pooled joint spectrum; None if nothing moves."""
    x = centred(x)
    if len(x) < 8 or not np.any(x.std(axis=0) > 1e-9):
        return None
    power = (np.abs(np.fft.rfft(x * np.hanning(len(x))[:, None], axis=0)) ** 2).sum(axis=1)
    f = np.fft.rfftfreq(len(x), period_s)
    band = (f >= GAIT_BAND_HZ[0]) & (f <= GAIT_BAND_HZ[1])
    if not band.any():
        return None
    return float(1.0 / f[band][np.argmax(power[band])])


def _pooled_r(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(axis=0), b - b.mean(axis=0)
    den = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / den) if den > 1e-12 else float("nan")


def track_lag(a: RunLog, b: RunLog, base: Alignment, *, window_s: float = 2.0, hop_s: float | None = None,
              search_s: float | None = None) -> LagTrack:
    """Track B's shift against A window by window, starting from `base` (events or xcorr)."""
    hop_s = window_s / 2 if hop_s is None else hop_s
    if not (window_s > 0 and 0 < hop_s <= window_s):
        raise ConfigError(f"windowed alignment: expected window_s > 0 and 0 < hop_s <= window_s, got window_s "
                          f"{window_s}, hop_s {hop_s}")
    period = base.period_s
    names = [j for j in a.joint_names if j in b.joint_names]
    ta_src, qa_src = _joints(a, names)
    tb_src, qb_src = _joints(b, names)
    ta = ta_src[0] + np.arange(round((ta_src[-1] - ta_src[0]) / period) + 1) * period
    xa = sample_at(ta_src, qa_src, ta, period)
    k0 = int(np.ceil((tb_src[0] - ta[0] - base.shift_s) / period - 1e-6))   # B's grid: A's grid + shift, index k
    k1 = int(np.floor((tb_src[-1] - ta[0] - base.shift_s) / period + 1e-6))
    if k1 - k0 < 2:
        raise ConfigError("windowed alignment: B has fewer than two samples on A's grid after the base shift")
    xb = sample_at(tb_src, qb_src, ta[0] + base.shift_s + np.arange(k0, k1 + 1) * period, period)
    gait = None
    if search_s is None:
        gait = dominant_period_s(xa, period)
        if gait is None:
            raise ConfigError(f"{a.path}: the joints do not move, so there is no gait period to bound the windowed "
                              "search; give --search-s, or align globally (--align auto, events, xcorr or none)")
        search_s = gait / 2
    n_win, n_hop, half = round(window_s / period), max(1, round(hop_s / period)), max(1, round(search_s / period))
    if n_win < 4:
        raise ConfigError(f"windowed alignment: window_s {window_s} s is under 4 of A's samples ({period:.4f} s)")
    centres, lags, rs = [], [], []
    prev = 0.0
    for i0 in range(0, len(xa) - n_win + 1, n_hop):
        wa = xa[i0:i0 + n_win]
        centre = round(prev)
        cand = list(range(centre - half, centre + half + 1))
        if i0 + cand[0] - k0 < 0 or i0 + cand[-1] - k0 + n_win > len(xb) or wa.std(axis=0).max() < 1e-9:
            continue  # B does not cover the whole search (a cut search finds a false peak), or A stands still
        r = np.array([_pooled_r(wa, xb[i0 + L - k0:i0 + L - k0 + n_win]) for L in cand])
        if np.all(np.isnan(r)):
            continue
        best = int(np.nanargmax(r))
        frac = 0.0
        exact = r[best] > 1.0 - 1e-9   # the same samples (a run against itself, lockstep twins): no refinement
        if not exact and 0 < best < len(r) - 1 and np.isfinite(r[best - 1]) and np.isfinite(r[best + 1]):
            den = r[best - 1] - 2 * r[best] + r[best + 1]
            frac = float(np.clip(0.5 * (r[best - 1] - r[best + 1]) / den, -0.5, 0.5)) if den < 0 else 0.0
        prev = cand[best] + frac
        centres.append(ta[i0] + (n_win - 1) / 2 * period)
        lags.append(prev)
        rs.append(r[best])
    if not centres:
        raise ConfigError(f"windowed alignment: no {window_s} s window of A overlaps B with moving joints")
    return LagTrack(window_s, hop_s, float(search_s), gait, np.array(centres),
                    base.shift_s + np.array(lags) * period, np.array(rs))
