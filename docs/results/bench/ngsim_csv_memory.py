"""Peak memory of reading one site of a multi-site US DOT CSV, as a user does with the real file (1.5 GB,
four sites): `gstcn prepare FILE --location us-101`. The CSV is the given NGSIM file (e.g. from
`gstcn simulate`) written `copies` times, under the four sites' names in turn; the reader keeps the rows of
one of them. Prints the file's size, the rows kept and the process's peak resident memory.

    python docs/results/bench/ngsim_csv_memory.py SIM.txt [COPIES]     # e.g. /tmp/sim6.txt 8
"""
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

import pandas as pd

from gstcn.data.ngsim import read_ngsim, write_ngsim

SITES = ("us-101", "i-80", "peachtree", "lankershim")
READ = """
import sys, time
from gstcn.data.ngsim import read_ngsim
t0 = time.perf_counter()
kept = len(read_ngsim(sys.argv[1], location="us-101").df)
print(kept, round(time.perf_counter() - t0, 1))
"""
base = read_ngsim(sys.argv[1]).df
copies = int(sys.argv[2]) if len(sys.argv) > 2 else 8
with tempfile.TemporaryDirectory() as tmp:
    big = Path(tmp) / "us-dot.csv"
    for k in range(copies):
        part = Path(tmp) / "part.csv"
        write_ngsim(base, part, layout="csv", location=SITES[k % len(SITES)], start_ms=1118846980000 + k * 3_600_000)
        pd.read_csv(part).to_csv(big, index=False, header=k == 0, mode="a")
    size = big.stat().st_size
    # read in a process of its own, so its peak is the reader's alone
    kept, seconds = subprocess.run([sys.executable, "-c", READ, str(big)], check=True, capture_output=True,
                                   text=True).stdout.split()
peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
print(f"{size / 1e6:.0f} MB CSV, {copies} copies over {len(SITES)} sites: {int(kept):,} rows of us-101 kept in "
      f"{seconds} s; the reading process's peak resident memory {peak / 1e3:.0f} MB")
