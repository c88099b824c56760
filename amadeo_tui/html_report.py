"""``amadeo report --html``: a session's report as one printable HTML file, for the
patient's record. Per recording: the session, the clinical table (``core.report``), the
alarms, and per finger its position against the target and its force against the
desired assistance, plotted by matplotlib (the ``report`` extra) as inline SVG. The
file stands alone (no script, no network) and prints on A4.

Every figure of ``report --json`` is in it: shown rounded, and exact in the cell's
``data-value``; the whole JSON is also embedded (``<script type="application/json"
id="report">``), so a program reads the file as a person reads the page."""

from __future__ import annotations

import html
import io
import json
import re
from pathlib import Path

from amadeo_console.core.report import FingerReport, Series, SessionReport

MAX_POINTS = 2000
"""At most this many points a line (a plot is a few hundred pixels wide)."""

COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("active_rom_mm", "active ROM (mm)", "{:.1f}"),
    ("peak_grasp_force_n", "peak grasp force (N)", "{:.2f}"),
    ("peak_extension_force_n", "peak extension force (N)", "{:.2f}"),
    ("mean_assist_n", "mean assistance (N)", "{:.2f}"),
    ("participation", "active participation", "{:.1%}"),
    ("repetitions", "repetitions", "{:d}"),
    ("repetition_frequency_hz", "repetition rate (Hz)", "{:.3f}"),
    ("tracking_rms_mm", "tracking error RMS (mm)", "{:.2f}"),
)
"""The clinical table's columns: the ``FingerReport`` field, its heading, its format."""

STYLE = """
body { font-family: "DejaVu Sans", Arial, sans-serif; color: #1a1a1a; margin: 2em;
       max-width: 60em; }
h1 { font-size: 1.4em; margin-bottom: 0.2em; }
h2 { font-size: 1.15em; margin-top: 1.6em; border-bottom: 1px solid #888; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.92em; }
th, td { border: 1px solid #999; padding: 0.25em 0.55em; }
th { background: #e8e8e8; text-align: left; }
td.n { text-align: right; font-variant-numeric: tabular-nums; }
dl { display: grid; grid-template-columns: max-content auto; gap: 0.15em 1.2em; }
dt { font-weight: bold; }
.alarms li { color: #8b0000; }
figure { margin: 0.8em 0; break-inside: avoid; }
figcaption { font-size: 0.9em; color: #333; }
.note { font-size: 0.85em; color: #444; }
@media print { body { margin: 0; } h2 { break-before: page; } h2.first { break-before: avoid; } }
@page { size: A4; margin: 15mm; }
"""


class ReportUnavailable(RuntimeError):
    """matplotlib, the ``report`` extra, is not installed."""


def pyplot():  # noqa: ANN202 - matplotlib's module
    try:
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib import pyplot
    except ImportError:
        raise ReportUnavailable(
            "report --html needs matplotlib (pip install 'amadeo-console[report]')"
        ) from None
    return pyplot


def _thin(n: int) -> slice:
    return slice(None, None, max(1, -(-n // MAX_POINTS)))


def finger_figure(s: Series, finger: int, name: str, prefix: str) -> str:
    """The finger's two plots, position (mm) over force (N) on one time axis, as SVG:
    its text as text, its ids its own (``prefix``: many figures share one page) and
    the same for the same recording (no random salt, no date)."""
    plt = pyplot()
    from matplotlib import rc_context

    with rc_context({"svg.hashsalt": f"amadeo-{prefix}", "svg.fonttype": "none"}):
        svg = _finger_svg(plt, s, finger, name)
    svg = re.sub(r'\bid="([^"]+)"', lambda m: f'id="{prefix}{m[1]}"', svg)
    svg = re.sub(r"url\(#([^)]+)\)", lambda m: f"url(#{prefix}{m[1]})", svg)
    return re.sub(r'href="#([^"]+)"', lambda m: f'href="#{prefix}{m[1]}"', svg)


def _finger_svg(plt, s: Series, finger: int, name: str) -> str:  # noqa: ANN001 - pyplot
    k = _thin(len(s.t))
    t = s.t[k]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7.2, 3.6), sharex=True, dpi=100)
    try:
        top.plot(t, s.target[k, finger], color="#b8860b", lw=1.0, ls="--", label="target")
        top.plot(t, s.position[k, finger], color="#0b61a4", lw=1.2, label="position")
        top.set_ylabel("position (mm)")
        top.set_ylim(-5, 105)
        top.legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), fontsize=8, ncols=2, frameon=False)
        bottom.plot(
            t, s.desired_assist[k, finger], color="#b03060", lw=1.0, ls="--",
            label="desired assistance",
        )  # fmt: skip
        bottom.plot(t, s.force[k, finger], color="#2e7d32", lw=1.2, label="finger force")
        bottom.axhline(0.0, color="#777", lw=0.6)
        bottom.set_ylabel("force (N)")
        bottom.set_xlabel("time (s)")
        bottom.legend(
            loc="lower right", bbox_to_anchor=(1.0, 1.0), fontsize=8, ncols=2, frameon=False
        )
        for ax in (top, bottom):
            ax.grid(True, color="#ddd", lw=0.5)
        fig.suptitle(name, x=0.01, ha="left", fontsize=10, fontweight="bold")
        fig.tight_layout()
        buf = io.StringIO()
        fig.savefig(buf, format="svg", metadata={"Date": None})  # the same file each time
    finally:
        plt.close(fig)
    svg = buf.getvalue()
    return svg[svg.index("<svg") :]  # inline: without the XML prolog and doctype


