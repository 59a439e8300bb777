"""``diffssc results OUT [--plot PNG]``: the README's "Results" tables from an evaluation folder.

``OUT`` is the output folder of the shipped model's ``evaluate.sh`` (per row ``NAME.log`` and
``NAME.{kitti,pano}.json`` from ``diffssc evaluate --json``); ``--plot`` also draws IoU / mIoU /
seconds against the sampler step count.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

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


def _load(out: Path, name: str) -> dict | None:
    """The row's two scores, None when it was not run; a file that is not a score is named."""
    from diffssc_runtime.errors import InputError

    rows = {}
    for v in ("kitti", "pano"):
        path = out / f"{name}.{v}.json"
        try:
            rows[v] = json.loads(path.read_text())
        except FileNotFoundError:
            return None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"{path} is not a `diffssc evaluate --json` output ({exc}): its evaluation was "
                             "interrupted or is still running; rerun evaluate.sh (it redoes the row)") from None
    return rows


def _seconds(out: Path, name: str) -> float | None:
    log = out / f"{name}.log"
    if not log.is_file():
        return None
    times = [float(m) for m in re.findall(r"in ([0-9.]+) s ->", log.read_text())]
    return sum(times) / len(times) if times else None


def main(out: Path) -> None:
    """Print the ablation table and the step table (rows whose files are present)."""
    print("| row | V_pano IoU | V_pano mIoU | V_kitti IoU | V_kitti mIoU | Chamfer V_pano (m) | s / scan | `diffssc complete` flags |")
    print("|---|---|---|---|---|---|---|---|")
    for name, label, flags in ROWS:
        r = _load(out, name)
        if r is None:
            continue
        s = _seconds(out, name)
        cd = r["pano"].get("chamfer")
        cd_text = "-" if cd is None else f"{cd:.2f}"
        print(f"| {label} | {r['pano']['iou']:.1f} | {r['pano']['miou']:.1f} | {r['kitti']['iou']:.1f} | "
              f"{r['kitti']['miou']:.1f} | {cd_text} | {s:.1f} | `{flags}` |" if s is not None else "")
    print()
    print("| model, sampler | S (net passes) | V_pano IoU | V_pano mIoU | V_kitti IoU | V_kitti mIoU | s / scan | rows |")
    print("|---|---|---|---|---|---|---|---|")
    for name, label, n, rows in STEP_ROWS:
        r = _load(out, name)
        if r is None:
            continue
        s = _seconds(out, name)
        print(f"| {label} | {n} | {r['pano']['iou']:.1f} | {r['pano']['miou']:.1f} | {r['kitti']['iou']:.1f} | "
              f"{r['kitti']['miou']:.1f} | {'-' if s is None else f'{s:.1f}'} | {rows} |")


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
    fig.savefig(path, format="png", metadata={"Software": None})


def results_main(args: argparse.Namespace) -> int:
    """Print the tables; draw the step plot with ``--plot``."""
    from diffssc_runtime.errors import InputError

    out = Path(args.out)
    if not out.is_dir():
        raise InputError(f"{out}: not a folder; pass the output folder of evaluate.sh")
    main(out)
    if args.plot:
        plot(out, Path(args.plot))
    return 0
