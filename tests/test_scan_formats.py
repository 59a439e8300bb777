"""The reader registry (``diffssc_runtime.io.readers``): every format read back from an
independent writer (pypcd4, laspy, numpy, hand-packed PointCloud2 bytes) equal to the SemanticKITTI
``.bin`` it was written from; a corpus of malformed files refused by name and cause; random
PointCloud2 layouts round-tripped through the codec."""

from __future__ import annotations

import struct
import sys
from pathlib import Path

import laspy  # the formats extra; in the dev extra
import numpy as np
import pypcd4  # test-only: an independent PCD writer
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from diffssc_runtime.errors import InputError
from diffssc_runtime.io import kitti, lzf, pointcloud2, readers
from diffssc_runtime.io.cloud import remission_scale
from diffssc_runtime.io.pointcloud2 import DATATYPES, PointCloud2, PointField
from diffssc_runtime.runs.scans import find_scans, read_points

REAL = ("sequences", "00", "velodyne", "000000.bin")


@pytest.fixture(scope="module")
def real(kitti_full) -> np.ndarray:
    return kitti.read_scan(kitti_full.joinpath(*REAL))  # [N, 4]


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, np.float32).view(np.uint32)


# -- each format from an independent writer -------------------------------------------------


@pytest.mark.parametrize("encoding", ["binary", "binary_compressed"])
def test_pcd_from_pypcd4_reads_back_bit_exact(real, tmp_path, encoding):
    path = tmp_path / "scan.pcd"
    pypcd4.PointCloud.from_xyzi_points(real).save(path, encoding=pypcd4.Encoding(encoding))
    assert np.array_equal(_bits(read_points(path)), _bits(real))


def test_pcd_ascii_from_pypcd4_reads_back_within_its_printed_digits(real, tmp_path):
    path = tmp_path / "scan.pcd"
    pypcd4.PointCloud.from_xyzi_points(real).save(path, encoding=pypcd4.Encoding.ASCII)  # %.10f
    assert np.abs(read_points(path) - real).max() <= 1e-9 + 1e-7 * np.abs(real).max()


def test_pcd_binary_compressed_python_lzf_fallback_equals_the_c_decoder(real, tmp_path, monkeypatch):
    path = tmp_path / "scan.pcd"
    pypcd4.PointCloud.from_xyzi_points(real).save(path, encoding=pypcd4.Encoding.BINARY_COMPRESSED)
    monkeypatch.setitem(sys.modules, "lzf", None)  # the base install: no python-lzf
    assert np.array_equal(_bits(read_points(path)), _bits(real))


def test_npy_and_nuscenes_pcd_bin_read_back_bit_exact(real, tmp_path):
    np.save(tmp_path / "a.npy", real)
    ring = np.arange(real.shape[0], dtype=np.float32) % 32
    np.concatenate([real[:, :3], real[:, 3:] * 255.0, ring[:, None]], axis=1).astype("<f4").tofile(tmp_path / "b.pcd.bin")
    assert np.array_equal(_bits(read_points(tmp_path / "a.npy")), _bits(real))
    nus = read_points(tmp_path / "b.pcd.bin")  # nuScenes intensity is 0-255: scaled back to [0, 1]
    assert np.array_equal(_bits(nus[:, :3]), _bits(real[:, :3]))
    assert np.allclose(nus[:, 3], real[:, 3], atol=1e-6)
    assert [it.frame for it in find_scans(tmp_path)] == ["a", "b"]  # x.pcd.bin is frame x


def test_las_and_laz_from_laspy_read_back_within_the_file_scale(real, tmp_path):
    for name in ("scan.las", "scan.laz"):
        header = laspy.LasHeader(point_format=0, version="1.2")
        header.scales = np.array([1e-4, 1e-4, 1e-4])
        header.offsets = np.zeros(3)
        las = laspy.LasData(header)
        las.x, las.y, las.z = real[:, 0], real[:, 1], real[:, 2]
        las.intensity = np.round(real[:, 3] * 65535).astype(np.uint16)
        las.write(tmp_path / name)
        got = read_points(tmp_path / name)
        assert np.abs(got[:, :3] - real[:, :3]).max() <= 1e-4  # the scale (half of it, plus float32 rounding)
        assert np.abs(got[:, 3] - real[:, 3]).max() <= 1 / 65535


