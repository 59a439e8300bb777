"""Bad input to the side commands (bench, data compare, results, evaluate-segmenter, train) and
messages that name the cause: each refusal exits 2, names the flag or file and the fix, prints
no traceback, happens before any work and leaves no folder the user did not have. Also the PLY
header reader (a bad count is refused naming the file; a folder run goes on with the other
scans) and ``distill.teacher_guidance`` (checked with the range of ``--guidance``)."""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
from helpers import read_only, refused, small_config, synth_root

from diffssc.cli import main
from diffssc_runtime.errors import InputError
from diffssc_runtime.io import kitti
from diffssc_runtime.io.ply import read_ply, write_ply

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "models" / "diffssc-synth-cpu"


@dataclass(frozen=True)
class World:
    """What the corpus refers to: a tiny dataset, a segmenter and a diffusion run with a
    checkpoint each, config files and a scratch folder (per test)."""

    data: Path
    seg_run: Path
    diff_run: Path
    configs: Path


def _save_run(folder: Path, net: str) -> None:
    """A run folder with one checkpoint of ``net`` (untrained weights: enough for the refusals)."""
    import torch

    from diffssc.checkpoint import save_checkpoint
    from diffssc.tasks import build_model

    cfg = small_config(net)
    model = build_model(net, cfg)
    save_checkpoint(folder, net, 1, model, torch.optim.AdamW(model.parameters()), cfg)
    (folder / "config.json").write_text(cfg.to_json())


def _config_file(folder: Path, name: str, net: str, edit: Callable[[dict], None]) -> Path:
    d = small_config(net).to_dict()
    edit(d)
    path = folder / f"{name}.json"
    path.write_text(json.dumps(d))  # NaN is written as JSON's NaN literal, which json.loads reads
    return path


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> World:
    base = tmp_path_factory.mktemp("faults_commands")
    configs = base / "configs"
    configs.mkdir()
    _save_run(base / "segrun", "segmenter")
    _save_run(base / "diffrun", "diffusion")

    def no_steps(d: dict) -> None:
        d["training"]["segmenter"].update(max_steps=0, epochs=0)

    _config_file(configs, "no_steps", "segmenter", no_steps)
    for name, value in (("nan", math.nan), ("neg", -1e6)):
        _config_file(configs, f"guidance_{name}", "distill",
                     lambda d, v=value: d["distill"].update(teacher=str(base / "diffrun"), teacher_guidance=v))
    return World(synth_root(base), base / "segrun", base / "diffrun", configs)


# -- the corpus: (case id, argv of (world, tmp), words of the message, paths that must not exist) ----


def _train(w: World, tmp: Path, net: str, *extra: str, config: str = "tiny", out: str = "new/run") -> list[str]:
    return ["train", net, "--config", config, "--data", str(w.data), "--out", str(tmp / out), *extra]


def _compare(w: World, tmp: Path, out: Path, *extra: str) -> list[str]:
    return ["data", "compare", str(w.data), str(w.data), "--out", str(out), "--scans", "1", *extra]


def _file(tmp: Path) -> Path:
    (tmp / "a_file").write_text("mine")
    return tmp / "a_file"


