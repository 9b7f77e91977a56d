"""The built-in demo corpus: procedural stand-ins for SceneFlow, the 11 training sets and the 4 benchmarks.

These are NOT the real datasets. Each stand-in is rendered by `stereo.datasets.synthetic` with the disparity
statistics of the paper's dataset table scaled to the demo's small images, a scene style following the real
set's indoor/outdoor/weather/diversity columns, and written in the real dataset's native layout and encoding
(KITTI 16-bit PNG /256 with sparse GT, MiddEval3 PFM with inf and mask0nocc, FoundationStereo RGB packing,
depth maps for the depth-based sets, ...; `orchestrator.demo.writers`), so that the demo reads them through
the project's real loaders.

Scaling: every disparity of the paper's table is multiplied by `DISPARITY_SCALE` = 0.25 (the demo's KITTI-like
images are 320 px wide, a quarter of KITTI's 1242), the same factor for every dataset so their relations are
kept; maxima are capped at half the image width and minima raised to 0.5 px (0 is "no GT" in most encodings).
Datasets whose statistics resemble the benchmarks' (outdoor scenes with a ground plane and mid-range
disparities for KITTI, larger indoor disparities for Middlebury, small grey low-contrast ones for ETH3D)
help more in the demo's ranking, as in the paper's reasoning.
"""
from __future__ import annotations

import json
import os
import shutil
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from orchestrator.config import HEADLINE_METRIC
from orchestrator.demo.writers import DISPARITY_SCALE, WRITERS, _h5py_available
from stereo.datasets import list_formats
from stereo.datasets.synthetic import DisparityDistribution, SceneParams, render_scene

CORPUS_VERSION = 5          # bump when the renderer or a writer changes what is on disk
STAMP = ".standin.json"     # written last into a complete stand-in folder
NOTE = ("procedural stand-in rendered by stereo.datasets.synthetic — NOT the real {real} dataset; disparity "
        "statistics follow the paper's table scaled by {scale} to {w}x{h} images")


@dataclass(frozen=True)
class StandIn:
    """One demo dataset: what it stands in for, how it is rendered and in which native layout it is written.

    native: (min, max, mean, median) disparity from the paper's table, in native pixels. variants: scene
    parameter overrides cycled over the samples (a diverse dataset has several, a uniform one none).
    """

    name: str
    label: str
    real: str
    format: str
    native: tuple[float, float, float, float]
    scene: Mapping[str, Any]
    count: int
    quick_count: int
    metadata: Mapping[str, Any]
    variants: tuple[Mapping[str, Any], ...] = ()
    benchmark: str | None = None
    options: Mapping[str, Any] = field(default_factory=dict)
    min_disp: float = 0.5

    def distribution(self, width: int) -> DisparityDistribution:
        lo, hi, mean, median = (v * DISPARITY_SCALE for v in self.native)
        return DisparityDistribution(max(lo, self.min_disp), min(hi, width / 2.0), mean, median)

    def params(self, index: int) -> SceneParams:
        base = dict(self.scene)
        if self.variants:
            base.update(self.variants[index % len(self.variants)])
        width = int(base.get("width", 192))
        return SceneParams(disparity=self.distribution(width), **base)


def _meta(venue, indoor, outdoor, dynamic, video, dense, weather, acc, div, kind, res, baseline, focal, rng, ave, med):
    return {"venue": venue, "indoor": indoor, "outdoor": outdoor, "dynamic": dynamic, "video": video, "dense": dense,
            "weather": weather, "accuracy": acc, "diversity": div, "type": kind, "native_resolution": res,
            "baseline": baseline, "focal_length": focal, "native_range": rng, "native_average": ave,
            "native_median": med}


# scene looks shared by several stand-ins
_ALL = {"noise": 2, "stripes": 1, "checker": 1, "gradient": 1}
_OUTDOOR = dict(style="outdoor", objects=(3, 8), slant=0.5, textures={"noise": 2, "stripes": 0.5, "checker": 0.3,
                                                                       "gradient": 1}, texture_scale=5.0)
_INDOOR = dict(style="indoor", objects=(5, 10), slant=0.4, textures=_ALL)
_WEATHER = ({}, {"noise": 3.0, "photometric": 0.15}, {"contrast": 0.55, "detail": 0.15}, {"style": "indoor"})
_DIVERSE = ({}, {"style": "indoor"}, {"style": "outdoor"}, {"textures": {"gradient": 1, "noise": 1}},
            {"noise": 2.5, "photometric": 0.1}, {"grey": True, "contrast": 0.7})

