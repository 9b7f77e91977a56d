"""The dataset sections: `pretrain.dataset`, `train[i]` and `benchmarks[i]` (format, root, options, metadata,
pseudo-stereo `synth`), names unique across them, and each benchmark's headline metric from the protocol."""
from __future__ import annotations

import dataclasses
from typing import Any

from orchestrator.config.errors import fmt_path
from orchestrator.config.model import BENCHMARKS, FINGERPRINT_MODES, METRICS, DatasetConfig, PretrainConfig
from orchestrator.config.reader import Reader
from stereo.errors import StereoError

OPTION_KEYS = {"pass": "pass_", "pass_": "pass_", "resolution": "resolution", "split": "split", "subset": "subset",
               "decoder": "decoder", "scale": "scale", "params": "params"}

DATASET_KEYS = ("name", "label", "format", "root", "options", "metadata", "benchmark", "metric", "synth",
                "fingerprint", "all_pixels")


def parse_dataset(r: Reader, value, path, *, benchmark: bool) -> DatasetConfig:
    allowed = DATASET_KEYS if benchmark else tuple(k for k in DATASET_KEYS
                                                   if k not in ("benchmark", "metric", "all_pixels"))
    v = r.mapping(value, path, allowed, required=("name", "format") + (("benchmark",) if benchmark else ()))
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
    opts_in = r.mapping(v.get("options"), path + ("options",), allowed=OPTION_KEYS)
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
    mode = r.string(v.get("fingerprint") or "stat", path + ("fingerprint",))
    if mode not in FINGERPRINT_MODES:
        r.fail(path + ("fingerprint",), f"expected {' or '.join(FINGERPRINT_MODES)}, got {mode!r} (content: hash "
                                        f"every file's bytes, for file systems that do not keep mtimes)")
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
