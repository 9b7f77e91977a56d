"""Keys of earlier releases: old results stay visible when only the key derivation changed.

A node's key hashes its inputs (`PlanNode.inputs`). When a release changes how an input is written down but not
what is computed, a store made before holds the same results under other keys. Each `EarlierScheme` here says how
an earlier release derived keys; `adopt_earlier` re-derives, for every planned node that is not done, the key
that release would have given it from the same configuration and the same files, and moves a stored done node
with that key to the current key (`Store.rekey`, recorded in the `rekeys` table): its inputs are proven equal,
so its result is the current plan's. It runs where a plan meets the store (`running.scheduler.execute`,
`results.current.current_results`), only while the store holds done nodes from before key schemes were recorded.

Where the computation changed (training or evaluation code, a model's architecture), no scheme is written:
those results stay where they are and `status`/`export`/`report` count them as an earlier plan's
(`Store.earlier_results`; `export --all` exports them).

Schemes:
- `mtime-fingerprints` (releases up to ca3bff3, store schema 2): dataset fingerprints hashed each file's relative
  path, size and mtime_ns (`fingerprint: stat`, the default) or its sha256 (`fingerprint: content`), and a synth
  source's image collection its files' names, sizes and mtimes. Same files, untouched since (same mtimes): the
  same fingerprint then and now; the computation is unchanged (the demo's evaluations at 3ae9798 and ca3bff3
  are equal to the last digit). Data copied since (new mtimes) cannot be proven equal this way: re-run.
- Stores from before the model renames (42ccf09 and older: `lightstereo-s` was today's `corr2d-s`) get no scheme:
  the training changed too (the demo's SF baseline evaluates differently at 42ccf09 and 3ae9798), so their
  results are an earlier plan's.
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from orchestrator.planning.graph import KEY_SCHEME, Plan, content_key
from orchestrator.planning.plan import dataset_identity
from orchestrator.planning.segments import SEGMENTED_KINDS, evaluations_of, segment_key


def mtime_fingerprint(dataset, mode: str) -> str:
    """A dataset's fingerprint as releases up to ca3bff3 took it (`stat`: path, size, mtime_ns; `content`: the
    sha256 of every file)."""
    from stereo.datasets.base import file_sha256
    h = hashlib.sha256(f"{dataset.family.id}\0{mode}".encode())
    for files in dataset.files:
        h.update(files.name.encode())
        for path in files.paths():
            try:
                rel = os.path.relpath(path, dataset.root)
                st = os.stat(path)
            except (OSError, ValueError):
                h.update(f"\0{path}\0-1".encode())
                continue
            token = st.st_mtime_ns if mode == "stat" else file_sha256(path)
            h.update(f"\0{rel}\0{st.st_size}\0{token}".encode())
    return h.hexdigest()[:16]


def mtime_collection_fingerprint(images_dir, depth_dir=None) -> str:
    """A synth source's collection fingerprint as releases up to ca3bff3 took it (names, sizes, mtimes)."""
    from stereo.pseudo.synth import list_images
    h = hashlib.sha256()
    for name, path in list_images(images_dir):
        st = path.stat()
        h.update(f"i\0{name}\0{path.suffix}\0{st.st_size}\0{st.st_mtime_ns}\0".encode())
    if depth_dir is not None and Path(depth_dir).is_dir():
        root = Path(depth_dir)
        for path in sorted(p for p in root.rglob("*") if p.is_file() and not p.name.startswith(".")):
            st = path.stat()
            h.update(f"d\0{path.relative_to(root).as_posix()}\0{st.st_size}\0{st.st_mtime_ns}\0".encode())
    return h.hexdigest()[:16]


def _mtime_dataset(ds) -> str | None:
    mode = {"sample": "stat", "content": "content"}.get(ds.fingerprint)
    return None if mode is None else mtime_fingerprint(ds.build(), mode)   # `full` did not exist then


def _mtime_collection(ds) -> str | None:
    return mtime_collection_fingerprint(ds.synth["images_dir"], ds.synth.get("depth_dir"))


@dataclass(frozen=True)
class EarlierScheme:
    """How an earlier release derived keys: its fingerprint of a configured dataset, and of a synth collection
    (None: the release had no counterpart, the node has no earlier key)."""

    name: str
    release: str
    fingerprint: Callable[[object], str | None]
    collection: Callable[[object], str | None]


SCHEMES = (EarlierScheme("mtime-fingerprints", "up to ca3bff3 (store schema 2)", _mtime_dataset, _mtime_collection),)


def fingerprinted(config) -> dict[str, object]:
    """{fingerprint: configured dataset} of the datasets the loaded configuration has fingerprinted, and
    {collection fingerprint: dataset} of its synth sources."""
    out = {}
    for ds in config.all_datasets():
        if ds.synth:
            from stereo.pseudo.synth import collection_fingerprint
            out[collection_fingerprint(ds.synth["images_dir"], ds.synth.get("depth_dir"))] = ds
        else:
            taken = config.fingerprints.get(dataset_identity(ds))
            if isinstance(taken, tuple):
                out[taken[0]] = ds
    return out


