"""Shard folders at URLs: naming, opening and retrying reads of ``http(s)://`` and fsspec locations.

A *location* is a local path or a URL. ``http://`` and ``https://`` are read with the standard
library (``urllib``, byte ranges through the ``Range`` header); every other scheme (``s3://``,
``gs://``, ``file://``, ...) goes through fsspec, the optional ``remote`` extra, with the protocol's
own package (``s3fs``, ``gcsfs``, ...). Credentials come from the protocol's standard mechanism: for
HTTP a ``user:password@`` in the URL or the ``~/.netrc`` entry of the host (sent as basic auth), for
fsspec protocols their environment variables and config files. Nothing here stores them, and every
message names a location through :func:`redact`, which drops them.

Reads are retried on transient faults (a refused, dropped or stalled connection, a short body, HTTP
408 / 429 / 5xx) with exponential backoff, bounded by a :class:`RetryPolicy`; a location that stays
unreachable is a :class:`~datatools.errors.DataError` naming it, after the retries. A missing object
(HTTP 404, ``FileNotFoundError``) is an error at once.
"""

from __future__ import annotations

import base64
import http.client
import io
import os
import socket
import time
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, TypeVar, Union

from datatools.errors import DataError

__all__ = ["RetryPolicy", "TransientReadError", "is_url", "is_http", "redact", "join", "parent",
           "manifest_location", "open_location", "read_bytes", "read_range", "exists", "retrying",
           "is_transient", "fsspec_filesystem"]

Location = Union[str, Path]
T = TypeVar("T")

_ENV = {"attempts": "GAUSSIANAD_READ_ATTEMPTS", "backoff_s": "GAUSSIANAD_READ_BACKOFF",
        "max_backoff_s": "GAUSSIANAD_READ_MAX_BACKOFF", "timeout_s": "GAUSSIANAD_READ_TIMEOUT"}
_TRANSIENT_HTTP = {408, 425, 429, 500, 502, 503, 504}


@dataclass(frozen=True)
class RetryPolicy:
    """How often and how patiently a remote read is tried.

    Attributes:
        attempts: tries per read in all (1: no retry).
        backoff_s: wait before the second try; it doubles for each further try.
        max_backoff_s: the longest wait between two tries.
        timeout_s: a connection that sends nothing for this long counts as dropped (a stall).
    """

    attempts: int = 5
    backoff_s: float = 0.5
    max_backoff_s: float = 8.0
    timeout_s: float = 60.0

    def __post_init__(self) -> None:
        if self.attempts < 1:
            raise ValueError(f"read attempts must be >= 1, got {self.attempts}")
        if self.backoff_s < 0 or self.max_backoff_s < 0 or self.timeout_s <= 0:
            raise ValueError(f"read backoff must be >= 0 and the timeout > 0, got {self.backoff_s}, "
                             f"{self.max_backoff_s}, {self.timeout_s}")

    def delay(self, failures: int) -> float:
        """Seconds to wait after ``failures`` failed tries (1, 2, ...)."""
        return min(self.backoff_s * 2 ** (failures - 1), self.max_backoff_s)

    @property
    def budget_s(self) -> float:
        """The most time spent waiting between tries (timeouts not counted)."""
        return sum(self.delay(i) for i in range(1, self.attempts))

    @classmethod
    def from_env(cls) -> RetryPolicy:
        """The policy the environment sets (``GAUSSIANAD_READ_ATTEMPTS``, ``_BACKOFF``, ``_MAX_BACKOFF``,
        ``_TIMEOUT``; seconds), the defaults otherwise. Environment variables reach every DataLoader
        worker and every ``torchrun`` rank unchanged.

        Raises:
            DataError: a value that is not a number or out of range.
        """
        values: dict = {}
        for field_name, var in _ENV.items():
            text = os.environ.get(var)
            if text is None or not text.strip():
                continue
            try:
                values[field_name] = int(text) if field_name == "attempts" else float(text)
            except ValueError:
                raise DataError(f"{var}={text!r} is not a number", kind="bad_arguments") from None
        try:
            return cls(**values)
        except ValueError as exc:
            raise DataError(str(exc), kind="bad_arguments") from None


class TransientReadError(OSError):
    """A read that may succeed when tried again (short body, dropped or stalled connection)."""


# ------------------------------------------------------------------------------------------ names
def is_url(location: Location) -> bool:
    """True for ``scheme://...`` (http, s3, file, ...), False for a local path or a ``pipe:`` command."""
    text = str(location)
    return "://" in text and not text.startswith("pipe:")


def is_http(location: Location) -> bool:
    return str(location).split("://", 1)[0].lower() in ("http", "https") and is_url(location)


def redact(location: Location) -> str:
    """``location`` fit for a message or a log: without ``user:password@`` and without the query
    (where signed URLs keep their signature)."""
    text = str(location)
    if not is_url(text):
        return text
    parts = urllib.parse.urlsplit(text)
    netloc = parts.netloc.rsplit("@", 1)[-1]
    return urllib.parse.urlunsplit((parts.scheme, netloc, parts.path, "...", "") if parts.query else
                                   (parts.scheme, netloc, parts.path, "", ""))


