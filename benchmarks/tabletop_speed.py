"""Speed and expert success of the embedded tabletop benchmark (issue 2 targets: >= 2,000 frames/s of
`generate` at 128 x 128 on one thread, main camera only; expert success >= 95 % in every suite).

    python benchmarks/tabletop_speed.py [--episodes 50] [--size 128] [--wrist [--reference-every 10]]

Frames/s counts everything `generate_episode` does: simulation, the scripted expert, rendering the
main camera (and with --wrist the wrist camera) and the per-frame ground truth. One warm-up episode
per suite is excluded (it fills the gripper-sprite and table-map caches that later episodes share).

With --wrist a second table times each camera's render call alone on the same expert rollouts
(issue 13): the main camera's fast path, the wrist camera's fast path (its per-episode set-up
included) and the wrist camera's reference full ray cast (`render_full`, on every Nth frame).
A third table times them as the closed-loop evaluator calls them: all `--episodes` episodes of a
suite stepped together by their experts, observed every `--every` steps (the policies' replanning),
the main camera and the wrist camera one frame per call, and the wrist camera of all live episodes
in one `wrist.render_many` call (what `eval policy` does; the frames are the same bytes).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from predroute.data.tabletop import SUITES, ScriptedExpert, TabletopEnv, generate_episode  # noqa: E402
from predroute.data.tabletop.agentview import MainRenderer  # noqa: E402
from predroute.data.tabletop.render import render_full, wrist_camera  # noqa: E402
from predroute.data.tabletop.wrist import WristRenderer, render_many  # noqa: E402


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


def camera_rates(suite: str, episodes: int, size: int, ref_every: int) -> dict:
    """CPU frames/s of each camera's render call alone, over the expert's rollouts (warm-up excluded)."""
    clock = time.process_time
    spent = {"main": 0.0, "wrist": 0.0, "ref": 0.0}
    frames = refs = 0
    for i in range(-1, episodes):
        env = TabletopEnv(suite, max(i, 0) % len(SUITES[suite]), size)
        env.reset(max(i, 0))
        expert = ScriptedExpert(env.scene, max(i, 0))
        t0 = clock()
        main_cam = MainRenderer(size, env.scene.style)
        t1 = clock()
        wrist_cam = WristRenderer(size, env.scene.style)
        took = {"main": t1 - t0, "wrist": clock() - t1, "ref": 0.0}
        while True:
            w = env.world
            t0 = clock()
            main_cam.render(w)
            t1 = clock()
            wrist_cam.render(w)
            took["main"], took["wrist"] = took["main"] + t1 - t0, took["wrist"] + clock() - t1
            if i >= 0 and ref_every and frames % ref_every == 0:
                t0 = clock()
                render_full(wrist_camera(w.eef, size), w.bodies, w.base, env.scene.style, w.eef, w.opening,
                            fingers_only=True)
                took["ref"] += clock() - t0
                refs += 1
            frames += i >= 0
            _, _, term, trunc, _ = env.step(expert.act(w))
            if term or trunc:
                break
        if i >= 0:  # the first episode is the warm-up
            spent = {k: spent[k] + took[k] for k in spent}
    return {"main": frames / spent["main"], "wrist": frames / spent["wrist"],
            "ref": refs / spent["ref"] if refs else float("nan")}


def batched_rates(suite: str, episodes: int, size: int, every: int) -> dict:
    """CPU frames/s of the main camera and of the wrist camera one frame per call, and of the wrist
    camera in one `render_many` call per observation of all live episodes (module docstring)."""
    clock = time.process_time
    generate_episode(suite, 0, 10_000, size=size, wrist=True)  # warm-up: sprite and table-map caches
    envs = [TabletopEnv(suite, i % len(SUITES[suite]), size) for i in range(episodes)]
    for i, env in enumerate(envs):
        env.reset(i)
    experts = [ScriptedExpert(env.scene, i) for i, env in enumerate(envs)]
    mains = [MainRenderer(size, e.scene.style) for e in envs]
    single = [WristRenderer(size, e.scene.style) for e in envs]
    batch = [WristRenderer(size, e.scene.style) for e in envs]
    spent = {"main": 0.0, "wrist": 0.0, "batched": 0.0}
    frames = step = 0
    while live := [i for i, e in enumerate(envs) if not e.world.success() and e.t < e.max_steps]:
        if step % every == 0:
            t0 = clock()
            for i in live:
                mains[i].render(envs[i].world)
            t1 = clock()
            for i in live:
                single[i].render(envs[i].world)
            t2 = clock()
            render_many([batch[i] for i in live], [envs[i].world for i in live])
            spent["main"], spent["wrist"], spent["batched"] = (spent["main"] + t1 - t0, spent["wrist"] + t2 - t1,
                                                              spent["batched"] + clock() - t2)
            frames += len(live)
        for i in live:
            envs[i].step(experts[i].act(envs[i].world))
        step += 1
    return {k: frames / v for k, v in spent.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=50, help="episodes per suite (tasks in turn)")
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--wrist", action="store_true", help="also render the wrist camera, and time the cameras alone")
    p.add_argument("--reference-every", type=int, default=10,
                   help="with --wrist: time the wrist camera's reference ray cast on every Nth frame (0: never)")
    p.add_argument("--every", type=int, default=8,
                   help="with --wrist: the batched table observes every Nth step (the policies replan every 8)")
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
    if args.wrist:
        print(f"render call alone, CPU frames/s (same rollouts; wrist ref: render_full on every "
              f"{args.reference_every}th frame)")
        print(f"{'suite':<9}{'main':>10}{'wrist':>10}{'wrist ref':>11}{'wrist/main':>12}")
        cams = {s: camera_rates(s, args.episodes, args.size, args.reference_every) for s in SUITES}
        for s, r in {**cams, "mean": {k: np.mean([c[k] for c in cams.values()]) for k in ("main", "wrist", "ref")}}.items():
            print(f"{s:<9}{r['main']:>10.0f}{r['wrist']:>10.0f}{r['ref']:>11.0f}{r['main'] / r['wrist']:>11.1f}x")
        print(f"as the evaluator renders: {args.episodes} episodes per suite stepped together, observed every "
              f"{args.every} steps; CPU frames/s")
        print(f"{'suite':<9}{'main':>10}{'wrist':>10}{'batched':>10}{'batched/main':>14}{'speed-up':>10}")
        many = {s: batched_rates(s, args.episodes, args.size, args.every) for s in SUITES}
        for s, r in {**many, "mean": {k: np.mean([c[k] for c in many.values()]) for k in ("main", "wrist", "batched")}}.items():
            print(f"{s:<9}{r['main']:>10.0f}{r['wrist']:>10.0f}{r['batched']:>10.0f}{r['main'] / r['batched']:>13.1f}x"
                  f"{r['batched'] / r['wrist']:>9.2f}x")
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
