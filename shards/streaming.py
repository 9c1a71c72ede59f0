"""Shards -> raw webdataset samples, from a local path or a URL, retried and read ahead.

The stage every reader of the project uses in place of webdataset's ``tarfile_to_samples``; it
yields the same raw dicts (``__key__``, ``__url__``, ``<member>``: bytes), grouped by webdataset's
own tar iterators, for local paths and for every location :mod:`shards.remote` opens (``http(s)``
with the standard library, other schemes through fsspec).

- **Retries**: when a remote shard's connection drops or stalls mid-shard, the shard is opened again
  after a backoff (:class:`~shards.remote.RetryPolicy`) and read from its start, and the samples
  already yielded are passed over (checked by key), so the stream sees every sample exactly once, in
  order, as from a clean read. A shard that stays unreachable, or that comes back with other
  samples, is a :class:`~datatools.errors.DataError` naming it, never a silent skip.
- **Read-ahead**: a remote shard is streamed by a background thread into a bounded buffer, and the
  next shard's thread starts while the current one is decoded, so the network and the decoding
  overlap. Nothing is written to disk, and at most two shards' buffers are held.
"""

from __future__ import annotations

import io
import queue
import tarfile
import threading
import time
from collections.abc import Iterable, Iterator
from typing import Optional

from datatools.errors import DataError
from shards.remote import RetryPolicy, fail_read, is_transient, is_url, open_location, redact

__all__ = ["tar_samples", "ReadAhead", "READ_AHEAD_BYTES"]

READ_AHEAD_BYTES = 64 << 20
"""Bytes of a remote shard buffered ahead of the reader (per shard: the current one and the next)."""
_CHUNK = 1 << 20


class ReadAhead(io.RawIOBase):
    """A read-only stream filled by a background thread that reads ``location`` ahead into memory.

    At most ``limit`` bytes wait in the buffer; a transport error reaches the reader where it
    happened in the byte stream. :meth:`close` stops the thread.
    """

    def __init__(self, location: str, timeout_s: float, limit: int = READ_AHEAD_BYTES) -> None:
        super().__init__()
        self._queue: queue.Queue = queue.Queue(maxsize=max(limit // _CHUNK, 1))
        self._stop = threading.Event()
        self._pending = memoryview(b"")
        self._done = False
        self._thread = threading.Thread(target=self._fill, args=(location, timeout_s), daemon=True,
                                        name=f"read-ahead {redact(location)}")
        self._thread.start()

    def _fill(self, location: str, timeout_s: float) -> None:
        try:
            with open_location(location, timeout_s) as f:
                while not self._stop.is_set():
                    chunk = f.read(_CHUNK)
                    if not self._put(chunk) or not chunk:
                        return
        except BaseException as exc:  # handed to the reader, who decides
            self._put(exc)

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        while not self._pending:
            if self._done:
                return 0
            item = self._queue.get()
            if isinstance(item, BaseException):
                self._done = True
                raise item
            if not item:
                self._done = True
                return 0
            self._pending = memoryview(item)
        n = min(len(buffer), len(self._pending))
        buffer[:n] = self._pending[:n]
        self._pending = self._pending[n:]
        return n

    def close(self) -> None:
        self._stop.set()
        super().close()


def _open(url: str, policy: RetryPolicy, prefetch: bool):
    if not is_url(url):
        return open_location(url)
    if prefetch:
        return io.BufferedReader(ReadAhead(url, policy.timeout_s), _CHUNK)
    return open_location(url, policy.timeout_s)


def _samples_of(url: str, stream) -> Iterator[dict]:
    """The raw samples of one opened shard, grouped as webdataset groups them."""
    import webdataset as wds

    source = [{"url": redact(url), "stream": stream}]
    return wds.tariterators.group_by_keys(wds.tariterators.tar_file_expander(source))


def _shard_samples(url: str, policy: RetryPolicy, opened: Optional[io.BufferedIOBase],
                   prefetch: bool) -> Iterator[dict]:
    """One shard's raw samples, each once, retrying a dropped connection from the shard's start."""
    yielded: list[str] = []
    failures = 0
    stream = opened
    while True:
        try:
            if stream is None:
                stream = _open(url, policy, prefetch)
            seen = 0
            for raw in _samples_of(url, stream):
                if seen < len(yielded):
                    if raw.get("__key__") != yielded[seen]:
                        raise DataError(f"read again after a dropped connection, the shard has sample "
                                        f"{raw.get('__key__')!r} at position {seen}, where it had "
                                        f"{yielded[seen]!r} (the shard changed while it was read)",
                                        redact(url), str(raw.get("__key__")), kind="corrupt_shard")
                    seen += 1
                    continue
                seen += 1
                yielded.append(str(raw.get("__key__")))
                yield raw
            if seen < len(yielded):
                raise DataError(f"read again after a dropped connection, the shard ends after {seen} samples, "
                                f"{len(yielded)} were read before", redact(url), kind="corrupt_shard")
            return
        except DataError:
            raise
        except Exception as exc:  # the transport's and tarfile's own types: classified here
            failures += 1
            if not (is_url(url) and is_transient(exc) and failures < policy.attempts):
                if is_url(url) and not isinstance(exc, tarfile.TarError):
                    raise fail_read(url, exc, failures) from exc  # missing, refused, or out of tries
                raise DataError(f"shard cannot be read ({type(exc).__name__}: {exc})", redact(url),
                                yielded[-1] if yielded else None, kind="corrupt_shard") from exc
            time.sleep(policy.delay(failures))
        finally:
            if stream is not None:
                stream.close()
            stream = None


def tar_samples(shards: Iterable[dict], policy: Optional[RetryPolicy] = None,
                prefetch: bool = True) -> Iterator[dict]:
    """Stage: shard dicts (``{"url": location}``, as ``webdataset.SimpleShardList`` yields them) ->
    raw samples, in shard order.

    Args:
        shards: the shards to read, possibly endless (a resampled stream).
        policy: retries for remote shards (default: :meth:`RetryPolicy.from_env`).
        prefetch: open and buffer the next remote shard while the current one is read.
    Raises:
        DataError: a shard that is missing, unreadable (after the retries, for a remote one) or not a
            tar; it names the shard and the last sample read from it.
    """
    policy = policy or RetryPolicy.from_env()
    it = iter(shards)
    current = next(it, None)
    opened = None  # the read-ahead stream started for ``current`` while the shard before it was read
    while current is not None:
        url = str(current["url"])
        following = next(it, None)
        ahead = _read_ahead(following, policy) if prefetch else None
        try:
            yield from _shard_samples(url, policy, opened, prefetch)
        except BaseException:
            if ahead is not None:
                ahead.close()
            raise
        current, opened = following, ahead


def _read_ahead(shard: Optional[dict], policy: RetryPolicy) -> Optional[io.BufferedIOBase]:
    """A stream that starts reading ``shard`` now, when it is remote (None otherwise)."""
    if shard is None or not is_url(shard["url"]):
        return None
    return _open(str(shard["url"]), policy, True)
