"""PSF files: npz, TIFF, MATLAB v5 and v7.3. Round trips, the axis permutations of docs/theory.md#layout on files
written independently of lfdeconv's writer, CAindex, streaming, and bad files."""
from __future__ import annotations

import json
import zipfile

import h5py
import numpy as np
import pytest
import scipy.io

from lfdeconv.io import FormatError, OutputExistsError, PSFWriter, open_psf, read_psf, write_matlab, write_psf

SHAPE = (2, 3, 2, 5, 7)  # n_z, n_y, n_x, n_t, n_s: every size different where possible


def encoded(shape=SHAPE) -> np.ndarray:
    """Our layout, each value spelling its own index: z·10⁴ + y·10³ + x·10² + t·10 + s."""
    z, y, x, t, s = np.indices(shape)
    return (z * 10000 + y * 1000 + x * 100 + t * 10 + s).astype(np.float64) + 1.0


def matlab_order(ours: np.ndarray) -> np.ndarray:
    """MATLAB's H(kernel_row, kernel_col, class_row, class_col, z), built index by index."""
    n_z, n_y, n_x, n_t, n_s = ours.shape
    out = np.empty((n_t, n_s, n_y, n_x, n_z), ours.dtype)
    for z in range(n_z):
        for y in range(n_y):
            for x in range(n_x):
                out[:, :, y, x, z] = ours[z, y, x]
    return out


def write_v73_by_hand(path, variables: dict) -> None:
    """A MATLAB -v7.3 file as MATLAB writes it: HDF5 with a 512-byte MATLAB header, each array's
    axes reversed (column-major bytes), and MATLAB_class attributes."""
    with h5py.File(path, "w", userblock_size=512) as h5:
        for name, arr in variables.items():
            ds = h5.create_dataset(name, data=np.ascontiguousarray(arr.T))  # .T reverses all axes
            ds.attrs["MATLAB_class"] = np.bytes_("double" if arr.dtype == np.float64 else "single")
    head = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024 HDF5 schema 1.00 ."
    with open(path, "r+b") as fh:
        fh.write(head.ljust(116, b" ") + b"\x00" * 8 + b"\x00\x02IM")


@pytest.mark.parametrize("suffix", [".npz", ".tif", ".mat"])
@pytest.mark.parametrize("kind", ["H", "Ht"])
def test_round_trip_keeps_values_kind_and_depths(tmp_path, suffix, kind):
    H = encoded().astype(np.float32)
    p = write_psf(tmp_path / f"psf{suffix}", H, kind, depths_um=[-5.0, 12.5], ca_index=None,
                  metadata={"voxel_um": [0.25, 0.5], "note": "µ"})
    back, info = read_psf(p)
    np.testing.assert_array_equal(back, H)
    assert back.dtype == np.float32
    assert info.kind == kind and info.shape == SHAPE
    assert info.depths_um == (-5.0, 12.5)
    if suffix != ".mat":  # MAT-files hold the arrays only
        assert info.metadata["extra"] == {"voxel_um": [0.25, 0.5], "note": "µ"}
        assert info.metadata["axes"][0] == "z" and info.metadata["shape"] == list(SHAPE)


@pytest.mark.parametrize("version", ["5", "7.3"])
def test_mat_round_trip_both_versions(tmp_path, version):
    H = encoded()
    Ht = H[:, ::-1] * 2
    p = write_matlab(tmp_path / "prev.mat", H=H, Ht=Ht, version=version, ca_index=None)
    assert h5py.is_hdf5(p) == (version == "7.3")
    np.testing.assert_array_equal(read_psf(p)[0], H)  # H preferred when both present
    np.testing.assert_array_equal(read_psf(p, kind="Ht")[0], Ht)


def test_v5_import_applies_spec_permutation(tmp_path):
    ours = encoded()
    p = tmp_path / "m5.mat"
    scipy.io.savemat(p, {"H": matlab_order(ours)})
    back, info = read_psf(p)
    assert info.format == "mat5"
    np.testing.assert_array_equal(back, ours)
    # and the permutation is the one docs/theory.md#layout names
    np.testing.assert_array_equal(scipy.io.loadmat(p)["H"].transpose(4, 2, 3, 0, 1), ours)


