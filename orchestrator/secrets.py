"""Store passwords are never shown: URLs are masked for display, and every text the program prints can be
passed through `redact`, which replaces each password this process has seen.

Why a registry: a password reaches many outputs (error messages of the database driver, `--json` objects,
status lines) written by different modules; registering it once where the URL is read lets the output funnels
(`emit_json`, the CLI's error printer) scrub it whatever text carries it.
"""
from __future__ import annotations

import re
from urllib.parse import quote, unquote

MASK = "***"
_SECRETS: set[str] = set()
_URL_PASSWORD = re.compile(r"(?P<head>[a-zA-Z][a-zA-Z0-9+.\-]*://[^:/@\s]*:)(?P<password>[^@\s]*)(?P<tail>@)")


def url_password(url: str) -> str | None:
    """The password inside a database URL (decoded), or None."""
    match = _URL_PASSWORD.search(url or "")
    return unquote(match.group("password")) if match and match.group("password") else None


def register_url(url: str | None) -> None:
    """Remember the password of `url` (if any) so that `redact` removes it from any later text."""
    password = url_password(url or "")
    if password and len(password) >= 3:  # shorter ones would mangle ordinary words (the URL form is masked anyway)
        _SECRETS.update({password, quote(password, safe="")})


def forget_passwords() -> None:
    """Start a new command with an empty registry: one command's store password must not mangle the output of
    the next command run in the same process (tests and notebooks call `orchestrator.cli.main` repeatedly)."""
    _SECRETS.clear()


def mask_url(url: str | None) -> str | None:
    """`url` with its password replaced by ***, for display and for the experiment row."""
    if url is None:
        return None
    register_url(url)
    return _URL_PASSWORD.sub(lambda m: m.group("head") + MASK + m.group("tail"), url)


def redact(text: str) -> str:
    """`text` with every registered password (and any URL password) replaced by ***."""
    if not text:
        return text
    text = _URL_PASSWORD.sub(lambda m: m.group("head") + MASK + m.group("tail"), text)
    for secret in sorted(_SECRETS, key=len, reverse=True):
        text = text.replace(secret, MASK)
    return text
