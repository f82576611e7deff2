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


@pytest.mark.parametrize("src, dst", [((6, 8), (3, 4)), ((3, 4), (6, 8)), ((7, 10), (3, 4)), ((5, 5), (5, 5))])
def test_resample_nearest_takes_the_pixel_under_each_centre(src, dst):
    from mvgnerf.data.arrays import resample_nearest

    a = np.arange(src[0] * src[1] * 2, dtype=np.float32).reshape(*src, 2)
    out = resample_nearest(a, *dst)
    assert out.shape == (*dst, 2)
    for i in range(dst[0]):  # brute force: the input pixel that holds the output pixel's centre
        for j in range(dst[1]):
            y, x = (i + 0.5) * src[0] / dst[0], (j + 0.5) * src[1] / dst[1]
            assert np.array_equal(out[i, j], a[int(np.floor(y)), int(np.floor(x))])
