"""Trends of a subject's measurements: is a change real, or capture-to-capture noise?

Two captures a month apart that differ by 4 mm in inseam say little on their own: a
reduced capture (320x240, 16 frames per pose) measures lengths with a scatter of a few
millimetres. :func:`fit_trend` fits a straight line to one measurement over the capture
dates by least squares (``scipy.stats.linregress``) and, from three readable captures
on, a confidence interval for its rate from the scatter about the line (Student's t
with n - 2 degrees of freedom): the change is *distinguishable* from that scatter when
the interval excludes zero. The scatter itself (residual standard deviation) is the
subject's own estimate of the measurement noise plus whatever is not linear.

:func:`report_trends` does it for every measurement of a
:class:`avatars.timeline.TimelineReport` (damaged captures and missing values left out).
Rates are SI units per day; the renderings show the fitted change from the first
capture to the last (rate x span) and its interval.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Seconds per day; capture times are datetimes.
_DAY = 86400.0


@dataclass(frozen=True)
class Trend:
    """A straight-line fit of one measurement against time.

    key: the measurement (``height_m``, ``bone_lengths_m.spine``, ...).
    count: captures with a value; span_days: first to last of them.
    rate: SI units per day (None: fewer than two dates).
    low, high: the ``confidence`` interval of the rate (None below three captures).
    scatter: residual standard deviation about the line, SI units (None below three).
    first, last: the line's values at the first and last capture (None without a rate).
    """

    key: str
    count: int
    span_days: float
    rate: float | None
    low: float | None
    high: float | None
    scatter: float | None
    confidence: float
    first: float | None = None
    last: float | None = None

    @property
    def has_interval(self) -> bool:
        return self.low is not None and self.high is not None

    @property
    def distinguishable(self) -> bool | None:
        """True when the interval excludes zero (a change beyond the scatter), False when
        it holds zero, None without an interval (fewer than three captures)."""
        if not self.has_interval:
            return None
        return self.low > 0 or self.high < 0

    def to_json(self) -> dict:
        return {"key": self.key, "count": self.count, "span_days": self.span_days,
                "rate_per_day": self.rate, "low_per_day": self.low, "high_per_day": self.high,
                "scatter": self.scatter, "confidence": self.confidence,
                "distinguishable": self.distinguishable, "first": self.first, "last": self.last}


def fit_trend(days, values, key: str = "", confidence: float = 0.95) -> Trend:
    """The trend of ``values`` (SI, None or NaN where missing) at ``days`` (float days
    from any origin, same length); see the module docstring."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence {confidence}: must be in (0, 1)")
    d = np.asarray(days, np.float64)
    v = np.array([np.nan if x is None else float(x) for x in values], np.float64)
    if d.shape != v.shape or d.ndim != 1:
        raise ValueError(f"days {d.shape} and values {v.shape}: expected two sequences of one length")
    ok = np.isfinite(d) & np.isfinite(v)
    d, v = d[ok], v[ok]
    n = len(v)
    span = float(np.ptp(d)) if n else 0.0
    if n < 2 or span <= 0.0:
        return Trend(key, n, span, None, None, None, None, confidence)
    from scipy import stats

    fit = stats.linregress(d, v)
    rate = float(fit.slope)
    first = float(fit.intercept + rate * d.min())
    last = float(fit.intercept + rate * d.max())
    if n < 3:
        return Trend(key, n, span, rate, None, None, None, confidence, first, last)
    resid = v - (fit.intercept + rate * d)
    scatter = float(math.sqrt(np.sum(resid ** 2) / (n - 2)))
    # The slope's standard error from the residuals (linregress's own is NaN when the
    # values do not vary at all).
    stderr = scatter / math.sqrt(float(np.sum((d - d.mean()) ** 2)))
    half = float(stats.t.ppf(0.5 + confidence / 2, n - 2)) * stderr
    return Trend(key, n, span, rate, rate - half, rate + half, scatter, confidence, first, last)


def report_trends(report, confidence: float = 0.95) -> dict:
    """{key: Trend} for every measurement of a timeline report, over its readable rows.

    Body measurements get ``confidence`` each. The bone lengths are tested together
    (some twenty bones: at 95 % each, one unchanged bone in a timeline would be called
    changed more often than not), so their intervals are Bonferroni-widened to
    ``1 - (1 - confidence) / bones``: the chance that *any* unchanged bone is called
    changed stays at most ``1 - confidence``.
    """
    bones = set(report.bone_keys)
    family = 1.0 - (1.0 - confidence) / max(len(bones), 1)

    def level(k):
        return family if k in bones else confidence

    rows = report.readable
    if not rows:
        return {k: Trend(k, 0, 0.0, None, None, None, None, level(k)) for k in report.keys}
    t0 = rows[0].captured_at
    days = [(r.captured_at - t0).total_seconds() / _DAY for r in rows]
    return {k: fit_trend(days, [r.values.get(k) for r in rows], k, level(k)) for k in report.keys}
