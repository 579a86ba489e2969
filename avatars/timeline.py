"""A subject's timeline: body measurements per capture date and their changes.

:func:`timeline_report` reads the measurements that each capture's ``capture.json``
records (:func:`avatars.measurements.measure`, so no mesh is loaded) into one row per
capture, oldest first, with every figure flattened (bone lengths as
``bone_lengths_m.<joint>``) and its change since the previous readable capture. Damaged
captures keep their row, with the library's error and no values; changes skip over them.

Three renderings of a report:

- :func:`format_table`: plain text for the terminal (``avatar library timeline``).
- :func:`write_plot`: a PNG, one matplotlib panel per group of measurements (lengths,
  girths, volume and area, bone lengths) against the capture dates, damaged captures
  marked. matplotlib is imported only here, with its Agg canvas (no pyplot, no global
  backend change).
- :func:`write_html`: one self-contained page: the previews side by side, the plot and
  the table of values and changes, images embedded as base64 data URIs.
- :func:`write_csv`: one row per capture for a spreadsheet or a statistics package:
  every figure in SI units at full precision, then its change (``change.<key>``).

All figures are SI in the report and its JSON (metres, m², m³); the renderings show
volume in litres and length changes in millimetres.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import math
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path

from motions.atomic import write_bytes

from .library import PREVIEW_FILE, Library
from .trend import Trend, report_trends

#: The body measurements of a row, in display order.
BODY_KEYS = ("height_m", "arm_span_m", "inseam_m", "chest_girth_m", "waist_girth_m", "hip_girth_m",
             "volume_m3", "surface_area_m2")
#: Prefix of the flattened bone-length keys: ``bone_lengths_m.leftUpperLeg``.
BONE_PREFIX = "bone_lengths_m."

LABELS = {"height_m": "height", "arm_span_m": "arm span", "inseam_m": "inseam",
          "chest_girth_m": "chest girth", "waist_girth_m": "waist girth", "hip_girth_m": "hip girth",
          "volume_m3": "volume", "surface_area_m2": "surface area"}

#: (title, keys) of the plot's panels; the bone panel takes the bone keys.
GROUPS = (("Height, arm span, inseam", ("height_m", "arm_span_m", "inseam_m")),
          ("Girths", ("chest_girth_m", "waist_girth_m", "hip_girth_m")),
          ("Volume and surface area", ("volume_m3", "surface_area_m2")),
          ("Bone lengths", ()))
#: The bone panel shows at most this many bones (those that changed most).
PLOT_BONES = 10
#: The terminal's bone table shows at most this many (latest) captures.
TABLE_CAPTURES = 6


class TimelineError(ValueError):
    """A timeline cannot be rendered as asked."""


@dataclass(frozen=True)
class _Unit:
    """How one measurement is shown: value in ``unit`` (x ``scale``), change in
    ``change_unit`` (x ``change_scale``)."""

    unit: str
    scale: float
    digits: int
    change_unit: str
    change_scale: float
    change_digits: int


_LENGTH = _Unit("m", 1.0, 4, "mm", 1e3, 1)
_VOLUME = _Unit("L", 1e3, 2, "L", 1e3, 2)
_AREA = _Unit("m²", 1.0, 3, "m²", 1.0, 3)


def unit_of(key: str) -> _Unit:
    if key == "volume_m3":
        return _VOLUME
    if key == "surface_area_m2":
        return _AREA
    return _LENGTH


def label_of(key: str) -> str:
    return key[len(BONE_PREFIX):] if key.startswith(BONE_PREFIX) else LABELS.get(key, key)


def format_value(key: str, value: float | None) -> str:
    if value is None:
        return "-"
    u = unit_of(key)
    return f"{value * u.scale:.{u.digits}f}"


def format_change(key: str, change: float | None) -> str:
    """``+5.0`` / ``-1.2`` in the change unit, ``0.0`` when it rounds to zero, ``-``
    when unknown."""
    if change is None:
        return "-"
    u = unit_of(key)
    text = f"{change * u.change_scale:+.{u.change_digits}f}"
    return text[1:] if float(text) == 0 else text


def trend_text(trend: Trend) -> str:
    """One measurement's trend in words: the fitted change over the captures' span, its
    interval, the scatter and whether the change is beyond it."""
    u = unit_of(trend.key)
    if trend.rate is None:
        return "no trend: " + ("no value" if trend.count == 0 else "one date")
    span = trend.span_days

    def over(rate):
        return format_change(trend.key, rate * span)

    text = f"{over(trend.rate)} {u.change_unit} over {span:.0f} days"
    if not trend.has_interval:
        return text + " (two captures: no scatter to judge it by)"
    pct = f"{trend.confidence * 100:g} %"
    scatter = format_change(trend.key, trend.scatter).lstrip("+")
    verdict = "a change beyond the scatter" if trend.distinguishable else "within the scatter"
    return (f"{text} ({pct}: {over(trend.low)} to {over(trend.high)}; scatter {scatter} {u.change_unit}; "
            f"{trend.count} captures): {verdict}")


def change_direction(key: str, change: float | None) -> int:
    """+1 up, -1 down, 0 unchanged at the shown precision or unknown."""
    if change is None:
        return 0
    shown = float(format_change(key, change))
    return (shown > 0) - (shown < 0)


# --------------------------------------------------------------------------- the report


@dataclass(frozen=True, eq=False)
class TimelineRow:
    """One capture of the timeline.

    values: {key: SI value or None} for every key of the report.
    changes: {key: value minus that of ``compared_with``, or None (first readable
        capture, or the figure missing in either)}.
    compared_with: id of the previous readable capture, or None.
    preview: path of the capture's preview.png when it has one.
    error: None, or the library's description of what is damaged (then ``values`` and
        ``changes`` are all None).
    """

    capture: str
    captured_at: datetime
    values: dict
    changes: dict
    compared_with: str | None = None
    preview: Path | None = None
    error: str | None = None

    def to_json(self) -> dict:
        """The row as :meth:`Library.timeline` writes one (``capture``, ``captured_at``,
        ``error``, each body measurement at the top level, ``bone_lengths_m`` a
        {joint: metres} dict), plus ``inseam_m`` and the girths, ``preview``,
        ``compared_with`` and ``changes`` (the same keys, bone changes nested likewise)."""
        return {"capture": self.capture, "captured_at": _iso(self.captured_at), "error": self.error,
                **_nest(self.values),
                "preview": None if self.preview is None else str(self.preview),
                "compared_with": self.compared_with, "changes": _nest(self.changes)}


def _nest(flat: dict) -> dict:
    """Flattened keys back to capture.json's shape: bone lengths in one dict."""
    out = {k: v for k, v in flat.items() if not k.startswith(BONE_PREFIX)}
    out["bone_lengths_m"] = {k[len(BONE_PREFIX):]: v for k, v in flat.items() if k.startswith(BONE_PREFIX)}
    return out


