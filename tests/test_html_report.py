"""``amadeo report --html``: one printable file holding every figure of ``report
--json`` (shown, and exact in ``data-value``), the alarms, and per finger a plot of
position against target and force against desired assistance."""

from __future__ import annotations

import html
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.test_cli import amadeo
from tests.test_replay import record


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # test_replay's seeded session: a protective stop at 4.5 s, so there are alarms.
    return record(tmp_path_factory.mktemp("html") / "stopped.mcap")


def leaves(value: object, path: str = "") -> list[tuple[str, object]]:
    """Every number, string and flag in a JSON value, with where it is."""
    if isinstance(value, dict):
        return [x for k, v in value.items() for x in leaves(v, f"{path}.{k}")]
    if isinstance(value, list):
        return [x for i, v in enumerate(value) for x in leaves(v, f"{path}[{i}]")]
    return [(path, value)]


def test_the_page_holds_every_figure_of_the_json_report(recording: Path, tmp_path: Path) -> None:
    page = tmp_path / "r.html"
    res = amadeo("report", "--html", str(page), str(recording))
    assert res.returncode == 0, res.stderr
    assert f"wrote {page}" in res.stderr
    want = json.loads(amadeo("report", "--json", str(recording)).stdout)
    text = page.read_text(encoding="utf-8")
    # The embedded JSON is the JSON report, whole.
    embedded = re.search(r"<script type='application/json' id='report'>(.*?)</script>", text)
    assert embedded and json.loads(embedded[1].replace("<\\/", "</")) == want
    # Every number is on the page, exactly, in a data-value; every string, shown.
    values = {html.unescape(v) for v in re.findall(r'data-value="([^"]*)"', text)}
    visible = html.unescape(
        re.sub(r"<script.*?</script>|<svg.*?</svg>|<[^>]+>", " ", text, flags=re.S)
    )
    for where, value in leaves(want):
        if where.endswith(("report_format", "complete")):
            continue  # the page says "complete"/"torn" and shows the recording's format
        if isinstance(value, bool) or value is None:
            continue
        if isinstance(value, int | float):
            assert json.dumps(value) in values, (where, value)
        else:
            assert str(value) in visible, (where, value)
    assert ("complete" if want[0]["complete"] else "torn") in visible


def test_the_page_plots_position_and_force_per_finger(recording: Path, tmp_path: Path) -> None:
    page = tmp_path / "r.html"
    assert amadeo("report", "--html", str(page), str(recording)).returncode == 0
    text = page.read_text(encoding="utf-8")
    svgs = re.findall(r"<svg.*?</svg>", text, flags=re.S)
    assert len(svgs) == 5
    ids = [i for svg in svgs for i in re.findall(r'\bid="([^"]+)"', svg)]
    assert len(ids) == len(set(ids))  # one page: no id twice
    # Two recordings on one page: still no id twice.
    both = tmp_path / "both.html"
    assert amadeo("report", "--html", str(both), str(recording), str(recording)).returncode == 0
    ids = re.findall(r'\bid="([^"]+)"', both.read_text(encoding="utf-8"))
    assert len(ids) == len(set(ids))
    for svg in svgs:
        # The axes' labels and the legend's, as text.
        texts = {html.unescape(t).strip() for t in re.findall(r"<text[^>]*>([^<]*)</text>", svg)}
        labels = {"position (mm)", "force (N)", "time (s)", "target", "position"}
        assert labels | {"desired assistance", "finger force"} <= texts, texts
        # Four data lines, clipped to their axes, of many points each (matplotlib
        # drops the points a smooth line does not need); ticks and grid lines have two.
        lines = re.findall(r'<path d="M ([^"]+)"[^>]*clip-path=', svg)
        assert sum(len(re.findall(r"\sL\s", line)) >= 20 for line in lines) >= 4
    # It stands alone: nothing fetched, no script run.
    assert not re.search(r'(src|href)="(https?:)?//', text) and "<script src" not in text


def test_the_same_recording_gives_the_same_page_but_its_date(
    recording: Path, tmp_path: Path
) -> None:
    pages = []
    for name in ("a.html", "b.html"):
        assert amadeo("report", "--html", str(tmp_path / name), str(recording)).returncode == 0
        text = (tmp_path / name).read_text(encoding="utf-8")
        pages.append(re.sub(r"made \S+ \S+ UTC", "made", text))
    assert pages[0] == pages[1]


def test_without_matplotlib_the_page_is_refused_with_one_line(tmp_path: Path) -> None:
    code = (
        "import sys; sys.modules['matplotlib'] = None; "
        "from amadeo_console.tui.cli import main; "
        f"sys.argv = ['amadeo', 'report', '--html', {str(tmp_path / 'r.html')!r}, 'x.mcap']; main()"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        "error: report --html needs matplotlib (pip install 'amadeo-console[report]')"
    ]
    assert not (tmp_path / "r.html").exists()


def test_an_unwritable_page_is_one_line(recording: Path, tmp_path: Path) -> None:
    res = amadeo("report", "--html", str(tmp_path / "no" / "r.html"), str(recording))
    assert res.returncode == 2
    [line] = res.stderr.strip().splitlines()
    assert line.startswith("error: cannot write") and "No such file" in line