def test_ascii_ply_written_here_reads_back_bit_exact(real, tmp_path):
    path = tmp_path / "scan.ply"
    head = f"ply\nformat ascii 1.0\ncomment written by the test\nelement vertex {real.shape[0]}\n"
    head += "property float x\nproperty float y\nproperty float z\nproperty float scalar_Intensity\nend_header\n"
    rows = "\n".join(" ".join(f"{v:.9g}" for v in row) for row in real.tolist())  # 9 digits: float32 round-trips
    path.write_text(head + rows + "\n")
    assert np.array_equal(_bits(read_points(path)), _bits(real))


def test_big_endian_ply_in_any_property_order_and_type(real, tmp_path):
    dt = np.dtype([("reflectivity", ">u2"), ("z", ">f8"), ("ring", ">u1"), ("x", ">f4"), ("y", ">f4")])
    rec = np.zeros(real.shape[0], dt)
    rec["x"], rec["y"], rec["z"] = real[:, 0], real[:, 1], real[:, 2]
    rec["reflectivity"] = np.round(real[:, 3] * 65535)
    head = (f"ply\nformat binary_big_endian 1.0\nelement vertex {real.shape[0]}\nproperty ushort reflectivity\n"
            "property double z\nproperty uchar ring\nproperty float x\nproperty float y\nend_header\n")
    (tmp_path / "scan.ply").write_bytes(head.encode() + rec.tobytes())
    got = read_points(tmp_path / "scan.ply")
    assert np.array_equal(_bits(got[:, :3]), _bits(real[:, :3]))
    assert np.abs(got[:, 3] - real[:, 3]).max() <= 0.5 / 65535 + 1e-7  # uint16 reflectivity / 65535


def _ouster_bytes(xyz: np.ndarray, bigendian: bool = False) -> tuple[list[PointField], bytes]:
    """An Ouster OS1 driver's layout, packed by hand: x, y, z, intensity float32, t uint32,
    reflectivity, ring, ambient uint16, range uint32, padding to point_step 48."""
    o = ">" if bigendian else "<"
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring", "ambient", "range"],
                   "formats": [o + "f4"] * 4 + [o + "u4", o + "u2", o + "u2", o + "u2", o + "u4"],
                   "offsets": [0, 4, 8, 16, 20, 24, 26, 28, 32], "itemsize": 48})
    arr = np.zeros(xyz.shape[0], dt)
    for i, c in enumerate("xyz"):
        arr[c] = xyz[:, i]
    arr["intensity"] = xyz[:, 3] if xyz.shape[1] > 3 else 0.0
    arr["reflectivity"] = np.arange(xyz.shape[0]) % 65535
    arr["range"] = 1234
    fields = [PointField(n, dt.fields[n][1], pointcloud2.DATATYPE_OF[dt.fields[n][0].name.lstrip("<>")])
              for n in dt.names]
    return fields, arr.tobytes()


@pytest.mark.parametrize("bigendian", [False, True])
def test_pointcloud2_ouster_layout_decodes_bit_exact(real, bigendian):
    fields, data = _ouster_bytes(real, bigendian)
    msg = PointCloud2(1, real.shape[0], tuple(fields), bigendian, 48, 48 * real.shape[0], data, stamp_ns=7,
                      frame_id="os_sensor")
    scan = pointcloud2.decode(msg)
    assert np.array_equal(_bits(scan.points), _bits(real[:, :3])) and np.array_equal(_bits(scan.intensity), _bits(real[:, 3]))
    assert (scan.stamp_ns, scan.frame_id, scan.intensity_type) == (7, "os_sensor", "float32")


def test_pointcloud2_organised_with_row_padding_drops_nan_points(real):
    xyz = real[:1000].copy()
    xyz[::7, 0] = np.nan  # missing returns of an organised cloud
    fields, data = _ouster_bytes(xyz)
    rows = np.frombuffer(data, np.uint8).reshape(10, 100 * 48)
    padded = np.concatenate([rows, np.zeros((10, 16), np.uint8)], axis=1).tobytes()  # row_step > width x step
    scan = pointcloud2.decode(PointCloud2(10, 100, tuple(fields), False, 48, 100 * 48 + 16, padded))
    keep = np.isfinite(xyz[:, 0])
    assert np.array_equal(_bits(scan.points), _bits(xyz[keep, :3]))


# -- the intensity scale ---------------------------------------------------------------------