@dataclass(frozen=True, eq=False)
class TimelineReport:
    """A subject's captures in date order with their measurements and changes.

    keys: the measurement keys, :data:`BODY_KEYS` then ``bone_lengths_m.<joint>`` in
        skeleton order.
    subject_error: None, or what is wrong with subject.json (the captures still count).
    """

    subject_id: str
    display_name: str
    keys: tuple
    rows: tuple
    subject_error: str | None = None

    @property
    def readable(self) -> tuple:
        """The rows without an error."""
        return tuple(r for r in self.rows if r.error is None)

    @property
    def damaged(self) -> tuple:
        return tuple(r for r in self.rows if r.error is not None)

    @property
    def bone_keys(self) -> tuple:
        return tuple(k for k in self.keys if k.startswith(BONE_PREFIX))

    def series(self, key: str) -> tuple[list, list]:
        """(capture times, values) of the readable rows; a missing value is None."""
        rows = self.readable
        return [r.captured_at for r in rows], [r.values.get(key) for r in rows]

    def to_json(self) -> list[dict]:
        """JSON-ready list of the rows, oldest first (:meth:`TimelineRow.to_json`): the
        shape ``avatar library timeline --json`` has always printed, extended."""
        return [r.to_json() for r in self.rows]


def _iso(t: datetime) -> str:
    return t.isoformat().replace("+00:00", "Z")