PRETRAIN = StandIn(
    "SceneFlow-like", "SF", "SceneFlow", "sceneflow", (0, 10501, 53.9, 36),
    dict(style="indoor", objects=(6, 12), slant=0.5, textures=_ALL, noise=0.5), 96, 12,
    _meta("CVPR16", True, True, True, True, True, False, "High", "High", "Syn", "960x540", "0.54 m", "-",
          "0-10501", 53.9, 36),
    options={"pass_": "clean"})

TRAIN = (
    StandIn("FoundationStereo-like", "FSD", "FoundationStereo", "fsd", (1, 700, 52.5, 39),
            dict(_OUTDOOR, noise=1.5, photometric=0.05, textures=_ALL), 32, 6,
            _meta("CVPR25", False, True, False, False, True, True, "High", "High", "Syn", "1280x720", "-", "-",
                  "1-700", 52.5, 39), variants=_WEATHER + _DIVERSE[1:3]),
    StandIn("StereoCarla-like", "SC", "StereoCarla", "stereocarla", (0, 3318, 80.8, 31),
            dict(_OUTDOOR, noise=1.5, photometric=0.05), 32, 6,
            _meta("ArXiv25", False, True, True, True, True, True, "High", "High", "Syn", "1600x900", "10-300 cm",
                  "1385.6 px", "0-3318", 80.8, 31), variants=_WEATHER),
    StandIn("TartanAir-like", "Tar", "TartanAir", "tartanair", (0, 499, 21.0, 13),
            dict(style="mixed", objects=(4, 9), textures=_ALL, noise=1.0), 32, 6,
            _meta("IROS20", True, True, True, True, True, False, "High", "High", "Syn", "640x480", "-", "-",
                  "0-499", 21.0, 13), variants=_DIVERSE),
    StandIn("CREStereo-like", "CRE", "CREStereo", "crestereo", (0, 2048, 15.2, 8),
            dict(style="mixed", objects=(6, 12), textures=_ALL, noise=0.5), 32, 6,
            _meta("CVPR22", True, True, False, False, True, False, "High", "High", "Syn", "1920x1080", "-", "-",
                  "0-2048", 15.2, 8), variants=_DIVERSE),
    StandIn("Spring-like", "SP", "Spring", "spring", (0, 554, 38.1, 19),
            dict(_OUTDOOR, noise=0.5, textures={"noise": 2, "gradient": 1}), 32, 6,
            _meta("CVPR23", False, True, True, True, True, False, "High", "Low", "Syn", "1920x1080", "6.5 cm", "-",
                  "0-554", 38.1, 19)),
    StandIn("Sintel-like", "ST", "Sintel", "sintel", (0, 972, 66.5, 25),
            dict(style="mixed", objects=(4, 9), textures={"noise": 2, "gradient": 1.5, "stripes": 0.5}, noise=0.5),
            32, 6,
            _meta("ECCV12", True, True, True, True, True, False, "High", "Med", "Syn", "1024x436", "0.1 m", "-",
                  "0-972", 66.5, 25), variants=({}, {"style": "indoor"}), options={"pass_": "clean"}),
    StandIn("DynamicReplica-like", "DR", "DynamicReplica", "dynamicreplica", (3, 656, 62.7, 48),
            dict(_INDOOR, textures={"noise": 1, "gradient": 2}, noise=0.5), 32, 6,
            _meta("CVPR23", True, False, True, True, True, False, "High", "Low", "Syn", "1280x720", "4-30 cm", "-",
                  "3-656", 62.7, 48)),
    StandIn("FallingThings-like", "FT", "FallingThings", "fallingthings", (7, 461, 35.2, 34),
            dict(_INDOOR, objects=(3, 6), textures={"noise": 1, "checker": 1}, noise=0.5), 32, 6,
            _meta("CVPRW18", True, True, False, False, True, False, "High", "Low", "Syn", "960x540", "6 cm",
                  "768.2 px", "7-461", 35.2, 34), min_disp=2.0),
    StandIn("InStereo2K-like", "I2K", "InStereo2K", "instereo2k", (0, 328, 78.4, 74),
            dict(_INDOOR, noise=3.0, photometric=0.1, gt_density=0.7), 32, 6,
            _meta("SCIS20", True, False, False, False, False, False, "Low", "Low", "LiDAR", "1080x860", "10 cm",
                  "8 mm", "0-328", 78.4, 74)),
    StandIn("VKITTI2-like", "VK2", "VKITTI2", "vkitti2", (0, 411, 30.1, 25),
            dict(_OUTDOOR, width=320, noise=0.5), 32, 6,
            _meta("ArXiv20", False, True, True, True, True, False, "High", "Mid", "Syn", "1242x375", "0.54 m",
                  "725 px", "0-411", 30.1, 25), min_disp=1.0),
    StandIn("UnrealStereo4K-like", "U4K", "UnrealStereo4K", "unrealstereo4k", (0, 1515, 175.3, 135),
            dict(style="mixed", objects=(4, 9), textures=_ALL, noise=0.5), 32, 6,
            _meta("CVPR21", True, True, False, False, True, False, "High", "High", "Syn", "3840x2160",
                  "0.2 m/0.5 m", "-", "0-1515", 175.3, 135), variants=_DIVERSE[:3]),
)

