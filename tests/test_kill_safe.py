"""Kill-safety: ``extract`` killed with SIGKILL at random moments ends byte-identical to an
uninterrupted run; an interrupted checkpoint write never replaces the previous good checkpoint."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from PIL import Image

from mrnetvlad.errors import MRNetVLADError

NUM_IMAGES = 16
KILLS = 5


def _images(folder: Path) -> Path:
    rng = np.random.default_rng(0)
    folder.mkdir(parents=True)
    for i in range(NUM_IMAGES):
        Image.fromarray(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)).save(folder / f"{i:02d}.png")
    return folder


def _cmd(images: Path, out: Path, vocab: Path) -> list[str]:
    return [sys.executable, "-m", "mrnetvlad.cli.main", "extract", str(images), "--out", str(out), "--weights", "random",
            "--scales", "1,2", "--resize", "64x48", "--batch-size", "2", "--vocabulary", str(vocab)]


def _env() -> dict:
    return {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _read(path: Path) -> dict[str, np.ndarray]:
    out = {}
    with h5py.File(path, "r") as fh:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                assert name.endswith("/global_descriptor"), name
                out[name[: -len("/global_descriptor")]] = obj[()]
        fh.visititems(visit)
    return out


def _part_count(parts: Path) -> int:
    """The finished batches in ``parts`` (0 once a run that finished meanwhile removed the folder:
    a glob of a folder removed under it was a FileNotFoundError of the test, not of extract)."""
    try:
        return sum(1 for _ in parts.glob("batch_*.npz"))
    except FileNotFoundError:
        return 0


def test_extract_survives_sigkill(tmp_path: Path) -> None:
    images = _images(tmp_path / "images")
    vocab = tmp_path / "vocab.npz"
    ref_dir, run_dir = tmp_path / "ref", tmp_path / "run"
    ref_dir.mkdir()
    run_dir.mkdir()
    # the uninterrupted run (it also builds the vocabulary every later run reuses); it measures
    # how long the extraction phase lasts (parts folder present -> exit)
    ref_parts = ref_dir / "feats.h5.parts"
    proc = subprocess.Popen(_cmd(images, ref_dir / "feats.h5", vocab), env=_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    t_parts = None
    while proc.poll() is None:
        if t_parts is None and ref_parts.exists():
            t_parts = time.monotonic()
        time.sleep(0.01)
    phase = time.monotonic() - (t_parts or time.monotonic())
    assert proc.returncode == 0, proc.stderr.read()[-3000:]
    reference = _read(ref_dir / "feats.h5")
    assert len(reference) == NUM_IMAGES

    out = run_dir / "feats.h5"
    parts = run_dir / "feats.h5.parts"
    rng = np.random.default_rng(1234)
    log = []
    for k in range(KILLS + 3):
        p = subprocess.Popen(_cmd(images, out, vocab), env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        # random moment: after the start-up (parts folder exists), within a reference run's length
        # (the run has started computing: a new part file appeared)
        t_start = time.monotonic()
        n_before = _part_count(parts)
        while (_part_count(parts) <= n_before and p.poll() is None
               and time.monotonic() - t_start < 120):
            time.sleep(0.01)
        delay = float(rng.uniform(0.0, 1.2 * phase / (NUM_IMAGES // 2)))  # up to ~one batch's time
        time.sleep(delay)
        state = "finished before the kill" if p.poll() is not None else "killed"
        if p.poll() is None:
            p.send_signal(signal.SIGKILL)
        p.wait(timeout=60)
        n_parts = _part_count(parts)
        log.append((k, round(delay, 2), state, n_parts, out.exists()))
        if state != "killed":
            if sum(1 for entry in log if entry[2] == "killed") >= 3 or k >= KILLS:
                break
            # it finished before three kills (the kill moments are random; a loaded machine shifts
            # them): the next rounds start the file again
            out.unlink(missing_ok=True)
            shutil.rmtree(parts, ignore_errors=True)
            continue
        # whatever survives a kill is complete: part files load, the h5 (if any) opens
        for part in parts.glob("batch_*.npz"):
            with np.load(part) as z:
                assert len(z["names"]) == len(z["descriptors"]) == 2
        if k >= KILLS - 1 and sum(1 for entry in log if entry[2] == "killed") >= 3:
            break
    print(f"extraction phase {phase:.2f} s; kill log (round, delay s after start-up, state, part files, h5 present):", log)
    assert sum(1 for entry in log if entry[2] == "killed") >= 3, log
    proc = subprocess.run(_cmd(images, out, vocab), env=_env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = _read(out)
    assert sorted(got) == sorted(reference)  # no missing, no duplicate names (h5 groups are unique)
    for name, desc in reference.items():
        assert got[name].shape == desc.shape  # no truncated entries
        assert np.array_equal(got[name], desc), name
    leftovers = sorted(p.name for p in run_dir.iterdir() if p.name != "feats.h5")
    assert leftovers == [], leftovers  # no parts folder, no temporary h5


def test_stale_parts_of_a_changed_folder_are_redone(tmp_path: Path) -> None:
    """Parts of an interrupted run whose image list changed (batch boundaries shift) are recomputed."""
    from mrnetvlad.io.feature_parts import PartWriter

    out = tmp_path / "feats.h5"
    writer = PartWriter(out, {"a": 1})
    writer.write(0, ["a.png", "b.png"], np.zeros((2, 4), np.float32))
    assert writer.done(0) and writer.done(0, ["a.png", "b.png"])
    assert not writer.done(0, ["a.png", "c.png"])
    with pytest.raises(MRNetVLADError, match=r"another configuration \(differs in a\)"):  # named the field of none
        PartWriter(out, {"a": 2})


@pytest.mark.parametrize("name", ["f[1].h5", "x" * 220 + ".h5"])
def test_a_write_removes_the_temporary_files_killed_writers_left(tmp_path: Path, name: str) -> None:
    """The next write of an output removes a killed writer's temporary file (SIGKILL skips its
    cleanup: a killed export left 59 MB) and an earlier release's old one, also for a name with
    glob characters and one long enough to get a shortened temporary name; never a running
    writer's, another PID namespace's (its PIDs are not this one's) or another output's."""
    import subprocess
    import sys

    from mrnetvlad.io import _TAG, STALE_UNTAGGED_SECONDS, _short_name, atomic_write_text
    from mrnetvlad.io.feature_parts import PartWriter

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True).stdout.strip()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])

    def temp(target: Path, writer: str) -> Path:
        return tmp_path / f".{_short_name(target)}.{writer}abcd1234.h5.tmp"

    out = tmp_path / name
    stale, old_release, recent = temp(out, f"{_TAG}-{dead}."), temp(out, ""), tmp_path / f".{_short_name(out)}.wxyz9876.h5.tmp"
    kept = [temp(out, f"{_TAG}-{live.pid}."), temp(out, f"{'0' if _TAG[0] != '0' else '1'}{_TAG[1:]}-{dead}."), recent,
            temp(tmp_path / ("b" + name), f"{_TAG}-{dead}.")]
    try:
        for p in (stale, old_release, *kept):
            p.write_bytes(b"left")
        os.utime(old_release, (0, time.time() - STALE_UNTAGGED_SECONDS - 60))
        writer = PartWriter(out, {"a": 1})
        writer.write(0, ["a.png"], np.zeros((1, 4), np.float32))
        assert writer.finalise(1) == 1 and out.is_file()
        assert not stale.exists() and not old_release.exists() and all(p.exists() for p in kept), kept
        atomic_write_text(tmp_path / ("b" + name), "x")  # any atomic write: here the other output's
        assert not kept[-1].exists() and all(p.exists() for p in kept[:-1])
    finally:
        live.kill()
        live.wait()


def test_checkpoint_write_interrupted_keeps_previous(tmp_path: Path, monkeypatch) -> None:
    """torch.save failing halfway (disk full, kill) never replaces the good checkpoint."""
    from mrnetvlad.models import checkpoint as ckmod
    from mrnetvlad.models.config import ModelConfig
    from mrnetvlad.models.model import MRNetVLAD

    model = MRNetVLAD(ModelConfig(num_clusters=4, scales="1", resize=[64, 48]))
    path = tmp_path / "last.pth"
    ckmod.save_checkpoint(model, path, epoch=1)
    good = path.read_bytes()
    real_save = torch.save

    def half_save(obj, f, *args, **kwargs):
        real_save(obj, f, *args, **kwargs)
        with open(f, "r+b") as fh:  # leave a half-written file, then fail
            fh.truncate(os.path.getsize(f) // 2)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ckmod.torch, "save", half_save)
    with torch.no_grad():
        model.pool.centroids.add_(1.0)
    with pytest.raises(MRNetVLADError, match="no space left on device in .*it was not written"):  # one line
        ckmod.save_checkpoint(model, path, epoch=2)
    assert path.read_bytes() == good
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pth"]  # temp file removed
    monkeypatch.setattr(ckmod.torch, "save", real_save)
    assert ckmod.read_checkpoint(path)["epoch"] == 1


def test_checkpoint_write_killed_keeps_previous(tmp_path: Path) -> None:
    """A process killed (SIGKILL) while writing a checkpoint leaves the old one intact."""
    from mrnetvlad.models.checkpoint import read_checkpoint, save_checkpoint
    from mrnetvlad.models.config import ModelConfig
    from mrnetvlad.models.model import MRNetVLAD

    path = tmp_path / "last.pth"
    save_checkpoint(MRNetVLAD(ModelConfig(num_clusters=4, scales="1", resize=[64, 48])), path, epoch=1)
    good = path.read_bytes()
    code = (
        "import os, signal, torch\n"
        "from mrnetvlad.models.config import ModelConfig\n"
        "from mrnetvlad.models import checkpoint as ck\n"
        "from mrnetvlad.models.model import MRNetVLAD\n"
        "real = torch.save\n"
        "def dying(obj, f, *a, **k):\n"
        "    real(obj, f, *a, **k)\n"
        "    with open(f, 'r+b') as fh: fh.truncate(os.path.getsize(f) // 3)\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n"
        "ck.torch.save = dying\n"
        f"ck.save_checkpoint(MRNetVLAD(ModelConfig(num_clusters=4, scales='1', resize=[64, 48])), {str(path)!r}, epoch=2)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL
    assert path.read_bytes() == good
    assert read_checkpoint(path)["epoch"] == 1