def _number(x) -> float | None:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _flatten(measurements: dict) -> dict:
    out = {k: _number(measurements.get(k)) for k in BODY_KEYS}
    bones = measurements.get("bone_lengths_m")
    if isinstance(bones, dict):
        for name, length in bones.items():
            out[BONE_PREFIX + str(name)] = _number(length)
    return out


def timeline_report(library: Library, subject_id: str) -> TimelineReport:
    """The timeline of ``subject_id`` in ``library`` (UnknownSubject when absent): one row
    per capture, oldest first; changes against the previous readable capture."""
    subject = library.subject(subject_id)
    captures = library.captures(subject_id)
    flat = [None if c.error is not None else _flatten(c.measurements) for c in captures]
    keys = list(BODY_KEYS)
    for values in flat:
        for k in values or ():
            if k not in keys:
                keys.append(k)
    rows = []
    previous = None  # (capture id, values) of the last readable capture
    for c, values in zip(captures, flat):
        preview = c.path / PREVIEW_FILE
        preview = preview if preview.is_file() else None
        if values is None:
            rows.append(TimelineRow(c.id, c.captured_at, dict.fromkeys(keys), dict.fromkeys(keys),
                                    preview=preview, error=c.error))
            continue
        values = {k: values.get(k) for k in keys}
        changes = dict.fromkeys(keys)
        if previous is not None:
            for k in keys:
                a, b = previous[1][k], values[k]
                changes[k] = None if a is None or b is None else b - a
        rows.append(TimelineRow(c.id, c.captured_at, values, changes,
                                compared_with=previous[0] if previous else None, preview=preview))
        previous = (c.id, values)
    return TimelineReport(subject.id, subject.display_name, tuple(keys), tuple(rows),
                          subject_error=subject.error)


# --------------------------------------------------------------------------- text


def _when(t: datetime) -> str:
    return t.strftime("%Y-%m-%d %H:%M")


def _summary(report: TimelineReport) -> str:
    n, bad = len(report.rows), len(report.damaged)
    extra = f" ({bad} damaged)" if bad else ""
    return f"{report.display_name} ({report.subject_id}): {n} capture{'s' * (n != 1)}{extra}"


def format_table(report: TimelineReport) -> str:
    """The timeline as plain text: one line per capture with each body measurement and
    its change since the previous capture, then the bone lengths of the latest
    :data:`TABLE_CAPTURES` readable captures (one line per bone)."""
    lines = [f"timeline of {_summary(report)}"]
    if report.subject_error:
        lines.append(f"note: {report.subject_error}")
    if not report.rows:
        lines.append("no captures")
        return "\n".join(lines)
    lines.append("each measurement: its value, then its change since the previous capture")
    vw, cw = 7, 7  # value and change column widths
    pair = vw + 1 + cw

    def cells(key, value, change):
        return f"  {format_value(key, value):>{vw}} {format_change(key, change):>{cw}}"

    lines.append(f"{'capture':<16}" + "".join(f"  {label_of(k):^{pair}}" for k in BODY_KEYS))
    lines.append(f"{'(UTC)':<16}" + "".join(
        f"  {unit_of(k).unit:>{vw}} {unit_of(k).change_unit:>{cw}}" for k in BODY_KEYS))
    for r in report.rows:
        if r.error:
            lines.append(f"{_when(r.captured_at):<16}  DAMAGED: {r.error}")
            continue
        lines.append(f"{_when(r.captured_at):<16}" + "".join(
            cells(k, r.values[k], r.changes[k]) for k in BODY_KEYS))
    trends = report_trends(report)
    if any(trends[k].rate is not None for k in BODY_KEYS):
        lines.append("")
        lines.append("trends: a straight line through the readable captures, its change from the first "
                     "to the last, and that change's confidence interval from the scatter about the line")
        width = max(len(label_of(k)) for k in BODY_KEYS)
        for k in BODY_KEYS:
            lines.append(f"{label_of(k):<{width}}  {trend_text(trends[k])}")
        moving = [label_of(k) for k in report.bone_keys if trends[k].distinguishable]
        if moving:
            lines.append(f"{'bones':<{width}}  a change beyond the scatter (all bones tested together): "
                         f"{', '.join(moving)}")
    bones = report.bone_keys
    shown = report.readable[-TABLE_CAPTURES:]
    if bones and shown:
        lines.append("")
        more = len(report.readable) - len(shown)
        lines.append("bone lengths (joint to its parent)" +
                     (f", the latest {len(shown)} of {len(report.readable)} captures" if more else ""))
        width = max(len(label_of(k)) for k in bones)
        lines.append(f"{'bone':<{width}}" + "".join(f"  {_when(r.captured_at):>{pair}}" for r in shown))
        lines.append(f"{'':<{width}}" + "".join(f"  {'m':>{vw}} {'mm':>{cw}}" for _ in shown))
        for k in bones:
            lines.append(f"{label_of(k):<{width}}" + "".join(
                cells(k, r.values[k], r.changes[k]) for r in shown))
    return "\n".join(line.rstrip() for line in lines)