def test_v73_import_applies_spec_permutation(tmp_path):
    ours = encoded()
    p = tmp_path / "m73.mat"
    write_v73_by_hand(p, {"H": matlab_order(ours)})
    with h5py.File(p, "r") as h5:
        np.testing.assert_array_equal(h5["H"][()].transpose(0, 2, 1, 4, 3), ours)  # docs/theory.md#layout
    back, info = read_psf(p)
    assert info.format == "mat73"
    np.testing.assert_array_equal(back, ours)


@pytest.mark.parametrize("version", ["5", "7.3"])
def test_exported_mat_is_in_matlab_order(tmp_path, version):
    ours = encoded()
    p = write_matlab(tmp_path / "out.mat", Ht=ours, version=version, ca_index=None)
    if version == "5":
        raw = scipy.io.loadmat(p)["Ht"]
        np.testing.assert_array_equal(raw, matlab_order(ours))
    else:
        assert p.read_bytes()[:19] == b"MATLAB 7.3 MAT-file"
        with h5py.File(p, "r") as h5:
            np.testing.assert_array_equal(h5["Ht"][()].T, matlab_order(ours))
            assert h5["Ht"].attrs["MATLAB_class"] == b"double"


def test_matlab_drops_trailing_singletons(tmp_path):
    ours = encoded((1, 3, 2, 5, 5))  # one depth: MATLAB stores a 4-D array
    p5, p73 = tmp_path / "a.mat", tmp_path / "b.mat"
    mat = matlab_order(ours)[..., 0]
    scipy.io.savemat(p5, {"H": mat})
    write_v73_by_hand(p73, {"H": mat})
    for p in (p5, p73):
        np.testing.assert_array_equal(read_psf(p)[0], ours)


@pytest.mark.parametrize("writer", ["v5", "v7.3"])
def test_ca_index_is_honoured(tmp_path, writer):
    ours = encoded((3, 2, 2, 7, 7))
    ca = np.array([[1, 7], [3, 5], [2, 4]], dtype=np.float64)  # 1-based inclusive; the last is off-centre
    p = tmp_path / "ca.mat"
    if writer == "v5":
        scipy.io.savemat(p, {"H": matlab_order(ours), "CAindex": ca})
    else:
        write_v73_by_hand(p, {"H": matlab_order(ours), "CAindex": ca})
    back, info = read_psf(p)
    assert info.ca_index == ((0, 7), (2, 5), (1, 4))
    np.testing.assert_array_equal(back[0], ours[0])  # full window: unchanged
    expect1 = np.zeros_like(ours[1])
    expect1[..., 2:5, 2:5] = ours[1][..., 2:5, 2:5]  # centred window: zero outside
    np.testing.assert_array_equal(back[1], expect1)
    # window [2, 4] (0-based 1..3, centre 2) is moved so its centre sits on the kernel centre 3,
    # which is where MATLAB's conv2(..., 'same') puts a cropped kernel's centre
    expect2 = np.zeros_like(ours[2])
    expect2[..., 2:5, 2:5] = ours[2][..., 1:4, 1:4]
    np.testing.assert_array_equal(back[2], expect2)


def test_ca_index_written_from_support(tmp_path):
    H = np.zeros((2, 1, 1, 9, 9))
    H[0, 0, 0, 4, 4] = 1.0
    H[1, 0, 0, 2, 5] = 1.0  # support reaches 2 taps from the centre
    p = write_matlab(tmp_path / "s.mat", H=H, version="5")
    np.testing.assert_array_equal(scipy.io.loadmat(p)["CAindex"], [[5, 5], [3, 7]])
    np.testing.assert_array_equal(read_psf(p)[0], H)


@pytest.mark.parametrize("suffix", [".npz", ".tif", ".mat"])
@pytest.mark.parametrize("shape", [(2, 3, 3, 5, 1), (2, 1, 1, 1, 1), (2, 3, 1, 1, 1), (1, 2, 2, 1, 3)])
def test_round_trip_with_sides_of_one(tmp_path, suffix, shape):
    # a TIFF stores (..., n_t, 1) kernels as pages of (n_y·..., n_t); the reader once counted them as missing pages
    H = encoded(shape).astype(np.float32)
    p = write_psf(tmp_path / f"psf{suffix}", H, "H", ca_index=None)
    np.testing.assert_array_equal(read_psf(p)[0], H)
    with open_psf(p) as psf:
        np.testing.assert_array_equal(psf.depth(shape[0] - 1), H[-1])