def test_remission_scale_reads_the_stored_type_and_range():
    assert remission_scale(np.array([0.0, 255.0]), "uint8") == 1 / 255
    assert remission_scale(np.array([0.0, 900.0]), "uint16") == 1 / 65535
    assert remission_scale(np.array([0.0, 0.7]), "float32") == 1.0
    assert remission_scale(np.array([0.0, 200.0]), "float32") == 1 / 255
    assert remission_scale(np.array([0.0, 4000.0]), "float32") == 1 / 4000


# -- malformed files: refused by name and cause ------------------------------------------------

_HEAD = ("VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {w}\nHEIGHT 1\n"
         "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {mode}\n")


def _pcd(head: str, body: bytes = b"") -> bytes:
    return head.encode() + body


_PTS = np.random.default_rng(0).normal(0, 10, (200, 4)).astype("<f4")
_GOOD = _HEAD.format(w=200, n=200, mode="binary")
BAD_PCD = {
    "points_against_width": (_pcd(_HEAD.format(w=200, n=150, mode="binary"), _PTS.tobytes()), "WIDTH x HEIGHT"),
    "size_list_short": (_pcd(_GOOD.replace("SIZE 4 4 4 4", "SIZE 4 4 4"), _PTS.tobytes()), "SIZE has 3 entries"),
    "size_type_impossible": (_pcd(_GOOD.replace("SIZE 4 4 4 4", "SIZE 4 4 4 2"), _PTS.tobytes()), "TYPE F with SIZE 2"),
    "count_list_long": (_pcd(_GOOD.replace("COUNT 1 1 1 1", "COUNT 1 1 1 1 1"), _PTS.tobytes()), "COUNT has 5"),
    "count_zero": (_pcd(_GOOD.replace("COUNT 1 1 1 1", "COUNT 1 1 1 0"), _PTS.tobytes()), "COUNT 0"),
    "unknown_type": (_pcd(_GOOD.replace("TYPE F F F F", "TYPE F F F Q"), _PTS.tobytes()), "TYPE Q"),
    "truncated_binary": (_pcd(_GOOD, _PTS.tobytes()[:-5]), "truncated"),
    "ascii_short": (_pcd(_HEAD.format(w=3, n=3, mode="ascii"), b"1 2 3 4\n5 6 7 8\n"), "POINTS 3"),
    "ascii_not_numbers": (_pcd(_HEAD.format(w=2, n=2, mode="ascii"), b"1 2 3 4\n5 six 7 8\n"), "numbers"),
    "compressed_raw_size": (_pcd(_HEAD.format(w=200, n=200, mode="binary_compressed"),
                                 struct.pack("<II", 10, 999) + b"\0" * 10), "raw size 999"),
    "compressed_cut": (_pcd(_HEAD.format(w=200, n=200, mode="binary_compressed"),
                            struct.pack("<II", 5000, 3200) + b"\0" * 100), "truncated"),
    "compressed_garbage": (_pcd(_HEAD.format(w=200, n=200, mode="binary_compressed"),
                                struct.pack("<II", 4, 3200) + b"\xff\xff\xff\xff"), "LZF"),
    "no_data_line": (b"VERSION 0.7\nFIELDS x y z\n", "no DATA line"),
    "unknown_data_mode": (_pcd(_HEAD.format(w=200, n=200, mode="zipped"), _PTS.tobytes()), "DATA 'zipped'"),
    "no_xyz": (_pcd(_GOOD.replace("FIELDS x y z intensity", "FIELDS a b c intensity"), _PTS.tobytes()), "no field x"),
    "zero_points": (_pcd(_HEAD.format(w=0, n=0, mode="binary")), "0 points"),
    "all_nan": (_pcd(_GOOD, np.full((200, 4), np.nan, "<f4").tobytes()), "all 200 points"),
    "width_not_integer": (_pcd(_GOOD.replace("WIDTH 200", "WIDTH lots"), _PTS.tobytes()), "WIDTH"),
    "duplicate_field": (_pcd(_GOOD.replace("FIELDS x y z intensity", "FIELDS x y z x"), _PTS.tobytes()), "twice"),
    "unknown_header_key": (_pcd(_GOOD.replace("VIEWPOINT", "COLOURS 3\nVIEWPOINT"), _PTS.tobytes()),
                           "unknown PCD header line"),
    "not_a_pcd": (b"\x00\x01binary junk\n", "does not start like one"),
}