CORPUS: list[tuple[str, Callable[[World, Path], list[str]], tuple[str, ...], tuple[str, ...]]] = [
    # counts: positive integers, refused by their flag; "all" or the default is the flag's absence
    ("bench-batch-scans-0", lambda w, t: ["bench", "batch", "--scans", "0"], ("--scans", "integer >= 1"), ()),
    ("bench-step-points-0", lambda w, t: ["bench", "step", "--points", "0"], ("--points", "integer >= 1"), ()),
    ("bench-step-repeats-0", lambda w, t: ["bench", "step", "--repeats", "0"], ("--repeats", "integer >= 1"), ()),
    ("bench-sparse-repeats-neg", lambda w, t: ["bench", "sparse", "--repeats", "-3"], ("--repeats",), ()),
    ("evaluate-segmenter-scans-neg",
     lambda w, t: ["evaluate-segmenter", str(w.data), "--model", str(SHIPPED), "--scans", "-1"],
     ("--scans", "integer >= 1"), ()),
    ("evaluate-segmenter-scans-0",
     lambda w, t: ["evaluate-segmenter", str(w.data), "--model", str(SHIPPED), "--scans", "0"],
     ("--scans", "integer >= 1"), ()),
    ("data-compare-scans-neg", lambda w, t: _compare(w, t, t / "c", "--scans", "-1"), ("--scans", "integer >= 1"), ("c",)),
    ("data-compare-scans-0", lambda w, t: _compare(w, t, t / "c", "--scans", "0"), ("--scans", "integer >= 1"), ("c",)),
    ("train-max-steps-0", lambda w, t: _train(w, t, "segmenter", "--max-steps", "0"), ("--max-steps",), ("new",)),
    # bench pipeline: the model folder is checked in this process, before the child starts
    ("bench-pipeline-no-model", lambda w, t: ["bench", "pipeline", "--model", str(t / "nonexist")],
     ("--model", "nonexist", "does not exist"), ()),
    ("bench-pipeline-not-a-model", lambda w, t: ["bench", "pipeline", "--model", str(t)],
     ("--model", "manifest.json"), ()),
    ("bench-batch-no-model", lambda w, t: ["bench", "batch", "--model", str(t / "nonexist"), "--scans", "1"],
     ("--model", "nonexist"), ()),
    # data compare --out: proven writable before the scans are read
    ("data-compare-out-is-a-file", lambda w, t: _compare(w, t, _file(t)), ("--out", "a_file", "choose another --out"), ()),
    ("data-compare-out-under-a-file", lambda w, t: _compare(w, t, _file(t) / "c"), ("--out", "a_file"), ()),
    # results
    ("results-empty-folder", lambda w, t: ["results", str(t)], ("evaluate.sh", "no evaluation rows"), ()),
    # train: --init and --resume, --init of another net, refusals before --out exists
    ("train-init-of-another-net", lambda w, t: _train(w, t, "diffusion", "--init", str(w.seg_run)),
     ("--init", "segmenter", "not 'diffusion'"), ("new",)),
    ("train-init-with-resume-of-a-run", lambda w, t: _resume_with_init(w, t, w.seg_run),
     ("--init", "--resume", "drop --init", "step_00000001"), ()),
    ("train-init-with-resume-no-checkpoint", lambda w, t: _train(w, t, "diffusion", "--init", str(w.diff_run), "--resume"),
     ("--resume", "no checkpoint", "drop --resume"), ("new",)),
    ("train-no-data", lambda w, t: _train(w, t, "segmenter", "--data", str(t / "nodata")), ("nodata",), ("new",)),
    ("train-no-steps", lambda w, t: _train(w, t, "segmenter", config=str(w.configs / "no_steps.json")),
     ("max_steps",), ("new",)),
    ("train-distill-guidance-nan", lambda w, t: _train(w, t, "distill", config=str(w.configs / "guidance_nan.json")),
     ("distill.teacher_guidance", "[0, 100]", "nan"), ("new",)),
    ("train-distill-guidance-neg", lambda w, t: _train(w, t, "distill", config=str(w.configs / "guidance_neg.json")),
     ("distill.teacher_guidance", "[0, 100]", "-1000000"), ("new",)),
]


def _copy_run(run: Path, dst: Path) -> Path:
    shutil.copytree(run, dst)
    return dst


def _resume_with_init(w: World, tmp: Path, init: Path) -> list[str]:
    """``train diffusion --resume --init INIT`` of a copy of the diffusion run, with its own config
    (so that, --init aside, the resume would go ahead)."""
    run = _copy_run(w.diff_run, tmp / "run")
    return _train(w, tmp, "diffusion", "--init", str(init), "--resume", "--max-steps", "2",
                  config=str(run / "config.json"), out="run")


@pytest.mark.parametrize("argv_of, needles, absent", [c[1:] for c in CORPUS], ids=[c[0] for c in CORPUS])
def test_bad_side_command_input_is_refused_naming_the_cause(argv_of, needles, absent, world: World, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture) -> None:
    before = sorted(p.name for p in tmp_path.iterdir())
    argv = argv_of(world, tmp_path)
    refused(argv, capsys, *needles)
    for name in absent:
        assert not (tmp_path / name).exists(), f"{name} was left behind by a refused run"
    assert "new" not in before


def test_a_refused_training_run_keeps_a_folder_the_user_had(world: World, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture) -> None:
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    refused(_train(world, tmp_path, "segmenter", "--data", str(tmp_path / "nodata"), out="mine"), capsys, "nodata")
    refused(_train(world, tmp_path, "segmenter", config=str(world.configs / "no_steps.json"), out="mine"), capsys)
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]