@pytest.mark.parametrize("suffix", [".npz", ".tif"])
def test_memory_mapped_reading(tmp_path, suffix):
    H = encoded().astype(np.float32)
    p = write_psf(tmp_path / f"h{suffix}", H, "H")
    with open_psf(p, mmap=True) as psf:
        assert psf.memory_mapped
        arr = psf.array()
        assert isinstance(arr, np.memmap)
        assert not arr.flags.writeable
        np.testing.assert_array_equal(psf.depth(1), H[1])


@pytest.mark.parametrize("ca_index", [None, "auto"])
def test_array_of_v73_file_is_in_our_layout(tmp_path, ca_index):
    # h5py sees the axes reversed; array() must not hand out the raw HDF5 dataset
    H = encoded().astype(np.float32)
    p = write_psf(tmp_path / "h.mat", H, "H", mat_version="7.3", ca_index=ca_index)
    with open_psf(p) as psf:
        arr = psf.array()
        assert isinstance(arr, np.ndarray)
        np.testing.assert_array_equal(arr, H)


def test_compressed_npz_is_read_without_mmap(tmp_path):
    H = encoded()
    p = tmp_path / "c.npz"
    np.savez_compressed(p, H=H)
    with open_psf(p, mmap=True) as psf:
        assert not psf.memory_mapped and psf.kind == "H"
        np.testing.assert_array_equal(psf.load(), H)


def test_streaming_writer_is_atomic(tmp_path):
    p = tmp_path / "s.npz"
    with pytest.raises(RuntimeError):
        with PSFWriter(p, SHAPE, np.float32, "Ht") as w:
            w.write_depth(0, np.zeros(SHAPE[1:]))
            raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="only 1 of 2 depths"):
        with PSFWriter(p, SHAPE, np.float32, "Ht") as w:
            w.write_depth(0, np.zeros(SHAPE[1:]))
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="in order"):
        with PSFWriter(p, SHAPE, np.float32, "Ht") as w:
            w.write_depth(1, np.zeros(SHAPE[1:]))


@pytest.mark.parametrize("suffix", [".npz", ".tif", ".mat"])
def test_existing_psf_is_not_clobbered(tmp_path, suffix):
    p = tmp_path / f"h{suffix}"
    p.write_bytes(b"keep me")
    with pytest.raises(OutputExistsError, match="already exists"):
        write_psf(p, encoded(), "H")
    assert p.read_bytes() == b"keep me"


# ---- bad files -------------------------------------------------------------------------------


def test_npz_without_psf_array(tmp_path):
    p = tmp_path / "x.npz"
    np.savez(p, foo=np.zeros(3))
    with pytest.raises(FormatError, match=r"no array named 'H' or 'Ht' \(found \['foo'\]\)"):
        read_psf(p)


def test_npz_wrong_number_of_dimensions(tmp_path):
    p = tmp_path / "x.npz"
    np.savez(p, H=np.zeros((3, 5, 5)))
    with pytest.raises(FormatError, match="must have 5 dimensions"):
        read_psf(p)


def _rewrite_npz_meta(src, dst, change):
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.namelist():
            data = zin.read(item)
            if item == "lfdeconv_meta.npy":
                import io

                meta = json.loads(str(np.load(io.BytesIO(data))))
                change(meta)
                buf = io.BytesIO()
                np.save(buf, np.array(json.dumps(meta)))
                data = buf.getvalue()
            zout.writestr(item, data)


def test_declared_layout_disagrees_with_shape_npz(tmp_path):
    good = write_psf(tmp_path / "g.npz", encoded(), "H")
    bad = tmp_path / "b.npz"
    _rewrite_npz_meta(good, bad, lambda m: m.update(shape=[2, 3, 2, 7, 5]))
    with pytest.raises(FormatError, match=r"declared layout shape \(2, 3, 2, 7, 5\) disagrees.*\(2, 3, 2, 5, 7\)"):
        read_psf(bad)
    bad2 = tmp_path / "b2.npz"
    _rewrite_npz_meta(good, bad2, lambda m: m.update(axes=["z", "y", "x"]))
    with pytest.raises(FormatError, match="declared axes"):
        read_psf(bad2)
    bad3 = tmp_path / "b3.npz"
    _rewrite_npz_meta(good, bad3, lambda m: m.update(kind="G"))
    with pytest.raises(FormatError, match="whether the file holds 'H' or 'Ht'"):
        read_psf(bad3)


