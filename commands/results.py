"""``diffssc results OUT [--plot PNG]``: the README's "Results" tables from an evaluation folder.

``OUT`` is the output folder of the shipped model's ``evaluate.sh`` (per row ``NAME.log`` and
``NAME.{kitti,pano}.json`` from ``diffssc evaluate --json``); ``--plot`` also draws IoU / mIoU /
seconds against the sampler step count.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import re
from pathlib import Path

from diffssc_runtime.config_base import is_number
from diffssc_runtime.errors import InputError
from diffssc_runtime.io.files import atomic_path, check_writable_dir

G = "--support-gate gates/{}.json"  # each row's own gate: `diffssc calibrate` on train seqs 00 01
ROWS = [
    ("input", "input scan only (segmented)", "--stages input"),
    ("B_no_diffusion", "B: segmentation + refinement, no diffusion", "--stages no-diffusion " + G.format("B")),
    ("C_no_refine", "C: diffusion, no refinement", "--stages no-refine " + G.format("C")),
    ("A_full", "**A: full pipeline**", G.format("A") + " (= the shipped support_gate.json; DDIM 20)"),
    ("A_no_gate", "A without the support gate", "--no-gate"),
    ("A_no_carve", "A without visibility carving", "--no-carve " + G.format("A")),
    ("A_nearest", "A, classes from the nearest observed point", "--semantics nearest-observed " + G.format("A")),
    ("A_generated", "A, generated points only (no observed points)", "--generated-only " + G.format("A")),
    ("A_generated_no_gate", "A, generated points only, without the support gate", "--generated-only --no-gate"),
    ("B_generated", "B, generated points only", "--stages no-diffusion --generated-only " + G.format("B")),
    ("C_short_cosine", "C' (60 steps): cosine, no refinement",
     "--stages no-refine " + G.format("C_short_cosine") + " (model: synth-cpu-short)"),
    ("D_linear", "D (60 steps): linear schedule", "--stages no-refine " + G.format("D_linear") + " (model: synth-cpu-linear)"),
    ("E_sigmoid", "E (60 steps): sigmoid schedule", "--stages no-refine " + G.format("E_sigmoid") + " (model: synth-cpu-sigmoid)"),
    ("F_no_global_reg", "F (60 steps): no global regularisation",
     "--stages no-refine " + G.format("F_no_global_reg") + " (model: synth-cpu-noreg)"),
]


#: the quality-against-steps rows of ``evaluate.sh ... steps``: (row, label, S, what is scored)
STEP_ROWS = [
    *((f"steps_ddim_{n}", "teacher, DDIM", n, "A (the A gate)") for n in (1, 2, 4, 8, 20, 50)),
    *((f"steps_dpmsolver++_{n}", "teacher, DPM-Solver++ 2M", n, "A (the A gate)") for n in (4, 8, 20, 50)),
    *((f"steps_ddim_{n}_generated_no_gate", "teacher, DDIM", n, "generated points only, no gate") for n in (4, 20)),
    ("steps_student", "**student s2**, DDIM", 2, "A (its own gate)"),
    ("steps_student_no_gate", "student s2, DDIM", 2, "A without the gate"),
    ("steps_student_generated_no_gate", "student s2, DDIM", 2, "generated points only, no gate"),
]
STEP_COUNTS = (1, 2, 4, 8, 20, 50)


#: what a row's score file must hold: each key a number (``chamfer`` may be null: no points)
SCORE_KEYS = ("iou", "miou")


def _not_a_score(path: Path, why: str) -> InputError:
    return InputError(f"{path} is not a `diffssc evaluate --json` output ({why}): its evaluation was interrupted, "
                      "is still running or the file was edited; rerun evaluate.sh (it redoes the row)")


def _score(path: Path) -> dict | None:
    """One ``diffssc evaluate --json`` output, checked; None when the file is absent."""
    try:
        score = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise _not_a_score(path, str(exc)) from None
    if not isinstance(score, dict):
        raise _not_a_score(path, f"a JSON {type(score).__name__}, not an object")
    bad = [k for k in SCORE_KEYS if not is_number(score.get(k))]
    if score.get("chamfer") is not None and not is_number(score["chamfer"]):
        bad.append("chamfer")
    if bad:
        raise _not_a_score(path, f"{', '.join(bad)} missing or not a number")
    return score


def _load(out: Path, name: str) -> dict | None:
    """The row's two scores, None when it was not run; a file that is not a score is named."""
    rows = {}
    for v in ("kitti", "pano"):
        score = _score(out / f"{name}.{v}.json")
        if score is None:
            return None
        rows[v] = score
    return rows


