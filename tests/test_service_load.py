"""Load on loopback: 8 clients x 25 queries while one client adds 50 images. Every request is
answered, none with a 5xx, and the final map verifies and holds every added image. (Latency
percentiles are the benchmark's, P10.)"""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from mrnetvlad.cli.main import main
from mrnetvlad.client import Client, ServiceError
from mrnetvlad.maps import open_map, verify_map
from tests.maps_fixtures import Server, tiny_checkpoint, write_place_images

pytest.importorskip("fastapi")


@pytest.mark.slow
def test_concurrent_queries_while_adding(tmp_path: Path) -> None:
    refs = write_place_images(tmp_path / "refs", 8, seed=31)
    queries = write_place_images(tmp_path / "queries", 8, seed=32, prefix="q")
    new = write_place_images(tmp_path / "new", 50, seed=33, prefix="n")
    ckpt = tiny_checkpoint(tmp_path / "tiny.pth", refs)
    m_dir = tmp_path / "map"
    assert main(["map", "build", str(tmp_path / "refs"), "--out", str(m_dir), "--checkpoint", str(ckpt),
                 "--resize", "64x48"]) == 0
    errors: list[str] = []
    answered = {"query": 0, "add": 0}
    lock = threading.Lock()
    with Server(m_dir) as server:

        def querier(i: int) -> None:
            c = Client(server.url, timeout=120)
            for j in range(25):
                try:
                    doc = c.query([queries[(i + j) % len(queries)]], top_k=3)
                    assert len(doc["queries"]) == 1 and len(doc["queries"][0]["matches"]) == 3
                    with lock:
                        answered["query"] += 1
                except (ServiceError, OSError, AssertionError) as err:
                    errors.append(f"query {i}/{j}: {err!r}")

        def adder() -> None:
            c = Client(server.url, timeout=120)
            for j in range(0, 50, 2):
                try:
                    assert c.add(new[j : j + 2])["added"] == 2
                    with lock:
                        answered["add"] += 1
                except (ServiceError, OSError, AssertionError) as err:
                    errors.append(f"add {j}: {err!r}")

        threads = [threading.Thread(target=querier, args=(i,)) for i in range(8)] + [threading.Thread(target=adder)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=300)
        assert not any(t.is_alive() for t in threads), "requests still running after 300 s"
        assert Client(server.url).health()["images"] == 58
    assert not errors, errors[:5]
    assert answered == {"query": 200, "add": 25}
    assert verify_map(m_dir)["images"] == 58
    assert set(open_map(m_dir).names()) == {p.name for p in refs + new}
