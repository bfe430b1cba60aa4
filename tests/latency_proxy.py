"""A TCP relay that delays traffic, for machines whose kernel has no ``tc netem``.

Each direction of each connection is delivered ``delay_s`` after it was read, in order.
``loss`` is emulated as TCP shows it to the application: with that probability a chunk
waits one more retransmission timeout (``RTO_S``), and everything behind it waits too
(head-of-line blocking). Both can be changed while traffic flows.
"""

from __future__ import annotations

import contextlib
import random
import socket
import threading
import time
from collections import deque

RTO_S = 0.2
"""Linux's minimum TCP retransmission timeout."""


class LatencyProxy:
    """Listens on ``listen`` and relays every connection to ``upstream``."""

    def __init__(self, listen: tuple[str, int], upstream: tuple[str, int], seed: int = 0) -> None:
        self.upstream = upstream
        self.delay_s = 0.0
        self.loss = 0.0
        self._rng = random.Random(seed)
        self._server = socket.create_server(listen, reuse_port=False)
        self._closed = threading.Event()
        self._sockets: list[socket.socket] = [self._server]
        threading.Thread(target=self._accept, daemon=True).start()

    @property
    def port(self) -> int:
        """The port it listens on."""
        return self._server.getsockname()[1]

    def close(self) -> None:
        """Stop relaying and close every connection."""
        self._closed.set()
        for sock in self._sockets:
            with contextlib.suppress(OSError):
                sock.close()

    def _accept(self) -> None:
        while not self._closed.is_set():
            try:
                client, _ = self._server.accept()
            except OSError:
                return
            try:
                server = socket.create_connection(self.upstream, timeout=5.0)
                server.settimeout(None)
            except OSError:  # the upstream is down (a restart): the client will retry
                client.close()
                continue
            self._sockets += [client, server]
            for src, dst in ((client, server), (server, client)):
                self._pipe(src, dst)

    def _pipe(self, src: socket.socket, dst: socket.socket) -> None:
        pending: deque[tuple[float, bytes]] = deque()
        ready = threading.Condition()

        def read() -> None:
            due = 0.0
            while True:
                try:
                    data = src.recv(65536)
                except OSError:
                    data = b""
                with ready:
                    if data:
                        extra = RTO_S if self._rng.random() < self.loss else 0.0
                        due = max(due, time.monotonic() + self.delay_s + extra)
                    pending.append((due, data))
                    ready.notify()
                if not data:
                    return

        def write() -> None:
            while True:
                with ready:
                    while not pending:
                        ready.wait()
                    due, data = pending.popleft()
                time.sleep(max(0.0, due - time.monotonic()))
                try:
                    if not data:
                        dst.shutdown(socket.SHUT_WR)
                        return
                    dst.sendall(data)
                except OSError:
                    return

        threading.Thread(target=read, daemon=True).start()
        threading.Thread(target=write, daemon=True).start()
