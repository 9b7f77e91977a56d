"""`orchestrate report` end to end on a small store written through the store's API: every format, the figures
(from real benchmark samples and stored predictions), --ci, and the bad-input exits (status 2)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from orchestrator.cli import main
from orchestrator.report.load import load_report_data
from orchestrator.store import Store

B = ["kitti12", "kitti15", "middlebury", "eth3d"]
METRIC = {"kitti12": "d1", "kitti15": "d1", "middlebury": "bad2", "eth3d": "bad1"}
#: headline per row and benchmark; row means: SF 14.0, FSD 4.0, SC 6.0, Tar 5.0 -> ranks FSD, Tar, SC
VALUES = {"SF": [10.0, 8.0, 18.0, 20.0], "FoundationStereo": [3.0, 3.5, 6.0, 3.5],
          "StereoCarla": [5.0, 4.0, 9.0, 6.0], "TartanAir": [4.0, 4.5, 7.0, 4.5],
          "MIX 1": [3.0, 3.0, 5.5, 3.3], "MIX 2": [2.8, 3.1, 5.0, 3.1]}

CONFIG = {
    "experiment": "demo", "model": {"name": "tiny"},
    "pretrain": {"label": "SF", "dataset": {"name": "SceneFlow", "label": "SF",
                                            "metadata": {"venue": "CVPR16", "type": "Syn"}}},
    "train": [{"name": "FoundationStereo", "label": "FSD", "metadata": {"venue": "CVPR25", "outdoor": True}},
              {"name": "StereoCarla", "label": "SC"}, {"name": "TartanAir", "label": "Tar"}],
    "benchmarks": [{"name": "KITTI2012", "label": "K12", "benchmark": "kitti12"},
                   {"name": "KITTI2015", "label": "K15", "benchmark": "kitti15"},
                   {"name": "Middlebury", "label": "Midd", "benchmark": "middlebury"},
                   {"name": "ETH3D", "label": "E3D", "benchmark": "eth3d"}],
}


def _per_image(value: float, n: int, rng) -> list[float]:
    """n image values with exactly `value` as their mean."""
    v = rng.uniform(0, 2 * value, n)
    return list(v - v.mean() + value)


def build_store(url: str, *, images: int = 6, skip: frozenset = frozenset(), predictions: dict | None = None,
                name: str = "demo", model: str = "tiny", values: dict | None = None, seed: int = 0) -> Store:
    """An experiment as `rank` + `mix --up-to 2` leave it: nodes linked with their roles, done evaluations with
    per-image metrics. skip: (row, benchmark) pairs left without a result. predictions: {(row, benchmark):
    (image, path, dataset spec)}."""
    rng = np.random.default_rng(seed)
    store = Store(url)
    config = dict(CONFIG, experiment=name, model={"name": model})
    exp = store.upsert_experiment(name, "stereo-anything", B, config)
    values = values or VALUES
    nodes = []
    for label, vals in values.items():
        role = "baseline" if label == "SF" else "mix" if label.startswith("MIX") else "single"
        k = int(label.split()[1]) if role == "mix" else None
        datasets = (["SceneFlow"] if role == "baseline" else ["FoundationStereo", "TartanAir"][:k]
                    if role == "mix" else [label])
        key = f"{name}-{model}-{label}".replace(" ", "")
        nodes.append({"key": key, "kind": role, "name": label, "spec": {"model": {"name": model}}, "deps": [],
                      "role": role, "label": label, "datasets": datasets, "k": k})
        for b, v in zip(B, vals):
            if (label, b) in skip:
                continue
            nodes.append({"key": f"{key}@{b}", "kind": "evaluate", "name": f"eval:{label}@{b}", "deps": [key],
                          "spec": {"model": {"name": model}, **({"dataset": predictions[(label, b)][2]}
                                                                 if predictions and (label, b) in predictions else {})},
                          "role": "eval", "label": f"{label}@{b}", "datasets": datasets,
                          "value": v, "benchmark": b, "model_key": key})
    store.add_nodes(nodes, exp)
    for n in nodes:
        assert store.claim(n["key"], "test", 60)
        evaluation = None
        if n["kind"] == "evaluate":
            b = n["benchmark"]
            per_image = _per_image(n["value"], images, rng)
            evaluation = {"model_key": n["model_key"], "benchmark": b, "dataset": b, "protocol": "stereo-anything",
                          "metric": METRIC[b], "value": n["value"], "mean": {METRIC[b]: n["value"]},
                          "images": [{"name": f"im{i:03d}", "valid_pixels": 100, METRIC[b]: x}
                                     for i, x in enumerate(per_image)]}
            pred = (predictions or {}).get((n["name"].split(":")[1].split("@")[0], b))
            if pred:
                evaluation["predictions"] = {pred[0]: str(pred[1])}
        assert store.finish(n["key"], "test", "done", result={}, evaluation=evaluation)
    return store


@pytest.fixture
def store_url(tmp_path):
    url = f"sqlite:///{tmp_path / 'experiments.db'}"
    build_store(url).close()
    return url


def _run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_report_markdown_from_the_store(store_url, tmp_path, capsys):
    out = tmp_path / "md"
    code, stdout, _ = _run(capsys, "--store", store_url, "report", "--format", "markdown", "--out", str(out),
                           "--json")
    assert code == 0
    listing = json.loads(stdout)
    assert listing["experiment"] == "demo" and listing["index"].endswith("report.md")
    single = (out / "single.md").read_text().splitlines()
    rows = [ln for ln in single if ln.startswith("| SF")]
    assert [r.split(" | ")[0] for r in rows] == ["| SF", "| SF→FoundationStereo", "| SF→TartanAir", "| SF→StereoCarla"]
    assert rows[0] == "| SF | 10.00 | 8.00 | 18.00 | 20.00 | 14.00 | – |"
    assert rows[1] == "| SF→FoundationStereo | **3.00**▾ | **3.50**▾ | **6.00**▾ | **3.50**▾ | **4.00**▾ | 1 |"
    mix = (out / "mix.md").read_text()
    assert "| MIX 2 | ✓ | ✓ | **2.80** | 3.10 | **5.00** | **3.10** | **3.50** |" in mix
    index = (out / "report.md").read_text()
    assert "![" in index and "figures/mix_curve.png" in index
    assert (out / "figures" / "mix_curve.png").stat().st_size > 1000


def test_report_json_and_ci(store_url, tmp_path, capsys):
    out = tmp_path / "js"
    code, _, _ = _run(capsys, "--store", store_url, "report", "--format", "json", "--out", str(out), "--ci",
                      "--boot", "200", "--no-figures")
    assert code == 0
    single = json.loads((out / "single.json").read_text())
    assert single["columns"][-1] == "P(rank)"
    fsd = single["rows"][1]["cells"]
    assert fsd[0]["text"] == "SF→FoundationStereo" and fsd[5]["value"] == pytest.approx(4.0)
    lo, hi = fsd[5]["interval"]
    assert lo < 4.0 < hi
    index = json.loads((out / "report.json").read_text())
    assert index["tables"][:3] == ["datasets.json", "single.json", "mix.json"]


def test_partial_results_are_marked_missing(tmp_path, capsys):
    url = f"sqlite:///{tmp_path / 'p.db'}"
    build_store(url, skip=frozenset({("TartanAir", "eth3d")})).close()
    code, _, _ = _run(capsys, "--store", url, "report", "--out", str(tmp_path / "r"), "--no-figures")
    assert code == 0
    line = next(ln for ln in (tmp_path / "r" / "single.md").read_text().splitlines() if "TartanAir" in ln)
    assert line == "| SF→TartanAir | <u>4.00</u>▾ | 4.50▾ | <u>7.00</u>▾ | – | – | – |"


def test_bad_input_exits_2(tmp_path, capsys):
    empty = f"sqlite:///{tmp_path / 'empty.db'}"
    Store(empty).close()
    code, _, err = _run(capsys, "--store", empty, "report")
    assert code == 2 and "no experiment" in err
    code, _, err = _run(capsys, "--store", f"sqlite:///{tmp_path / 'missing.db'}", "report")
    assert code == 2 and "no store" in err
    url = f"sqlite:///{tmp_path / 'e.db'}"
    build_store(url, skip=frozenset((r, "eth3d") for r in VALUES)).close()
    code, _, err = _run(capsys, "--store", url, "report", "--format", "pdf")
    assert code == 2 and "unknown report format 'pdf'" in err
    code, _, err = _run(capsys, "--store", url, "report", "--out", str(tmp_path / "x"))
    assert code == 2 and "no result on benchmark(s) eth3d" in err and not (tmp_path / "x").exists()
    code, _, _ = _run(capsys, "--store", url, "report", "--benchmarks", "kitti12,kitti15,middlebury",
                      "--out", str(tmp_path / "y"), "--no-figures")
    assert code == 0 and "| K12 | K15 | Midd | Mean | Rank |" in (tmp_path / "y" / "single.md").read_text()
    code, _, err = _run(capsys, "--store", url, "report", "--benchmarks", "kitti13")
    assert code == 2 and "no benchmark kitti13" in err


def test_strategy_table_across_models(tmp_path):
    url = f"sqlite:///{tmp_path / 's.db'}"
    build_store(url).close()
    other = {"SF": [20.0, 18.0, 30.0, 40.0], "MIX 1": [6.0, 5.0, 9.0, 7.0]}
    store = build_store(url, name="other", model="fast", values=other)
    data = load_report_data(store, "demo", predictions=False)
    store.close()
    assert data.models(data.model_runs) == ["tiny", "fast"]
    from orchestrator.report.tables import strategy_table
    from orchestrator.report.markdown import render_table
    text = render_table(strategy_table(data))
    assert "| fast† | 6.00 | 5.00 | 9.00 | 7.00 | 6.75 |" in text
    assert "|  | ↓ 14.00 | ↓ 13.00 | ↓ 21.00 | ↓ 33.00 | ↓ 20.25 |" in text


def test_figures_from_real_samples_and_stored_predictions(shared_data, tmp_path):
    from stereo import io
    from stereo.datasets import build_dataset
    from stereo.datasets.stats import compute_stats

    kitti = {"name": "KITTI2015", "format": "kitti15", "root": str(shared_data / "KITTI2015"), "options": {}}
    gt = io.read_png16(shared_data / "KITTI2015/training/disp_occ_0/000046_10.png").astype(np.float32) / 256
    dense = np.where(gt > 0, gt, np.median(gt[gt > 0])).astype(np.float32)
    midd = {"name": "Middlebury", "format": "middlebury", "root": str(shared_data / "MiddEval3"),
            "options": {"resolution": "Q"}}
    midd_gt = io.read_pfm(shared_data / "MiddEval3/trainingQ/Motorcycle/disp0GT.pfm")
    midd_gt = np.where(np.isfinite(midd_gt), midd_gt, 0).astype(np.float32)
    predictions = {}
    for i, row in enumerate(["SF", "FoundationStereo", "MIX 2"]):
        path = tmp_path / f"pred{i}.pfm"
        io.write_pfm(path, dense + 3.0 * i)
        predictions[(row, "kitti15")] = ("000046_10", path, kitti)
        path = tmp_path / f"midd{i}.pfm"
        io.write_pfm(path, midd_gt * (1 + 0.1 * i))
        predictions[(row, "middlebury")] = ("Motorcycle", path, midd)
    url = f"sqlite:///{tmp_path / 'f.db'}"
    store = build_store(url, predictions=predictions)
    exp = store.experiment("demo")
    stats = compute_stats(build_dataset("kitti15", shared_data / "KITTI2015", subset=True), workers=1)
    store.set_dataset_stats(exp.id, "KITTI2015", stats)
    store.close()
    out = tmp_path / "rep"
    assert main(["--store", url, "report", "--format", "markdown", "--out", str(out)]) == 0
    for name in ("disparity_histograms", "mix_curve", "qualitative"):
        assert (out / "figures" / f"{name}.png").stat().st_size > 5000, name
    datasets = (out / "datasets.md").read_text()
    # 55,068 GT pixels of 375 x 1242, mean 31.094 px (measured independently, SOURCES.md): sparse, 31.1
    line = next(ln for ln in datasets.splitlines() if ln.startswith("| KITTI2015 (test)"))
    assert "| 1242×375 |" in line and "| 31.1/" in line and "| — |" in line
    data = load_report_data(Store(url), "demo")
    assert data.left_images[("kitti15", "000046_10")].name == "000046_10.png"
    assert data.left_images[("middlebury", "Motorcycle")].name == "im0.png"
    assert main(["--store", url, "report", "--out", str(out), "--runs", "SF,StereoCarla"]) == 2


def test_grouped_runs_get_generic_tables(tmp_path):
    url = f"sqlite:///{tmp_path / 'g.db'}"
    store = build_store(url)
    config = json.loads(json.dumps(CONFIG))
    config["train"][1]["metadata"] = {"group": "ablation"}
    config["train"][2].update(synth={"images": "coco/"}, metadata={"indoor": True, "images": 118287})
    store.upsert_experiment("demo", "stereo-anything", B, config)
    data = load_report_data(store, "demo", predictions=False)
    store.close()
    assert [(g.key, [r.name for r in g.rows]) for g in data.groups] == [("ablation", ["StereoCarla"]),
                                                                          ("pseudo-stereo", ["TartanAir"])]
    from orchestrator.report.markdown import render_table
    from orchestrator.report.tables import group_tables
    pseudo = render_table(group_tables(data)[1]).splitlines()
    assert pseudo[2] == "| Run | In | Images | K12 | K15 | Midd | E3D | Mean |"
    assert pseudo[4] == "| TartanAir | ✓ | 118287 | **4.00** | **4.50** | **7.00** | **4.50** | **5.00** |"
