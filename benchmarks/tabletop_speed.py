"""Speed and expert success of the embedded tabletop benchmark (issue 2 targets: >= 2,000 frames/s of
`generate` at 128 x 128 on one thread, main camera only; expert success >= 95 % in every suite).

    python benchmarks/tabletop_speed.py [--episodes 50] [--size 128]

Frames/s counts everything `generate_episode` does: simulation, the scripted expert, rendering the
main camera and the per-frame ground truth. One warm-up episode per suite is excluded (it fills the
gripper-sprite cache that every later episode shares).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from predroute.data.tabletop import SUITES, generate_episode  # noqa: E402


def measure(suite: str, episodes: int, size: int, wrist: bool = False) -> dict:
    generate_episode(suite, 0, 10_000, size=size, wrist=wrist)  # warm-up
    frames, wins, lengths = 0, 0, []
    start, cpu = time.perf_counter(), time.process_time()
    for i in range(episodes):
        ep = generate_episode(suite, i % len(SUITES[suite]), i, size=size, wrist=wrist)
        frames += len(ep)
        wins += bool(ep.meta["success"])
        lengths.append(len(ep))
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
    return {"fps": frames / elapsed, "cpu_fps": frames / cpu, "success": wins / episodes, "len": float(np.mean(lengths)),
            "min": int(np.min(lengths)), "max": int(np.max(lengths))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=50, help="episodes per suite (tasks in turn)")
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--wrist", action="store_true", help="also render the wrist camera")
    args = p.parse_args()
    print(f"threads: 1 (single Python thread, OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']})  "
          f"size: {args.size}  episodes/suite: {args.episodes}  wrist: {args.wrist}")
    print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores "
          "(wall frames/s drop on a shared machine; CPU-time frames/s count only this process)")
    print(f"{'suite':<9}{'wall f/s':>10}{'cpu f/s':>10}{'success':>10}{'mean T':>9}{'min T':>7}{'max T':>7}")
    rows = {s: measure(s, args.episodes, args.size, args.wrist) for s in SUITES}
    for s, r in rows.items():
        print(f"{s:<9}{r['fps']:>10.0f}{r['cpu_fps']:>10.0f}{r['success'] * 100:>9.1f}%{r['len']:>9.1f}"
              f"{r['min']:>7d}{r['max']:>7d}")
    mean = {k: np.mean([r[k] for r in rows.values()]) for k in ("fps", "cpu_fps", "success")}
    print(f"{'mean':<9}{mean['fps']:>10.0f}{mean['cpu_fps']:>10.0f}{mean['success'] * 100:>9.1f}%")
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
