"""``diffssc import lidiff`` refuses a bad checkpoint before any net is built, naming the file,
the hyper-parameter or state-dict key, the value, the allowed range and the fix: a corpus of bad
checkpoints through the CLI (exit 2, no traceback, no ``--out``), the reader's messages for
refused pickles and damaged files, and the value table's ranges against the CLI's."""

from __future__ import annotations

import copy
import os
import resource
import zipfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import pytest
import torch

from diffssc.cli import main
from diffssc.models.lidiff import LidiffDenoiser, LidiffEncoder, LidiffRefiner
from diffssc_export.lidiff_checkpoint import minkowski_state, read_checkpoint
from diffssc_export.lidiff_export import load_nets
from diffssc_runtime.errors import InputError

OUT_DIM = 8
HP = {"diff": {"t_steps": 1000, "s_steps": 4}, "train": {"uncond_w": 2.0}, "model": {"out_dim": OUT_DIM},
      "data": {"resolution": 0.05, "num_points": 3000}}
REFINE_HP = {"train": {"up_factor": 6}}


@pytest.fixture(scope="module")
def states() -> dict[str, dict[str, torch.Tensor]]:
    """The tiny valid state dicts: ``diffusion`` (out_dim 8) and ``refine`` (width ratio 1/32)."""
    torch.manual_seed(0)
    return {"diffusion": {**minkowski_state(LidiffEncoder(3, OUT_DIM), "partial_enc."),
                          **minkowski_state(LidiffDenoiser(3, OUT_DIM), "model.")},
            "refine": minkowski_state(LidiffRefiner(3, 18, 1 / 32), "model_refine.")}


def _save(path: Path, state: Any, hp: Any) -> Path:
    torch.save({"state_dict": state, "hyper_parameters": hp}, path)
    return path


def _hp(section: str, key: str, value: Any, base: dict = HP) -> dict:
    h = copy.deepcopy(base)
    h[section][key] = value
    return h


def _with(state: dict, key: str, value: torch.Tensor) -> dict:
    return {**state, key: value}


def _nan(t: torch.Tensor) -> torch.Tensor:
    t = t.clone()
    t.view(-1)[0] = float("nan")
    return t


