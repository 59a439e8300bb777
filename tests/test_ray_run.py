"""Scale-out on Ray: a local instance (``ray.init(num_cpus=2)``) gives the bytes and the journal
of the single-process run, and a worker killed mid-run loses no scan."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray") if os.environ.get("CI", "").lower() != "true" else __import__("ray")

from helpers import journal_records as _journal  # noqa: E402
from helpers import output_bytes as _outputs  # noqa: E402
from helpers import processes_with  # noqa: E402
from helpers import scan_folder as _folder  # noqa: E402
from helpers import temporaries as _temporaries  # noqa: E402

from diffssc_runtime.options import CompletionOptions  # noqa: E402
from diffssc_runtime.runs.dataset import RunSpec, run_scans  # noqa: E402
from diffssc_runtime.runs.ray_cluster import RayOptions, ray_outcomes  # noqa: E402
from diffssc_runtime.runs.scans import find_scans  # noqa: E402

OPTIONS = CompletionOptions(steps=2, seed=5)


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def _spec(model: Path, out: Path) -> RunSpec:
    return RunSpec(model_dir=model, out=out, options=OPTIONS, threads=1)


def _actor_pids() -> list[int]:
    return list(processes_with(b"ray::ScanWorker"))


@pytest.mark.slow
def test_ray_gives_the_local_bytes_and_survives_a_killed_worker(tiny_model, tmp_path, local_ray):
    src = _folder(tmp_path / "data", 6)
    items = find_scans(src)
    local = run_scans(items, _spec(tiny_model["model"], tmp_path / "local"))
    assert local.completed == 6 and not local.failed

    out = tmp_path / "ray"
    result = {}
    run = threading.Thread(target=lambda: result.update(summary=run_scans(
        items, _spec(tiny_model["model"], out), outcomes=ray_outcomes(_spec(tiny_model["model"], out),
                                                                      RayOptions(actors=2)))))
    run.start()
    pred = out / "sequences" / "00" / "predictions"
    killed = None
    t0 = time.monotonic()
    while run.is_alive() and time.monotonic() - t0 < 300 and killed is None:
        if any(pred.glob("*.npz")) and _actor_pids():
            killed = _actor_pids()[0]
            os.kill(killed, signal.SIGKILL)  # a worker dies mid-run
        time.sleep(0.01)
    run.join(timeout=600)
    assert killed is not None, "no Ray worker was running to kill"
    summary = result["summary"]
    assert summary.completed == 6 and not summary.failed
    assert _outputs(out) == _outputs(tmp_path / "local")
    assert _temporaries(out) == []
    assert sorted(r["scan"] for r in _journal(out)[1:]) == sorted(it.key for it in items)
    assert _journal(out)[0] == _journal(tmp_path / "local")[0]  # same header: model and settings


@pytest.mark.slow
def test_cli_ray_flag_resumes_a_local_run(tiny_model, tmp_path, local_ray, capsys):
    from diffssc.cli import main

    src = _folder(tmp_path / "data", 3)
    out = tmp_path / "out"
    args = ["complete", str(src), "--model", str(tiny_model["model"]), "--steps", "2", "--seed", "5",
            "--threads", "1", "--out", str(out)]
    assert main(args + ["--every", "2"]) == 0  # scans 0 and 2 locally
    capsys.readouterr()
    assert main(args + ["--ray", "--actors", "1"]) == 0  # scan 1 on Ray, the others skipped
    assert "completed 1 scan(s), skipped 2" in capsys.readouterr().out
    assert len(_outputs(out)) == 3 * 5


@pytest.mark.slow
def test_more_actors_than_cpus_are_capped_and_every_scan_completes(tiny_model, tmp_path, local_ray):
    """4 actors of 1 CPU asked on 2 CPUs: two would never start and hold their scans forever."""
    src = _folder(tmp_path / "data", 4)
    out = tmp_path / "out"
    spec = _spec(tiny_model["model"], out)
    with pytest.warns(UserWarning, match="CPUs for 2 actor"):
        summary = run_scans(find_scans(src), spec, outcomes=ray_outcomes(spec, RayOptions(actors=4)))
    assert summary.completed == 4 and not summary.failed
