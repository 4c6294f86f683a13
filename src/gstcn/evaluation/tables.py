"""One table writer for every report (``gstcn evaluate``, the experiments, the bench): rows of dicts to a
Markdown table, a CSV file and a JSON file, written atomically (temporary name, then renamed)."""
from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path


def columns_of(rows: list[dict]) -> list[str]:
    """Every key of the rows, in order of first appearance."""
    return list(dict.fromkeys(k for r in rows for k in r))


def markdown(rows: list[dict], cols: list[str] | None = None) -> str:
    cols = cols or columns_of(rows)
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    lines += ["| " + " | ".join(str(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def _atomic_write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def write_csv(path: str | Path, rows: list[dict], cols: list[str] | None = None) -> Path:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols or columns_of(rows))
    w.writeheader()
    w.writerows(rows)
    return _atomic_write(Path(path), buf.getvalue())


def write_json(path: str | Path, obj) -> Path:
    return _atomic_write(Path(path), json.dumps(obj, indent=2, default=float))


def write_text(path: str | Path, text: str) -> Path:
    return _atomic_write(Path(path), text)