# --------------------------------------------------------------------------- plot


def _matplotlib():
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise TimelineError("the timeline plot needs matplotlib: pip install matplotlib") from None
    return Figure, FigureCanvasAgg


def plot_png(report: TimelineReport, dpi: int = 100) -> bytes:
    """The timeline plot as PNG bytes (see :func:`write_plot`)."""
    Figure, FigureCanvasAgg = _matplotlib()
    import matplotlib.dates as mdates

    fig = Figure(figsize=(13, 8.5), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2, sharex=True).ravel()
    fig.suptitle(f"Timeline of {_summary(report)}  (labels at the line ends: change since the first "
                 f"capture)", fontsize=12)
    readable = report.readable
    times = [r.captured_at for r in readable]
    for ax, (title, keys) in zip(axes, GROUPS):
        ax.set_title(title, fontsize=11)
        ax.grid(True, alpha=0.3)
        if keys:
            _plot_values(ax, readable, keys)
        else:
            _plot_bone_changes(ax, report)
        for j, r in enumerate(report.damaged):
            ax.axvline(r.captured_at, color="#c62828", linestyle=":", linewidth=1.5,
                       label="damaged capture" if j == 0 and ax is axes[0] else None)
        handles, labels = [], []
        for a in [ax, *getattr(ax, "_timeline_twins", [])]:
            h, lab = a.get_legend_handles_labels()
            handles, labels = handles + h, labels + lab
        if handles:
            many = len(handles) > 6
            ax.legend(handles, labels, fontsize=7 if many else 8, ncol=2 if many else 1, loc="best")
        if not times:
            ax.text(0.5, 0.5, "no readable capture", transform=ax.transAxes, ha="center", va="center")
    every = [r.captured_at for r in report.rows]
    if every:
        lo, hi = min(every), max(every)
        pad = max((hi - lo) * 0.08, timedelta(hours=12))
        axes[0].set_xlim(lo - pad, hi + pad)
    locator = mdates.AutoDateLocator(minticks=3, maxticks=8)
    for ax in axes[2:]:
        ax.xaxis.set_major_locator(locator)
        ax.xaxis.set_major_formatter(mdates.ConciseDateFormatter(locator))
        ax.set_xlabel("capture date (UTC)")
    out = io.BytesIO()
    fig.savefig(out, format="png", dpi=dpi)
    return out.getvalue()


