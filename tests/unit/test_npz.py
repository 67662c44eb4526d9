"""``infra.npz``: members of an uncompressed archive memory-mapped, equal to what ``np.load`` reads."""

import numpy as np

from distillpose_jax.infra import npz


def test_members_map_equal_to_np_load_and_others_are_left_out(tmp_path):
    rng = np.random.default_rng(0)
    arrays = {"desc": rng.integers(0, 255, (1000, 32), dtype=np.uint8), "pts": rng.normal(size=(1000, 3)).astype(np.float32),
              "fortran": np.asfortranarray(rng.normal(size=(7, 5))), "empty": np.zeros((0, 3)), "names": np.array(["a", "b"])}
    path = tmp_path / "a.npz"
    np.savez(path, **arrays)
    got = npz.memory_mapped(path, ["desc", "pts", "fortran", "empty", "names", "absent"])
    assert sorted(got) == ["desc", "fortran", "names", "pts"]  # empty and absent members: read as usual
    for k, v in got.items():
        assert isinstance(v, np.memmap) and not v.flags.writeable
        np.testing.assert_array_equal(v, arrays[k])
    packed = tmp_path / "c.npz"
    np.savez_compressed(packed, **arrays)
    assert npz.memory_mapped(packed, ["desc"]) == {}  # compressed bytes cannot be mapped


def test_a_database_keeps_its_keypoints_in_the_file(tmp_path):
    """A geometric database's descriptors and points are mapped from its file, and a later replacement of the file
    (an atomic rename) leaves the open database's arrays whole."""
    from distillpose_jax.infra import atomic
    from distillpose_jax.pnp import index as geo_index

    rng = np.random.default_rng(1)
    arrays = {"geometry_offsets": np.array([0, 3]), "geometry_descriptors": rng.integers(0, 255, (3, 32), dtype=np.uint8),
              "geometry_points": np.ones((3, 3), np.float32), "other": np.arange(4)}
    path = tmp_path / "db.npz"
    atomic.savez(path, **arrays)
    with np.load(path) as z:
        got = geo_index.file_arrays(z, path)
    assert isinstance(got["geometry_descriptors"], np.memmap) and isinstance(got["geometry_points"], np.memmap)
    assert not isinstance(got["geometry_offsets"], np.memmap) and "other" not in got
    atomic.savez(path, **{k: v * 0 for k, v in arrays.items()})
    np.testing.assert_array_equal(got["geometry_descriptors"], arrays["geometry_descriptors"])
