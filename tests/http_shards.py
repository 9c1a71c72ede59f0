"""A real HTTP server on 127.0.0.1 over a shard folder, for the remote-reading tests.

``http.server``'s own file handler, plus what shard reading needs and what a network does: byte
ranges (``Range: bytes=a-b``, answered 206, as object stores answer them), and faults on demand: a
connection cut after N bytes of a shard, a stall (the body stops and the socket stays open), or a
server that answers every shard request with 503. Every request is logged, so a test can see what
the reader asked for.
"""

from __future__ import annotations

import re
import shutil
import socket
import threading
import time
from dataclasses import dataclass, field
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Optional


@dataclass
class Faults:
    """What goes wrong, per shard (``*.tar``) path.

    Attributes:
        cut_after: end the connection after this many body bytes ...
        cut_requests: ... on each of the first this many GETs of each shard (1: the first only).
        stall_after: send this many body bytes, then hold the connection open without sending more.
        stall_s: how long a stall lasts before the server gives up on the connection.
        always_503: answer every shard request ``503 Service Unavailable``.
    """

    cut_after: Optional[int] = None
    cut_requests: int = 1
    stall_after: Optional[int] = None
    stall_s: float = 5.0
    always_503: bool = False
    gets: dict = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def count_get(self, path: str) -> int:
        """This GET's 0-based number among the GETs of ``path``."""
        with self.lock:
            n = self.gets.get(path, 0)
            self.gets[path] = n + 1
            return n


class _Handler(SimpleHTTPRequestHandler):
    """Files under the server's folder, with byte ranges and the server's :class:`Faults`."""

    def log_message(self, format: str, *args) -> None:  # noqa: A002 (the base class's name)
        pass  # requests are recorded in ``server.log`` instead

    def do_HEAD(self) -> None:
        self._serve(body=False)

    def do_GET(self) -> None:
        self._serve(body=True)

    def _serve(self, body: bool) -> None:
        faults: Faults = self.server.faults
        path = Path(self.translate_path(self.path))
        shard = path.suffix == ".tar"
        n = faults.count_get(self.path) if body and shard else 0
        self.server.log.append((self.command, self.path, self.headers.get("Range"),
                                self.headers.get("Authorization")))
        if shard and faults.always_503:
            self.send_error(503)
            return
        if not path.is_file():
            self.send_error(404)
            return
        size = path.stat().st_size
        start, end = 0, size - 1
        ranged = self.headers.get("Range")
        if ranged:
            m = re.fullmatch(r"bytes=(\d+)-(\d*)", ranged.strip())
            if m is None:
                self.send_error(416)
                return
            start = int(m.group(1))
            end = min(int(m.group(2)), size - 1) if m.group(2) else size - 1
        length = end - start + 1
        self.send_response(206 if ranged else 200)
        self.send_header("Content-Length", str(length))
        self.send_header("Content-Type", "application/octet-stream")
        if ranged:
            self.send_header("Content-Range", f"bytes {start}-{end}/{size}")
        self.end_headers()
        if not body:
            return
        limit = length
        cut = shard and faults.cut_after is not None and n < faults.cut_requests
        stall = shard and faults.stall_after is not None and n < faults.cut_requests
        if cut:
            limit = min(limit, faults.cut_after)
        if stall:
            limit = min(limit, faults.stall_after)
        with open(path, "rb") as f:
            f.seek(start)
            self.wfile.write(f.read(limit))
        self.wfile.flush()
        if stall:
            time.sleep(faults.stall_s)
        if cut or stall:
            self.close_connection = True
            try:
                self.connection.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass


class ShardServer:
    """``with ShardServer(folder) as server: server.url`` serves ``folder`` at ``http://127.0.0.1:<port>/``."""

    def __init__(self, folder: Path, faults: Optional[Faults] = None) -> None:
        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), partial(_Handler, directory=str(folder)))
        self.httpd.daemon_threads = True
        self.httpd.faults = faults or Faults()
        self.httpd.log = []
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        return f"http://{host}:{port}"

    @property
    def log(self) -> list[tuple]:
        """``(method, path, Range header, Authorization header)`` per request, in order."""
        return self.httpd.log

    def gets(self, suffix: str = ".tar") -> list[str]:
        """The paths of the GETs whose path ends in ``suffix``."""
        return [p for m, p, *_ in self.log if m == "GET" and p.endswith(suffix)]

    def __enter__(self) -> ShardServer:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


def served_shards(base: Path) -> Path:
    """The small shard folder the remote tests serve (3 scenes x 3 keyframes, 3 shards), built once per session."""
    import train_data

    return train_data.build_shards(base / "remote_shards", scenes=3, samples=3, maxcount=3)


def copy_with_flipped_byte(folder: Path, out: Path, shard: str, at: int) -> Path:
    """A copy of a shard folder whose ``shard`` has the byte at offset ``at`` inverted."""
    shutil.copytree(folder, out)
    data = bytearray((out / shard).read_bytes())
    data[at] ^= 0xFF
    (out / shard).write_bytes(bytes(data))
    return out
