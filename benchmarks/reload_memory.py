"""Resident memory of a server process over repeated hot reloads of one bundle.

    python benchmarks/reload_memory.py                      # the default bundle, 12 reloads
    python benchmarks/reload_memory.py --no-trim            # without giving freed heap back

Each reload goes through ``InferenceCore.reload`` (load, verify, warm the new runtime,
swap, close the old one), with one request served between reloads, as a server would.
Prints the RSS after each reload; ``--no-trim`` skips the ``malloc_trim`` the core does
after closing the old runtime, to show what it bounds.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

import numpy as np  # noqa: E402

from service import core as core_module  # noqa: E402
from service.core import InferenceCore  # noqa: E402
from service.runtime import PolicyRuntime  # noqa: E402


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        return next(int(ln.split()[1]) for ln in f if ln.startswith("VmRSS")) / 1024


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", default=str(HERE.parent / "service" / "default_bundle"))
    ap.add_argument("--reloads", type=int, default=12)
    ap.add_argument("--no-trim", action="store_true")
    args = ap.parse_args()
    if args.no_trim:
        core_module.release_freed_memory = lambda: None
    factory = lambda p: PolicyRuntime(p, warmup_runs=1)  # noqa: E731
    core = InferenceCore(factory(args.bundle), factory)
    rng = np.random.default_rng(0)
    images = {c: rng.integers(0, 256, (*hw, 3), dtype=np.uint8) for c, hw in core.runtime.image_hw.items()}
    state = np.zeros(core.runtime.state_dim, np.float32)
    sizes = [rss_mb()]
    for _ in range(args.reloads):
        core.reload(args.bundle)
        core.runtime.act("bench", images, state, history=[])
        sizes.append(rss_mb())
    print(f"reload memory: {Path(args.bundle).name}, {args.reloads} reloads, trim {'off' if args.no_trim else 'on'}; "
          f"load average {os.getloadavg()[0]:.2f}")
    print("RSS (MB) after each reload: " + " ".join(f"{s:.0f}" for s in sizes))
    print(f"reload memory: growth {sizes[-1] - sizes[0]:.0f} MB over {args.reloads} reloads "
          f"({sizes[0]:.0f} -> {sizes[-1]:.0f}), largest {max(sizes):.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
