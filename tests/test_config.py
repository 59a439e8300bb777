"""The config layer: strict loading, the retired keys of older configs and checkpoints."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import pytest

from diffssc.checkpoint import load_checkpoint
from diffssc.config import RETIRED_KEYS, Config, load_config
from diffssc_runtime.errors import InputError

MODEL = Path(__file__).resolve().parents[1] / "models" / "diffssc-synth-cpu"


def _old_style(**loss: float) -> dict[str, Any]:
    """The tiny config as configs were written before the retired keys were removed."""
    d = load_config("tiny").to_dict()
    d["guidance"]["cond_source"] = "gt_noisy"
    d["loss"].update({"sigma_p": 1.0, "sigma_s": 0.2, **loss})
    return d


def test_old_style_dict_loads_without_retired_keys() -> None:
    old = _old_style()
    kept = copy.deepcopy(old)
    config = Config.from_dict(old)
    assert old == kept  # the caller's dict is not changed
    assert config.to_dict() == load_config("tiny").to_dict()
    assert "cond_source" not in config.to_dict()["guidance"] and set(config.to_dict()["loss"]) == {"lambda_p", "lambda_s"}
    assert set(RETIRED_KEYS) == {("guidance", "cond_source"), ("loss", "sigma_p"), ("loss", "sigma_s")}


def test_shipped_model_configs_load() -> None:
    """The manifest, config_*.json and the checkpoints of the shipped model load as the same
    configs. (The checkpoints' weights were written before the retired keys were retired; their
    safetensors metadata still holds them, the old-style configs above.)"""
    from safetensors import safe_open

    manifest = json.loads((MODEL / "manifest.json").read_text())
    with safe_open(str(MODEL / "checkpoints" / "diffusion" / "model.safetensors"), framework="pt") as f:
        saved = json.loads(f.metadata()["config"])
    assert saved["guidance"]["cond_source"] == "gt_noisy" and "plan_parts" not in saved["denoiser"]["unet"]
    for net, d in manifest["configs"].items():
        assert Config.from_dict(d).to_dict() == load_config(MODEL / f"config_{net}.json").to_dict()
        assert load_checkpoint(MODEL / "checkpoints" / net, with_state=False).config.to_dict() == Config.from_dict(d).to_dict()


def test_shipped_student_is_the_config_of_its_last_round() -> None:
    """students/s2 holds the weights of distill.sh's round 3 and that round's config file,
    inside the checkpoint as beside it, with the teacher named by the repository path."""
    student = MODEL / "students" / "s2"
    ck = load_checkpoint(student / "checkpoints" / "diffusion", with_state=False)
    cfg = load_config(MODEL / "configs" / "synth-cpu-s2-refine.json")
    assert ck.config.to_dict() == cfg.to_dict() == load_config(student / "config_diffusion.json").to_dict()
    assert cfg.distill.teacher == "models/diffssc-synth-cpu/checkpoints" and cfg.sampler.steps == 2


def test_retired_key_follows_the_diffusion_section() -> None:
    d = _old_style(sigma_p=0.5, sigma_s=0.3)
    d["diffusion"].update({"sigma_p": 0.5, "sigma_s": 0.3})
    assert Config.from_dict(d).diffusion.sigma_p == 0.5


@pytest.mark.parametrize("section, key, value", [
    ("guidance", "cond_source", "segmenter"),
    ("loss", "sigma_p", 0.5),
    ("loss", "sigma_s", 1.0),
    ("loss", "sigma_p", True),
])
def test_retired_key_with_another_value_is_refused(section: str, key: str, value: Any) -> None:
    d = _old_style()
    d[section][key] = value
    with pytest.raises(InputError, match=rf"retired key {section}\.{key} = .* accepted only with its former value"):
        Config.from_dict(d)


def test_unknown_key_is_refused() -> None:
    d = load_config("tiny").to_dict()
    d["guidance"]["cond_sorce"] = "gt_noisy"
    with pytest.raises(InputError, match=r"unknown GuidanceConfig keys \['cond_sorce'\]; known keys: \[.*'drop_prob'"):
        Config.from_dict(d)
    with pytest.raises(InputError, match=r"unknown Config keys \['base'\]"):
        Config.from_dict({**load_config("tiny").to_dict(), "base": "tiny.json"})


def _write(path: Path, data: dict[str, Any]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))
    return path


def test_base_file_with_overrides(tmp_path: Path) -> None:
    _write(tmp_path / "bases" / "root.json", {**load_config("tiny").to_dict(), "name": "root"})
    _write(tmp_path / "bases" / "mid.json", {"base": "root.json", "denoiser": {"unet": {"enc": [4, 4]}}})
    leaf = _write(tmp_path / "leaf.json", {
        "base": "bases/mid.json", "name": "leaf",
        "denoiser": {"voxel_size": 0.3, "unet": {"dec": [4]}},  # nested sections merge key by key
        "data": {"train_sequences": ["05"]},  # lists replace
    })
    expected = load_config("tiny").to_dict()
    expected["name"] = "leaf"
    expected["denoiser"].update({"voxel_size": 0.3, "unet": {"enc": [4, 4], "dec": [4], "plan_parts": 1}})
    expected["data"]["train_sequences"] = ["05"]
    config = load_config(leaf)
    assert config.to_dict() == expected and "base" not in config.to_json()  # the resolved config


@pytest.mark.parametrize("leaf, match", [
    ({"base": "root.json", "denoiser": {"voxel_sise": 0.3}}, r"leaf\.json: .*unknown DenoiserConfig keys \['voxel_sise'\]"),
    ({"base": "root.json", "denoiser": {"unet": {"enc": [4, 4]}}}, r"leaf\.json: .*need positive widths"),
    ({"base": "missing.json"}, r"config file not found: .*missing\.json \(the base of .*leaf\.json\)"),
    ({"base": 3}, r"leaf\.json: 'base' must be a file path"),
    ({"base": "leaf.json"}, r"config bases form a cycle"),
    ({"base": "root.json", "guidance": {"base": "root.json"}}, r"unknown GuidanceConfig keys \['base'\]"),
])
def test_base_file_errors(tmp_path: Path, leaf: dict[str, Any], match: str) -> None:
    _write(tmp_path / "root.json", load_config("tiny").to_dict())
    with pytest.raises(InputError, match=match):
        load_config(_write(tmp_path / "leaf.json", leaf))


#: what the ablation configs of the shipped model differ by, taken from their former full copies:
#: ``short`` from ``synth-cpu``, the others from ``short``
ABLATION_CHANGES: dict[str, dict[str, Any]] = {
    "short": {"upsample.num_points": 3000, "data.crop_size": 0.0, "training.segmenter.ckpt_interval": 25,
              "training.diffusion.max_steps": 60, "training.diffusion.warmup_steps": 20,
              "training.diffusion.ckpt_interval": 25, "training.refiner.max_steps": 250,
              "training.refiner.ckpt_interval": 25},
    "linear": {"diffusion.schedule.name": "linear", "diffusion.schedule.truncation": 316},
    "noreg": {"loss.lambda_p": 0.0, "loss.lambda_s": 0.0},
    "sigmoid": {"diffusion.schedule.name": "sigmoid", "diffusion.schedule.truncation": 482},
}


@pytest.mark.parametrize("name", sorted(ABLATION_CHANGES))
def test_ablation_configs_are_base_plus_changes(name: str) -> None:
    expected = load_config(MODEL / "configs" / "synth-cpu.json").to_dict()
    for changes in {**ABLATION_CHANGES["short"], "name": f"synth-cpu-{name}"}, ABLATION_CHANGES[name]:
        for dotted, value in changes.items():
            *sections, key = dotted.split(".")
            target = expected
            for s in sections:
                target = target[s]
            target[key] = value
    path = MODEL / "configs" / f"synth-cpu-{name}.json"
    assert "base" in json.loads(path.read_text())
    assert load_config(path).to_dict() == expected