@pytest.mark.parametrize("case", sorted(BAD_PCD))
def test_malformed_pcd_is_refused_naming_the_file_and_cause(tmp_path, case):
    data, needle = BAD_PCD[case]
    path = tmp_path / f"{case}.pcd"
    path.write_bytes(data)
    with pytest.raises(InputError) as info:
        read_points(path)
    assert str(path) in str(info.value) and needle in str(info.value), str(info.value)


def _cloud(**kw) -> PointCloud2:
    fields = (PointField("x", 0, 7), PointField("y", 4, 7), PointField("z", 8, 7), PointField("intensity", 12, 7))
    base = dict(height=1, width=200, fields=fields, is_bigendian=False, point_step=16, row_step=16 * 200,
                data=_PTS.tobytes())
    return PointCloud2(**{**base, **kw})


BAD_CLOUD = {
    "point_step_short": (_cloud(point_step=12, row_step=12 * 200, data=_PTS.tobytes()[: 12 * 200]), "point_step is 12"),
    "data_length": (_cloud(data=_PTS.tobytes()[:-16]), "row_step x height"),
    "row_step_short": (_cloud(row_step=100), "row_step 100"),
    "no_z": (_cloud(fields=(PointField("x", 0, 7), PointField("y", 4, 7), PointField("intensity", 12, 7))), "no field z"),
    "all_nan": (_cloud(data=np.full((200, 4), np.nan, "<f4").tobytes()), "all 200 points"),
    "zero_points": (_cloud(width=0, row_step=0, data=b""), "0 points"),
    "overlap": (_cloud(fields=(PointField("x", 0, 7), PointField("y", 2, 7), PointField("z", 8, 7))), "overlap"),
    "unknown_datatype": (_cloud(fields=(PointField("x", 0, 9), PointField("y", 4, 7), PointField("z", 8, 7))),
                         "datatype 9"),
    "no_fields": (_cloud(fields=()), "no fields"),
    "negative_width": (_cloud(width=-1), "width"),
}


@pytest.mark.parametrize("case", sorted(BAD_CLOUD))
def test_malformed_pointcloud2_is_refused_naming_the_cause(case):
    msg, needle = BAD_CLOUD[case]
    with pytest.raises(InputError) as info:
        pointcloud2.decode(msg, "bag.mcap /points @ 5")
    assert "bag.mcap /points @ 5" in str(info.value) and needle in str(info.value), str(info.value)


def test_bad_las_header_and_content_mismatch_are_refused(tmp_path):
    (tmp_path / "bad.las").write_bytes(b"LASF" + b"\x00" * 50)
    (tmp_path / "cloud.pcd").write_bytes(b"ply\nformat ascii 1.0\n")
    (tmp_path / "cloud.npy").write_bytes(b"VERSION 0.7\nFIELDS x y z\n")
    for name, needle in (("bad.las", "not a readable LAS"), ("cloud.pcd", "looks like PLY"), ("cloud.npy", "looks like PCD")):
        with pytest.raises(InputError) as info:
            readers.read_scan(tmp_path / name)
        assert str(tmp_path / name) in str(info.value) and needle in str(info.value), str(info.value)


def test_a_missing_format_library_names_the_extra(tmp_path, monkeypatch):
    (tmp_path / "scan.las").write_bytes(b"LASF" + b"\x00" * 400)
    monkeypatch.setitem(sys.modules, "laspy", None)  # the base install
    with pytest.raises(InputError, match=r"pip install 'diffssc\[formats\]'"):
        read_points(tmp_path / "scan.las")


def test_the_python_lzf_decoder_refuses_damaged_streams():
    for stream, size in ((b"\x05ab", 6), (b"\x00a\xe0", 10), (b"\x00a\x20\x05", 5), (b"\x00a", 3)):
        with pytest.raises(InputError, match="LZF"):
            lzf._decompress_py(stream, size, "x.pcd")


# -- random PointCloud2 layouts round-trip ----------------------------------------------------

_FLOAT = ("float32", "float64")


@st.composite
def layouts(draw):
    n = draw(st.integers(1, 40))
    extra = draw(st.lists(st.sampled_from(sorted(DATATYPES.values())), max_size=4))
    types = [draw(st.sampled_from(_FLOAT)) for _ in range(3)] + extra
    names = ["x", "y", "z"] + [f"f{i}" for i in range(len(extra))]
    order = draw(st.permutations(range(len(names))))
    gaps = [draw(st.integers(0, 5)) for _ in names]
    return n, [names[i] for i in order], [types[i] for i in order], gaps, draw(st.booleans()), draw(st.integers(0, 9))


