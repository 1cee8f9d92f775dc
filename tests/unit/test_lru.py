"""The server's in-memory least-recently-used map (exotune.server.lru)."""

from __future__ import annotations

import threading

from exotune.server.lru import Lru


def test_the_least_recently_used_goes_first_and_none_is_a_value() -> None:
    cache: Lru[int | None] = Lru(2)
    cache.put("a", 1)
    cache.put("b", None)
    assert cache.lookup("b") == (True, None)  # kept, though None
    assert cache.lookup("zz") == (False, None)
    assert cache.get("a") == 1  # "a" is now the most recent
    cache.put("c", 3)
    assert list(cache) == ["a", "c"]  # "b" was the least recently used
    assert "b" not in cache
    cache.put("a", 10)  # replacing keeps one entry and makes it the most recent
    cache.put("d", 4)
    assert list(cache) == ["a", "d"]
    assert len(cache) == 2
    cache.clear()
    assert len(cache) == 0


def test_concurrent_puts_keep_the_bound() -> None:
    cache: Lru[int] = Lru(50)

    def fill(offset: int) -> None:
        for k in range(500):
            cache.put((offset, k), k)
            cache.get((offset, k // 2))

    threads = [threading.Thread(target=fill, args=(n,)) for n in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(cache) == 50