def _plot_values(ax, rows, keys) -> None:
    """Values of ``keys`` against the capture dates, the last point of each line labelled
    with its change since the first capture. Surface area (m²) beside volume (L) gets a
    second y axis."""
    ax._timeline_twins = []
    missing = []
    for i, key in enumerate(keys):
        points = [(r.captured_at, r.values[key]) for r in rows]
        if all(v is None for _, v in points):
            missing.append(label_of(key))
            continue
        target = ax
        if key == "surface_area_m2":
            target = ax.twinx()
            ax._timeline_twins.append(target)
            target.set_ylabel("surface area (m²)")
        u = unit_of(key)
        ys = [math.nan if v is None else v * u.scale for _, v in points]
        color = f"C{i}"
        target.plot([t for t, _ in points], ys, marker="o", linewidth=1.5, markersize=5,
                    label=f"{label_of(key)} ({u.unit})", color=color)
        known = [(t, v) for t, v in points if v is not None]
        if len(known) >= 2:
            total = known[-1][1] - known[0][1]
            target.annotate(f"{format_change(key, total)} {u.change_unit}",
                            (known[-1][0], known[-1][1] * u.scale), textcoords="offset points",
                            xytext=(6, -12) if target is not ax else (6, 4), fontsize=8, color=color)
    ax.set_ylabel("volume (L)" if keys[0] == "volume_m3" else "metres")
    if missing and rows:
        ax.text(0.02, 0.02, f"not measured: {', '.join(missing)}", transform=ax.transAxes,
                fontsize=8, color="#57606a", ha="left", va="bottom")


def _plot_bone_changes(ax, report: TimelineReport) -> None:
    """Each bone's change since the first capture (mm): the :data:`PLOT_BONES` that
    changed most, left and right of a pair in one colour (right dashed)."""
    bones = report.bone_keys
    rows = report.readable
    if not bones or not rows:
        ax.set_title("Bone lengths", fontsize=11)
        return

    def deltas(key):
        vals = [r.values[key] for r in rows]
        first = next((v for v in vals if v is not None), None)
        return [math.nan if v is None or first is None else (v - first) * 1e3 for v in vals]

    series = {k: deltas(k) for k in bones}
    spread = {k: max((abs(d) for d in ds if not math.isnan(d)), default=0.0) for k, ds in series.items()}
    ranked = sorted(bones, key=lambda k: -spread[k])  # stable: skeleton order among equals
    shown = [k for k in bones if k in set(ranked[:PLOT_BONES])]
    colours: dict[str, str] = {}
    for k in shown:
        name = label_of(k)
        pair = name[5:] if name.startswith("right") else name[4:] if name.startswith("left") else name
        colours.setdefault(pair, f"C{len(colours) % 10}")
        latest = next((r.values[k] for r in reversed(rows) if r.values[k] is not None), None)
        ax.plot([r.captured_at for r in rows], series[k], marker="s" if name.startswith("right") else "o",
                markersize=4, linewidth=1.3, linestyle="--" if name.startswith("right") else "-",
                color=colours[pair], label=f"{name} ({format_value(k, latest)} m)")
    more = f" ({len(shown)} of {len(bones)}, most changed)" if len(shown) < len(bones) else ""
    ax.set_title(f"Bone lengths: change since the first capture{more}", fontsize=11)
    ax.set_ylabel("change (mm)")
    ax.axhline(0.0, color="#888888", linewidth=0.8)


def write_plot(report: TimelineReport, path) -> Path:
    """Write the timeline plot to ``path`` (PNG): one panel per group of measurements
    against the capture dates, a marker at each capture, damaged captures as red dotted
    lines. Returns the path."""
    path = Path(path)
    data = plot_png(report)
    write_bytes(path, data)
    return path


# --------------------------------------------------------------------------- html

_CSS = """
body { font-family: system-ui, -apple-system, 'Segoe UI', sans-serif; margin: 24px; color: #1f2328; }
h1 { font-size: 22px; margin-bottom: 4px; } h2 { font-size: 17px; margin-top: 28px; }
.note { color: #57606a; }
.previews { display: flex; gap: 12px; overflow-x: auto; padding-bottom: 8px; }
.previews figure { margin: 0; text-align: center; flex: 0 0 auto; }
.previews img { height: 320px; border: 1px solid #d0d7de; border-radius: 4px; background: #f6f8fa; }
.previews .missing { height: 320px; width: 200px; display: flex; align-items: center; justify-content: center;
  border: 1px dashed #d0d7de; border-radius: 4px; color: #57606a; font-size: 13px; padding: 8px; }
.previews figcaption { font-size: 13px; margin-top: 4px; }
img.plot { max-width: 100%; border: 1px solid #d0d7de; }
.table { overflow-x: auto; }
table { border-collapse: collapse; font-size: 13px; }
th, td { border: 1px solid #d0d7de; padding: 4px 8px; text-align: right; white-space: nowrap; }
th { background: #f6f8fa; } td.name, th.name { text-align: left; }
tr.group td { background: #eef1f4; text-align: left; font-weight: 600; }
.change { display: block; font-size: 11px; color: #57606a; }
.up { color: #0a6e31; } .down { color: #b42318; }
.damaged { color: #b42318; }
"""