BENCHMARKS = (
    StandIn("KITTI2012-like", "K12", "KITTI 2012", "kitti12", (4, 232, 40.1, 38),
            dict(_OUTDOOR, width=320, noise=2.0, photometric=0.06, gt_density=0.25, gt_top=0.35), 12, 4,
            _meta("CVPR12", False, True, True, True, False, False, "Med", "Low", "LiDAR", "1242x375", "0.54 m",
                  "720 px", "4-232", 40.1, 38), benchmark="kitti12", options={"subset": True}, min_disp=1.0),
    StandIn("KITTI2015-like", "K15", "KITTI 2015", "kitti15", (4, 230, 35.2, 33),
            dict(_OUTDOOR, width=320, objects=(4, 9), noise=2.5, photometric=0.06, gt_density=0.22, gt_top=0.35),
            12, 4,
            _meta("CVPR15", False, True, True, True, False, False, "Med", "Low", "LiDAR", "1242x375", "0.54 m",
                  "520 px", "4-230", 35.2, 33), benchmark="kitti15", options={"subset": True}, min_disp=1.0),
    StandIn("Middlebury-like", "Midd", "Middlebury (MiddEval3 H)", "middlebury", (15, 323, 72.5, 63),
            dict(_INDOOR, height=128, textures={"noise": 2, "stripes": 1, "checker": 0.5, "gradient": 1.5},
                 detail=0.2, noise=1.0, photometric=0.1), 15, 4,
            _meta("GCPR14", True, False, False, False, False, False, "High", "Low", "Structured light", "~6 Mpx",
                  "140-400 mm", "1100-3600 px", "15-323", 72.5, 63),
            benchmark="middlebury", options={"resolution": "H", "subset": True}),
    StandIn("ETH3D-like", "E3D", "ETH3D", "eth3d", (0, 62, 13.7, 10),
            dict(style="mixed", width=160, objects=(3, 7), slant=0.6, textures={"noise": 2, "gradient": 1.5,
                                                                                "stripes": 0.3},
                 contrast=0.6, detail=0.15, noise=1.5, photometric=0.15, gt_density=0.8, grey=True), 27, 4,
            _meta("CVPR17", True, True, False, True, False, False, "High", "Low", "LiDAR", "~0.3 Mpx",
                  "59.5-60.4 mm", "529-712 px", "0-62", 13.7, 10),
            benchmark="eth3d", options={"subset": True}),
)


def written_format(standin: StandIn) -> str:
    """The layout a stand-in is written in: its real format, or `list` when that format has no writer or
    loader here (or Spring without h5py)."""
    fmt = standin.format
    if fmt not in WRITERS or fmt not in list_formats() or (fmt == "spring" and not _h5py_available()):
        return "list"
    return fmt


# --------------------------------------------------------------------------------------------- the corpus

def _seed(corpus_seed: int, name: str, index: int) -> list[int]:
    return [corpus_seed, zlib.crc32(name.encode()), index]


def _recipe(standin: StandIn, fmt: str, count: int, seed: int) -> dict:
    """Everything that decides a stand-in's files: equal recipe → the rendered folder is reused."""
    return {"version": CORPUS_VERSION, "name": standin.name, "format": fmt, "count": count, "seed": seed,
            "native": list(standin.native), "min_disp": standin.min_disp,
            "scenes": [repr(standin.params(i)) for i in range(min(count, max(1, len(standin.variants))))]}


def _read_stamp(folder: Path) -> dict | None:
    try:
        return json.loads((folder / STAMP).read_text())
    except (OSError, ValueError):
        return None


