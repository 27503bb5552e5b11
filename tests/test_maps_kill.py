"""SIGKILL during ``map add``, five times at random points: the map opens, verifies, and holds
exactly the images of the add calls that completed (an add is all or nothing)."""

from __future__ import annotations

import os
import random
import subprocess
import time
from pathlib import Path

import pytest

from mrnetvlad.maps import open_map, verify_map
from tests.maps_fixtures import cli, env, tiny_checkpoint, write_place_images


@pytest.mark.slow
def test_sigkill_during_add_loses_nothing_committed(tmp_path: Path) -> None:
    refs = write_place_images(tmp_path / "refs", 4, seed=11)
    ckpt = tiny_checkpoint(tmp_path / "tiny.pth", refs)
    m_dir = tmp_path / "map"
    subprocess.run(cli("map", "build", tmp_path / "refs", "--out", m_dir, "--checkpoint", ckpt, "--resize", "64x48"),
                   env=env(), check=True, capture_output=True)
    expected = set(open_map(m_dir).names())
    seed = int(time.time())
    rng = random.Random(seed)
    durations: list[float] = []
    outcomes = []
    for run in range(6):
        batch = tmp_path / f"batch{run}"
        names = {f"k{run}/{p.name}" for p in write_place_images(batch / f"k{run}", 3, seed=100 + run)}
        t0 = time.monotonic()
        proc = subprocess.Popen(cli("map", "add", m_dir, batch), env=env(), stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE)
        if run == 0:  # a complete add first: how long one takes
            assert proc.wait(timeout=120) == 0, proc.stderr.read()
            durations.append(time.monotonic() - t0)
            expected |= names
            continue
        # a random point of the run, weighted to its end where the writes are
        delay = rng.uniform(0.5, 1.1) * durations[0]
        time.sleep(delay)
        finished = proc.poll() is not None
        proc.kill()
        proc.wait(timeout=30)
        proc.stderr.close()
        have = set(open_map(m_dir).names())
        assert verify_map(m_dir)["images"] == len(have), f"seed {seed}"
        if finished and proc.returncode == 0:
            assert have == expected | names, f"seed {seed}: a completed add was lost"
        else:
            assert have in (expected, expected | names), f"seed {seed}: a partial add ({len(have - expected)} images)"
        outcomes.append("committed" if have != expected else "absent")
        expected = have
    assert len(outcomes) == 5
    # and the map still takes writes after the kills
    last = tmp_path / "last"
    write_place_images(last, 2, seed=999, prefix="z")
    subprocess.run(cli("map", "add", m_dir, last), env=env(), check=True, capture_output=True)
    assert verify_map(m_dir)["images"] == len(expected) + 2
    assert not [p for p in os.listdir(m_dir) if p.endswith(".tmp")]
