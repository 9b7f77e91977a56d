"""The dataset sections: `pretrain.dataset`, `train[i]` and `benchmarks[i]` (format, root, options, metadata,
pseudo-stereo `synth`), names unique across them, and each benchmark's headline metric from the protocol."""
from __future__ import annotations

import dataclasses
from typing import Any

from orchestrator.config.errors import fmt_path
from orchestrator.config.keys import Key, Section
from orchestrator.config.model import BENCHMARKS, FINGERPRINT_MODES, METRICS, DatasetConfig, PretrainConfig
from orchestrator.config.reader import Reader
from stereo.errors import StereoError

def _formats() -> dict:
    from stereo.datasets import list_formats
    return list_formats()


def _synth_keys() -> dict:
    from stereo.pseudo.synth import SYNTH_KEYS
    return {"propertyNames": {"enum": list(SYNTH_KEYS)}}


OPTIONS = Section("How the dataset is read (stereo.datasets.DatasetOptions).", {
    "pass": Key("SceneFlow-style render pass", "string", enum=("clean", "final")),
    "pass_": Key("the same as pass", "string", enum=("clean", "final")),
    "resolution": Key("Middlebury resolution: quarter, half or full", "string", enum=("Q", "H", "F")),
    "split": Key("a file listing the samples to use (relative to this file)", "string"),
    "subset": Key("accept an incomplete copy of a benchmark (e.g. the sample data)", "boolean"),
    "decoder": Key("how disparity files are read (list format: pfm, png16, ...)", "string"),
    "scale": Key("disparity scale factor", "number", schema={"exclusiveMinimum": 0}),
    "params": Key("format-specific parameters", "object"),
})
#: option key as written -> DatasetOptions field
OPTION_KEYS = {key: ("pass_" if key == "pass" else key) for key in OPTIONS.keys}

DATASET = Section("A dataset: where it is, how to read it, how it is named in tables.", {
    "name": Key("the dataset's name, unique across pretrain, train and benchmarks (`--set train.NAME.root=...`)",
                "string", required=True),
    "label": Key("short name in tables and node names (default: name)", "string", nullable=True),
    "format": Key("the dataset format (`orchestrate datasets list`)", "string", required=True, enum=_formats),
    "root": Key("the dataset's folder or list file; relative to this file (not needed with synth)", "string"),
    "options": Key("how the dataset is read", section=OPTIONS, nullable=True),
    "metadata": Key("descriptive columns for the report's datasets table", "object", nullable=True),
    "synth": Key("a pseudo-stereo source made from monocular images by a plan node (arguments of "
                 "stereo.pseudo.synthesize; folders relative to this file)", "object", nullable=True,
                 schema=_synth_keys),
    "fingerprint": Key("how each file's content is hashed for the dataset's identity (cached per machine by stat): "
                       "sample (size and three 64 KiB blocks; the default), full (every byte) or content (every "
                       "byte on every scan, for file systems that do not keep mtimes); stat is sample's old name",
                       "string", nullable=True, enum=FINGERPRINT_MODES),
}, rules=({"anyOf": [{"required": ["root"]}, {"required": ["synth"]}]},), name="dataset")

BENCHMARK = DATASET.plus({
    "benchmark": Key("which benchmark this dataset is", "string", required=True, enum=BENCHMARKS),
    "metric": Key("the error ranked on (default: the protocol's headline metric)", "string", nullable=True,
                  enum=METRICS),
    "all_pixels": Key("score every ground-truth pixel where the non-occlusion masks are missing", "boolean"),
}, doc="A benchmark dataset, evaluated zero-shot.", name="benchmark")


