"""What the map and service tests share: small place images, a tiny model, file digests, a server."""

from __future__ import annotations

import hashlib
import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
from PIL import Image

REPO = Path(__file__).resolve().parents[1]
SIZE = (64, 48)


def write_place_images(folder: Path, n: int, seed: int = 0, prefix: str = "") -> list[Path]:
    """``n`` distinct 64x48 'places' (coarse random colour layouts plus noise) as PNGs."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(n):
        grid = rng.integers(0, 255, (3, 4, 3), dtype=np.uint8)
        img = np.asarray(Image.fromarray(grid).resize(SIZE, Image.NEAREST), dtype=np.int16)
        img = np.clip(img + rng.integers(-20, 20, img.shape), 0, 255).astype(np.uint8)
        p = folder / f"{prefix}{i:03d}.png"
        Image.fromarray(img).save(p)
        out.append(p)
    return out


def tiny_checkpoint(path: Path, images: list[Path]) -> Path:
    """A random-weight VGG-16 model, K=4, base resolution only, 64x48, vocabulary fitted on ``images``."""
    from mrnetvlad.models.checkpoint import save_checkpoint
    from mrnetvlad.pipelines.common import ensure_vocabulary, make_model, seed_everything

    seed_everything(0)
    model = make_model("random", None, "1", "64x48", num_clusters=4)
    ensure_vocabulary(model, images, progress=False)
    return save_checkpoint(model, path)


def query_json(m_dir: Path, q: Path, out: Path, *extra: str) -> dict:
    """``mrnetvlad map query M_DIR Q --json OUT EXTRA...`` (must succeed) and its document."""
    import json

    from mrnetvlad.cli.main import main

    assert main(["map", "query", str(m_dir), str(q), "--json", str(out), *extra]) == 0
    return json.loads(out.read_text())


def digest(root: Path) -> dict[str, str]:
    """sha256 of every file of a map (the lock file and SQLite's transient -wal/-shm left out)."""
    out = {}
    for p in sorted(Path(root).rglob("*")):
        if p.is_file() and p.name != "lock" and not p.name.endswith(("-wal", "-shm")):
            out[p.relative_to(root).as_posix()] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def env() -> dict:
    """The environment of a child ``mrnetvlad`` process: this worktree's package first."""
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(REPO / "src"), str(REPO), e.get("PYTHONPATH", "")])
    e.setdefault("OMP_NUM_THREADS", "2")
    return e


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "mrnetvlad.cli.main", *map(str, args)]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``mrnetvlad serve MAP`` in a child process on a free loopback port (stopped on exit)."""

    def __init__(self, map_dir: Path, *extra: str, timeout: float = 90.0) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc = subprocess.Popen(cli("serve", map_dir, "--port", self.port, *extra), env=env(),
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"serve exited with {self.proc.returncode}: {self.proc.stdout.read()}")
            try:
                with urllib.request.urlopen(self.url + "/health", timeout=2):
                    return
            except OSError:
                time.sleep(0.2)
        self.stop()
        raise RuntimeError("serve did not answer /health in time")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def __enter__(self) -> Server:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