def _render_set(standin: StandIn, folder: Path, fmt: str, count: int, seed: int, recipe: dict, progress) -> None:
    """Render into a private `<folder>.partial-<pid>`, stamp it, then move it into place: a crash leaves no half
    set, and two demos rendering at once both end with one complete folder."""
    partial = folder.with_name(f"{folder.name}.partial-{os.getpid()}")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    writer = WRITERS[fmt]
    indices = range(count)
    for i in (progress(indices, total=count, desc=f"render {standin.name}") if progress else indices):
        params = standin.params(i)
        writer(partial, i, render_scene(params, _seed(seed, standin.name, i)), params)
    (partial / "README.txt").write_text(NOTE.format(real=standin.real, scale=DISPARITY_SCALE,
                                                    w=standin.params(0).width, h=standin.params(0).height) + "\n")
    (partial / STAMP).write_text(json.dumps(recipe, indent=1))
    if _read_stamp(folder) != recipe:
        shutil.rmtree(folder, ignore_errors=True)
        try:
            partial.rename(folder)
            return
        except OSError:
            if _read_stamp(folder) != recipe:  # not another demo's identical result: a real failure
                raise
    shutil.rmtree(partial, ignore_errors=True)


def _spec(standin: StandIn, folder: Path, fmt: str, count: int) -> dict:
    params = standin.params(0)
    dist = params.disparity
    options = dict(standin.options)
    if fmt == "list":
        options = {"decoder": "pfm", "params": {"list": "list.txt"}, **({"subset": True} if standin.benchmark else {})}
    note = NOTE.format(real=standin.real, scale=DISPARITY_SCALE, w=params.width, h=params.height)
    metadata = {**standin.metadata, "standin_for": standin.real, "note": note, "samples": count,
                "resolution": f"{params.width}x{params.height}", "range": f"{dist.min:g}-{dist.max:g}",
                "average": round(dist.mean, 3), "median": round(dist.median, 3),
                "disparity_scale": DISPARITY_SCALE, "native_format": standin.format}
    spec = {"name": standin.name, "label": standin.label, "format": fmt, "root": str(folder.resolve()),
            "options": options,
            "metadata": metadata}
    if standin.benchmark:
        spec["benchmark"] = standin.benchmark
        spec["metric"] = HEADLINE_METRIC[standin.benchmark]
    return spec


def build_demo_corpus(root: Path, quick: bool, progress=None, seed: int = 0, render: bool = True) -> dict:
    """Render (or reuse) every stand-in under `root` and describe them as plain data.

    Returns {"pretrain": spec, "train": [11 specs], "benchmarks": [4 specs]}; a spec is {"name", "label",
    "format", "root", "options", "metadata"} (benchmarks add "benchmark"). A stand-in folder whose stamp
    records the same recipe is reused untouched, so dataset fingerprints, and every result keyed on them,
    survive a second `orchestrate demo`. `quick` renders a handful of samples per set. `render=False` only
    describes them (a dry run: nothing is written; a set not rendered yet has no folder).
    """
    root = Path(root)
    if render:
        root.mkdir(parents=True, exist_ok=True)
    out: dict[str, Any] = {"pretrain": None, "train": [], "benchmarks": []}
    for role, standins in (("pretrain", (PRETRAIN,)), ("train", TRAIN), ("benchmarks", BENCHMARKS)):
        for standin in standins:
            fmt = written_format(standin)
            count = standin.quick_count if quick else standin.count
            folder = root / ("quick" if quick else "full") / standin.name
            recipe = _recipe(standin, fmt, count, seed)
            if _read_stamp(folder) != recipe:
                if not render:
                    out.setdefault("to_render", []).append(standin.name)
                else:
                    _render_set(standin, folder, fmt, count, seed, recipe, progress)
            spec = _spec(standin, folder, fmt, count)
            if role == "pretrain":
                out["pretrain"] = spec
            else:
                out[role].append(spec)
    if not render:
        return out
    (root / "README.txt").write_text(
        "Demo corpus of `orchestrate demo`: procedural stand-ins rendered by stereo.datasets.synthetic.\n"
        "None of these folders holds real data; each README.txt says which dataset it stands in for.\n")
    return out


__all__ = ["build_demo_corpus", "PRETRAIN", "TRAIN", "BENCHMARKS", "StandIn", "DISPARITY_SCALE", "WRITERS",
           "written_format"]