def test_declared_layout_disagrees_with_shape_tiff(tmp_path):
    import tifffile

    p = tmp_path / "b.tif"
    meta = {"kind": "H", "axes": ["z", "class_y", "class_x", "kernel_y", "kernel_x"], "shape": [9, 9, 9, 9, 9]}
    tifffile.imwrite(p, encoded().astype(np.float32), photometric="minisblack", metadata={"lfdeconv": meta})
    with pytest.raises(FormatError, match="declared layout shape"):
        read_psf(p)


def test_tiff_without_layout_metadata(tmp_path):
    import tifffile

    p = tmp_path / "plain.tif"
    tifffile.imwrite(p, np.zeros((4, 5, 5), np.float32), photometric="minisblack")
    with pytest.raises(FormatError, match="does not record a PSF layout"):
        read_psf(p)


def test_truncated_psf_files(tmp_path):
    for suffix in (".npz", ".tif"):
        p = write_psf(tmp_path / f"h{suffix}", encoded(), "H")
        data = p.read_bytes()
        bad = tmp_path / f"t{suffix}"
        bad.write_bytes(data[: len(data) * 2 // 3])
        with pytest.raises(FormatError, match="truncated|not a readable"):
            read_psf(bad)


@pytest.mark.parametrize("version", ["5", "7.3"])
def test_mat_without_h(tmp_path, version):
    p = tmp_path / "noh.mat"
    if version == "5":
        scipy.io.savemat(p, {"PSF": np.zeros((5, 5)), "Nnum": 3.0})
    else:
        write_v73_by_hand(p, {"PSF": np.zeros((5, 5))})
    with pytest.raises(FormatError, match=r"no variable 'H'.*PSF"):
        read_psf(p)
    with pytest.raises(FormatError, match=r"no variable 'Ht'"):
        read_psf(p, kind="Ht")


def test_mat_bad_ca_index(tmp_path):
    p = tmp_path / "ca.mat"
    scipy.io.savemat(p, {"H": matlab_order(encoded((2, 1, 1, 5, 5))), "CAindex": np.array([[1, 5], [0, 9]])})
    with pytest.raises(FormatError, match=r"CAindex row 2 is \[0, 9\]"):
        read_psf(p)


def test_garbage_mat(tmp_path):
    p = tmp_path / "g.mat"
    p.write_bytes(b"\x00" * 10)
    with pytest.raises(FormatError, match="not a readable MATLAB file"):
        read_psf(p)


def test_unknown_extension(tmp_path):
    p = tmp_path / "h.bin"
    p.write_bytes(b"x")
    with pytest.raises(FormatError, match="unknown PSF file type"):
        read_psf(p)


def test_old_class_names_are_the_new_classes():
    """``lfdeconv.io.PsfFile`` / ``PsfWriter`` (deprecated) warn and are ``PSFFile`` / ``PSFWriter``."""
    import lfdeconv.io

    with pytest.warns(DeprecationWarning, match="use lfdeconv.io.PSFFile"):
        assert lfdeconv.io.PsfFile is lfdeconv.io.PSFFile
    with pytest.warns(DeprecationWarning, match="use lfdeconv.io.PSFWriter"):
        assert lfdeconv.io.PsfWriter is PSFWriter
    with pytest.raises(AttributeError, match="no attribute 'PsfReader'"):
        lfdeconv.io.PsfReader


def test_a_bare_npy_psf_is_read_memory_mapped_as_h_or_as_the_kind_asked(tmp_path, rng):
    H = rng.random((3, 2, 2, 5, 7)).astype(np.float32)
    np.save(tmp_path / "H.npy", H)
    with open_psf(tmp_path / "H.npy") as psf:
        assert (psf.kind, psf.format, psf.shape, psf.memory_mapped) == ("H", "npy", H.shape, True)
        assert psf.depths_um is None and psf.metadata == {}
        assert np.array_equal(psf.depth(1), H[1])
    with open_psf(tmp_path / "H.npy", kind="Ht", mmap=False) as psf:
        assert psf.kind == "Ht" and not psf.memory_mapped and np.array_equal(psf.load(), H)
    np.save(tmp_path / "four.npy", H[0])
    with pytest.raises(FormatError, match="5 dimensions"):
        open_psf(tmp_path / "four.npy")
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(FormatError, match="not a readable .npy"):
        open_psf(tmp_path / "obj.npy")
    (tmp_path / "cut.npy").write_bytes((tmp_path / "H.npy").read_bytes()[:100])
    with pytest.raises(FormatError, match="cut.npy"):
        open_psf(tmp_path / "cut.npy")
    with pytest.raises(FormatError, match="not .npy"):
        write_psf(tmp_path / "out.npy", H)