def _data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def html_page(report: TimelineReport, plot: bool = True, changes=None) -> str:
    """The timeline as one self-contained HTML page (see :func:`write_html`)."""
    e = html.escape
    parts = ["<!doctype html>", '<html lang="en"><head><meta charset="utf-8">',
             f"<title>Timeline of {e(report.display_name)}</title>", f"<style>{_CSS}</style></head><body>",
             f"<h1>Timeline of {e(report.display_name)} <small>({e(report.subject_id)})</small></h1>",
             f'<p class="note">{e(_summary(report))}. Changes are since the previous readable '
             f"capture: lengths in mm, volume in litres, area in m².</p>"]
    if report.subject_error:
        parts.append(f'<p class="damaged">{e(report.subject_error)}</p>')
    # -- previews side by side
    parts.append('<h2>Previews</h2><div class="previews">')
    for r in report.rows:
        caption = e(_when(r.captured_at)) + (' <span class="damaged">(damaged)</span>' if r.error else "")
        if r.preview is not None:
            try:
                png = r.preview.read_bytes()
            except OSError as exc:
                png, why = None, f"preview unreadable: {exc.strerror or exc}"
        else:
            png, why = None, "no preview"
        if png is not None:
            body = f'<img src="{_data_uri(png)}" alt="preview of capture {e(r.capture)}">'
        else:
            body = f'<div class="missing">{e(why)}</div>'
        parts.append(f'<figure title="{e(r.capture)}">{body}<figcaption>{caption}</figcaption></figure>')
    parts.append("</div>")
    # -- where the body changed
    if changes:
        parts.append('<h2>Where the body changed</h2><p class="note">Each capture against the one before, '
                     'from the front and the back: red where it grew, blue where it shrank '
                     '(<code>avatar library compare</code>).</p><div class="previews">')
        when = {r.capture: _when(r.captured_at) for r in report.rows}
        for (before, after), png in changes.items():
            caption = f"{e(when.get(after, after))} against {e(when.get(before, before))}"
            parts.append(f'<figure title="{e(after)} against {e(before)}"><img class="plot" '
                         f'src="{_data_uri(png)}" alt="change from {e(before)} to {e(after)}">'
                         f"<figcaption>{caption}</figcaption></figure>")
        parts.append("</div>")
    # -- plot
    if plot and report.rows:
        parts.append(f'<h2>Plot</h2><img class="plot" src="{_data_uri(plot_png(report))}" '
                     f'alt="timeline plot">')
    # -- table: one row per measurement, one column per capture
    parts.append('<h2>Measurements</h2><div class="table"><table><thead><tr>'
                 '<th class="name">measurement</th>')
    for r in report.rows:
        cls = ' class="damaged"' if r.error else ""
        parts.append(f'<th{cls} title="{e(r.error or r.capture)}">{e(_when(r.captured_at))}'
                     f'{"<br>damaged" if r.error else ""}</th>')
    parts.append("</tr></thead><tbody>")
    first_bone = report.bone_keys[0] if report.bone_keys else None
    for i, key in enumerate(report.keys):
        if i == 0 or key == first_bone:
            title = "Body" if i == 0 else "Bone lengths"
            parts.append(f'<tr class="group"><td colspan="{len(report.rows) + 1}">{title}</td></tr>')
        u = unit_of(key)
        parts.append(f'<tr><td class="name">{e(label_of(key))} ({u.unit})</td>')
        for r in report.rows:
            if r.error:
                parts.append('<td class="damaged">&ndash;</td>')
                continue
            d = change_direction(key, r.changes[key])
            cls = {1: "change up", -1: "change down"}.get(d, "change")
            arrow = {1: "&#9650; ", -1: "&#9660; "}.get(d, "")
            change = ""
            if r.changes[key] is not None:
                change = (f'<span class="{cls}">{arrow}{e(format_change(key, r.changes[key]))} '
                          f"{e(u.change_unit)}</span>")
            parts.append(f"<td>{e(format_value(key, r.values[key]))}{change}</td>")
        parts.append("</tr>")
    parts.append("</tbody></table></div>")
    trends = report_trends(report)
    if any(t.rate is not None for t in trends.values()):
        pct = f"{next(iter(trends.values())).confidence * 100:g} %"
        parts.append(f'<h2>Trends</h2><p class="note">A straight line through the readable captures '
                     f"(least squares): its change from the first capture to the last, and that change's "
                     f"{pct} confidence interval from the scatter about the line (from three captures). "
                     f"Bone lengths are tested together and listed only when one changed beyond "
                     f"the scatter.</p>")
        parts.append('<div class="table"><table><thead><tr><th class="name">measurement</th>'
                     "<th>change</th><th>interval</th><th>scatter</th><th>captures</th><th>days</th>"
                     "<th>verdict</th></tr></thead><tbody>")
        for key in report.keys:
            t = trends[key]
            if t.rate is None or (key.startswith(BONE_PREFIX) and not t.distinguishable):
                continue
            u = unit_of(key)

            def over(rate, key=key, span=t.span_days):
                return e(format_change(key, rate * span))

            interval = f"{over(t.low)} to {over(t.high)}" if t.has_interval else "&ndash;"
            scatter = e(format_change(key, t.scatter).lstrip("+")) if t.scatter is not None else "&ndash;"
            verdict = {True: '<span class="change up">beyond the scatter</span>', False: "within the scatter",
                       None: "two captures: no scatter"}[t.distinguishable]
            parts.append(f'<tr><td class="name">{e(label_of(key))} ({e(u.change_unit)})</td>'
                         f"<td>{over(t.rate)}</td><td>{interval}</td><td>{scatter}</td><td>{t.count}</td>"
                         f"<td>{t.span_days:.0f}</td><td>{verdict}</td></tr>")
        parts.append("</tbody></table></div>")
    if report.damaged:
        parts.append("<h2>Damaged captures</h2><ul>")
        for r in report.damaged:
            parts.append(f'<li><b>{e(r.capture)}</b>: <span class="damaged">{e(r.error)}</span></li>')
        parts.append("</ul>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def write_html(report: TimelineReport, path, plot: bool = True, changes=None) -> Path:
    """Write one self-contained HTML page to ``path``: the preview images side by side
    per capture date, the plot, and a table of the values with their changes since the
    previous capture (up / down coloured); images are embedded as base64 data URIs, so
    the page can be mailed or moved on its own. ``changes``: {(earlier capture id, later
    capture id): PNG bytes} pictures of where the body changed, shown in order. Returns
    the path."""
    path = Path(path)
    write_bytes(path, html_page(report, plot=plot, changes=changes).encode("utf-8"))
    return path


# --------------------------------------------------------------------------- csv


def csv_text(report: TimelineReport) -> str:
    """The timeline as CSV (RFC 4180, comma-separated, a header row): ``subject``,
    ``capture``, ``captured_at`` (ISO UTC), ``error``, every key of the report in SI
    units (metres, m², m³; bone lengths as ``bone_lengths_m.<joint>``), then
    ``change.<key>`` for each. A missing figure, a damaged capture's values and the
    first capture's changes are empty cells; numbers are written in full (``repr``)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\r\n")
    writer.writerow(["subject", "capture", "captured_at", "error", *report.keys,
                     *(f"change.{k}" for k in report.keys)])

    def cell(x) -> str:
        return "" if x is None else repr(float(x))

    for r in report.rows:
        writer.writerow([report.subject_id, r.capture, _iso(r.captured_at), r.error or "",
                         *(cell(r.values.get(k)) for k in report.keys),
                         *(cell(r.changes.get(k)) for k in report.keys)])
    return out.getvalue()


def write_csv(report: TimelineReport, path) -> Path:
    """Write :func:`csv_text` to ``path`` (UTF-8, atomically). Returns the path."""
    path = Path(path)
    write_bytes(path, csv_text(report).encode("utf-8"))
    return path
