"""The synthetic world against real scans: the statistics of ``diffssc data compare``, the measured
remission model, the segmenter's training augmentations and ``diffssc evaluate-segmenter``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import small_scan

from diffssc.augment import AugmentConfig, augment_scan, ring_ids
from diffssc.cli import main
from diffssc_runtime.errors import InputError
from diffssc_runtime.io import classes
from diffssc_runtime.scoring.scan_statistics import ScanStatistics
from diffssc_runtime.synth.lidar import REMISSION_LUT, LidarConfig, draw_remission
from diffssc_runtime.synth.scene import RAW


def test_measured_remission_has_the_measured_zeros_mean_and_spread():
    """The figures of the three real scans (docs/data.md): zero share, non-zero mean and std."""
    z = np.random.default_rng(0).standard_normal(400_000)
    for name, (zero, mean, std) in {"car": (0.45, 0.27, 0.18), "building": (0.024, 0.438, 0.137),
                                    "road": (0.13, 0.24, 0.086), "pole": (0.273, 0.273, 0.14)}.items():
        r = draw_remission(np.full(len(z), RAW[name]), z)
        nz = r[r > 0]
        assert abs((r == 0).mean() - zero) < 0.005, name
        assert abs(nz.mean() - mean) < 0.01 and abs(nz.std() - std) < 0.01, name
        assert r.max() <= 1.0 and np.allclose(r * 100, np.round(r * 100))  # steps of 0.01, as stored


def test_flat_remission_is_the_first_world():
    raw = np.array([RAW["road"], RAW["vegetation"]] * 5)
    z = np.random.default_rng(1).standard_normal(10)
    np.testing.assert_array_equal(draw_remission(raw, z, "flat", 0.05), np.clip(REMISSION_LUT[raw] + 0.05 * z, 0, 1))
    with pytest.raises(InputError, match="lidar.remission"):
        LidarConfig(remission="shiny")


def test_statistics_find_the_simulated_beams_and_sum_to_one():
    scan = small_scan(0)  # 16 beams from +2 to -24.8 deg
    stats = ScanStatistics()
    stats.add(scan)
    s = stats.summary()
    assert s["rings"] == 16 and abs(s["spacing_upper_deg"] - 26.8 / 15) < 0.1 and abs(s["spacing_lower_deg"] - 26.8 / 15) < 0.1
    assert abs(sum(s["range_share"]) - 1.0) < 0.02  # beyond 80 m is left out
    assert list(s["classes"]) == ["unlabeled"]  # no labels: one class of every point
    assert s["points_per_scan"] == len(scan)


def test_statistics_per_class_and_object_sizes():
    rng = np.random.default_rng(0)
    car = np.concatenate([rng.uniform([5, -1, -1.7], [9, 1, -0.3], (200, 3)), np.full((200, 1), 0.1)], axis=1)
    road = np.concatenate([rng.uniform([-20, -20, -1.73], [20, 20, -1.72], (500, 3)), np.full((500, 1), 0.3)], axis=1)
    scan = np.concatenate([car, road]).astype(np.float32)
    raw = np.concatenate([np.full(200, 10 | (7 << 16)), np.full(500, 40)]).astype(np.uint32)  # car instance 7, road
    stats = ScanStatistics()
    stats.add(scan, raw)
    s = stats.summary()["classes"]
    assert abs(s["car"]["points_share"] - 200 / 700) < 1e-9 and abs(s["car"]["remission_mean"] - 0.1) < 1e-6
    assert s["car"]["objects"] == 1 and s["car"]["size_median_lwh"][0] == pytest.approx(4.0, abs=0.1)
    assert abs(s["road"]["height_mean"]) < 0.01 and abs(s["car"]["height_mean"] - 0.72) < 0.05


@pytest.mark.slow
def test_compare_writes_the_table_json_and_plot(tiny_model, tmp_path, capsys):
    synth = tiny_model["data"]
    assert main(["data", "compare", str(synth), str(synth), "--out", str(tmp_path / "c"), "--scans", "4"]) == 0
    table = capsys.readouterr().out
    assert "| rings per scan (point order) | 16 | 16 |" in table and "| road |" in table
    d = json.loads((tmp_path / "c" / "compare.json").read_text())
    assert d["real"]["scans"] == 4 and d["synthetic"]["rings"] == 16
    assert (tmp_path / "c" / "compare.png").stat().st_size > 10_000
    assert (tmp_path / "c" / "compare.md").read_text() + "\n" == table


# -- augmentations ---------------------------------------------------------------------------


def test_augmentations_off_change_nothing_and_draw_nothing():
    scan, labels = small_scan(0), np.arange(len(small_scan(0)))
    rng = np.random.default_rng(0)
    out, lab = augment_scan(scan, labels, AugmentConfig(), rng)
    assert out is scan and lab is labels
    assert rng.random() == np.random.default_rng(0).random()


def test_each_augmentation_does_what_it_says():
    scan = small_scan(0)
    labels = np.arange(len(scan))
    rng = lambda: np.random.default_rng(3)  # noqa: E731
    rot, lab = augment_scan(scan, labels, AugmentConfig(rotate=True), rng())
    np.testing.assert_allclose(np.linalg.norm(rot[:, :3], axis=1), np.linalg.norm(scan[:, :3], axis=1), rtol=1e-5)
    np.testing.assert_array_equal(rot[:, 2:], scan[:, 2:])
    assert not np.allclose(rot[:, :2], scan[:, :2]) and (lab == labels).all()
    off, _ = augment_scan(scan, labels, AugmentConfig(remission_dropout=0.999), rng())
    assert (off[:, 3] == 0).all() and np.array_equal(off[:, :3], scan[:, :3])
    beams, lab = augment_scan(scan, labels, AugmentConfig(beam_dropout=0.5), rng())
    kept = set(ring_ids(beams[:, :3]))
    all_rings = ring_ids(scan[:, :3])
    assert 0 < len(kept) < len(set(all_rings))
    assert set(lab) == set(np.flatnonzero(np.isin(all_rings, list(kept))))  # whole rings go, labels follow
    drop, lab = augment_scan(scan, labels, AugmentConfig(point_dropout=0.5), rng())
    assert len(drop) < len(scan) and np.array_equal(drop, scan[lab])
    a = augment_scan(scan, labels, AugmentConfig(rotate=True, flip=True, scale=0.1, remission_noise=0.1), rng())[0]
    b = augment_scan(scan, labels, AugmentConfig(rotate=True, flip=True, scale=0.1, remission_noise=0.1), rng())[0]
    np.testing.assert_array_equal(a, b)  # same rng, same bytes
    assert 0 <= a[:, 3].min() and a[:, 3].max() <= 1


def test_tilt_and_translation_move_the_ground_and_keep_distances():
    scan = small_scan(0)
    labels = np.arange(len(scan))
    rng = np.random.default_rng(5)
    tilted, lab = augment_scan(scan, labels, AugmentConfig(tilt=5.0), rng)
    np.testing.assert_allclose(np.linalg.norm(tilted[:, :3], axis=1), np.linalg.norm(scan[:, :3], axis=1), rtol=1e-5)
    np.testing.assert_array_equal(tilted[:, 3], scan[:, 3])
    # a tilt of at most 5 deg about the sensor moves a point by at most 2 sin(2.5 deg) sqrt(2) of its range
    moved = np.linalg.norm(tilted[:, :3] - scan[:, :3], axis=1)
    assert 0 < moved.max() <= 2 * np.sin(np.radians(2.5)) * np.sqrt(2) * np.linalg.norm(scan[:, :3], axis=1).max()
    shifted, lab = augment_scan(scan, labels, AugmentConfig(translate=0.2), np.random.default_rng(5))
    delta = shifted[:, :3] - scan[:, :3]  # one shift for the whole scan
    np.testing.assert_allclose(delta, np.broadcast_to(delta[0], delta.shape), atol=1e-5)
    assert np.abs(delta[0]).max() > 0 and (lab == labels).all()
    for bad in ({"tilt": 11.0}, {"tilt": -1.0}, {"translate": 2.5}):
        with pytest.raises(InputError, match=f"augment.{next(iter(bad))}"):
            AugmentConfig(**bad)


def test_augmentations_are_for_the_segmenter_only():
    from diffssc.config import Config, load_config

    d = load_config("tiny").to_dict()
    d["training"]["diffusion"]["augment"] = {"rotate": True}
    with pytest.raises(InputError, match="segmenter only"):
        Config.from_dict(d)
    with pytest.raises(InputError, match="augment.scale"):
        AugmentConfig(scale=1.5)


# -- evaluate-segmenter ----------------------------------------------------------------------


class _Oracle:
    """A pipeline whose segmenter answers the labels it is handed (``prepare_scan`` as the real one)."""

    num_classes = classes.NUM_CLASSES

    def __init__(self, answer) -> None:  # noqa: ANN001
        self.answer = answer

    def prepare_scan(self, scan: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return scan, np.arange(len(scan))

    def segment(self, scan: np.ndarray) -> np.ndarray:
        return np.eye(self.num_classes)[self.answer(scan)]


def test_segmenter_scores_by_hand(tmp_path):
    from diffssc_runtime.io import kitti
    from diffssc_runtime.scoring.segmenter import score_segmenter

    seq = tmp_path / "sequences" / "00"
    scan = np.zeros((4, 4), np.float32)
    scan[:, 0] = [0, 1, 2, 3]
    kitti.write_scan(seq / "velodyne" / "000000.bin", scan)
    kitti.write_label(seq / "labels" / "000000.label", np.array([40, 40, 10, 0], np.uint32))  # road road car unlabelled
    road, car = 9, 1
    r = score_segmenter(_Oracle(lambda s: np.array([road, car, car, road])), tmp_path)
    assert r["scans"][0]["accuracy"] == pytest.approx(100 * 2 / 3, abs=0.01)  # the unlabelled point is ignored
    assert r["all"]["per_class"] == {"car": 50.0, "road": 50.0} and r["all"]["miou"] == 50.0


@pytest.mark.slow
def test_evaluate_segmenter_on_the_real_scans(tiny_model, kitti_full, capsys):
    assert main(["evaluate-segmenter", str(kitti_full), "--model", str(tiny_model["model"]), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert [s["scan"] for s in r["scans"]] == ["00/000000", "00/000001", "00/000002"]
    assert 0 <= r["all"]["accuracy"] <= 100 and "road" in r["all"]["per_class"]


@pytest.mark.slow
def test_the_shipped_segmenter_on_the_real_scans(kitti_full, capsys):
    """The README's real-scan rows (issue bars: accuracy >= 70 %, mIoU >= 30 % on each scan)."""
    model = Path(__file__).resolve().parents[1] / "models" / "diffssc-synth-cpu"
    assert main(["evaluate-segmenter", str(kitti_full), "--model", str(model), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    for s in r["scans"]:
        assert s["accuracy"] >= SHIPPED_ACCURACY and s["miou"] >= SHIPPED_MIOU, s


#: What the shipped segmenter scores at least on each real scan (README, "The real scan"): the
#: bars of the real-scan issue (1.3 scores 75.0-75.5 % / 41.0-42.0 %).
SHIPPED_ACCURACY, SHIPPED_MIOU = 70.0, 30.0


# -- the world's sensor and street options ---------------------------------------------------


def test_hdl64e_layout_has_the_two_blocks():
    el = np.degrees(LidarConfig(layout="hdl64e").elevations())
    gaps = -np.diff(el)
    assert len(el) == 64 and el[0] == 2.0 and abs(el[-1] + 24.8) < 1e-9
    assert np.allclose(gaps[:31], 10.33 / 31) and np.allclose(gaps[32:], gaps[32])  # 1/3 deg, then about 1/2
    assert 0.5 < gaps[40] < 0.53
    np.testing.assert_allclose(np.degrees(LidarConfig().elevations()), np.linspace(2.0, -24.8, 64))


def test_a_world_with_curbs_and_hedges(tmp_path):
    import argparse

    from diffssc_commands.data import synth_main

    world = tmp_path / "world.json"
    world.write_text(json.dumps({"scene": {"curb_height": 0.12, "hedges_per_100m": 20.0}}))
    args = dict(out=str(tmp_path / "w"), sequences=1, frames=1, seed=0, first_sequence=0, beams=32,
                azimuth_steps=800, no_gt=True, world=str(world))
    assert synth_main(argparse.Namespace(**args)) == 0
    assert synth_main(argparse.Namespace(**{**args, "out": str(tmp_path / "flat"), "world": None})) == 0
    from diffssc_runtime.scoring.scan_statistics import root_statistics

    curbs = root_statistics(tmp_path / "w").summary()["classes"]
    flat = root_statistics(tmp_path / "flat").summary()["classes"]
    assert abs(curbs["sidewalk"]["height_mean"] - 0.12) < 0.04 and abs(flat["sidewalk"]["height_mean"]) < 0.02
    assert curbs["vegetation"]["points_share"] > flat["vegetation"]["points_share"]
    world.write_text(json.dumps({"scene": {"curbs": 1}}))
    with pytest.raises(InputError, match="--world"):
        synth_main(argparse.Namespace(**args))
