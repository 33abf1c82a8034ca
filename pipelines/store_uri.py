"""Checks of a tracking URI made before anything is written: a store MLflow knows, a
database driver that is installed, a server that answers."""

from __future__ import annotations

import os
import re
import urllib.error
import urllib.request

from doeflow.errors import ConfigError, TrackingError

__all__ = ["STORE_SCHEMES", "check_uri", "check_server"]

STORE_SCHEMES = ("sqlite", "postgresql", "mysql", "mssql", "http", "https", "file", "databricks", "databricks-uc", "uc")


def _field(tracking_uri: str) -> str:
    """Where the URI came from, for an error's first words."""
    return "MLFLOW_TRACKING_URI" if os.environ.get("MLFLOW_TRACKING_URI") == tracking_uri else "--tracking-uri"


def check_uri(tracking_uri: str) -> None:
    """Raise :class:`ConfigError` for a URI of no store MLflow knows (before anything is simulated)."""
    scheme, separator, _ = tracking_uri.partition(":")
    if not separator or len(scheme) < 2 or not re.fullmatch(r"[A-Za-z][A-Za-z0-9+.-]*", scheme):
        return  # a path (a file store), or a Windows drive letter
    if scheme.split("+", 1)[0].lower() not in STORE_SCHEMES:
        raise ConfigError(f"{_field(tracking_uri)}: unknown store scheme {scheme!r} in {tracking_uri!r}; valid: {', '.join(STORE_SCHEMES)}")


def _check_driver(tracking_uri: str) -> None:
    """A database store's Python driver must be importable: else the tracking process would
    find out only once the study has started.  (SQLite's is Python's own.)"""
    scheme = tracking_uri.partition(":")[0].lower()
    if scheme.split("+", 1)[0] not in ("postgresql", "mysql", "mssql"):
        return
    field = _field(tracking_uri)
    from sqlalchemy.engine.url import make_url
    from sqlalchemy.exc import ArgumentError, NoSuchModuleError

    try:
        dialect = make_url(tracking_uri).get_dialect()
    except NoSuchModuleError:
        raise ConfigError(f"{field}: no database driver {scheme!r} is known to SQLAlchemy") from None
    except ArgumentError as exc:
        raise ConfigError(f"{field}: {exc}") from None
    try:
        dialect.import_dbapi()
    except ImportError as exc:
        raise TrackingError(f"{field}: the {scheme} store needs the Python driver {dialect.driver!r}, which is not "
                            f"installed ({exc}); install it, or name another with {scheme.split('+')[0]}+DRIVER://"
                            ) from None


def check_server(tracking_uri: str) -> None:
    """Raise :class:`ConfigError` for a URI of no known store (:func:`check_uri`) or database
    driver, and :class:`TrackingError` when a database store's driver is not installed or
    ``tracking_uri`` is a server that does not answer ``/health``."""
    check_uri(tracking_uri)
    _check_driver(tracking_uri)
    if not tracking_uri.startswith(("http://", "https://")):
        return
    url = tracking_uri.rstrip("/") + "/health"
    try:
        with urllib.request.urlopen(url, timeout=5) as response:
            if response.status >= 400:
                raise TrackingError(f"tracking server {tracking_uri} answered {response.status}")
    except (urllib.error.URLError, OSError) as exc:
        reason = getattr(exc, "reason", exc)
        raise TrackingError(f"tracking server {tracking_uri} is unreachable ({reason})") from None