@contextmanager
def _address_space_cap(extra: int = 3 << 30) -> Iterator[None]:
    """Allocations beyond ``extra`` bytes more than the process maps now fail (RLIMIT_AS):
    a net of 70 GB cannot be built, not even lazily."""
    with open("/proc/self/status") as f:
        used = next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmSize:"))
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    resource.setrlimit(resource.RLIMIT_AS, (used + extra, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def _record_offset(path: Path, name: str) -> tuple[int, int]:
    """Where the bytes of the zip record ending in ``name`` start, and how many there are."""
    with zipfile.ZipFile(path) as z:
        info = next(i for i in z.infolist() if i.filename.endswith(name))
    raw = path.read_bytes()
    start = info.header_offset + 30 + int.from_bytes(raw[info.header_offset + 26:info.header_offset + 28], "little")
    start += int.from_bytes(raw[info.header_offset + 28:info.header_offset + 30], "little")
    return start, info.file_size


def _damage(path: Path, record: str | None) -> Path:
    """Flip one byte in the middle of ``record`` (None: cut the file in half)."""
    raw = bytearray(path.read_bytes())
    if record is None:
        path.write_bytes(bytes(raw[: len(raw) // 2]))
        return path
    start, size = _record_offset(path, record)
    raw[start + size // 2] ^= 0xFF
    path.write_bytes(bytes(raw))
    return path


class _Global:
    """Pickles as a call of ``os.system``: a payload a plain checkpoint never carries."""

    def __reduce__(self):  # noqa: ANN204
        return (os.system, ("true",))


# -- the corpus: each bad checkpoint through the CLI ----------------------------------------------

#: name -> ``diff`` / ``ref``: (state, hparams) -> the bad diffusion / refinement checkpoint's
#: (no ``ref``: no --refine); ``flags``: extra flags; ``damage``: the record to flip a byte of
#: (None: cut the file); ``cap``: under an address-space cap; ``needles`` / ``absent``: words the
#: message must / must not hold; ``named`` False: the message need not name the file (a flag's).
D = "diffusion"
R = "refine"
CASES: dict[str, dict[str, Any]] = {
    "non-string key": dict(diff=lambda s, h: ({**s, 7: torch.zeros(1)}, h), needles=["keys that are not strings: 7"]),
    "hyper_parameters a list": dict(diff=lambda s, h: (s, [1]), needles=["hyper_parameters is a list"]),
    "a section not a dict": dict(diff=lambda s, h: (s, {**h, "diff": 5}), needles=["hyper_parameters.diff = 5 (int), not a section"]),
    "t_steps a string": dict(diff=lambda s, h: (s, _hp("diff", "t_steps", "abc")),
                             needles=["hyper_parameters.diff.t_steps = 'abc'", "an integer in [1, 100000]",
                                      "Re-save the checkpoint"]),
    "t_steps 1e11": dict(diff=lambda s, h: (s, _hp("diff", "t_steps", 10**11)),
                         needles=["hyper_parameters.diff.t_steps = 100000000000", "[1, 100000]"]),
    "s_steps above T": dict(diff=lambda s, h: (s, _hp("diff", "s_steps", 5000)),
                            needles=["hyper_parameters.diff.s_steps = 5000", "[1, 1000]", "--steps"]),
    "beta_start a string": dict(diff=lambda s, h: (s, _hp("diff", "beta_start", "abc")),
                                needles=["hyper_parameters.diff.beta_start = 'abc'", "(0, 1)"]),
    "beta_start above beta_end": dict(diff=lambda s, h: (s, _hp("diff", "beta_start", 0.5)),
                                      needles=["hyper_parameters.diff.beta_start = 0.5", "beta_end"]),
    "out_dim a string": dict(diff=lambda s, h: (s, _hp("model", "out_dim", "wide")),
                             needles=["hyper_parameters.model.out_dim = 'wide'", "an integer >= 1"]),
    "out_dim 1e5": dict(diff=lambda s, h: (s, _hp("model", "out_dim", 10**5)), cap=True,
                        needles=["hyper_parameters.model.out_dim = 100000", "model.last.0.weight", "model.out_dim = 8"]),
    "a state of width 1e5": dict(diff=lambda s, h: (_with(s, "model.last.0.weight", torch.zeros(20, 10**5)),
                                                    _hp("model", "out_dim", 10**5)), cap=True,
                                 needles=["mis-shaped", "model.out_dim = 100000"]),
    "int64 weights": dict(diff=lambda s, h: (_with(s, "model.stem.0.kernel", s["model.stem.0.kernel"].long()), h),
                          needles=["model.stem.0.kernel", "int64"]),
    "complex weights": dict(diff=lambda s, h: (_with(s, "partial_enc.stage1.0.net.0.kernel",
                                                     s["partial_enc.stage1.0.net.0.kernel"].to(torch.complex64)), h),
                            needles=["partial_enc.stage1.0.net.0.kernel", "complex64"]),
    "NaN weights": dict(diff=lambda s, h: (_with(s, "model.last.2.weight", _nan(s["model.last.2.weight"])), h),
                        needles=["model.last.2.weight", "NaN"]),
    "negative running_var": dict(diff=lambda s, h: (_with(s, "model.stem.1.bn.running_var",
                                                          -s["model.stem.1.bn.running_var"]), h),
                                 needles=["model.stem.1.bn.running_var", "negative"]),
    "uncond_w NaN": dict(diff=lambda s, h: (s, _hp("train", "uncond_w", float("nan"))),
                         needles=["hyper_parameters.train.uncond_w = nan", "[0, 100]", "--guidance"]),
    "uncond_w -50": dict(diff=lambda s, h: (s, _hp("train", "uncond_w", -50.0)),
                         needles=["hyper_parameters.train.uncond_w = -50.0", "[0, 100]", "--guidance"]),
    "num_points 0": dict(diff=lambda s, h: (s, _hp("data", "num_points", 0)),
                         needles=["hyper_parameters.data.num_points = 0", "[10, 2500000]"]),
    "num_points 1e12": dict(diff=lambda s, h: (s, _hp("data", "num_points", 1e12)),
                            needles=["hyper_parameters.data.num_points = 1000000000000.0", "an integer"]),
    "max_range -5": dict(diff=lambda s, h: (s, _hp("data", "max_range", -5.0)),
                         needles=["hyper_parameters.data.max_range = -5.0", "(3.5, "]),
    "resolution a string": dict(diff=lambda s, h: (s, _hp("data", "resolution", "fine")),
                                needles=["hyper_parameters.data.resolution = 'fine'", "0.05"]),
    "--steps above T": dict(flags=["--steps", "2000"], named=None, needles=["--steps", "[1, 1000]", "2000"]),
    "up_factor a string": dict(ref=lambda s, h: (s, _hp("train", "up_factor", "six", REFINE_HP)),
                               needles=["hyper_parameters.train.up_factor = 'six'", "an integer >= 1"]),
    "up_factor -1": dict(ref=lambda s, h: (s, _hp("train", "up_factor", -1, REFINE_HP)),
                         needles=["hyper_parameters.train.up_factor = -1"]),
    "up_factor 0": dict(ref=lambda s, h: (s, _hp("train", "up_factor", 0, REFINE_HP)),
                        needles=["hyper_parameters.train.up_factor = 0"], absent=["out_dim"]),
    "up_factor against the state": dict(ref=lambda s, h: (s, _hp("train", "up_factor", 5, REFINE_HP)),
                                        needles=["hyper_parameters.train.up_factor = 5", "model_refine.last.2.weight",
                                                 "train.up_factor = 6"], absent=["out_dim"]),
    "refiner of width 3200": dict(ref=lambda s, h: (_with(s, "model_refine.stem.0.kernel", torch.zeros(27, 3, 3200)), h),
                                  cap=True, needles=["mis-shaped", "model_refine.stem.0.kernel"], absent=["out_dim"]),
    "refiner NaN weights": dict(ref=lambda s, h: (_with(s, "model_refine.last.2.bias",
                                                        _nan(s["model_refine.last.2.bias"])), h),
                                needles=["model_refine.last.2.bias", "NaN"]),
    "a pickled global": dict(diff=lambda s, h: (s, {**h, "x": _Global()}),
                             needles=["posix.system", "not a plain Lightning checkpoint", "never runs pickled code",
                                      "torch.save"], absent=["weights_only=False", "will likely succeed"]),
    "a flipped pickle byte": dict(diff=lambda s, h: (s, h), damage="data.pkl",
                                  needles=["damaged or truncated", "data.pkl", "re-download"], absent=["pickles"]),
    "a flipped weight byte": dict(diff=lambda s, h: (s, h), damage="data/0",
                                  needles=["damaged or truncated", "re-download"], absent=["pickles"]),
    "a truncated file": dict(diff=lambda s, h: (s, h), damage=None,
                             needles=["damaged or truncated", "re-download"], absent=["pickles"]),
}


def _write_case(case: dict, states: dict, tmp_path: Path) -> tuple[list[str], Path]:
    """The checkpoints of ``case`` in ``tmp_path``: the CLI's arguments and the faulty file."""
    diff_state, diff_hp = case.get("diff", lambda s, h: (s, h))(states[D], HP)
    diff = _save(tmp_path / "x.ckpt", diff_state, diff_hp)
    argv = ["import", "lidiff", "--plan-parts", "1", "--segmenter", "none", "--diffusion", str(diff),
            "--out", str(tmp_path / "m"), *case.get("flags", [])]
    faulty = diff
    if "ref" in case:
        faulty = _save(tmp_path / "r.ckpt", *case["ref"](states[R], REFINE_HP))
        argv += ["--refine", str(faulty)]
    if "damage" in case:
        _damage(faulty, case["damage"])
    return argv, faulty


@pytest.mark.parametrize("name", list(CASES))
def test_a_bad_checkpoint_is_refused_before_any_net_is_built(name: str, states: dict, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture) -> None:
    case = CASES[name]
    argv, faulty = _write_case(case, states, tmp_path)
    if case.get("cap"):
        with _address_space_cap():
            rc = main(argv)
    else:
        rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    if case.get("named", True):
        assert str(faulty) in err, err
    for needle in case["needles"]:
        assert needle in err, (needle, err)
    for word in case.get("absent", []):
        assert word not in err, (word, err)
    assert not (tmp_path / "m").exists() and not list(tmp_path.glob(".m*"))


# -- what a refusal must not refuse ------------------------------------------------------------------


def test_the_tiny_checkpoints_load(states: dict, tmp_path: Path) -> None:
    """The corpus' source checkpoints are valid: every refusal above is of its one change."""
    diff, ref = _save(tmp_path / "x.ckpt", states[D], HP), _save(tmp_path / "r.ckpt", states[R], REFINE_HP)
    s = load_nets(diff, ref).settings
    assert (s["out_dim"], s["up_factor"], s["solver"]["steps"], s["guidance"]) == (OUT_DIM, 6, 4, 2.0)


def test_widths_and_up_factor_come_from_the_state_dict_when_the_hyper_parameters_are_silent(
        states: dict, tmp_path: Path) -> None:
    hp = {k: v for k, v in HP.items() if k != "model"}
    s = load_nets(_save(tmp_path / "x.ckpt", states[D], hp), _save(tmp_path / "r.ckpt", states[R], {})).settings
    assert (s["out_dim"], s["up_factor"]) == (OUT_DIM, 6)


def test_flags_replace_a_checkpoints_bad_defaults(states: dict, tmp_path: Path) -> None:
    """A bad s_steps / uncond_w is refused naming the flag that replaces it, and then loads with it."""
    hp = _hp("train", "uncond_w", -50.0, _hp("diff", "s_steps", 5000))
    bad = _save(tmp_path / "x.ckpt", states[D], hp)
    with pytest.raises(InputError, match="--steps"):
        load_nets(bad, guidance=2.0)
    with pytest.raises(InputError, match="--guidance"):
        load_nets(bad, steps=4)
    s = load_nets(bad, steps=4, guidance=2.0).settings
    assert (s["solver"]["steps"], s["guidance"]) == (4, 2.0)


def test_import_ranges_are_the_clis(states: dict, tmp_path: Path) -> None:
    """One range per value: what --guidance / --steps accept at completion is what the import
    accepts from the checkpoint, and the ends are included."""
    from diffssc_runtime.options import MAX_GUIDANCE, CompletionOptions

    for w in (0.0, MAX_GUIDANCE):
        CompletionOptions(guidance=w)
        assert load_nets(_save(tmp_path / "x.ckpt", states[D], _hp("train", "uncond_w", w))).settings["guidance"] == w
    for w in (-1e-9, MAX_GUIDANCE + 1e-9):
        with pytest.raises(InputError, match="--guidance"):
            CompletionOptions(guidance=w)
        with pytest.raises(InputError, match="train.uncond_w"):
            load_nets(_save(tmp_path / "x.ckpt", states[D], _hp("train", "uncond_w", w)))
    hp = _hp("diff", "s_steps", 1000)
    assert load_nets(_save(tmp_path / "x.ckpt", states[D], hp)).settings["solver"]["steps"] == 1000


# -- the checkpoint reader's messages ------------------------------------------------------------------


def test_a_refused_pickle_names_its_global_and_how_to_resave(tmp_path: Path) -> None:
    torch.save({"state_dict": {}, "hyper_parameters": _Global()}, tmp_path / "evil.ckpt")
    with pytest.raises(InputError) as exc:
        read_checkpoint(tmp_path / "evil.ckpt")
    msg = str(exc.value)
    assert "posix.system" in msg and "custom classes" in msg and "torch.save({'state_dict'" in msg
    assert "weights_only" not in msg and "will likely succeed" not in msg
    assert "add_safe_globals" not in msg and msg.endswith("'plain.ckpt').")  # none of torch's advice, not cut


def test_an_unparsable_refusal_never_relays_torchs_advice(tmp_path: Path) -> None:
    """A pickle opcode torch refuses without naming a global: the reason, not the advice."""
    path = tmp_path / "odd.ckpt"
    with zipfile.ZipFile(path, "w") as z:  # torch's layout: one folder, data.pkl, byteorder, version
        z.writestr("odd/data.pkl", b"\x80\x02\x82\x01.")  # EXT1: an opcode no weights-only load takes
        z.writestr("odd/byteorder", "little")
        z.writestr("odd/version", "3\n")
    with pytest.raises(InputError) as exc:
        read_checkpoint(path)
    msg = str(exc.value)
    assert str(path) in msg and "Unsupported operand 130" in msg
    assert "weights_only" not in msg and "will likely succeed" not in msg


def test_a_damaged_record_is_not_called_a_pickle(tmp_path: Path) -> None:
    path = _save(tmp_path / "x.ckpt", {"a": torch.arange(1000.0)}, {"x": 1})
    _damage(path, "data/0")
    with pytest.raises(InputError, match=r"x\.ckpt: damaged or truncated.*data/0.*re-download"):
        read_checkpoint(path)


def test_no_shipped_model_for_the_default_segmenter_is_refused_not_silently_none(monkeypatch):
    from diffssc_export import lidiff_export
    from diffssc_runtime.model import shipped

    def nothing(model=None):
        raise InputError("no model folder found (tried A, B); pass --model MODEL_DIR or set DIFFSSC_MODEL")

    monkeypatch.setattr(shipped, "shipped_model", nothing)
    with pytest.raises(InputError, match=r"--segmenter \(default: the shipped model\).*--segmenter none"):
        lidiff_export._segmenter_source(None)
    assert lidiff_export._segmenter_source("none") is None
