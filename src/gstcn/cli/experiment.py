"""`gstcn experiment NAME`: the paper's section IV into one report folder."""
from __future__ import annotations

from pathlib import Path


def cmd_experiment(a) -> int:
    from ..experiments.suite import run_experiment

    run_experiment(a.name, a.data, a.out, a.preset, a.epochs, progress=a.progress, extra_data=a.extra_data or ())
    index = Path(a.out) / ("index.md" if a.name == "paper" else f"{a.name}.md")
    print(index.read_text())
    print(f"report in {a.out} ({index.name}, CSV and JSON next to it)")
    return 0


def register(sub) -> None:
    from ..experiments.runner import PRESETS
    from ..experiments.suite import ALL

    s = sub.add_parser("experiment", help="the paper's experiments (tables + figures into one report folder)")
    s.add_argument("name", choices=list(ALL), help="one experiment, or `paper` for all of them")
    s.add_argument("--data", required=True, help="prepared .npz, or a source (NGSIM file, CommonRoad folder, ...)")
    s.add_argument("--out", required=True, help="report folder (re-running continues where it stopped)")
    s.add_argument("--preset", choices=list(PRESETS), default="quick",
                   help="quick: minutes on a CPU, two seeds; recipe: `gstcn train --preset recipe` for every model, "
                        "one seed (meant with --extra-data); full: the paper's training recipe and seeds (GPU)")
    s.add_argument("--epochs", type=int, help="override the preset's epochs (e.g. 1 for a smoke test)")
    s.add_argument("--progress", action="store_true", help="show Lightning's progress bars")
    s.add_argument("--extra-data", nargs="+", metavar="NPZ",
                   help="prepared datasets added to every model's training (as `gstcn train --extra-data`)")
    s.set_defaults(fn=cmd_experiment)
