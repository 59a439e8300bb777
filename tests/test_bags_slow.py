"""The bag acceptance runs (slow: the exported tiny model): a bag of 20 synthetic scans in an
Ouster-like layout (x, y, z, intensity float32, t uint32, reflectivity, ring, ambient uint16,
range uint32, padding, point_step 48, organised with NaN cells), written by rosbags once as a
ROS 2 sqlite3 bag folder and once as an MCAP file. ``diffssc complete BAG --topic
/os_cloud_node/points --out-bag OUT.mcap`` completes every message of the sqlite3 bag; the MCAP
bag's run is killed (kill -9) at four moments seen in its ``--out`` (the journal started, a scan's
first output, a scan recorded, the output bag being assembled) and rerun, and its output bag is
the uninterrupted run's, message for message and byte for byte."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from helpers import output_bytes, small_scan
from test_bags import TOPIC, cloud_message, ouster_points, read_bag, same_columns, store_of, write_input_bag
from test_faults_slow import COMPLETION_STAGES, _completion_event, _kill_loop

from diffssc.cli import main
from diffssc_runtime.io import completion_cloud, pcd, pointcloud2

pytestmark = pytest.mark.slow

SCANS = 20
STAMP0 = 1_700_000_000_000_000_000
PERIOD_NS = 100_000_000  # a 10 Hz sensor


@pytest.fixture(scope="module")
def ouster_bags(tmp_path_factory) -> dict[str, Path]:
    """The 20-scan bag as a ROS 2 sqlite3 folder and as an MCAP file (rosbags writes both)."""
    base = tmp_path_factory.mktemp("ouster")
    found = {}
    for layout in ("ros2-sqlite3-folder", "mcap-file"):
        store = store_of(layout)
        msgs = [(TOPIC, STAMP0 + i * PERIOD_NS + 3_000_000,  # recorded 3 ms after the sweep's stamp
                 cloud_message(store, ouster_points(small_scan(i), 16), STAMP0 + i * PERIOD_NS, "os_lidar"))
                for i in range(SCANS)]
        found[layout] = write_input_bag(base / layout.replace("-", "_"), layout, msgs, others=("/os_cloud_node/imu",))
    return found


def _bag_event(out: Path, stage: str) -> Callable[[], bool]:
    """The completion run's kill moments (``test_faults_slow``: its journal header written, a
    scan's first output, one more scan recorded), then one more: the output bag being assembled
    (its temporary folder beside it; or just renamed into place, should the poll miss the
    temporary's 50 ms)."""
    if stage != "bag":
        return _completion_event(out, stage)
    return lambda: any(p.name.startswith((".completed.mcap.", "completed.mcap")) for p in out.iterdir())


def _argv(model: Path, bag: Path, out: Path) -> list[str]:
    return ["complete", str(bag), "--topic", TOPIC, "--model", str(model), "--steps", "2", "--seed", "5",
            "--out", str(out), "--no-png", "--out-bag", str(out / "completed.mcap")]


def test_the_ouster_bag_completes_every_message_and_a_killed_run_resumes_to_the_same_bag(tiny_model, ouster_bags,
                                                                                      tmp_path):
    ref = tmp_path / "ref"
    assert main(_argv(tiny_model["model"], ouster_bags["ros2-sqlite3-folder"], ref)) == 0
    got = read_bag(ref / "completed.mcap")
    inputs = [m for t, _, m, _ in got if t == TOPIC]
    completed = [(log, m) for t, log, m, _ in got if t == f"{TOPIC}/completed"]
    assert len(inputs) == len(completed) == SCANS and len(got) == 2 * SCANS
    for i, (log, msg) in enumerate(completed):
        assert log == STAMP0 + i * PERIOD_NS + 3_000_000  # the input's record time
        assert pointcloud2._stamp_ns(msg) == STAMP0 + i * PERIOD_NS and msg.header.frame_id == "os_lidar"
        sec, nsec = divmod(STAMP0 + i * PERIOD_NS, 1_000_000_000)
        frame = f"{sec}.{nsec:09d}"
        arr = pcd.read_pcd_array(ref / "sequences" / "os_cloud_node_points" / "predictions" / f"{frame}.pcd")
        assert same_columns(pointcloud2.decode_array(msg), {k: arr[k] for k in completion_cloud.COLUMNS})
        assert arr["generated"].any() and not arr["generated"].all()
    assert [bytes(m.data) == ouster_points(small_scan(i), 16).tobytes() for i, m in enumerate(inputs)] == [True] * SCANS

    out = tmp_path / "out"
    argv = [sys.executable, "-m", "diffssc.cli", *_argv(tiny_model["model"], ouster_bags["mcap-file"], out)]
    _kill_loop((*COMPLETION_STAGES, "bag"), lambda: argv, lambda stage: _bag_event(out, stage), tmp_path)
    bag = out / "completed.mcap"  # killed while it was assembled: no bag, or the whole one
    assert not bag.exists() or bag.read_bytes() == (ref / "completed.mcap").read_bytes()
    assert main(argv[3:]) == 0
    assert output_bytes(out) == output_bytes(ref)  # the completions, scan by scan (the bags aside)
    assert [(t, log, raw) for t, log, _, raw in read_bag(out / "completed.mcap")] == [
        (t, log, raw) for t, log, _, raw in got]
    assert (out / "completed.mcap").read_bytes() == (ref / "completed.mcap").read_bytes()
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []  # the killed writer's temporary is gone
