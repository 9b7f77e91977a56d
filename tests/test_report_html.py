"""`orchestrate report --format html`: one self-contained page, numbers linked to their nodes, checked in a
real browser (headless Chromium through Playwright: no console errors, every table and figure there, sorting
by a header reorders the rows)."""
from __future__ import annotations

import base64
import os
import re
import shutil
from html.parser import HTMLParser

import pytest

from conftest import require
from orchestrator.cli import main
from orchestrator.report.curves import Curve
from orchestrator.report.load import load_report_data
from orchestrator.report.render import write_report
from orchestrator.store import Store
from test_report_cli import VALUES, build_store

TABLES = ["datasets", "single", "mix", "methods", "learning_curves", "budget"]


class Page(HTMLParser):
    """Tables (id -> header texts and row cells with their attributes), every id, href, src and script."""

    def __init__(self):
        super().__init__()
        self.ids, self.hrefs, self.srcs, self.tables = set(), [], [], {}
        self._table = self._row = self._cell = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if "id" in a:
            self.ids.add(a["id"])
        if "href" in a:
            self.hrefs.append(a["href"])
        if "src" in a:
            self.srcs.append(a["src"])
        if tag == "table":
            self._table = self.tables[a["data-key"]] = {"head": [], "rows": []}
        elif tag == "tr" and self._table is not None:
            self._row = []
        elif tag in ("td", "th") and self._row is not None:
            self._cell = {"attrs": a, "text": "", "href": None}
        elif tag == "a" and self._cell is not None:
            self._cell["href"] = a.get("href")

    def handle_data(self, data):
        if self._cell is not None:
            self._cell["text"] += data

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self._row.append(self._cell)
            self._cell = None
        elif tag == "tr" and self._row is not None:
            in_head = all(c["attrs"].get("scope") == "col" for c in self._row) and self._row
            (self._table["head"] if in_head else self._table["rows"]).append(self._row)
            self._row = None
        elif tag == "table":
            self._table = None


def report_data(tmp_path):
    """The test store's experiment (baseline, three single runs, two mixes; per-image metrics) with learning
    curves and a halving ranking's budget added, so that every table of the page has content."""
    url = f"sqlite:///{tmp_path / 'experiments.db'}"
    build_store(url).close()
    store = Store(url)
    try:
        data = load_report_data(store, "demo", per_image=True, predictions=False)
    finally:
        store.close()
    data.curves = [Curve("FoundationStereo", "single", 30,
                         [(10, {"kitti12": 5.0, "kitti15": 4.0, "middlebury": 9.0, "eth3d": 6.0}),
                          (30, {"kitti12": 3.0, "kitti15": 3.5, "middlebury": 6.0, "eth3d": 3.5})],
                         nodes={10: "demo-tiny-FoundationStereo@10", 30: "demo-tiny-FoundationStereo"}),
                   Curve("TartanAir", "single", 30,
                         [(10, {"kitti12": 6.0, "kitti15": 6.0, "middlebury": 9.5, "eth3d": 7.0})],
                         nodes={10: "demo-tiny-TartanAir@10"})]
    data.budget = {"entries": [{"dataset": d, "fraction_reached": f} for d, f in
                               (("FoundationStereo", 1.0), ("TartanAir", 1.0), ("StereoCarla", 1 / 3))],
                   "failures": [], "finetunes": {}, "iters": 30, "batch": 2}
    return data


@pytest.fixture
def page(tmp_path):
    out = tmp_path / "html"
    files = write_report(report_data(tmp_path), out, "html", ci=True, n_boot=200)
    return files.index


def parse(path) -> Page:
    p = Page()
    p.feed(path.read_text(encoding="utf-8"))
    return p


