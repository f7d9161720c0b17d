"""Convert LAFAN1 G1 CSVs (30 fps) into 50 Hz multi-clip motion libraries (.npz).

    python -m experiments.prepare_motions --csv FILE_OR_DIR [...] --out OUT.npz
    python -m experiments.prepare_motions --lafan-dir DIR --out-dir OUTDIR [--print-segments]

The second form writes OUTDIR/dance.npz and OUTDIR/getup.npz from the clips of
``stablemimic_jax.motion.library.SUBSETS``, plus the get-up clips cut into fall-to-stand segments
(``motion.segment_getups``): OUTDIR/getup_segments.npz (one clip per segment) and its segment
table OUTDIR/getup_segments.md (Markdown; ``--print-segments`` also prints it). Bad input prints
``error: <message>`` and exits with 2.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from stablemimic_jax.motion import getup_segments
from stablemimic_jax.motion import library as motion
from stablemimic_jax.motion import io as motion_io


def _convert_files(files: Sequence[Path]) -> list[motion.Motion]:
    """Convert CSVs in order, printing one summary row per clip."""
    print(f"{'clip':<28} {'frames in':>9} {'frames out':>10} {'duration s':>10} {'time s':>7}")
    motions = []
    for f in files:
        t0 = time.perf_counter()
        csv = motion.load_csv(f)
        m = motion.convert(csv, name=f.stem)
        n = len(m["joint_pos"])
        print(f"{f.stem:<28} {len(csv):>9} {n:>10} {(n - 1) / motion_io.MOTION_FPS:>10.2f} "
              f"{time.perf_counter() - t0:>7.2f}")
        motions.append(m)
    return motions


def _write(path: Path, motions: list[motion.Motion]) -> None:
    motion_io.save_library_npz(path, motions)
    frames = sum(len(m["joint_pos"]) for m in motions)
    print(f"wrote {path}: {len(motions)} clips, {frames} frames at {motion_io.MOTION_FPS:g} Hz")


def _run(args: argparse.Namespace) -> None:
    if args.csv:
        files = [f for p in args.csv for f in motion_io.find_csvs(p)]
        names = [f.stem for f in files]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise motion.MotionFormatError(f"clip names given more than once: {dupes}")
        _write(args.out, _convert_files(files))
        return
    lafan = args.lafan_dir
    if not lafan.is_dir():
        raise motion.MotionFormatError(f"{lafan}: LAFAN1 G1 folder not found")
    missing = [f"{n}.csv" for names in motion.SUBSETS.values() for n in names
               if not (lafan / f"{n}.csv").is_file()]
    if missing:
        raise motion.MotionFormatError(f"{lafan}: missing LAFAN1 G1 clip(s): {', '.join(missing)}")
    converted = {}
    for subset, names in motion.SUBSETS.items():
        print(f"[{subset}]")
        converted[subset] = _convert_files([lafan / f"{n}.csv" for n in names])
        _write(args.out_dir / f"{subset}.npz", converted[subset])
    print("[getup segments]")
    segments, table = getup_segments.segment_getups(converted["getup"])
    _write(args.out_dir / "getup_segments.npz", segments)
    md = args.out_dir / "getup_segments.md"
    text = getup_segments.segment_table_markdown(table)
    md.write_text(text, encoding="utf-8")
    total = getup_segments.segment_table(table)[-1]
    print(f"wrote {md}: {total['count']} segments, {total['min_s']:.2f}-{total['max_s']:.2f} s "
          f"(mean {total['mean_s']:.2f} s), prone/supine/other {total['prone']}/{total['supine']}/"
          f"{total['other']}")
    if args.print_segments:
        print(text, end="")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.prepare_motions",
        description="Convert LAFAN1 G1 CSVs (30 fps) to 50 Hz motion libraries (.npz).")
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--csv", nargs="+", type=Path, metavar="FILE_OR_DIR",
                     help="CSV files or folders of CSVs, converted in the given order (needs --out)")
    src.add_argument("--lafan-dir", type=Path, metavar="DIR",
                     help="LAFAN1 G1 folder: writes OUT_DIR/dance.npz, OUT_DIR/getup.npz, "
                          "OUT_DIR/getup_segments.npz and OUT_DIR/getup_segments.md")
    parser.add_argument("--out", type=Path, help="multi-clip .npz written for --csv")
    parser.add_argument("--out-dir", type=Path, help="folder written for --lafan-dir")
    parser.add_argument("--print-segments", action="store_true",
                        help="with --lafan-dir: also print the get-up segment table (Markdown)")
    args = parser.parse_args(argv)
    if args.csv and args.out is None:
        parser.error("--csv needs --out OUT.npz")
    if args.lafan_dir and args.out_dir is None:
        parser.error("--lafan-dir needs --out-dir OUTDIR")
    if args.csv and args.out_dir is not None or args.lafan_dir and args.out is not None:
        parser.error("use --out with --csv and --out-dir with --lafan-dir")
    if args.print_segments and not args.lafan_dir:
        parser.error("--print-segments needs --lafan-dir")
    try:
        _run(args)
    except (motion.MotionFormatError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
