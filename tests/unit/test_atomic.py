"""Every writer is atomic: a write that fails (full disk, size limit, death mid-write) leaves the previous file.

``failing_commit`` is the fault injection used across all writers: the temporary is cut to half its size (a
write that died mid-way) and the commit raises ENOSPC or EFBIG. Each writer is then checked for: the same
error, naming the destination; the previous file byte-identical; no temporary left behind.
"""

import errno
import os
import re
from pathlib import Path

import numpy as np
import pytest

from distillpose_jax.infra import atomic
from distillpose_jax.cli.common import os_error_line

PACKAGE = Path(atomic.__file__).parent


@pytest.fixture(params=[errno.ENOSPC, errno.EFBIG], ids=["ENOSPC", "EFBIG"])
def failing_commit(request, monkeypatch):
    """Make every atomic write fail at its commit, after half of its bytes reached the disk."""
    code = request.param

    def fail(tmp, path):
        size = Path(tmp).stat().st_size
        with open(tmp, "r+b") as f:
            f.truncate(size // 2)
        raise OSError(code, "injected: " + (errno.errorcode[code]), str(tmp))

    def arm():
        monkeypatch.setattr(atomic, "commit", fail)
        return code

    return arm


def _writers(tmp_path):
    """(name, destination, write(version)) for every writer of the package, each writing distinct content."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from distillpose_jax.data import pairs
    from distillpose_jax.inference.database import Database

    def fig_writer(v):
        fig = plt.figure()
        plt.plot([0, v])
        atomic.savefig(fig, tmp_path / "plot.png")
        plt.close(fig)

    def db_writer(v):
        n = 5 + v
        q = np.tile([1.0, 0, 0, 0], (n, 1))
        Database(np.full((n, 4), v, np.float32), np.zeros((n, 3)), q, [f"/seq-01/f{i}" for i in range(n)], "s",
                 "fp").save(tmp_path / "db.npz")

    def pairs_writer(v):
        pl = pairs.PairList(["/seq-01/a.png"] * (v + 1), ["/seq-01/b.png"] * (v + 1), ["myscene"] * (v + 1),
                        np.zeros((v + 1, 3)), np.tile([1.0, 0, 0, 0], (v + 1, 1)))
        pairs.write_nnnet_pairs(tmp_path / "pairs.txt", pl)

    def quads_writer(v):
        q = pairs.Quadruplets(["s"] * (v + 1), ["/seq-01/a.png"] * (v + 1), {k: ["/seq-01/b.png"] * (v + 1) for k in pairs.KINDS},
                          {k: np.full(v + 1, 0.5) for k in pairs.KINDS}, {k: np.full(v + 1, 0.5) for k in pairs.KINDS},
                          {k: np.full(v + 1, 10.0) for k in pairs.KINDS})
        pairs.write_quadruplets(tmp_path / "quads.txt", q)

    return [
        ("write_quadruplets", tmp_path / "quads.txt", quads_writer),
        ("write_text", tmp_path / "a.txt", lambda v: atomic.write_text(tmp_path / "a.txt", "x" * (100 + v))),
        ("write_json", tmp_path / "a.json", lambda v: atomic.write_json(tmp_path / "a.json", {"v": [v] * 50})),
        ("savez", tmp_path / "a.npz", lambda v: atomic.savez(tmp_path / "a.npz", x=np.full(100, v))),
        ("savetxt", tmp_path / "pose.txt", lambda v: atomic.savetxt(tmp_path / "pose.txt", np.eye(4) * v)),
        ("imwrite", tmp_path / "img.png", lambda v: atomic.imwrite(tmp_path / "img.png", np.full((8, 8, 3), v, np.uint8))),
        ("savefig", tmp_path / "plot.png", fig_writer),
        ("Database.save", tmp_path / "db.npz", db_writer),
        ("write_nnnet_pairs", tmp_path / "pairs.txt", pairs_writer),
    ]


@pytest.mark.parametrize("index", range(9))
def test_a_failed_write_leaves_the_previous_file(tmp_path, failing_commit, index):
    name, dest, write = _writers(tmp_path)[index]
    fails_at = Path(str(dest) + ".scenes.json") if name == "write_nnnet_pairs" else dest  # its side file comes first
    write(1)
    before = dest.read_bytes()
    siblings = sorted(p.name for p in tmp_path.iterdir())
    code = failing_commit()
    with pytest.raises(OSError) as e:
        write(2)
    assert e.value.errno == code and e.value.filename == str(fails_at), name
    assert dest.read_bytes() == before, f"{name}: the previous file changed"
    assert sorted(p.name for p in tmp_path.iterdir()) == siblings, f"{name}: a temporary was left behind"
    line = os_error_line(e.value)
    assert line.startswith(f"{fails_at}: injected") and "the previous file is unchanged" in line


def test_pair_list_side_file_is_written_before_the_list(tmp_path, failing_commit):
    """A list on disk always has its scene mapping: the side file is committed first, the list last."""
    _, dest, write = next(w for w in _writers(tmp_path) if w[0] == "write_nnnet_pairs")
    failing_commit()
    with pytest.raises(OSError):
        write(0)
    assert not dest.exists()


def test_an_exception_while_writing_removes_the_temporary(tmp_path):
    (tmp_path / "f").write_text("old")
    with pytest.raises(RuntimeError):
        with atomic.atomic_path(tmp_path / "f") as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert (tmp_path / "f").read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["f"]


def test_json_refuses_non_finite_numbers(tmp_path):
    with pytest.raises(ValueError, match="not JSON compliant"):
        atomic.write_json(tmp_path / "x.json", {"t": float("inf")})
    assert not (tmp_path / "x.json").exists()


def test_preallocate_reserves_the_bytes(tmp_path):
    atomic.preallocate(tmp_path / "m", 12345)
    assert (tmp_path / "m").stat().st_size == 12345


def test_no_writer_bypasses_atomic():
    """The package writes files only through ``atomic`` (a new writer that forgets it fails here)."""
    pattern = re.compile(r"\.write_text\(|\.write_bytes\(|open\([^)]*[\"'][wa]b?[\"']|np\.savez\(|np\.savetxt\(|"
                         r"\.savefig\(|cv2\.imwrite\(|json\.dump\(")
    allowed = {"atomic.py"}
    offenders = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.name in allowed:
            continue
        for i, line in enumerate(path.read_text().splitlines(), 1):
            code = line.split("#", 1)[0]
            if pattern.search(code) and "atomic." not in code:
                offenders.append(f"{path.relative_to(PACKAGE)}:{i}: {line.strip()}")
    assert not offenders, "\n".join(offenders)


def test_a_failed_image_cache_build_publishes_nothing(tiny_synthetic, tmp_path, failing_commit):
    """The image cache (a memmap) goes through the same commit: a failure leaves no cache and no temporary, and
    the next build starts afresh."""
    from distillpose_jax.data.pipeline import ImageStore
    from distillpose_jax.data.sevenscenes import load_dataset

    scenes = load_dataset(tiny_synthetic)
    code = failing_commit()
    with pytest.raises(OSError) as e:
        ImageStore(scenes, 32, cache_dir=tmp_path, progress=False)
    assert e.value.errno == code and e.value.filename.endswith("-32.u8")
    assert list(tmp_path.iterdir()) == []


def test_replace_dir_swaps_a_folder_whole_and_a_kill_between_its_renames_is_restored(tmp_path, monkeypatch):
    out = tmp_path / "export"
    out.mkdir()
    (out / "a.onnx").write_text("old a")
    (out / "b.onnx").write_text("old b")
    partial = atomic.partial_dir(out)
    partial.mkdir()
    (partial / "a.onnx").write_text("new a")
    atomic.replace_dir(partial, out)
    assert sorted(p.name for p in out.iterdir()) == ["a.onnx"] and (out / "a.onnx").read_text() == "new a"
    assert [p.name for p in tmp_path.iterdir()] == ["export"]
    # killed between the two renames: the previous folder is beside, the target missing; restore_dir puts it back
    partial.mkdir()
    (partial / "a.onnx").write_text("newer a")
    calls = []

    def rename_then_die(src, dst):
        calls.append(src)
        if len(calls) == 2:
            raise KeyboardInterrupt  # what a kill -9 would leave
        os.replace(src, dst)

    monkeypatch.setattr(atomic.os, "rename", rename_then_die)
    with pytest.raises(KeyboardInterrupt):
        atomic.replace_dir(partial, out)
    monkeypatch.undo()
    assert not out.exists()
    atomic.restore_dir(out)
    assert (out / "a.onnx").read_text() == "new a"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["export", partial.name]
