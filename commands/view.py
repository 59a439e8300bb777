"""``diffssc view OUT [--rrd FILE] [--spawn | --serve-web [--port P]]``.

Writes a Rerun recording of a completion folder's scans (:mod:`diffssc_runtime.viewer`): the
input scan, the observed and the generated points coloured by class, one ``scan`` timeline entry
per completed scan. Headless by default: the ``.rrd`` is written (``OUT/completion.rrd`` unless
``--rrd``) and its path printed; ``--spawn`` then opens Rerun's native viewer on it (a display is
needed), ``--serve-web`` serves Rerun's web viewer over HTTP until Ctrl-C.
"""

from __future__ import annotations

import argparse
import subprocess
from collections.abc import Sequence
from pathlib import Path

from diffssc_runtime.errors import InputError
from diffssc_runtime.viewer import (
    TIMELINE,
    RecordedScan,
    check_recording_path,
    completed_scans,
    has_display,
    viewer_command,
    write_recording,
)

#: The recording ``diffssc view OUT`` writes without ``--rrd``.
DEFAULT_NAME = "completion.rrd"


def _check_viewer(args: argparse.Namespace, rrd: Path) -> None:
    """Refuse a viewer that cannot open here, before the recording is written."""
    if args.spawn and not has_display():
        raise InputError(f"--spawn: no display here (DISPLAY and WAYLAND_DISPLAY are unset), so no viewer window can "
                         f"open; leave --spawn out to write {rrd} and open it where there is one (rerun {rrd}), or "
                         "serve it to a browser with --serve-web")
    if not 1 <= args.port <= 65535:
        raise InputError(f"--port {args.port}: a TCP port is 1..65535")


def _open_viewer(args: argparse.Namespace, rrd: Path) -> None:
    if args.spawn:
        subprocess.Popen(viewer_command(rrd), start_new_session=True)
        print(f"opened the Rerun viewer on {rrd}")
    elif args.serve_web:
        print(f"serving {rrd} at http://127.0.0.1:{args.port} (Ctrl-C stops)", flush=True)
        subprocess.run(viewer_command(rrd, web_port=args.port), check=False)


def record(rrd: Path, scans: Sequence[RecordedScan]) -> None:
    """Write the recording of ``scans`` to ``rrd`` (atomically) and say where it is."""
    count = write_recording(rrd, scans)
    print(f"wrote {rrd}: {count} scan(s) on the '{TIMELINE}' timeline; open it with: rerun {rrd}")


def view_main(args: argparse.Namespace) -> int:
    out = Path(args.out)
    rrd = Path(args.rrd) if args.rrd else out / DEFAULT_NAME
    scans = completed_scans(out)
    check_recording_path(rrd, "--rrd")
    _check_viewer(args, rrd)
    record(rrd, scans)
    _open_viewer(args, rrd)
    return 0