def test_one_self_contained_file(page):
    assert page.name == "report.html" and sorted(p.name for p in page.parent.iterdir()) == ["report.html"]
    p = parse(page)
    assert list(p.tables) == TABLES
    assert p.srcs and all(s.startswith("data:image/png;base64,") for s in p.srcs)   # figures inline
    for s in p.srcs:
        assert base64.b64decode(s.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    assert all(h.startswith("#") for h in p.hrefs)                                  # nothing outside the page
    assert {h[1:] for h in p.hrefs} <= p.ids                                        # and every link lands
    text = page.read_text()
    assert "http://" not in text and "https://" not in text and "<link" not in text


def test_numbers_name_the_node_that_produced_them(page):
    p = parse(page)
    single = p.tables["single"]
    assert [c["text"] for c in single["head"][0]] == ["Training data", "K12", "K15", "Midd", "E3D", "Mean", "Rank",
                                                      "P(rank)"]
    fsd = next(r for r in single["rows"] if r[0]["text"] == "SF→FoundationStereo")
    k12 = fsd[1]
    assert k12["text"] == "3.00"
    assert k12["href"] == "#node-demo-tiny-FoundationStereo"
    title = k12["attrs"]["title"]
    for part in ("run FoundationStereo", "node demo-tiny-FoundationStereo", "benchmark K12",
                 "protocol stereo-anything"):
        assert part in title
    assert "mean over K12, K15, Midd, E3D" in fsd[5]["attrs"]["title"]
    assert 0 <= float(fsd[7]["text"]) <= 1                                          # a rank probability
    curve = p.tables["learning_curves"]["rows"]
    assert curve[0][3]["href"] == "#node-demo-tiny-FoundationStereo-10"              # a segment's own node
    assert "at iteration 10" in curve[0][3]["attrs"]["title"]
    text = page.read_text()
    entry = re.search(r'<dl class="node" id="node-demo-tiny-FoundationStereo">(.*?)</dl>', text).group(1)
    assert "demo-tiny-FoundationStereo" in entry and "stereo-anything" in entry and "single" in entry


def test_empty_store_gives_the_same_message_as_the_other_formats(tmp_path, capsys):
    empty = f"sqlite:///{tmp_path / 'empty.db'}"
    Store(empty).close()
    no_rows = f"sqlite:///{tmp_path / 'norows.db'}"
    store = Store(no_rows)
    store.upsert_experiment("demo", "stereo-anything", ["kitti15"], {})
    store.close()
    for url in (empty, no_rows):
        errors = {}
        for fmt in ("markdown", "html"):
            code = main(["--store", url, "report", "--format", fmt, "--out", str(tmp_path / fmt)])
            errors[fmt] = capsys.readouterr().err
            assert code == 2 and not (tmp_path / fmt).exists()
        assert errors["html"] == errors["markdown"] and errors["html"].strip()


def test_cli_writes_the_page(tmp_path, capsys):
    url = f"sqlite:///{tmp_path / 'experiments.db'}"
    build_store(url).close()
    out = tmp_path / "r"
    assert main(["--store", url, "report", "--format", "html", "--out", str(out), "--boot", "100"]) == 0
    p = parse(out / "report.html")
    assert {"single", "mix", "methods"} <= set(p.tables)
    assert p.tables["single"]["head"][0][-1]["text"] == "P(rank)"                   # bootstrap on by default
    assert "report.html" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------------------
# In a real browser
# --------------------------------------------------------------------------------------------------------

def chromium() -> str:
    """The system Chromium (Debian's `chromium` package; .ci/run installs it), or skip/fail with the reason."""
    reason = os.environ.get("STEREO_CHROMIUM_UNAVAILABLE")
    path = os.environ.get("STEREO_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        path = None
        reason = reason or "the playwright package (pip install -e '.[test]')"
    if path is None and reason and os.environ.get("STEREO_CHROMIUM_UNAVAILABLE"):
        pytest.skip(f"no Chromium: {reason}")
    require(path is not None, reason or "a Chromium browser (apt-get install chromium)")
    return path


def test_page_in_headless_chromium(page):
    from playwright.sync_api import sync_playwright

    executable = chromium()
    messages, errors = [], []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=executable, headless=True, args=["--no-sandbox"])
        try:
            tab = browser.new_page()
            tab.on("console", lambda m: messages.append((m.type, m.text)))
            tab.on("pageerror", lambda e: errors.append(str(e)))
            tab.on("request", lambda r: errors.append(f"request {r.url}") if not r.url.startswith(("file:", "data:"))
                   else None)
            tab.goto(page.as_uri())
            tab.wait_for_load_state("load")
            keys = tab.eval_on_selector_all("table.sortable", "ts => ts.map(t => t.dataset.key)")
            assert keys == TABLES
            images = tab.eval_on_selector_all("figure img", "is => is.map(i => [i.complete, i.naturalWidth])")
            assert len(images) == 2 and all(done and width > 100 for done, width in images)  # MIX_k, curves

            def column(name):
                return tab.eval_on_selector_all(
                    "#table-single tbody tr", "rs => rs.map(r => r.cells[0].textContent.replace('*', ''))")

            assert column("first") == ["SF", "SF→FoundationStereo", "SF→TartanAir", "SF→StereoCarla"]
            tab.click("#table-single thead th:nth-child(6)")          # Mean, ascending
            means = {"SF": 14.0, "FoundationStereo": 4.0, "StereoCarla": 6.0, "TartanAir": 5.0}
            assert sum(VALUES["SF"]) / 4 == means["SF"]
            ascending = sorted(means, key=means.get)
            names = [n.split("→")[-1] for n in column("mean")]
            assert names == ascending
            assert tab.get_attribute("#table-single thead th:nth-child(6)", "aria-sort") == "ascending"
            tab.click("#table-single thead th:nth-child(6)")          # again: descending
            assert [n.split("→")[-1] for n in column("mean")] == ascending[::-1]
            tab.click("#table-single thead th:nth-child(1)")          # by name (text)
            assert column("name") == sorted(column("name"), key=str.lower)
            link = tab.locator("#table-single tbody tr", has_text="FoundationStereo").locator("a").first
            link.click()
            assert tab.evaluate("location.hash") == "#node-demo-tiny-FoundationStereo"
            assert tab.is_visible("#node-demo-tiny-FoundationStereo")
        finally:
            browser.close()
    assert not errors, errors
    assert not [m for m in messages if m[0] in ("error", "warning")], messages