@settings(max_examples=60, deadline=None)
@given(layouts())
def test_random_pointcloud2_layouts_round_trip(layout):
    n, names, types, gaps, bigendian, row_pad = layout
    o = ">" if bigendian else "<"
    offsets, pos = [], 0
    for t, gap in zip(types, gaps):
        pos += gap
        offsets.append(pos)
        pos += np.dtype(t).itemsize
    step = pos + gaps[0]
    dt = np.dtype({"names": names, "formats": [o + np.dtype(t).str[1:] for t in types], "offsets": offsets,
                   "itemsize": step})
    rng = np.random.default_rng(n)
    arr = np.zeros(n, dt)
    for name, t in zip(names, types):
        info = np.iinfo(t) if np.dtype(t).kind in "iu" else None
        arr[name] = rng.integers(info.min, info.max, n, endpoint=True) if info else rng.normal(0, 50, n)
    data = arr.tobytes() + b"\0" * row_pad
    fields = tuple(PointField(nm, off, pointcloud2.DATATYPE_OF[t]) for nm, off, t in zip(names, offsets, types))
    msg = PointCloud2(1, n, fields, bigendian, step, step * n + row_pad, data)
    back = pointcloud2.decode_array(msg)
    for name in names:
        assert np.array_equal(back[name], arr[name])
    scan = pointcloud2.decode(msg)
    assert np.array_equal(scan.points, np.stack([arr[c].astype(np.float32) for c in "xyz"], axis=1))
    enc = pointcloud2.encode({c: scan.points[:, i] for i, c in enumerate("xyz")}, bigendian=bigendian, point_step=20)
    assert np.array_equal(pointcloud2.decode(enc).points, scan.points)


def test_scan_item_frame_and_folder_suffixes(tmp_path):
    for name in ("000001.pcd", "000002.ply", "000003.pcd.bin", "notes.txt"):
        (tmp_path / name).write_bytes(b"")
    assert [it.frame for it in find_scans(tmp_path)] == ["000001", "000002", "000003"]
    assert readers.scan_suffix(Path("a.PCD")) == ".pcd" and readers.scan_suffix(Path(".pcd")) is None


# -- through `diffssc complete` ----------------------------------------------------------------


def _by_kind(out: Path) -> dict[tuple[str, str], bytes]:
    """A run's output files keyed by (folder, suffix): one scan's outputs, whatever its name."""
    return {(p.parent.name, p.suffix): p.read_bytes() for p in (out / "sequences").rglob("*") if p.is_file()}


@pytest.mark.slow  # five completions of the real scan with the shipped student (about 20 s)
def test_completion_of_every_float32_format_equals_the_bin_completion(real, kitti_full, tmp_path, capsys):
    from helpers import journal_records
    from test_bags import TOPIC, cloud_message, ouster_points, store_of, write_input_bag

    from diffssc.cli import main

    model = Path(__file__).resolve().parents[1] / "models" / "diffssc-synth-cpu" / "students" / "s2"
    flags = ["--model", str(model), "--points", "20000", "--no-png", "--threads", "2"]
    assert main(["complete", str(kitti_full.joinpath(*REAL)), *flags, "--out", str(tmp_path / "bin")]) == 0
    want = _by_kind(tmp_path / "bin")
    root = tmp_path / "root" / "sequences"
    for seq in ("00", "01", "02"):
        (root / seq / "velodyne").mkdir(parents=True)
    pypcd4.PointCloud.from_xyzi_points(real).save(root / "00" / "velodyne" / "000000.pcd",
                                                  encoding=pypcd4.Encoding.BINARY_COMPRESSED)
    head = f"ply\nformat ascii 1.0\nelement vertex {real.shape[0]}\nproperty float x\nproperty float y\n"
    rows = "\n".join(" ".join(f"{v:.9g}" for v in row) for row in real.tolist())
    (root / "01" / "velodyne" / "000000.ply").write_text(head + "property float z\nproperty float intensity\n"
                                                         "end_header\n" + rows + "\n")
    np.save(root / "02" / "velodyne" / "000000.npy", real)
    for case in ("truncated_binary", "points_against_width", "all_nan"):  # bad scans beside the good one
        (root / "00" / "velodyne" / f"{case}.pcd").write_bytes(BAD_PCD[case][0])
    assert main(["complete", str(root.parent), *flags, "--out", str(tmp_path / "files")]) == 1  # 3 scans failed
    err = capsys.readouterr().err
    assert "Traceback" not in err and all(f"{case}.pcd" in err for case in ("truncated_binary", "all_nan"))
    for seq in ("00", "01", "02"):
        got = {(p.parent.name, p.suffix): p.read_bytes()
               for p in (tmp_path / "files" / "sequences" / seq).rglob("000000.*")}
        assert got == want, seq  # PCD, PLY (ascii), NPY: the .bin completion byte for byte
    failed = {r["scan"] for r in journal_records(tmp_path / "files")[1:] if r.get("kind") == "failed"}
    assert failed == {f"00/{case}" for case in ("truncated_binary", "points_against_width", "all_nan")}
    arr = ouster_points(real, 64)  # an organised Ouster cloud, the cells past the scan NaN
    arr["intensity"].reshape(-1)[: real.shape[0]] = real[:, 3]  # float remission as stored (scale 1)
    bag = write_input_bag(tmp_path / "drive", "mcap-file", [(TOPIC, 1, cloud_message(store_of("mcap-file"), arr, 7))])
    assert main(["complete", str(bag), *flags, "--out", str(tmp_path / "bag")]) == 0
    assert _by_kind(tmp_path / "bag") == want  # the PointCloud2 message: the same bytes