def _seconds(out: Path, name: str) -> float | None:
    log = out / f"{name}.log"
    if not log.is_file():
        return None
    times = [float(m) for m in re.findall(r"in ([0-9.]+) s ->", log.read_text())]
    return sum(times) / len(times) if times else None


def _seconds_text(s: float | None) -> str:
    return "-" if s is None else f"{s:.1f}"


def row_names() -> list[str]:
    """Every row either table can show."""
    return [name for name, *_ in ROWS] + [name for name, *_ in STEP_ROWS]


def check_rows(out: Path) -> None:
    """Refuse a folder with no row at all (or a row whose score is not one), before printing."""
    present = [name for name in row_names() if _load(out, name) is not None]
    if not present:
        raise InputError(f"{out}: no evaluation rows (NAME.kitti.json and NAME.pano.json of evaluate.sh, e.g. "
                         "A_full.kitti.json); pass the output folder of a finished evaluate.sh run")


def main(out: Path) -> None:
    """Print the ablation table and the step table (rows whose files are present)."""
    print("| row | V_pano IoU | V_pano mIoU | V_kitti IoU | V_kitti mIoU | Chamfer V_pano (m) | s / scan | `diffssc complete` flags |")
    print("|---|---|---|---|---|---|---|---|")
    for name, label, flags in ROWS:
        r = _load(out, name)
        if r is None:
            continue
        cd = r["pano"].get("chamfer")
        cd_text = "-" if cd is None else f"{cd:.2f}"
        print(f"| {label} | {r['pano']['iou']:.1f} | {r['pano']['miou']:.1f} | {r['kitti']['iou']:.1f} | "
              f"{r['kitti']['miou']:.1f} | {cd_text} | {_seconds_text(_seconds(out, name))} | `{flags}` |")
    print()
    print("| model, sampler | S (net passes) | V_pano IoU | V_pano mIoU | V_kitti IoU | V_kitti mIoU | s / scan | rows |")
    print("|---|---|---|---|---|---|---|---|")
    for name, label, n, rows in STEP_ROWS:
        r = _load(out, name)
        if r is None:
            continue
        print(f"| {label} | {n} | {r['pano']['iou']:.1f} | {r['pano']['miou']:.1f} | {r['kitti']['iou']:.1f} | "
              f"{r['kitti']['miou']:.1f} | {_seconds_text(_seconds(out, name))} | {rows} |")


def plot(out: Path, path: Path) -> None:
    """IoU, mIoU and seconds per scan against S for DDIM and DPM-Solver++ (a PNG)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 3.2), dpi=120)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 3)
    for sampler, marker in (("ddim", "o"), ("dpmsolver++", "s")):
        steps, iou, miou, sec = [], [], [], []
        for n in STEP_COUNTS:
            r = _load(out, f"steps_{sampler}_{n}")
            if r is None:
                continue
            steps.append(n)
            iou.append(r["pano"]["iou"])
            miou.append(r["pano"]["miou"])
            sec.append(_seconds(out, f"steps_{sampler}_{n}"))
        for ax, ys in zip(axes, (iou, miou, sec)):
            ax.plot(steps, ys, marker=marker, label=sampler)
    student = _load(out, "steps_student")
    if student is not None:
        for ax, y in zip(axes, (student["pano"]["iou"], student["pano"]["miou"], _seconds(out, "steps_student"))):
            ax.plot([2], [y], marker="*", markersize=12, linestyle="none", label="student s2")
    for ax, title in zip(axes, ("V_pano IoU (%)", "V_pano mIoU (%)", "seconds per scan")):
        ax.set_xscale("log")
        ax.minorticks_off()
        ax.set_xticks(list(STEP_COUNTS), labels=[str(n) for n in STEP_COUNTS])
        ax.set_xlabel("sampler steps S")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", metadata={"Software": None})


def check_plot(path: Path) -> None:
    """Refuse a ``--plot`` path that cannot be written (or matplotlib missing) before any output."""
    if importlib.util.find_spec("matplotlib") is None:
        raise InputError("--plot draws with matplotlib, which is not installed: pip install 'diffssc[viz]'")
    if path.is_dir():
        raise InputError(f"--plot {path} is a folder; name the PNG file to write, e.g. {path / 'steps.png'}")
    check_writable_dir(path.parent, "--plot")


def results_main(args: argparse.Namespace) -> int:
    """Print the tables; draw the step plot with ``--plot``."""
    out = Path(args.out)
    if not out.is_dir():
        raise InputError(f"{out}: not a folder; pass the output folder of evaluate.sh")
    check_rows(out)
    if args.plot:
        check_plot(Path(args.plot))
    main(out)
    if args.plot:
        plot(out, Path(args.plot))
    return 0
