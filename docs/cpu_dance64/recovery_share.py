"""The measurement record of README "Does the `wm` learner learn the get-up at all?": the share of
recovery successes among the ended recovery episodes (successes / (successes + timeouts)) of
metrics CSVs, per window of iterations, or in each run's first and last quarter (``--quarters``).

    python docs/cpu_dance64/recovery_share.py WINDOW WINDOWS CSV...
    python docs/cpu_dance64/recovery_share.py --quarters CSV...

``--down`` first (``recovery_share.py --down WINDOW WINDOWS CSV...``): the same share among the
episodes that started down (``term/recovery_*_down``, logged since 2026-12-18), and the mean
assist-curriculum level (``assist/level``) of each window where the CSV has it.
"""
import sys
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repo root: experiments/
from experiments.ablation_table import read_rows, window_means

S, T = "term/recovery_success", "term/recovery_timeout"


def share(rows, window, windows):
    s, t = window_means(rows, S, window, windows), window_means(rows, T, window, windows)
    return [a / (a + b) if a + b > 0 else float("nan") for a, b in zip(s, t)]


args = sys.argv[1:]
down = args[0] == "--down"
if down:
    args = args[1:]
    S, T = S + "_down", T + "_down"
quarters = args[0] == "--quarters"
for path in map(Path, args[1:] if quarters else args[2:]):
    rows = read_rows(path)
    if S not in rows[0]:
        continue
    n = int(rows[-1]["iteration"])
    if quarters:
        q = max(n // 4, 1)
        first, _, _, last = share(rows, q, 4)
        print(f"{path.name}: {n} it., first quarter {first:.2f}, last quarter {last:.2f}")
    else:
        line = f"{path.name}: {n} it., " + ", ".join(f"{v:.2f}" for v in share(rows, int(args[0]), int(args[1])))
        if down and "assist/level" in rows[0]:
            line += "; assist level " + ", ".join(f"{v:.2f}" for v in window_means(rows, "assist/level", int(args[0]), int(args[1])))
        print(line)
