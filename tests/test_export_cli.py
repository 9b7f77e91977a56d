"""`orchestrate export` round trips: the CSV, Parquet and JSON read back with pandas equal the store's values,
every metric of every evaluation and every per-image metric, at full precision."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pandas as pd
import pytest

from orchestrator.cli import main
from orchestrator.store import Store

sys.path.insert(0, str(Path(__file__).parent))
from test_report_cli import B, METRIC, build_store  # noqa: E402


@pytest.fixture
def store_url(tmp_path):
    url = f"sqlite:///{tmp_path / 'experiments.db'}"
    build_store(url, images=5).close()
    return url


def _stored(url: str) -> dict:
    """{(row label, benchmark): (headline, value, n_images, {image: metrics})} straight from the store."""
    store = Store(url, create=False)
    try:
        labels = {link.node_key: link.label for link in store.links(store.experiment("demo").id)}
        return {(labels[e.model_key], e.benchmark): (e.metric, e.value, e.n_images,
                                                     {im.image: im.metrics for im in store.image_metrics(e.id)})
                for e in store.evaluations()}
    finally:
        store.close()


def test_csv_and_parquet_read_back_equal_the_store(store_url, tmp_path, capsys):
    stored = _stored(store_url)
    assert len(stored) == 6 * 4
    for fmt in ("csv", "parquet"):
        out = tmp_path / f"results.{fmt}"
        assert main(["--store", store_url, "export", "--format", fmt, "--out", str(out)]) == 0
        frame = pd.read_csv(out) if fmt == "csv" else pd.read_parquet(out)
        assert len(frame) == 6 * 4
        for line in frame.itertuples():
            headline, value, n_images, _ = stored[(line.name, line.benchmark)]
            assert line.headline == headline == METRIC[line.benchmark] and line.protocol == "stereo-anything"
            assert line.value == value and getattr(line, headline) == value     # exact: no rounding on the way
            assert line.n_images == n_images == 5
        wide = frame.pivot_table(index="name", columns="benchmark", values="value")
        assert wide.loc["SF", "kitti12"] == 10.0 and wide.loc["MIX 2", "eth3d"] == 3.1


def test_per_image_export_holds_every_image_metric(store_url, tmp_path):
    stored = _stored(store_url)
    out = tmp_path / "images.csv"
    assert main(["--store", store_url, "export", "--per-image", "--out", str(out)]) == 0
    frame = pd.read_csv(out)
    assert len(frame) == 6 * 4 * 5
    for line in frame.itertuples():
        headline, _, _, images = stored[(line.name, line.benchmark)]
        assert line.valid_pixels == 100
        assert getattr(line, headline) == images[line.image][headline]
    # the mean of the per-image values is the stored headline (the store's value was made that way)
    means = frame.groupby(["name", "benchmark"]).apply(lambda g: g[METRIC[g.name[1]]].mean(), include_groups=False)
    for (name, b), mean in means.items():
        assert mean == pytest.approx(stored[(name, b)][1])


def test_json_on_stdout_equals_the_json_file_and_formats_follow_one_convention(store_url, tmp_path, capsys):
    assert main(["--store", store_url, "export", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    out = tmp_path / "r.json"
    assert main(["--store", store_url, "export", "--format", "json", "--out", str(out)]) == 0
    assert json.loads(out.read_text()) == printed
    rows = pd.json_normalize(printed["rows"])
    assert list(rows["name"])[:2] == ["SF", "FoundationStereo"]
    sf = printed["rows"][0]
    assert sf["evaluations"]["middlebury"]["metric"] == "bad2" and sf["metrics"] == dict(zip(B, [10.0, 8.0, 18.0, 20.0]))
    capsys.readouterr()
    assert main(["--store", store_url, "export", "--json", "--format", "csv"]) == 2     # --json is JSON on stdout
    assert "--json prints one JSON object" in capsys.readouterr().err
    assert main(["--store", store_url, "export", "--format", "parquet"]) == 2           # binary: needs --out
