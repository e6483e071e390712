"""Keeps finished study cells across machines: the study's ``runs/`` folder is not in git.

A finished cell is its ``result.json`` (a few kB, checksummed, with the fingerprint of the
settings that made it). ``save`` copies every finished cell of a study folder into the
repository (``docs/results/cells/``); ``restore`` copies them back into a fresh study folder,
so a study resumed on a new clone skips the cells already measured instead of redoing them.
Nothing is overwritten: a cell present on both sides must be byte-identical, else it is
reported and left alone. The runner still checks each restored cell's checksum and
fingerprint when it reads it.

With ``--encoders DIR`` the study's finished Stage-I encoders are kept too
(``RUNS/encoders/<key>/seed<k>/encoder``: weights and a self-checksummed ``config.json``, under
the same key, which holds the demo and Stage-I settings). It saves the time of training it again
where that is long (VIP or CORE on pixels and point clouds, 10-30 minutes each on this machine;
state encoders take under a minute), and makes every cell of a seed, whichever machine ran it,
read the same encoder. A restored encoder is checked against its checksums first and
appears in one step (its ``config.json``, which the runner takes as "finished", with it).

Usage:
    python scripts/cell_archive.py save    [--runs runs/cpu] [--archive docs/results/cells] [--encoders DIR]
    python scripts/cell_archive.py restore [--runs runs/cpu] [--archive docs/results/cells] [--encoders DIR]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from torchrl_core.persistence import (
    ARTIFACT_CONFIG,
    atomic_folder,
    atomic_write_text,
    check_sealed_files,
    verify_json_checksum,
)
from torchrl_core.pipeline.study import _read_cell_result


def _copy_cells(src: Path, dst: Path) -> tuple[int, int, list[str]]:
    """Copies ``src/**/result.json`` to ``dst`` (same relative folders), new files only."""
    copied = same = 0
    conflicts = []
    for file in sorted(src.rglob("result.json")):
        _read_cell_result(file)  # refuses a corrupt or hand-edited result before it spreads
        target = dst / file.relative_to(src)
        if target.is_file():
            if target.read_bytes() == file.read_bytes():
                same += 1
            else:
                conflicts.append(str(file.relative_to(src)))
            continue
        atomic_write_text(target, file.read_text())
        copied += 1
    return copied, same, conflicts


def _check_encoder(folder: Path) -> None:
    """Refuses an encoder folder whose ``config.json`` or files do not match their checksums."""
    config = folder / ARTIFACT_CONFIG
    record = json.loads(config.read_text(encoding="utf-8"))
    fix = "Delete it and let the study train it again."
    verify_json_checksum(record, config, what="encoder config", fix=fix)
    check_sealed_files(folder, record.get("files", {}), fix=fix, what="encoder")


def _copy_encoders(src: Path, dst: Path) -> tuple[int, int, list[str]]:
    """Copies each finished encoder ``src/<key>/seed<k>/encoder`` to ``dst``, new ones only."""
    copied = same = 0
    conflicts = []
    for config in sorted(src.glob(f"*/seed*/encoder/{ARTIFACT_CONFIG}")):
        folder = config.parent
        _check_encoder(folder)
        target = dst / folder.relative_to(src)
        files = sorted(p.relative_to(folder) for p in folder.rglob("*") if p.is_file())
        if target.is_dir():
            kept = sorted(p.relative_to(target) for p in target.rglob("*") if p.is_file())
            equal = kept == files and all(
                (target / f).read_bytes() == (folder / f).read_bytes() for f in files
            )
            if equal:
                same += 1
            else:
                conflicts.append(str(folder.relative_to(src)))
            continue
        with atomic_folder(target) as tmp:  # config.json and weights appear together
            for f in files:
                (tmp / f).parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(folder / f, tmp / f)
        copied += 1
    return copied, same, conflicts


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("action", choices=["save", "restore"])
    parser.add_argument("--runs", default="runs/cpu", help="the study folder (default runs/cpu)")
    parser.add_argument("--archive", default="docs/results/cells", help="the kept copies")
    parser.add_argument(
        "--encoders", default=None, help="also keep the finished Stage-I encoders in this folder"
    )
    args = parser.parse_args(argv)
    runs, archive = Path(args.runs) / "cells", Path(args.archive)
    src, dst = (runs, archive) if args.action == "save" else (archive, runs)
    conflicts: list[str] = []
    if src.is_dir():
        copied, same, conflicts = _copy_cells(src, dst)
        print(f"{args.action}: {copied} cells copied to {dst}, {same} already there")
        for c in conflicts:
            print(f"conflict (left alone): {c} differs between {src} and {dst}", file=sys.stderr)
    elif args.encoders is None:  # an encoder can finish before the first cell does
        print(f"error: {src} does not exist: nothing to {args.action}.", file=sys.stderr)
        return 2
    else:
        print(f"{args.action}: no cells in {src}")
    if args.encoders is not None:
        trained, kept = Path(args.runs) / "encoders", Path(args.encoders)
        esrc, edst = (trained, kept) if args.action == "save" else (kept, trained)
        if esrc.is_dir():
            n, n_same, clash = _copy_encoders(esrc, edst)
            print(f"{args.action}: {n} encoders copied to {edst}, {n_same} already there")
            for c in clash:
                print(
                    f"conflict (left alone): encoder {c} differs between {esrc} and {edst}",
                    file=sys.stderr,
                )
            conflicts += clash
        else:
            print(f"{args.action}: no encoders in {esrc}")
    return 1 if conflicts else 0


if __name__ == "__main__":
    sys.exit(main())
