"""The store URL: `store:` in the configuration (a URL, or `{url | url_file, retry_seconds}`), overridden by
$STEREO_STORE_URL and then by `--store`. Every URL met is registered so that its password is masked."""
from __future__ import annotations

import os

from orchestrator.config.keys import Key, Section
from orchestrator.config.reader import Reader
from orchestrator.secrets import register_url

STORE_URL_ENV = "STEREO_STORE_URL"

STORE = Section("The result store, with its password kept out of this file.", {
    "url": Key("SQLAlchemy URL (sqlite:///FILE, postgresql://...)", "string", nullable=True),
    "url_file": Key("a file holding the URL (relative to this file)", "string", nullable=True),
    "retry_seconds": Key("how long an unreachable store is retried", "number", schema={"exclusiveMinimum": 0}),
}, rules=({"not": {"required": ["url", "url_file"]}},))


def parse_store(r: Reader, store) -> tuple[str | None, float]:
    """`store: URL` or `store: {url | url_file, retry_seconds}` → (URL or None, retry seconds). A password
    is best kept out of the configuration: in the file `url_file` names, or in $STEREO_STORE_URL."""
    if store is None or isinstance(store, str):
        url = None if store is None else r.string(store, ("store",))
        register_url(url)
        return url, 60.0
    v = r.section(store, ("store",), STORE)
    if v.get("url") is not None and v.get("url_file") is not None:
        r.fail(("store",), "give store.url or store.url_file, not both")
    url = None if v.get("url") is None else r.string(v["url"], ("store", "url"))
    if v.get("url_file") is not None:
        where = r.path(v["url_file"], ("store", "url_file"))
        try:
            url = where.read_text().strip()
        except OSError as exc:
            r.fail(("store", "url_file"), f"cannot read {where}: {exc.strerror or exc}")
        if not url:
            r.fail(("store", "url_file"), f"{where} is empty (it should hold the store URL)")
    register_url(url)
    retry = r.number(v.get("retry_seconds", 60.0), ("store", "retry_seconds"), positive=True)
    return url, retry


def command_line_store(given: str | None) -> str | None:
    """The URL that replaces the configuration's store block: `--store` (`given`), else $STEREO_STORE_URL,
    else None (registered, so that its password is masked)."""
    url = given if given is not None else (os.environ.get(STORE_URL_ENV) or None)
    if url is not None:
        register_url(url)
    return url