def test_completion_columns_pack_rgb_as_pcl_and_name_raw_ids():
    from diffssc_runtime.io import classes
    from diffssc_runtime.io.completion_cloud import COLUMNS, completion_columns, unpack_rgb

    lab = np.array([0, 1, 9, 19])
    probs = np.eye(20, dtype=np.float32)[lab] * 0.5
    cols = completion_columns(np.arange(12, dtype=np.float32).reshape(4, 3), lab, probs, np.array([0, 1, 1, 0], bool))
    assert tuple(cols) == COLUMNS
    assert np.array_equal(cols["label"], classes.to_raw(lab)) and cols["label"].dtype == np.uint16
    assert np.array_equal(unpack_rgb(cols["rgb"]), classes.colors_rgb(lab))
    assert cols["rgb"].view(np.uint32)[1] == (int(classes.colors_rgb(lab)[1, 0]) << 16) | (
        int(classes.colors_rgb(lab)[1, 1]) << 8) | int(classes.colors_rgb(lab)[1, 2])
    assert np.array_equal(cols["prob"], np.full(4, 0.5, np.float32)) and cols["generated"].tolist() == [0, 1, 1, 0]
    back = pointcloud2.decode_array(pointcloud2.encode(cols))
    assert all(np.array_equal(back[k], cols[k]) for k in COLUMNS)


def test_a_missing_format_library_is_refused_before_the_model_loads(tmp_path, monkeypatch, capsys):
    from helpers import refused

    (tmp_path / "scans").mkdir()
    (tmp_path / "scans" / "000000.las").write_bytes(b"LASF" + b"\x00" * 400)
    monkeypatch.setitem(sys.modules, "laspy", None)  # the base install
    err = refused(["complete", str(tmp_path / "scans"), "--model", str(tmp_path / "no-model"), "--out",
                   str(tmp_path / "out")], capsys, "000000.las", "pip install 'diffssc[formats]'")
    assert "no-model" not in err and not (tmp_path / "out").exists()


def test_our_pcd_output_reads_back_with_pypcd4(tmp_path):
    from diffssc_runtime.io import pcd
    from diffssc_runtime.io.completion_cloud import COLUMNS, completion_columns

    rng = np.random.default_rng(3)
    lab = rng.integers(0, 20, 500)
    cols = completion_columns(rng.normal(0, 20, (500, 3)).astype(np.float32), lab,
                              rng.dirichlet(np.ones(20), 500).astype(np.float32), rng.random(500) < 0.6)
    for binary in (True, False):
        path = tmp_path / f"out_{binary}.pcd"
        pcd.write_pcd(path, cols, binary=binary)
        back = pypcd4.PointCloud.from_path(path)  # the independent reader
        assert tuple(back.fields) == COLUMNS and back.points == 500
        arr = back.numpy()
        for i, name in enumerate(COLUMNS):
            got = arr[:, i].astype(cols[name].dtype)
            if name == "rgb":  # packed bits: compare as the uint32 PCL packs
                got = arr[:, i].astype(np.float32)
                assert np.array_equal(got.view(np.uint32), cols[name].view(np.uint32)), name
            else:
                assert np.array_equal(got, cols[name]), name
