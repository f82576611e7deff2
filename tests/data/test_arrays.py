import numpy as np
import pycolmap
import pytest

from mvgnerf.data.arrays import read_array, write_array
from mvgnerf.errors import MvgnerfError


def colmap_reference_read(path):
    """COLMAP's scripts/python/read_write_dense.py, as published."""
    with open(path, "rb") as fid:
        width, height, channels = np.genfromtxt(fid, delimiter="&", max_rows=1, usecols=(0, 1, 2), dtype=int)
        fid.seek(0)
        num_delimiter = 0
        byte = fid.read(1)
        while True:
            if byte == b"&":
                num_delimiter += 1
                if num_delimiter >= 3:
                    break
            byte = fid.read(1)
        array = np.fromfile(fid, np.float32)
    array = array.reshape((width, height, channels), order="F")
    return np.transpose(array, (1, 0, 2)).squeeze()


def test_depth_and_normal_maps_roundtrip_and_match_colmap_readers(tmp_path):
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 4.0, size=(7, 11)).astype(np.float32)
    normal = rng.normal(size=(7, 11, 3)).astype(np.float32)
    write_array(tmp_path / "d.bin", depth)
    write_array(tmp_path / "n.bin", normal)
    assert np.array_equal(read_array(tmp_path / "d.bin"), depth)
    assert np.array_equal(read_array(tmp_path / "n.bin"), normal)
    assert np.array_equal(colmap_reference_read(tmp_path / "d.bin"), depth)
    assert np.array_equal(colmap_reference_read(tmp_path / "n.bin"), normal)
    dm = pycolmap.DepthMap()
    dm.read(str(tmp_path / "d.bin"))
    assert np.array_equal(np.asarray(dm.to_array()), depth)


def test_bad_array_file_is_a_clear_error(tmp_path):
    (tmp_path / "bad.bin").write_bytes(b"no header here")
    with pytest.raises(MvgnerfError, match="bad.bin"):
        read_array(tmp_path / "bad.bin")
    (tmp_path / "short.bin").write_bytes(b"4&4&1&" + b"\0" * 8)
    with pytest.raises(MvgnerfError, match="holds 2"):
        read_array(tmp_path / "short.bin")