def parse_dataset(r: Reader, value, path, *, benchmark: bool) -> DatasetConfig:
    v = r.section(value, path, BENCHMARK if benchmark else DATASET)
    name = r.string(v["name"], path + ("name",))
    label = r.string(v.get("label") or name, path + ("label",))
    fmt = r.string(v["format"], path + ("format",))
    synth = v.get("synth")
    if synth is not None:  # arguments of stereo.pseudo.synthesize; its folders are relative to this file
        from stereo.pseudo.synth import SYNTH_KEYS
        synth = dict(r.mapping(synth, path + ("synth",), allowed=SYNTH_KEYS))
        for key in ("images_dir", "depth_dir"):
            if synth.get(key) is not None:
                synth[key] = str(r.path(synth[key], path + ("synth", key)))
    if v.get("root") is None:
        if synth is None:
            r.fail(path + ("root",) if "root" in v else path, f"dataset {name!r}: missing value for 'root'")
        root = None
    else:
        root = r.path(v["root"], path + ("root",))
    opts_in = r.section(v.get("options"), path + ("options",), OPTIONS)
    options: dict[str, Any] = {}
    for key, val in opts_in.items():
        p = path + ("options", key)
        field_name = OPTION_KEYS[key]
        if field_name == "pass_":
            if val not in ("clean", "final"):
                r.fail(p, f"expected 'clean' or 'final', got {val!r}")
        elif field_name == "resolution":
            if val not in ("Q", "H", "F"):
                r.fail(p, f"expected Q, H or F, got {val!r}")
        elif field_name == "split":
            val = str(r.path(val, p))
        elif field_name == "subset":
            r.boolean(val, p)
        elif field_name == "decoder":
            r.string(val, p)
        elif field_name == "scale":
            val = r.number(val, p, positive=True)
        elif field_name == "params":
            r.typed(val, p, dict, "a mapping")
        options[field_name] = val
    metadata = r.typed(v.get("metadata") or {}, path + ("metadata",), dict, "a mapping")
    bench = metric = None
    if benchmark:
        bench = r.string(v["benchmark"], path + ("benchmark",))
        if bench not in BENCHMARKS:
            r.fail(path + ("benchmark",), f"unknown benchmark {bench!r}; known: {', '.join(BENCHMARKS)}")
        if v.get("metric") is not None:  # default: the protocol's headline (filled in by parse_config)
            metric = r.string(v["metric"], path + ("metric",))
            if metric not in METRICS:
                r.fail(path + ("metric",), f"unknown metric {metric!r}; known: {', '.join(METRICS)}")
    if root is None:
        root = r.base_dir / "data" / "pseudo" / name
    mode = r.string(v.get("fingerprint") or "sample", path + ("fingerprint",))
    if mode not in FINGERPRINT_MODES:
        r.fail(path + ("fingerprint",), f"expected sample, full or content, got {mode!r} (sample: a hash of three "
                                        f"blocks per file; full: of every byte; content: every byte on every scan, "
                                        f"for file systems that do not keep mtimes; stat: sample's old name)")
    mode = "sample" if mode == "stat" else mode   # the default's old name
    return DatasetConfig(name=name, label=label, format=fmt, root=root, options=options, metadata=dict(metadata),
                         benchmark=bench, metric=metric, synth=dict(synth) if synth else None, fingerprint=mode,
                         line=r.line(path), key=fmt_path(path),
                         all_pixels=r.boolean(v.get("all_pixels", False), path + ("all_pixels",)))


def headline_metrics(r: Reader, protocol: str, benchmarks) -> tuple[DatasetConfig, ...]:
    """Check the protocol and give each benchmark without a `metric` the protocol's headline metric (the `igev`
    protocol's KITTI headline is its own >3 px rule, bad3)."""
    from stereo.protocols import get_protocol
    try:
        rules = get_protocol(protocol)
    except StereoError as exc:
        r.fail(("protocol",), str(exc))
    return tuple(b if b.metric else dataclasses.replace(b, metric=rules.headline(b.benchmark)) for b in benchmarks)


def check_unique_names(r: Reader, pretrain: PretrainConfig, train, benchmarks) -> None:
    """Names and labels are unique across pretrain, train and benchmarks (case-insensitive): a name picks one
    dataset everywhere (`--set train.X...`, mixes built from a ranking), so a training set named like the
    pretraining set would otherwise be silently replaced by it."""
    entries = ([(("pretrain", "dataset"), pretrain.dataset)] if pretrain.dataset else []) + \
        [(("train", i), d) for i, d in enumerate(train)] + [(("benchmarks", i), d) for i, d in enumerate(benchmarks)]
    seen: dict[str, tuple] = {}
    for where, ds in entries:
        for ident in {ds.name.lower(), ds.label.lower()}:
            if ident in seen and seen[ident] != where:
                first = seen[ident]
                r.fail(where + ("name",), f"dataset name or label {ident!r} is already used by "
                                          f"{fmt_path(first)} (line {r.line(first)}); names are unique across "
                                          f"pretrain, train and benchmarks")
            seen[ident] = where