def join(folder: Location, name: str) -> str:
    """``name`` inside ``folder`` (a shard listed in a manifest, relative to the manifest's folder)."""
    if not is_url(folder):
        return str(Path(folder) / name)
    parts = urllib.parse.urlsplit(str(folder))
    path = parts.path.rstrip("/") + "/" + urllib.parse.quote(name)
    return urllib.parse.urlunsplit((parts.scheme, parts.netloc, path, parts.query, ""))


def parent(location: Location) -> str:
    """The folder holding ``location``."""
    if not is_url(location):
        return str(Path(location).parent)
    parts = urllib.parse.urlsplit(str(location))
    return urllib.parse.urlunsplit((parts.scheme, parts.netloc, parts.path.rstrip("/").rsplit("/", 1)[0],
                                    parts.query, ""))


def manifest_location(location: Location, name: str = "manifest.json") -> str:
    """The manifest a user's ``--manifest`` means: a ``.json`` as given, a folder's ``name`` otherwise.

    A URL is taken as a folder unless its path ends in ``.json`` (a URL cannot be asked whether it is
    a folder); a local path is a folder when it is one on disk."""
    text = str(location)
    if is_url(text):
        path = urllib.parse.urlsplit(text).path
        return text if path.endswith(".json") else join(text, name)
    return str(Path(text) / name) if Path(text).is_dir() else text


# ------------------------------------------------------------------------------------- transport
def fsspec_filesystem(url: str):
    """``(filesystem, path)`` for a non-HTTP URL, through fsspec.

    Raises:
        DataError: fsspec, or the protocol's package, is not installed; the message names the package.
    """
    protocol = url.split("://", 1)[0].lower()
    try:
        import fsspec
    except ImportError:
        raise DataError(f"reading or writing {protocol}:// needs fsspec: pip install 'gaussianad[remote]' "
                        f"(and the {protocol} package fsspec names, e.g. s3fs or gcsfs)", redact(url),
                        kind="missing_dependency") from None
    try:
        return fsspec.core.url_to_fs(url)
    except (ImportError, ValueError) as exc:
        raise DataError(f"fsspec cannot open {protocol}:// here: {exc}", redact(url),
                        kind="missing_dependency") from None


def _http_request(url: str, headers: dict[str, str], method: str = "GET") -> urllib.request.Request:
    parts = urllib.parse.urlsplit(url)
    clean = urllib.parse.urlunsplit((parts.scheme, parts.netloc.rsplit("@", 1)[-1], parts.path, parts.query, ""))
    if parts.username is not None:
        auth = (urllib.parse.unquote(parts.username), urllib.parse.unquote(parts.password or ""))
    else:
        auth = _netrc_auth(parts.hostname or "")
    request = urllib.request.Request(clean, headers=dict(headers), method=method)
    if auth is not None:
        token = base64.b64encode(f"{auth[0]}:{auth[1]}".encode()).decode()
        request.add_header("Authorization", f"Basic {token}")
    return request


def _netrc_auth(host: str) -> Optional[tuple[str, str]]:
    import netrc

    try:
        entry = netrc.netrc().authenticators(host)
    except (OSError, netrc.NetrcParseError):
        return None
    return (entry[0], entry[2] or "") if entry else None


class _HttpBody(io.RawIOBase):
    """An HTTP response body that raises :class:`TransientReadError` when it ends short of its
    ``Content-Length`` (a dropped connection) or the socket stalls past the timeout."""

    def __init__(self, response, url: str) -> None:
        self._response = response
        self._url = url
        length = response.headers.get("Content-Length")
        self._remaining = int(length) if length is not None else None

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        try:
            n = self._response.readinto(buffer)
        except (http.client.HTTPException, OSError) as exc:
            raise TransientReadError(f"connection lost reading {redact(self._url)}: "
                                     f"{type(exc).__name__}: {exc}") from exc
        if n == 0 and self._remaining:
            raise TransientReadError(f"connection closed {self._remaining} bytes before the end of "
                                     f"{redact(self._url)}")
        if self._remaining is not None:
            self._remaining -= n
        return n

    def close(self) -> None:
        self._response.close()
        super().close()


