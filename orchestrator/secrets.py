"""Store passwords are never shown: URLs are masked for display, and every text the program prints passes
through `redact`, which masks the userinfo password of anything URL-shaped and every piece (of 4 characters or
more) of each password this process has seen.

Why a registry: a password reaches many outputs (error messages of the database driver, `--json` objects,
status lines, YAML errors, tracebacks) written by different modules; registering it once where the URL is read
lets the output funnels scrub it whatever text carries it. The command line installs `RedactingStream` on
stdout and stderr for the whole command, so no print in any module can miss it.

Why pieces: some sources cut a value before showing it. PyYAML's error context shows
`alice:S3cr ... ` and `... lice:S3cretPW@127`: neither holds the whole password. A piece is masked where it
stands as a token of its own (no letter, digit or underscore right before or after it), which is how a cut
looks; the whole password is masked wherever it appears.
"""
from __future__ import annotations

import re
from urllib.parse import quote, unquote

MASK = "***"
PIECE = 4              # the shortest piece of a password that is masked on its own
_SECRETS: set[str] = set()
# userinfo ends at the last @ before the host (as URL parsers read it): a password may hold an unencoded @ or :
_URL_PASSWORD = re.compile(r"(?P<head>[a-zA-Z][a-zA-Z0-9+.\-]*://[^:/@\s'\"]*:)(?P<password>[^/\s'\"]*)(?P<tail>@)")
_pieces_cache: dict[frozenset, re.Pattern | None] = {}


def url_password(url: str) -> str | None:
    """The password inside a database URL (decoded), or None."""
    match = _URL_PASSWORD.search(url or "")
    return unquote(match.group("password")) if match and match.group("password") else None


def register_password(password: str | None) -> None:
    """Remember `password` (and its URL-encoded form) so that `redact` removes it from any later text."""
    if password and len(password) >= 3 and password != MASK:  # shorter ones would mangle ordinary words
        _SECRETS.update({password, quote(password, safe="")})


def register_url(url: str | None) -> None:
    """Remember the password of `url` (if any) so that `redact` removes it from any later text."""
    register_text(url)


def register_text(text: str | None) -> None:
    """Remember the password of every URL-shaped part of `text`: for values that may never parse (a bad
    `--set` value, a mangled URL file), whose pieces later show up in error messages."""
    for match in _URL_PASSWORD.finditer(text or ""):
        raw = match.group("password")
        if raw and raw != MASK:
            register_password(unquote(raw))
            if raw != unquote(raw):
                register_password(raw)


def forget_passwords() -> None:
    """Start a new command with an empty registry: one command's store password must not mangle the output of
    the next command run in the same process (tests and notebooks call `orchestrator.cli.main` repeatedly)."""
    _SECRETS.clear()
    _pieces_cache.clear()


def mask_url(url: str | None) -> str | None:
    """`url` with its password replaced by ***, for display and for the experiment row."""
    if url is None:
        return None
    register_url(url)
    return _URL_PASSWORD.sub(lambda m: m.group("head") + MASK + m.group("tail"), url)


def _pieces_pattern() -> re.Pattern | None:
    """One pattern for the start of any piece of any registered password: its 4-character windows, standing
    at the start of a token (the scan in `_mask_pieces` then extends each hit as far as the password goes)."""
    key = frozenset(_SECRETS)
    if key not in _pieces_cache:
        grams = {s[i:i + PIECE] for s in _SECRETS if len(s) >= PIECE for i in range(len(s) - PIECE + 1)}
        _pieces_cache.clear()
        _pieces_cache[key] = (re.compile(r"(?<!\w)(?:" + "|".join(map(re.escape, sorted(grams))) + ")")
                              if grams else None)
    return _pieces_cache[key]


def _mask_pieces(text: str) -> str:
    pattern = _pieces_pattern()
    if pattern is None:
        return text
    out, pos = [], 0
    for match in pattern.finditer(text):
        start = match.start()
        if start < pos:
            continue
        end = None  # the longest piece of a password from `start` that ends a token
        for secret in _SECRETS:
            stop = start + PIECE
            while stop <= len(text) and text[start:stop] in secret:
                if stop == len(text) or not (text[stop].isalnum() or text[stop] == "_"):
                    end = stop if end is None else max(end, stop)
                stop += 1
        if end is not None:
            out.append(text[pos:start] + MASK)
            pos = end
    return "".join(out) + text[pos:] if out else text


def redact(text: str) -> str:
    """`text` with the password of every URL in it, every registered password and every piece of one (4
    characters or more, standing as its own token) replaced by ***."""
    if not text or not isinstance(text, str):
        return text
    register_text(text)
    text = _URL_PASSWORD.sub(lambda m: m.group("head") + MASK + m.group("tail"), text)
    for secret in sorted(_SECRETS, key=len, reverse=True):
        text = text.replace(secret, MASK)
    return _mask_pieces(text)


class RedactingStream:
    """A text stream that redacts every write before passing it on (the command line wraps stdout and stderr
    in one for the whole command: tracebacks, warnings and every module's prints included)."""

    def __init__(self, stream):
        self._stream = stream

    def write(self, text):
        return self._stream.write(redact(text) if _SECRETS or "://" in text else text)

    def writelines(self, lines):
        for line in lines:
            self.write(line)

    def __getattr__(self, name):
        return getattr(self._stream, name)