def test_init_with_resume_leaves_the_run_untouched(world: World, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    argv = _resume_with_init(world, tmp_path, world.diff_run)
    run = tmp_path / "run"
    files = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    refused(argv, capsys, "--init", "--resume")
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == files


# -- bench pipeline's child ------------------------------------------------------------------


def test_bench_pipeline_child_failure_is_its_error_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    model = tmp_path / "model"
    model.mkdir()
    shutil.copy(SHIPPED / "manifest.json", model / "manifest.json")  # passes the parent's check; no graphs
    err = refused(["bench", "pipeline", "--model", str(model)], capsys, "bench pipeline", str(model))
    assert len(err.strip().splitlines()) <= 3, err


# -- data compare --out read-only --------------------------------------------------------------


def test_data_compare_read_only_out_isrefused(world: World, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    with read_only(ro):
        refused(_compare(world, tmp_path, ro / "c"), capsys, "--out", "not writable")


# -- results ---------------------------------------------------------------------------------


def _score(iou: float = 30.0) -> dict:
    return {"volume": "pano", "frames": 1, "iou": iou, "miou": 20.0, "precision": 50.0, "recall": 40.0,
            "chamfer": 0.5, "per_class": {}}


def _rows(out: Path, name: str, kitti_json: object | None = None, log: str | None = None) -> None:
    out.mkdir(exist_ok=True)
    (out / f"{name}.kitti.json").write_text(json.dumps(_score() if kitti_json is None else kitti_json))
    (out / f"{name}.pano.json").write_text(json.dumps(_score()))
    if log is not None:
        (out / f"{name}.log").write_text(log)


def test_results_row_without_a_log_is_printed_with_a_dash(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    _rows(tmp_path, "A_full")
    _rows(tmp_path, "input", log="000000.bin: 100 points in -> 200 out in 1.50 s -> x\n")
    assert main(["results", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "\n\n\n" not in out  # no blank row
    rows = {ln.split(" | ")[0].lstrip("| "): ln for ln in out.splitlines() if ln.startswith("| ")}
    assert rows["**A: full pipeline**"].split(" | ")[6] == "-"
    assert rows["input scan only (segmented)"].split(" | ")[6] == "1.5"


@pytest.mark.parametrize("score", [[], {"iou": 30.0}, {"iou": "high", "miou": 1.0}, 3],
                         ids=["list", "no-miou", "text-iou", "number"])
def test_results_file_that_is_not_a_score_is_named(score: object, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    _rows(tmp_path, "A_full", kitti_json=score)
    refused(["results", str(tmp_path)], capsys, str(tmp_path / "A_full.kitti.json"), "diffssc evaluate --json",
             "rerun evaluate.sh")
    assert capsys.readouterr().out == ""


def test_results_plot_into_a_new_folder(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    pytest.importorskip("matplotlib")
    _rows(tmp_path / "eval", "steps_ddim_4", log="a: 1 points in -> 2 out in 2.00 s -> x\n")
    png = tmp_path / "nodir" / "x.png"
    assert main(["results", str(tmp_path / "eval"), "--plot", str(png)]) == 0
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert not [p for p in png.parent.iterdir() if p.name != "x.png"]  # no temporary left


def test_results_plot_path_that_cannot_be_written_is_refused_first(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    _rows(tmp_path / "eval", "A_full")
    blocker = _file(tmp_path)
    refused(["results", str(tmp_path / "eval"), "--plot", str(blocker / "x.png")], capsys, "--plot", "a_file")
    assert capsys.readouterr().out == ""  # no table before the refusal
    (tmp_path / "dir.png").mkdir()
    refused(["results", str(tmp_path / "eval"), "--plot", str(tmp_path / "dir.png")], capsys, "--plot", "a folder")


# -- distill.teacher_guidance ----------------------------------------------------------------


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, -1e6, -0.5, 100.5])
def test_distill_teacher_guidance_out_of_range_isrefused(value: float) -> None:
    from diffssc.config import DistillConfig

    with pytest.raises(InputError, match=r"distill\.teacher_guidance must be a finite number in \[0, 100\]"):
        DistillConfig(teacher_guidance=value)


@pytest.mark.parametrize("value", [0.0, 1.0, 6.0, 100.0])
def test_distill_teacher_guidance_in_range_is_kept(value: float) -> None:
    from diffssc.config import DistillConfig

    assert DistillConfig(teacher_guidance=value).teacher_guidance == value


# -- the PLY header ---------------------------------------------------------------------------


def _cheap_scan(n: int = 2000) -> np.ndarray:
    """A scan ``[N, 4]`` of random returns around the sensor (what a bad-input test needs, in no time)."""
    rng = np.random.default_rng(0)
    angle, radius = rng.uniform(0, 2 * np.pi, n), rng.uniform(3.0, 25.0, n)
    return np.stack([radius * np.cos(angle), radius * np.sin(angle), rng.uniform(-1.7, 1.0, n),
                     rng.uniform(0, 1, n)], axis=1).astype(np.float32)


def _ply(path: Path, vertex_line: str, n_points: int = 4, extra_lines: tuple[str, ...] = (), tail: bytes = b"") -> Path:
    header = ["ply", "format binary_little_endian 1.0", vertex_line, "property float x", "property float y",
              "property float z", *extra_lines, "end_header"]
    body = np.arange(n_points * 3, dtype="<f4").tobytes()
    path.write_bytes(("\n".join(header) + "\n").encode() + body + tail)
    return path


BAD_HEADERS = [
    ("count-not-a-number", "element vertex abc", 4, (), b"", "non-negative integer"),
    ("no-count", "element vertex", 4, (), b"", "non-negative integer"),
    ("negative-count", "element vertex -5", 4, (), b"", "non-negative integer"),
    ("fraction-count", "element vertex 2.5", 4, (), b"", "non-negative integer"),
    ("no-element-name", "element", 4, (), b"", "element"),
    ("count-too-small", "element vertex 3", 4, (), b"", "bytes after"),
    ("count-too-large", "element vertex 9", 4, (), b"", "truncated"),
    ("property-without-name", "element vertex 4", 4, ("property float",), b"", "property"),
    ("second-vertex-element", "element vertex 4", 4, ("element vertex 4",), b"", "vertex"),
]


@pytest.mark.parametrize("line, n, extra, tail, words", [c[1:] for c in BAD_HEADERS], ids=[c[0] for c in BAD_HEADERS])
def test_ply_header_is_read_strictly(line: str, n: int, extra: tuple[str, ...], tail: bytes, words: str,
                                     tmp_path: Path) -> None:
    path = _ply(tmp_path / "bad.ply", line, n, extra, tail)
    with pytest.raises(InputError) as exc:
        read_ply(path)
    assert str(path) in str(exc.value) and words in str(exc.value), str(exc.value)


def test_ply_with_a_later_element_and_written_files_are_read(tmp_path: Path) -> None:
    path = _ply(tmp_path / "faces.ply", "element vertex 4", 4, ("element face 0", "property list uchar int vertex_indices"))
    assert read_ply(path)["points"].shape == (4, 3)
    pts = _cheap_scan(50)[:, :3]
    write_ply(tmp_path / "w.ply", pts, labels=np.arange(50))
    np.testing.assert_array_equal(read_ply(tmp_path / "w.ply")["points"], pts)
    write_ply(tmp_path / "empty.ply", np.zeros((0, 3), np.float32))
    assert read_ply(tmp_path / "empty.ply")["points"].shape == (0, 3)


def test_complete_folder_records_a_bad_ply_and_completes_the_others(tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture) -> None:
    src = tmp_path / "scans"
    kitti.write_scan(src / "000000.bin", _cheap_scan())
    _ply(src / "000001.ply", "element vertex abc")
    rc = main(["complete", str(src), "--model", str(SHIPPED), "--stages", "input", "--no-png", "--out",
               str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 1, err  # one scan failed, recorded
    assert "Traceback" not in err
    assert f"{src / '000001.ply'}" in err and "element vertex abc" in err
    assert (tmp_path / "out" / "sequences" / "00" / "predictions" / "000000.npz").is_file()
    single = refused(["complete", str(src / "000001.ply"), "--model", str(SHIPPED), "--stages", "input", "--no-png",
                       "--out", str(tmp_path / "out1")], capsys, "000001.ply", "non-negative integer")
    assert "ValueError" not in single
