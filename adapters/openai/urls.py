"""The server URL checks: a base URL must be http(s), and is printed and recorded without user name or
password (``redact_url``: the client's messages, the config's errors, a result's provenance)."""

from __future__ import annotations

from urllib.parse import urlsplit, urlunsplit

from hsgon_local.config.adapter_registry import ConfigError


def check_url(url: str | None) -> None:
    if url is None:
        return
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.netloc:
        raise ConfigError(f"--base-url must be an http(s) URL like http://127.0.0.1:8080/v1, got {redact_url(url)!r}")


def redact_url(url: str | None) -> str | None:
    """The URL without user name or password (what is printed and recorded anywhere)."""
    if url is None:
        return None
    try:
        parts = urlsplit(url)
    except ValueError:
        return "<unparseable URL>"
    if "@" not in parts.netloc:
        return url
    host = parts.netloc.rsplit("@", 1)[1]
    return urlunsplit((parts.scheme, host, parts.path, parts.query, parts.fragment))