class _Rederive:
    """Earlier keys of a plan's nodes under one scheme (fingerprints taken once per dataset)."""

    def __init__(self, config, plan: Plan, scheme: EarlierScheme):
        self.config, self.plan, self.scheme = config, plan, scheme
        self.datasets = fingerprinted(config)
        self.keys: dict[str, str | None] = {}

    def _print(self, kind: str, value: str) -> str | None:
        """The scheme's fingerprint of the dataset whose current one is `value`, taken once per loaded
        configuration (kept beside its current fingerprints)."""
        ds = self.datasets[value]
        memo = f"earlier:{self.scheme.name}:{kind}:{dataset_identity(ds)}"
        if memo not in self.config.fingerprints:
            take = self.scheme.fingerprint if kind == "fingerprint" else self.scheme.collection
            self.config.fingerprints[memo] = take(ds)
        return self.config.fingerprints[memo]

    def _rewrite(self, value, field: str | None = None):
        if isinstance(value, dict):
            out = {}
            for k, v in value.items():
                new = self._rewrite(v, k)
                if new is None and v is not None:
                    return None
                out[k] = new
            return out
        if isinstance(value, list):
            out = [self._rewrite(v) for v in value]
            return None if any(n is None and v is not None for n, v in zip(out, value)) else out
        if isinstance(value, str):
            if field in ("fingerprint", "collection") and value in self.datasets:
                return self._print(field, value)
            if value in self.plan.nodes:
                return self.key(value)
        return value

    def inputs_key(self, inputs: dict) -> str | None:
        """The key a node with these (current) inputs had under the scheme (None: none)."""
        earlier = self._rewrite(inputs)
        return None if earlier is None else content_key(earlier)

    def key(self, key: str) -> str | None:
        """The key `key`'s node had under the scheme (None: none)."""
        if key not in self.keys:
            self.keys[key] = None                      # (a reference cycle, were there one, ends here)
            node = self.plan.nodes[key]
            if node.inputs is not None:
                self.keys[key] = self.inputs_key(node.inputs)
        return self.keys[key]


def stored_segments(store, derive: _Rederive) -> dict[str, str]:
    """{earlier key: current key} of the stored done segments (and their evaluations) of the plan's trainings that
    the plan does not hold: a halving run's pauses, planned again only by the command that continues them. A
    segment's key derives from its model's key and its iteration, its evaluations' from the model's evaluations'
    inputs and the iteration (orchestrator.planning.segments), so both are re-derived from the planned model."""
    plan = derive.plan
    models = {}
    for node in plan:
        if node.kind in SEGMENTED_KINDS:
            old = derive.key(node.key)
            if old is not None and old != node.key:
                models[old] = node.key
    if not models:
        return {}
    out: dict[str, str] = {}
    for row in store.earlier_segments():
        old_model, n = row.spec.get("segment_of"), row.spec.get("stop_at")
        if old_model not in models or row.key in plan.nodes or n is None or row.key != segment_key(old_model, n):
            continue
        model = models[old_model]
        out[row.key] = segment_key(model, n)
        for ev in evaluations_of(plan, model):
            if ev.inputs is not None:
                inputs = dict(ev.inputs, iteration=int(n))
                old = derive.inputs_key(inputs)
                if old is not None:
                    out[old] = content_key(inputs)
    return out


def earlier_keys(config, plan: Plan, scheme: EarlierScheme, keys) -> dict[str, str]:
    """{earlier key: current key} of the planned `keys` whose key the scheme derives differently."""
    return _earlier(_Rederive(config, plan, scheme), keys)


def _earlier(derive: _Rederive, keys) -> dict[str, str]:
    out = {}
    for key in keys:
        old = derive.key(key)
        if old is not None and old != key:
            out[old] = key
    return out


def adopt_earlier(store, config, plan: Plan) -> dict[str, int]:
    """Move stored done nodes whose earlier key (under each scheme) is a planned node's to the planned key.
    Returns {scheme name: nodes moved}; nothing is computed while the store holds no node from before key schemes."""
    from orchestrator.store import DONE
    if not len(plan) or store.earlier_candidates() == 0:
        return {}
    states = store.states(list(plan.nodes))
    wanted = [k for k in plan.nodes if states.get(k) != DONE]
    moved: dict[str, int] = {}
    for scheme in SCHEMES:
        if not wanted:
            break
        derive = _Rederive(config, plan, scheme)
        mapping = _earlier(derive, wanted)
        mapping.update(stored_segments(store, derive))
        found = store.states(list(mapping))
        done = {old: new for old, new in mapping.items() if found.get(old) == DONE}
        if done:
            pairs = store.rekey(done, scheme.name, KEY_SCHEME, references=mapping)
            if pairs:
                moved[scheme.name] = len(pairs)
                wanted = [k for k in wanted if k not in set(pairs.values())]
    return moved
