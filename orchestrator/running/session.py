"""What a command's run starts from: the store the configuration names and the experiment row it runs under
(the configuration kept as data, its store password masked)."""
from __future__ import annotations

import json

from orchestrator.secrets import mask_url
from orchestrator.store import Store


def open_store(config, create: bool = True) -> Store:
    """The store the configuration (or --store / --results) names."""
    return Store(config.store, create=create, retry_seconds=config.store_retry_seconds)


def register_experiment(store: Store, config) -> int:
    """Record (or refresh) the experiment row: name, protocol, benchmark order and the configuration as data."""
    raw = json.loads(json.dumps(config.raw, default=str)) if config.raw else {}
    if isinstance(raw.get("store"), str):   # the row keeps no password (nor where its file is)
        raw["store"] = mask_url(raw["store"])
    elif isinstance(raw.get("store"), dict) and raw["store"].get("url"):
        raw["store"] = dict(raw["store"], url=mask_url(raw["store"]["url"]))
    return store.upsert_experiment(config.name, config.protocol, [b.benchmark for b in config.benchmarks], raw)
