"""A short-lived cache of key lookups, so polling stations do not hit the
database for authentication on every request. Revocation takes effect within
`ttl` seconds."""

from __future__ import annotations

import threading
import time


class KeyCache:
    def __init__(self, ttl: float = 5.0, size: int = 1024):
        self.ttl, self.size = ttl, size
        self._d: dict = {}
        self._lock = threading.Lock()

    def get(self, key: str):
        with self._lock:
            hit = self._d.get(key)
            if hit and hit[1] > time.monotonic():
                return hit[0]
            return None

    def put(self, key: str, value) -> None:
        with self._lock:
            if len(self._d) >= self.size:
                self._d.clear()
            self._d[key] = (value, time.monotonic() + self.ttl)

    def clear(self) -> None:
        with self._lock:
            self._d.clear()