def _exact(value: object, shown: str, tag: str = "span", cls: str = "") -> str:
    """``shown`` in ``tag``, with ``value`` exact (as JSON) in its ``data-value``."""
    attr = f' class="{cls}"' if cls else ""
    return f'<{tag}{attr} data-value="{html.escape(json.dumps(value))}">{shown}</{tag}>'


def _cell(value: object, fmt: str) -> str:
    return _exact(value, fmt.format(value), "td", "n")


def _finger_rows(fingers: list[FingerReport]) -> str:
    rows = []
    for f in fingers:
        cells = "".join(_cell(getattr(f, key), fmt) for key, _, fmt in COLUMNS)
        rows.append(f"<tr><th>{html.escape(f.name)}</th>{cells}</tr>")
    return "\n".join(rows)


def session_section(rep: SessionReport, s: Series, index: int) -> str:
    """One recording: what it is, its clinical table, its alarms, its plots."""
    e = html.escape
    state = "complete" if rep.complete else "torn: read to its last whole chunk"
    facts = {
        "file": rep.file,
        "patient": rep.patient,
        "controller": rep.controller,
        "duration": _exact(rep.duration_s, f"{rep.duration_s:g} s"),
        "periods": _exact(rep.steps, str(rep.steps)),
        "recording": f"{state}, format {_exact(rep.recording_format, str(rep.recording_format))}",
    }
    raw = {"duration", "periods", "recording"}
    facts_html = "".join(
        f"<dt>{k}</dt><dd>{v if k in raw else e(str(v))}</dd>" for k, v in facts.items()
    )
    heads = "".join(f"<th>{e(head)}</th>" for _, head, _ in COLUMNS)
    alarms = (
        "<ul class='alarms'>" + "".join(f"<li>{e(a)}</li>" for a in rep.alarms) + "</ul>"
        if rep.alarms
        else "<p>No alarms.</p>"
    )
    caption = (
        ": position against the exercise's target (mm), and the finger's force against "
        "the desired assistance (N; grasp positive)."
    )
    figures = "".join(
        f"<figure>{finger_figure(s, i, f.name, prefix=f's{index}f{i}-')}"
        f"<figcaption>{e(f.name)}{caption}</figcaption></figure>"
        for i, f in enumerate(rep.fingers)
    )
    cls = "first" if index == 0 else ""
    return (
        f"<h2 class='{cls}'>{e(Path(rep.file).name)}</h2><dl>{facts_html}</dl>"
        f"<table><tr><th>finger</th>{heads}</tr>{_finger_rows(rep.fingers)}</table>"
        "<p class='note'>Active ROM: the range the finger moved under its own force; "
        "assistance: mean |robot force|; participation: the patient's share of the "
        "work; repetitions: grasp/release cycles, at their peak rate; tracking error: "
        "RMS of position minus target.</p>"
        f"<h3>Alarms ({len(rep.alarms)})</h3>{alarms}<h3>Per finger</h3>{figures}"
    )


def render(sessions: list[tuple[SessionReport, Series]], generated: str) -> str:
    """The whole page. ``generated``: when and by what, for the page's foot."""
    pyplot()  # a missing matplotlib is one clear error, before any work
    body = "".join(session_section(rep, s, k) for k, (rep, s) in enumerate(sessions))
    data = json.dumps([rep.to_json() for rep, _ in sessions]).replace("</", "<\\/")
    title = ", ".join(html.escape(rep.patient) for rep, _ in sessions) or "no session"
    return (
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        f"<title>Amadeo session report: {title}</title><style>{STYLE}</style></head><body>"
        f"<h1>Amadeo session report</h1><p class='note'>{html.escape(generated)}</p>"
        f"{body}<script type='application/json' id='report'>{data}</script></body></html>"
    )