def open_location(location: Location, timeout_s: float = 60.0, offset: int = 0,
                  length: Optional[int] = None) -> io.BufferedIOBase:
    """A binary stream over ``location``'s bytes (from ``offset``, ``length`` of them when given).

    One try, no retry (see :func:`retrying`). Raises the transport's error: ``FileNotFoundError``
    for a missing object, :class:`TransientReadError` / ``OSError`` for a fault worth another try,
    ``urllib.error.HTTPError`` for any other HTTP status.
    """
    text = str(location)
    if not is_url(text):
        return _opened_at(open(text, "rb"), offset, length)
    if is_http(text):
        headers = {}
        if offset or length is not None:
            end = "" if length is None else str(offset + length - 1)
            headers["Range"] = f"bytes={offset}-{end}"
        try:
            response = urllib.request.urlopen(_http_request(text, headers), timeout=timeout_s)
        except urllib.error.HTTPError as exc:
            exc.close()
            if exc.code in (404, 410):
                raise FileNotFoundError(f"{redact(text)}: HTTP {exc.code}") from None
            raise
        if (offset or length is not None) and response.status != 206:
            response.close()
            raise OSError(f"{redact(text)}: the server ignored the byte range (HTTP {response.status})")
        return io.BufferedReader(_HttpBody(response, text), 1 << 20)
    fs, path = fsspec_filesystem(text)
    return _opened_at(fs.open(path, "rb"), offset, length)


def _opened_at(f, offset: int, length: Optional[int]):
    """``f`` from ``offset``; with a ``length``, those bytes read into memory and ``f`` closed."""
    if offset:
        f.seek(offset)
    if length is None:
        return f
    with f:
        return io.BytesIO(f.read(length))


def exists(location: Location, policy: Optional[RetryPolicy] = None) -> bool:
    """True when ``location`` names an existing file or object (an HTTP ``HEAD`` answers 2xx)."""
    text = str(location)
    if not is_url(text):
        return Path(text).is_file()
    policy = policy or RetryPolicy.from_env()
    if is_http(text):
        def head() -> bool:
            try:
                with urllib.request.urlopen(_http_request(text, {}, "HEAD"), timeout=policy.timeout_s):
                    return True
            except urllib.error.HTTPError as exc:
                exc.close()
                if exc.code in _TRANSIENT_HTTP:
                    raise
                return False
        return retrying(text, head, policy)
    fs, path = fsspec_filesystem(text)
    return retrying(text, lambda: bool(fs.isfile(path)), policy)


def is_transient(exc: BaseException) -> bool:
    """Whether a failed read is worth another try."""
    if isinstance(exc, urllib.error.HTTPError):
        return exc.code in _TRANSIENT_HTTP
    if isinstance(exc, (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError)):
        return False
    return isinstance(exc, (TransientReadError, ConnectionError, socket.timeout, TimeoutError,
                            http.client.HTTPException, urllib.error.URLError, OSError))


def retrying(location: Location, attempt: Callable[[], T], policy: Optional[RetryPolicy] = None,
             sleep: Callable[[float], None] = time.sleep) -> T:
    """``attempt()``, tried again after a transient fault as ``policy`` allows.

    Raises:
        DataError: ``location`` is missing (``missing_shards``), or still unreachable after the last
            try (``unreachable``); both name it.
    """
    policy = policy or RetryPolicy.from_env()
    for tries in range(1, policy.attempts + 1):
        try:
            return attempt()
        except DataError:
            raise
        except Exception as exc:  # the transport's own types: classified just below
            if not is_transient(exc) or not is_url(location) or tries == policy.attempts:
                raise fail_read(location, exc, tries) from exc
            sleep(policy.delay(tries))
    raise AssertionError("unreachable")  # the loop returns or raises


def fail_read(location: Location, exc: BaseException, tries: int) -> DataError:
    """The DataError of a read that failed for good, naming ``location`` (credentials removed)."""
    where = redact(location)
    if isinstance(exc, FileNotFoundError):
        return DataError("not found", where, kind="missing_shards")
    reason = f"{type(exc).__name__}: {exc}"
    if isinstance(exc, urllib.error.HTTPError):
        reason = f"HTTP {exc.code} {exc.reason}"
    if tries > 1:
        return DataError(f"unreachable after {tries} tries ({reason})", where, kind="unreachable")
    return DataError(f"cannot be read ({reason})", where, kind="unreachable" if is_url(location) else "corrupt_shard")


def read_bytes(location: Location, policy: Optional[RetryPolicy] = None) -> bytes:
    """Every byte of a small file or object (a manifest), retried as ``policy`` allows."""
    policy = policy or RetryPolicy.from_env()

    def attempt() -> bytes:
        with open_location(location, policy.timeout_s) as f:
            return f.read()
    return retrying(location, attempt, policy)


def read_range(location: Location, offset: int, size: int, policy: Optional[RetryPolicy] = None) -> bytes:
    """``size`` bytes of ``location`` from ``offset`` (one sample of a shard), retried as ``policy`` allows.

    Raises:
        DataError: as :func:`retrying`, or fewer bytes than asked (``corrupt_shard``).
    """
    policy = policy or RetryPolicy.from_env()

    def attempt() -> bytes:
        with open_location(location, policy.timeout_s, offset, size) as f:
            return f.read()
    data = retrying(location, attempt, policy)
    if len(data) != size:
        raise DataError(f"bytes {offset}..{offset + size} asked, {len(data)} read (truncated?)", redact(location),
                        kind="corrupt_shard")
    return data
